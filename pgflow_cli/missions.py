"""Missions of the shared loop: goals in order, then hover and land; or follow a moving target.

:class:`Missions` holds the mission state of N drones and advances it once
per tick (vectorised over drones) under the rules of a :class:`MissionConfig`.
Moving targets are pure functions of time (:class:`WaypointPath`) or seeded
walks stepped at the loop period (:class:`RandomWalk`), so the same scenario
always gives the same target motion in ``sim`` and in ``fly`` (where a
carried target is read from the mocap instead, :class:`pgflow_cli.mocap.MocapTarget`).
:class:`TargetGuard` holds the followers of a target that is outside the
geofence or inside a building's grown body, in ``sim`` and ``fly`` alike.
All positions are ENU metres, velocities m/s, times s.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Mapping, Protocol, Sequence

import numpy as np

from pgflow_cli.geometry.clearance import inside_box
from pgflow_cli.loop import Action, Event, SafetyResponse, State, TickView, airborne
from pgflow_cli.scenario.models import RandomWalkMotion, Scenario, WaypointMotion, motion

if TYPE_CHECKING:
    from pgflow_cli.geometry import ClearanceFn, NearClearance
    from pgflow_cli.landing import SafeLanding

log = logging.getLogger(__name__)

# relative widening of a threshold that a quick pre-test compares against, far above float64 rounding
_ROUNDING = 1e-9
# State codes as plain ints for the per-tick array compares (an IntEnum member lookup costs more than they do)
_FLYING, _FOLLOWING, _HOVERING, _LANDING, _LANDED, _CLEARING = (
    int(s) for s in (State.FLYING, State.FOLLOWING, State.HOVERING, State.LANDING, State.LANDED, State.CLEARING))
# a random-walk step into a building is retried with this many fresh headings before standing still
_MAX_HEADING_TRIES = 16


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
    lost : callable () -> (N,) bool, or None
        The drones whose poses have been lost for so long that a landing one
        is down by its own land manoeuvre (fly: for ``fly.mocap_land_age_s +
        fly.lost_landing_s``): a landing drone that is lost ends its mission,
        though the log never shows it landed (the flight report counts it as
        not finished).  None (sim): a mission ends only as the log shows.
    landing : SafeLanding or None
        Where drones may land (:mod:`pgflow_cli.landing`): a drone sent to land
        (mission complete, or :meth:`land`) above a building's footprint with a
        fresh pose is CLEARING, guided to the nearest clear spot at its height,
        and LANDING once clear (or ``landing.timeout_s`` later, where it is).
        None: every landing comes straight down.
    stale : callable () -> (N,) bool, or None
        The drones whose pose is too old to guide them (fly: older than
        ``fly.mocap_hold_age_s``): they land straight down, from wherever they
        are, even above a building (nothing can steer them off it blind).
        None (sim): every pose is fresh.
    land_followers : bool
        A follower done at a stopped target hovers ``hover_s`` and then lands
        as a goal mission does, off any roof first (fly: every drone must come
        down through the loop); False (sim): its mission ends hovering there.

    ``states`` (N,) State codes and ``goal_index`` (N,) are read by the
    loop; they change only through :meth:`update` and :meth:`land`.
    """

    def __init__(self, names: Sequence[str], starts: np.ndarray, goals: Sequence[Sequence[Sequence[float]]],
                 follow: Sequence[str | None], targets: Mapping[str, TargetTrack], config: MissionConfig,
                 lost: Callable[[], np.ndarray] | None = None, landing: "SafeLanding | None" = None,
                 stale: Callable[[], np.ndarray] | None = None, land_followers: bool = False):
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
        self._land_followers = bool(land_followers)
        self._lands_after_hover = self._not_follower | (self.is_follower & self._land_followers)   # (N,)
        self._followers = np.flatnonzero(self.is_follower)                     # (F,) drone indices
        self._follower_targets = self._follow_index[self._followers]            # (F,) their target indices
        self._lost = lost
        self._landing, self._stale = landing, stale
        self._positions = starts.copy()                 # (N, 3) as of the last update: where land() finds them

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
            land_now = (states == _HOVERING) & self._lands_after_hover & (t >= self._hover_until)
            for i in np.flatnonzero(land_now):
                events.append(self._event(tick, t, "landing", i, "mission complete"))
            events += self._send_down(tick, t, land_now, positions)

        if self._landings_begun and np.count_nonzero(states == _CLEARING):
            chosen = np.flatnonzero(states == _CLEARING)
            done, said = self._landing.advance(tick, t, chosen, positions, self._stale_now())
            states[chosen[done]] = State.LANDING
            events += said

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
            if self._land_followers and np.count_nonzero(done):
                self._hover_until[done] = t + cfg.hover_s
                self._next_landing_s = float(self._hover_until.min())
        clearing = states == _CLEARING
        if np.count_nonzero(clearing):
            goals[clearing] = self._landing.spots[clearing]
        self._positions = positions
        return goals, events

    def land(self, mask: np.ndarray, tick: int, t: float) -> list[Event]:
        """Send the drones in ``mask`` (N,) to land (CLEARING or LANDING, unless already); return the events."""
        states = self.states
        switch = np.asarray(mask, dtype=bool) & (states != _LANDING) & (states != _LANDED) & (states != _CLEARING)
        return self._send_down(tick, t, switch, self._positions)

    def down(self) -> np.ndarray:
        """(N,) True where a landing drone's pose has been lost so long that it is presumed down (``lost``)."""
        if self._lost is None or not self._landings_begun:
            return np.zeros(len(self.names), dtype=bool)
        return (self.states == _LANDING) & self._lost()

    def _send_down(self, tick: int, t: float, mask: np.ndarray, positions: np.ndarray) -> list[Event]:
        """Drones ``mask`` (N,) land: CLEARING where above a footprint with a fresh pose, else LANDING."""
        if not np.count_nonzero(mask):
            return []
        self._landings_begun = True
        if self._landing is None:
            self.states[mask] = State.LANDING
            return []
        chosen = np.flatnonzero(mask)
        clearing, events = self._landing.begin(tick, t, chosen, positions, self._stale_now())
        self.states[chosen] = np.where(clearing, State.CLEARING, State.LANDING)
        return events

    def _stale_now(self) -> np.ndarray:
        return self._stale() if self._stale is not None else np.zeros(len(self.names), dtype=bool)

    def terminal(self) -> np.ndarray:
        """(N,) True where a drone's mission is over: landed, lost landing, or (unless ``land_followers``) a
        follower done at a stopped target."""
        over = self.states == _LANDED
        if self._lost is not None:
            over = over | ((self.states == _LANDING) & self._lost())
        if not len(self._followers) or self._land_followers:
            return over
        return over | (self.is_follower & (self.states == _HOVERING))


