"""The compiled kernels (flow.compiled, numba) against the numpy code they stand in for, kernel by kernel."""

import sys

import numpy as np
import pytest

import pgflow_cli.flow
from pgflow_cli.bench import angle_deg, bench_scene
from pgflow_cli.flow import FAR_FIELD_FACTOR, QUADRATURE_FACTOR, HierarchicalSolver, PanelSolver, Panels
from pgflow_cli.flow import compiled, jit
from pgflow_cli.flow.batched import COMPILED_ROWS, PanelField, PointInfluence
from pgflow_cli.flow.jit import compiled_kernels
from pgflow_cli.flow.kernel import exact_kernel, panel_normal_influence
from pgflow_cli.guidance import Guidance, Onsets, command_velocity, stall_terms
from pgflow_cli.scenario import GuidanceConfig


@pytest.fixture(scope="module")
def scene():
    """Three buildings (632 panels) and twelve drones with goals."""
    return bench_scene(3, 12, seed=21)


@pytest.fixture(scope="module")
def solver(scene):
    return PanelSolver(scene.triangles, ground=True)


def _numpy(monkeypatch, call):
    """call() with every step in numpy (PGFLOW_JIT=off), then the environment as it was."""
    with monkeypatch.context() as patch:
        patch.setenv("PGFLOW_JIT", "off")
        assert compiled_kernels() is None
        return call()


def test_the_environment_switches_the_kernels_off(monkeypatch):
    monkeypatch.delenv("PGFLOW_JIT", raising=False)
    assert compiled_kernels() is compiled
    for value in ("off", "0", "false", "No"):
        monkeypatch.setenv("PGFLOW_JIT", value)
        assert compiled_kernels() is None
    monkeypatch.setenv("PGFLOW_JIT", "on")
    assert compiled_kernels() is compiled


def test_without_numba_every_step_runs_in_numpy(monkeypatch, scene, caplog):
    x, goals = scene.drones(3)
    expected = _numpy(monkeypatch, lambda: Guidance(scene.triangles, GuidanceConfig(solver="coupled"))
                      .commands(x, goals))
    monkeypatch.delenv("PGFLOW_JIT", raising=False)
    monkeypatch.setitem(sys.modules, "numba", None)              # import numba now raises ImportError
    monkeypatch.delitem(sys.modules, "pgflow_cli.flow.compiled")
    monkeypatch.delattr(pgflow_cli.flow, "compiled")
    jit.load_compiled.cache_clear()
    try:
        assert compiled_kernels() is None
        assert "unavailable" in caplog.text
        got = Guidance(scene.triangles, GuidanceConfig(solver="coupled")).commands(x, goals)
        np.testing.assert_array_equal(got, expected)
    finally:
        jit.load_compiled.cache_clear()
        monkeypatch.undo()
    assert compiled_kernels() is not None


def test_a_kernel_that_does_not_compile_leaves_numpy(monkeypatch, scene, caplog):
    def fails():
        raise RuntimeError("no code for this CPU")

    x, goals = scene.drones(3)
    expected = _numpy(monkeypatch, lambda: Guidance(scene.triangles, GuidanceConfig(solver="coupled"))
                      .commands(x, goals))
    monkeypatch.delenv("PGFLOW_JIT", raising=False)
    monkeypatch.setattr(compiled, "warm_up", fails)
    jit.load_compiled.cache_clear()
    try:
        got = Guidance(scene.triangles, GuidanceConfig(solver="coupled")).commands(x, goals)
        assert compiled_kernels() is None
        assert "no code for this CPU" in caplog.text
        np.testing.assert_array_equal(got, expected)
    finally:
        monkeypatch.undo()
        jit.load_compiled.cache_clear()
    assert compiled_kernels() is compiled


def test_exact_velocity_is_the_kernel_for_one_pair():
    # every branch: on the panel, by an edge, beyond a vertex, far (the atanh series), below the plane
    rng = np.random.default_rng(1)
    triangles = rng.normal(size=(40, 3, 3))
    panels = Panels.from_triangles(triangles)
    work = np.empty((9, 3))
    checked = 0
    for j in range(len(panels)):
        c, radius = panels.centroids[j], panels.radii[j]
        edge_middle = 0.5 * (triangles[j, 0] + triangles[j, 1])
        points = np.array([c, c + 0.3 * radius * panels.normals[j], edge_middle + 0.01 * radius * rng.normal(size=3),
                           c + 1e3 * radius * rng.normal(size=3), c - 2.0 * radius * panels.normals[j],
                           triangles[j, 0] + 0.1 * radius * rng.normal(size=3)])
        expected = exact_kernel(points.T, *panels.layout_at(np.full(len(points), j))).T
        for point, value in zip(points, expected):
            got = compiled.exact_velocity(point, j, *panels.layout, work)
            np.testing.assert_allclose(got, value, rtol=1e-12, atol=1e-15 * np.abs(value).max())
            checked += 1
    assert checked == 6 * len(panels)


