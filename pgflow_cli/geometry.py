"""Buildings -> watertight triangle meshes in world ENU metres, sized to a panel length.

Every building of a scenario becomes ONE closed, outward-facing, non-self-
intersecting :class:`trimesh.Trimesh` whose edges are at most the panel size,
and never coarser than the thinnest wall of the part (a wall of thickness t
meshed at panel size h gives cond(A) ~ h/t, DESIGN section 2).  Buildings that
touch or overlap are fused by a boolean union (manifold3d), or refused.

How a mesh is made:

1. an exact coarse polyhedron in the building's local frame (base on z = 0,
   centred on the origin; the passage of a gate or tunnel along x): boxes,
   regular prisms, equal-area polygonal cylinders, and gates and tunnels as
   an inverted-U cross-section extruded along x, so they are one solid by
   construction with no cut slivers;
2. :func:`remesh`: every planar facet (coplanar faces) is re-triangulated with
   near-equilateral triangles of about the panel size; edges shared by two
   facets carry the same nodes, so the result stays watertight;
3. :func:`refine`: conforming edge bisection until no edge is longer than the
   panel size.

Tori are built directly on an (angle, angle) grid of the right resolution.
:func:`clearance` / :class:`ClearanceField` give exact signed distances from
points to the meshes, fast enough for every tick of the guidance loop.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
import trimesh

if TYPE_CHECKING:
    from pgflow_cli.scenario import Scenario

log = logging.getLogger(__name__)

MIN_CIRCLE_SEGMENTS = 16
"""Fewest polygon sides for a circle: an equal-area 16-gon is within 0.7 % of its circle's perimeter."""

MIN_RING_SEGMENTS = 24
"""Fewest segments around a torus's axis: the equal-volume 24-gon sweep is within 0.9 % of its area."""

NODE_SPACING_FRACTION = 0.89
"""Node spacing / panel size in :func:`remesh`: below 1/hypot(1/2, 1), so the slanted edges of a
staggered lattice with both spacings at most this stay within the panel size."""

SEED_MARGIN = 0.3
"""Interior lattice nodes closer than this many spacings to a facet boundary are dropped
(the half-shifted rows of a structured lattice sit half a spacing from the side walls)."""

SMOOTHING_MARGIN = 0.3
"""Laplacian smoothing may move an interior node no closer than this many spacings to the boundary."""

SMOOTHING_ITERATIONS = 2
"""Laplacian smoothing sweeps per facet and insertion round (each followed by a fresh Delaunay)."""

MAX_INSERTION_ROUNDS = 6
"""Rounds of inserting midpoints of over-long interior edges into a facet; leftovers go to refine()."""

COPLANAR_ANGLE_RAD = 1e-7
"""Adjacent faces whose normals differ by less than this belong to one planar facet."""

TOUCH_TOLERANCE_M = 0.01
"""Buildings closer than this are treated as touching: merged, or refused if they do not fuse."""

UNION_SIMPLIFY_M = 0.002
"""A union's features shorter than this (slivers where two surfaces meet) are collapsed; surfaces move less."""

THICKNESS_AREA_FRACTION = 0.05
"""A mesh file's wall thickness ignores the thinnest 5 % of its surface (knife edges, wedge tips)."""

MAX_REFINE_PASSES = 64
"""Bisection passes of :func:`refine`; each halves the longest edges, so 64 is never reached in practice."""

_CHUNK_ELEMENTS = 4_000_000
"""Largest (points x triangle-columns) block :class:`ClearanceField` evaluates at once (about 32 MB)."""

MESH_SUFFIXES = (".stl", ".obj", ".ply", ".glb", ".gltf")


class GeometryError(ValueError):
    """A building cannot be meshed; ``str(error)`` names the building(s) and the reason."""

    def __init__(self, message: str, buildings: Sequence[str] = ()):
        super().__init__(message)
        self.buildings = tuple(buildings)


# ----------------------------------------------------------------- mesh checks

def _check_solid(mesh: trimesh.Trimesh, what: str) -> trimesh.Trimesh:
    """Raise :class:`GeometryError` unless ``mesh`` is a closed, consistently wound, outward solid."""
    if len(mesh.faces) == 0:
        raise GeometryError(f"{what}: the mesh has no triangles")
    if not mesh.is_watertight:
        raise GeometryError(f"{what}: the mesh is not watertight")
    if not mesh.is_winding_consistent:
        raise GeometryError(f"{what}: the mesh's triangles are not consistently wound")
    if mesh.volume <= 0:
        raise GeometryError(f"{what}: the mesh encloses no volume (normals point inward)")
    if mesh.area_faces.min() <= 1e-14 * mesh.scale**2:
        raise GeometryError(f"{what}: the mesh has degenerate (zero-area) triangles")
    return mesh


def _effective_panel(panel_size: float, thickness: float) -> float:
    """The panel size actually used: never coarser than the thinnest wall."""
    if not panel_size > 0:
        raise GeometryError(f"panel_size must be positive, got {panel_size}")
    return min(float(panel_size), float(thickness))


def _positive(**values: float) -> None:
    for name, value in values.items():
        if not value > 0:
            raise GeometryError(f"{name} must be positive, got {value}")


# ------------------------------------------------------------ coarse polyhedra

def _extrude(polygon_xy: np.ndarray, height: float) -> trimesh.Trimesh:
    """Extrude a simple polygon ``(k, 2)`` from z = 0 to z = ``height``; outward, watertight."""
    from shapely.geometry import Polygon
    from shapely.geometry.polygon import orient

    mesh = trimesh.creation.extrude_polygon(orient(Polygon(polygon_xy)), height)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _box_coarse(size: Sequence[float]) -> trimesh.Trimesh:
    mesh = trimesh.creation.box(extents=np.asarray(size, dtype=float))
    mesh.apply_translation([0.0, 0.0, size[2] / 2.0])
    return mesh


def _regular_polygon(sides: int, radius: float) -> np.ndarray:
    """``(sides, 2)`` vertices of a regular polygon of circumradius ``radius``, the first on +x."""
    angles = 2.0 * np.pi * np.arange(sides) / sides
    return radius * np.column_stack([np.cos(angles), np.sin(angles)])


def _equal_area_radius(radius: float, sides: int) -> float:
    """Circumradius of the regular ``sides``-gon with the area of a circle of ``radius``."""
    step = 2.0 * np.pi / sides
    return radius * math.sqrt(step / math.sin(step))


def _circle_segments(radius: float, chord: float) -> int:
    """Sides of a polygon around a circle of ``radius`` whose sides are at most ``chord``."""
    if chord >= 2.0 * radius:
        return MIN_CIRCLE_SEGMENTS
    return max(MIN_CIRCLE_SEGMENTS, math.ceil(math.pi / math.asin(chord / (2.0 * radius))))


def _cylinder_coarse(radius: float, height: float, panel: float) -> trimesh.Trimesh:
    """A regular prism with the cylinder's cross-section area (so its exact volume)."""
    sides = _circle_segments(radius, NODE_SPACING_FRACTION * panel)
    while True:
        circumradius = _equal_area_radius(radius, sides)
        if 2.0 * circumradius * math.sin(math.pi / sides) <= NODE_SPACING_FRACTION * panel:
            break
        sides += 1
    return _extrude(_regular_polygon(sides, circumradius), height)


def _arch_coarse(length: float, outer_width: float, outer_height: float,
                 opening_width: float, opening_height: float) -> trimesh.Trimesh:
    """An inverted-U cross-section in the (y, z) plane extruded along x over ``length``.

    The passage (``opening_width`` x ``opening_height`` from the ground) runs
    along x through the middle of an ``outer_width`` x ``outer_height`` block.
    """
    wo, wi = outer_width / 2.0, opening_width / 2.0
    u_shape = np.array([[-wo, 0.0], [-wi, 0.0], [-wi, opening_height], [wi, opening_height],
                        [wi, 0.0], [wo, 0.0], [wo, outer_height], [-wo, outer_height]])
    mesh = _extrude(u_shape, length)
    # (y, z, x') -> (x, y, z): a cyclic permutation of the axes, a proper rotation
    to_local = np.array([[0.0, 0.0, 1.0, -length / 2.0],
                         [1.0, 0.0, 0.0, 0.0],
                         [0.0, 1.0, 0.0, 0.0],
                         [0.0, 0.0, 0.0, 1.0]])
    mesh.apply_transform(to_local)
    return mesh


