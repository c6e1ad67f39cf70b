"""Real flights for ``pgflow fly``: the mocap pose source, the Tello command sink and the flight driver.

``fly`` runs the same :class:`~pgflow_cli.loop.Loop` as ``sim``, set up and
wired by the same :mod:`pgflow_cli.run` (missions, contact monitor, log);
only the two edges differ, and fly adds its own safety monitors:

* :class:`~pgflow_cli.mocap.MocapPoses` (the pose source) reads the latest ENU pose of every
  drone's rigid body from a :class:`~pgflow_cli.natnet.NatNetClient`; the age
  of a pose is the time since its datagram arrived, its velocity the finite
  difference of successive distinct samples; a followed ``kind: rigid_body``
  target is read in the same call and followed where the mocap sees it
  (:class:`~pgflow_cli.mocap.MocapTarget`), its followers held, then landed,
  when its pose goes stale (:class:`~pgflow_cli.safety.TargetWatchdog`);
* :class:`TelloCommands` (the command sink) sends every drone that is not
  landing one rc packet per tick through a :class:`~pgflow_cli.tello.TelloFleet`
  (ENU velocity rotated with the mocap yaw; a CLEARING drone, moving off a
  building to land, gets rc too), and ``land`` once to a drone that enters LANDING.

:func:`preflight` checks mocap and Tellos before anything takes off (raising
:class:`~pgflow_cli.safety.PreflightRefused`); :func:`run_fly` takes off, runs
the loop paced to the wall clock with the safety monitors of
:mod:`pgflow_cli.safety`, and lands everything that is still up however the
loop ends.  While it runs, the first SIGINT (Ctrl-C) or SIGTERM lands every
drone through the loop (each moved off any building first, :mod:`pgflow_cli.landing`),
the second sends ``emergency`` to every drone and stops the loop
(:class:`~pgflow_cli.safety.FlightInterrupts`).

All positions ENU metres, velocities m/s, times s.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from contextlib import nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Mapping, Sequence

import numpy as np

from pgflow_cli.deadman import DeadMan
from pgflow_cli.loop import Event, GuidanceLaw, LoopResult, State, TickRecord, WallClock
from pgflow_cli.missions import MissionConfig
from pgflow_cli.mocap import MocapPoses, MocapSample, MocapTarget, mocap_counters, sample_bodies, split_sample
from pgflow_cli.natnet import describe_stream
from pgflow_cli.run import open_log, prepare, scenario_loop, viewed
from pgflow_cli.safety import (EmergencyStop, FlightInterrupts, Geofence, LandSwitch, MocapWatchdog, PreflightRefused,
                               ProximityAlarm, Refusal, TargetWatchdog, TickClearance, check_batteries, check_mocap)
from pgflow_cli.scenario.models import RigidBodyTarget
from pgflow_cli.tello_sdk import TELLO_COMMAND_PORT

if TYPE_CHECKING:
    from pgflow_cli.loop import FlightRecorder
    from pgflow_cli.natnet import NatNetClient, ServerInfo
    from pgflow_cli.scenario.models import Scenario
    from pgflow_cli.tello import TelloFleet

log = logging.getLogger(__name__)


# ------------------------------------------------------------------ Tello side

class TelloCommands:
    """The command sink of a real flight: rc to flying drones, ``land`` once to each landing drone.

    A drone whose pose is older than ``hold_age_s`` gets exactly rc 0 (no
    velocity P-loop on a stale measurement).  With ``dry_run`` nothing is sent
    (the loop still runs and logs).  :meth:`land` and :meth:`emergency` may be
    called from any thread.
    """

    def __init__(self, fleet: "TelloFleet | None", names: Sequence[str], mocap: MocapPoses, hold_age_s: float,
                 dry_run: bool = False):
        if fleet is None and not dry_run:
            raise ValueError("a flight that sends commands needs a Tello fleet")
        self.fleet = fleet
        self.names = tuple(names)
        self.mocap = mocap
        self.hold_age_s = float(hold_age_s)
        self.dry_run = bool(dry_run)
        self._lock = threading.Lock()
        self._land_sent = np.zeros(len(self.names), dtype=bool)
        self.rc_sent = np.zeros(len(self.names), dtype=int)   # rc packets sent per drone
        self._rc_span = np.full((2, len(self.names)), math.nan)  # monotonic time of the first and last rc
        self.emergency_sent = False

    def send(self, t: float, commands: np.ndarray, states: np.ndarray) -> None:
        states = np.asarray(states)
        self.land((states == State.LANDING) | (states == State.LANDED))
        if self.dry_run:
            return
        sample = self.mocap.last
        commands = np.asarray(commands, dtype=float).reshape(len(self.names), 3)
        fresh = (sample.ages_s <= self.hold_age_s)[:, None]
        commands = np.where(fresh, commands, 0.0)
        measured = np.where(fresh, self.mocap.velocities, 0.0)
        yaw = np.nan_to_num(sample.yaw_rad)
        up = ~self.fleet.grounded
        self.fleet.send_velocity(commands, yaw, measured)
        self.fleet.confirm_landings()          # a `land` lost on the way is sent again
        now = time.monotonic()
        self.rc_sent += up
        self._rc_span[0] = np.where(up & np.isnan(self._rc_span[0]), now, self._rc_span[0])
        self._rc_span[1] = np.where(up, now, self._rc_span[1])

    def rc_rate_hz(self) -> np.ndarray:
        """(N,) rc packets per second of wall time while rc was sent to each drone (NaN: fewer than two)."""
        span = self._rc_span[1] - self._rc_span[0]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where((self.rc_sent > 1) & (span > 0), (self.rc_sent - 1) / span, math.nan)

    def land(self, mask: np.ndarray) -> tuple[str, ...]:
        """Send ``land`` to the drones in ``mask`` (N,) that were not sent it yet; never blocks."""
        with self._lock:
            chosen = np.asarray(mask, dtype=bool) & ~self._land_sent
            self._land_sent |= chosen
        names = tuple(self.names[i] for i in np.flatnonzero(chosen))
        if names and not self.dry_run:
            self.fleet.land_all(names)
        if names:
            log.info("land sent to %s", ", ".join(names))
        return names

    def land_all(self) -> tuple[str, ...]:
        return self.land(np.ones(len(self.names), dtype=bool))

    def emergency(self) -> None:
        """Motors off on every drone, now."""
        self.emergency_sent = True
        if not self.dry_run:
            self.fleet.emergency_all()
        log.warning("emergency sent to every drone")


# ---------------------------------------------------------------- pre-flight

@dataclass(frozen=True)
class Preflight:
    """What pre-flight measured, for the plan shown before take-off."""

    names: tuple[str, ...]
    rigid_bodies: tuple[int, ...]
    mocap: MocapSample
    frame_rate_hz: float                 # NatNet frames per second at the client
    server: "ServerInfo"
    batteries: Mapping[str, int]         # %, per drone
    connect_s: Mapping[str, float]       # Tello connect time, s, per drone
    targets: MocapSample | None = None   # the carried targets that drones follow (carried_targets' order)


def preflight(scenario: "Scenario", client: "NatNetClient", fleet: "TelloFleet") -> Preflight:
    """Check mocap and Tellos before take-off; raise :class:`PreflightRefused` naming the drones.

    Waits up to ``fly.mocap_timeout_s`` for the NatNet server and its first
    frame, listens ``fly.preflight_mocap_s``, checks every rigid body
    (:func:`~pgflow_cli.safety.check_mocap`), then connects every Tello and
    reads its battery (:func:`~pgflow_cli.safety.check_batteries`).  A followed
    carried target's rigid body is checked as a drone's is (no start), its
    refusals named ``target NAME``.
    """
    from pgflow_cli.tello import TelloCommandError

    cfg = scenario.fly
    mocap = scenario.arena.mocap
    where = f"{mocap.server}:{mocap.command_port} ({describe_stream(mocap.multicast, mocap.group)})"
    names = tuple(d.name for d in scenario.drones)
    bodies = tuple(int(d.rigid_body) for d in scenario.drones)
    info = client.wait_for_server_info(cfg.mocap_timeout_s)
    if info is None:
        raise PreflightRefused([Refusal(None, f"mocap: no answer from the NatNet server {where} within "
                                              f"{cfg.mocap_timeout_s:g} s (is Motive running and streaming?)")])
    if not client.wait_for_frames(1, cfg.mocap_timeout_s):
        raise PreflightRefused([Refusal(None, f"mocap: {info.app_name} at {where} answered but sent no frames "
                                              f"within {cfg.mocap_timeout_s:g} s")])
    time.sleep(cfg.preflight_mocap_s)
    carried = carried_targets(scenario)
    everyone = sample_bodies(client.latest(), bodies + tuple(carried.values()), time.monotonic())
    sample, targets = split_sample(everyone, len(bodies))
    frame_rate = client.stats().frame_rate_hz
    limits = dict(start_tolerance_m=cfg.start_tolerance_m, min_rate_hz=cfg.min_mocap_rate_hz,
                  max_age_s=cfg.mocap_hold_age_s)
    refusals = check_mocap(names, bodies, np.array([d.start for d in scenario.drones], dtype=float),
                           seen=sample.seen, tracked=sample.tracked, positions=sample.positions,
                           rates_hz=sample.rates_hz, ages_s=sample.ages_s, **limits)
    # a carried target is tracked like a drone, or its followers would chase a stale or absent pose
    refusals += check_mocap([f"target {name}" for name in carried], tuple(carried.values()), None,
                            seen=targets.seen, tracked=targets.tracked, positions=targets.positions,
                            rates_hz=targets.rates_hz, ages_s=targets.ages_s, **limits)
    batteries: dict[str, int] = {}
    connect_s: dict[str, float] = {}
    try:
        connect_s = fleet.connect()
        batteries = fleet.battery()
    except TelloCommandError as exc:
        refusals += [Refusal(name, f"Tello {exc.command!r}: {why}") for name, why in exc.failures.items()]
    else:
        refusals += check_batteries(names, [batteries[n] for n in names],
                                    [d.tello.battery_floor_pct for d in scenario.drones])
    if refusals:
        raise PreflightRefused(refusals)
    return Preflight(names, bodies, sample, frame_rate, info, batteries, connect_s, targets)


def carried_targets(scenario: "Scenario") -> dict[str, int]:
    """The scenario's carried targets (``kind: rigid_body``) that drones follow: name -> Motive rigid-body id."""
    followed = {d.follow for d in scenario.drones}
    return {t.name: int(t.rigid_body) for t in scenario.targets
            if isinstance(t, RigidBodyTarget) and t.name in followed}


