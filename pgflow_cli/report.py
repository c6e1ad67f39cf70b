"""What a flight log says: the flight report, the re-simulation of its commands, its scenario.

Everything here works from a log folder alone (see :mod:`pgflow_cli.logs`):
the report is recomputed from ``log.csv`` with the building meshes stored
beside it, with the same contact rules the loop applied while flying
(:func:`pgflow_cli.contacts.contacts`), so ``pgflow sim`` and ``pgflow replay``
print the same report for the same run.  Pure numpy: the figures of a flight
are in :mod:`pgflow_cli.plots`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from pgflow_cli.contacts import contacts
from pgflow_cli.loop import GUIDED_STATES, STATE_NAMES, State, airborne
from pgflow_cli.logs import FlightLog, FlightSetup, LogError

if TYPE_CHECKING:
    from pgflow_cli.loop import Event, GuidanceLaw
    from pgflow_cli.scenario.models import Scenario

_GUIDED_CODES = tuple(STATE_NAMES.index(name) for name in sorted(GUIDED_STATES))


@dataclass(frozen=True)
class DroneReport:
    """One drone's flight, from the log (metres, seconds)."""

    name: str
    follow: str | None              # the followed target, or None for a goal mission
    goals_reached: int
    goals_total: int
    finished: bool                  # goals: all reached and landed; follower: see MissionConfig
    finish_time_s: float | None     # landed (goals) or done at the stopped target (follower)
    path_length_m: float
    min_separation_m: float         # centre distance to the nearest other drone (inf if alone)
    nearest: str | None
    min_clearance_m: float          # to the nearest building surface (inf without buildings)
    collisions: int                 # drone, building and ground contacts begun
    breaches: int                   # geofence breaches begun
    target_distance_m: float | None  # follower: distance to its target at the end (before it began to land)
    stalls: int = 0                 # ``stalled`` events: no progress to its goal for guidance.stall_s


@dataclass(frozen=True)
class FlightReport:
    """The report of a whole flight; ``success`` decides ``pgflow sim``'s exit code."""

    drones: tuple[DroneReport, ...]
    ticks: int
    t_end_s: float
    success: bool


def _onsets(flags: np.ndarray) -> np.ndarray:
    """(T, ...) bool -> (T, ...) True where a condition begins (at t = 0 if it holds there)."""
    before = np.concatenate([np.zeros_like(flags[:1]), flags[:-1]], axis=0)
    return flags & ~before


def flight_report(flight: FlightLog, meshes: Sequence, events: "Sequence[Event] | None" = None) -> FlightReport:
    """Recompute the flight report from a log and its building ``meshes`` (anything with a ``mesh`` trimesh).

    ``events`` are the flight's (for the stalls); None reads them from the log folder's events.csv.
    """
    from pgflow_cli.geometry import NearClearance
    from pgflow_cli.logs import read_events

    setup = flight.setup
    n = len(setup.names)
    ticks = len(flight.t)
    if ticks == 0:
        empty = tuple(DroneReport(name, setup.follow[i], 0, len(setup.goals[i]), False, None, 0.0,
                                  np.inf, None, np.inf, 0, 0, None) for i, name in enumerate(setup.names))
        return FlightReport(empty, 0, 0.0, False)
    p = flight.positions
    # contact flags only need clearance exact below the radius; the minimum is searched exactly below
    near = NearClearance([m.mesh for m in meshes], reach_m=float(setup.radii.max())) if meshes else None
    c = contacts(p, setup.radii, setup.bounds, near, flight.states == State.LANDED)
    pair = _onsets(c.pair).sum(axis=(0, 2))
    building = _onsets(c.building).sum(axis=0)
    ground = _onsets(c.ground).sum(axis=0)
    breaches = _onsets(c.outside).sum(axis=0)
    path = np.linalg.norm(np.diff(p, axis=0), axis=-1).sum(axis=0) if ticks > 1 else np.zeros(n)
    closest = c.separation.min(axis=0)                       # (N, N) over time
    events = read_events(flight.folder) if events is None else events
    stalls = [sum(1 for e in events if e.kind == "stalled" and name in e.drones) for name in setup.names]
    drones = []
    for i, name in enumerate(setup.names):
        total = len(setup.goals[i])
        follow = setup.follow[i]
        states = flight.states[:, i]
        distance = None
        if follow is None:
            reached = int(flight.goal_index[:, i].max())
            done = (states == State.LANDED) & (flight.goal_index[:, i] >= total)
            finished = bool(done[-1])
        else:
            reached = 0
            done = states == State.HOVERING
            # at the end of its follow: before it began to land (fly lands every drone when its time is over)
            up = np.flatnonzero(airborne(states))
            last = int(up[-1]) if len(up) else ticks - 1
            distance = float(np.linalg.norm(p[last, i] - flight.goals[last, i]))
            finished = distance <= setup.mission.follow_radius_m
        finish = float(flight.t[np.argmax(done)]) if done.any() else None
        j = int(np.argmin(closest[i])) if n > 1 else None
        drones.append(DroneReport(
            name=name, follow=follow, goals_reached=reached, goals_total=total, finished=finished,
            finish_time_s=finish, path_length_m=float(path[i]),
            min_separation_m=float(closest[i, j]) if j is not None else float("inf"),
            nearest=setup.names[j] if j is not None else None,
            min_clearance_m=near.minimum(p[:, i]) if near is not None else float("inf"),
            collisions=int(pair[i] + building[i] + ground[i]), breaches=int(breaches[i]),
            target_distance_m=distance, stalls=stalls[i]))
    success = all(d.finished and d.collisions == 0 and d.breaches == 0 for d in drones)
    return FlightReport(tuple(drones), ticks, float(flight.t[-1]), success)


