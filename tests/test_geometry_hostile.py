"""Degenerate and oversized geometry (issue 14): refused in one located line before any large allocation.

Each of these scenes once took minutes or tens of GiB (a millimetre panel on a box, a 1 µm gate, a box
larger than the arena, a mesh scaled a thousandfold, a 100 m standoff); now the panel budget
(pgflow_cli.geometry.budget) refuses them from the shapes' coarse solids, before meshing.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import trimesh
from typer.testing import CliRunner

from pgflow_cli.cli import app
from pgflow_cli.geometry.budget import MAX_GUIDANCE_PANELS, MAX_MESH_PANELS, PANELS_PER_AREA, estimate
from pgflow_cli.geometry.files import MAX_FILE_TRIANGLES, THICKNESS_RAYS, load_mesh_file, mesh_file
from pgflow_cli.scenario import Box, Cylinder, Gate, Torus, load_scene

HEAD = """\
name: t
arena: {bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]}
guidance: {panel_size: PANEL}
drones:
  - {name: red, start: [-3, -3, 1], goals: [[3, -3, 1]]}
buildings:
"""

runner = CliRunner()


def _scene(tmp_path: Path, building: str, panel: float = 0.25, extra: str = "") -> Path:
    path = tmp_path / "s.yaml"
    path.write_text(HEAD.replace("PANEL", str(panel)) + f"  - {building}\n" + extra, encoding="utf-8")
    return path


def _refused(path: Path) -> str:
    result = runner.invoke(app, ["check", str(path)])
    assert result.exit_code == 2, result.output
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr[:2000]
    return lines[0]


@pytest.mark.parametrize("building, panel, words", [
    ("{name: b, shape: box, size: [1, 1, 2], center: [0, 2, 0]}", 0.001,
     ["buildings[0]: building 'b': about 30,000,000 panels for the buildings' meshes", f"{MAX_MESH_PANELS:,}",
      "raise guidance.panel_size"]),
    ("{name: b, shape: box, size: [100, 100, 3], center: [0, 2, 0]}", 0.25,
     ["about 1,017,600 panels for the buildings' meshes"]),
    ("{name: g, shape: gate, width: 1, height: 1, thickness: 0.001, depth: 0.4, center: [0, 2, 0]}", 0.25,
     ["its thinnest wall (0.001 m) sets the panel size: thicken it or raise guidance.panel_size"]),
    ("{name: r, shape: torus, major_radius: 0.9, minor_radius: 0.001, center: [0, 2, 1.5]}", 0.25,
     ["panels for the buildings' meshes, over the limit of", "raise guidance.panel_size"]),
])
def test_a_scene_over_the_panel_budget_is_one_line(tmp_path, building, panel, words):
    line = _refused(_scene(tmp_path, building, panel))
    for word in words:
        assert word in line, line


def test_the_grown_bodies_have_their_own_budget(tmp_path):
    path = _scene(tmp_path, "{name: b, shape: box, size: [1, 1, 2], center: [0, 2, 0]}",
                  extra="guidance_extra: 0\n".replace("guidance_extra: 0\n", ""))
    text = path.read_text().replace("{panel_size: 0.25}", "{panel_size: 0.25, standoff_margin: 100, flow_panel_size: 0.25}")
    path.write_text(text)
    line = _refused(path)
    assert "panels for guidance" in line and f"{MAX_GUIDANCE_PANELS:,}" in line and "flow_panel_size" in line, line
    # the automatic size is never coarser than the scene's panel_size either (geometry.resolution): refused alike
    path.write_text(text.replace(", flow_panel_size: 0.25", ""))
    line = _refused(path)
    assert "panels for guidance" in line and "flow_panel_size" in line, line


def test_the_estimate_brackets_what_meshing_gives():
    # the budget's premise: estimate / actual stays within its slack of two, shape by shape
    for building in (Box(name="b", shape="box", size=(1, 1, 2), center=(0, 0, 0)),
                     Cylinder(name="c", shape="cylinder", radius=0.5, height=2, center=(0, 0, 0)),
                     Gate(name="g", shape="gate", width=1.4, height=1.6, thickness=0.3, depth=0.4, center=(0, 0, 0)),
                     Torus(name="t", shape="torus", major_radius=0.9, minor_radius=0.15, center=(0, 0, 1.5))):
        from pgflow_cli.geometry import building_mesh

        actual = len(building_mesh(building, 0.1).faces)
        estimated, panel = estimate(building, 0.1, Path("."))
        assert panel == pytest.approx(0.1)
        assert 0.5 <= estimated / actual <= 2.0, (building.shape, estimated, actual, PANELS_PER_AREA)


# ---------------------------------------------------------------- mesh files

def _cube_file(tmp_path: Path, name: str = "cube.stl") -> Path:
    path = tmp_path / name
    trimesh.creation.box(extents=(1, 1, 1)).export(path)
    return path


def test_a_mesh_scaled_past_the_budget_is_refused_before_meshing(tmp_path):
    _cube_file(tmp_path)
    line = _refused(_scene(tmp_path, "{name: m, shape: mesh, file: cube.stl, scale: 1000, center: [0, 2, 0]}"))
    assert "building 'm': about" in line and "raise guidance.panel_size" in line, line


def test_garbage_mesh_files_name_the_real_cause(tmp_path):
    (tmp_path / "junk.stl").write_bytes(bytes(range(256)) * 12)
    line = _refused(_scene(tmp_path, "{name: m, shape: mesh, file: junk.stl, center: [0, 2, 0]}"))
    assert line.endswith("junk.stl: not a valid STL file (neither a binary mesh nor UTF-8 text)"), line
    assert "charset_normalizer" not in line


def test_a_mesh_file_name_too_long_for_the_file_system(tmp_path):
    name = "m" * 300 + ".stl"
    line = _refused(_scene(tmp_path, f"{{name: m, shape: mesh, file: {name}, center: [0, 2, 0]}}"))
    assert "buildings[0].file:" in line and "cannot read it: File name too long" in line, line


def test_a_mesh_file_with_too_many_triangles_is_refused(tmp_path):
    path = tmp_path / "dense.stl"
    trimesh.creation.icosphere(subdivisions=7).export(path)   # 327 680 triangles
    with pytest.raises(ValueError, match=f"over the limit of {MAX_FILE_TRIANGLES:,}: decimate it"):
        load_mesh_file(path)


def test_the_wall_thickness_of_a_dense_file_comes_from_a_sample_of_its_faces(tmp_path):
    path = tmp_path / "ball.stl"
    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.5)     # 5120 faces > THICKNESS_RAYS
    assert len(ball.faces) > 2 * THICKNESS_RAYS
    ball.export(path)
    building = load_scene(_scene(tmp_path, "{name: m, shape: mesh, file: ball.stl, center: [0, 2, 0]}",
                                 panel=0.3)).scenario.buildings[0]
    _, thickness = mesh_file(building, tmp_path)
    assert thickness == pytest.approx(1.0, rel=0.01)     # the diameter


def test_a_building_below_the_ground_is_refused_when_the_ground_is_a_wall(tmp_path):
    # found by the fuzzer: check's table of the grown bodies raised from the image solver (exit 70)
    line = _refused(_scene(tmp_path, "{name: b, shape: box, size: [1, 1, 2], center: [0, 2, -1]}"))
    assert line.endswith("buildings[0].center: building 'b' reaches z = -1 m, below the ground (z = 0), which is "
                         "a wall when guidance.ground is on: raise it or set ground: false"), line
    path = _scene(tmp_path, "{name: b, shape: box, size: [1, 1, 2], center: [0, 2, -1]}")
    path.write_text(path.read_text().replace("{panel_size: 0.25}", "{panel_size: 0.25, ground: false}"))
    assert runner.invoke(app, ["check", str(path)]).exit_code == 0
