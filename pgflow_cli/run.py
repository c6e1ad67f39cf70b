"""The run shared by ``sim`` and ``fly``: a scenario's drones, missions and contact checks wired into the loop."""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

import numpy as np

from pgflow_cli.contacts import ContactMonitor
from pgflow_cli.loop import Clock, CommandSink, FlightRecorder, GuidanceLaw, Loop, PoseSource, SafetyMonitor
from pgflow_cli.missions import MissionConfig, Missions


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
    (:func:`pgflow_cli.missions.targets_from_scenario`); ``clearance`` is the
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
