"""Building meshes against closed forms, and signed clearance against trimesh."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from trimesh.triangles import closest_point as triangle_closest_point

from pgflow_cli import geometry as geo
from pgflow_cli.scenario import Scenario, Tunnel

PANEL = 0.25

# name -> (mesh factory, closed-form volume, closed-form area)
CLOSED_FORMS = {
    "box": (lambda: geo.box([1.0, 1.0, 2.0], PANEL), 2.0, 10.0),
    "prism": (lambda: geo.prism(6, 0.5, 1.4, PANEL),
              1.5 * math.sqrt(3) * 0.5**2 * 1.4, 3 * math.sqrt(3) * 0.5**2 + 6 * 0.5 * 1.4),
    "cylinder": (lambda: geo.cylinder(0.5, 1.5, PANEL),
                 math.pi * 0.5**2 * 1.5, 2 * math.pi * 0.5**2 + 2 * math.pi * 0.5 * 1.5),
    "torus": (lambda: geo.torus(0.8, 0.15, PANEL),
              2 * math.pi**2 * 0.8 * 0.15**2, 4 * math.pi**2 * 0.8 * 0.15),
    # gate: 2.0 x 1.9 outer, 1.4 x 1.6 opening, 0.4 deep; tunnel: 2 x 1.5 x 1.2 minus 2 x 0.8 x 0.8
    "gate": (lambda: geo.gate(1.4, 1.6, 0.3, 0.4, PANEL), (2.0 * 1.9 - 1.4 * 1.6) * 0.4,
             2 * (2.0 * 1.9 - 1.4 * 1.6) + 0.4 * (2 * 1.9 + 2.0 + 2 * 1.6 + 1.4 + 2 * 0.3)),
    "tunnel": (lambda: geo.tunnel([2.0, 1.5, 1.2], [0.8, 0.8], PANEL), 2.0 * 1.5 * 1.2 - 2.0 * 0.8 * 0.8,
               2 * (1.5 * 1.2 - 0.8 * 0.8) + 2.0 * (2 * 1.2 + 1.5 + 2 * 0.8 + 0.8 + 2 * 0.35)),
}


@pytest.fixture(scope="module")
def meshes() -> dict[str, trimesh.Trimesh]:
    return {name: make() for name, (make, _, _) in CLOSED_FORMS.items()}


def scenario(buildings: list[dict], base_dir: Path = Path("."), panel_size: float = PANEL) -> Scenario:
    return Scenario.model_validate({
        "name": "geometry-test", "arena": {"bounds": [[-6, -6, 0], [6, 6, 4]]},
        "guidance": {"panel_size": panel_size},
        "drones": [{"name": "red", "start": [-5, -5, 1], "goals": [[5, 5, 1]]}],
        "buildings": buildings, "base_dir": base_dir})


def segment_hits(mesh: trimesh.Trimesh, start, end) -> int:
    """Number of surface crossings of the segment start -> end."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    length = np.linalg.norm(end - start)
    hits, _, _ = mesh.ray.intersects_location([start], [(end - start) / length], multiple_hits=True)
    return int((np.linalg.norm(hits.reshape(-1, 3) - start, axis=1) <= length).sum())


