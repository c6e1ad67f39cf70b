"""Safety of real flights: the pre-flight checks and in-flight monitors of ``pgflow fly``.

Pre-flight (pure functions over arrays; each returns :class:`Refusal` lines
that name the drone):

* :func:`check_plan` -- every drone can be flown (Tello link, rigid body) and
  its start and goals, and every target point, lie inside the geofence;
* :func:`check_mocap` -- every rigid body is streamed, tracked, fresh, at a
  healthy rate and within a tolerance of its start (horizontally: the drones
  sit on the floor below their starts before take-off);
* :func:`check_batteries` -- every battery at or above its floor.

In flight, :class:`~pgflow_cli.loop.SafetyMonitor` objects for the shared loop
(each ``check(view) -> SafetyResponse``, one action per drone, events when a
condition begins or ends, never every tick):

* :class:`MocapWatchdog` -- a pose older than ``hold_age_s`` holds the drone
  (zero velocity, rc 0), older than ``land_age_s`` lands it;
* :class:`TargetWatchdog` -- the same staging for a carried target's pose,
  applied to the drones that follow it;
* :class:`Geofence` -- outside the arena walls and ceiling shrunk by a margin,
  or closer than its radius plus a margin to a building: hold, and land if
  still out after ``hold_s``;
* :class:`ProximityAlarm` -- separation and clearance alarms (events only);
* :class:`LandSwitch` -- lands everyone on request (Ctrl-C, from any thread)
  or when the flight time is over.

Drones that are landing or landed are left alone by every monitor: the land
manoeuvre is the drone's own.  :class:`FlightInterrupts` turns Ctrl-C into
those requests: the first SIGINT or SIGTERM of a flight trips the
:class:`LandSwitch` (the loop lands every drone, off the buildings first), the second sends ``emergency``.
All positions ENU metres, times seconds.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Protocol, Sequence

import numpy as np

from pgflow_cli.geometry.clearance import inside_box
from pgflow_cli.loop import LOOP_TIME_SLACK, Action, Event, SafetyResponse, State, TickView, airborne
from pgflow_cli.scenario.load import format_point
from pgflow_cli.scenario.models import RigidBodyTarget, WaypointTarget

if TYPE_CHECKING:
    from pgflow_cli.geometry import ClearanceFn

log = logging.getLogger(__name__)

#: signals that land every drone (first) and send emergency (second) during a flight
FLIGHT_SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: how long the end of a flight waits for the threads that sent land/emergency from a signal, s
_SIGNAL_THREAD_JOIN_S = 2.0


# ------------------------------------------------------------------ refusals

@dataclass(frozen=True)
class Refusal:
    """One reason not to fly; ``drone`` is None when it is about no single drone."""

    drone: str | None
    reason: str

    def __str__(self) -> str:
        return self.reason if self.drone is None else f"{self.drone}: {self.reason}"


class PreflightRefused(Exception):
    """Pre-flight found reasons not to fly; ``str()`` is one line (the first reason, and how many more)."""

    def __init__(self, refusals: Sequence[Refusal]):
        self.refusals = tuple(refusals)
        more = len(self.refusals) - 1
        super().__init__("pre-flight refused: " + str(self.refusals[0])
                         + (f" (and {more} more: {'; '.join(map(str, self.refusals[1:]))})" if more else ""))

    @property
    def drones(self) -> tuple[str, ...]:
        """The drones named by the refusals, in order, without repeats."""
        return tuple(dict.fromkeys(r.drone for r in self.refusals if r.drone is not None))


# ------------------------------------------------------------------ geofence

def geofence_box(bounds: np.ndarray, margin_m: float) -> np.ndarray:
    """The geofence (2, 3): the arena ``bounds`` (2, 3) with walls and ceiling moved in by ``margin_m``.

    The floor is not fenced (its lower z is -inf): drones take off from it and
    land on it, and going below it is a ground collision, not a breach.
    """
    bounds = np.asarray(bounds, dtype=float).reshape(2, 3)
    box = bounds + np.array([[margin_m, margin_m, 0.0], [-margin_m, -margin_m, -margin_m]])
    box[0, 2] = -math.inf
    return box


# ------------------------------------------------------------------ pre-flight

def check_plan(scenario) -> list[Refusal]:
    """Can this scenario be flown?  Mocap block, Tello links, rigid bodies, points inside the geofence."""
    refusals: list[Refusal] = []
    if scenario.arena.mocap is None:
        refusals.append(Refusal(None, "arena.mocap is missing: fly needs the motion-capture server's address"))
    box = geofence_box(np.array(scenario.arena.bounds), scenario.fly.geofence_margin_m)
    fence = (f"the geofence (arena bounds shrunk by fly.geofence_margin_m = {scenario.fly.geofence_margin_m:g} m: "
             f"{format_point(box[0, :2])} to {format_point(box[1])} m)")
    for drone in scenario.drones:
        if drone.tello is None:
            refusals.append(Refusal(drone.name, "has no tello: {ip: ...} block"))
        if drone.rigid_body is None:
            refusals.append(Refusal(drone.name, "has no rigid_body id: fly cannot track it"))
        points = [("start", drone.start)] + [(f"goal {k + 1}", g) for k, g in enumerate(drone.goals or ())]
        for what, point in points:
            if not inside_box(np.array(point), box):
                refusals.append(Refusal(drone.name, f"{what} {format_point(point)} is outside {fence}"))
    for target in scenario.targets:
        if isinstance(target, RigidBodyTarget):     # where it is, fly reads from the mocap (pre-flight checks it)
            continue
        points = target.points if isinstance(target, WaypointTarget) else (target.start,)
        for point in points:
            if not inside_box(np.array(point), box):
                refusals.append(Refusal(None, f"target {target.name}: {format_point(point)} is outside {fence}"))
    return refusals


def check_mocap(names: Sequence[str], rigid_bodies: Sequence[int], starts: np.ndarray | None, *,
                seen: np.ndarray, tracked: np.ndarray, positions: np.ndarray, rates_hz: np.ndarray,
                ages_s: np.ndarray, start_tolerance_m: float, min_rate_hz: float,
                max_age_s: float) -> list[Refusal]:
    """Pre-flight verdict on N rigid bodies (drones, or carried targets named ``target NAME``).

    starts, positions : (N, 3) m (positions ENU, NaN where never tracked; ``starts`` None: no start to
    be near, a carried target); seen, tracked : (N,) bool (in the stream at all; tracked in its latest
    frame); rates_hz : (N,) valid samples per second; ages_s : (N,) age of the latest valid sample.
    A body passes when tracked, ``age <= max_age_s``, ``rate >= min_rate_hz`` and (with ``starts``) a
    horizontal distance to its start ``<= start_tolerance_m``.
    """
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    starts = positions if starts is None else np.asarray(starts, dtype=float).reshape(-1, 3)
    offset = np.linalg.norm(positions[:, :2] - starts[:, :2], axis=1)
    refusals: list[Refusal] = []
    for i, (name, body) in enumerate(zip(names, rigid_bodies)):
        if not seen[i]:
            refusals.append(Refusal(name, f"rigid body {body} is not in the mocap stream"))
        elif not tracked[i] or not np.all(np.isfinite(positions[i])):
            refusals.append(Refusal(name, f"rigid body {body} is not tracked (markers hidden or body disabled?)"))
        elif not ages_s[i] <= max_age_s:
            refusals.append(Refusal(name, f"rigid body {body}: latest pose is {ages_s[i]:.2f} s old "
                                          f"(more than {max_age_s:g} s)"))
        elif not rates_hz[i] >= min_rate_hz:
            refusals.append(Refusal(name, f"rigid body {body} streams at {rates_hz[i]:.0f} Hz, "
                                          f"below fly.min_mocap_rate_hz = {min_rate_hz:g} Hz"))
        elif not offset[i] <= start_tolerance_m:     # (a NaN offset is caught as untracked above)
            refusals.append(Refusal(name, f"is at {format_point(np.round(positions[i], 2))} m, {offset[i]:.2f} m "
                                          f"(horizontally) from its start {format_point(starts[i])}: place it within "
                                          f"fly.start_tolerance_m = {start_tolerance_m:g} m"))
    return refusals


def check_batteries(names: Sequence[str], batteries_pct: Sequence[int],
                    floors_pct: Sequence[int]) -> list[Refusal]:
    """Refuse every drone whose battery (%) is below its floor (%); at the floor is enough."""
    return [Refusal(name, f"battery {battery} % is below its floor {floor} % (tello.battery_floor_pct)")
            for name, battery, floor in zip(names, batteries_pct, floors_pct) if battery < floor]


# ------------------------------------------------------------------ monitors

def _actions(land: np.ndarray, hold: np.ndarray) -> np.ndarray:
    return np.where(land, Action.LAND, np.where(hold, Action.HOLD, Action.NONE)).astype(np.int8)


def stale_stages(ages_s: np.ndarray, watched: np.ndarray, hold_age_s: float,
                 land_age_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(stale, lost) (N,) bool: ``watched`` poses older than ``hold_age_s``, and than ``land_age_s`` (NaN: older)."""
    return watched & ~(ages_s <= hold_age_s), watched & ~(ages_s <= land_age_s)


