"""The fast per-step paths (flow.batched, the coupled and scale solvers) against the exact ones."""

import logging

import numpy as np
import pytest

from pgflow_cli.bench import ReferenceGuidance, angle_deg, bench_scene
from pgflow_cli.flow import PanelSolver, Panels, induced_velocity, point_source_normal_influence
from pgflow_cli.flow.batched import PanelField, PointInfluence, body_labels
from pgflow_cli.guidance import Guidance
from pgflow_cli.scenario import GuidanceConfig

log = logging.getLogger(__name__)

COUPLED = GuidanceConfig(solver="coupled")
SCALE = GuidanceConfig(solver="scale")


@pytest.fixture(params=["on", "off"], ids=["compiled", "numpy"])
def jit(request, monkeypatch):
    """Both per-step paths: flow.compiled's kernels (up to COMPILED_ROWS vehicles) and numpy's."""
    monkeypatch.setenv("PGFLOW_JIT", request.param)
    return request.param


@pytest.fixture(scope="module")
def three_buildings():
    """A block, a tower and a block 3 m apart, 632 panels once the ground faces are dropped."""
    return bench_scene(3, 12, seed=1)


# ------------------------------------------------------------------ pieces

def test_body_labels_follow_the_buildings(three_buildings):
    triangles = three_buildings.triangles
    labels = body_labels(triangles)
    assert labels.max() + 1 == 3
    corners = [triangles[labels == b].reshape(-1, 3)[:, :2] for b in range(3)]
    centres = np.array([(c.min(axis=0) + c.max(axis=0)) / 2 for c in corners])     # symmetric shapes
    np.testing.assert_allclose(np.sort(centres, axis=0), np.sort(three_buildings.centers, axis=0), atol=1e-9)


def test_point_influence_is_the_normal_velocity_of_unit_sources(three_buildings):
    solver = PanelSolver(three_buildings.triangles, ground=True)
    sources = three_buildings.positions
    origin = np.array([3.0, 1.5, 0.0])
    got = PointInfluence(solver.centroids, solver.normals, origin)(sources)
    expected = point_source_normal_influence(solver.centroids, solver.normals, sources).T
    assert np.abs(got - expected).max() <= 1e-5 * np.abs(expected).max()


def _points_around(triangles, count, rng):
    """Points at 0.02 to 2 m from random panel centroids, on the outward side."""
    panels = Panels.from_triangles(triangles)
    pick = rng.integers(len(panels), size=count)
    offset = rng.uniform(0.02, 2.0, size=count)[:, None] * panels.normals[pick]
    return panels.centroids[pick] + offset + rng.normal(scale=0.05, size=(count, 3))


def test_panel_field_matches_the_exact_kernel(three_buildings, monkeypatch):
    rng = np.random.default_rng(3)
    solver = PanelSolver(three_buildings.triangles, ground=True, far_factor=None)
    points = _points_around(solver.triangles, 60, rng)
    points[:, 2] = np.abs(points[:, 2])
    # one sign, so that the bound is per panel (0.21 % at 3 radii for Gauss points) without cancellation
    sigma = rng.uniform(0.1, 1.0, size=(len(points), len(solver)))
    exact = solver.velocity(points, sigma)
    field = PanelField(solver.panels, True, np.array([3.0, 1.5, 0.0]))
    got = field.velocity(points, sigma.astype(np.float32))
    error = np.linalg.norm(got - exact, axis=1) / np.linalg.norm(exact, axis=1)
    log.info("Gauss-point field: worst relative error %.1e", error.max())
    assert error.max() <= 1e-3
    # far away every panel as one point source: within 0.5 % of each panel's own velocity
    far = np.array([[30.0, 1.0, 1.0], [-20.0, -25.0, 4.0]])
    share = np.abs(rng.normal(size=(2, len(solver)))).astype(np.float32)
    assert np.all(np.linalg.norm(far - solver.centroids[:, None], axis=2) > field.far_distance)
    exact_far = solver.velocity(far, share.astype(float))
    got_far = field.velocity(far, share, far=True)
    assert np.all(np.linalg.norm(got_far - exact_far, axis=1) <= 5e-3 * np.linalg.norm(exact_far, axis=1))
    # the bulk near-pair correction gives the same as the per-call one (numpy's, not the compiled kernel)
    apart, pairs = field.velocity_apart(points, sigma.astype(np.float32))
    assert len(pairs.rows) > 0
    with monkeypatch.context() as patch:
        patch.setenv("PGFLOW_JIT", "off")
        in_numpy = field.velocity(points, sigma.astype(np.float32))
    np.testing.assert_allclose(apart + pairs.correction(len(points)), in_numpy, rtol=1e-12, atol=1e-15)
    # the compiled kernel (60 points: split between threads) gives the same to float32 round-off
    np.testing.assert_allclose(got, in_numpy, rtol=0, atol=1e-5 * np.abs(in_numpy).max())


