"""Every distance from points to the buildings, from cheap bounds to exact signed distances.

- :func:`box_distance`, :func:`signed_box_distance`, :func:`inside_box`: to
  axis-aligned boxes (a closed mesh lies inside its bounding box, so these
  never exceed its clearance);
- :class:`HullBounds`: lower bounds from each mesh's convex hull planes, one
  matrix product for all meshes;
- :class:`ClearanceField` / :func:`clearance`: exact signed distances to closed
  meshes, fast enough for every tick of the guidance loop;
- :class:`NearClearance` / :func:`building_clearance`: exact near the buildings
  and a cheap bound farther out, which is all a per-tick contact check needs.

Points are (m, 3) world ENU metres; distances are metres, negative inside.
"""

from __future__ import annotations

import logging
import math
from typing import Callable, Sequence

import numpy as np
import trimesh

log = logging.getLogger(__name__)

_CHUNK_ELEMENTS = 4_000_000
"""Largest (points x triangle-columns) block :class:`ClearanceField` evaluates at once (about 32 MB)."""


# ----------------------------------------------------------------------- boxes

def box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(m, b) distance from points (m, 3) to boxes (b, 2, 3) (low, high corners), 0 inside, m."""
    dist_sq = np.zeros((len(points), len(boxes)))
    for d in range(3):
        gap = np.maximum(boxes[None, :, 0, d] - points[:, None, d], points[:, None, d] - boxes[None, :, 1, d])
        np.maximum(gap, 0.0, out=gap)
        gap *= gap
        dist_sq += gap
    return np.sqrt(dist_sq)


def signed_box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(m, b) signed distance from points (m, 3) to boxes (b, 2, 3), negative inside, m."""
    gap = np.maximum(boxes[:, 0] - points[:, None, :], points[:, None, :] - boxes[:, 1])   # (m, b, 3)
    outside = np.linalg.norm(np.maximum(gap, 0.0), axis=2)
    return outside + np.minimum(gap.max(axis=2), 0.0)


def inside_box(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(..., 3) points -> (...,) True where inside ``box`` (2, 3) (its low and high corner), faces included.

    NaN (a lost pose) is outside. The one point-in-box test: arena, geofence, pre-flight.
    """
    points = np.asarray(points, dtype=float)
    return np.logical_and.reduce((points >= box[0]) & (points <= box[1]), axis=-1)   # np.all, without its overhead


# ------------------------------------------------------------------ hull bounds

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


# ------------------------------------------------------------------ exact field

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


# ------------------------------------------------------------ per-tick clearance

#: clearance (m,) in metres of points (m, 3) to the nearest building; negative inside
ClearanceFn = Callable[[np.ndarray], np.ndarray]

# exact clearances are computed this many points at a time while searching for the smallest
_MINIMUM_CHUNK = 64


def building_clearance(meshes: Sequence, reach_m: float | None = None) -> ClearanceFn | None:
    """Clearance (m,) of points (m, 3) to the nearest of ``meshes`` (negative inside); None without buildings.

    ``meshes`` are :class:`pgflow_cli.geometry.BuildingMesh` or anything else with
    a ``mesh`` trimesh in world ENU metres (a log's stored meshes).  With
    ``reach_m`` the result is exact only where it is below ``reach_m``
    (:class:`NearClearance`), which is all a per-tick contact check needs.
    """
    if not meshes:
        return None
    if reach_m is not None:
        return NearClearance([m.mesh for m in meshes], reach_m)
    return ClearanceField([m.mesh for m in meshes])


class NearClearance:
    """Building clearance that is exact near the buildings and a cheap lower bound elsewhere.

    A point farther than ``reach_m`` from every building's bounding box gets
    its signed distance to the nearest box, which never exceeds its true clearance;
    so every answer below ``reach_m`` is exact, and an answer at or above it
    guarantees at least that much room.  Exact distances come from one
    :class:`ClearanceField` per building, evaluated only
    for the points near it.  :meth:`lower_bound` is a cheaper bound still
    (no exact distance at all), for checks that can do with less.
    """

    def __init__(self, meshes: Sequence, reach_m: float):
        self.reach_m = float(reach_m)
        self._boxes = np.array([m.bounds for m in meshes], dtype=float).reshape(-1, 2, 3)   # (B, 2, 3)
        self._fields = [ClearanceField([m]) for m in meshes]
        self._hull_bounds = HullBounds(meshes)

    def lower_bound(self, points: np.ndarray) -> np.ndarray:
        """points (m, 3) -> (m,) a cheap lower bound of the clearance (m) at any distance (+inf without buildings).

        The nearest building's :class:`HullBounds`: one matrix product for all
        buildings. Rounding may lift it by ~1e-15 m per metre of coordinates,
        which a caller's slack must absorb.
        """
        points = np.atleast_2d(np.asarray(points, dtype=float))
        if not len(self._fields):
            return np.full(len(points), np.inf)
        return self._hull_bounds(points).min(axis=1)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """points (m, 3) -> (m,) clearance, exact where below ``reach_m``."""
        points = np.atleast_2d(np.asarray(points, dtype=float))
        distance = signed_box_distance(points, self._boxes)
        near = distance < self.reach_m
        for b in np.flatnonzero(near.any(axis=0)):
            distance[near[:, b], b] = self._fields[b](points[near[:, b]])
        return distance.min(axis=1)

    def minimum(self, points: np.ndarray) -> float:
        """The exact smallest clearance over points (m, 3), at any distance.

        Points are visited nearest box first; since a box distance never
        exceeds the clearance, the search stops once the boxes are farther
        than the best clearance found.
        """
        points = np.atleast_2d(np.asarray(points, dtype=float))
        distance = signed_box_distance(points, self._boxes)
        best = math.inf
        for b, field in enumerate(self._fields):
            order = np.argsort(distance[:, b], kind="stable")
            for start in range(0, len(order), _MINIMUM_CHUNK):
                chunk = order[start:start + _MINIMUM_CHUNK]
                if distance[chunk[0], b] >= best:
                    break
                best = min(best, float(field(points[chunk]).min()))
        return best