def _torus_mesh(major_radius: float, minor_radius: float, panel: float) -> trimesh.Trimesh:
    """A torus about +z on a (major angle, minor angle) grid, every edge <= ``panel``.

    Each grid quad is a planar isosceles trapezoid.  The minor polygon has the
    area of the minor circle and the ring radius is stretched by theta/sin(theta),
    so the polyhedron has the torus's exact volume 2 pi^2 R r^2.
    """
    minor_chord = panel / math.sqrt(2.0)  # grid quads near square: both sides and diagonal <= panel
    n_minor = _circle_segments(minor_radius, minor_chord)
    while 2.0 * _equal_area_radius(minor_radius, n_minor) * math.sin(math.pi / n_minor) > minor_chord:
        n_minor += 1
    r_minor = _equal_area_radius(minor_radius, n_minor)
    b = 2.0 * r_minor * math.sin(math.pi / n_minor)
    major_chord = math.sqrt(panel**2 - b**2)
    n_major = max(MIN_RING_SEGMENTS, _circle_segments(major_radius + r_minor, major_chord))
    while True:
        step = 2.0 * math.pi / n_major
        r_major = major_radius * step / math.sin(step)
        if 2.0 * (r_major + r_minor) * math.sin(step / 2.0) <= major_chord:
            break
        n_major += 1
    u = 2.0 * np.pi * np.arange(n_major) / n_major
    v = 2.0 * np.pi * np.arange(n_minor) / n_minor
    rho = r_major + r_minor * np.cos(v)
    vertices = np.stack([np.outer(np.cos(u), rho), np.outer(np.sin(u), rho),
                         np.broadcast_to(r_minor * np.sin(v), (n_major, n_minor))], axis=-1).reshape(-1, 3)
    k, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    a = k * n_minor + j
    b_ = ((k + 1) % n_major) * n_minor + j
    c = ((k + 1) % n_major) * n_minor + (j + 1) % n_minor
    d = k * n_minor + (j + 1) % n_minor
    faces = np.concatenate([np.stack([a, b_, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)])
    return trimesh.Trimesh(vertices, faces, process=False)


# ------------------------------------------------------------------ refinement

def refine(mesh: trimesh.Trimesh, panel_size: float) -> trimesh.Trimesh:
    """Bisect edges until no edge is longer than ``panel_size``; stays watertight.

    Every edge longer than the panel size is split at its midpoint, and each
    triangle is split by the number of its split edges (1 -> 2, 2 -> 3,
    3 -> 4 triangles), so neighbours always agree on the new nodes.

    mesh : a triangle mesh (not modified).  Returns a new mesh.
    """
    vertices = np.asarray(mesh.vertices, dtype=float)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    limit = float(panel_size) * (1.0 + 1e-12)
    for _ in range(MAX_REFINE_PASSES):
        corners = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        unique, inverse = np.unique(np.sort(corners, axis=1), axis=0, return_inverse=True)
        inverse = inverse.reshape(-1, 3)
        long_edges = np.linalg.norm(vertices[unique[:, 0]] - vertices[unique[:, 1]], axis=1) > limit
        if not long_edges.any():
            break
        midpoint_id = np.full(len(unique), -1, dtype=np.int64)
        midpoint_id[long_edges] = len(vertices) + np.arange(long_edges.sum())
        vertices = np.vstack([vertices, vertices[unique[long_edges]].mean(axis=1)])
        faces = _split_faces(vertices, faces, midpoint_id[inverse])
    else:
        raise GeometryError(f"refining to panel size {panel_size} did not converge")
    return trimesh.Trimesh(vertices, faces, process=False)


def _split_faces(vertices: np.ndarray, faces: np.ndarray, mid: np.ndarray) -> np.ndarray:
    """Split ``faces`` (n, 3) given the midpoint id of each edge slot ``mid`` (n, 3), -1 = not split.

    Edge slot k runs from corner k to corner k + 1.
    """
    marked = mid >= 0
    count = marked.sum(axis=1)
    # roll each face so its split edges come first: one split -> slot 0, two -> slots 0 and 1
    roll = np.zeros(len(faces), dtype=np.int64)
    one = count == 1
    roll[one] = np.argmax(marked[one], axis=1)
    two = count == 2
    roll[two] = (np.argmin(marked[two], axis=1) + 1) % 3
    slots = (np.arange(3) + roll[:, None]) % 3
    v = np.take_along_axis(faces, slots, axis=1)
    m = np.take_along_axis(mid, slots, axis=1)
    v0, v1, v2 = v.T
    m0, m1, m2 = m.T
    out = [faces[count == 0]]
    out.append(np.stack([v0, m0, v2], -1)[one])
    out.append(np.stack([m0, v1, v2], -1)[one])
    # two split edges: a corner triangle at v1 and a quad v0-m0-m1-v2 cut by its shorter diagonal
    out.append(np.stack([m0, v1, m1], -1)[two])
    diag_a = np.linalg.norm(vertices[v0] - vertices[m1], axis=1)
    diag_b = np.linalg.norm(vertices[m0] - vertices[v2], axis=1)
    use_a = two & (diag_a <= diag_b)
    use_b = two & (diag_a > diag_b)
    out += [np.stack([v0, m0, m1], -1)[use_a], np.stack([v0, m1, v2], -1)[use_a],
            np.stack([v0, m0, v2], -1)[use_b], np.stack([m0, m1, v2], -1)[use_b]]
    three = count == 3
    out += [np.stack([v0, m0, m2], -1)[three], np.stack([m0, v1, m1], -1)[three],
            np.stack([m2, m1, v2], -1)[three], np.stack([m0, m1, m2], -1)[three]]
    return np.concatenate(out)


# --------------------------------------------------------------- facet remesh

def _area2(triangles: np.ndarray) -> np.ndarray:
    """Twice the signed area (t,) of 2-D triangles (t, 3, 2): positive when counter-clockwise."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def _inside_triangles(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(m,) True where a 2-D point lies inside or on any of ``triangles`` (r, 3, 2) (the pieces
    of a region share edges, so a point on a shared edge must count as inside)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]

    def side(p, q):  # (m, r) z of (q - p) x (x - p)
        d = q - p
        rel = points[:, None, :] - p[None]
        return d[None, :, 0] * rel[..., 1] - d[None, :, 1] * rel[..., 0]

    area2 = _area2(triangles)
    orient = np.sign(area2)[None]
    scale = 1e-12 * np.abs(area2)[None]
    s0, s1, s2 = side(a, b) * orient, side(b, c) * orient, side(c, a) * orient
    return ((s0 >= -scale) & (s1 >= -scale) & (s2 >= -scale)).any(axis=1)


def _distance_to_segments(points: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(m,) distance from each 2-D point to the nearest segment ``starts[i] -> ends[i]``."""
    if len(points) == 0:
        return np.zeros(0)
    d = ends - starts
    rel = points[:, None, :] - starts[None]
    t = np.clip((rel * d[None]).sum(-1) / np.maximum((d * d).sum(-1), 1e-300)[None], 0.0, 1.0)
    return np.linalg.norm(rel - t[..., None] * d[None], axis=-1).min(axis=1)


def _lattice(nodes: np.ndarray, segments: np.ndarray, spacing: float,
             max_edge: float) -> tuple[np.ndarray, bool]:
    """Seed points (q, 2) for a facet in its own frame, and whether they are structured.

    The facet frame has its origin at a corner and +u along the facet's
    longest edge.  When every boundary segment runs along u or v, all u
    segments share one length du and all v segments one length dv, the
    seeds are rows dv apart, each row du apart and shifted by du/2 from the
    last: the boundary nodes are exactly the lattice's outer nodes and every
    triangle is isosceles.  Otherwise rows are ``spacing * sqrt(3) / 2`` apart
    (a hexagonal lattice matching the longest edge's nodes), to be smoothed.
    """
    d = nodes[segments[:, 1]] - nodes[segments[:, 0]]
    length = np.linalg.norm(d, axis=1)
    along_u = np.abs(d[:, 1]) <= 1e-9 * length
    along_v = np.abs(d[:, 0]) <= 1e-9 * length
    structured = bool((along_u | along_v).all() and along_u.any() and along_v.any()
                      and np.ptp(length[along_u]) <= 1e-9 * spacing
                      and np.ptp(length[along_v]) <= 1e-9 * spacing
                      and math.hypot(length[along_u][0] / 2.0, length[along_v][0]) <= max_edge)
    if structured:
        du, dv = length[along_u][0], length[along_v][0]
    else:  # rows along the longest edge match its nodes; the rest is left to smoothing
        du = float(length[along_u].mean()) if along_u.any() else spacing
        dv = min(du * math.sqrt(3.0) / 2.0, math.sqrt(max_edge**2 - du**2 / 4.0))
    lo, hi = nodes.min(axis=0), nodes.max(axis=0)
    j, i = np.meshgrid(np.arange(math.floor(lo[1] / dv) - 1, math.ceil(hi[1] / dv) + 2),
                       np.arange(math.floor(lo[0] / du) - 2, math.ceil(hi[0] / du) + 2), indexing="ij")
    seeds = np.column_stack([(du * (i + 0.5 * (j % 2))).ravel(), (dv * j).ravel()])
    return seeds, structured


def _triangulate_inside(points: np.ndarray, region: np.ndarray, ghosts: bool) -> np.ndarray | None:
    """Delaunay triangles (t, 3) of ``points`` whose centroid is inside ``region``, counter-clockwise.

    With ``ghosts``, four far points surround the region, so boundary nodes
    that are collinear only up to rounding are not on the hull, where Qhull
    would join them into zero-area slivers (but a genuinely thin region then
    loses its triangles: callers try both).
    """
    from scipy.spatial import Delaunay, QhullError

    lo, hi = points.min(axis=0), points.max(axis=0)
    centre, reach = (lo + hi) / 2.0, 4.0 * float((hi - lo).max())
    far = centre + reach * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    try:
        tri = Delaunay(np.vstack([points, far]) if ghosts else points)
    except QhullError:
        return None
    if len(tri.coplanar):
        return None
    simplices = tri.simplices[(tri.simplices < len(points)).all(axis=1)]
    keep = _inside_triangles(points[simplices].mean(axis=1), region)
    simplices = simplices[keep]
    area2 = _area2(points[simplices])
    simplices[area2 < 0] = simplices[area2 < 0][:, ::-1]
    return simplices


def _smooth(points: np.ndarray, triangles: np.ndarray, n_fixed: int, region: np.ndarray,
            starts: np.ndarray, ends: np.ndarray, min_gap: float) -> np.ndarray:
    """One Laplacian sweep over the free nodes (index >= ``n_fixed``); moves leaving the region are refused."""
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    sums = np.zeros_like(points)
    counts = np.zeros(len(points))
    np.add.at(sums, edges[:, 0], points[edges[:, 1]])
    np.add.at(counts, edges[:, 0], 1.0)
    free = np.arange(n_fixed, len(points))
    free = free[counts[free] > 0]
    moved = sums[free] / counts[free, None]
    ok = _inside_triangles(moved, region) & (_distance_to_segments(moved, starts, ends) >= min_gap)
    out = points.copy()
    out[free[ok]] = moved[ok]
    return out


def _edge_uses(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique sorted edges (e, 2) of ``triangles`` (t, 3) and how many triangles use each."""
    corners = np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return np.unique(corners, axis=0, return_counts=True)


def _mesh_region(nodes: np.ndarray, segments: np.ndarray, region: np.ndarray,
                 spacing: float, max_edge: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Triangulate a planar region with near-equilateral triangles.

    A staggered lattice (:func:`_lattice`) fills the region; unless it is
    structured, Laplacian sweeps even it out against the boundary; the
    midpoint of every interior edge longer than ``max_edge`` becomes a new
    node, until none is left (or ``MAX_INSERTION_ROUNDS``).

    nodes    : (b, 2) boundary nodes (kept, in this order, as the first points)
    segments : (k, 2) indices into ``nodes``: the boundary, already split to ``spacing``
    region   : (r, 3, 2) triangles covering the region exactly
    Returns (seeds (q, 2), triangles (t, 3) indexing ``vstack([nodes, seeds])``,
    counter-clockwise), or None when the boundary is not recovered exactly.
    """
    starts, ends = nodes[segments[:, 0]], nodes[segments[:, 1]]
    seeds, structured = _lattice(nodes, segments, spacing, max_edge)
    seeds = seeds[_inside_triangles(seeds, region)]
    seeds = seeds[_distance_to_segments(seeds, starts, ends) >= SEED_MARGIN * spacing]
    sweeps = 0 if structured or len(seeds) == 0 else SMOOTHING_ITERATIONS
    wanted = np.unique(np.sort(segments, axis=1), axis=0)
    region_area2 = np.abs(_area2(region)).sum()
    for ghosts in (False, True):
        points = np.vstack([nodes, seeds])
        triangles = _triangulate_inside(points, region, ghosts)
        for _ in range(MAX_INSERTION_ROUNDS):
            for _ in range(sweeps):
                if triangles is None:
                    break
                points = _smooth(points, triangles, len(nodes), region, starts, ends, SMOOTHING_MARGIN * spacing)
                triangles = _triangulate_inside(points, region, ghosts)
            if triangles is None:
                break
            edges, uses = _edge_uses(triangles)
            long_edges = edges[(uses == 2) & (np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1)
                                              > max_edge)]
            if len(long_edges) == 0:
                break
            points = np.vstack([points, points[long_edges].mean(axis=1)])
            triangles = _triangulate_inside(points, region, ghosts)
        if triangles is None or len(triangles) == 0:
            continue
        # valid iff the triangles' free edges are exactly the boundary segments and they tile the region
        edges, uses = _edge_uses(triangles)
        free_edges = edges[uses == 1]
        if uses.max() > 2 or len(free_edges) != len(wanted) or not np.array_equal(free_edges, wanted):
            continue
        area2 = _area2(points[triangles])
        if area2.min() > 0.0 and abs(area2.sum() - region_area2) <= 1e-9 * region_area2:
            return points[len(nodes):], triangles
    return None


def _loops(segments: np.ndarray) -> list[np.ndarray] | None:
    """Closed loops (node index arrays) of boundary ``segments`` (k, 2); None unless every node has degree 2."""
    order = np.argsort(segments[:, 0], kind="stable")
    nodes, degree = np.unique(segments, return_counts=True)
    if (degree != 2).any():
        return None
    neighbours: dict[int, list[int]] = {int(n): [] for n in nodes}
    for a, b in segments[order]:
        neighbours[int(a)].append(int(b))
        neighbours[int(b)].append(int(a))
    unvisited = set(neighbours)
    loops = []
    while unvisited:
        start = min(unvisited)
        loop, previous, current = [start], None, start
        while True:
            step = neighbours[current][0] if neighbours[current][0] != previous else neighbours[current][1]
            previous, current = current, step
            if current == start:
                break
            loop.append(current)
        unvisited -= set(loop)
        loops.append(np.array(loop))
    return loops


def _constrained_fill(nodes: np.ndarray, segments: np.ndarray,
                      region: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Constrained Delaunay triangulation of a facet from its boundary nodes alone (no interior nodes).

    For facets whose boundary a plain Delaunay triangulation does not keep
    (short segments, close reflex corners).  The facet must be one polygon,
    possibly with holes.  Returns (no seeds (0, 2), triangles (t, 3)) or None.
    """
    import shapely
    from scipy.spatial import cKDTree

    loops = _loops(segments)
    if loops is None:
        return None
    rings = [nodes[loop] for loop in loops]
    signed = [0.5 * float(np.sum(r[:, 0] * np.roll(r[:, 1], -1) - np.roll(r[:, 0], -1) * r[:, 1])) for r in rings]
    shell = int(np.argmax(np.abs(signed)))
    polygon = shapely.Polygon(rings[shell], [r for i, r in enumerate(rings) if i != shell])
    region_area = 0.5 * np.abs(_area2(region)).sum()
    if not polygon.is_valid or abs(polygon.area - region_area) > 1e-9 * region_area:
        return None
    pieces = shapely.get_parts(shapely.constrained_delaunay_triangles(polygon))
    corners = shapely.get_coordinates(shapely.get_exterior_ring(pieces)).reshape(len(pieces), 4, 2)[:, :3]
    distance, index = cKDTree(nodes).query(corners.reshape(-1, 2))
    if distance.max() > 1e-9 * float(np.ptp(nodes, axis=0).max()):
        return None
    triangles = index.reshape(-1, 3)
    area2 = _area2(nodes[triangles])
    triangles[area2 < 0] = triangles[area2 < 0][:, ::-1]
    edges, uses = _edge_uses(triangles)
    wanted = np.unique(np.sort(segments, axis=1), axis=0)
    if (np.abs(area2).min() <= 0.0 or uses.max() > 2 or not np.array_equal(edges[uses == 1], wanted)
            or abs(0.5 * np.abs(area2).sum() - region_area) > 1e-9 * region_area):
        return None
    return np.zeros((0, 2)), triangles


@dataclass(frozen=True)
class _EdgeChains:
    """Every unique edge of a mesh split into ``parts`` equal segments.

    nodes    : (q, 3) the new nodes inside the edges (ids follow the mesh's vertices)
    segments : (s, 2) vertex ids; edge e owns rows start[e] .. start[e] + parts[e] - 1, in order
    """

    nodes: np.ndarray
    segments: np.ndarray
    start: np.ndarray
    parts: np.ndarray

    @classmethod
    def split(cls, vertices: np.ndarray, edges: np.ndarray, spacing: float) -> "_EdgeChains":
        lengths = np.linalg.norm(vertices[edges[:, 1]] - vertices[edges[:, 0]], axis=1)
        parts = np.maximum(1, np.ceil(lengths / spacing - 1e-9).astype(np.int64))
        n_edges = len(edges)
        inner = parts - 1
        inner_edge = np.repeat(np.arange(n_edges), inner)
        inner_start = np.concatenate([[0], np.cumsum(inner)[:-1]])
        t = ((np.arange(inner.sum()) - np.repeat(inner_start, inner) + 1) / parts[inner_edge])[:, None]
        nodes = vertices[edges[inner_edge, 0]] * (1.0 - t) + vertices[edges[inner_edge, 1]] * t
        first_inner = len(vertices) + inner_start
        seg_edge = np.repeat(np.arange(n_edges), parts)
        start = np.concatenate([[0], np.cumsum(parts)[:-1]])
        rank = np.arange(parts.sum()) - np.repeat(start, parts)
        seg_a = np.where(rank == 0, edges[seg_edge, 0], first_inner[seg_edge] + rank - 1)
        seg_b = np.where(rank == parts[seg_edge] - 1, edges[seg_edge, 1], first_inner[seg_edge] + rank)
        return cls(nodes, np.column_stack([seg_a, seg_b]), start, parts)

    def of(self, edge_ids: np.ndarray) -> np.ndarray:
        """(k, 2) the segments of the given edges."""
        rows = np.concatenate([np.arange(self.start[e], self.start[e] + self.parts[e]) for e in edge_ids])
        return self.segments[rows]


def _facets(mesh: trimesh.Trimesh) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Planar facets of a closed mesh: (faces of each facet, boundary edge ids of each facet)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n_faces = len(mesh.faces)
    pairs = mesh.face_adjacency[mesh.face_adjacency_angles < COPLANAR_ANGLE_RAD]
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n_faces, n_faces))
    n_facets, label = connected_components(graph, directed=False)
    # the two faces of each unique edge (closed mesh: exactly two), hence each facet's boundary
    order = np.argsort(np.asarray(mesh.faces_unique_edges).ravel(), kind="stable")
    edge_labels = label[np.repeat(np.arange(n_faces), 3)[order].reshape(-1, 2)]
    border = np.flatnonzero(edge_labels[:, 0] != edge_labels[:, 1])
    facet_of = np.concatenate([edge_labels[border, 0], edge_labels[border, 1]])
    edge_of = np.concatenate([border, border])
    by_facet = np.argsort(facet_of, kind="stable")
    borders = np.split(edge_of[by_facet], np.searchsorted(facet_of[by_facet], np.arange(1, n_facets)))
    by_label = np.argsort(label, kind="stable")
    members = np.split(by_label, np.searchsorted(label[by_label], np.arange(1, n_facets)))
    return members, borders


def _mesh_facet(mesh: trimesh.Trimesh, members: np.ndarray, borders: np.ndarray, chains: _EdgeChains,
                base: np.ndarray, spacing: float,
                panel: float) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
    """Triangulate one planar facet: [(boundary node ids, new nodes (q, 3), triangles (t, 3))] or None.

    Tried in turn: the whole facet with a lattice; the whole facet from its
    boundary nodes alone (constrained Delaunay); each of its triangles alone.
    Triangles index ``concatenate([node ids, ids of the new nodes])``.
    """
    vertices, faces = mesh.vertices, mesh.faces
    edges = mesh.edges_unique
    lengths = mesh.edges_unique_length
    normal = mesh.face_normals[members[np.argmax(mesh.area_faces[members])]]
    longest = borders[np.argmax(lengths[borders])]
    origin = vertices[edges[longest, 0]]
    u = vertices[edges[longest, 1]] - origin
    u = u - normal * (u @ normal)
    u /= np.linalg.norm(u)
    basis = np.stack([u, np.cross(normal, u)])  # u x v = normal: counter-clockwise in 2-D is outward

    def region(region_faces, region_edges):
        node_ids, local = np.unique(chains.of(region_edges), return_inverse=True)
        return (node_ids, (base[node_ids] - origin) @ basis.T, local.reshape(-1, 2),
                (vertices[faces[region_faces]] - origin) @ basis.T)

    def lift(node_ids, meshed):
        seeds, triangles = meshed
        return node_ids, origin + seeds @ basis, triangles

    node_ids, nodes2d, local, region2d = region(members, borders)
    meshed = _mesh_region(nodes2d, local, region2d, spacing, panel)
    if meshed is not None:
        return [lift(node_ids, meshed)]
    meshed = _constrained_fill(nodes2d, local, region2d)
    if meshed is not None:
        log.debug("a facet of %d triangles meshed from its boundary nodes only", len(members))
        return [lift(node_ids, meshed)]
    if len(members) == 1:
        return None
    pieces = []
    for face in members:
        node_ids, nodes2d, local, region2d = region([face], mesh.faces_unique_edges[face])
        meshed = _mesh_region(nodes2d, local, region2d, spacing, panel)
        if meshed is None:
            return None
        pieces.append(lift(node_ids, meshed))
    log.debug("a facet of %d triangles meshed triangle by triangle", len(members))
    return pieces


def remesh(mesh: trimesh.Trimesh, panel_size: float) -> trimesh.Trimesh:
    """Re-triangulate every planar facet of a closed mesh with near-equilateral triangles.

    Coplanar neighbouring faces are grouped into facets.  Every edge of the
    input is split into equal parts of at most ``NODE_SPACING_FRACTION *
    panel_size``; each facet is filled with a staggered lattice and a
    Delaunay triangulation that keeps those boundary nodes, so the result is
    watertight and its volume equals the input's.  A facet whose boundary
    that triangulation does not keep (short segments, tight reflex corners:
    union seams) gets a constrained Delaunay triangulation of its boundary
    nodes, else each of its triangles is filled alone, else its triangles are
    fanned from their centroids.  :func:`refine` afterwards guarantees the
    edge length bound.

    mesh : closed, consistently wound triangle mesh.  Returns a new mesh.
    """
    if not mesh.is_watertight:
        raise GeometryError("remesh needs a watertight mesh")
    spacing = NODE_SPACING_FRACTION * float(panel_size)
    vertices = np.asarray(mesh.vertices, dtype=float)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    face_edges = np.asarray(mesh.faces_unique_edges, dtype=np.int64)
    chains = _EdgeChains.split(vertices, np.asarray(mesh.edges_unique, dtype=np.int64), spacing)
    base = np.vstack([vertices, chains.nodes])
    new_vertices, out_faces = [base], [faces[:0]]
    next_id = len(base)
    for members, borders in zip(*_facets(mesh)):
        if len(members) == 1 and (chains.parts[face_edges[members[0]]] == 1).all():
            out_faces.append(faces[members])  # a lone triangle already within size
            continue
        pieces = _mesh_facet(mesh, members, borders, chains, base, spacing, float(panel_size))
        if pieces is None:
            log.debug("a facet of %d triangles kept its triangles, fanned", len(members))
            new_vertices.append(vertices[faces[members]].mean(axis=1))
            for offset, face in enumerate(members):
                out_faces.append(_centroid_fan(face, faces, face_edges, chains, next_id + offset))
            next_id += len(members)
            continue
        for node_ids, nodes, triangles in pieces:
            new_vertices.append(nodes)
            out_faces.append(np.concatenate([node_ids, next_id + np.arange(len(nodes))])[triangles])
            next_id += len(nodes)
    result = trimesh.Trimesh(np.vstack(new_vertices), np.concatenate(out_faces), process=False)
    result.remove_unreferenced_vertices()
    if (not result.is_watertight or not result.is_winding_consistent
            or abs(result.volume - mesh.volume) > 1e-6 * abs(mesh.volume)):
        log.debug("remesh broke the solid; keeping the input triangles")
        return mesh.copy()
    return result


def _centroid_fan(face: int, faces: np.ndarray, face_edges: np.ndarray, chains: _EdgeChains,
                  centroid_id: int) -> np.ndarray:
    """A face whose edges carry extra nodes, fanned from its centroid (id ``centroid_id``): (t, 3).

    Always valid (the centroid is strictly inside); the long spokes it may make
    are bisected later by :func:`refine`.
    """
    loop = []
    for slot in range(3):
        chain = chains.of([face_edges[face, slot]])
        ids = np.concatenate([chain[:, 0], chain[-1:, 1]])
        if ids[0] != faces[face, slot]:
            ids = ids[::-1]
        loop.append(ids[:-1])
    loop = np.concatenate(loop)
    return np.column_stack([np.full(len(loop), centroid_id), loop, np.roll(loop, -1)])


# ------------------------------------------------------------------ primitives

def _finish(coarse: trimesh.Trimesh, panel: float, what: str, final: bool = False) -> trimesh.Trimesh:
    """Remesh a coarse solid's facets and refine to ``panel`` (unless ``final``), then check it."""
    return _check_solid(coarse if final else refine(remesh(coarse, panel), panel), what)


def box(size: Sequence[float], panel_size: float) -> trimesh.Trimesh:
    """A box of ``size`` (x, y, z) m standing on z = 0, centred on the z axis."""
    _positive(size_x=size[0], size_y=size[1], size_z=size[2])
    panel = _effective_panel(panel_size, min(size))
    return _finish(_box_coarse(size), panel, "box")


def _prism_width(sides: int, radius: float) -> float:
    """Smallest width of a regular polygon of circumradius ``radius``."""
    if sides % 2 == 0:
        return 2.0 * radius * math.cos(math.pi / sides)
    return radius * (1.0 + math.cos(math.pi / sides))


def prism(sides: int, radius: float, height: float, panel_size: float) -> trimesh.Trimesh:
    """A right regular prism of circumradius ``radius`` (a vertex on +x), base on z = 0."""
    if int(sides) != sides or sides < 3:
        raise GeometryError(f"a prism needs an integer number of sides >= 3, got {sides}")
    _positive(radius=radius, height=height)
    panel = _effective_panel(panel_size, min(height, _prism_width(int(sides), radius)))
    return _finish(_extrude(_regular_polygon(int(sides), radius), height), panel, "prism")


def cylinder(radius: float, height: float, panel_size: float) -> trimesh.Trimesh:
    """A circular cylinder (an equal-area regular prism, sides <= panel) standing on z = 0."""
    _positive(radius=radius, height=height)
    panel = _effective_panel(panel_size, min(2.0 * radius, height))
    return _finish(_cylinder_coarse(radius, height, panel), panel, "cylinder")


def gate(width: float, height: float, thickness: float, depth: float,
         panel_size: float) -> trimesh.Trimesh:
    """An arch: an opening ``width`` x ``height`` from the ground, framed by two posts and a lintel
    of ``thickness``, extending ``depth`` along x (the passage).  One closed solid."""
    _positive(width=width, height=height, thickness=thickness, depth=depth)
    panel = _effective_panel(panel_size, min(thickness, depth))
    coarse = _arch_coarse(depth, width + 2.0 * thickness, height + thickness, width, height)
    return _finish(coarse, panel, "gate")


def _tunnel_walls(size: Sequence[float], opening: Sequence[float]) -> float:
    length, width, height = size
    return min(length, (width - opening[0]) / 2.0, height - opening[1])


def tunnel(size: Sequence[float], opening: Sequence[float], panel_size: float) -> trimesh.Trimesh:
    """A block ``size`` = (length along x, width, height) with a passage ``opening`` = (width, height)
    from the ground running through it along x."""
    _positive(length=size[0], width=size[1], height=size[2], opening_width=opening[0],
              opening_height=opening[1])
    if opening[0] >= size[1] or opening[1] >= size[2]:
        raise GeometryError(f"the opening {list(opening)} must be narrower and lower than the block "
                            f"(width {size[1]}, height {size[2]})")
    panel = _effective_panel(panel_size, _tunnel_walls(size, opening))
    coarse = _arch_coarse(size[0], size[1], size[2], opening[0], opening[1])
    return _finish(coarse, panel, "tunnel")


def torus(major_radius: float, minor_radius: float, panel_size: float) -> trimesh.Trimesh:
    """A ring torus centred on the origin with its axis along +z (exact volume, edges <= panel)."""
    _positive(major_radius=major_radius, minor_radius=minor_radius)
    if minor_radius >= major_radius:
        raise GeometryError(f"minor_radius {minor_radius} must be smaller than major_radius {major_radius}")
    panel = _effective_panel(panel_size, 2.0 * minor_radius)
    return _check_solid(_torus_mesh(major_radius, minor_radius, panel), "torus")


# ----------------------------------------------------------------- mesh files

def load_mesh_file(path: str | Path, scale: float = 1.0) -> trimesh.Trimesh:
    """Read an STL/OBJ/PLY/GLB file as one closed, outward solid, coordinates times ``scale``.

    A scene of several geometries is concatenated (overlapping bodies are fused
    by a boolean union).  Raises :class:`GeometryError` for a missing,
    unreadable, empty or open (not watertight) mesh.
    """
    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise GeometryError(f"{path}: unsupported mesh format {path.suffix!r} (use STL, OBJ, PLY or GLB)")
    if not path.is_file():
        raise GeometryError(f"{path}: mesh file not found")
    _positive(scale=scale)
    try:
        loaded = trimesh.load(path, force="scene")
        parts = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]  # world-placed geometries
        mesh = trimesh.util.concatenate(parts) if parts else None
    except Exception as exc:  # trimesh raises many types for corrupt files; report them all alike
        raise GeometryError(f"{path}: cannot read the mesh: {exc}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise GeometryError(f"{path}: the file holds no triangles")
    mesh = trimesh.Trimesh(mesh.vertices * float(scale), mesh.faces, process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if not mesh.is_watertight:
        open_edges = int((np.bincount(mesh.edges_unique_inverse) == 1).sum())
        raise GeometryError(f"{path}: the mesh is not watertight ({open_edges} open edges); "
                            "close its holes in a mesh editor")
    bodies = mesh.split(only_watertight=False)
    if len(bodies) > 1:
        mesh = _union([_outward(body) for body in bodies], f"{path}: its {len(bodies)} bodies",
                      separate_ok=True)
    return _check_solid(_outward(mesh), str(path))


def _outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    if mesh.is_winding_consistent and mesh.volume < 0:
        mesh.invert()
    return mesh


@functools.lru_cache(maxsize=32)
def _cached_mesh_file(path: str, scale: float, mtime_ns: int) -> tuple[trimesh.Trimesh, float]:
    """The loaded solid and its wall thickness, cached by path, scale and modification time."""
    mesh = load_mesh_file(path, scale)
    return mesh, _wall_thickness(mesh)


def _mesh_file(building, base_dir: Path) -> tuple[trimesh.Trimesh, float]:
    path = Path(base_dir) / building.file
    try:
        mtime = path.stat().st_mtime_ns
    except OSError:
        mtime = -1
    try:
        mesh, thickness = _cached_mesh_file(str(path), float(building.scale), mtime)
    except GeometryError as exc:
        raise GeometryError(f"building {building.name!r}: {exc}", [building.name]) from None
    return mesh.copy(), thickness


def _wall_thickness(mesh: trimesh.Trimesh) -> float:
    """Thinnest wall of a closed mesh: inward rays from face centroids to the opposite surface.

    The area-weighted ``THICKNESS_AREA_FRACTION`` quantile of the ray lengths,
    capped by the smallest bounding-box extent.
    """
    extent = float(mesh.extents.min())
    centres, normals = mesh.triangles_center, mesh.face_normals
    hits, ray, face = mesh.ray.intersects_location(centres, -normals, multiple_hits=True)
    lengths = np.linalg.norm(hits - centres[ray], axis=1)
    beyond = (face != ray) & (lengths > 1e-9 * mesh.scale)  # not the face the ray starts on
    nearest = np.full(len(centres), np.inf)
    np.minimum.at(nearest, ray[beyond], lengths[beyond])
    hit = np.isfinite(nearest)
    if not hit.any():
        return extent
    order = np.argsort(nearest[hit])
    weights = np.cumsum(mesh.area_faces[hit][order])
    quantile = nearest[hit][order][np.searchsorted(weights, THICKNESS_AREA_FRACTION * weights[-1])]
    return float(min(quantile, extent))


# ------------------------------------------------------------- buildings, world

def _validate(building) -> None:
    """Raise :class:`GeometryError` for dimensions the scenario types cannot rule out."""
    reason = None
    if building.shape == "tunnel" and (building.opening[0] >= building.size[1]
                                       or building.opening[1] >= building.size[2]):
        reason = (f"the opening {list(building.opening)} must be narrower and lower than the block "
                  f"(width {building.size[1]}, height {building.size[2]})")
    elif building.shape == "torus" and building.minor_radius >= building.major_radius:
        reason = f"minor_radius {building.minor_radius} must be smaller than major_radius {building.major_radius}"
    elif building.shape == "torus" and not np.linalg.norm(building.axis) > 0:
        reason = "the torus axis must not be the zero vector"
    if reason:
        raise GeometryError(f"building {building.name!r}: {reason}", [building.name])


def min_thickness(building, base_dir: Path = Path(".")) -> float:
    """Thinnest wall of a building in metres (the panel size never exceeds it).

    box: its smallest side; prism: min(height, smallest width of the polygon);
    cylinder: min(diameter, height); gate: min(thickness, depth); torus: the
    minor diameter; tunnel: min(length, side wall, roof); mesh: an inward-ray
    estimate (see :func:`_wall_thickness`).  ``base_dir`` resolves mesh files.
    """
    _validate(building)
    shape = building.shape
    if shape == "box":
        return float(min(building.size))
    if shape == "prism":
        return float(min(building.height, _prism_width(building.sides, building.radius)))
    if shape == "cylinder":
        return float(min(2.0 * building.radius, building.height))
    if shape == "gate":
        return float(min(building.thickness, building.depth))
    if shape == "torus":
        return float(2.0 * building.minor_radius)
    if shape == "tunnel":
        return float(_tunnel_walls(building.size, building.opening))
    if shape == "mesh":
        return _mesh_file(building, base_dir)[1]
    raise GeometryError(f"building {building.name!r}: unknown shape {shape!r}", [building.name])


def _rotation_z_to(axis: Sequence[float]) -> np.ndarray:
    """(4, 4) rotation taking +z onto the unit vector along ``axis``."""
    axis = np.asarray(axis, dtype=float)
    return trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis / np.linalg.norm(axis))


def _pose(building) -> np.ndarray:
    """(4, 4) local -> world ENU: (torus: +z onto its axis), yaw about +z, then translate to center."""
    pose = trimesh.transformations.rotation_matrix(math.radians(building.yaw_deg), [0.0, 0.0, 1.0])
    if building.shape == "torus":
        pose = pose @ _rotation_z_to(building.axis)
    pose[:3, 3] = building.center
    return pose


def _local_solid(building, panel: float, base_dir: Path) -> tuple[trimesh.Trimesh, bool]:
    """(solid in the local frame, already final?) for one building at the effective ``panel``."""
    shape = building.shape
    if shape == "box":
        return _box_coarse(building.size), False
    if shape == "prism":
        return _extrude(_regular_polygon(building.sides, building.radius), building.height), False
    if shape == "cylinder":
        return _cylinder_coarse(building.radius, building.height, panel), False
    if shape == "gate":
        b = building
        return _arch_coarse(b.depth, b.width + 2.0 * b.thickness, b.height + b.thickness,
                            b.width, b.height), False
    if shape == "tunnel":
        return _arch_coarse(*building.size, *building.opening), False
    if shape == "torus":
        return _torus_mesh(building.major_radius, building.minor_radius, panel), True
    if shape == "mesh":
        mesh = _mesh_file(building, base_dir)[0]
        lo, hi = mesh.bounds
        # the file's footprint centre and lowest point become the base centre
        mesh.apply_translation([-(lo[0] + hi[0]) / 2.0, -(lo[1] + hi[1]) / 2.0, -lo[2]])
        return mesh, False
    raise GeometryError(f"building {building.name!r}: unknown shape {shape!r}", [building.name])


def grown(building, margin_m: float):
    """The building grown outward by ``margin_m`` metres: the body that guidance steers around.

    Potential-flow paths graze the body they avoid, so guidance solves for
    buildings grown by a standoff (the drone radius plus a margin) and the
    drone's centre stays about that far from the real surface.  Primitives
    grow exactly (sides out, roof up, openings in; the base stays on the
    ground); a mesh file is offset along its vertex normals in
    :func:`_local_solid`.  Raises :class:`GeometryError` when an opening closes.
    """
    m = float(margin_m)
    if m == 0.0 or building.shape == "mesh":
        return building
    shape, b = building.shape, building
    if shape == "box":
        update = {"size": (b.size[0] + 2 * m, b.size[1] + 2 * m, b.size[2] + m)}
    elif shape == "prism":
        update = {"radius": b.radius + m / math.cos(math.pi / b.sides), "height": b.height + m}
    elif shape == "cylinder":
        update = {"radius": b.radius + m, "height": b.height + m}
    elif shape == "gate":
        update = {"width": b.width - 2 * m, "height": b.height - m,
                  "thickness": b.thickness + 2 * m, "depth": b.depth + 2 * m}
        opening = (update["width"], update["height"])
    elif shape == "tunnel":
        update = {"size": (b.size[0] + 2 * m, b.size[1] + 2 * m, b.size[2] + m),
                  "opening": (b.opening[0] - 2 * m, b.opening[1] - m)}
        opening = update["opening"]
    elif shape == "torus":
        update = {"minor_radius": b.minor_radius + m}
        opening = (b.major_radius - update["minor_radius"],)
    else:
        raise GeometryError(f"building {b.name!r}: unknown shape {shape!r}", [b.name])
    if shape in ("gate", "tunnel", "torus") and min(opening) <= 0.0:
        raise GeometryError(f"building {b.name!r}: its opening closes when grown by the guidance standoff "
                            f"{m:.3g} m (drone radius plus guidance.standoff_margin): make it wider", [b.name])
    return b.model_copy(update=update)


def _offset_along_normals(mesh: trimesh.Trimesh, margin_m: float) -> trimesh.Trimesh:
    """A closed mesh pushed outward by ``margin_m`` along its (area-weighted) vertex normals."""
    grown_mesh = mesh.copy()
    grown_mesh.vertices = mesh.vertices + margin_m * mesh.vertex_normals
    lo = grown_mesh.vertices[:, 2].min()
    if lo < mesh.vertices[:, 2].min():  # the base stays on the ground, as for primitives
        grown_mesh.vertices[:, 2] = np.maximum(grown_mesh.vertices[:, 2], mesh.vertices[:, 2].min())
    return grown_mesh


def _world_solid(building, panel_size: float, base_dir: Path,
                 standoff_m: float = 0.0) -> tuple[trimesh.Trimesh, bool, float, float]:
    """(world solid, final?, effective panel, thickness) of one building."""
    building = grown(building, standoff_m)
    thickness = min_thickness(building, base_dir) + (2.0 * standoff_m if building.shape == "mesh" else 0.0)
    panel = _effective_panel(panel_size, thickness)
    solid, final = _local_solid(building, panel, base_dir)
    if building.shape == "mesh" and standoff_m > 0.0:
        solid = _offset_along_normals(solid, standoff_m)
    solid.apply_transform(_pose(building))
    return solid, final, panel, thickness


def building_mesh(building, panel_size: float, base_dir: Path = Path(".")) -> trimesh.Trimesh:
    """One building of a scenario as a refined, watertight, outward mesh in world ENU metres.

    The building is scaled (mesh files), yawed by ``yaw_deg`` about +z (a
    torus's +z is first turned onto its ``axis``, given before yaw) and moved
    to ``center``.  Edges are at most min(panel_size, min_thickness(building)).
    """
    solid, final, panel, _ = _world_solid(building, panel_size, base_dir)
    try:
        return _finish(solid, panel, f"building {building.name!r}", final)
    except GeometryError as exc:
        raise GeometryError(str(exc), [building.name]) from None


@dataclass(frozen=True)
class BuildingMesh:
    """One solid of the scene: a building, or several that touch, fused into one."""

    names: tuple[str, ...]
    shapes: tuple[str, ...]
    mesh: trimesh.Trimesh
    """world ENU metres, watertight, outward, refined; shared by every caller: copy() before changing it"""
    panel_size: float
    """the edge length actually used, m"""
    min_thickness: float
    """the thinnest wall among the buildings, m"""


def _manifold(mesh: trimesh.Trimesh):
    import manifold3d

    solid = manifold3d.Manifold(manifold3d.Mesh64(
        vert_properties=np.ascontiguousarray(mesh.vertices, dtype=np.float64),
        tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint64)))
    return solid


def _union(meshes: Sequence[trimesh.Trimesh], what: str, names: Sequence[str] = (),
           separate_ok: bool = False) -> trimesh.Trimesh:
    """Boolean union of closed meshes, else :class:`GeometryError` naming ``what``.

    The union must be ONE solid, or with ``separate_ok`` several solids at
    least ``TOUCH_TOLERANCE_M`` apart.
    """
    import manifold3d

    solids = [_manifold(m) for m in meshes]
    fused = manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add)
    if fused.status() != manifold3d.Error.NoError or fused.is_empty():
        raise GeometryError(f"{what}: the boolean union failed ({fused.status()})", names)
    bodies = fused.decompose()
    if len(bodies) > 1:
        gap = min(a.min_gap(b, 2.0 * TOUCH_TOLERANCE_M) for i, a in enumerate(bodies) for b in bodies[i + 1:])
        if not (separate_ok and gap >= TOUCH_TOLERANCE_M):
            how = (f"are {gap * 1000:.1f} mm apart (closer than {TOUCH_TOLERANCE_M * 1000:g} mm)" if gap > 0
                   else "touch only along an edge or at a corner")
            raise GeometryError(f"{what} {how} and cannot be merged into one solid: "
                                "move them apart or let them overlap", names)
    out = fused.simplify(UNION_SIMPLIFY_M).to_mesh64()
    mesh = trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3], np.asarray(out.tri_verts, dtype=np.int64),
                           process=True)
    return _check_solid(mesh, what)


