"""The numbers an export plots per drone and tick, and what it draws them with: pure numpy, no Foxglove.

:func:`flight_metrics` turns a flight's arrays into the numeric channels
(speed, distance to the goal, building clearance, separation, mocap age);
:func:`arrow_rotation` and :func:`arena_edges` are the little geometry the
3D scene needs.  All ENU metres, m/s and seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

#: the metric names, as the JSON fields of each drone's metrics channel, in this order
METRIC_NAMES = ("speed_mps", "goal_distance_m", "clearance_m", "separation_m", "mocap_age_s", "command_mps")


@dataclass(frozen=True)
class Metrics:
    """Per tick and drone, (T, N) arrays; ``clearance_m`` and ``separation_m`` are +inf where there is nothing."""

    speed_mps: np.ndarray         # |velocity|
    goal_distance_m: np.ndarray   # |goal - position|: the current goal, or the followed target
    clearance_m: np.ndarray       # to the nearest building surface, negative inside
    separation_m: np.ndarray      # centre distance to the nearest other drone
    mocap_age_s: np.ndarray       # age of the pose the loop used
    command_mps: np.ndarray       # |command| as sent

    def row(self, k: int, i: int) -> dict[str, float | None]:
        """Tick ``k``, drone ``i`` as a JSON-ready dict (non-finite values are None: JSON has no inf)."""
        out: dict[str, float | None] = {}
        for name in METRIC_NAMES:
            value = float(getattr(self, name)[k, i])
            out[name] = value if math.isfinite(value) else None
        return out


def separations(positions: np.ndarray) -> np.ndarray:
    """positions (T, N, 3) -> (T, N) distance to the nearest other drone, m (+inf for a lone drone)."""
    positions = np.asarray(positions, dtype=float)
    n = positions.shape[1]
    if n < 2:
        return np.full(positions.shape[:2], np.inf)
    gap = np.linalg.norm(positions[:, :, None, :] - positions[:, None, :, :], axis=-1)   # (T, N, N)
    gap[:, np.arange(n), np.arange(n)] = np.inf
    return gap.min(axis=2)


def flight_metrics(positions: np.ndarray, velocities: np.ndarray, commands: np.ndarray, goals: np.ndarray,
                   ages: np.ndarray, clearance: Callable[[np.ndarray], np.ndarray] | None) -> Metrics:
    """The metrics of T ticks of N drones (arrays (T, N, 3), ``ages`` (T, N)).

    ``clearance`` maps points (m, 3) to their clearance (m,), exact (a
    :class:`pgflow_cli.geometry.ClearanceField`); None: no buildings.
    """
    positions = np.asarray(positions, dtype=float)
    shape = positions.shape[:2]
    if clearance is None or positions.size == 0:
        room = np.full(shape, np.inf)
    else:
        room = np.asarray(clearance(positions.reshape(-1, 3)), dtype=float).reshape(shape)
    return Metrics(speed_mps=np.linalg.norm(velocities, axis=-1),
                   goal_distance_m=np.linalg.norm(np.asarray(goals, dtype=float) - positions, axis=-1),
                   clearance_m=room, separation_m=separations(positions),
                   mocap_age_s=np.asarray(ages, dtype=float).reshape(shape),
                   command_mps=np.linalg.norm(commands, axis=-1))


def arrow_rotation(direction: np.ndarray) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) turning +x onto ``direction`` (3,) (+x itself for a zero vector)."""
    d = np.asarray(direction, dtype=float)
    length = float(np.linalg.norm(d))
    if not length > 0.0:
        return 0.0, 0.0, 0.0, 1.0
    dx, dy, dz = d / length
    if dx < -1.0 + 1e-12:   # opposite +x: half a turn about z
        return 0.0, 0.0, 1.0, 0.0
    # half-way vector between +x and d: q = (x cross d, 1 + x . d), normalised
    x, y, z, w = 0.0, -dz, dy, 1.0 + dx
    norm = math.sqrt(y * y + z * z + w * w)
    return x, y / norm, z / norm, w / norm


def arena_edges(bounds: np.ndarray) -> np.ndarray:
    """bounds (2, 3) low and high corners -> (24, 3): the 12 edges of the box as point pairs (a line list)."""
    low, high = np.asarray(bounds, dtype=float).reshape(2, 3)
    corners = np.array([[(low, high)[(c >> axis) & 1][axis] for axis in range(3)] for c in range(8)])
    pairs = [(a, a | (1 << axis)) for a in range(8) for axis in range(3) if not a & (1 << axis)]
    return corners[np.array(pairs).ravel()]


def events_by_tick(events: Sequence, ticks: Sequence[int]) -> tuple[list[list], list]:
    """Events (with ``t`` and ``tick``) grouped for a flight's ``ticks`` in order: (before each tick, after the last).

    An event goes out with the first tick at or after its own (a log's damaged ticks may be missing), in time order.
    """
    ordered = sorted(events, key=lambda e: (e.t, e.tick))
    groups, pending = [], 0
    for tick in ticks:
        due = pending
        while due < len(ordered) and ordered[due].tick <= tick:
            due += 1
        groups.append(ordered[pending:due])
        pending = due
    return groups, ordered[pending:]
