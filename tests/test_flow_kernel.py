"""The triangle source kernel against quadrature, solid angles and its far field."""

import numpy as np
import pytest
import trimesh
from scipy.integrate import cubature

from pgflow_cli.flow import (FAR_FIELD_FACTOR, QUADRATURE_FACTOR, Panels, ground_images, panel_velocity,
                             point_source_normal_influence, point_source_velocity,
                             source_triangle_velocity)

# a scalene triangle tilted out of every coordinate plane
TRIANGLE = np.array([[0.2, -0.1, 0.3], [1.3, 0.2, 0.1], [0.5, 0.9, 0.8]])


def quadrature(x, tri, rtol=1e-12):
    """1/(4 pi) * integral over tri of (x - y)/|x - y|^3 dA, by adaptive cubature.

    For a point near the triangle, the triangle is split into the three
    (signed) triangles that meet at the foot of x on its plane, each mapped
    to the unit square (Duffy) with a sinh grading of the radial coordinate
    on the scale of the height of x, so the near-singular integrand is
    smooth. Far points, and points in the plane of the triangle outside it,
    see a smooth integrand: the triangle is mapped from its centroid, ungraded.
    """
    centroid = tri.mean(axis=0)
    radius = np.linalg.norm(tri - centroid, axis=1).max()
    normal = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    normal /= np.linalg.norm(normal)
    height = (x - centroid) @ normal
    foot = x - height * normal
    graded = abs(height) > 1e-12 and np.linalg.norm(foot - centroid) < 2.0 * radius
    if not graded:
        foot = centroid
    offset = x - foot                 # = height * normal when graded
    magnitude = 1.0 / (offset @ offset + radius ** 2)
    total = np.zeros(3)
    for k in range(3):
        a, b = tri[k] - foot, tri[(k + 1) % 3] - foot
        double_area = np.cross(a, b) @ normal
        if abs(double_area) < 1e-14 * radius ** 2:
            continue
        scale = abs(height) / max(np.linalg.norm(a), np.linalg.norm(b)) if graded else 1.0
        span = np.arcsinh(1.0 / scale) if graded else 1.0

        def integrand(st, a=a, b=b, scale=scale, span=span):
            tau, t = st[:, :1] * span, st[:, 1:]
            if graded:
                s, ds = scale * np.sinh(tau), scale * np.cosh(tau) * span
            else:
                s, ds = tau, 1.0
            delta = offset - s * ((1.0 - t) * a + t * b)      # x - y, without cancellation
            return delta / np.linalg.norm(delta, axis=1, keepdims=True) ** 3 * s * ds

        result = cubature(integrand, [0.0, 0.0], [1.0, 1.0], rtol=rtol, atol=1e-15 * magnitude,
                          max_subdivisions=20000)
        assert result.status == "converged"
        total += result.estimate * double_area
    return total / (4.0 * np.pi)


def _frame(tri):
    centroid = tri.mean(axis=0)
    normal = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    normal /= np.linalg.norm(normal)
    return centroid, normal


CENTROID, NORMAL = _frame(TRIANGLE)
IN_PLANE = np.cross(NORMAL, TRIANGLE[1] - TRIANGLE[0])
IN_PLANE /= np.linalg.norm(IN_PLANE)
EDGE_MID = 0.5 * (TRIANGLE[0] + TRIANGLE[1])

POINTS = {
    "far": CENTROID + np.array([6.0, -4.0, 9.0]),
    "moderate": CENTROID + np.array([0.4, 0.3, 0.6]),
    "just above the centroid": CENTROID + 1e-3 * NORMAL,
    "very just above the centroid": CENTROID + 1e-6 * NORMAL,
    "above an edge midpoint": EDGE_MID + 1e-3 * NORMAL,
    "above a vertex": TRIANGLE[2] + 1e-3 * NORMAL,
    "coplanar outside": EDGE_MID - 0.4 * IN_PLANE,
    "coplanar beyond a vertex": TRIANGLE[1] + 0.3 * (TRIANGLE[1] - TRIANGLE[0]),
    "coplanar on an edge's line": TRIANGLE[0] + 2.5 * (TRIANGLE[1] - TRIANGLE[0]),
    "below the panel": CENTROID - 0.2 * NORMAL + 0.1 * IN_PLANE,
    "just below and outside an edge": EDGE_MID - 1e-3 * NORMAL - 1e-3 * IN_PLANE,
    "1e6 panel sizes away": CENTROID + 1e6 * np.array([0.3, -0.5, 0.8]),
    "1e6 panel sizes away in plane": CENTROID + 1e6 * IN_PLANE,
}


@pytest.mark.parametrize("name", list(POINTS))
def test_kernel_matches_quadrature(name):
    x = POINTS[name]
    exact = source_triangle_velocity(x[None], TRIANGLE[None])[0, 0]
    reference = quadrature(x, TRIANGLE)
    assert np.linalg.norm(exact - reference) <= 1e-9 * np.linalg.norm(reference)