def _touching(a: trimesh.Trimesh, b: trimesh.Trimesh) -> bool:
    """True when two closed meshes overlap, touch or are closer than ``TOUCH_TOLERANCE_M``."""
    (alo, ahi), (blo, bhi) = a.bounds, b.bounds
    if (alo > bhi + TOUCH_TOLERANCE_M).any() or (blo > ahi + TOUCH_TOLERANCE_M).any():
        return False
    return _manifold(a).min_gap(_manifold(b), 2.0 * TOUCH_TOLERANCE_M) < TOUCH_TOLERANCE_M


@functools.lru_cache(maxsize=16)
def scene_meshes(scenario: "Scenario", standoff_m: float = 0.0) -> tuple[BuildingMesh, ...]:
    """Every building of the scenario meshed in world ENU; touching buildings fused into one solid.

    Groups of buildings that overlap, touch or come closer than
    ``TOUCH_TOLERANCE_M`` are united by a boolean union; a group that does not
    fuse into one solid raises :class:`GeometryError` naming its buildings.
    Results are in scenario order (a group at its first building) and cached
    per scenario: treat the meshes as read-only.  With ``standoff_m`` > 0 the
    buildings are first :func:`grown` by it (the bodies guidance solves for,
    meshed at guidance.flow_panel_size where set); grown buildings that come
    to touch are fused like touching buildings.
    """
    buildings = scenario.buildings
    guidance = scenario.guidance
    panel_size = (guidance.flow_panel_size or guidance.panel_size) if standoff_m > 0 else guidance.panel_size
    solids = [_world_solid(b, panel_size, scenario.base_dir, standoff_m) for b in buildings]
    parent = list(range(len(buildings)))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for i in range(len(buildings)):
        for j in range(i + 1, len(buildings)):
            if _touching(solids[i][0], solids[j][0]):
                parent[root(j)] = root(i)
    groups: dict[int, list[int]] = {}
    for i in range(len(buildings)):
        groups.setdefault(root(i), []).append(i)

    out = []
    for members in sorted(groups.values(), key=lambda g: g[0]):
        names = tuple(buildings[i].name for i in members)
        quoted = [repr(n) for n in names]
        what = (f"buildings {', '.join(quoted[:-1])} and {quoted[-1]}" if len(names) > 1
                else f"building {quoted[0]}")
        panel = min(solids[i][2] for i in members)
        thickness = min(solids[i][3] for i in members)
        try:
            if len(members) == 1:
                solid, final = solids[members[0]][:2]
                mesh = _finish(solid, panel, what, final)
            else:
                mesh = _finish(_union([solids[i][0] for i in members], what, names), panel, what)
        except GeometryError as exc:
            raise GeometryError(str(exc), names) from None
        log.debug("%s: %d triangles at panel %.3f m", what, len(mesh.faces), panel)
        out.append(BuildingMesh(names=names, shapes=tuple(buildings[i].shape for i in members),
                                mesh=mesh, panel_size=panel, min_thickness=thickness))
    return tuple(out)


