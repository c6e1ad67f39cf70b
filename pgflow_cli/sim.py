"""Simulated drones and moving targets for ``pgflow sim``.

:class:`SimulatedDrones` behaves like a fleet of Tellos flown by velocity
commands: a first-order velocity lag, a speed limit on the command, an
acceleration limit, a land manoeuvre that descends to the ground, and
optionally seeded Gaussian noise and latency on the poses it reports (the
motion-capture view).  It is at once the :class:`~pgflow_cli.loop.PoseSource`
and the :class:`~pgflow_cli.loop.CommandSink` of the shared loop.

Moving targets are pure functions of time (:class:`WaypointPath`) or seeded
walks stepped at the loop period (:class:`RandomWalk`), so the same scenario
always gives the same target motion, in ``sim`` and in ``fly``.
All positions are ENU metres, velocities m/s, times s.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Mapping, Protocol, Sequence

import numpy as np

from pgflow_cli.loop import GuidanceLaw, LoopResult, MissionConfig, Poses, State, WallClock, scenario_loop
from pgflow_cli.scenario import RandomWalkTarget, Scenario, SimConfig, WaypointTarget

if TYPE_CHECKING:
    from pgflow_cli.geometry import ClearanceFn

log = logging.getLogger(__name__)

# a random-walk step into a building is retried with this many fresh headings before standing still
_MAX_HEADING_TRIES = 16
# guards divisions by a zero vector norm
_TINY = 1e-300
# loop times are k / rate_hz: comparisons of such times absorb their rounding
_TIME_SLACK_S = 1e-9
# State codes as plain ints: an IntEnum member lookup costs more than the array compare it feeds
_LANDING, _LANDED = int(State.LANDING), int(State.LANDED)
# a vector (3,) whose largest |component| is at most this times a limit has a norm, as computed, within the limit
# (sqrt(3) from the largest component to the norm; 1e-12 covers the rounding of the norm and of the limit)
_NORM_WITHIN = (1.0 - 1e-12) / math.sqrt(3.0)


@dataclass(frozen=True)
class TelloDynamics:
    """A Tello following ENU velocity commands: first-order lag with speed and acceleration limits.

    The command is clipped to ``max_speed_mps``; the velocity relaxes to it as
    ``v' = (v_cmd - v) / tau_s``, integrated exactly over a step, unless that
    would change the velocity faster than ``max_accel_mps2``: then it changes
    at exactly that acceleration towards the same velocity (constant
    acceleration over the step, position integrated exactly for it too).
    """

    tau_s: float
    max_speed_mps: float
    max_accel_mps2: float

    @classmethod
    def from_sim_config(cls, config: SimConfig) -> "TelloDynamics":
        return cls(config.velocity_lag_s, config.max_speed_mps, config.max_accel_mps2)

    def step(self, position: np.ndarray, velocity: np.ndarray, command: np.ndarray,
             dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """position, velocity, command : (..., 3) ENU m, m/s, m/s; returns the new (position, velocity)."""
        position = np.asarray(position, dtype=float)
        velocity = np.asarray(velocity, dtype=float)
        command = np.asarray(command, dtype=float)
        # Within the speed limit the clip factor is exactly 1.0, and below the acceleration limit np.where picks
        # the lag step everywhere: both are skipped when the largest component shows it (_NORM_WITHIN), and
        # otherwise decided on the norms, with np.linalg.norm's own arithmetic (sqrt of add.reduce of squares).
        if not np.maximum.reduce(np.abs(command), axis=None, initial=0.0) <= self.max_speed_mps * _NORM_WITHIN:
            speed = np.sqrt(np.add.reduce(command * command, axis=-1, keepdims=True))
            command = command * np.minimum(1.0, self.max_speed_mps / np.maximum(speed, _TINY))
        decay = math.exp(-dt_s / self.tau_s)
        dv = (command - velocity) * (1.0 - decay)
        dv_max = self.max_accel_mps2 * dt_s
        lag_step = command * dt_s + (velocity - command) * (self.tau_s * (1.0 - decay))
        if np.maximum.reduce(np.abs(dv), axis=None, initial=0.0) <= dv_max * _NORM_WITHIN:
            return position + lag_step, velocity + dv
        dv_norm = np.sqrt(np.add.reduce(dv * dv, axis=-1, keepdims=True))
        limited = dv_norm > dv_max
        dv_limited = dv * (dv_max / np.maximum(dv_norm, _TINY))
        accel_step = (velocity + 0.5 * dv_limited) * dt_s
        new_position = position + np.where(limited, accel_step, lag_step)
        return new_position, velocity + np.where(limited, dv_limited, dv)


class SimulatedDrones:
    """N simulated Tellos following ENU velocity commands.

    Parameters
    ----------
    starts : (N, 3) float
        Initial positions, m; the drones start at rest, airborne.
    config : SimConfig
        Lag time constant, limits, noise, latency, physics sub-steps.
    dt_s : float
        The loop period, s (sub-steps divide it).
    seed : int
        Seed of the noise generator.

    Physics between two ``poses`` calls uses the commands of the last
    ``send`` (zero-order hold).  Without the acceleration limit the lag is
    integrated exactly: ``v' = (v_cmd - v) / tau``.
    """

    def __init__(self, starts: np.ndarray, config: SimConfig, dt_s: float, seed: int):
        starts = np.asarray(starts, dtype=float).reshape(-1, 3)
        self.config = config
        self.dynamics = TelloDynamics.from_sim_config(config)
        self.dt_s = float(dt_s)
        self.positions = starts.copy()
        self.velocities = np.zeros_like(starts)
        self._commands = np.zeros_like(starts)
        self._states = np.full(len(starts), State.FLYING, dtype=np.int8)
        self._states_key = self._states.tobytes()
        self._landing = np.zeros(len(starts), dtype=bool)   # (N,) flown down by the land manoeuvre
        self._any_landing = False
        self._time = 0.0
        self._rng = np.random.default_rng(seed)
        # (time, positions, velocities) of the true state, oldest first, for the mocap latency; the arrays are
        # never changed in place (each physics step makes new ones), so they are kept without a copy
        self._history: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self._history.append((0.0, self.positions, self.velocities))
        self._age = math.nan                  # the age of the last poses, s, and its (read-only) array
        self._ages = np.full(len(starts), math.nan)

    @classmethod
    def from_scenario(cls, scenario: Scenario, seed: int | None = None) -> "SimulatedDrones":
        """Drones at the scenario's starts with its ``sim`` block; ``seed`` overrides ``sim.seed``."""
        starts = np.array([d.start for d in scenario.drones], dtype=float)
        return cls(starts, scenario.sim, 1.0 / scenario.guidance.rate_hz,
                   scenario.sim.seed if seed is None else seed)

    # ---------------------------------------------------------------- PoseSource

    def poses(self, t: float) -> Poses:
        """Advance the physics to time ``t`` (s) and return what mocap would report."""
        self._advance(t)
        seen_by = t - self.config.mocap_latency_s + _TIME_SLACK_S
        seen_time, seen_pos, seen_vel = self._history[0]
        for when, pos, vel in self._history:
            if when > seen_by:
                break
            seen_time, seen_pos, seen_vel = when, pos, vel
        while len(self._history) > 1 and self._history[1][0] <= seen_by:
            self._history.popleft()
        positions = seen_pos.copy()
        if self.config.noise_std_m > 0:
            positions += self._rng.normal(0.0, self.config.noise_std_m, positions.shape)
        age = t - seen_time
        if age != self._age or math.copysign(1.0, age) != math.copysign(1.0, self._age):
            self._age = age
            self._ages = np.full(len(positions), age)
            self._ages.flags.writeable = False   # handed out again while the age stays the same
        return Poses(positions, seen_vel.copy(), self._ages)

    # --------------------------------------------------------------- CommandSink

    def send(self, t: float, commands: np.ndarray, states: np.ndarray) -> None:
        """Hold ``commands`` (N, 3) m/s until the next ``poses``; ``states`` (N,) are State codes."""
        commands = np.array(commands, dtype=float)   # a copy: the caller may reuse its array
        self._commands = commands if commands.shape == self.positions.shape else commands.reshape(self.positions.shape)
        states = np.asarray(states, dtype=np.int8)
        key = states.tobytes()
        if key != self._states_key:   # states rarely change from one tick to the next
            self._states, self._states_key = states.copy(), key
            # the land manoeuvre is the drone's own: it goes on to the ground even once the loop says landed
            self._landing = (self._states == _LANDING) | (self._states == _LANDED)
            self._any_landing = np.count_nonzero(self._landing) > 0
        if self._any_landing:
            self._commands[self._landing] = (0.0, 0.0, -self.config.land_speed_mps)

    # ------------------------------------------------------------------ physics

    def _advance(self, t: float) -> None:
        elapsed = t - self._time
        if elapsed <= 0:
            return
        steps = max(1, round(elapsed * self.config.substeps / self.dt_s))
        h = elapsed / steps
        for _ in range(steps):
            self._step(h)
        self._time = t
        self._history.append((t, self.positions, self.velocities))

    def _step(self, h: float) -> None:
        positions, velocities = self.dynamics.step(self.positions, self.velocities, self._commands, h)
        if self._any_landing:
            on_ground = self._landing & (positions[:, 2] <= 0.0)
            # landing ends on the ground; anything else below z = 0 is a crash, for the loop to record
            positions[on_ground] = self.positions[on_ground]
            positions[on_ground, 2] = 0.0
            velocities[on_ground] = 0.0
        self.positions, self.velocities = positions, velocities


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
        if isinstance(target, WaypointTarget):
            tracks[target.name] = WaypointPath(np.array(target.points), target.speed, target.loop)
        elif isinstance(target, RandomWalkTarget):
            tracks[target.name] = RandomWalk(np.array(target.start), target.speed, target.hold_s,
                                             target.seed, bounds, clearance,
                                             scenario.sim.target_margin_m, dt_s)
    return tracks


