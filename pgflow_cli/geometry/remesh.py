"""Coarse solids -> panels of about the panel size: facet remeshing, then edge bisection.

1. :func:`remesh`: every planar facet (coplanar faces) is re-triangulated with
   near-equilateral triangles of about the panel size
   (:mod:`pgflow_cli.geometry.triangulate`); edges shared by two facets carry
   the same nodes, so the result stays watertight;
2. :func:`refine`: conforming edge bisection until no edge is longer than the
   panel size.

:func:`finish` does both and checks the result is still a valid solid.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import trimesh

from pgflow_cli.geometry.solid import GeometryError, check_solid
from pgflow_cli.geometry.triangulate import constrained_fill, mesh_region

log = logging.getLogger(__name__)

NODE_SPACING_FRACTION = 0.89
"""Node spacing / panel size in :func:`remesh`: below 1/hypot(1/2, 1), so the slanted edges of a
staggered lattice with both spacings at most this stay within the panel size."""

COPLANAR_ANGLE_RAD = 1e-7
"""Adjacent faces whose normals differ by less than this belong to one planar facet."""

MAX_REFINE_PASSES = 64
"""Bisection passes of :func:`refine`; each halves the longest edges, so 64 is never reached in practice."""


def finish(coarse: trimesh.Trimesh, panel: float, what: str, final: bool = False) -> trimesh.Trimesh:
    """Remesh a coarse solid's facets and refine to ``panel`` (unless ``final``), then check it."""
    return check_solid(coarse if final else refine(remesh(coarse, panel), panel), what)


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
    meshed = mesh_region(nodes2d, local, region2d, spacing, panel)
    if meshed is not None:
        return [lift(node_ids, meshed)]
    meshed = constrained_fill(nodes2d, local, region2d)
    if meshed is not None:
        log.debug("a facet of %d triangles meshed from its boundary nodes only", len(members))
        return [lift(node_ids, meshed)]
    if len(members) == 1:
        return None
    pieces = []
    for face in members:
        node_ids, nodes2d, local, region2d = region([face], mesh.faces_unique_edges[face])
        meshed = mesh_region(nodes2d, local, region2d, spacing, panel)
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