# ------------------------------------------------------------------- clearance

#: Hull face normals are merged when equal to this many decimals (the triangles of one flat face).
_PLANE_DECIMALS = 9


def _bounding_planes(mesh) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (p, 3) and offsets (p,) m of half-spaces n . x <= d that hold the whole ``mesh``.

    The planes are the faces of its convex hull and of its axis-aligned box;
    each offset is the mesh's own largest vertex height, so every vertex (and
    so the closed mesh) is inside every half-space whatever the hull's rounding.
    """
    vertices = np.asarray(mesh.vertices, dtype=float)
    normals = [np.eye(3), -np.eye(3)]
    try:
        normals.append(np.asarray(mesh.convex_hull.face_normals, dtype=float))
    except RuntimeError as exc:  # qhull refuses flat point sets (QhullError): the box planes still bound them
        log.debug("no convex hull for a clearance bound (%s); using the bounding box", exc)
    normals = np.unique(np.round(np.concatenate(normals), _PLANE_DECIMALS), axis=0)
    length = np.linalg.norm(normals, axis=1)
    keep = length > 0.5  # a degenerate hull face has a zero normal
    normals = normals[keep] / length[keep, None]
    return normals, (vertices @ normals.T).max(axis=0)


class HullBounds:
    """Lower bounds of the signed distance to each of several closed meshes, in one matrix product.

    Each mesh lies inside the convex polytope of its convex hull's and
    bounding box's face planes, so the largest signed plane distance (the
    polytope's own signed distance inside it, a lower bound of it outside)
    never exceeds the distance to the mesh. It is tight off the hull's faces,
    loose at its edges and corners and inside openings.
    """

    def __init__(self, meshes: Sequence[trimesh.Trimesh]):
        planes = [_bounding_planes(m) for m in meshes] or [(np.zeros((0, 3)), np.zeros(0))]
        self._normals = np.concatenate([n for n, _ in planes]).T.copy()         # (3, P) unit outward normals
        self._offsets = np.concatenate([d for _, d in planes])                  # (P,) m
        self._starts = np.cumsum([0] + [len(d) for _, d in planes[:-1]])        # (B,) first plane of each mesh
        #: the same as (normals (3, P), offsets (P,), first plane (B,) int64), for compiled kernels
        self.planes = (self._normals, self._offsets, self._starts.astype(np.int64))

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """points (m, 3) -> (m, B) a lower bound of the signed distance to each mesh, m (B >= 1 meshes)."""
        height = points @ self._normals
        height -= self._offsets
        return np.maximum.reduceat(height, self._starts, axis=1)


class ClearanceField:
    """Exact signed distance from points to a set of closed triangle meshes.

    Distances are exact point-triangle distances over all triangles, evaluated
    as one matrix product plus a few elementwise passes; the sign comes from
    the angle-weighted pseudo-normal of the nearest feature (face, edge or
    vertex), which is exact for closed, outward meshes (Baerentzen & Aanaes).

    meshes : sequence of closed, outward trimesh.Trimesh (world metres).
    Calling it with points (m, 3) returns (m,) metres, negative inside a mesh
    (+inf everywhere when there are no meshes).
    """

    def __init__(self, meshes: Sequence[trimesh.Trimesh]):
        meshes = [m for m in meshes if len(m.faces)]
        self._n = sum(len(m.faces) for m in meshes)
        self.kernel_arrays = None
        if not meshes:
            return
        triangles = np.concatenate([m.triangles for m in meshes])
        self._origin = triangles.reshape(-1, 3).mean(axis=0)
        tri = triangles - self._origin
        n = len(tri)
        corners = tri.transpose(1, 0, 2)  # (3, n, 3): corner k of every triangle
        edge = np.roll(corners, -1, axis=0) - corners  # edge k runs from corner k to corner k + 1
        raw_normal = np.cross(edge[0], -edge[2])
        area2 = np.linalg.norm(raw_normal, axis=1)
        flat = area2 <= 1e-14 * np.maximum((edge**2).sum(-1).max(axis=0), 1e-300)
        unit = raw_normal / np.where(flat, 1.0, area2)[:, None]
        unit[flat] = 0.0
        inward = np.cross(unit[None], edge)  # (3, n, 3) in-plane normals pointing into the triangle
        # points p enter through p @ columns: -2 corner, edge, inward, normal
        self._columns = np.concatenate([-2.0 * corners.reshape(-1, 3), edge.reshape(-1, 3),
                                        inward.reshape(-1, 3), unit]).T.copy()
        self._corner_sq = (corners**2).sum(-1).ravel()
        self._corner_dot_edge = (corners * edge).sum(-1).ravel()
        edge_sq = (edge**2).sum(-1).ravel()
        self._edge_sq = edge_sq
        self._inv_edge_sq = np.where(edge_sq > 0, 1.0 / np.where(edge_sq > 0, edge_sq, 1.0), 0.0)
        inward_offset = (inward * corners).sum(-1)
        inward_offset[:, flat] = 1.0  # a degenerate triangle has no interior: the test always fails
        self._inward_offset = inward_offset.ravel()
        self._plane_offset = (unit * corners[0]).sum(-1)
        self._unit = unit
        self._edge_normal, self._vertex_normal = self._pseudo_normals(meshes)
        #: everything :meth:`nearest` reads, for a compiled twin (pgflow_cli.flow.compiled.signed_distance)
        self.kernel_arrays = (self._origin, self._columns, self._corner_sq, self._corner_dot_edge, self._inv_edge_sq,
                              self._edge_sq, self._inward_offset, self._plane_offset, self._unit,
                              np.ascontiguousarray(self._edge_normal), np.ascontiguousarray(self._vertex_normal))

    @staticmethod
    def _pseudo_normals(meshes: Sequence[trimesh.Trimesh]) -> tuple[np.ndarray, np.ndarray]:
        """Per face slot: edge pseudo-normals (n, 3, 3) of edge k, vertex pseudo-normals (n, 3, 3) of corner k."""
        edge_normals, vertex_normals = [], []
        for mesh in meshes:
            normals = mesh.face_normals
            face_edges = mesh.faces_unique_edges
            per_edge = np.zeros((len(mesh.edges_unique), 3))
            np.add.at(per_edge, face_edges.ravel(), np.repeat(normals, 3, axis=0))
            edge_normals.append(per_edge[face_edges])
            per_vertex = np.zeros((len(mesh.vertices), 3))
            np.add.at(per_vertex, mesh.faces.ravel(),
                      (mesh.face_angles[..., None] * normals[:, None, :]).reshape(-1, 3))
            vertex_normals.append(per_vertex[mesh.faces])
        return np.concatenate(edge_normals), np.concatenate(vertex_normals)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """points (m, 3) world metres -> (m,) signed distance to the nearest surface, negative inside."""
        return self.nearest(points)[0]

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points (m, 3) -> (signed distance (m,), outward unit direction (m, 3)).

        The direction is the gradient of the signed distance: away from the
        nearest surface point outside, towards it inside (zero with no meshes).
        """
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        if self._n == 0 or len(points) == 0:
            return np.full(len(points), np.inf), np.zeros((len(points), 3))
        points = points - self._origin
        chunk = max(1, _CHUNK_ELEMENTS // (10 * self._n))
        parts = [self._signed(points[i:i + chunk]) for i in range(0, len(points), chunk)]
        return np.concatenate([d for d, _ in parts]), np.concatenate([u for _, u in parts])

    def _signed(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n, m = self._n, len(p)
        g = p @ self._columns  # (m, 10 n), columns grouped [edge slot k][triangle]
        # squared distance to each edge segment k: |p - a_k|^2 - t (2 (p - a_k).e_k - t |e_k|^2)
        to_corner_sq = g[:, :3 * n]
        to_corner_sq += self._corner_sq
        to_corner_sq += (p * p).sum(1)[:, None]
        along = g[:, 3 * n:6 * n]
        along -= self._corner_dot_edge
        t = along * self._inv_edge_sq
        np.clip(t, 0.0, 1.0, out=t)
        edge_sq = t * self._edge_sq
        np.subtract(2.0 * along, edge_sq, out=edge_sq)
        edge_sq *= t
        np.subtract(to_corner_sq, edge_sq, out=edge_sq)
        nearest_edge = np.minimum(np.minimum(edge_sq[:, :n], edge_sq[:, n:2 * n]), edge_sq[:, 2 * n:])
        # the foot of the perpendicular is inside triangle j when all three in-plane tests pass
        side = g[:, 6 * n:9 * n]
        side -= self._inward_offset
        inside = np.minimum(np.minimum(side[:, :n], side[:, n:2 * n]), side[:, 2 * n:]) >= 0.0
        height = g[:, 9 * n:]
        height -= self._plane_offset  # (m, n) signed height above each plane
        dist_sq = np.where(inside, height * height, nearest_edge)
        j = dist_sq.argmin(axis=1)
        rows = np.arange(m)
        distance = np.sqrt(np.maximum(dist_sq[rows, j], 0.0))

        # sign from the pseudo-normal of the nearest feature of the nearest triangle
        slots = j[:, None] + n * np.arange(3)[None]
        k = edge_sq[rows[:, None], slots].argmin(axis=1)
        column = k * n + j
        tk = t[rows, column]
        normal = np.where((tk <= 0.0)[:, None], self._vertex_normal[j, k],
                          np.where((tk >= 1.0)[:, None], self._vertex_normal[j, (k + 1) % 3],
                                   self._edge_normal[j, k]))
        foot = -0.5 * self._columns[:, column].T + tk[:, None] * self._columns[:, 3 * n + column].T
        offset = p - foot
        face_inside = inside[rows, j][:, None]
        normal = np.where(face_inside, self._unit[j], normal)
        offset = np.where(face_inside, height[rows, j][:, None] * self._unit[j], offset)
        sign = np.where((offset * normal).sum(1) < 0.0, -1.0, 1.0)
        length = np.linalg.norm(offset, axis=1)
        outward = np.where((length > 0.0)[:, None], offset / np.where(length > 0.0, length, 1.0)[:, None],
                           normal / np.maximum(np.linalg.norm(normal, axis=1), 1e-300)[:, None])
        return sign * distance, sign[:, None] * outward


def clearance(points: np.ndarray, meshes: Sequence[trimesh.Trimesh]) -> np.ndarray:
    """points (m, 3) -> (m,) metres to the nearest building surface, negative inside a building.

    Builds a :class:`ClearanceField` each call; keep one when asking repeatedly.
    """
    return ClearanceField(meshes)(points)
