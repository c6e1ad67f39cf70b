"""Motive's frame <-> ENU, and the ENU yaw of a quaternion (vectorised numpy)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import ArrayLike


def check_up_axis(up_axis: str) -> None:
    """ValueError unless ``up_axis`` is one Motive can stream: "y" or "z"."""
    if up_axis not in ("y", "z"):
        raise ValueError(f"up_axis must be 'y' or 'z', got {up_axis!r}")


def motive_to_enu(positions: ArrayLike, quaternions: ArrayLike, up_axis: str = "y") -> tuple[np.ndarray, np.ndarray]:
    """Motive frame -> ENU.

    positions : (..., 3) metres; quaternions : (..., 4) (qx, qy, qz, qw).
    ``up_axis="y"`` (Motive's default) maps (x, y, z) to (x, -z, y), a +90 deg
    rotation about x; the quaternion's vector part rotates the same way, so a
    body level and facing Motive's +x stays level and faces east.
    ``up_axis="z"`` returns copies.  Returns (positions_enu, quaternions_enu).
    """
    check_up_axis(up_axis)
    p = np.array(positions, dtype=float)
    q = np.array(quaternions, dtype=float)
    if up_axis == "z":
        return p, q
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1), \
        np.stack([q[..., 0], -q[..., 2], q[..., 1], q[..., 3]], axis=-1)


def enu_to_motive(positions: ArrayLike, quaternions: ArrayLike, up_axis: str = "y") -> tuple[np.ndarray, np.ndarray]:
    """ENU -> Motive frame, the inverse of :func:`motive_to_enu` (same shapes)."""
    check_up_axis(up_axis)
    p = np.array(positions, dtype=float)
    q = np.array(quaternions, dtype=float)
    if up_axis == "z":
        return p, q
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1), \
        np.stack([q[..., 0], q[..., 2], -q[..., 1], q[..., 3]], axis=-1)


def yaw_from_quaternion(quaternions: ArrayLike) -> np.ndarray:
    """Yaw (rad, about ENU z, counter-clockwise from east) of (..., 4) (qx, qy, qz, qw)."""
    q = np.asarray(quaternions, dtype=float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