@pytest.mark.parametrize("jit", ["off", "on"])
def test_panel_field_is_exact_close_to_the_walls(three_buildings, jit, monkeypatch):
    # drones hug the grown walls: 1 to 5 cm off a panel's Gauss point, with the densities of a real solve
    # (both signs), where the near panels' terms are large and cancel; their float32 distances, 4 m from
    # the shift's origin, had put 1 % errors there (a 75 degree command error in paper_s3_city)
    monkeypatch.setenv("PGFLOW_JIT", jit)
    rng = np.random.default_rng(7)
    solver = PanelSolver(three_buildings.triangles, ground=True, far_factor=None)
    panels = solver.panels
    pick = rng.integers(len(panels), size=12)
    points = panels.gauss_points[pick, 0] + rng.uniform(0.01, 0.05, size=(12, 1)) * panels.normals[pick]
    points = points[points[:, 2] > 0.05]
    onset = np.zeros((len(points), len(solver), 3))
    onset[..., 0] = 1.0
    sigma = solver.solve(onset) + 0.3 * rng.normal(size=(len(points), len(solver)))
    exact = solver.velocity(points, sigma)
    got = PanelField(panels, True, np.array([-3.0, -3.0, 0.0])).velocity(points, sigma.astype(np.float32))
    error = np.linalg.norm(got - exact, axis=1) / np.linalg.norm(exact, axis=1)
    log.info("Gauss-point field at the walls (jit %s): worst relative error %.1e", jit, error.max())
    assert error.max() <= 1e-3                            # measured 5.4e-4 (the Gauss points of the others)


def test_far_field_kernel_is_consistent_with_induced_velocity(three_buildings):
    # the flow package's own hybrid evaluation and the batched one agree on one shared density
    solver = PanelSolver(three_buildings.triangles, ground=False)
    rng = np.random.default_rng(4)
    points = _points_around(solver.triangles, 20, rng)
    sigma = rng.normal(size=len(solver))
    exact = induced_velocity(points, solver.panels, sigma, far_factor=None)
    field = PanelField(solver.panels, False, np.zeros(3))
    got = field.velocity(points, np.broadcast_to(sigma, (len(points), len(solver))).astype(np.float32))
    assert np.all(np.linalg.norm(got - exact, axis=1) <= 1e-3 * np.linalg.norm(exact, axis=1))


# ----------------------------------------------------------------- solvers

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_coupled_commands_are_within_a_hundredth_of_a_degree_of_the_reference(seed, jit):
    scene = bench_scene(3, 10, seed=seed)
    x, goals = scene.drones(10)
    guidance = Guidance(scene.triangles, COUPLED)
    assert guidance.method == "coupled"
    reference = ReferenceGuidance(guidance)
    expected = guidance.commands_from_flow(x, goals, reference.flow(x, goals))
    angles = angle_deg(guidance.commands(x, goals), expected)
    log.info("coupled vs reference (seed %d, jit %s): max %.2e deg", seed, jit, angles.max())
    assert angles.max() <= 0.01                           # measured 6e-4 to 1.1e-3


@pytest.mark.parametrize("config", [
    GuidanceConfig(solver="coupled", freestream=(0.3, -0.2, 0.0), mirror_goals=True),
    GuidanceConfig(solver="coupled", ground=False),
], ids=["stream-mirrored-goals", "no-ground"])
def test_coupled_flow_follows_every_onset_option(config, jit):
    scene = bench_scene(3, 8, seed=5)
    x, goals = scene.drones(8)
    guidance = Guidance(scene.triangles, config)
    reference = ReferenceGuidance(guidance)
    angles = angle_deg(guidance.flow(x, goals), reference.flow(x, goals))
    assert angles.max() <= 0.01


def test_exact_solver_is_the_reference_to_round_off():
    scene = bench_scene(2, 6, seed=6)
    x, goals = scene.drones(6)
    config = GuidanceConfig(solver="exact", freestream=(0.1, 0.2, 0.0))
    guidance = Guidance(scene.triangles, config)
    reference = ReferenceGuidance(guidance)
    np.testing.assert_allclose(guidance.flow(x, goals), reference.flow(x, goals), rtol=1e-10, atol=1e-13)


