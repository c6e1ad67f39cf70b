"""The fixed-rate guidance loop shared by ``pgflow sim`` and ``pgflow fly``.

Each tick k (loop time ``t = k / rate_hz``):

1. read the poses of all drones from a :class:`PoseSource`;
2. advance the missions (:class:`Missions`: goals in order, then hover and
   land; or follow a moving target);
3. compute the guidance commands of all drones in ONE call;
4. run the safety monitors (:class:`SafetyMonitor`): they record events and
   may ask a drone to hold (zero velocity this tick) or to land;
5. send the commands and states to a :class:`CommandSink`;
6. append the tick and its events to the flight recorder (the log).

``sim`` plugs in simulated drones as both pose source and command sink and
runs as fast as the CPU allows; ``fly`` plugs in the mocap client and the
Tello link and paces the loop to a :class:`Clock` on absolute deadlines
(``start + k * dt``, so sleeps never accumulate drift); ticks that end after
their deadline are recorded as ``overrun`` events.

All positions are ENU metres, velocities m/s, times s.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Callable, Mapping, NamedTuple, Protocol, Sequence

import numpy as np

log = logging.getLogger(__name__)

# a duration of exactly k ticks must not lose its last tick to rounding (0.3 * 40 = 11.999...)
_TICK_SLACK = 1e-9
# relative widening of a threshold that a quick pre-test compares against, far above float64 rounding
_ROUNDING = 1e-9


class State(IntEnum):
    """What a drone is doing; the log's ``state`` column is the lower-case name."""

    FLYING = 0      # guided to its current goal
    FOLLOWING = 1   # guided to a moving target
    HOVERING = 2    # zero velocity: after the last goal (then lands) or a follower at a stopped target
    LANDING = 3     # the land manoeuvre (the sink lands the drone)
    LANDED = 4      # on the ground, motors off
    HOLDING = 5     # zero velocity this tick on a safety monitor's request; the mission resumes after


STATE_NAMES: tuple[str, ...] = tuple(s.name.lower() for s in State)
GUIDED_STATES: frozenset[str] = frozenset({"flying", "following"})

# State codes as plain ints for the per-tick array compares (an IntEnum member lookup costs more than they do)
_FLYING, _FOLLOWING, _HOVERING, _LANDING, _LANDED = (int(s) for s in (State.FLYING, State.FOLLOWING, State.HOVERING,
                                                                   State.LANDING, State.LANDED))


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

    A law may also offer ``threads()``, a context the loop enters once around all its ticks.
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


# --------------------------------------------------------------------- missions

@dataclass(frozen=True)
class MissionConfig:
    """Mission rules, in metres and seconds.

    A goal is reached within ``arrival_radius_m``.  After its last goal a
    drone hovers ``hover_s`` and then lands; it counts as landed at or below
    ``landed_height_m``.  A follower is done when its target has stopped and
    it is within ``follow_radius_m`` of it; otherwise it follows until the run
    ends, and succeeds if it is within ``follow_radius_m`` at the end.
    """

    arrival_radius_m: float = 0.15
    hover_s: float = 1.0
    landed_height_m: float = 0.1
    # several followers of one target repel each other: they settle around it, not on it
    follow_radius_m: float = 1.0

    @classmethod
    def from_scenario(cls, scenario) -> "MissionConfig":
        return cls(arrival_radius_m=scenario.guidance.arrival_radius)


