"""Mesh files (STL/OBJ/PLY/GLB) as building solids: reading, wall thickness, growing.

A file is read as one closed, outward solid (several bodies are fused);
:func:`mesh_file` caches each file's solid and wall thickness by path, scale
and modification time, so a scenario's buildings and its grown guidance bodies
read a file once.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import trimesh

from pgflow_cli.geometry.solid import GeometryError, check_solid, require_positive, union

THICKNESS_AREA_FRACTION = 0.05
"""A mesh file's wall thickness ignores the thinnest 5 % of its surface (knife edges, wedge tips)."""

MESH_SUFFIXES = (".stl", ".obj", ".ply", ".glb", ".gltf")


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
    require_positive(scale=scale)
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
        mesh = union([_outward(body) for body in bodies], f"{path}: its {len(bodies)} bodies",
                      separate_ok=True)
    return check_solid(_outward(mesh), str(path))


def _outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """``mesh`` turned outward in place when it is consistently wound inside out."""
    if mesh.is_winding_consistent and mesh.volume < 0:
        mesh.invert()
    return mesh


@functools.lru_cache(maxsize=32)
def _cached_mesh_file(path: str, scale: float, mtime_ns: int) -> tuple[trimesh.Trimesh, float]:
    """The loaded solid and its wall thickness, cached by path, scale and modification time."""
    mesh = load_mesh_file(path, scale)
    return mesh, _wall_thickness(mesh)


def mesh_file(building, base_dir: Path) -> tuple[trimesh.Trimesh, float]:
    """(a copy of the solid, its wall thickness m) of a mesh-file building, its errors naming the building."""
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


def offset_along_normals(mesh: trimesh.Trimesh, margin_m: float) -> trimesh.Trimesh:
    """A closed mesh pushed outward by ``margin_m`` along its (area-weighted) vertex normals."""
    grown_mesh = mesh.copy()
    grown_mesh.vertices = mesh.vertices + margin_m * mesh.vertex_normals
    lo = grown_mesh.vertices[:, 2].min()
    if lo < mesh.vertices[:, 2].min():  # the base stays on the ground, as for primitives
        grown_mesh.vertices[:, 2] = np.maximum(grown_mesh.vertices[:, 2], mesh.vertices[:, 2].min())
    return grown_mesh