class MocapWatchdog:
    """Staged response to stale mocap: pose older than ``hold_age_s`` -> HOLD, older than ``land_age_s`` -> LAND.

    "Older than" is strict: at exactly a threshold nothing happens yet.  A NaN or
    infinite age (never seen) counts as older than both.  Events: ``mocap_stale``
    (hold begins), ``mocap_recovered`` (a fresh pose before the land threshold),
    ``mocap_lost`` (land).
    """

    def __init__(self, names: Sequence[str], hold_age_s: float, land_age_s: float):
        if not land_age_s > hold_age_s:
            raise ValueError(f"land_age_s ({land_age_s}) must be more than hold_age_s ({hold_age_s})")
        self.names = tuple(names)
        self.hold_age_s, self.land_age_s = float(hold_age_s), float(land_age_s)
        self._stale = np.zeros(len(self.names), dtype=bool)

    def check(self, view: TickView) -> SafetyResponse:
        ages = np.asarray(view.ages, dtype=float)
        up = airborne(view.states)
        stale, lost = stale_stages(ages, up, self.hold_age_s, self.land_age_s)
        events: list[Event] = []
        for i in np.flatnonzero(stale & ~lost & ~self._stale):
            events.append(Event(view.t, view.tick, "mocap_stale", (self.names[i],),
                                f"pose {ages[i]:.3f} s old (> {self.hold_age_s:g} s): holding"))
        for i in np.flatnonzero(lost):
            events.append(Event(view.t, view.tick, "mocap_lost", (self.names[i],),
                                f"pose {ages[i]:.3f} s old (> {self.land_age_s:g} s): landing"))
        for i in np.flatnonzero(self._stale & up & ~stale):
            events.append(Event(view.t, view.tick, "mocap_recovered", (self.names[i],),
                                f"pose {ages[i]:.3f} s old: resuming"))
        self._stale = stale
        return SafetyResponse(_actions(lost, stale), tuple(events))


