"""The virtual arena on loopback: a Motive-like NatNet server and simulated Tellos over real UDP.

:class:`VirtualArena` puts one :class:`~pgflow_cli.fake_tello.FakeTello` per drone on the
scenario's loopback Tello addresses and streams their poses as mocap from a
:class:`~pgflow_cli.natnet.MotiveServer` on its mocap address, so ``pgflow fly`` can be
rehearsed end to end; :class:`ArenaFaults` (mocap drops, NaN poses, pushes, one-frame glitches, silent Tellos) are
applied as each drone's take-off time passes.  A ``kind: rigid_body`` target is streamed too,
under its id and name, moving along its ``sim:`` stand-in from the first take-off on.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from pgflow_cli.dynamics import TelloDynamics
from pgflow_cli.fake_tello import LANDED, FakeTello, FakeTelloFaults, FakeTelloParams

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MocapDrop:
    """The mocap stops tracking ``drone`` ``after_takeoff_s`` seconds after its take-off (for good)."""

    drone: str
    after_takeoff_s: float


@dataclass(frozen=True)
class NanPose:
    """The mocap streams ``drone`` as tracked at a NaN pose from ``after_takeoff_s`` after its take-off (for good)."""

    drone: str
    after_takeoff_s: float


@dataclass(frozen=True)
class Push:
    """``drone`` is displaced by ``offset_m`` (ENU m) ``after_takeoff_s`` seconds after its take-off, once."""

    drone: str
    after_takeoff_s: float
    offset_m: tuple[float, float, float]


@dataclass(frozen=True)
class Glitch:
    """One mocap frame streams ``drone`` displaced by ``offset_m`` (ENU m) ``after_takeoff_s`` after its take-off;
    the drone itself does not move (a garbled or mislabelled sample)."""

    drone: str
    after_takeoff_s: float
    offset_m: tuple[float, float, float]


@dataclass(frozen=True)
class ArenaFaults:
    """Faults a :class:`VirtualArena` injects, by drone name (times count from each drone's take-off)."""

    mocap_drops: tuple[MocapDrop, ...] = ()
    silent: frozenset[str] = frozenset()       # these Tellos never answer (powered off)
    pushes: tuple[Push, ...] = ()
    nan_poses: tuple[NanPose, ...] = ()
    glitches: tuple[Glitch, ...] = ()
    tello_loss: float = 0.0                    # each fake Tello loses this fraction of datagrams, each way
    seed: int = 0                              # seeds the losses (each fake its own generators)

    def names(self) -> set[str]:
        return ({d.drone for d in self.mocap_drops} | set(self.silent) | {p.drone for p in self.pushes}
                | {n.drone for n in self.nan_poses} | {g.drone for g in self.glitches})


class ArenaError(ValueError):
    """A scenario or fault that a virtual arena cannot impersonate; ``str()`` is one line."""


_DISPLACING = ("--push", "--glitch")


def _split_at(text: str, what: str) -> tuple[str, float, str]:
    name, at, rest = text.partition("@")
    time_text, _, tail = rest.partition(":")
    try:
        seconds = float(time_text)
    except ValueError:
        raise ArenaError(f"{what} {text!r}: expected NAME@SECONDS{':DX,DY,DZ' if what in _DISPLACING else ''}") \
            from None
    if not name or not at or not math.isfinite(seconds) or seconds < 0:
        raise ArenaError(f"{what} {text!r}: expected NAME@SECONDS with SECONDS >= 0")
    return name, seconds, tail


def parse_mocap_drop(text: str) -> MocapDrop:
    """``NAME@T`` -> :class:`MocapDrop` (T seconds after NAME's take-off)."""
    name, seconds, tail = _split_at(text, "--mocap-drop")
    if tail:
        raise ArenaError(f"--mocap-drop {text!r}: expected NAME@SECONDS")
    return MocapDrop(name, seconds)


def parse_nan_pose(text: str) -> NanPose:
    """``NAME@T`` -> :class:`NanPose` (T seconds after NAME's take-off)."""
    name, seconds, tail = _split_at(text, "--nan-pose")
    if tail:
        raise ArenaError(f"--nan-pose {text!r}: expected NAME@SECONDS")
    return NanPose(name, seconds)


def _parse_displacement(text: str, what: str) -> tuple[str, float, tuple[float, float, float]]:
    name, seconds, tail = _split_at(text, what)
    try:
        offset = tuple(float(v) for v in tail.split(","))
    except ValueError:
        offset = ()
    if len(offset) != 3 or not all(math.isfinite(v) for v in offset):
        raise ArenaError(f"{what} {text!r}: expected NAME@SECONDS:DX,DY,DZ (metres)")
    return name, seconds, offset


def parse_push(text: str) -> Push:
    """``NAME@T:DX,DY,DZ`` -> :class:`Push` (metres, ENU)."""
    return Push(*_parse_displacement(text, "--push"))


def parse_glitch(text: str) -> Glitch:
    """``NAME@T:DX,DY,DZ`` -> :class:`Glitch` (metres, ENU)."""
    return Glitch(*_parse_displacement(text, "--glitch"))


def loopback_problems(scenario) -> list[str]:
    """Why ``scenario`` cannot be impersonated on loopback (empty: it can).

    The mocap server and local address, and every Tello address, must be
    127.0.0.x loopback addresses, and every drone needs a Tello and a rigid body.
    """
    import ipaddress

    problems = []
    mocap = scenario.arena.mocap
    if mocap is None:
        problems.append("arena.mocap is missing: the arena serves mocap on its server address")
    else:
        for key in ("server", "local"):
            address = getattr(mocap, key)
            if not ipaddress.IPv4Address(address).is_loopback:
                problems.append(f"arena.mocap.{key} {address} is not a 127.0.0.x loopback address")
    for index, drone in enumerate(scenario.drones):
        if drone.tello is None:
            problems.append(f"drones[{index}] ({drone.name}) has no tello: {{ip: 127.0.0.x}} block")
        elif not ipaddress.IPv4Address(drone.tello.ip).is_loopback:
            problems.append(f"drones[{index}].tello.ip {drone.tello.ip} ({drone.name}) is not a 127.0.0.x "
                            "loopback address")
        if drone.rigid_body is None:
            problems.append(f"drones[{index}] ({drone.name}) has no rigid_body id to publish")
    return problems


class VirtualArena:
    """A Motive-like NatNet server and one :class:`FakeTello` per drone, on the scenario's loopback addresses.

    Each fake sits landed on the arena floor below its drone's start, heading
    ``yaw_deg``; it flies by the scenario's ``sim`` dynamics and lands at its
    ``sim.land_speed_mps``.  The server streams the fakes' poses (ENU -> Motive by
    the scenario's ``up_axis``) under their ``rigid_body`` ids and drone names,
    at ``rate_hz``, in NatNet ``natnet_version``, unicast or multicast as
    ``arena.mocap`` says.  ``faults`` are applied as each drone's take-off time
    passes.  Raises :class:`ArenaError` for a scenario it cannot impersonate
    (non-loopback address, unknown drone in a fault) and ``OSError`` when an
    address is taken.
    """

    def __init__(self, scenario, *, natnet_version: tuple[int, int] = (3, 0), rate_hz: float = 120.0,
                 takeoff_s: float = FakeTelloParams.takeoff_s, yaw_deg: float = 0.0,
                 faults: ArenaFaults = ArenaFaults(), clock=time.monotonic):
        from pgflow_cli.natnet import MotiveServer

        problems = loopback_problems(scenario)
        if problems:
            raise ArenaError(problems[0] + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
        from pgflow_cli.missions import targets_from_scenario
        from pgflow_cli.scenario.models import RigidBodyTarget

        self.names = tuple(d.name for d in scenario.drones)
        carried = [t for t in scenario.targets if isinstance(t, RigidBodyTarget)]
        self.target_names = tuple(t.name for t in carried)
        unknown = sorted(faults.names() - set(self.names))
        on_targets = {d.drone for d in faults.mocap_drops} | {n.drone for n in faults.nan_poses}
        unknown = sorted(set(unknown) - (on_targets & set(self.target_names)))
        if unknown:
            raise ArenaError(f"fault for unknown drone {', '.join(unknown)} (drones are {', '.join(self.names)}"
                             + (f"; mocap faults may name the targets {', '.join(self.target_names)}"
                                if carried else "") + ")")
        tracks = targets_from_scenario(scenario)         # no meshes here: a random walk keeps to the bounds only
        self._target_tracks = [tracks[t.name] for t in carried]
        self.target_bodies = tuple(int(t.rigid_body) for t in carried)
        self.scenario = scenario
        self.faults = faults
        self.clock = clock
        self.started = clock()
        self.up_axis = scenario.arena.mocap.up_axis
        self.rigid_bodies = tuple(int(d.rigid_body) for d in scenario.drones)
        params = FakeTelloParams(takeoff_s=takeoff_s, land_speed_mps=scenario.sim.land_speed_mps)
        floor = float(scenario.arena.bounds[0][2])
        self._lock = threading.Lock()
        self._takeoff_at = np.full(len(self.names), math.nan)
        self._dropped = np.zeros(len(self.names) + len(self.target_names), dtype=bool)   # drones, then targets
        self._nan = np.zeros(len(self.names) + len(self.target_names), dtype=bool)
        self._pushed = np.zeros(len(faults.pushes), dtype=bool)
        self._glitched = np.zeros(len(faults.glitches), dtype=bool)
        self._log: list[tuple[float, str]] = []
        self.fakes: dict[str, FakeTello] = {}
        self.server = None
        try:
            for drone in scenario.drones:
                self.fakes[drone.name] = FakeTello(
                    drone.tello.ip, (drone.start[0], drone.start[1], floor), yaw_deg, params=params,
                    faults=FakeTelloFaults(silent=drone.name in faults.silent, loss=faults.tello_loss,
                                           seed=1000 * faults.seed + len(self.fakes)),
                    dynamics=TelloDynamics.from_sim_config(scenario.sim))
            mocap = scenario.arena.mocap
            self.server = MotiveServer.from_mocap(mocap, self._poses,
                                                  rigid_bodies=dict(zip(self.rigid_bodies + self.target_bodies,
                                                                        self.names + self.target_names)),
                                                  natnet_version=natnet_version, rate_hz=rate_hz)
        except BaseException:
            self.close()
            raise

    # -------------------------------------------------------------- mocap frames

    def _poses(self):
        """One mocap frame: (id, Motive position, Motive quaternion, tracked) per drone; applies due faults."""
        from pgflow_cli.natnet import enu_to_motive

        now = self.clock()
        fakes = [self.fakes[name] for name in self.names]
        airborne = np.array([fake.mode != LANDED for fake in fakes])
        with self._lock:
            first = airborne & np.isnan(self._takeoff_at)
            self._takeoff_at[first] = now
            for i in np.flatnonzero(first):
                self._note(now, f"{self.names[i]} took off")
            since = now - self._takeoff_at          # NaN before take-off: no fault is due
            taken = self._takeoff_at[~np.isnan(self._takeoff_at)]
            carried_s = now - taken.min() if taken.size else math.nan   # the targets' clock: since the first take-off
            since = np.concatenate([since, np.full(len(self.target_names), carried_s)])
            everyone = self.names + self.target_names
            for k, push in enumerate(self.faults.pushes):
                i = self.names.index(push.drone)
                if not self._pushed[k] and since[i] >= push.after_takeoff_s:
                    self._pushed[k] = True
                    fakes[i].displace(push.offset_m)
                    self._note(now, "{} pushed by ({:g}, {:g}, {:g}) m".format(push.drone, *push.offset_m))
            for drop in self.faults.mocap_drops:
                i = everyone.index(drop.drone)
                if not self._dropped[i] and since[i] >= drop.after_takeoff_s:
                    self._dropped[i] = True
                    self._note(now, f"mocap stopped tracking {drop.drone}")
            for fault in self.faults.nan_poses:
                i = everyone.index(fault.drone)
                if not self._nan[i] and since[i] >= fault.after_takeoff_s:
                    self._nan[i] = True
                    self._note(now, f"mocap streams {fault.drone} tracked at a NaN pose")
            glitch = np.zeros((len(self.names) + len(self.target_names), 3))
            for k, fault in enumerate(self.faults.glitches):
                i = self.names.index(fault.drone)
                if not self._glitched[k] and since[i] >= fault.after_takeoff_s:
                    self._glitched[k] = True
                    glitch[i] += fault.offset_m
                    self._note(now, "mocap streams {} displaced by ({:g}, {:g}, {:g}) m for one frame".format(
                        fault.drone, *fault.offset_m))
            dropped, nan = self._dropped.copy(), self._nan.copy()
        poses = [fake.pose() for fake in fakes]
        carried_t = 0.0 if math.isnan(carried_s) else carried_s
        poses += [(np.asarray(track.position(carried_t), dtype=float), 0.0) for track in self._target_tracks]
        positions = np.array([p for p, _ in poses]) + glitch
        yaw = np.array([y for _, y in poses])
        quaternions = np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], axis=1)
        motive_p, motive_q = enu_to_motive(positions, quaternions, self.up_axis)
        motive_p[nan] = math.nan
        bodies = self.rigid_bodies + self.target_bodies
        return [(body, motive_p[i], motive_q[i], not dropped[i]) for i, body in enumerate(bodies)]

    def _note(self, now: float, text: str) -> None:
        self._log.append((now, text))
        log.info("arena: %s", text)

    # ------------------------------------------------------------ what users see

    def notes(self) -> list[tuple[float, str]]:
        """Take-offs and faults applied so far: (seconds since the arena started, text), and forget them."""
        with self._lock:
            notes, self._log = self._log, []
        return [(t - self.started, text) for t, text in notes]

    def modes(self) -> dict[str, str]:
        """Drone name -> fake Tello mode (landed, taking_off, flying, landing, falling)."""
        return {name: fake.mode for name, fake in self.fakes.items()}

    def close(self) -> None:
        """Stop the server and the fakes (idempotent)."""
        if self.server is not None:
            self.server.close()
        for fake in self.fakes.values():
            fake.close()

    def __enter__(self) -> "VirtualArena":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
