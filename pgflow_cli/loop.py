"""The fixed-rate guidance loop shared by ``pgflow sim`` and ``pgflow fly``, and the protocols it runs on.

Each tick k (loop time ``t = k / rate_hz``):

1. read the poses of all drones from a :class:`PoseSource`;
2. advance the missions (a :class:`MissionPlan`: goals in order, then hover
   and land; or follow a moving target);
3. compute the guidance commands of all drones in ONE call;
4. run the safety monitors (:class:`SafetyMonitor`): they record events and
   may ask a drone to hold (zero velocity this tick) or to land;
5. send the commands and states to a :class:`CommandSink`;
6. append the tick and its events to the flight recorder (the log).

``sim`` plugs in simulated drones as both pose source and command sink and
runs as fast as the CPU allows; ``fly`` plugs in the mocap client and the
Tello link and paces the loop to a :class:`Clock` on absolute deadlines
(``start + k * dt``, so sleeps never accumulate drift); ticks that end after
their deadline are recorded as ``overrun`` events.  Both are wired the same
way by :func:`pgflow_cli.run.scenario_loop`; this module imports nothing of
pgflow's, so every other part can build on its types.

All positions are ENU metres, velocities m/s, times s.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Callable, NamedTuple, Protocol, Sequence

import numpy as np

log = logging.getLogger(__name__)

#: loop times are k / rate_hz and durations whole numbers of ticks: comparisons of them (in s, or in ticks) absorb
#: their rounding with this, far above float64 rounding and far below a tick (0.3 s at 40 Hz is 11.999... ticks)
LOOP_TIME_SLACK = 1e-9


class State(IntEnum):
    """What a drone is doing; the log's ``state`` column is the lower-case name."""

    FLYING = 0      # guided to its current goal
    FOLLOWING = 1   # guided to a moving target
    HOVERING = 2    # zero velocity: after the last goal (then lands) or a follower at a stopped target
    LANDING = 3     # the land manoeuvre (the sink lands the drone)
    LANDED = 4      # on the ground, motors off
    HOLDING = 5     # zero velocity this tick on a safety monitor's request; the mission resumes after
    CLEARING = 6    # sent to land above a building: guided off its footprint first, then LANDING


STATE_NAMES: tuple[str, ...] = tuple(s.name.lower() for s in State)
GUIDED_STATES: frozenset[str] = frozenset({"flying", "following", "clearing"})

# State codes as plain ints for the per-tick array compares (an IntEnum member lookup costs more than they do)
_FLYING, _FOLLOWING, _CLEARING = int(State.FLYING), int(State.FOLLOWING), int(State.CLEARING)


def airborne(states: np.ndarray) -> np.ndarray:
    """(N,) True where a drone's flight is its mission's: not yet sent to land (CLEARING, LANDING, LANDED).

    Safety monitors act on these only: a drone moving off a building to land, or landing, is on its way down.
    """
    states = np.asarray(states)
    return (states != State.LANDING) & (states != State.LANDED) & (states != State.CLEARING)


class Action(IntEnum):
    """A safety monitor's request for one drone; the strongest request of all monitors wins."""

    NONE = 0
    HOLD = 1
    LAND = 2


class Poses(NamedTuple):
    """What the pose source reports for N drones at one tick."""

    positions: np.ndarray   # (N, 3) m
    velocities: np.ndarray  # (N, 3) m/s
    ages: np.ndarray        # (N,) s since the pose was measured


@dataclass(frozen=True)
class Event:
    """Something that happened at a tick, involving some drones (names)."""

    t: float
    tick: int
    kind: str
    drones: tuple[str, ...]
    detail: str = ""


# ------------------------------------------------------------------- protocols

class PoseSource(Protocol):
    """Where poses come from: simulated drones, or the motion-capture client."""

    def poses(self, t: float) -> Poses: ...


