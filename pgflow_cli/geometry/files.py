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
from pgflow_cli.reading import InputFileError, check_file, shown

THICKNESS_AREA_FRACTION = 0.05
"""A mesh file's wall thickness ignores the thinnest 5 % of its surface (knife edges, wedge tips)."""

MESH_SUFFIXES = (".stl", ".obj", ".ply", ".glb", ".gltf")

MAX_MESH_FILE_BYTES = 64 << 20
"""A mesh file is refused over this size before it is read (a binary STL of 64 MiB holds 1.3 M triangles)."""

MAX_FILE_TRIANGLES = 100_000
"""... and over this many triangles once read: decimate it (it is remeshed at the panel size anyway)."""

THICKNESS_RAYS = 256
"""At most this many faces (evenly spread through the file's order) cast the inward wall-thickness rays."""

RAY_CANDIDATES = 1_000_000
"""Rays are tested against every face in batches of at most this many (ray, face) pairs: ~0.2 GiB at a time."""


def mesh_file_problem(path: Path) -> str | None:
    """Why ``path`` cannot be read as a mesh file (missing, not a regular file, too large, a name too long), or None."""
    try:
        check_file(path, MAX_MESH_FILE_BYTES, "a mesh file")
    except InputFileError as exc:
        return f"{shown(path)}: mesh file not found" if "No such file" in str(exc) else str(exc)
    return None


def load_mesh_file(path: str | Path, scale: float = 1.0) -> trimesh.Trimesh:
    """Read an STL/OBJ/PLY/GLB file as one closed, outward solid, coordinates times ``scale``.

    A scene of several geometries is concatenated (overlapping bodies are fused
    by a boolean union).  Raises :class:`GeometryError` for a missing,
    unreadable, empty or open (not watertight) mesh.
    """
    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise GeometryError(f"{path}: unsupported mesh format {path.suffix!r} (use STL, OBJ, PLY or GLB)")
    problem = mesh_file_problem(path)
    if problem is not None:
        raise GeometryError(problem)
    require_positive(scale=scale)
    try:
        loaded = trimesh.load(path, force="scene")
        parts = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]  # world-placed geometries
        mesh = trimesh.util.concatenate(parts) if parts else None
    except ModuleNotFoundError:
        # trimesh guesses the text encoding of bytes that are not UTF-8 with an optional package:
        # the file is neither a binary mesh nor text, whatever that package would say
        raise GeometryError(f"{path}: not a valid {path.suffix[1:].upper()} file (neither a binary mesh "
                            "nor UTF-8 text)") from None
    except Exception as exc:  # trimesh raises many types for corrupt files; report them all alike
        raise GeometryError(f"{path}: cannot read the mesh: {exc}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise GeometryError(f"{path}: the file holds no triangles")
    if len(mesh.faces) > MAX_FILE_TRIANGLES:
        raise GeometryError(f"{path}: {len(mesh.faces):,} triangles, over the limit of {MAX_FILE_TRIANGLES:,}: "
                            "decimate it in a mesh editor (it is remeshed at the panel size anyway)")
    if not np.isfinite(mesh.vertices).all():
        raise GeometryError(f"{path}: the file holds vertices that are not finite numbers")
    mesh = trimesh.Trimesh(mesh.vertices * float(scale), mesh.faces, process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if not mesh.is_watertight:
        uses = np.bincount(mesh.edges_unique_inverse)
        open_edges, shared = int((uses == 1).sum()), int((uses > 2).sum())
        why = f"{open_edges} open edges" if open_edges else f"{shared} edges shared by more than two triangles"
        raise GeometryError(f"{path}: the mesh is not watertight ({why}); close its holes in a mesh editor")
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

    The area-weighted ``THICKNESS_AREA_FRACTION`` quantile of the ray lengths over
    at most :data:`THICKNESS_RAYS` faces, capped by the smallest bounding-box extent.
    """
    extent = float(mesh.extents.min())
    step = max(1, -(-len(mesh.faces) // THICKNESS_RAYS))
    centres, normals = mesh.triangles_center[::step], mesh.face_normals[::step]
    triangles = mesh.triangles
    nearest = np.full(len(centres), np.inf)
    batch = max(1, RAY_CANDIDATES // len(triangles))
    for first in range(0, len(centres), batch):
        nearest[first:first + batch] = _first_hits(triangles, centres[first:first + batch],
                                                   -normals[first:first + batch], 1e-9 * mesh.scale)
    hit = np.isfinite(nearest)
    if not hit.any():
        return extent
    order = np.argsort(nearest[hit])
    weights = np.cumsum(mesh.area_faces[::step][hit][order])
    quantile = nearest[hit][order][np.searchsorted(weights, THICKNESS_AREA_FRACTION * weights[-1])]
    return float(min(quantile, extent))


def _first_hits(triangles: np.ndarray, origins: np.ndarray, directions: np.ndarray, tolerance: float) -> np.ndarray:
    """(k,) distance along each unit ray to the nearest triangle beyond ``tolerance`` (inf: none); Moller-Trumbore,
    written per component on (k, n) arrays (``np.cross`` on (k, n, 3) is several times slower)."""
    v0 = triangles[:, 0].T[:, None, :]                           # (3, 1, n)
    e1, e2 = triangles[:, 1].T[:, None, :] - v0, triangles[:, 2].T[:, None, :] - v0
    d = directions.T[:, :, None]                                  # (3, k, 1)
    s = origins.T[:, :, None] - v0                                # (3, k, n)
    p = (d[1] * e2[2] - d[2] * e2[1], d[2] * e2[0] - d[0] * e2[2], d[0] * e2[1] - d[1] * e2[0])
    q = (s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0])
    det = e1[0] * p[0] + e1[1] * p[1] + e1[2] * p[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / det
        u = (s[0] * p[0] + s[1] * p[1] + s[2] * p[2]) * inverse
        v = (d[0] * q[0] + d[1] * q[1] + d[2] * q[2]) * inverse
        t = (e2[0] * q[0] + e2[1] * q[1] + e2[2] * q[2]) * inverse
        valid = (np.abs(det) > 1e-300) & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t > tolerance)
    return np.where(valid, t, np.inf).min(axis=1)


def offset_along_normals(mesh: trimesh.Trimesh, margin_m: float) -> trimesh.Trimesh:
    """A closed mesh pushed outward by ``margin_m`` along its (area-weighted) vertex normals."""
    grown_mesh = mesh.copy()
    grown_mesh.vertices = mesh.vertices + margin_m * mesh.vertex_normals
    lo = grown_mesh.vertices[:, 2].min()
    if lo < mesh.vertices[:, 2].min():  # the base stays on the ground, as for primitives
        grown_mesh.vertices[:, 2] = np.maximum(grown_mesh.vertices[:, 2], mesh.vertices[:, 2].min())
    return grown_mesh