class Missions:
    """Mission state of N drones, advanced once per tick (vectorised over drones).

    Parameters
    ----------
    names : sequence of N str
    starts : (N, 3) float
    goals : sequence of N sequences of (3,) points (empty for a follower)
    follow : sequence of N target names or None
    targets : mapping name -> TargetTrack (``position(t)``, ``finished(t)``)
    config : MissionConfig

    ``states`` (N,) State codes and ``goal_index`` (N,) are read by the
    loop; they change only through :meth:`update` and :meth:`land`.
    """

    def __init__(self, names: Sequence[str], starts: np.ndarray, goals: Sequence[Sequence[Sequence[float]]],
                 follow: Sequence[str | None], targets: Mapping[str, object], config: MissionConfig):
        self.names = tuple(names)
        n = len(self.names)
        self.config = config
        self.n_goals = np.array([len(g) for g in goals], dtype=int)
        width = max(1, int(self.n_goals.max(initial=0)))
        starts = np.asarray(starts, dtype=float).reshape(n, 3)
        table = np.repeat(starts[:, None, :], width, axis=1)
        for i, drone_goals in enumerate(goals):
            if len(drone_goals):
                table[i, :len(drone_goals)] = np.asarray(drone_goals, dtype=float)
                table[i, len(drone_goals):] = table[i, len(drone_goals) - 1]
        self._goal_table = table                      # (N, G, 3), padded with the last goal
        self._target_names = tuple(sorted({f for f in follow if f is not None}))
        self._targets = targets
        self._follow_index = np.array([-1 if f is None else self._target_names.index(f) for f in follow], dtype=int)
        self.is_follower = self._follow_index >= 0
        self.goal_index = np.zeros(n, dtype=int)
        self.states = np.where(self.is_follower, State.FOLLOWING, State.FLYING).astype(np.int8)
        self._hover_until = np.full(n, math.inf)
        no_goals = ~self.is_follower & (self.n_goals == 0)
        self.states[no_goals] = State.HOVERING
        self._hover_until[no_goals] = config.hover_s
        self._next_landing_s = float(self._hover_until.min(initial=math.inf))  # no drone lands before this
        self._landings_begun = False   # until a drone is sent to land (update or land), none can touch down
        self._goal_rows = table.reshape(-1, 3)                                  # (N G, 3)
        self._row_start = np.arange(n) * width                                  # (N,) drone i's first row there
        self._last_slot = width - 1
        self._current = self._current_goals()                                   # (N, 3) follows goal_index
        self._arrival_sq = (config.arrival_radius_m * (1.0 + _ROUNDING)) ** 2     # m^2
        self._not_follower = ~self.is_follower
        self._followers = np.flatnonzero(self.is_follower)                     # (F,) drone indices
        self._follower_targets = self._follow_index[self._followers]            # (F,) their target indices

    def _event(self, tick: int, t: float, kind: str, i: int, detail: str) -> Event:
        return Event(t, tick, kind, (self.names[i],), detail)

    def _current_goals(self) -> np.ndarray:
        """(N, 3) each drone's current goal (its last one once all are reached), a new array."""
        return self._goal_rows[self._row_start + np.minimum(self.goal_index, self._last_slot)]

    def _next_goals(self, tick: int, t: float, reached: np.ndarray, events: list[Event]) -> None:
        """Drones ``reached`` (N,) bool have reached their current goal: on to the next, or hover after the last."""
        for i in np.flatnonzero(reached):
            events.append(self._event(tick, t, "goal_reached", i, f"goal {self.goal_index[i] + 1}/{self.n_goals[i]}"))
        self.goal_index[reached] += 1
        finished = reached & (self.goal_index >= self.n_goals)
        self.states[finished] = State.HOVERING
        self._hover_until[finished] = t + self.config.hover_s
        self._next_landing_s = float(self._hover_until.min())
        self._current = self._current_goals()

    def update(self, tick: int, t: float, positions: np.ndarray) -> tuple[np.ndarray, list[Event]]:
        """Advance the missions to ``t`` given ``positions`` (N, 3); return goals (N, 3) and events."""
        cfg = self.config
        events: list[Event] = []
        states = self.states
        # the masks below are counted before they are used: on most ticks nothing changes, and then nothing is done
        offset = positions - self._current
        squared = np.add.reduce(offset * offset, axis=1)
        # no drone inside the arrival sphere (widened for the rounding of the square root): none has arrived
        if np.count_nonzero(squared <= self._arrival_sq):
            # np.linalg.norm's own arithmetic (sqrt of add.reduce of squares)
            reached = (states == _FLYING) & (np.sqrt(squared) <= cfg.arrival_radius_m)
            if np.count_nonzero(reached):
                self._next_goals(tick, t, reached, events)

        if t >= self._next_landing_s:
            land_now = (states == _HOVERING) & self._not_follower & (t >= self._hover_until)
            for i in np.flatnonzero(land_now):
                events.append(self._event(tick, t, "landing", i, "mission complete"))
            states[land_now] = State.LANDING
            self._landings_begun = True

        if self._landings_begun:
            landing = states == _LANDING
            if np.count_nonzero(landing):
                touched = landing & (positions[:, 2] <= cfg.landed_height_m)
                for i in np.flatnonzero(touched):
                    events.append(self._event(tick, t, "landed", i, f"z = {positions[i, 2]:.3f} m"))
                states[touched] = State.LANDED

        goals = self._current.copy()
        if len(self._followers):
            target_pos = np.zeros((len(self._target_names), 3))
            target_done = np.zeros(len(self._target_names), dtype=bool)
            for j, name in enumerate(self._target_names):
                target_pos[j] = self._targets[name].position(t)
                target_done[j] = self._targets[name].finished(t)
            follow = self._follower_targets
            goals[self._followers] = target_pos[follow]
            distance = np.linalg.norm(positions[self._followers] - target_pos[follow], axis=1)
            done = np.zeros(len(self.names), dtype=bool)
            done[self._followers] = ((states[self._followers] == _FOLLOWING)
                                     & target_done[follow] & (distance <= cfg.follow_radius_m))
            for i in np.flatnonzero(done):
                events.append(self._event(tick, t, "follow_done", i, "target stopped, drone within follow radius"))
            states[done] = State.HOVERING
        return goals, events

    def land(self, mask: np.ndarray) -> np.ndarray:
        """Switch the drones in ``mask`` (N,) to LANDING (unless landed); return who switched."""
        switch = np.asarray(mask, dtype=bool) & (self.states != State.LANDING) & (self.states != State.LANDED)
        self.states[switch] = State.LANDING
        self._landings_begun = True
        return switch

    def terminal(self) -> np.ndarray:
        """(N,) True where a drone's mission is over: landed, or a follower done at a stopped target."""
        landed = self.states == _LANDED
        if not len(self._followers):
            return landed
        return landed | (self.is_follower & (self.states == _HOVERING))