# ----------------------------------------------------------------- re-simulation

@dataclass(frozen=True)
class Resimulation:
    """Logged commands against the guidance recomputed from the logged poses (m/s)."""

    commands_compared: int
    max_difference_mps: float        # largest component difference
    at_t_s: float | None             # where the largest difference is (None when all agree exactly)
    drone: str | None


def resimulate(flight: FlightLog, guidance: "GuidanceLaw", down_after_s: float | None = None) -> Resimulation:
    """Feed every logged tick's poses and goals through ``guidance`` (in tick order).

    Only rows where the drone was guided (flying, following, clearing) are
    compared; hovering, landing and held drones were commanded zero on purpose.
    ``down_after_s`` (the flight's ``fly.mocap_land_age_s + fly.lost_landing_s``):
    a landing drone whose logged pose is older than this was presumed down, no
    source for the others (the loop flew them with ``guidance.among``), so they
    are recomputed so too.
    """
    worst, at, who, compared = 0.0, None, None, 0
    guided = np.isin(flight.states, _GUIDED_CODES)
    down = np.zeros(flight.states.shape, dtype=bool)
    if down_after_s is not None:
        down = (flight.states == State.LANDING) & ~(flight.ages <= down_after_s)
    for k in range(len(flight.t)):
        x, g = flight.positions[k], flight.goals[k]
        if np.count_nonzero(down[k]):
            keep = ~down[k]
            commands = np.zeros_like(x)
            if np.count_nonzero(keep):
                commands[keep] = guidance.among(keep).commands(x[keep], g[keep])
        else:
            commands = np.asarray(guidance.commands(x, g), dtype=float)
        if not guided[k].any():
            continue
        difference = np.abs(commands - flight.commands[k]).max(axis=1)
        difference = np.where(guided[k], difference, 0.0)
        compared += int(guided[k].sum())
        i = int(np.argmax(difference))
        if difference[i] > worst:
            worst, at, who = float(difference[i]), float(flight.t[k]), flight.setup.names[i]
    return Resimulation(compared, worst, at, who)


def stored_scenario(folder: Path, setup: FlightSetup | None = None) -> "Scenario":
    """The resolved scenario of a log folder, read with every scenario file's limits (meshes are not rebuilt).

    With ``setup`` (the flight's, from meta.json) its drones must be the same drones, in the same order.
    """
    from pgflow_cli.scenario.load import ScenarioError, Source

    path = Path(folder) / "scenario.yaml"
    try:
        scenario = Source.read(path).validate()
    except ScenarioError as exc:
        raise LogError(f"not a valid scenario: {exc}") from None
    if setup is not None and tuple(drone.name for drone in scenario.drones) != setup.names:
        raise LogError(f"{path}: its drones ({', '.join(d.name for d in scenario.drones)[:200]}) are not the "
                       f"flight's ({', '.join(setup.names)[:200]}) in meta.json")
    return scenario