class CommandSink(Protocol):
    """Where commands go: simulated drones, or the Tello link.

    ``commands`` (N, 3) ENU m/s; ``states`` (N,) :class:`State` codes.  A sink
    lands a drone whose state is LANDING (the land manoeuvre is the drone's
    own) and keeps a LANDED drone on the ground.
    """

    def send(self, t: float, commands: np.ndarray, states: np.ndarray) -> None: ...


class GuidanceLaw(Protocol):
    """Velocity commands (N, 3) m/s for drones at ``positions`` (N, 3) going to ``goals`` (N, 3).

    A law may also offer ``threads()``, a context the loop enters once around all its ticks, and
    ``among(active)``, the law for the vehicles ``active`` (N,) bool only (see :meth:`Loop._guided_without`).
    """

    def commands(self, positions: np.ndarray, goals: np.ndarray) -> np.ndarray: ...


class Clock(Protocol):
    """Wall time for a paced loop (s, monotonic)."""

    def now(self) -> float: ...

    def sleep_until(self, deadline: float) -> None: ...


@dataclass(frozen=True)
class TickView:
    """What safety monitors see at one tick (arrays are read-only copies)."""

    tick: int
    t: float
    names: tuple[str, ...]
    positions: np.ndarray   # (N, 3) m
    velocities: np.ndarray  # (N, 3) m/s
    ages: np.ndarray        # (N,) s
    states: np.ndarray      # (N,) State codes
    goals: np.ndarray       # (N, 3) m


@dataclass(frozen=True)
class SafetyResponse:
    """A monitor's answer: one :class:`Action` per drone and the events to record."""

    actions: np.ndarray                  # (N,) Action codes
    events: tuple[Event, ...] = ()


class SafetyMonitor(Protocol):
    """A per-tick safety check (contacts, geofence, mocap watchdog, Ctrl-C, ...)."""

    def check(self, view: TickView) -> SafetyResponse: ...


@dataclass(frozen=True)
class TickRecord:
    """One tick as the flight recorder stores it."""

    tick: int
    t: float
    positions: np.ndarray   # (N, 3) m, the poses the loop used
    velocities: np.ndarray  # (N, 3) m/s
    ages: np.ndarray        # (N,) s
    commands: np.ndarray    # (N, 3) m/s, as sent
    goals: np.ndarray       # (N, 3) m, current goal or target position
    goal_index: np.ndarray  # (N,) goals reached so far
    states: np.ndarray      # (N,) State codes, as sent
    loop_s: float           # wall time of the tick's work, s
    guidance_s: float       # wall time of the guidance call, s
    late_s: float           # how far the tick ended after its deadline (paced loops), s


class FlightRecorder(Protocol):
    """The log: takes every tick and every event, in order."""

    def write_tick(self, record: TickRecord) -> None: ...

    def write_events(self, events: Sequence[Event]) -> None: ...


class WallClock:
    """The real monotonic clock."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, deadline: float) -> None:
        while (remaining := deadline - time.monotonic()) > 0:
            time.sleep(remaining)


class MissionPlan(Protocol):
    """The missions of N drones as the loop drives them (:class:`pgflow_cli.missions.Missions`).

    ``states`` (N,) State codes and ``goal_index`` (N,) goals reached so far
    are read every tick; they change only through :meth:`update` and :meth:`land`.
    """

    states: np.ndarray
    goal_index: np.ndarray

    def update(self, tick: int, t: float, positions: np.ndarray) -> tuple[np.ndarray, list[Event]]:
        """Advance to ``t`` given ``positions`` (N, 3); return the goals (N, 3) and the events."""
        ...

    def land(self, mask: np.ndarray, tick: int, t: float) -> list[Event]:
        """Send the drones in ``mask`` (N,) to land (CLEARING or LANDING, unless already); return the events."""
        ...

    def down(self) -> np.ndarray:
        """(N,) True where a drone is presumed down without being seen down (its pose lost while it landed)."""
        ...

    def terminal(self) -> np.ndarray:
        """(N,) True where a drone's mission is over."""
        ...


# ------------------------------------------------------------------------ loop