# ------------------------------------------------------------------------ a run

@dataclass(frozen=True)
class SimRun:
    """A finished simulated run: where its log is and how the loop ended."""

    folder: Path
    result: LoopResult


def run_sim(scenario: Scenario, meshes: Sequence | None = None, *, duration_s: float | None = None,
            seed: int | None = None, out_dir: str | Path = "logs", realtime: bool = False,
            command_line: str = "", on_tick: Callable[[float], None] | None = None,
            guidance: GuidanceLaw | None = None, mission: MissionConfig | None = None) -> SimRun:
    """Simulate ``scenario`` through the shared loop and write its log folder under ``out_dir``.

    ``meshes`` are the scenario's building meshes (built if None); ``duration_s``
    and ``seed`` override ``scenario.sim``; ``realtime`` paces the loop to the
    wall clock; ``guidance`` replaces PGFlow (tests fly other laws through
    the same loop); ``on_tick`` gets the loop time after every tick.
    """
    from pgflow_cli.geometry import building_clearance
    from pgflow_cli.logs import mesh_records, start_log

    if meshes is None:
        from pgflow_cli.geometry import scene_meshes

        meshes = scene_meshes(scenario)
    if guidance is None:
        from pgflow_cli.guidance import Guidance

        guidance = Guidance.from_scenario(scenario)
    duration_s = scenario.sim.duration_s if duration_s is None else float(duration_s)
    seed = scenario.sim.seed if seed is None else int(seed)
    mission = mission or MissionConfig.from_scenario(scenario)
    # contact checks and the walking target only ask "closer than this?": exact within that reach is enough
    reach_m = max([d.radius for d in scenario.drones] + [scenario.sim.target_margin_m])
    clearance = building_clearance(meshes, reach_m=reach_m)
    drones = SimulatedDrones.from_scenario(scenario, seed)
    with start_log(out_dir, scenario, meshes=mesh_records(meshes), mission=mission, seed=seed, source="sim",
                   command_line=command_line,
                   extra={"duration_s": duration_s, "realtime": realtime}) as recorder:
        loop = scenario_loop(scenario, source=drones, sink=drones, guidance=guidance,
                             targets=targets_from_scenario(scenario, clearance), clearance=clearance,
                             clearance_bound=clearance.lower_bound if clearance is not None else None,
                             recorder=recorder, clock=WallClock() if realtime else None, mission=mission,
                             on_tick=on_tick)
        result = loop.run(duration_s)
    log.info("sim %s: %d ticks, %s, log in %s", scenario.name, result.ticks, result.reason, recorder.folder)
    return SimRun(recorder.folder, result)


def __getattr__(name: str):
    # replay.py takes NearClearance from here until its import names pgflow_cli.geometry (issue 11's merge)
    if name == "NearClearance":
        from pgflow_cli.geometry import NearClearance

        return NearClearance
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