def test_kernel_is_translation_and_orientation_invariant():
    x = np.array([[0.7, 0.1, 1.1], [2.0, -1.0, 0.4]])
    shift = np.array([123.0, -45.0, 6.0])
    base = source_triangle_velocity(x, TRIANGLE[None])
    moved = source_triangle_velocity(x + shift, (TRIANGLE + shift)[None])
    flipped = source_triangle_velocity(x, TRIANGLE[None, ::-1])  # a source sheet has no side
    np.testing.assert_allclose(moved, base, rtol=1e-12)
    np.testing.assert_allclose(flipped, base, rtol=1e-13)


@pytest.mark.parametrize("side", [+1.0, -1.0])
def test_self_limit_is_plus_minus_half(side):
    heights = np.array([1e-3, 1e-5, 1e-7, 1e-9, 1e-11])
    x = CENTROID + side * heights[:, None] * NORMAL
    normal_velocity = source_triangle_velocity(x, TRIANGLE[None])[:, 0] @ NORMAL
    radius = np.linalg.norm(TRIANGLE - CENTROID, axis=1).max()
    # the limit is approached linearly in the height (the triangle's edges are ~radius away)
    assert np.all(np.abs(normal_velocity - side * 0.5) <= heights / radius)
    assert abs(normal_velocity[-1] - side * 0.5) < 1e-10


def test_point_on_the_panel_gets_the_outside_limit():
    v = source_triangle_velocity(CENTROID[None], TRIANGLE[None])[0, 0]
    assert v @ NORMAL == pytest.approx(0.5, abs=1e-12)


CLOSED_MESHES = {
    "sphere": (trimesh.creation.icosphere(subdivisions=2), [0.1, -0.2, 0.3],
               [[1.5, 0.2, -0.4], [0.0, 0.0, 1.001]]),
    "box": (trimesh.creation.box(extents=[1.0, 2.0, 0.5]), [0.4, 0.9, -0.2], [[0.6, 0.0, 0.0], [3.0, 3.0, 3.0]]),
    "torus": (trimesh.creation.torus(major_radius=1.0, minor_radius=0.3), [1.1, 0.1, 0.1],
              [[0.0, 0.0, 0.0], [1.0, 0.0, 0.35]]),
}


@pytest.mark.parametrize("name", list(CLOSED_MESHES))
def test_solid_angles_of_a_closed_outward_mesh(name):
    mesh, inside, outside = CLOSED_MESHES[name]
    points = np.array([inside, *outside])
    assert mesh.is_watertight and mesh.volume > 0
    np.testing.assert_array_equal(mesh.contains(points), [True] + [False] * len(outside))
    panels = Panels.from_triangles(mesh.triangles)
    v = source_triangle_velocity(points, mesh.triangles)
    # the normal part of each panel's velocity is Omega / (4 pi): the log terms lie in its plane
    omega = 4.0 * np.pi * np.einsum("mnd,nd->mn", v, panels.normals)
    np.testing.assert_allclose(omega.sum(axis=1), [-4.0 * np.pi] + [0.0] * len(outside), atol=1e-11)


def _random_triangles(count, seed):
    rng = np.random.default_rng(seed)
    tri = rng.normal(size=(count, 3, 3))
    needles = tri[:4].copy()
    needles[:, 2] = needles[:, 0] + np.array([1e-2, 3e-2, 0.1, 0.3])[:, None] * (needles[:, 2] - needles[:, 0])
    return np.concatenate([needles, tri[4:]])


def _far_field_error(tri, distance_factor, directions):
    panels = Panels.from_triangles(tri[None])
    x = panels.centroids[0] + distance_factor * panels.radii[0] * directions
    exact = source_triangle_velocity(x, tri[None])[:, 0]
    delta = x - panels.centroids[0]
    point = panels.areas[0] * delta / (4.0 * np.pi * np.linalg.norm(delta, axis=1, keepdims=True) ** 3)
    return np.max(np.linalg.norm(exact - point, axis=1) / np.linalg.norm(exact, axis=1))


