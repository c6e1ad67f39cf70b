"""Planar regions -> near-equilateral triangles, in a facet's own 2-D frame.

One planar facet of a coarse solid, given as its boundary nodes (already split
to the node spacing) and triangles covering it exactly, is filled by
:func:`mesh_region` (a staggered lattice, Laplacian smoothing, Delaunay, and
midpoint insertion of over-long edges) or, where that loses the boundary, by
:func:`constrained_fill` (a constrained Delaunay triangulation of the boundary
nodes alone).  Both return None rather than a triangulation that does not keep
every boundary segment, so the facets of a solid stay watertight together.
"""

from __future__ import annotations

import math

import numpy as np

SEED_MARGIN = 0.3
"""Interior lattice nodes closer than this many spacings to a facet boundary are dropped
(the half-shifted rows of a structured lattice sit half a spacing from the side walls)."""

SMOOTHING_MARGIN = 0.3
"""Laplacian smoothing may move an interior node no closer than this many spacings to the boundary."""

SMOOTHING_ITERATIONS = 2
"""Laplacian smoothing sweeps per facet and insertion round (each followed by a fresh Delaunay)."""

MAX_INSERTION_ROUNDS = 6
"""Rounds of inserting midpoints of over-long interior edges into a facet; leftovers go to refine()."""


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


def mesh_region(nodes: np.ndarray, segments: np.ndarray, region: np.ndarray,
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


def constrained_fill(nodes: np.ndarray, segments: np.ndarray,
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