def test_gauss_velocity_is_the_panel_field(monkeypatch, solver):
    rng = np.random.default_rng(2)
    field = PanelField(solver.panels, True, np.array([3.0, 1.5, 0.0]))
    pick = rng.integers(len(solver), size=COMPILED_ROWS)
    points = solver.centroids[pick] + rng.uniform(0.03, 3.0, size=(COMPILED_ROWS, 1)) * solver.normals[pick]
    points[:, 2] = np.abs(points[:, 2]) + 0.05
    sigma = rng.normal(size=(COMPILED_ROWS, len(solver))).astype(np.float32)
    expected = _numpy(monkeypatch, lambda: field.velocity(points, sigma))
    got = field.velocity(points, sigma)
    assert np.all(np.linalg.norm(got - expected, axis=1) <= 1e-5 * np.linalg.norm(expected, axis=1))
    with pytest.raises(ValueError, match="sigma"):          # the kernel reads unchecked: the wrapper checks
        field.velocity(points, sigma[:, :-1])
    # more points are split between threads, each part the same kernel: the same numbers, row by row
    many = np.concatenate([points] * 4)
    np.testing.assert_array_equal(field.velocity(many, np.concatenate([sigma] * 4)), np.concatenate([got] * 4))


@pytest.mark.parametrize("mirror_goals, ground", [(False, True), (True, True), (False, False)])
@pytest.mark.parametrize("with_vehicles", [True, False])
def test_right_hand_sides_are_the_point_influences(monkeypatch, scene, solver, mirror_goals, ground, with_vehicles):
    influence = PointInfluence(solver.centroids, solver.normals, np.array([3.0, 1.5, 0.0]))
    x, goals = scene.drones(5)
    strengths = -np.linalg.norm(x - goals, axis=1) ** 3
    vehicles = np.random.default_rng(3).uniform(0.0, 0.2, size=(5, 5)) if with_vehicles else None

    def rhs():
        return influence.right_hand_sides(goals, strengths, x, vehicles, mirror_goals=mirror_goals, ground=ground)

    expected = _numpy(monkeypatch, rhs)
    got = rhs()
    assert got.dtype == np.float32 and got.shape == expected.shape
    # the numpy path's float32 lifted distances carry about 1e-6 of |x|^2 (|x| about 5 m)
    assert np.abs(got - expected).max() <= 1e-4 * np.abs(expected).max()


def test_compressed_apply_is_the_hierarchical_program(monkeypatch, scene):
    tree = HierarchicalSolver(scene.triangles, ground=True, leaf=128)
    inverse = tree.inverse()
    rhs = np.random.default_rng(4).normal(size=(3, len(tree))).astype(np.float32)
    expected = _numpy(monkeypatch, lambda: inverse.apply(rhs))
    got = inverse.apply(rhs)
    assert np.abs(got - expected).max() <= 1e-6 * np.abs(expected).max()
    with pytest.raises(ValueError, match="rhs"):
        inverse.apply(rhs[:, :-1])
    exact = tree.solve_rhs(rhs[:, np.argsort(tree.order)].astype(float))[:, tree.order]
    assert np.abs(got - exact).max() <= 1e-5 * np.abs(exact).max()


