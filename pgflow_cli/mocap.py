"""The mocap pose source of a real flight: each drone's rigid body from a NatNet client, as arrays.

:func:`sample_bodies` gathers a client's latest poses of N rigid bodies into
a :class:`MocapSample`; :class:`MocapPoses` is the loop's pose source for
``fly`` (positions, finite-difference velocities, ages); :func:`mocap_counters`
says what the client refused.  All positions ENU metres, times s.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Mapping, Sequence

import numpy as np

from pgflow_cli.loop import Poses

if TYPE_CHECKING:
    from pgflow_cli.natnet import ClientStats, NatNetClient, RigidBodyPose


@dataclass(frozen=True)
class MocapSample:
    """The mocap view of N drones at one instant (ENU).

    positions : (N, 3) m, NaN where never tracked;  yaw_rad : (N,) NaN likewise;
    seen : (N,) the rigid body is in the stream;  tracked : (N,) tracked in its latest frame;
    received : (N,) ``time.monotonic()`` of the latest valid sample (NaN: none);
    ages_s : (N,) now - received (inf: none);  rates_hz : (N,) valid samples per second.
    """

    positions: np.ndarray
    yaw_rad: np.ndarray
    seen: np.ndarray
    tracked: np.ndarray
    received: np.ndarray
    ages_s: np.ndarray
    rates_hz: np.ndarray


def sample_bodies(latest: Mapping[int, "RigidBodyPose"], rigid_bodies: Sequence[int], now: float) -> MocapSample:
    """Gather the poses of ``rigid_bodies`` (N ids) from a client's ``latest()`` into arrays, as of ``now``."""
    n = len(rigid_bodies)
    positions = np.full((n, 3), math.nan)
    yaw = np.full(n, math.nan)
    seen = np.zeros(n, dtype=bool)
    tracked = np.zeros(n, dtype=bool)
    received = np.full(n, math.nan)
    rates = np.zeros(n)
    for i, body in enumerate(rigid_bodies):
        pose = latest.get(body)
        if pose is None:
            continue
        seen[i], tracked[i] = True, pose.tracking_valid
        positions[i] = pose.position_enu
        yaw[i], received[i], rates[i] = pose.yaw_rad, pose.received_monotonic, pose.rate_hz
    ages = np.where(np.isfinite(received), now - np.nan_to_num(received), math.inf)
    return MocapSample(positions, yaw, seen, tracked, received, ages, rates)


class MocapPoses:
    """The pose source of a real flight: each drone's rigid body from a NatNet client.

    rigid_bodies : N Motive rigid-body ids, in drone order.  The velocity of a
    drone is the difference of its two latest distinct samples over their
    receive times (zero until it has two); a stale drone keeps its last
    position and velocity while its age grows.
    """

    def __init__(self, client: "NatNetClient", rigid_bodies: Sequence[int],
                 clock: Callable[[], float] = time.monotonic):
        self.client = client
        self.rigid_bodies = tuple(int(b) for b in rigid_bodies)
        self.clock = clock
        n = len(self.rigid_bodies)
        self.velocities = np.zeros((n, 3))
        self.last: MocapSample | None = None
        self._rate_sum = np.zeros(n)
        self._rate_min = np.full(n, math.inf)
        self._reads = 0

    def sample(self) -> MocapSample:
        """The current mocap view (no velocity update)."""
        return sample_bodies(self.client.latest(), self.rigid_bodies, self.clock())

    def poses(self, t: float) -> Poses:
        sample = self.sample()
        if self.last is not None:
            dt = sample.received - self.last.received
            moved = np.isfinite(dt) & (dt > 0)
            self.velocities[moved] = (sample.positions[moved] - self.last.positions[moved]) / dt[moved, None]
        self.last = sample
        self._reads += 1
        self._rate_sum += sample.rates_hz
        self._rate_min = np.minimum(self._rate_min, sample.rates_hz)
        return Poses(sample.positions.copy(), self.velocities.copy(), sample.ages_s.copy())

    def lost_for(self, seconds: float) -> np.ndarray:
        """(N,) True where the latest pose the loop read is older than ``seconds``."""
        if self.last is None:
            return np.zeros(len(self.rigid_bodies), dtype=bool)
        return ~(self.last.ages_s <= seconds)

    def rates(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, min) per drone of the rigid-body rate (Hz) seen at the loop's reads."""
        if self._reads == 0:
            zeros = np.zeros(len(self.rigid_bodies))
            return zeros, zeros
        return self._rate_sum / self._reads, self._rate_min.copy()


def mocap_counters(stats: "ClientStats") -> dict[str, int]:
    """What the NatNet client refused or could not read (a :class:`~pgflow_cli.natnet.ClientStats`), for reports."""
    return {"frames": stats.frames_received, "decode_errors": stats.decode_errors,
            "invalid_samples": stats.invalid_samples, "foreign_packets": stats.foreign_packets,
            "superseded_frames": stats.superseded_frames, "ignored_bodies": stats.ignored_bodies,
            "jump_samples": stats.jump_samples, "reacquisitions": stats.reacquisitions,
            "stream_mismatches": stats.stream_mismatches}