def assert_outward_solid(mesh: trimesh.Trimesh) -> None:
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.volume > 0
    assert mesh.area_faces.min() > 1e-8
    # a step along a face normal leaves the solid, a step against it enters it (about 400 faces)
    faces = np.arange(0, len(mesh.faces), max(1, len(mesh.faces) // 400))
    step = 1e-4 * mesh.face_normals[faces]
    assert not mesh.contains(mesh.triangles_center[faces] + step).any()
    assert mesh.contains(mesh.triangles_center[faces] - step).all()


# ----------------------------------------------------------------- primitives

@pytest.mark.parametrize("name", ["box", "prism", "cylinder", "torus", "gate", "tunnel"])
def test_volume_and_area_match_closed_forms(meshes, name):
    _, volume, area = CLOSED_FORMS[name]
    mesh = meshes[name]
    assert mesh.volume == pytest.approx(volume, rel=0.02)
    assert mesh.area == pytest.approx(area, rel=0.02)


@pytest.mark.parametrize("name", ["box", "prism", "gate", "tunnel"])
def test_flat_faced_solids_are_exact(meshes, name):
    _, volume, area = CLOSED_FORMS[name]
    assert meshes[name].volume == pytest.approx(volume, rel=1e-12)
    assert meshes[name].area == pytest.approx(area, rel=1e-12)


@pytest.mark.parametrize("name", ["box", "prism", "cylinder", "torus", "gate", "tunnel"])
def test_primitives_are_closed_outward_and_sized_to_the_panel(meshes, name):
    mesh = meshes[name]
    assert_outward_solid(mesh)
    assert mesh.edges_unique_length.max() <= PANEL * (1 + 1e-12)
    assert len(mesh.split(only_watertight=False)) == 1


def test_triangles_are_well_shaped_and_few(meshes):
    for name in ("box", "prism", "cylinder", "gate", "tunnel"):
        assert np.degrees(meshes[name].face_angles.min()) > 20.0, name
    # 10 m^2 of box at 0.25 m panels: near-equilateral triangles of ~0.2 m, not a fine grid
    assert 300 <= len(meshes["box"].faces) <= 700


def test_panel_size_follows_a_thin_gate():
    mesh = geo.gate(1.4, 1.6, 0.1, 0.4, PANEL)
    assert_outward_solid(mesh)
    assert mesh.edges_unique_length.max() <= 0.1 * (1 + 1e-12)
    assert mesh.volume == pytest.approx((1.6 * 1.7 - 1.4 * 1.6) * 0.4, rel=1e-12)


def test_gate_and_tunnel_have_a_through_hole(meshes):
    gate, tunnel = meshes["gate"], meshes["tunnel"]
    # through the opening along the passage: nothing
    assert segment_hits(gate, [-2, 0, 0.8], [2, 0, 0.8]) == 0
    assert segment_hits(tunnel, [-2, 0, 0.4], [2, 0, 0.4]) == 0
    # beside it, through a post, the lintel, a wall, the roof: in and out
    assert segment_hits(gate, [-2, 0.85, 0.8], [2, 0.85, 0.8]) == 2
    assert segment_hits(gate, [-2, 0, 1.75], [2, 0, 1.75]) == 2
    assert segment_hits(tunnel, [-2, -0.6, 0.4], [2, -0.6, 0.4]) == 2
    assert segment_hits(tunnel, [-2, 0, 1.0], [2, 0, 1.0]) == 2


def test_bad_dimensions_raise():
    with pytest.raises(geo.GeometryError, match="narrower and lower"):
        geo.tunnel([2, 1, 1], [1.2, 0.5], PANEL)
    with pytest.raises(geo.GeometryError, match="minor_radius"):
        geo.torus(0.2, 0.3, PANEL)
    with pytest.raises(geo.GeometryError, match="sides"):
        geo.prism(2, 0.5, 1.0, PANEL)


def test_refine_bisects_a_coarse_box_to_the_panel_and_stays_closed():
    coarse = trimesh.creation.box(extents=[1.0, 0.6, 2.0])
    fine = geo.refine(coarse, 0.3)
    assert fine.is_watertight and fine.is_winding_consistent
    assert fine.edges_unique_length.max() <= 0.3
    assert fine.volume == pytest.approx(1.2, rel=1e-12)
    assert fine.area == pytest.approx(2 * (0.6 + 2.0 + 1.2), rel=1e-12)
    assert len(fine.faces) > 10 * len(coarse.faces)


def test_meshing_is_deterministic():
    a, b = geo.gate(1.4, 1.6, 0.3, 0.4, PANEL), geo.gate(1.4, 1.6, 0.3, 0.4, PANEL)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


# ------------------------------------------------------------------ buildings

def test_building_mesh_yaws_and_places_a_box():
    building = scenario([{"name": "b", "shape": "box", "size": [2, 1, 0.5], "center": [1, 2, 0],
                          "yaw_deg": 90}]).buildings[0]
    mesh = geo.building_mesh(building, PANEL, Path("."))
    np.testing.assert_allclose(mesh.bounds, [[0.5, 1.0, 0.0], [1.5, 3.0, 0.5]], atol=1e-12)
    assert mesh.volume == pytest.approx(1.0, rel=1e-12)


def test_building_mesh_yaws_a_gate_passage_onto_y():
    building = scenario([{"name": "g", "shape": "gate", "width": 1.4, "height": 1.6, "thickness": 0.3,
                          "depth": 0.4, "center": [1, -1, 0], "yaw_deg": 90}]).buildings[0]
    mesh = geo.building_mesh(building, PANEL, Path("."))
    np.testing.assert_allclose(mesh.bounds, [[0.0, -1.2, 0.0], [2.0, -0.8, 1.9]], atol=1e-12)
    assert segment_hits(mesh, [1, -3, 0.8], [1, 1, 0.8]) == 0
    assert segment_hits(mesh, [1.85, -3, 0.8], [1.85, 1, 0.8]) == 2


def test_building_mesh_turns_a_torus_axis_onto_x():
    building = scenario([{"name": "ring", "shape": "torus", "major_radius": 0.8, "minor_radius": 0.15,
                          "center": [0, 0, 1.5], "axis": [1, 0, 0]}]).buildings[0]
    mesh = geo.building_mesh(building, PANEL, Path("."))
    np.testing.assert_allclose(mesh.center_mass, [0, 0, 1.5], atol=1e-9)
    axis = mesh.principal_inertia_vectors[np.argmax(mesh.principal_inertia_components)]
    assert abs(axis[0]) == pytest.approx(1.0, abs=1e-9)
    extents = mesh.extents
    assert extents[0] == pytest.approx(0.3, rel=0.03)
    assert extents[1] == pytest.approx(1.9, rel=0.03) and extents[2] == pytest.approx(1.9, rel=0.03)
    # a drone flies through the ring along its axis, and not through the tube
    assert segment_hits(mesh, [-1, 0, 1.5], [1, 0, 1.5]) == 0
    assert segment_hits(mesh, [-1, 0, 1.5 + 0.8], [1, 0, 1.5 + 0.8]) == 2


def test_min_thickness_per_shape():
    buildings = scenario([
        {"name": "b", "shape": "box", "size": [1, 0.2, 2], "center": [0, 0, 0]},
        {"name": "p", "shape": "prism", "sides": 6, "radius": 0.5, "height": 1.4, "center": [2, 0, 0]},
        {"name": "c", "shape": "cylinder", "radius": 0.3, "height": 2, "center": [4, 0, 0]},
        {"name": "g", "shape": "gate", "width": 1, "height": 1, "thickness": 0.1, "depth": 0.4,
         "center": [0, 3, 0]},
        {"name": "t", "shape": "torus", "major_radius": 0.5, "minor_radius": 0.1, "center": [3, 3, 1]},
        {"name": "u", "shape": "tunnel", "size": [2, 1.5, 1.2], "opening": [0.8, 0.8], "center": [0, -3, 0]},
    ]).buildings
    expected = [0.2, 2 * 0.5 * math.cos(math.pi / 6), 0.6, 0.1, 0.2, 0.35]
    assert [geo.min_thickness(b) for b in buildings] == pytest.approx(expected, rel=1e-12)


def test_bad_tunnel_building_names_the_building():
    # the scenario loader refuses this too; the geometry must not rely on it
    building = Tunnel.model_construct(name="tube", shape="tunnel", size=(2.0, 1.0, 1.0), opening=(1.5, 0.5),
                                      center=(0.0, 0.0, 0.0), yaw_deg=0.0)
    with pytest.raises(geo.GeometryError, match="'tube'") as info:
        geo.building_mesh(building, PANEL, Path("."))
    assert info.value.buildings == ("tube",)


# --------------------------------------------------------------- scene merging

def test_scene_merges_overlapping_boxes_and_keeps_separate_ones():
    s = scenario([
        {"name": "a", "shape": "box", "size": [1, 1, 1], "center": [0, 0, 0]},
        {"name": "far", "shape": "cylinder", "radius": 0.3, "height": 1, "center": [3, 3, 0]},
        {"name": "b", "shape": "box", "size": [1, 1, 1], "center": [0.5, 0.5, 0]},
    ])
    scene = geo.scene_meshes(s)
    assert [m.names for m in scene] == [("a", "b"), ("far",)]
    merged = scene[0]
    assert merged.shapes == ("box", "box")
    assert_outward_solid(merged.mesh)
    assert len(merged.mesh.split(only_watertight=False)) == 1
    assert merged.mesh.volume == pytest.approx(2.0 - 0.25, rel=1e-12)  # two unit cubes overlapping 0.5 x 0.5 x 1
    assert merged.mesh.edges_unique_length.max() <= PANEL * (1 + 1e-12)
    assert scene[1].mesh.volume == pytest.approx(math.pi * 0.09, rel=1e-12)
    assert geo.scene_meshes(s) is scene  # cached


def test_scene_fuses_a_box_and_a_cylinder_standing_in_it():
    scene = geo.scene_meshes(scenario([
        {"name": "block", "shape": "box", "size": [1, 1, 1], "center": [0, 0, 0]},
        {"name": "tower", "shape": "cylinder", "radius": 0.3, "height": 1.5, "center": [0, 0.5, 0]},
    ]))
    assert len(scene) == 1
    mesh = scene[0].mesh
    assert_outward_solid(mesh)
    # the cylinder (an equal-area polygon, symmetric about the cut) is half inside the box below z = 1
    assert mesh.volume == pytest.approx(1.0 + math.pi * 0.09 * (1.5 - 0.5), rel=1e-9)
    assert mesh.edges_unique_length.max() <= PANEL * (1 + 1e-12)


def test_scene_fuses_a_yawed_prism_into_a_box():
    # the seam facets of this union are ones the lattice triangulation cannot keep (short
    # segments at reflex corners): they go through the constrained-Delaunay path
    from shapely import Polygon, affinity

    scene = geo.scene_meshes(scenario([
        {"name": "block", "shape": "box", "size": [1.2, 0.8, 1.0], "center": [0, 0, 0]},
        {"name": "wing", "shape": "prism", "sides": 5, "radius": 0.5, "height": 1.5,
         "center": [-0.08, -0.47, 0], "yaw_deg": 27},
    ]))
    assert [m.names for m in scene] == [("block", "wing")]
    mesh = scene[0].mesh
    assert_outward_solid(mesh)
    assert mesh.edges_unique_length.max() <= PANEL * (1 + 1e-12)
    block = Polygon([(-0.6, -0.4), (0.6, -0.4), (0.6, 0.4), (-0.6, 0.4)])
    angles = np.radians(27) + 2 * np.pi * np.arange(5) / 5
    wing = affinity.translate(Polygon(np.column_stack([0.5 * np.cos(angles), 0.5 * np.sin(angles)])), -0.08, -0.47)
    union_volume = block.union(wing).area * 1.0 + wing.area * 0.5  # both stand on the ground
    assert mesh.volume == pytest.approx(union_volume, rel=1e-9)


def test_scene_merges_face_to_face_neighbours():
    scene = geo.scene_meshes(scenario([
        {"name": "a", "shape": "box", "size": [1, 1, 1], "center": [0, 0, 0]},
        {"name": "b", "shape": "box", "size": [1, 1, 2], "center": [1, 0, 0]},
    ]))
    assert [m.names for m in scene] == [("a", "b")]
    assert scene[0].mesh.is_watertight
    assert scene[0].mesh.volume == pytest.approx(3.0, rel=1e-12)


@pytest.mark.parametrize("center, reason", [([1, 1, 0], "edge or at a corner"),
                                            ([1.005, 0, 0], "5.0 mm apart")])
def test_scene_refuses_buildings_that_touch_without_fusing(center, reason):
    s = scenario([{"name": "a", "shape": "box", "size": [1, 1, 1], "center": [0, 0, 0]},
                  {"name": "b", "shape": "box", "size": [1, 1, 1], "center": center}])
    with pytest.raises(geo.GeometryError, match=reason) as info:
        geo.scene_meshes(s)
    assert "'a'" in str(info.value) and "'b'" in str(info.value)
    assert info.value.buildings == ("a", "b")


def test_scene_reports_the_lowered_panel_size():
    scene = geo.scene_meshes(scenario([
        {"name": "g", "shape": "gate", "width": 1.4, "height": 1.6, "thickness": 0.1, "depth": 0.4,
         "center": [0, 0, 0]}]))
    assert scene[0].panel_size == pytest.approx(0.1)
    assert scene[0].min_thickness == pytest.approx(0.1)
    assert scene[0].mesh.edges_unique_length.max() <= 0.1 * (1 + 1e-12)


# ----------------------------------------------------------------- mesh files

def test_mesh_file_is_scaled_and_placed(tmp_path):
    trimesh.creation.box(extents=[1000, 200, 2000]).export(tmp_path / "tower.stl")  # millimetres
    building = scenario([{"name": "scan", "shape": "mesh", "file": "tower.stl", "scale": 0.001,
                          "center": [1, 1, 0], "yaw_deg": 90}], base_dir=tmp_path).buildings[0]
    assert geo.min_thickness(building, tmp_path) == pytest.approx(0.2, rel=1e-9)
    mesh = geo.building_mesh(building, PANEL, tmp_path)
    np.testing.assert_allclose(mesh.bounds, [[0.9, 0.5, 0.0], [1.1, 1.5, 2.0]], atol=1e-9)
    assert mesh.volume == pytest.approx(0.4, rel=1e-9)
    assert mesh.edges_unique_length.max() <= 0.2 * (1 + 1e-12)
    assert_outward_solid(mesh)


def test_a_mesh_file_center_is_its_bounding_box_base(tmp_path):
    """`center` is where the centre of the file's bounding-box base lands (as the README says), wherever the file has it."""
    tower = trimesh.creation.box(extents=[2, 1, 3])
    tower.apply_translation([10, -20, 5])                      # footprint centre (10, -20), lowest point z = 3.5
    tower.export(tmp_path / "off.stl")
    building = scenario([{"name": "scan", "shape": "mesh", "file": "off.stl", "scale": 0.5,
                          "center": [1, 2, 0.25], "yaw_deg": 90}], base_dir=tmp_path).buildings[0]
    mesh = geo.building_mesh(building, PANEL, tmp_path)
    # scaled to 1 x 0.5 x 1.5, yawed about its base centre, base centre moved to (1, 2, 0.25)
    np.testing.assert_allclose(mesh.bounds, [[0.75, 1.5, 0.25], [1.25, 2.5, 1.75]], atol=1e-9)


@pytest.mark.parametrize("suffix", ["obj", "ply", "glb"])
def test_mesh_file_formats(tmp_path, suffix):
    trimesh.creation.box(extents=[1, 2, 3]).export(tmp_path / f"b.{suffix}")
    assert geo.load_mesh_file(tmp_path / f"b.{suffix}", 2.0).volume == pytest.approx(48.0, rel=1e-9)


def test_mesh_file_scene_is_concatenated_and_fused(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box(extents=[1, 1, 1]))
    scene.add_geometry(trimesh.creation.box(extents=[1, 1, 1]),
                       transform=trimesh.transformations.translation_matrix([0.5, 0.5, 0]))
    scene.export(tmp_path / "two.glb")
    mesh = geo.load_mesh_file(tmp_path / "two.glb")
    assert mesh.is_watertight and len(mesh.split(only_watertight=False)) == 1
    assert mesh.volume == pytest.approx(1.75, rel=1e-9)


def test_missing_mesh_file_raises(tmp_path):
    with pytest.raises(geo.GeometryError, match="not found") as info:
        geo.load_mesh_file(tmp_path / "nope.stl")
    assert "nope.stl" in str(info.value)


def test_open_mesh_file_raises(tmp_path):
    box = trimesh.creation.box(extents=[1, 1, 1])
    box.update_faces(np.arange(1, len(box.faces)))
    box.export(tmp_path / "open.stl")
    with pytest.raises(geo.GeometryError, match=r"not watertight \(3 open edges\)"):
        geo.load_mesh_file(tmp_path / "open.stl")


def test_unreadable_mesh_file_raises_and_names_the_building(tmp_path):
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat nonsense\n")
    building = scenario([{"name": "scan", "shape": "mesh", "file": "junk.ply", "center": [0, 0, 0]}],
                        base_dir=tmp_path).buildings[0]
    with pytest.raises(geo.GeometryError, match="building 'scan'.*junk.ply") as info:
        geo.building_mesh(building, PANEL, tmp_path)
    assert info.value.buildings == ("scan",)


# ------------------------------------------------------------------ clearance

def brute_force_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Exact unsigned distance: closest point on every triangle, then the minimum."""
    n = len(mesh.faces)
    feet = triangle_closest_point(np.tile(mesh.triangles, (len(points), 1, 1)), np.repeat(points, n, axis=0))
    return np.linalg.norm(feet - np.repeat(points, n, axis=0), axis=1).reshape(len(points), n).min(axis=1)


def sample_points(mesh: trimesh.Trimesh, rng: np.random.Generator) -> np.ndarray:
    lo, hi = mesh.bounds
    uniform = rng.uniform(lo - 0.4, hi + 0.4, size=(300, 3))
    faces = rng.integers(0, len(mesh.faces), 100)
    near_faces = mesh.triangles_center[faces] + mesh.face_normals[faces] * rng.normal(0, 0.01, (100, 1))
    near_corners = mesh.vertices[rng.integers(0, len(mesh.vertices), 100)] + rng.normal(0, 0.01, (100, 3))
    return np.vstack([uniform, near_faces, near_corners])


@pytest.mark.parametrize("name", ["box", "torus"])
def test_clearance_matches_trimesh_signed_distance(meshes, name):
    mesh = meshes[name]
    points = sample_points(mesh, np.random.default_rng(3))
    d = geo.clearance(points, [mesh])
    reference = -trimesh.proximity.signed_distance(mesh, points)  # trimesh: positive inside
    assert (d < 0).sum() > 20 and (d > 0).sum() > 200
    np.testing.assert_array_equal(np.sign(d), np.sign(reference))
    outside = d > 0
    np.testing.assert_allclose(d[outside], reference[outside], rtol=0, atol=1e-9)
    # inside, trimesh's nearest-face search is approximate (errors up to 1e-7 m seen); brute force is exact
    np.testing.assert_allclose(np.abs(d), brute_force_distance(mesh, points), rtol=0, atol=1e-9)


def test_clearance_of_several_meshes_is_the_nearest_surface(meshes):
    box = meshes["box"].copy()
    ring = meshes["torus"].copy()
    ring.apply_translation([2.5, 0, 1])
    points = np.random.default_rng(5).uniform([-1, -1.5, -0.5], [3.5, 1.5, 2.5], size=(400, 3))
    both = geo.ClearanceField([box, ring])(points)
    each = np.stack([geo.clearance(points, [box]), geo.clearance(points, [ring])])
    np.testing.assert_allclose(both, each[np.argmin(np.abs(each), axis=0), np.arange(len(points))], atol=1e-12)
    assert ((both < 0) == (each < 0).any(axis=0)).all()


def test_clearance_in_chunks_equals_point_by_point(meshes):
    field = geo.ClearanceField([meshes["gate"]])
    points = np.random.default_rng(11).uniform([-1.5, -1.5, 0], [1.5, 1.5, 2.2], size=(4000, 3))
    many = field(points)  # more than one chunk of (points x triangles)
    one_by_one = np.array([field(p[None])[0] for p in points[::97]])
    np.testing.assert_allclose(many[::97], one_by_one, atol=1e-12)
    # a point in the opening is clear by half the opening width minus its offset
    assert field(np.array([[0.0, 0.1, 0.8]]))[0] == pytest.approx(0.6, abs=1e-12)
    # a point inside a post is inside by its distance to the nearest post face
    assert field(np.array([[0.0, 0.8, 0.8]]))[0] == pytest.approx(-0.1, abs=1e-12)


def test_clearance_without_buildings_is_infinite():
    assert geo.clearance([[0.0, 0.0, 1.0], [2.0, 0.0, 1.0]], []).tolist() == [math.inf, math.inf]


# ------------------------------------------------------------ grown (guidance) bodies

def test_grown_primitives_match_closed_forms():
    from pgflow_cli.scenario import Box, Cylinder, Gate, Torus

    m = 0.25
    box = geo.grown(Box(name="b", shape="box", size=(1.0, 0.6, 1.2), center=(0, 0, 0)), m)
    assert box.size == pytest.approx((1.5, 1.1, 1.45))
    cyl = geo.grown(Cylinder(name="c", shape="cylinder", radius=0.35, height=1.6, center=(0, 0, 0)), m)
    assert (cyl.radius, cyl.height) == pytest.approx((0.6, 1.85))
    gate = geo.grown(Gate(name="g", shape="gate", width=1.4, height=1.6, thickness=0.3, depth=0.4,
                               center=(0, 0, 0)), m)
    # the opening shrinks by the standoff on each side and under the lintel; the outside grows by it
    assert (gate.width, gate.height) == pytest.approx((0.9, 1.35))
    assert gate.width + 2 * gate.thickness == pytest.approx(1.4 + 2 * 0.3 + 2 * m)
    assert gate.height + gate.thickness == pytest.approx(1.6 + 0.3 + m)
    mesh = geo.building_mesh(gate, 0.25)
    assert mesh.is_watertight and mesh.volume > 0
    torus = Torus(name="t", shape="torus", major_radius=0.8, minor_radius=0.15, center=(0, 0, 1.5))
    assert geo.grown(torus, m).minor_radius == pytest.approx(0.4)


def test_grown_opening_that_closes_is_refused_naming_the_building():
    from pgflow_cli.scenario import Gate

    narrow = Gate(name="slot", shape="gate", width=0.4, height=1.6, thickness=0.3, depth=0.4, center=(0, 0, 0))
    with pytest.raises(geo.GeometryError, match="'slot'.*opening closes"):
        geo.grown(narrow, 0.25)


def test_nearest_direction_is_the_outward_gradient_of_the_distance():
    field = geo.ClearanceField([geo.box([1.0, 1.0, 1.0], 0.25)])
    points = np.array([[0.8, 0.1, 0.5], [0.4, 0.1, 0.5], [0.1, 0.1, 1.3], [0.9, 0.9, 1.2]])
    distance, outward = field.nearest(points)
    np.testing.assert_allclose(distance, [0.3, -0.1, 0.3, 0.6], atol=1e-12)  # box spans [-.5,.5]^2 x [0,1]
    np.testing.assert_allclose(outward[:3], [[1, 0, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(outward[3], np.array([2.0, 2.0, 1.0]) / 3.0, atol=1e-12)  # from the corner