def test_normal_influence_is_the_influence_matrix(solver):
    panels = solver.panels
    for sources in (panels, panels.mirrored()):
        expected = panel_normal_influence(panels, sources, FAR_FIELD_FACTOR)
        got = np.full_like(expected, 1.0)
        span = np.array([0, len(panels)], dtype=np.int64)
        arguments = (span, span, np.ascontiguousarray(panels.centroids.T), np.ascontiguousarray(panels.normals.T),
                     sources.gauss_layout, FAR_FIELD_FACTOR ** 2, QUADRATURE_FACTOR ** 2)
        compiled.normal_influence(*arguments, True, got, *sources.layout)            # added to the ones
        got -= 1.0
        # a pair on a tier boundary (regular meshes have many at exactly 3 radii) may take either rule
        ratio = np.linalg.norm(panels.centroids[:, None] - sources.centroids[None], axis=2) / sources.radii
        apart = (np.abs(ratio - QUADRATURE_FACTOR) > 1e-6) & (np.abs(ratio - FAR_FIELD_FACTOR) > 1e-6)
        assert np.count_nonzero(~apart) < 0.02 * got.size
        np.testing.assert_allclose(got[apart], expected[apart], rtol=1e-8, atol=1e-12)
        rows = np.array([5, 40], dtype=np.int64)                                     # a block of it, set
        columns = np.array([100, 160], dtype=np.int64)
        block = np.empty((35, 60))
        compiled.normal_influence(rows, columns, *arguments[2:], False, block, *sources.layout)
        np.testing.assert_allclose(block, got[5:40, 100:160], rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("ground", [True, False])
def test_vehicle_onsets_are_the_pairwise_sources(monkeypatch, ground):
    rng = np.random.default_rng(5)
    x = rng.uniform(-2.0, 2.0, size=(7, 3))
    x[:, 2] = rng.uniform(0.3, 2.0, size=7)
    x[3] = x[2] + [0.05, 0.0, 0.0]            # closer than contact: the strength is capped
    x[5] = x[4]                               # coincident: no flow between them
    config = GuidanceConfig(ground=ground)
    radii = rng.uniform(0.05, 0.12, size=7)
    expected = _numpy(monkeypatch, lambda: Onsets(x, x + 1.0, config, radii))
    got = Onsets(x, x + 1.0, config, radii)
    np.testing.assert_allclose(got.vehicles, expected.vehicles, rtol=1e-13)
    np.testing.assert_allclose(got.vehicle_flow, expected.vehicle_flow, rtol=1e-12, atol=1e-15)
    assert np.isfinite(got.vehicle_flow).all()


def test_the_command_law_halves_are_the_numpy_ones():
    rng = np.random.default_rng(6)
    x = rng.uniform(-3.0, 3.0, size=(9, 3))
    x[:, 2] = rng.uniform(0.0, 2.0, size=9)
    goals = x + rng.normal(size=(9, 3))
    goals[1] = x[1]                                   # at its goal
    goals[2] = x[2] + [0.0, 0.0, 1.5]                 # straight above: east is its left
    flow = rng.normal(size=(9, 3))
    flow[3] = 0.0                                     # a dead stall
    flow[4] = -(goals[4] - x[4])                      # straight away from the goal
    flow[5] = 1e-3 * (goals[5] - x[5])                # weak
    args = (x, goals, flow, 0.8, 0.3, np.cos(np.radians(100.0)))
    for got, expected in zip(compiled.stall(*args), stall_terms(*args)):
        np.testing.assert_allclose(got, expected, rtol=1e-14, atol=1e-15)
    stall = stall_terms(*args)[2]
    assert stall[1] == 0.0 and stall[3] == 1.0 and stall[4] == 1.0 and 0.0 < stall[5] <= 1.0
    distance = stall_terms(*args)[0]
    for got, expected in zip(compiled.command(x, flow, distance, 0.5, 0.4, 0.3),
                             command_velocity(x, flow, distance, 0.5, 0.4, 0.3)):
        np.testing.assert_allclose(got, expected, rtol=1e-14, atol=1e-15)


def test_the_guard_screen_is_the_box_and_hull_bounds(monkeypatch, scene):
    guidance = Guidance(scene.triangles, GuidanceConfig(solver="coupled"))
    rng = np.random.default_rng(7)
    solver = guidance.solver
    pick = rng.integers(len(solver), size=60)
    x = solver.centroids[pick] + rng.uniform(-0.1, 0.3, size=(60, 1)) * solver.normals[pick]
    for reach in (0.05, 0.2):
        expected = _numpy(monkeypatch, lambda: guidance._guard.nearest(x, reach))
        got = guidance._guard.nearest(x, reach)
        assert len(expected[0]) > 0
        np.testing.assert_array_equal(got[0], expected[0])                    # the same drones screened in
        np.testing.assert_allclose(got[1], expected[1], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(got[2], expected[2], rtol=1e-9, atol=1e-9)


def test_signed_distance_is_the_clearance_field():
    from pgflow_cli.geometry import ClearanceField, box, prism

    meshes = [box((2.0, 1.0, 3.0), 0.4), prism(6, 0.8, 2.0, 0.3)]
    meshes[1].apply_translation([3.0, 0.5, 0.0])
    field = ClearanceField(meshes)
    rng = np.random.default_rng(8)
    # inside, outside, near faces, edges and corners, and exactly on a vertex
    points = np.concatenate([rng.uniform([-2, -2, -1], [5, 3, 4], size=(300, 3)), meshes[0].vertices[:4] +
                             rng.normal(scale=0.02, size=(4, 3)), meshes[1].vertices[:1]])
    distance, outward = compiled.signed_distance(points, *field.kernel_arrays)
    expected_distance, expected_outward = field.nearest(points)
    assert np.any(expected_distance < 0.0) and np.any(expected_distance > 0.0)
    np.testing.assert_allclose(distance, expected_distance, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(outward, expected_outward, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("config", [
    GuidanceConfig(solver="coupled"),
    GuidanceConfig(solver="coupled", freestream=(0.3, -0.2, 0.0), mirror_goals=True),
    GuidanceConfig(solver="coupled", ground=False),
], ids=["defaults", "stream-mirrored-goals", "no-ground"])
def test_the_compiled_step_is_the_numpy_step(monkeypatch, scene, config):
    guidance = Guidance(scene.triangles, config)
    x, goals = scene.drones(12)
    for drones in (1, 3, 12):
        for interact in (True, False):                   # False: lone drones (streamlines), each its own goal
            expected_flow = _numpy(monkeypatch, lambda: guidance.flow(x[:drones], goals[:drones], interact=interact))
            flow = guidance.flow(x[:drones], goals[:drones], interact=interact)
            assert np.all(np.linalg.norm(flow - expected_flow, axis=1)
                          <= 2e-5 * np.linalg.norm(expected_flow, axis=1))
            expected = _numpy(monkeypatch, lambda: guidance.commands(x[:drones], goals[:drones], interact=interact))
            assert angle_deg(guidance.commands(x[:drones], goals[:drones], interact=interact), expected).max() <= 1e-3


@pytest.mark.parametrize("solver", ["coupled", "exact"])
def test_warm_up_compiles_the_types_a_step_uses(scene, solver):
    # a step after the warm-up compiles nothing more: no first-step stall in a loop (numba's cache warm or not)
    guidance = Guidance(scene.triangles, GuidanceConfig(solver=solver, exact_panels=1000),
                        drone_radii=np.full((3, 2), 0.1)[:, 0])            # radii given as a strided view
    kernels = [compiled.coupled_flow, compiled.stall, compiled.command, compiled.near_bodies,
               compiled.signed_distance, compiled.vehicle_onsets]
    before = [len(k.signatures) for k in kernels]
    x, goals = scene.drones(3)
    guidance.commands(x, goals)
    near_wall = guidance.solver.centroids[:3] + 0.02 * guidance.solver.normals[:3]      # inside the guard
    guidance.commands(near_wall, goals)
    assert [len(k.signatures) for k in kernels] == before


def test_in_threads_covers_every_row_once_and_raises_a_parts_error():
    import os
    import signal
    import threading

    from pgflow_cli.flow.jit import in_threads, thread_count

    seen, lock = [], threading.Lock()

    def record(first, last):
        with lock:
            seen.append((first, last, threading.current_thread().name))

    in_threads(100, record, 10)
    spans = sorted((first, last) for first, last, _ in seen)
    assert spans[0][0] == 0 and spans[-1][1] == 100 and all(a[1] == b[0] for a, b in zip(spans, spans[1:]))
    assert len(spans) == min(thread_count(), 10)
    seen.clear()
    in_threads(5, record, 10)                              # too few rows to split: one call, in this thread
    assert seen == [(0, 5, threading.current_thread().name)]

    def fail_late(first, last):
        if first > 0:
            raise ArithmeticError("part")

    if thread_count() > 1:
        with pytest.raises(ArithmeticError, match="part"):
            in_threads(100, fail_late, 10)
    # a part that splits its own rows again runs them itself: a worker waiting on the workers would hang
    inner = []
    in_threads(100, lambda first, last: in_threads(last - first, lambda a, b: inner.append(b - a), 10), 10)
    assert sum(inner) == 100
    # a forked child (the tests' fuzzer forks) starts workers of its own: the parent's do not exist there
    pid = os.fork()
    if pid == 0:
        signal.alarm(20)                                   # a hang ends the child, and fails the test
        done = []
        in_threads(100, lambda first, last: done.append(last - first), 10)
        os._exit(0 if sum(done) == 100 else 1)
    _, status = os.waitpid(pid, 0)
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0
