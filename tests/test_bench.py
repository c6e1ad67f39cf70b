"""`pgflow bench`: its scenes, its reference implementation and its report, on tiny cases."""

import json

import numpy as np
import pytest
from rich.console import Console

from pgflow_cli.bench import (BLOCK_SIZE_M, CLEARANCE_M, FLIGHT_BAND_M, FULL_PLAN, PITCH_M, QUICK_PLAN, TOWER_SHAPE,
                              BenchPlan, ReferenceGuidance, angle_deg, bench_scene, gemm_gflops, grid_centers,
                              run_bench)
from pgflow_cli.cli.render import bench_tables, ms_cell
from pgflow_cli.flow import PanelSolver, point_source_velocity, source_triangle_velocity
from pgflow_cli.guidance import Guidance
from pgflow_cli.scenario import GuidanceConfig


def test_scenes_are_deterministic_and_nested():
    small, large = bench_scene(3, 5, seed=4), bench_scene(3, 40, seed=4)
    again = bench_scene(3, 5, seed=4)
    np.testing.assert_array_equal(small.triangles, again.triangles)
    np.testing.assert_array_equal(small.positions, again.positions)
    # the first drones of a bigger scene are the drones of a smaller one
    np.testing.assert_array_equal(large.positions[:5], small.positions)
    np.testing.assert_array_equal(large.goals[:5], small.goals)
    assert not np.array_equal(bench_scene(3, 5, seed=5).positions, small.positions)


def test_buildings_have_about_200_panels_on_a_grid_and_drones_are_free():
    scene = bench_scene(10, 200)
    np.testing.assert_array_equal(scene.centers, grid_centers(10))
    assert np.all(np.diff(np.unique(scene.centers[:, 0])) == PITCH_M)
    panels = len(PanelSolver(scene.triangles, ground=True))
    assert 2000 <= panels <= 2200 and panels / 10 == pytest.approx(200, rel=0.1)     # 2030
    block = np.arange(10) % 2 == 0                        # blocks and towers alternate
    bound = np.where(block, np.hypot(*BLOCK_SIZE_M[:2]) / 2, TOWER_SHAPE[1])
    height = np.where(block, BLOCK_SIZE_M[2], TOWER_SHAPE[2])
    for points in (scene.positions, scene.goals):
        horizontal = np.linalg.norm(points[:, None, :2] - scene.centers[None], axis=2)
        clear = (horizontal >= bound + CLEARANCE_M) | (points[:, None, 2] >= height + CLEARANCE_M)
        assert clear.all()
        assert FLIGHT_BAND_M[0] <= points[:, 2].min() and points[:, 2].max() <= FLIGHT_BAND_M[1]