class TargetWatchdog:
    """Stale mocap of a carried target: its followers hold past ``hold_age_s``, land past ``land_age_s``.

    ``targets`` T names; ``followers`` (T, N) bool, drone i follows target j;
    ``ages`` () -> (T,) s, the age of each target's pose at this tick (the
    flight's :meth:`~pgflow_cli.mocap.MocapPoses.target_ages`).  Staged as
    :class:`MocapWatchdog` is; events, naming the target and given to its
    airborne followers: ``target_stale`` (they hold), ``target_recovered`` (a
    fresh pose before the land age: they follow again), ``target_lost`` (they land).
    """

    def __init__(self, names: Sequence[str], targets: Sequence[str], followers: np.ndarray,
                 ages: Callable[[], np.ndarray], hold_age_s: float, land_age_s: float):
        self.names, self.targets = tuple(names), tuple(targets)
        self.followers = np.asarray(followers, dtype=bool).reshape(len(self.targets), len(self.names))
        self.ages = ages
        self.hold_age_s, self.land_age_s = float(hold_age_s), float(land_age_s)
        self._stale = np.zeros(len(self.targets), dtype=bool)
        self._idle = SafetyResponse(np.zeros(len(self.names), dtype=np.int8))

    def check(self, view: TickView) -> SafetyResponse:
        if not self.targets:            # the common flight: no carried target, nothing to do at 40 Hz
            return self._idle
        ages = np.asarray(self.ages(), dtype=float)
        crew = self.followers & airborne(view.states)                             # (T, N) the followers still up
        stale, lost = stale_stages(ages, crew.any(axis=1), self.hold_age_s, self.land_age_s)
        events: list[Event] = []

        def tell(j: int, kind: str, what: str) -> None:
            events.append(Event(view.t, view.tick, kind, tuple(self.names[i] for i in np.flatnonzero(crew[j])),
                                f"target {self.targets[j]}: pose {ages[j]:.3f} s old {what}"))

        for j in np.flatnonzero(stale & ~lost & ~self._stale):
            tell(j, "target_stale", f"(> {self.hold_age_s:g} s): its followers hold")
        for j in np.flatnonzero(lost):
            tell(j, "target_lost", f"(> {self.land_age_s:g} s): its followers land")
        for j in np.flatnonzero(self._stale & ~stale & crew.any(axis=1)):
            tell(j, "target_recovered", "again: its followers follow it")
        self._stale = stale
        return SafetyResponse(_actions((lost[:, None] & crew).any(axis=0), (stale[:, None] & crew).any(axis=0)),
                              tuple(events))


