"""The mocap pose source of a real flight: each drone's rigid body from a NatNet client, as arrays.

:func:`sample_bodies` gathers a client's latest poses of N rigid bodies into
a :class:`MocapSample`; :class:`MocapPoses` is the loop's pose source for
``fly`` (positions, finite-difference velocities, ages), which reads the
carried targets' rigid bodies (``kind: rigid_body``) in the same call, and
:class:`MocapTarget` is such a target for the missions' follow;
:func:`mocap_counters` says what the client refused.  All positions ENU
metres, times s.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields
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
    target_bodies : T rigid-body ids of carried targets (no drones: no velocity,
    no commands), read from the same ``latest()`` as the drones at every
    :meth:`poses`; ``targets_last`` is their :class:`MocapSample` (None before
    the first read).
    """

    def __init__(self, client: "NatNetClient", rigid_bodies: Sequence[int],
                 clock: Callable[[], float] = time.monotonic, target_bodies: Sequence[int] = ()):
        self.client = client
        self.rigid_bodies = tuple(int(b) for b in rigid_bodies)
        self.target_bodies = tuple(int(b) for b in target_bodies)
        self.clock = clock
        n = len(self.rigid_bodies)
        self.velocities = np.zeros((n, 3))
        self.last: MocapSample | None = None
        self.targets_last: MocapSample | None = None
        self._rate_sum = np.zeros(n)
        self._rate_min = np.full(n, math.inf)
        self._reads = 0

    def sample(self) -> MocapSample:
        """The current mocap view of the drones (no velocity update)."""
        return sample_bodies(self.client.latest(), self.rigid_bodies, self.clock())

    def target_ages(self) -> np.ndarray:
        """(T,) s, the age of each target's pose at the loop's latest read (inf before the first)."""
        if self.targets_last is None:
            return np.full(len(self.target_bodies), math.inf)
        return self.targets_last.ages_s.copy()

    def poses(self, t: float) -> Poses:
        if not self.target_bodies:
            sample = self.sample()
        else:
            # one read of the client for drones and targets: the missions follow the pose of this same instant
            everyone = sample_bodies(self.client.latest(), self.rigid_bodies + self.target_bodies, self.clock())
            sample, self.targets_last = split_sample(everyone, len(self.rigid_bodies))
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


def split_sample(sample: MocapSample, n: int) -> tuple[MocapSample, MocapSample]:
    """A sample of N + T bodies as (the first ``n``, the rest)."""
    values = [getattr(sample, f.name) for f in fields(MocapSample)]
    return MocapSample(*(v[:n] for v in values)), MocapSample(*(v[n:] for v in values))


class MocapTarget:
    """A carried target (``kind: rigid_body``) as the missions follow it: where the mocap last saw it.

    ``poses`` is the flight's :class:`MocapPoses` and ``index`` the target's
    place in its ``target_bodies``.  The position is that of the loop's
    latest read (the same instant as the drones'), kept while the body is
    stale (fly's watchdog holds the followers meanwhile); NaN until it was
    ever tracked.  A carried target never finishes.
    """

    def __init__(self, poses: MocapPoses, index: int):
        self.poses, self.index = poses, int(index)

    def position(self, t: float) -> np.ndarray:
        last = self.poses.targets_last
        if last is None:
            return np.full(3, math.nan)
        return last.positions[self.index].copy()

    def finished(self, t: float) -> bool:
        return False


def mocap_counters(stats: "ClientStats") -> dict[str, int]:
    """What the NatNet client refused or could not read (a :class:`~pgflow_cli.natnet.ClientStats`), for reports."""
    return {"frames": stats.frames_received, "decode_errors": stats.decode_errors,
            "invalid_samples": stats.invalid_samples, "foreign_packets": stats.foreign_packets,
            "superseded_frames": stats.superseded_frames, "ignored_bodies": stats.ignored_bodies,
            "jump_samples": stats.jump_samples, "reacquisitions": stats.reacquisitions,
            "stream_mismatches": stats.stream_mismatches}