# -------------------------------------------------------------------- contacts

@dataclass(frozen=True)
class Contacts:
    """Contact flags for positions (..., N, 3): collisions and geofence breaches."""

    separation: np.ndarray   # (..., N, N) m, centre distance (inf on the diagonal)
    clearance: np.ndarray    # (..., N) m to the nearest building surface (inf without buildings)
    pair: np.ndarray         # (..., N, N) bool, closer than the sum of the radii
    building: np.ndarray     # (..., N) bool, closer than the radius to a building
    ground: np.ndarray       # (..., N) bool, below z = 0
    outside: np.ndarray      # (..., N) bool, outside the arena bounds


def _pairs(positions: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre distances (..., N, N) m (inf on the diagonal) of ``positions`` (..., N, 3), and the pairs closer
    than the sum of their ``radii`` (N,) m."""
    n = positions.shape[-2]
    offset = positions[..., :, None, :] - positions[..., None, :, :]
    # np.linalg.norm's own arithmetic (sqrt of add.reduce of squares) without its overhead
    separation = np.sqrt(np.add.reduce(offset * offset, axis=-1))
    diagonal = np.arange(n)
    separation[..., diagonal, diagonal] = np.inf
    return separation, separation < radii[:, None] + radii[None, :]


def contacts(positions: np.ndarray, radii: np.ndarray, bounds: np.ndarray,
             clearance: Callable[[np.ndarray], np.ndarray] | None,
             landed: np.ndarray | None = None) -> Contacts:
    """Collision and geofence flags of ``positions`` (..., N, 3) for drones of ``radii`` (N,) m.

    ``bounds`` (2, 3) is the arena box; ``clearance`` maps points (m, 3) to
    their distance (m,) to the nearest building (negative inside), or is None
    for a scene without buildings; ``landed`` (..., N) marks drones on the
    ground, which cannot hit it or leave the arena through its floor (their
    measured z may dip below 0 by the mocap noise).  The same function serves
    the loop (one tick) and the report (all ticks at once), so they always agree.
    """
    positions = np.asarray(positions, dtype=float)
    radii = np.asarray(radii, dtype=float)
    separation, pair = _pairs(positions, radii)
    if clearance is None:
        gap = np.full(positions.shape[:-1], np.inf)
        building = np.zeros(positions.shape[:-1], dtype=bool)   # nothing is closer than an infinite gap
    else:
        gap = np.asarray(clearance(positions.reshape(-1, 3)), dtype=float).reshape(positions.shape[:-1])
        building = gap < radii
    bounds = np.asarray(bounds, dtype=float)
    low = positions < bounds[0]
    ground = positions[..., 2] < 0.0
    if landed is not None:
        airborne = ~np.asarray(landed, dtype=bool)
        low[..., 2] &= airborne
        ground &= airborne
    outside = np.logical_or.reduce(low | (positions > bounds[1]), axis=-1)   # np.any, without its overhead
    return Contacts(separation, gap, pair, building, ground, outside)


class ContactMonitor:
    """Records collisions and geofence breaches as events when they begin (no response).

    Event kinds: ``collision_drone`` (two drones closer than the sum of their
    radii), ``collision_building`` (closer than the radius to a building),
    ``collision_ground`` (below z = 0), ``geofence_breach`` (outside the arena).

    Flags come from :func:`contacts`, so the log's events agree with the
    report.  With ``clearance_bound`` (points (m, 3) -> a cheap lower bound
    (m,) of the clearance, m), ticks that surely have no contact skip it:

    * at a tick with no contact, each drone gets a *room*: how far it may
      move before it could come within its radius of a building (the bound,
      or the exact clearance where the bound is too low, less the radius), of
      another drone (half the spare separation, as both may move) or of the
      arena's walls and ceiling, and of z = 0 unless it is landed, less
      :data:`CLEARANCE_BOUND_SLACK_M` for rounding;
    * a later tick with the same states where every drone has moved less
      than its room since has no contact either (a distance changes no
      faster than the points move): nothing is computed.

    ``clearance`` must return the clearance, or a lower bound of it where it
    is at least the radius (as :class:`pgflow_cli.geometry.NearClearance` does).
    Without ``clearance_bound`` and with buildings, every tick runs
    :func:`contacts` in full.
    """

    def __init__(self, names: Sequence[str], radii: np.ndarray, bounds: np.ndarray,
                 clearance: Callable[[np.ndarray], np.ndarray] | None,
                 clearance_bound: Callable[[np.ndarray], np.ndarray] | None = None):
        self.names = tuple(names)
        self.radii = np.asarray(radii, dtype=float)
        self.bounds = np.asarray(bounds, dtype=float)
        self.clearance = clearance
        self.clearance_bound = clearance_bound
        n = len(self.names)
        self._skips = clearance is None or clearance_bound is not None
        self._building_floor = self.radii + CLEARANCE_BOUND_SLACK_M               # (N,) m
        self._pair_floor = self.radii[:, None] + self.radii[None, :] + CLEARANCE_BOUND_SLACK_M   # (N, N) m
        # inside this box nothing is outside the arena or below the ground
        self._inner_low = self.bounds[0].copy()
        self._inner_low[2] = max(self._inner_low[2], 0.0)
        self._inner_high = self.bounds[1].copy()
        # (N,) m^2 the square of how far each drone may move from _room_at with no contact (0: no room, none yet)
        self._room_sq = np.zeros(n)
        self._room_at = np.zeros((n, 3))   # (N, 3) m
        self._room_states = b""            # the states (bytes) the rooms hold for: who is landed
        self._pair = np.zeros((n, n), dtype=bool)
        no_flags = np.zeros(n, dtype=bool)
        no_flags.flags.writeable = False
        self._no_flags = dict.fromkeys(_CONTACT_KINDS, no_flags)   # never changed: a new dict replaces it
        self._flags = self._no_flags
        self._no_action = np.zeros(n, dtype=np.int8)
        self._no_action.flags.writeable = False   # shared by every response
        self._no_contact = SafetyResponse(self._no_action, ())   # immutable: every tick without events returns it

    def _inside(self, positions: np.ndarray) -> bool:
        """True when all ``positions`` (N, 3) are inside the arena at or above z = 0 (NaN is not)."""
        inside = (positions >= self._inner_low) & (positions <= self._inner_high)
        return np.count_nonzero(inside) == inside.size

    def _keep_room(self, positions: np.ndarray, clearance_low: np.ndarray, separation: np.ndarray,
                   states: np.ndarray) -> None:
        """Rooms at ``positions`` (N, 3) from a lower bound of each drone's clearance (N,), the distances (N, N)
        and the ``states`` (N,), at a tick without contact."""
        pair_room = 0.5 * np.minimum.reduce(separation - self._pair_floor, axis=1, initial=np.inf)
        above_floor = positions - self._inner_low
        # a landed drone may sit on the floor, or below it by the mocap noise: contacts() does not flag that
        above_floor[states == _LANDED, 2] = np.inf
        walls = np.minimum.reduce(np.minimum(above_floor, self._inner_high - positions), axis=1)
        room = np.minimum(np.minimum(clearance_low - self._building_floor, pair_room), walls - CLEARANCE_BOUND_SLACK_M)
        # squared, to compare with squared distances: the slack in the room is far above the rounding of squares
        self._room_sq = np.square(np.maximum(room, 0.0))
        self._room_at = positions.copy()
        self._room_states = states.tobytes()

    def check(self, view: TickView) -> SafetyResponse:
        positions = np.asarray(view.positions, dtype=float)
        if self._skips:
            if view.states.tobytes() == self._room_states:
                moved = positions - self._room_at
                if np.count_nonzero(np.add.reduce(moved * moved, axis=1) < self._room_sq) == len(moved):
                    return self._no_contact   # the flags are all False, as at the room's tick
            self._room_sq[:] = 0.0
            separation, pair = _pairs(positions, self.radii)
            low = np.full(len(positions), np.inf) if self.clearance is None else self.clearance_bound(positions)
            clear = np.count_nonzero(low >= self._building_floor) == len(low)
            if clear and not np.count_nonzero(pair) and self._inside(positions):
                self._pair, self._flags = pair, self._no_flags   # what contacts() would give: no flag at all
                self._keep_room(positions, low, separation, view.states)
                return self._no_contact
            c = contacts(positions, self.radii, self.bounds, None if clear else self.clearance,
                         view.states == _LANDED)
            if not clear:
                low = np.fmax(low, c.clearance)   # fmax: where the bound is NaN (a lost pose) the clearance decides
        else:
            c = contacts(positions, self.radii, self.bounds, self.clearance, view.states == _LANDED)
        events: list[Event] = []
        # flags are counted before anything else: on most ticks none is set, and then nothing is new
        any_flag = np.count_nonzero(c.pair) > 0
        if any_flag:
            for i, j in zip(*np.nonzero(np.triu(c.pair & ~self._pair, 1))):
                events.append(Event(view.t, view.tick, "collision_drone", (self.names[i], self.names[j]),
                                    f"{c.separation[i, j]:.3f} m apart"))
        self._pair = c.pair
        flags_now = dict(zip(_CONTACT_KINDS, (c.building, c.ground, c.outside)))
        for kind, flags in flags_now.items():
            if np.count_nonzero(flags):
                any_flag = True
                for i in np.flatnonzero(flags & ~self._flags[kind]):
                    events.append(Event(view.t, view.tick, kind, (self.names[i],), _contact_detail(kind, i, c, view)))
        self._flags = flags_now
        if self._skips and not any_flag:
            self._keep_room(positions, low, c.separation, view.states)
        return SafetyResponse(self._no_action, tuple(events)) if events else self._no_contact


# the per-drone contact event kinds, in the order their events are recorded within a tick
_CONTACT_KINDS = ("collision_building", "collision_ground", "geofence_breach")
#: m: a clearance bound within this of a drone's radius does not rule out a contact (it absorbs rounding)
CLEARANCE_BOUND_SLACK_M = 1e-9


def _contact_detail(kind: str, i: int, c: Contacts, view: TickView) -> str:
    """The detail text of drone ``i``'s contact event of ``kind``."""
    if kind == "collision_building":
        return f"clearance {c.clearance[i]:.3f} m"
    if kind == "collision_ground":
        return f"z = {view.positions[i, 2]:.3f} m"
    return "at ({:.2f}, {:.2f}, {:.2f}) m".format(*view.positions[i])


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
    missions : Missions
    rate_hz : loop rate
    monitors : safety monitors, run every tick in order
    recorder : the log, or None
    clock : pace the loop to this clock (None: as fast as possible, loop time only)
    on_tick : called with the loop time after every tick (progress display)
    """

    def __init__(self, names: Sequence[str], source: PoseSource, sink: CommandSink, guidance: GuidanceLaw,
                 missions: Missions, rate_hz: float, monitors: Sequence[SafetyMonitor] = (),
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

    def run(self, duration_s: float) -> LoopResult:
        """Run ticks 0, 1, ... until every mission is over or loop time passes ``duration_s``."""
        # a law with a threads() context (pgflow_cli.guidance.Guidance) caps its BLAS threads once for the
        # whole run instead of once per tick
        threads = getattr(self.guidance, "threads", None)
        with threads() if threads is not None else contextlib.nullcontext():
            return self._run(duration_s)

    def _run(self, duration_s: float) -> LoopResult:
        dt = 1.0 / self.rate_hz
        last_tick = math.floor(duration_s * self.rate_hz + _TICK_SLACK)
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
                self.missions.land(actions == Action.LAND)
            states = self.missions.states.copy()
            # states rarely change from one tick to the next: who is guided is worked out again only when they do
            if (key := states.tobytes()) != guided_key:
                guided_key = key
                is_guided = (states == _FLYING) | (states == _FOLLOWING)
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


def scenario_loop(scenario, *, source: PoseSource, sink: CommandSink, guidance: GuidanceLaw,
                  targets: Mapping[str, object], clearance: Callable[[np.ndarray], np.ndarray] | None,
                  monitors: Sequence[SafetyMonitor] = (), recorder: FlightRecorder | None = None,
                  clock: Clock | None = None, mission: MissionConfig | None = None,
                  on_tick: Callable[[float], None] | None = None,
                  clearance_bound: Callable[[np.ndarray], np.ndarray] | None = None) -> Loop:
    """The loop for a scenario's drones and missions: what ``sim`` and ``fly`` both run.

    The :class:`ContactMonitor` (collisions, geofence) always runs first;
    ``monitors`` (fly's mocap watchdog, geofence response, Ctrl-C ...) run
    after it.  ``targets`` maps target names to tracks
    (:func:`pgflow_cli.sim.targets_from_scenario`); ``clearance`` is the
    building clearance function, or None without buildings, and
    ``clearance_bound`` an optional cheap lower bound of it that lets the
    contact check skip it on ticks far from every building.
    """
    names = [d.name for d in scenario.drones]
    starts = np.array([d.start for d in scenario.drones], dtype=float)
    missions = Missions(names, starts, [d.goals or () for d in scenario.drones], [d.follow for d in scenario.drones],
                        targets, mission or MissionConfig.from_scenario(scenario))
    contact = ContactMonitor(names, np.array([d.radius for d in scenario.drones]),
                             np.array(scenario.arena.bounds, dtype=float), clearance, clearance_bound)
    return Loop(names, source, sink, guidance, missions, scenario.guidance.rate_hz, monitors=(contact, *monitors),
                recorder=recorder, clock=clock, on_tick=on_tick)
