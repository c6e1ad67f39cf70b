"""The panel solver against analytic potential flow, and the ground as a wall."""

import logging

import numpy as np
import pytest
import trimesh

from pgflow_cli.flow import PanelSolver, point_source_normal_influence, point_source_velocity

log = logging.getLogger(__name__)

U = np.array([1.0, 0.0, 0.0])


def sphere_flow(x, radius=1.0):
    """Uniform flow U past a sphere: U + (U R^3 / 2)(U - 3 (U.r^) r^) / r^3 (per unit |U|)."""
    r = np.linalg.norm(x, axis=1, keepdims=True)
    unit = x / r
    return U + 0.5 * radius ** 3 * (U - 3.0 * (unit @ U)[:, None] * unit) / r ** 3


def _sphere_errors(subdivisions):
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    solver = PanelSolver(mesh.triangles)
    sigma = solver.solve(np.broadcast_to(U, (len(solver), 3)))
    surface = solver.surface_velocity(sigma) + U
    direction = solver.centroids / np.linalg.norm(solver.centroids, axis=1, keepdims=True)
    sin_theta = np.sqrt(1.0 - (direction @ U) ** 2)
    surface_error = np.abs(np.linalg.norm(surface, axis=1) - 1.5 * sin_theta).max()
    probes = np.random.default_rng(0).normal(size=(400, 3))
    probes *= 1.5 / np.linalg.norm(probes, axis=1, keepdims=True)
    field_error = np.linalg.norm(solver.velocity(probes, sigma) + U - sphere_flow(probes), axis=1).max()
    normal_flow = np.abs(np.einsum("nd,nd->n", surface, solver.normals)).max()
    log.info("sphere %d faces: surface speed error %.4f U, field error at r=1.5 %.4f U, "
             "normal flow %.1e U", len(mesh.faces), surface_error, field_error, normal_flow)
    return solver, surface_error, field_error, normal_flow


@pytest.fixture(scope="module")
def sphere_1280():
    return _sphere_errors(3)


def test_sphere_in_uniform_flow(sphere_1280):
    solver, surface_error, field_error, normal_flow = sphere_1280
    assert len(solver) == 1280
    assert surface_error <= 0.01        # measured 0.0067
    assert field_error <= 0.01          # measured 0.0073
    assert normal_flow <= 1e-10


def test_closed_outward_meshes_are_well_conditioned():
    # DESIGN: cond(A) ~ 2 for a sphere, up to ~ 3.5 for a cube; no regularization needed
    sphere = trimesh.creation.icosphere(subdivisions=2)
    cube = trimesh.creation.box(extents=[1.0, 1.0, 1.0]).subdivide().subdivide()
    assert np.linalg.cond(PanelSolver(sphere.triangles).matrix) == pytest.approx(2.0, abs=0.1)  # 1.95
    assert 2.0 < np.linalg.cond(PanelSolver(cube.triangles).matrix) < 4.0                      # 2.89


def test_sphere_errors_shrink_with_refinement(sphere_1280):
    _, surface_coarse, field_coarse, _ = sphere_1280
    _, surface_fine, field_fine, normal_flow = _sphere_errors(4)
    assert surface_fine < 0.7 * surface_coarse     # measured 0.0037 vs 0.0067
    assert field_fine < 0.7 * field_coarse         # measured 0.0044 vs 0.0073
    assert normal_flow <= 1e-10


def test_far_field_assembly_stays_close_to_exact(sphere_1280):
    solver = sphere_1280[0]
    exact = PanelSolver(solver.triangles, far_factor=None)
    onset = np.broadcast_to(U, (len(solver), 3))
    sigma, sigma_exact = solver.solve(onset), exact.solve(onset)
    assert np.abs(sigma - sigma_exact).max() <= 1e-4
    # the exact normal flow of the far-field solution: tiny, though not round-off
    surface = exact.surface_velocity(sigma) + U
    assert np.abs(np.einsum("nd,nd->n", surface, solver.normals)).max() <= 1e-4


