"""One MCAP file per flight, from its log folder alone (``pgflow replay LOG --mcap``, ``pgflow sim --mcap``).

The file holds the channels of :mod:`pgflow_cli.export.publish`, written
through Foxglove's SDK: the scene once at t = 0, then every logged tick
and every event at its flight time, so Foxglove's and PlotJuggler's
clocks read the CSV's ``t``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import foxglove
from foxglove.mcap import MCAPWriteOptions

from pgflow_cli.export.metrics import events_by_tick, flight_metrics
from pgflow_cli.export.publish import FlightPublisher
from pgflow_cli.logs import LogError, read_events, read_log, read_meshes

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class McapExport:
    """What an export wrote: the file, its ticks and events, and whether the grown bodies are in it."""

    path: Path
    ticks: int
    events: int
    grown: bool


def drone_rgba(names: Sequence[str]) -> dict[str, tuple[float, float, float, float]]:
    """The figures' colour of each drone (:func:`pgflow_cli.plots.drone_colors`) as RGBA in 0..1."""
    from matplotlib.colors import to_rgba

    from pgflow_cli.plots import drone_colors

    return {name: to_rgba(color) for name, color in drone_colors(names).items()}


def grown_bodies(folder: Path) -> tuple:
    """The bodies guidance steered around in a logged flight: its stored scenario's buildings grown by the standoff.

    Raises :class:`~pgflow_cli.logs.LogError` when the stored scenario cannot be read or meshed.
    """
    from pgflow_cli.geometry import GeometryError, scene_meshes
    from pgflow_cli.report import stored_scenario
    from pgflow_cli.scenario.models import standoff

    scenario = stored_scenario(folder)
    if not scenario.buildings:
        return ()
    try:
        return tuple(m.mesh for m in scene_meshes(scenario, standoff(scenario)))
    except (GeometryError, OSError, ValueError) as exc:
        raise LogError(f"{Path(folder) / 'scenario.yaml'}: cannot mesh the grown bodies ({exc})") from None


def write_mcap(log_path: str | Path, path: str | Path, *, grown: Sequence | None = None) -> McapExport:
    """Write the flight of ``log_path`` (a log folder or its log.csv) into the MCAP file ``path`` (replaced).

    ``grown`` are the grown bodies as trimeshes (default: meshed again from the
    log's scenario; when that fails the file has no grown bodies and a
    warning is logged).  Raises :class:`~pgflow_cli.logs.LogError` for a log
    that cannot be read and ``OSError`` for a file that cannot be written.
    """
    from pgflow_cli.geometry import ClearanceField

    flight = read_log(log_path)
    folder = flight.folder
    buildings = read_meshes(folder)
    events = read_events(folder)
    has_grown = True
    if grown is None:
        try:
            grown = grown_bodies(folder)
        except LogError as exc:
            log.warning("%s; the MCAP file has no grown bodies", exc)
            grown, has_grown = (), False
    setup = flight.setup
    metrics = flight_metrics(flight.positions, flight.velocities, flight.commands, flight.goals, flight.ages,
                             ClearanceField([m.mesh for m in buildings]) if buildings else None)
    context = foxglove.Context()
    # one compression thread: the machine's other cores belong to whatever else runs
    writer = foxglove.open_mcap(Path(path), allow_overwrite=True, context=context,
                                writer_options=MCAPWriteOptions(compression_threads=0))
    try:
        publisher = FlightPublisher(context, setup.names, setup.radii, drone_rgba(setup.names), setup.follow)
        publisher.scene(buildings, grown, setup.bounds)
        n = len(setup.names)
        before, after = events_by_tick(events, flight.tick.tolist())
        for k, t in enumerate(flight.t):
            publisher.events(before[k])
            publisher.tick(float(t), flight.positions[k], flight.commands[k], flight.goals[k], flight.states[k],
                           flight.goal_index[k], [metrics.row(k, i) for i in range(n)])
        if len(flight.t):
            publisher.send_paths(float(flight.t[-1]), flight.positions[-1])
        publisher.events(after)
    finally:
        writer.close()
    return McapExport(Path(path), len(flight.t), len(events), has_grown)