class Geofence:
    """Hold, then land, a drone outside the geofence or too close to a building.

    Breach: outside :func:`geofence_box` of ``bounds`` and ``margin_m``, or (with
    ``clearance``) closer than ``radii + building_margin_m`` to a building.  A
    breach begins with HOLD (event ``geofence_hold``); still in breach
    ``hold_s`` after it began (loop time, inclusive) the drone lands (event
    ``geofence_land``); back inside before that, it resumes (``geofence_clear``).
    """

    def __init__(self, names: Sequence[str], radii: np.ndarray, bounds: np.ndarray, margin_m: float,
                 clearance: ClearanceFn | None = None, building_margin_m: float = 0.0, hold_s: float = 0.5):
        self.names = tuple(names)
        self.radii = np.asarray(radii, dtype=float)
        self.box = geofence_box(bounds, margin_m)
        self.clearance = clearance
        self.building_margin_m = float(building_margin_m)
        self.hold_s = float(hold_s)
        self._since = np.full(len(self.names), math.nan)   # loop time the current breach began
        self._breach = np.zeros(len(self.names), dtype=bool)

    def breaches(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(outside (N,), near_building (N,)) bool for ``positions`` (N, 3)."""
        outside = ~inside_box(positions, self.box)
        if self.clearance is None:
            return outside, np.zeros_like(outside)
        gaps = np.asarray(self.clearance(np.asarray(positions, dtype=float).reshape(-1, 3)), dtype=float)
        return outside, ~(gaps >= self.radii + self.building_margin_m)

    def check(self, view: TickView) -> SafetyResponse:
        outside, near = self.breaches(view.positions)
        breach = airborne(view.states) & (outside | near)
        begun = breach & np.isnan(self._since)
        self._since = np.where(breach, np.where(begun, view.t, self._since), math.nan)
        land = breach & (view.t - self._since >= self.hold_s - LOOP_TIME_SLACK)
        def where(i: int) -> str:
            why = "outside the geofence" if outside[i] else "too close to a building"
            return "{} at ({:.2f}, {:.2f}, {:.2f}) m".format(why, *view.positions[i])

        events: list[Event] = []
        for i in np.flatnonzero(begun & ~land):
            events.append(Event(view.t, view.tick, "geofence_hold", (self.names[i],), f"{where(i)}: holding"))
        for i in np.flatnonzero(land):
            events.append(Event(view.t, view.tick, "geofence_land", (self.names[i],),
                                f"{where(i)} for {view.t - self._since[i]:.2f} s: landing"))
        for i in np.flatnonzero(self._breach & ~breach & airborne(view.states)):
            events.append(Event(view.t, view.tick, "geofence_clear", (self.names[i],), "back inside: resuming"))
        self._breach = breach
        return SafetyResponse(_actions(land, breach), tuple(events))


class ProximityAlarm:
    """Separation and clearance alarms: events only, when a drone comes too close (no action).

    ``separation_alarm`` when two drones not yet landed come closer than
    ``separation_m`` (centre distance); ``clearance_alarm`` when an airborne
    drone comes within ``radii + clearance_margin_m`` of a building.
    """

    def __init__(self, names: Sequence[str], radii: np.ndarray, separation_m: float,
                 clearance_margin_m: float, clearance: ClearanceFn | None = None):
        self.names = tuple(names)
        self.radii = np.asarray(radii, dtype=float)
        self.separation_m = float(separation_m)
        self.clearance_margin_m = float(clearance_margin_m)
        self.clearance = clearance
        n = len(self.names)
        self._pairs = np.zeros((n, n), dtype=bool)
        self._near = np.zeros(n, dtype=bool)

    def check(self, view: TickView) -> SafetyResponse:
        p = np.asarray(view.positions, dtype=float)
        n = len(self.names)
        up = np.asarray(view.states) != State.LANDED
        distance = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
        pairs = (distance < self.separation_m) & up[:, None] & up[None, :] & ~np.eye(n, dtype=bool)
        events: list[Event] = []
        for i, j in zip(*np.nonzero(np.triu(pairs & ~self._pairs, 1))):
            events.append(Event(view.t, view.tick, "separation_alarm", (self.names[i], self.names[j]),
                                f"{distance[i, j]:.3f} m apart (< {self.separation_m:g} m)"))
        self._pairs = pairs
        near = np.zeros(n, dtype=bool)
        if self.clearance is not None:
            gaps = np.asarray(self.clearance(p.reshape(-1, 3)), dtype=float)
            near = airborne(view.states) & (gaps < self.radii + self.clearance_margin_m)
            for i in np.flatnonzero(near & ~self._near):
                events.append(Event(view.t, view.tick, "clearance_alarm", (self.names[i],),
                                    f"{gaps[i]:.3f} m from a building (< radius + {self.clearance_margin_m:g} m)"))
        self._near = near
        return SafetyResponse(np.zeros(n, dtype=np.int8), tuple(events))


class LandSwitch:
    """Lands every drone once :meth:`trigger` was called (any thread) or loop time reaches ``deadline_s``.

    Event ``land_all`` (once) with the reason.
    """

    def __init__(self, names: Sequence[str], deadline_s: float | None = None):
        self.names = tuple(names)
        self.deadline_s = deadline_s
        self._lock = threading.Lock()
        self._reason: str | None = None
        self._announced = False

    def trigger(self, reason: str) -> None:
        """Ask every drone to land at the next tick (the first reason is kept)."""
        with self._lock:
            if self._reason is None:
                self._reason = reason

    @property
    def triggered(self) -> bool:
        with self._lock:
            return self._reason is not None

    def check(self, view: TickView) -> SafetyResponse:
        if self.deadline_s is not None and view.t >= self.deadline_s - LOOP_TIME_SLACK:
            self.trigger(f"flight time {self.deadline_s:g} s is over")
        n = len(self.names)
        if not self.triggered:
            return SafetyResponse(np.zeros(n, dtype=np.int8))
        return SafetyResponse(np.where(airborne(view.states), Action.LAND, Action.NONE).astype(np.int8),
                              self.announce(view.t, view.tick))

    def announce(self, t: float, tick: int) -> tuple[Event, ...]:
        """The ``land_all`` event if triggered and not yet announced (then never again), else ()."""
        with self._lock:
            if self._reason is None or self._announced:
                return ()
            self._announced = True
        return self.event(t, tick)

    def event(self, t: float, tick: int) -> tuple[Event, ...]:
        """The ``land_all`` event if triggered, announced or not, else ()."""
        with self._lock:
            reason = self._reason
        return () if reason is None else (Event(t, tick, "land_all", self.names, f"{reason}: landing all"),)


class TickClearance:
    """Memoises a clearance function for one set of points, so monitors of one tick share a call.

    ``clearance`` maps (m, 3) points to (m,) metres; calling this with the same
    points (by value) as the last call returns the last answer.
    """

    def __init__(self, clearance: ClearanceFn):
        self._clearance = clearance
        self._points: np.ndarray | None = None
        self._gaps: np.ndarray | None = None

    def __call__(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=float)
        if self._points is None or self._points.shape != points.shape \
                or not np.array_equal(self._points, points, equal_nan=True):
            self._gaps = np.asarray(self._clearance(points), dtype=float)
            self._points = points.copy()
        return self._gaps.copy()


# -------------------------------------------------------------- interruptions

class StopSink(Protocol):
    """Where the second interrupt stops a flight (:class:`pgflow_cli.fly.TelloCommands`): never blocks."""

    def emergency(self) -> None: ...


class EmergencyStop(Exception):
    """The second interrupt of a flight: emergency was sent to every drone."""


class FlightInterrupts:
    """Staged signal handling during a flight (a context manager; main thread only).

    First signal: ``switch.trigger`` only: the loop lands everyone at its next
    tick, each moved off any building's footprint first
    (:mod:`pgflow_cli.landing`), and watches them down.  Second:
    ``sink.emergency()`` (motors off: every drone falls where it is) and
    :class:`EmergencyStop` is raised in the loop.  The emergency goes through a
    thread: a signal handler runs in the main thread, possibly while the loop
    holds the fleet's send lock.
    """

    def __init__(self, sink: StopSink, switch: LandSwitch, signals: Sequence[int] = FLIGHT_SIGNALS):
        self.sink, self.switch, self.signals = sink, switch, tuple(signals)
        self.count = 0
        self._previous: dict[int, object] = {}
        self._threads: list[threading.Thread] = []

    def _run(self, target: Callable[[], object]) -> None:
        thread = threading.Thread(target=target, name="flight-interrupt", daemon=True)
        self._threads.append(thread)
        thread.start()

    def handle(self, signum: int, frame=None) -> None:
        self.count += 1
        name = signal.Signals(signum).name
        if self.count == 1:
            # the loop lands them at its next tick, each moved off any building first (a fleet-wide land now
            # would drop them onto roofs); a loop that has stopped ticking is the dead-man's switch's to land
            log.warning("%s: landing every drone (again for emergency)", name)
            self.switch.trigger(f"{name} received")
            return
        self._run(self.sink.emergency)
        raise EmergencyStop(f"{name} received twice: emergency sent to every drone")

    def join(self) -> None:
        for thread in self._threads:
            thread.join(_SIGNAL_THREAD_JOIN_S)

    def __enter__(self) -> "FlightInterrupts":
        if threading.current_thread() is threading.main_thread():
            for sig in self.signals:
                self._previous[sig] = signal.signal(sig, self.handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous.clear()
        self.join()