def test_lone_vehicles_sharing_a_goal_are_solved_per_goal():
    # the streamline path (interact=False, one goal for all) equals the per-vehicle solve
    scene = bench_scene(2, 30, seed=7)
    guidance = Guidance(scene.triangles, COUPLED)
    goal = np.broadcast_to(scene.goals[0], scene.positions.shape)
    shared = guidance.flow(scene.positions, goal, interact=False)
    alone = np.array([guidance.flow(p[None], g[None], interact=False)[0] for p, g in zip(scene.positions, goal)])
    assert np.abs(shared - alone).max() <= 1e-5 * np.abs(alone).max()


@pytest.fixture(scope="module")
def city():
    """Eight buildings on a 3 x 3 grid, 40 drones: the coupled solve is the yardstick of the scale mode."""
    scene = bench_scene(8, 40, seed=8)
    return scene, Guidance(scene.triangles, COUPLED)


@pytest.mark.parametrize("config", [GuidanceConfig(solver="scale", scale_radius=2.0, goal_radius=3.0), SCALE],
                         ids=["2m", "defaults"])
def test_scale_mode_is_within_a_degree_of_the_coupled_solve(city, config):
    scene, coupled = city
    x, goals = scene.drones(40)
    scale = Guidance(scene.triangles, config)
    assert scale.method == "scale" and scale.solver is None
    np.testing.assert_array_equal(scale.triangles, coupled.triangles)
    angles = angle_deg(scale.commands(x, goals), coupled.commands(x, goals))
    log.info("scale mode (radius %.1f m) vs coupled: max %.3f mean %.3f deg", config.scale_radius, angles.max(),
             angles.mean())
    assert angles.max() <= 1.0                            # measured 0.32 (2 m) and 0.33 (defaults)


def test_scale_mode_with_one_cluster_is_the_coupled_solve(city):
    # a gap larger than the spacing puts every building into one cluster: the coupled solve itself
    scene, coupled = city
    x, goals = scene.drones(40)
    merged = Guidance(scene.triangles, GuidanceConfig(solver="scale", cluster_gap=5.0, scale_radius=50.0))
    assert len(merged._response.clusters) == 1
    angles = angle_deg(merged.commands(x, goals), coupled.commands(x, goals))
    # the same solve, but the scale mode's far panels as centroid sources (SCALE_FAR_FACTOR) and its
    # vehicle pairs in float32: measured 0.022 degree
    assert angles.max() <= 0.05


@pytest.mark.parametrize("drones", [3, 20])
@pytest.mark.parametrize("config", [COUPLED, SCALE], ids=["coupled", "scale"])
def test_fast_paths_are_deterministic(config, drones, jit):
    scene = bench_scene(4, 20, seed=9)
    x, goals = scene.drones(drones)
    first = Guidance(scene.triangles, config)
    second = Guidance(scene.triangles.copy(), config)
    expected = first.commands(x, goals)
    for guidance in (first, second, first):
        np.testing.assert_array_equal(guidance.commands(x, goals), expected)


def test_auto_picks_the_solver_by_panel_count():
    scene = bench_scene(3, 2, seed=10)                  # 632 panels
    assert Guidance(scene.triangles, GuidanceConfig()).method == "coupled"
    assert Guidance(scene.triangles, GuidanceConfig(exact_panels=1000)).method == "exact"
    assert Guidance(scene.triangles, GuidanceConfig(scale_panels=600)).method == "scale"


def test_blas_threads_left_alone_gives_the_same_commands():
    scene = bench_scene(2, 5, seed=11)
    x, goals = scene.drones(5)
    capped = Guidance(scene.triangles, COUPLED).commands(x, goals)
    free = Guidance(scene.triangles, GuidanceConfig(solver="coupled", blas_threads=None)).commands(x, goals)
    assert angle_deg(capped, free).max() <= 1e-4


@pytest.mark.parametrize("solver", ["exact", "coupled", "scale"])
def test_no_vehicles_give_no_commands(solver):
    scene = bench_scene(2, 1, seed=12)
    guidance = Guidance(scene.triangles, GuidanceConfig(solver=solver))
    assert guidance.commands(np.zeros((0, 3)), np.zeros((0, 3))).shape == (0, 3)
    assert guidance.flow(np.zeros((0, 3)), np.zeros((0, 3)), interact=False).shape == (0, 3)