def _directions(count, seed):
    d = np.random.default_rng(seed).normal(size=(count, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_far_field_switch_error_is_below_half_a_percent():
    directions = _directions(2000, 1)
    errors = [_far_field_error(tri, FAR_FIELD_FACTOR, directions) for tri in _random_triangles(40, 2)]
    assert max(errors) <= 0.005
    # and the bound is not loose: the switch could not be much closer
    assert max(errors) > 0.003


def test_far_field_error_falls_as_inverse_square():
    directions = _directions(500, 3)
    near = _far_field_error(TRIANGLE, FAR_FIELD_FACTOR, directions)
    far = _far_field_error(TRIANGLE, 2.0 * FAR_FIELD_FACTOR, directions)
    assert far == pytest.approx(near / 4.0, rel=0.1)


@pytest.mark.parametrize("factor", [1e6, 1e9])
def test_no_loss_of_accuracy_very_far_away(factor):
    # exact minus point source is the quadrupole, (0.4 +- 0.1) (radius / distance)^2 relative
    directions = _directions(300, 4)
    for tri in _random_triangles(6, 5)[3:]:
        error = _far_field_error(tri, factor, directions)
        assert error <= 0.6 / factor ** 2 + 1e-14


def _gauss_error(tri, distance_factor, directions):
    panels = Panels.from_triangles(tri[None])
    x = panels.centroids[0] + distance_factor * panels.radii[0] * directions
    exact = source_triangle_velocity(x, tri[None])[:, 0]
    delta = x[:, None, :] - panels.gauss_points[0][None]
    gauss = (panels.areas[0] / 3.0 * delta / np.linalg.norm(delta, axis=2, keepdims=True) ** 3).sum(axis=1)
    gauss /= 4.0 * np.pi
    return np.max(np.linalg.norm(exact - gauss, axis=1) / np.linalg.norm(exact, axis=1))


def test_gauss_tier_error_is_below_half_a_percent():
    directions = _directions(2000, 7)
    errors = [_gauss_error(tri, QUADRATURE_FACTOR, directions) for tri in _random_triangles(40, 2)]
    assert max(errors) <= 0.005        # measured 0.21 %
    far = max(_gauss_error(tri, 2.0 * QUADRATURE_FACTOR, directions) for tri in _random_triangles(40, 2))
    assert far < max(errors) / 6.0     # falls as (radius / distance)^3: measured / 8.3


def test_hybrid_panel_velocity_tiers():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    panels = Panels.from_triangles(mesh.triangles)
    x = np.array([[1.1, 0.0, 0.0], [0.0, 1.6, 1.0], [0.0, 6.0, 1.0], [40.0, 0.0, 0.0]])
    exact = source_triangle_velocity(x, mesh.triangles)
    hybrid = panel_velocity(x, panels)
    distance = np.linalg.norm(x[:, None, :] - panels.centroids[None], axis=2)
    near = distance <= QUADRATURE_FACTOR * panels.radii
    far = distance > FAR_FIELD_FACTOR * panels.radii
    middle = ~near & ~far
    assert near.any() and middle.any() and far.any()
    np.testing.assert_array_equal(hybrid[near], exact[near])
    relative = np.linalg.norm(hybrid - exact, axis=2) / np.linalg.norm(exact, axis=2)
    assert relative[middle].max() <= 0.005
    assert relative[far].max() <= 0.005
    np.testing.assert_array_equal(panel_velocity(x, panels, far_factor=None), exact)


def test_degenerate_triangle_is_refused():
    with pytest.raises(ValueError, match="degenerate"):
        Panels.from_triangles(np.array([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]]))


def test_point_source_convention_and_images():
    sources = np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 1.0]])
    strengths = np.array([4.0 * np.pi, -8.0 * np.pi])
    x = np.array([[0.0, 0.0, 3.0], [0.0, 0.0, 1.0], [1.0, 1.0, 0.0]])
    v = point_source_velocity(x, sources, strengths)
    # a source pushes away (1 / r^2 at r = 2), a sink pulls (strength 2, r = sqrt(8))
    to_sink = sources[1] - x[0]
    expected = np.array([0.0, 0.0, 0.25]) + 2.0 * to_sink / np.linalg.norm(to_sink) ** 3
    np.testing.assert_allclose(v[0], expected, rtol=1e-14)
    # a point at a source gets nothing from it
    np.testing.assert_allclose(v[1], 2.0 * np.array([2.0, 0, 0]) / 8.0, rtol=1e-14)
    # the images make z = 0 a wall
    walled = point_source_velocity(x, sources, strengths, mirror_z=True)
    assert walled[2, 2] == pytest.approx(0.0, abs=1e-15)
    assert abs(v[2, 2]) > 0.1
    np.testing.assert_array_equal(ground_images(sources)[:, 2], -sources[:, 2])
    # one strength set per point
    per_point = point_source_velocity(x, sources, np.stack([strengths, 2 * strengths, -strengths]))
    np.testing.assert_allclose(per_point, v * np.array([1.0, 2.0, -1.0])[:, None], rtol=1e-14)


def test_point_source_normal_influence_is_the_normal_velocity():
    rng = np.random.default_rng(6)
    x = rng.normal(size=(7, 3)) + np.array([0, 0, 2.0])
    normals = rng.normal(size=(7, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    sources = rng.normal(size=(4, 3)) + np.array([0, 0, 2.0])
    strengths = rng.normal(size=4)
    for mirror in (False, True):
        influence = point_source_normal_influence(x, normals, sources, mirror_z=mirror)
        direct = np.einsum("md,md->m", point_source_velocity(x, sources, strengths, mirror_z=mirror), normals)
        np.testing.assert_allclose(influence @ strengths, direct, rtol=1e-11, atol=1e-14)
