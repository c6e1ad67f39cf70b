"""Point sources and sinks (paper Eq. 2), fluid convention.

A point of strength q at x0 induces q (x - x0) / (4 pi |x - x0|^3): q > 0 is
a source (pushes away), q < 0 a sink (attracts). A point exactly at a source
gets nothing from it. With ``mirror_z=True`` every source also has its mirror
image about z = 0 with the same strength, which makes the plane z = 0 a wall
(no flow through it).
"""

from __future__ import annotations

import numpy as np

from .common import FOUR_PI, distance_sq, inverse_cube


def ground_images(points: np.ndarray) -> np.ndarray:
    """Mirror images about z = 0: points (..., 3) -> (..., 3) with z negated."""
    images = np.array(points, dtype=float)
    images[..., 2] *= -1.0
    return images


def _with_images(sources: np.ndarray, strengths: np.ndarray, mirror: bool):
    """Sources (s, 3) and strengths (..., s) with the images appended (2s)."""
    if not mirror:
        return sources, strengths
    return (np.concatenate([sources, ground_images(sources)]),
            np.concatenate([strengths, strengths], axis=-1))


def point_source_velocity(points: np.ndarray, sources: np.ndarray, strengths: np.ndarray, *,
                          mirror_z: bool = False) -> np.ndarray:
    """Velocity of point sources at points.

    points : (m, 3) float, m
    sources : (s, 3) float, source positions, m
    strengths : (s,) float shared by all points, or (m, s) float, one strength
        set per point (e.g. each vehicle sees its own sink), m^3/s
    mirror_z : also add every source's image about z = 0 (ground as a wall)
    Returns (m, 3) float, m/s.
    """
    x = np.asarray(points, dtype=float).reshape(-1, 3)
    src = np.asarray(sources, dtype=float).reshape(-1, 3)
    q = np.asarray(strengths, dtype=float)
    if q.shape not in ((len(src),), (len(x), len(src))):
        raise ValueError(f"strengths must have shape ({len(src)},) or ({len(x)}, {len(src)}), "
                         f"got {q.shape}")
    src, q = _with_images(src, q, mirror_z)
    delta = x[:, None, :] - src[None, :, :]                       # (m, s, 3)
    dist = np.sqrt(np.einsum("msd,msd->ms", delta, delta))
    with np.errstate(divide="ignore", invalid="ignore"):
        weight = np.where(dist > 0.0, q / (FOUR_PI * dist ** 3), 0.0)
    return np.einsum("ms,msd->md", weight, delta)


def point_source_normal_influence(points: np.ndarray, normals: np.ndarray, sources: np.ndarray, *,
                                  mirror_z: bool = False) -> np.ndarray:
    """Normal velocity at points (e.g. panel centroids) due to unit point sources.

    points : (m, 3) float, m; normals : (m, 3) float, unit
    sources : (s, 3) float, m
    mirror_z : each source's image about z = 0 is added to it (same strength)
    Returns (m, s) float: entry (i, j) is normals[i] . v_j(points[i]) for a
    unit source j (and its image), so that U @ q is the normal flow of
    strengths q (s,). Built from matrix products: no (m, s, 3) temporary.
    A point coinciding with a source gets 0 from it.
    """
    x = np.asarray(points, dtype=float).reshape(-1, 3)
    nrm = np.asarray(normals, dtype=float).reshape(-1, 3)
    src = np.asarray(sources, dtype=float).reshape(-1, 3)
    if mirror_z:
        src = np.concatenate([src, ground_images(src)])
    out = inverse_cube(distance_sq(x, src))
    out *= np.einsum("md,md->m", x, nrm)[:, None] - nrm @ src.T          # (x - x0) . n
    out *= 1.0 / FOUR_PI
    if mirror_z:
        half = out.shape[1] // 2
        return out[:, :half] + out[:, half:]
    return out
