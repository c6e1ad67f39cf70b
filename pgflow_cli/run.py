"""The run shared by ``sim`` and ``fly`` (and a sweep): its preamble, its log and the one wiring of the loop.

:func:`prepare` builds what every run of a scenario needs, in one place:
the building meshes, the guidance law, the mission rules, the per-tick
building clearance and the moving targets (a :class:`RunSetup`).
:func:`open_log` starts the run's log folder from it, and
:func:`scenario_loop` wires the scenario's missions and its contact monitor,
each built once here, into :class:`pgflow_cli.loop.Loop` with the pose
source, command sink and extra monitors of the mode (simulated drones; mocap,
Tellos and the flight monitors of :mod:`pgflow_cli.safety`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Mapping, Sequence

import numpy as np

from pgflow_cli.contacts import ContactMonitor
from pgflow_cli.landing import Footprints, SafeLanding
from pgflow_cli.loop import Clock, CommandSink, FlightRecorder, GuidanceLaw, Loop, PoseSource, SafetyMonitor
from pgflow_cli.missions import MissionConfig, Missions, TargetGuard, TargetTrack, targets_from_scenario
from pgflow_cli.safety import geofence_box
from pgflow_cli.stalls import StallWatch
from pgflow_cli.scenario.models import standoff

if TYPE_CHECKING:
    from pgflow_cli.geometry import ClearanceFn, NearClearance
    from pgflow_cli.logs import LogWriter
    from pgflow_cli.scenario.models import Scenario


@dataclass(frozen=True)
class RunSetup:
    """What a run of ``scenario`` flies with (see :func:`prepare`)."""

    scenario: "Scenario"
    meshes: Sequence                       # the building meshes (pgflow_cli.geometry.BuildingMesh)
    guidance: GuidanceLaw
    mission: MissionConfig
    clearance: "NearClearance | None"      # exact below its reach_m, a lower bound beyond; None: no buildings
    targets: Mapping[str, TargetTrack]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.scenario.drones)


def clearance_reach_m(scenario: "Scenario", margin_m: float = 0.0) -> float:
    """How far from the buildings the per-tick clearance must be exact, m.

    Contact checks ask "closer than the radius (plus ``margin_m``, a flight
    monitor's own margin)?", a walking target "closer than its margin?" and
    the target guard "is a followed target inside the grown bodies?":
    exact within the largest of these is all they need.
    """
    reach = max(max(d.radius for d in scenario.drones) + margin_m, scenario.sim.target_margin_m)
    if any(d.follow is not None for d in scenario.drones):
        reach = max(reach, standoff(scenario))
    return reach


def prepare(scenario: "Scenario", meshes: Sequence | None = None, guidance: GuidanceLaw | None = None,
            mission: MissionConfig | None = None, *, margin_m: float = 0.0) -> RunSetup:
    """The set-up of a run of ``scenario``: what ``sim`` and ``fly`` both fly with.

    ``meshes`` are the scenario's building meshes (built if None);
    ``guidance`` replaces PGFlow (tests fly other laws through the same
    loop); ``mission`` replaces the scenario's mission rules; ``margin_m``
    widens the reach where the clearance is exact (:func:`clearance_reach_m`).
    """
    from pgflow_cli.geometry import building_clearance

    if meshes is None:
        from pgflow_cli.geometry import scene_meshes

        meshes = scene_meshes(scenario)
    if guidance is None:
        from pgflow_cli.guidance import Guidance

        guidance = Guidance.from_scenario(scenario)
    mission = mission or MissionConfig.from_scenario(scenario)
    clearance = building_clearance(meshes, reach_m=clearance_reach_m(scenario, margin_m))
    return RunSetup(scenario, meshes, guidance, mission, clearance, targets_from_scenario(scenario, clearance))


def open_log(setup: RunSetup, out_dir: str | Path, *, seed: int | None, source: str, command_line: str,
             extra: dict) -> "LogWriter":
    """Create the run's log folder (scenario, meshes, mission rules in its sidecar files); return the writer."""
    from pgflow_cli.logs import mesh_records, start_log

    return start_log(out_dir, setup.scenario, meshes=mesh_records(setup.meshes), mission=setup.mission, seed=seed,
                     source=source, command_line=command_line, extra=extra)