@pytest.mark.parametrize("config", [
    GuidanceConfig(solver="exact"),
    GuidanceConfig(solver="exact", freestream=(0.2, -0.1, 0.0), mirror_goals=True),
    GuidanceConfig(solver="exact", ground=False),
], ids=["ground", "stream-mirrored-goals", "no-ground"])
def test_reference_equals_the_exact_guidance_flow(config):
    scene = bench_scene(2, 5, seed=2)
    x, goals = scene.drones(5)
    guidance = Guidance(scene.triangles, config, np.array([0.15, 0.2, 0.15, 0.1, 0.15]))
    reference = ReferenceGuidance(guidance, np.array([0.15, 0.2, 0.15, 0.1, 0.15]))
    np.testing.assert_allclose(reference.flow(x, goals), guidance.flow(x, goals), rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(reference.flow(x, goals, [3, 1]), guidance.flow(x, goals)[[3, 1]],
                               rtol=1e-10, atol=1e-13)


def test_reference_matrix_is_the_exact_influence_matrix():
    # a_ij = v_j(c_i) . n_i with the image of panel j added, a_ii = 1/2 plus its image's part
    scene = bench_scene(1, 1)
    reference = ReferenceGuidance(Guidance(scene.triangles, GuidanceConfig(solver="exact")))
    panels = reference.panels
    n = len(panels)
    i, j = 7, 31
    images = panels[:, ::-1] * np.array([1.0, 1.0, -1.0])
    v = source_triangle_velocity(reference.centroids[[i]], np.stack([panels[j], images[j], images[i]]))[0]
    assert reference.matrix[i, j] == pytest.approx((v[0] + v[1]) @ reference.normals[i], rel=1e-12)
    assert reference.matrix[i, i] == pytest.approx(0.5 + v[2] @ reference.normals[i], rel=1e-12)
    assert reference.matrix.shape == (n, n)


def test_reference_has_zero_normal_flow_on_the_panels():
    scene = bench_scene(1, 3, seed=3)
    x, goals = scene.drones(3)
    guidance = Guidance(scene.triangles, GuidanceConfig(solver="exact", ground=False))
    reference = ReferenceGuidance(guidance)
    # drone 0's onset: its goal's sink and the other drones' sources
    d = np.linalg.norm(x[0] - goals[0])
    onset = (point_source_velocity(reference.centroids, goals[:1], np.array([-d ** 3]))
             + point_source_velocity(reference.centroids, x[1:], 1.0 / np.linalg.norm(x[1:] - x[0], axis=1) ** 3))
    rhs = -np.einsum("nd,nd->n", onset, reference.normals)
    sigma = np.linalg.solve(reference.matrix, rhs)
    assert np.abs(reference.matrix @ sigma - rhs).max() <= 1e-12 * np.abs(rhs).max()


def test_angles_between_commands():
    a = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    b = np.array([[0.0, 3.0, 0.0], [0.0, -1.0, 0.0], [1.0, 1.0, 1e-8], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(angle_deg(a, b), [90.0, 180.0, np.degrees(1e-8 / np.sqrt(2)), 0.0], rtol=1e-9)


def test_gemm_rate_is_measured():
    rate = gemm_gflops(64, 64, 64, repeats=3)
    assert np.isfinite(rate) and rate > 0.01


@pytest.fixture(scope="module")
def tiny_report():
    return run_bench(quick=True, cases=[(1, 1), (3, 1), (3, 2)], scale=[(6, 4)], scale_errors=[(6, 2), (5, 3)],
                     gemm_size=64)


def test_bench_runs_tiny_cases(tiny_report):
    report = tiny_report
    assert [(r.drones, r.buildings) for r in report.cases] == [(1, 1), (3, 1), (3, 2)]
    one = bench_scene(1, 1)
    for r in report.cases:
        assert r.panels == len(Guidance(bench_scene(r.buildings, 1).triangles).triangles)
        assert r.solver == "coupled" and r.reference_drones >= 1
        assert r.max_angle_deg <= 0.01
        assert 0 < r.median_s <= r.p95_s and r.speedup > 0 and r.gemm_gflops > 0
        assert r.step_gflops == pytest.approx(2 * r.drones * r.panels ** 2 / r.median_s / 1e9)
    assert report.cases[0].panels == len(Guidance(one.triangles).triangles)
    scale = report.scale[0]
    assert (scale.drones, scale.buildings) == (6, 4) and scale.panels == 812
    assert scale.rate_hz == pytest.approx(1.0 / scale.median_s)
    assert [(e.drones, e.buildings) for e in report.scale_errors] == [(6, 2), (5, 3)]
    assert report.scale_errors[0].panels == report.cases[2].panels             # the 2-building scene
    assert all(0.0 <= e.mean_angle_deg <= e.max_angle_deg <= 1.0 for e in report.scale_errors)
    assert report.gemm_f32_gflops > 0 and report.gemm_f64_gflops > 0
    assert {r.repeats for r in report.cases} == {QUICK_PLAN.repeats} and report.gemm_size == 64


def test_quick_plan_does_a_fraction_of_the_full_work():
    quick, full = QUICK_PLAN, FULL_PLAN
    assert set(quick.cases) < set(full.cases) and len(quick.cases) <= len(full.cases) // 2
    assert {b for _, b in quick.cases} == {min(b for _, b in full.cases), max(b for _, b in full.cases)}
    assert quick.repeats <= 5 < full.repeats and quick.reference_budget_s <= 0.5
    assert quick.gemm_size <= full.gemm_size // 2 and quick.gemm_repeats <= 3
    assert len(quick.scale_errors) == 1 and max(b for _, b in quick.scale) <= max(b for _, b in full.scale) // 4


def test_quick_runs_the_quick_plan(monkeypatch):
    tiny = BenchPlan(cases=((2, 1),), scale=(), scale_errors=(), repeats=2, reference_budget_s=0.01, gemm_size=16,
                     gemm_repeats=1)
    monkeypatch.setattr("pgflow_cli.bench.QUICK_PLAN", tiny)
    report = run_bench(quick=True)
    assert [(r.drones, r.buildings, r.repeats) for r in report.cases] == [(2, 1, 2)]
    assert report.quick and report.gemm_size == 16 and report.scale == () and report.scale_errors == ()


def test_bench_report_renders_as_tables_and_json(tiny_report):
    console = Console(record=True, width=200)
    for table in bench_tables(tiny_report):
        console.print(table)
    text = console.export_text()
    for r in tiny_report.cases:
        assert f" {ms_cell(r.median_s)} " in text and str(r.panels) in text
    assert "scale mode" in text and f"{tiny_report.scale_errors[1].max_angle_deg:.3f}" in text
    data = json.loads(json.dumps(tiny_report.as_dict()))
    assert data["cases"][2]["buildings"] == 2 and data["scale"][0]["drones"] == 6


def test_setup_bench_times_a_block_refuses_past_the_limit_and_renders():
    from pgflow_cli.bench_setup import run_setup_bench
    from pgflow_cli.cli.render import setup_table
    from pgflow_cli.geometry.budget import MAX_GUIDANCE_PANELS

    report = run_setup_bench(targets=(300, 2 * MAX_GUIDANCE_PANELS), city=False)
    small, large = report.results
    assert 200 < small.panels < 500 and small.method in ("exact", "coupled")
    assert small.cold_s > 0 and small.reference_s > 0 and small.peak_mib > 0.1
    assert large.panels > MAX_GUIDANCE_PANELS and large.cold_s is None and "MAX_GUIDANCE_PANELS" in large.refused
    assert len(report.load) == 3 and report.as_dict()["results"][1]["refused"] == large.refused
    assert setup_table(report).row_count == 2
