"""What every building solid is, and how solids are combined.

A building solid is ONE closed, consistently wound, outward-facing triangle
mesh with no degenerate triangles (:func:`check_solid`); a :class:`GeometryError`
names the building(s) and the reason when a solid cannot be made.  Solids that
touch or overlap are fused by a boolean union (manifold3d, :func:`union`), or
refused.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import trimesh

TOUCH_TOLERANCE_M = 0.01
"""Buildings closer than this are treated as touching: merged, or refused if they do not fuse."""

UNION_SIMPLIFY_M = 0.002
"""A union's features shorter than this (slivers where two surfaces meet) are collapsed; surfaces move less."""


class GeometryError(ValueError):
    """A building cannot be meshed; ``str(error)`` names the building(s) and the reason."""

    def __init__(self, message: str, buildings: Sequence[str] = ()):
        super().__init__(message)
        self.buildings = tuple(buildings)


# ----------------------------------------------------------------- mesh checks

def check_solid(mesh: trimesh.Trimesh, what: str) -> trimesh.Trimesh:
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


def effective_panel(panel_size: float, thickness: float) -> float:
    """The panel size actually used: never coarser than the thinnest wall."""
    if not panel_size > 0:
        raise GeometryError(f"panel_size must be positive, got {panel_size}")
    return min(float(panel_size), float(thickness))


def require_positive(**values: float) -> None:
    """Raise :class:`GeometryError` naming the first of ``values`` (name=value) that is not > 0."""
    for name, value in values.items():
        if not value > 0:
            raise GeometryError(f"{name} must be positive, got {value}")


# ---------------------------------------------------------------------- union

def manifold(mesh: trimesh.Trimesh):
    """The manifold3d solid of a closed mesh (float64 vertices), for unions and gaps."""
    import manifold3d

    solid = manifold3d.Manifold(manifold3d.Mesh64(
        vert_properties=np.ascontiguousarray(mesh.vertices, dtype=np.float64),
        tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint64)))
    return solid


def union(meshes: Sequence[trimesh.Trimesh], what: str, names: Sequence[str] = (),
          separate_ok: bool = False) -> trimesh.Trimesh:
    """Boolean union of closed meshes, else :class:`GeometryError` naming ``what``.

    The union must be ONE solid, or with ``separate_ok`` several solids at
    least ``TOUCH_TOLERANCE_M`` apart.
    """
    import manifold3d

    solids = [manifold(m) for m in meshes]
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
    return check_solid(mesh, what)


def touching(a: trimesh.Trimesh, b: trimesh.Trimesh) -> bool:
    """True when two closed meshes overlap, touch or are closer than ``TOUCH_TOLERANCE_M``."""
    (alo, ahi), (blo, bhi) = a.bounds, b.bounds
    if (alo > bhi + TOUCH_TOLERANCE_M).any() or (blo > ahi + TOUCH_TOLERANCE_M).any():
        return False
    return manifold(a).min_gap(manifold(b), 2.0 * TOUCH_TOLERANCE_M) < TOUCH_TOLERANCE_M
