"""Simulated drones for ``pgflow sim``, and the simulated run itself.

:class:`SimulatedDrones` behaves like a fleet of Tellos flown by velocity
commands: a first-order velocity lag, a speed limit on the command, an
acceleration limit, a land manoeuvre that descends to the ground, and
optionally seeded Gaussian noise and latency on the poses it reports (the
motion-capture view).  It is at once the :class:`~pgflow_cli.loop.PoseSource`
and the :class:`~pgflow_cli.loop.CommandSink` of the shared loop, which
:func:`run_sim` runs as fast as the CPU allows (or paced to the wall clock).
All positions are ENU metres, velocities m/s, times s.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from pgflow_cli.dynamics import TelloDynamics
from pgflow_cli.loop import LOOP_TIME_SLACK, FlightRecorder, GuidanceLaw, LoopResult, Poses, State, WallClock
from pgflow_cli.missions import MissionConfig
from pgflow_cli.run import open_log, prepare, scenario_loop, viewed
from pgflow_cli.scenario.models import Scenario, SimConfig

log = logging.getLogger(__name__)

# State codes as plain ints: an IntEnum member lookup costs more than the array compare it feeds
_LANDING, _LANDED = int(State.LANDING), int(State.LANDED)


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
        seen_by = t - self.config.mocap_latency_s + LOOP_TIME_SLACK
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


# ------------------------------------------------------------------------ a run

@dataclass(frozen=True)
class SimRun:
    """A finished simulated run: where its log is and how the loop ended."""

    folder: Path
    result: LoopResult


def run_sim(scenario: Scenario, meshes: Sequence | None = None, *, duration_s: float | None = None,
            seed: int | None = None, out_dir: str | Path = "logs", realtime: bool = False,
            command_line: str = "", on_tick: Callable[[float], None] | None = None,
            guidance: GuidanceLaw | None = None, mission: MissionConfig | None = None,
            view: FlightRecorder | None = None) -> SimRun:
    """Simulate ``scenario`` through the shared loop and write its log folder under ``out_dir``.

    ``meshes`` are the scenario's building meshes (built if None); ``duration_s``
    and ``seed`` override ``scenario.sim``; ``realtime`` paces the loop to the
    wall clock; ``guidance`` replaces PGFlow (tests fly other laws through
    the same loop); ``on_tick`` gets the loop time after every tick; ``view``
    (a live view) gets every tick and event after the log.
    """
    setup = prepare(scenario, meshes, guidance, mission)
    duration_s = scenario.sim.duration_s if duration_s is None else float(duration_s)
    seed = scenario.sim.seed if seed is None else int(seed)
    drones = SimulatedDrones.from_scenario(scenario, seed)
    with open_log(setup, out_dir, seed=seed, source="sim", command_line=command_line,
                  extra={"duration_s": duration_s, "realtime": realtime}) as recorder:
        loop = scenario_loop(setup, source=drones, sink=drones, recorder=viewed(recorder, view),
                             clock=WallClock() if realtime else None, on_tick=on_tick)
        result = loop.run(duration_s)
    log.info("sim %s: %d ticks, %s, log in %s", scenario.name, result.ticks, result.reason, recorder.folder)
    return SimRun(recorder.folder, result)