@dataclass
class LoopTiming:
    """Wall time spent per phase of the loop, summed over ticks (s)."""

    poses: float = 0.0
    missions: float = 0.0
    guidance: float = 0.0
    safety: float = 0.0
    sink: float = 0.0
    log: float = 0.0
    max_tick: float = 0.0
    overruns: int = 0

    def total(self) -> float:
        return self.poses + self.missions + self.guidance + self.safety + self.sink + self.log


@dataclass(frozen=True)
class LoopResult:
    """How a run ended."""

    ticks: int                 # ticks run
    t_end_s: float             # loop time of the last tick
    reason: str                # "done" (every mission over) or "duration"
    events: tuple[Event, ...]
    timing: LoopTiming = field(default_factory=LoopTiming)


class Loop:
    """The fixed-rate loop (see the module docstring).

    Parameters
    ----------
    names : N drone names
    source, sink : PoseSource, CommandSink
    guidance : GuidanceLaw, called once per tick for all drones
    missions : MissionPlan
    rate_hz : loop rate
    monitors : safety monitors, run every tick in order
    recorder : the log, or None
    clock : pace the loop to this clock (None: as fast as possible, loop time only)
    on_tick : called with the loop time after every tick (progress display)
    """

    def __init__(self, names: Sequence[str], source: PoseSource, sink: CommandSink, guidance: GuidanceLaw,
                 missions: MissionPlan, rate_hz: float, monitors: Sequence[SafetyMonitor] = (),
                 recorder: FlightRecorder | None = None, clock: Clock | None = None,
                 on_tick: Callable[[float], None] | None = None):
        self.names = tuple(names)
        self.source, self.sink, self.guidance = source, sink, guidance
        self.missions = missions
        self.rate_hz = float(rate_hz)
        self.monitors = tuple(monitors)
        self.recorder = recorder
        self.clock = clock
        self.on_tick = on_tick
        self._narrowed = None   # (drones down as bytes, the law narrowed to the others)

    def _guided_without(self, down: np.ndarray, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """(N, 3) commands with the drones ``down`` (N,) left out: no sources for the others, 0 for themselves.

        A drone presumed down (its pose lost while it landed) is on the floor somewhere below its last pose,
        not at it: a source kept there would push the others away from a point where nothing is (issue 13:
        one climbed to 1.9 m and out of the geofence), and one moved to the floor would still lift them
        (a drone crossing 1 m above the spot climbed 0.33 m).  A law with ``among(active)`` (per-vehicle
        radii, :class:`pgflow_cli.guidance.Guidance`) is narrowed to the others, once per set of drones down.
        """
        keep = ~down
        guided = np.zeros((len(self.names), 3))
        if not np.count_nonzero(keep):
            return guided
        key = down.tobytes()
        if self._narrowed is None or self._narrowed[0] != key:
            among = getattr(self.guidance, "among", None)
            self._narrowed = (key, among(keep) if among is not None else self.guidance)
        guided[keep] = np.asarray(self._narrowed[1].commands(positions[keep], goals[keep]), dtype=float).reshape(-1, 3)
        return guided

    def run(self, duration_s: float) -> LoopResult:
        """Run ticks 0, 1, ... until every mission is over or loop time passes ``duration_s``."""
        # a law with a threads() context (pgflow_cli.guidance.Guidance) caps its BLAS threads once for the
        # whole run instead of once per tick
        threads = getattr(self.guidance, "threads", None)
        with threads() if threads is not None else contextlib.nullcontext():
            return self._run(duration_s)

    def _run(self, duration_s: float) -> LoopResult:
        dt = 1.0 / self.rate_hz
        last_tick = math.floor(duration_s * self.rate_hz + LOOP_TIME_SLACK)
        timing = LoopTiming()
        all_events: list[Event] = []
        start = self.clock.now() if self.clock is not None else 0.0
        n = len(self.names)
        no_action = np.zeros(n, dtype=np.int8)
        no_action.flags.writeable = False   # every tick's starting point: monitors' answers combine into new arrays
        no_invalid = np.zeros(n, dtype=bool)
        no_invalid.flags.writeable = False
        guided_key = None   # the states (bytes) that is_guided and all_guided were worked out for
        tick, t, reason = 0, 0.0, "duration"
        for tick in range(last_tick + 1):
            t = tick / self.rate_hz
            if self.clock is not None and tick > 0:
                self.clock.sleep_until(start + tick * dt)
            t0 = time.perf_counter()
            poses = self.source.poses(t)
            positions = np.asarray(poses.positions, dtype=float)
            t1 = time.perf_counter()
            goals, events = self.missions.update(tick, t, positions)
            t2 = time.perf_counter()
            down = self.missions.down()
            if np.count_nonzero(down):
                guided = self._guided_without(down, positions, goals)
            else:
                guided = np.asarray(self.guidance.commands(positions, goals), dtype=float).reshape(n, 3)
            t3 = time.perf_counter()

            states = self.missions.states.copy()
            view = TickView(tick, t, self.names, positions, np.asarray(poses.velocities, dtype=float),
                            np.asarray(poses.ages, dtype=float), states, goals)
            # requests and invalid commands are rare: they are looked for first, and handled only when there are some
            actions = no_action
            for monitor in self.monitors:
                response = monitor.check(view)
                if np.count_nonzero(response.actions):
                    actions = np.maximum(actions, response.actions)
                events.extend(response.events)
            acting = actions is not no_action
            if acting:
                events.extend(self.missions.land(actions == Action.LAND, tick, t))
            states = self.missions.states.copy()
            # states rarely change from one tick to the next: who is guided is worked out again only when they do
            if (key := states.tobytes()) != guided_key:
                guided_key = key
                is_guided = (states == _FLYING) | (states == _FOLLOWING) | (states == _CLEARING)
                all_guided = np.count_nonzero(is_guided) == n
            invalid = no_invalid
            if not math.isfinite(np.add.reduce(guided, axis=None)):   # a finite sum has no NaN or inf in it
                invalid = is_guided & ~np.logical_and.reduce(np.isfinite(guided), axis=1)
                for i in np.flatnonzero(invalid):
                    events.append(Event(t, tick, "guidance_invalid", (self.names[i],), "non-finite command: holding"))
            if acting or invalid is not no_invalid:
                hold = is_guided & ((actions == Action.HOLD) | invalid)
                states[hold] = State.HOLDING
                commands = np.where((is_guided & ~hold)[:, None], guided, 0.0)
            elif all_guided:
                commands = guided.copy()   # what np.where gives when every drone is sent its command
            else:
                commands = np.where(is_guided[:, None], guided, 0.0)
            t4 = time.perf_counter()
            self.sink.send(t, commands, states)
            t5 = time.perf_counter()

            late = 0.0
            if self.clock is not None:
                late = self.clock.now() - (start + (tick + 1) * dt)
                if late > 0:
                    timing.overruns += 1
                    events.append(Event(t, tick, "overrun", (), f"tick ended {late * 1e3:.1f} ms after its deadline"))
            if self.recorder is not None:
                self.recorder.write_tick(TickRecord(tick, t, positions, view.velocities, view.ages, commands, goals,
                                                    self.missions.goal_index.copy(), states,
                                                    loop_s=t5 - t0, guidance_s=t3 - t2, late_s=max(late, 0.0)))
                self.recorder.write_events(events)
            t6 = time.perf_counter()
            all_events.extend(events)
            timing.poses += t1 - t0
            timing.missions += t2 - t1
            timing.guidance += t3 - t2
            timing.safety += t4 - t3
            timing.sink += t5 - t4
            timing.log += t6 - t5
            timing.max_tick = max(timing.max_tick, t6 - t0)
            if self.on_tick is not None:
                self.on_tick(t)
            if np.count_nonzero(self.missions.terminal()) == n:
                reason = "done"
                break
        return LoopResult(tick + 1, t, reason, tuple(all_events), timing)
