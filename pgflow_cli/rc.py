"""Tello rc sticks for ENU velocity commands: the body-frame rotation, yaw wrap, bounded sticks (pure numpy).

Body frame and rc (Tello SDK ``rc a b c d``, each -100..100): a = right,
b = forward, c = up, d = yaw rate clockwise seen from above.  The mocap yaw
``psi`` is the ENU heading of the body x (forward) axis, counter-clockwise from
east, so forward = (cos psi, sin psi, 0) and right = (sin psi, -cos psi, 0).

The link (:mod:`pgflow_cli.tello`) and the simulated Tello (:mod:`pgflow_cli.fake_tello`)
both turn velocities by these functions.
"""

from __future__ import annotations

import numpy as np

RC_LIMIT = 100                 # Tello SDK: each rc channel is -100..100


def body_velocity(v_enu: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """ENU velocities expressed on each drone's (right, forward, up) axes.

    v_enu : (N, 3) float, m/s;  yaw_rad : (N,) float, heading of body x, CCW from east.
    Returns (N, 3) float (right, forward, up), m/s.
    """
    v = np.asarray(v_enu, dtype=float).reshape(-1, 3)
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    right = v[:, 0] * s - v[:, 1] * c
    forward = v[:, 0] * c + v[:, 1] * s
    return np.stack([right, forward, v[:, 2]], axis=1)


def enu_velocity(v_body: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Body (right, forward, up) velocities back on the ENU axes, the inverse of :func:`body_velocity`.

    v_body : (N, 3) float, m/s;  yaw_rad : (N,) float, heading of body x, CCW from east.
    Returns (N, 3) float (east, north, up), m/s.
    """
    v = np.asarray(v_body, dtype=float).reshape(-1, 3)
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    east = v[:, 1] * c + v[:, 0] * s
    north = v[:, 1] * s - v[:, 0] * c
    return np.stack([east, north, v[:, 2]], axis=1)


def wrap_angle(angle_rad: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(angle_rad, dtype=float) + np.pi) % (2 * np.pi) - np.pi


def enu_velocity_to_rc(v_enu: np.ndarray, yaw_rad: np.ndarray, rc_per_mps: float | np.ndarray,
                       *, velocity_gain: float | np.ndarray = 0.0,
                       v_measured: np.ndarray | None = None,
                       yaw_target_rad: np.ndarray | None = None,
                       yaw_gain_rc_per_rad: float = 0.0) -> np.ndarray:
    """Tello rc sticks for ENU velocity commands.

    rc_xyz = rc_per_mps * R(yaw) v_cmd + velocity_gain * R(yaw) (v_cmd - v_measured),
    rounded to the nearest integer and clamped to -100..100 per channel.  The yaw
    channel is 0 (yaw held by the Tello), or with ``yaw_target_rad`` a P-hold:
    d = -yaw_gain_rc_per_rad * wrap(yaw_target - yaw) (d > 0 turns clockwise).

    v_enu : (N, 3) m/s commanded;  yaw_rad : (N,) mocap yaw;  rc_per_mps, velocity_gain :
    scalar or (N,);  v_measured : (N, 3) m/s (needed when any gain > 0).
    Returns (N, 4) int64 (right, forward, up, yaw-clockwise).
    """
    v_cmd = np.asarray(v_enu, dtype=float).reshape(-1, 3)
    yaw = np.broadcast_to(np.asarray(yaw_rad, dtype=float), v_cmd.shape[:1])
    scale = np.broadcast_to(np.asarray(rc_per_mps, dtype=float), yaw.shape)[:, None]
    gain = np.broadcast_to(np.asarray(velocity_gain, dtype=float), yaw.shape)[:, None]
    rc_xyz = scale * body_velocity(v_cmd, yaw)
    if np.any(gain != 0):
        if v_measured is None:
            raise ValueError("velocity_gain > 0 needs v_measured")
        error = v_cmd - np.asarray(v_measured, dtype=float).reshape(-1, 3)
        rc_xyz = rc_xyz + gain * body_velocity(error, yaw)
    rc_yaw = np.zeros_like(yaw)
    if yaw_target_rad is not None:
        rc_yaw = -yaw_gain_rc_per_rad * wrap_angle(np.asarray(yaw_target_rad, dtype=float) - yaw)
    rc = np.concatenate([rc_xyz, rc_yaw[:, None]], axis=1)
    return np.clip(np.rint(rc), -RC_LIMIT, RC_LIMIT).astype(np.int64)