# ------------------------------------------------------------------ the flight

@dataclass(frozen=True)
class FlyStatus:
    """A flight for a live view: (N,) State codes, goals reached, m to the current goal, pose age s, mocap Hz."""

    t: float
    states: np.ndarray
    goal_index: np.ndarray
    to_goal_m: np.ndarray
    mocap_age_s: np.ndarray
    mocap_rate_hz: np.ndarray


class SummaryRecorder:
    """Wraps the log writer: forwards ticks and events, and keeps the numbers of the flight summary.

    ``on_event`` is called with every event as it is recorded and ``on_status`` with a :class:`FlyStatus`
    at most every ``status_period_s`` of wall time (a view, never per tick); a view that raises is switched off
    with a logged error, so that it cannot stop a flight.
    """

    def __init__(self, writer, mocap: MocapPoses | None = None, on_event: Callable[[Event], None] | None = None,
                 on_status: Callable[[FlyStatus], None] | None = None, status_period_s: float = 0.25):
        self.writer = writer
        self.ticks = 0
        self.first_wall = math.nan
        self.last_wall = math.nan
        self.loop_s_max = 0.0
        self.loop_s_sum = 0.0
        self.late_s_max = 0.0
        self.events: list[Event] = []
        self.mocap, self.on_event, self.on_status = mocap, on_event, on_status
        self.status_period_s = float(status_period_s)
        self._shown = -math.inf

    def write_tick(self, record: TickRecord) -> None:
        now = time.monotonic()
        if self.ticks == 0:
            self.first_wall = now
        self.last_wall = now
        self.ticks += 1
        self.loop_s_sum += record.loop_s
        self.loop_s_max = max(self.loop_s_max, record.loop_s)
        self.late_s_max = max(self.late_s_max, record.late_s)
        self.writer.write_tick(record)
        if self.on_status is not None and now - self._shown >= self.status_period_s:
            self._shown = now
            rates = self.mocap.last.rates_hz if self.mocap is not None else np.full(len(record.states), math.nan)
            self._view(self.on_status, FlyStatus(record.t, record.states.copy(), record.goal_index.copy(),
                                                 np.linalg.norm(record.goals - record.positions, axis=1),
                                                 np.array(record.ages, dtype=float), rates.copy()))

    def write_events(self, events: Sequence[Event]) -> None:
        self.events.extend(events)
        self.writer.write_events(events)
        if self.on_event is not None:
            for event in events:
                self._view(self.on_event, event)

    def _view(self, show: Callable, what) -> None:
        try:
            show(what)
        except EmergencyStop:   # the second Ctrl-C, raised by its handler wherever the main thread is
            raise
        except Exception:
            log.exception("the live view of the flight failed; the flight goes on without it")
            self.on_event = self.on_status = None

    def kinds(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for e in self.events:
            counts[e.kind] = counts.get(e.kind, 0) + 1
        return counts


@dataclass(frozen=True)
class FlyRun:
    """A finished (or stopped) flight: where its log is, how it ended, what was measured."""

    folder: Path
    outcome: str                         # "done", "duration", "emergency", "takeoff failed: ..."
    result: LoopResult | None            # None when the loop did not end by itself
    summary: dict = field(default_factory=dict)   # also in the log folder as flight.json
    dry_run: bool = False

    @property
    def failed(self) -> bool:
        """The flight was cut short (emergency, take-off failure), whatever the report says."""
        return self.outcome not in ("done", "duration")


def run_fly(scenario: "Scenario", client: "NatNetClient", fleet: "TelloFleet | None", *,
            meshes: Sequence | None = None, duration_s: float | None = None, dry_run: bool = False,
            out_dir: str | Path = "logs", command_line: str = "", preflight_result: Preflight | None = None,
            on_tick: Callable[[float], None] | None = None, guidance: GuidanceLaw | None = None,
            mission: MissionConfig | None = None, on_event: Callable[[Event], None] | None = None,
            on_status: Callable[[FlyStatus], None] | None = None, view: "FlightRecorder | None" = None) -> FlyRun:
    """Take off, fly ``scenario`` through the shared loop paced to the wall clock, and land.

    ``duration_s`` (default ``fly.duration_s``) is the flight time after which
    every drone is landed; the loop then watches them down for up to
    ``fly.landing_offset_s + fly.lost_landing_s`` more (moving off a roof
    first, then down).  However the loop ends, every drone not down is
    sent ``land`` (never blocking).  With ``dry_run`` the loop runs on live
    mocap without take-off, rc or land.  Exceptions other than an emergency stop
    propagate, after landing every drone.  A live view gets every event as it is
    recorded (``on_event``, take-off included) and a :class:`FlyStatus` a few times
    a second (``on_status``); ``on_tick`` gets the loop time after every tick;
    ``view`` (a live view that only queues) every tick and event after the log.
    """
    from pgflow_cli.tello import TelloError

    cfg = scenario.fly
    # the flight monitors ask "closer than radius + their margin?": the clearance is exact that far out
    setup = prepare(scenario, meshes, guidance, mission, margin_m=max(cfg.building_margin_m, cfg.clearance_alarm_m))
    duration_s = cfg.duration_s if duration_s is None else float(duration_s)
    names = setup.names
    radii = np.array([d.radius for d in scenario.drones])
    bounds = np.array(scenario.arena.bounds, dtype=float)
    # one clearance call per tick, shared by every monitor that asks for it
    clearance = TickClearance(setup.clearance) if setup.clearance is not None else None

    carried = carried_targets(scenario)
    mocap = MocapPoses(client, [d.rigid_body for d in scenario.drones], target_bodies=tuple(carried.values()))
    # the missions follow a carried target where the mocap sees it, not its sim stand-in
    setup = replace(setup, targets={**setup.targets, **{name: MocapTarget(mocap, j) for j, name in enumerate(carried)}})
    sink = TelloCommands(fleet, names, mocap, cfg.mocap_hold_age_s, dry_run=dry_run)
    switch = LandSwitch(names, deadline_s=duration_s)
    followers = np.array([[d.follow == name for d in scenario.drones] for name in carried], dtype=bool)
    monitors = (
        MocapWatchdog(names, cfg.mocap_hold_age_s, cfg.mocap_land_age_s),
        TargetWatchdog(names, tuple(carried), followers.reshape(len(carried), len(names)), mocap.target_ages,
                       cfg.mocap_hold_age_s, cfg.mocap_land_age_s),
        Geofence(names, radii, bounds, cfg.geofence_margin_m, clearance, cfg.building_margin_m, cfg.breach_hold_s),
        ProximityAlarm(names, radii, cfg.separation_alarm_m, cfg.clearance_alarm_m, clearance),
        switch,
    )
    extra = {"duration_s": duration_s, "dry_run": dry_run, "realtime": True}
    if preflight_result is not None:
        extra["preflight"] = {"batteries_pct": dict(preflight_result.batteries),
                              "mocap_frame_rate_hz": preflight_result.frame_rate_hz,
                              "mocap_server": f"{preflight_result.server.app_name} "
                                              + ".".join(map(str, preflight_result.server.app_version)),
                              "natnet": ".".join(map(str, preflight_result.server.natnet_version[:2]))}
    outcome, result, takeoff_s = "done", None, None
    wall0 = time.monotonic()
    with open_log(setup, out_dir, seed=None, source="fly-dry-run" if dry_run else "fly", command_line=command_line,
                  extra=extra) as writer:
        recorder = SummaryRecorder(viewed(writer, view), mocap, on_event, on_status)
        # fly killed or frozen from take-off on: the switch hovers and lands every drone (pgflow_cli.deadman)
        deadman = DeadMan([(d.tello.ip, TELLO_COMMAND_PORT) for d in scenario.drones if d.tello is not None])
        # a landing drone lost this long is down by its own land manoeuvre: its mission is over
        loop = scenario_loop(setup, source=mocap, sink=sink, monitors=monitors, clearance=clearance,
                             lost=lambda: mocap.lost_for(cfg.mocap_land_age_s + cfg.lost_landing_s),
                             # a pose this old cannot guide a drone off a building: it lands straight down
                             stale=lambda: mocap.lost_for(cfg.mocap_hold_age_s),
                             land_followers=True,   # a follower done at a stopped target lands through the loop
                             recorder=recorder, clock=WallClock(),
                             on_tick=on_tick if dry_run else chain_ticks(deadman.beat, on_tick))
        with FlightInterrupts(sink, switch) as interrupts, nullcontext() if dry_run else deadman:
            try:
                takeoff_error = None
                if not dry_run:
                    t0 = time.monotonic()
                    try:
                        fleet.takeoff()
                    except TelloError as exc:
                        takeoff_error = str(exc)
                        recorder.write_events([Event(0.0, 0, "takeoff_failed", names, takeoff_error)])
                    else:
                        takeoff_s = time.monotonic() - t0
                        recorder.write_events([Event(0.0, 0, "takeoff", names, f"airborne after {takeoff_s:.2f} s")])
                if takeoff_error is None:
                    # landings off a roof may take fly.landing_offset_s before they begin
                    result = loop.run(duration_s + cfg.landing_offset_s + cfg.lost_landing_s)
                    outcome = result.reason
                    if outcome in ("done", "duration") and "target_lost" in recorder.kinds():
                        outcome = "target lost: its followers were landed"   # safe, but the mission was cut short
                else:
                    outcome = f"take-off failed: {takeoff_error}"
            except EmergencyStop as exc:
                outcome = "emergency"
                t, tick = recorder.ticks / scenario.guidance.rate_hz, recorder.ticks
                # the first interrupt's land_all, if no tick recorded it (the signal can cut a tick short)
                pending = () if "land_all" in recorder.kinds() else switch.event(t, tick)
                recorder.write_events([*pending, Event(t, tick, "emergency", names, str(exc))])
            except BaseException as exc:
                sink.land_all()
                recorder.write_events([Event(recorder.ticks / scenario.guidance.rate_hz, recorder.ticks,
                                             "aborted", names, f"{type(exc).__name__}: {exc}: landing all")])
                raise
            finally:
                if interrupts.count < 2 and not sink.emergency_sent:
                    # whatever is still up when the loop ends (cut short, out of time) is landed here
                    sink.land(loop.missions.states != State.LANDED)
                interrupts.join()
    wall_s = time.monotonic() - wall0
    summary = _summary(recorder, mocap, sink, scenario.guidance.rate_hz, takeoff_s, wall_s, outcome,
                       preflight_result)
    if result is not None and result.ticks:
        # the log's (and a live view's) share of each tick, after the commands are sent
        summary["tick_record_mean_ms"] = round(result.timing.log / result.ticks * 1e3, 6)
    (writer.folder / "flight.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    log.info("fly %s: %s, %d ticks, log in %s", scenario.name, outcome, recorder.ticks, writer.folder)
    return FlyRun(writer.folder, outcome, result, summary, dry_run)


def chain_ticks(*callbacks: Callable[[float], None] | None) -> Callable[[float], None]:
    """One ``on_tick`` callback calling each of ``callbacks`` that is not None, in order."""
    present = [callback for callback in callbacks if callback is not None]

    def tick(t: float) -> None:
        for callback in present:
            callback(t)

    return tick


def _summary(recorder: SummaryRecorder, mocap: MocapPoses, sink: TelloCommands, rate_hz: float,
             takeoff_s: float | None, wall_s: float, outcome: str, pre: Preflight | None) -> dict:
    """The measured numbers of a flight (JSON-ready)."""
    loop_wall = recorder.last_wall - recorder.first_wall if recorder.ticks > 1 else math.nan
    rate_mean, rate_min = mocap.rates()
    kinds = recorder.kinds()

    def number(x: float) -> float | None:
        return round(float(x), 6) if math.isfinite(x) else None

    return {
        "outcome": outcome,
        "ticks": recorder.ticks,
        "rate_hz": rate_hz,
        "loop_rate_hz": number((recorder.ticks - 1) / loop_wall) if recorder.ticks > 1 else None,
        "overruns": kinds.get("overrun", 0),
        "late_max_ms": number(recorder.late_s_max * 1e3),
        "tick_work_mean_ms": number(recorder.loop_s_sum / recorder.ticks * 1e3) if recorder.ticks else None,
        "tick_work_max_ms": number(recorder.loop_s_max * 1e3),
        "rc_packets": dict(zip(sink.names, sink.rc_sent.tolist())),
        "rc_rate_hz": dict(zip(sink.names, [number(r) for r in sink.rc_rate_hz()])),
        "mocap_rate_hz_mean": dict(zip(sink.names, [number(r) for r in rate_mean])),
        "mocap_rate_hz_min": dict(zip(sink.names, [number(r) for r in rate_min])),
        "mocap_packets": mocap_counters(mocap.client.stats()),
        "takeoff_s": number(takeoff_s) if takeoff_s is not None else None,
        "tello_sends": sink.fleet.sends() if sink.fleet is not None else None,
        "wall_s": number(wall_s),
        "events": kinds,
        "batteries_pct": dict(pre.batteries) if pre is not None else None,
    }