# ------------------------------------------------------------- the target guard

class TargetGuard:
    """Followers never chase a target out of the geofence or into a building: they hold where they are.

    A safety monitor of the shared loop (sim and fly).  A target is *out of
    reach* where it is outside ``box`` (2, 3) (fly's geofence), not finite, or
    closer than ``standoff_m`` to a building (inside the grown body guidance
    steers around; ``clearance`` exact below ``standoff_m``, None: no buildings).
    While its target is out of reach an airborne follower holds (zero velocity,
    at the last point it reached while the target was clear) and resumes
    once the target is back.  Events, given to the target's airborne followers
    and naming the target: ``target_blocked`` (they hold) and ``target_clear``.
    The target's position is the followers' goal at this tick (``view.goals``:
    the position the missions follow).

    names : N drones;  follow : N target names or None;  standoff_m : m.
    """

    def __init__(self, names: Sequence[str], follow: Sequence[str | None], box: np.ndarray,
                 clearance: "NearClearance | None", standoff_m: float):
        self.names = tuple(names)
        self.targets = tuple(sorted({f for f in follow if f is not None}))
        self.followers = np.array([[f == target for f in follow] for target in self.targets],
                                  dtype=bool).reshape(len(self.targets), len(self.names))   # (T, N)
        self._first = self.followers.argmax(axis=1)            # (T,) a follower whose goal is the target
        self.box = np.asarray(box, dtype=float).reshape(2, 3)
        self.clearance = clearance
        self.standoff_m = float(standoff_m)
        self._blocked = np.zeros(len(self.targets), dtype=bool)
        self._idle = SafetyResponse(np.zeros(len(self.names), dtype=np.int8))

    def out_of_reach(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(outside (T,) bool, clearance (T,) m) of target positions ``points`` (T, 3).

        The clearance is exact below ``standoff_m`` and inf for a target outside (or far from every building).
        """
        outside = ~inside_box(points, self.box)
        gaps = np.full(len(points), math.inf)
        if self.clearance is not None:
            # the cheap bound first: on most ticks every target is far from every building
            near = ~outside & ~(self.clearance.lower_bound(points) >= self.standoff_m)
            if np.count_nonzero(near):
                gaps[near] = self.clearance(points[near])
        return outside, gaps

    def check(self, view: TickView) -> SafetyResponse:
        if not len(self.targets):
            return self._idle
        points = np.asarray(view.goals, dtype=float)[self._first]
        outside, gaps = self.out_of_reach(points)
        blocked = outside | (gaps < self.standoff_m)
        if not np.count_nonzero(blocked) and not np.count_nonzero(self._blocked):
            return self._idle
        states = np.asarray(view.states)
        crew = self.followers & airborne(states)                                # (T, N)
        events: list[Event] = []
        for j in np.flatnonzero(blocked & ~self._blocked):
            where = "outside the geofence" if outside[j] else (
                f"inside a building's grown body ({gaps[j]:.2f} m from a building, standoff {self.standoff_m:g} m)")
            events.append(Event(view.t, view.tick, "target_blocked", self._crew(crew[j]),
                                "target {} at ({:.2f}, {:.2f}, {:.2f}) m is {}: its followers hold"
                                .format(self.targets[j], *points[j], where)))
        for j in np.flatnonzero(self._blocked & ~blocked):
            events.append(Event(view.t, view.tick, "target_clear", self._crew(crew[j]),
                                "target {} clear again at ({:.2f}, {:.2f}, {:.2f}) m: its followers follow it"
                                .format(self.targets[j], *points[j])))
        self._blocked = blocked
        hold = (blocked[:, None] & crew).any(axis=0)
        return SafetyResponse(np.where(hold, Action.HOLD, Action.NONE).astype(np.int8), tuple(events))

    def _crew(self, mask: np.ndarray) -> tuple[str, ...]:
        return tuple(self.names[i] for i in np.flatnonzero(mask))


# ---------------------------------------------------------------------- targets

class TargetTrack(Protocol):
    """A moving target: its position at loop time ``t`` and whether its motion has ended."""

    def position(self, t: float) -> np.ndarray: ...

    def finished(self, t: float) -> bool: ...


class WaypointPath:
    """A target moving at constant speed along straight legs between points.

    Parameters
    ----------
    points : (m, 3) float
        Path corners, m; the target is at ``points[0]`` at t = 0.
    speed_mps : float
        Speed along the path.
    loop : bool
        After the last point go back to the first and start again; otherwise stop there.
    """

    def __init__(self, points: np.ndarray, speed_mps: float, loop: bool):
        self.points = np.asarray(points, dtype=float).reshape(-1, 3)
        self.speed_mps = float(speed_mps)
        self.loop = bool(loop)
        corners = np.vstack([self.points, self.points[:1]]) if loop else self.points
        legs = np.linalg.norm(np.diff(corners, axis=0), axis=1)
        self._corners = corners
        self._arc = np.concatenate([[0.0], np.cumsum(legs)])
        self.length_m = float(self._arc[-1])

    def position(self, t: float) -> np.ndarray:
        s = self.speed_mps * max(t, 0.0)
        if self.length_m == 0.0:
            return self.points[0].copy()
        s = math.fmod(s, self.length_m) if self.loop else min(s, self.length_m)
        leg = int(np.clip(np.searchsorted(self._arc, s, side="right") - 1, 0, len(self._arc) - 2))
        span = self._arc[leg + 1] - self._arc[leg]
        f = (s - self._arc[leg]) / span if span > 0 else 0.0
        return self._corners[leg] + f * (self._corners[leg + 1] - self._corners[leg])

    def finished(self, t: float) -> bool:
        return not self.loop and self.speed_mps * t >= self.length_m


class RandomWalk:
    """A seeded random walk at constant speed and altitude inside the arena.

    Every ``hold_s`` the target picks a new horizontal heading; it reflects off
    the arena walls shrunk by ``margin_m`` and refuses steps that bring it
    within ``margin_m`` of a building (it retries other headings, and stands
    still for a step when none is free).  The walk is stepped at ``dt_s`` from
    t = 0, so it is a deterministic function of (seed, dt, scene).

    Parameters
    ----------
    start : (3,) float
        Initial position, m (the altitude stays ``start[2]``).
    speed_mps, hold_s, seed : float, float, int
    bounds : (2, 3) float
        Arena [[xmin, ymin, zmin], [xmax, ymax, zmax]], m.
    clearance : callable or None
        Distance (m,) of points (m, 3) to the nearest building, negative inside.
    margin_m, dt_s : float
    """

    def __init__(self, start: np.ndarray, speed_mps: float, hold_s: float, seed: int,
                 bounds: np.ndarray, clearance: ClearanceFn | None, margin_m: float, dt_s: float):
        self._position = np.asarray(start, dtype=float).reshape(3).copy()
        self.step_m = float(speed_mps) * float(dt_s)
        self.hold_s = float(hold_s)
        self.dt_s = float(dt_s)
        self.margin_m = float(margin_m)
        self._clearance = clearance
        bounds = np.asarray(bounds, dtype=float).reshape(2, 3)
        low, high = bounds[0, :2] + margin_m, bounds[1, :2] - margin_m
        middle = 0.5 * (bounds[0, :2] + bounds[1, :2])
        self._low = np.where(low <= high, low, middle)
        self._high = np.where(low <= high, high, middle)
        self._rng = np.random.default_rng(seed)
        self._heading = self._new_heading()
        self._steps = 0
        self._next_turn_step = self._turn_steps()
        self._position_clearance = self._clear(self._position)

    def _turn_steps(self) -> int:
        return max(1, round(self.hold_s / self.dt_s))

    def _new_heading(self) -> np.ndarray:
        angle = self._rng.uniform(0.0, 2.0 * math.pi)
        return np.array([math.cos(angle), math.sin(angle), 0.0])

    def _clear(self, point: np.ndarray) -> float:
        if self._clearance is None:
            return math.inf
        return float(self._clearance(point.reshape(1, 3))[0])

    def _reflect(self, heading: np.ndarray) -> np.ndarray:
        candidate = self._position[:2] + self.step_m * heading[:2]
        outward = ((candidate > self._high) & (heading[:2] > 0)) | ((candidate < self._low) & (heading[:2] < 0))
        heading = heading.copy()
        heading[:2] = np.where(outward, -heading[:2], heading[:2])
        return heading

    def _step(self) -> None:
        self._steps += 1
        if self._steps >= self._next_turn_step:
            self._heading = self._new_heading()
            self._next_turn_step += self._turn_steps()
        for _ in range(_MAX_HEADING_TRIES):
            self._heading = self._reflect(self._heading)
            candidate = self._position + self.step_m * self._heading
            candidate_clearance = self._clear(candidate)
            # a step is free if it keeps the margin, or at least moves away from the building
            if candidate_clearance >= self.margin_m or candidate_clearance > self._position_clearance:
                self._position = candidate
                self._position_clearance = candidate_clearance
                return
            self._heading = self._new_heading()
        log.debug("random walk boxed in at %s; standing still for a step", self._position)

    def position(self, t: float) -> np.ndarray:
        """Position at ``t`` (s); ``t`` must not decrease between calls."""
        target_steps = round(t / self.dt_s)
        while self._steps < target_steps:
            self._step()
        return self._position.copy()

    def finished(self, t: float) -> bool:
        return False


def targets_from_scenario(scenario: Scenario, clearance: ClearanceFn | None = None,
                          dt_s: float | None = None) -> Mapping[str, TargetTrack]:
    """The scenario's targets by name, stepped at the loop period (or ``dt_s``)."""
    dt_s = 1.0 / scenario.guidance.rate_hz if dt_s is None else dt_s
    bounds = np.array(scenario.arena.bounds, dtype=float)
    tracks: dict[str, TargetTrack] = {}
    for target in scenario.targets:
        moves = motion(target)          # a rigid body's stand-in where no mocap tracks it
        if isinstance(moves, WaypointMotion):
            tracks[target.name] = WaypointPath(np.array(moves.points), moves.speed, moves.loop)
        elif isinstance(moves, RandomWalkMotion):
            tracks[target.name] = RandomWalk(np.array(moves.start), moves.speed, moves.hold_s,
                                             moves.seed, bounds, clearance,
                                             scenario.sim.target_margin_m, dt_s)
    return tracks