class ViewedRecorder:
    """The log and a live view as one flight recorder: each tick and event to the log, then to the view.

    The view (:class:`pgflow_cli.export.live.LiveView`) only queues what it is
    given, so the loop never waits for a viewer.
    """

    def __init__(self, log: FlightRecorder, view: FlightRecorder):
        self.log, self.view = log, view

    @property
    def folder(self) -> Path:
        return self.log.folder

    def write_tick(self, record) -> None:
        self.log.write_tick(record)
        self.view.write_tick(record)

    def write_events(self, events) -> None:
        self.log.write_events(events)
        self.view.write_events(events)


def viewed(log: FlightRecorder, view: FlightRecorder | None) -> FlightRecorder:
    """``log``, or ``log`` and ``view`` together (:class:`ViewedRecorder`) when there is a view."""
    return log if view is None else ViewedRecorder(log, view)


def scenario_loop(setup: RunSetup, *, source: PoseSource, sink: CommandSink, monitors: Sequence[SafetyMonitor] = (),
                  clearance: "ClearanceFn | None" = None, lost: Callable[[], np.ndarray] | None = None,
                  stale: Callable[[], np.ndarray] | None = None, land_followers: bool = False,
                  recorder: FlightRecorder | None = None, clock: Clock | None = None,
                  on_tick: Callable[[float], None] | None = None) -> Loop:
    """The loop of ``setup``'s scenario: the one wiring ``sim`` and ``fly`` both run.

    The scenario's :class:`~pgflow_cli.missions.Missions` (``lost``, ``stale``,
    ``land_followers`` as there; its landings move off the buildings'
    footprints first, :class:`~pgflow_cli.landing.SafeLanding`), its
    :class:`~pgflow_cli.contacts.ContactMonitor` (collisions, geofence
    breaches), its :class:`~pgflow_cli.missions.TargetGuard` (followers hold
    while their target is outside fly's geofence or inside a grown body) and
    its :class:`~pgflow_cli.stalls.StallWatch` (``stalled`` events) are built
    here and run first, ``monitors`` (fly's mocap watchdogs, geofence response,
    Ctrl-C ...) after them.  The contact monitor skips the ticks that
    ``setup.clearance``'s cheap lower bound shows are far from every building, and asks ``clearance``
    (default ``setup.clearance``; the same values through a memo that fly's
    monitors share) on the others.
    """
    scenario = setup.scenario
    names = list(setup.names)
    starts = np.array([d.start for d in scenario.drones], dtype=float)
    fence = geofence_box(np.array(scenario.arena.bounds), scenario.fly.geofence_margin_m)
    landing = SafeLanding(names, Footprints.from_meshes(setup.meshes),
                          np.array([d.radius for d in scenario.drones]) + scenario.fly.landing_margin_m, fence,
                          scenario.fly.landing_offset_s)
    missions = Missions(names, starts, [d.goals or () for d in scenario.drones], [d.follow for d in scenario.drones],
                        setup.targets, setup.mission, lost=lost, landing=landing, stale=stale,
                        land_followers=land_followers)
    near = setup.clearance
    contact = ContactMonitor(names, np.array([d.radius for d in scenario.drones]),
                             np.array(scenario.arena.bounds, dtype=float), near if clearance is None else clearance,
                             near.lower_bound if near is not None else None)
    follow = [d.follow for d in scenario.drones]
    guard = TargetGuard(names, follow, fence, near, standoff(scenario))
    stall = StallWatch(names, scenario.guidance.stall_s)
    return Loop(names, source, sink, setup.guidance, missions, scenario.guidance.rate_hz,
                monitors=(contact, guard, stall, *monitors), recorder=recorder, clock=clock, on_tick=on_tick)