def test_many_onsets_in_one_solve_and_per_point_densities(sphere_1280):
    solver = sphere_1280[0]
    rng = np.random.default_rng(1)
    sources = rng.normal(size=(3, 3)) * 0.3 + np.array([3.0, 0.0, 0.0])
    onsets = np.stack([point_source_velocity(solver.centroids, sources[k:k + 1], np.array([1.0 + k]))
                       for k in range(3)])
    sigma = solver.solve(onsets)
    assert sigma.shape == (3, len(solver))
    for k in range(3):
        np.testing.assert_allclose(sigma[k], solver.solve(onsets[k]), rtol=1e-12, atol=1e-15)
    points = rng.normal(size=(3, 3)) * 0.2 + np.array([0.0, 1.6, 0.0])
    per_point = solver.velocity(points, sigma)
    one_by_one = np.stack([solver.velocity(points[k:k + 1], sigma[k])[0] for k in range(3)])
    np.testing.assert_allclose(per_point, one_by_one, rtol=1e-12)
    # a right-hand side built from normal influences is the same solve
    rhs = -point_source_normal_influence(solver.centroids, solver.normals, sources) * np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(solver.solve_rhs(rhs.T), sigma, rtol=1e-10, atol=1e-14)


def _box_on_ground():
    box = trimesh.creation.box(extents=[1.0, 0.6, 0.8])
    box.apply_translation([0.2, -0.1, 0.4])
    return box.subdivide().subdivide()


@pytest.mark.parametrize("ground", [False, True])
@pytest.mark.parametrize("far_factor", [None, "default"])
def test_zero_normal_flow_at_every_collocation_point(ground, far_factor):
    box = _box_on_ground()
    kwargs = {} if far_factor == "default" else {"far_factor": None}
    solver = PanelSolver(box.triangles, ground=ground, **kwargs)
    onset_speed = np.array([0.8, 0.3, 0.0])
    sources = np.array([[1.5, 0.4, 0.5], [-1.0, -1.2, 1.4]])
    strengths = np.array([0.7, -1.3])
    onset = onset_speed + point_source_velocity(solver.centroids, sources, strengths, mirror_z=ground)
    sigma = solver.solve(onset)
    total = solver.surface_velocity(sigma) + onset
    normal = np.einsum("nd,nd->n", total, solver.normals)
    assert np.abs(normal).max() <= 1e-10 * np.linalg.norm(total, axis=1).max()
    assert solver.dropped == (32 if ground else 0)     # the 16 x 2 base triangles on z = 0


def test_ground_is_a_wall_and_the_box_is_its_mirror_image():
    box = _box_on_ground()
    onset_speed = np.array([0.8, 0.3, 0.0])
    walled = PanelSolver(box.triangles, ground=True)
    sigma = walled.solve(np.broadcast_to(onset_speed, (len(walled), 3)))
    rng = np.random.default_rng(2)
    floor = np.column_stack([rng.uniform(-2, 2, 300), rng.uniform(-2, 2, 300), np.zeros(300)])
    floor = floor[~box.contains(floor + np.array([0, 0, 1e-6]))]
    v = walled.velocity(floor, sigma) + onset_speed
    assert np.abs(v[:, 2]).max() <= 1e-12
    # without the wall, the flow around the box crosses z = 0
    open_ground = PanelSolver(box.triangles, ground=False)
    sigma_open = open_ground.solve(np.broadcast_to(onset_speed, (len(open_ground), 3)))
    assert np.abs(open_ground.velocity(floor, sigma_open)[:, 2]).max() > 0.05
    # the same as the box and its mirror image as one closed body in free space
    upper = walled.triangles
    lower = upper[:, ::-1].copy()
    lower[..., 2] *= -1.0
    free = PanelSolver(np.concatenate([upper, lower]))
    sigma_free = free.solve(np.broadcast_to(onset_speed, (len(free), 3)))
    np.testing.assert_allclose(sigma_free[:len(upper)], sigma, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sigma_free[len(upper):], sigma, rtol=1e-9, atol=1e-12)
    points = rng.uniform(-1.5, 1.5, size=(50, 3)) + np.array([0, 0, 1.5])
    np.testing.assert_allclose(walled.velocity(points, sigma), free.velocity(points, sigma_free),
                               rtol=1e-9, atol=1e-12)


def test_geometry_below_ground_is_refused():
    box = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="below the ground"):
        PanelSolver(box.triangles, ground=True)


def test_shape_errors_are_clear():
    solver = PanelSolver(trimesh.creation.icosphere(subdivisions=1).triangles)
    with pytest.raises(ValueError, match="onset must have shape"):
        solver.solve(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="sigma must have shape"):
        solver.velocity(np.zeros((2, 3)), np.zeros(7))
