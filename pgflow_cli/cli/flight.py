"""`pgflow sim` and `pgflow replay`: a simulated flight, and any flight read back from its log folder."""

from __future__ import annotations

from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Iterator, Optional

import typer

from pgflow_cli.cli.errors import EXIT_FLIGHT_FAILED, EXIT_OK, exit_on, fail, located, reason
from pgflow_cli.cli.outputs import check_outputs, make_parent
from pgflow_cli.cli.progress import frame_bar, guidance_progress, stage
from pgflow_cli.cli.render import progress_bar, report_tables, resimulation, sim_timing
from pgflow_cli.cli.view import VIEW_HELP, VIEW_PORT, VIEW_PORT_HELP, check_view, grown_meshes, live_view


@contextmanager
def _writing(option: str, path: Path) -> Iterator[None]:
    """Turn a figure or animation that cannot be written into one line naming ``option`` and ``path``, exit 2."""

    def describe(exc: BaseException) -> str:
        text = reason(exc)   # the library's own messages already start with the path
        return text if text.startswith(f"{path}:") else f"{option} {path}: cannot write it: {text}"

    with exit_on((OSError, ValueError), describe=describe):
        yield


def sim(
    scenario: Path = typer.Argument(..., metavar="SCENARIO", help="the scenario YAML file"),
    duration: Optional[float] = typer.Option(None, "--duration", metavar="S", min=0, max=3600,
                                             help="longest flight in simulated seconds (default: the scenario's sim.duration_s)"),
    seed: Optional[int] = typer.Option(None, "--seed", metavar="N", help="noise seed (default: the scenario's sim.seed)"),
    out: Path = typer.Option(Path("logs"), "--out", metavar="DIR", help="the log folder goes under this folder"),
    realtime: bool = typer.Option(False, "--realtime", help="pace the loop to the wall clock, as fly does"),
    plot: Optional[Path] = typer.Option(None, "--plot", metavar="FILE.png",
                                        help="draw the flown paths (top and side view) into this PNG"),
    mcap: Optional[Path] = typer.Option(None, "--mcap", metavar="FILE.mcap",
                                        help="write the flight as an MCAP file for Foxglove or PlotJuggler "
                                             "(the viz extra)"),
    live: bool = typer.Option(False, "--view", help=f"{VIEW_HELP}; paces the loop to the wall clock"),
    view_port: int = typer.Option(VIEW_PORT, "--view-port", metavar="PORT", min=0, max=65535, help=VIEW_PORT_HELP),
) -> None:
    """Simulate the flight through the 40 Hz loop, write a log folder and print the flight report.

    Exits 0 when every drone finished without collision or geofence breach, 1 otherwise, 2 for bad input.
    """
    check_outputs(("--out", "logs", out), ("--plot", "plot", plot), ("--mcap", "mcap", mcap))
    check_view(live)
    import shlex
    import sys
    import time

    from rich.console import Console

    from pgflow_cli.guidance import Guidance
    from pgflow_cli.logs import LogError, read_log, read_meshes
    from pgflow_cli.plots import plot_flight
    from pgflow_cli.report import flight_report, stored_scenario
    from pgflow_cli.scenario import ScenarioError, load_scene
    from pgflow_cli.sim import run_sim

    started = time.perf_counter()
    errors = Console(stderr=True)
    with exit_on(ScenarioError):
        with stage(errors, f"meshing {scenario}"):
            scene = load_scene(scenario)
    with exit_on(ValueError, describe=lambda exc: located(scenario, exc)), guidance_progress(errors, scene) as told:
        guidance = Guidance.from_scenario(scene.scenario, progress=told)
    total = scene.scenario.sim.duration_s if duration is None else duration
    progress = progress_bar("sim", errors)
    plan = scene.scenario
    realtime = realtime or live          # a live view of a flight done in a second shows nothing
    viewing = (live_view(errors, [d.name for d in plan.drones], [d.radius for d in plan.drones],
                         [d.follow for d in plan.drones], [m.mesh for m in scene.meshes], grown_meshes(scene),
                         plan.arena.bounds, view_port, f"pgflow sim {plan.name}") if live else nullcontext())
    with exit_on((OSError, LogError), f"{out}: cannot write the log: "):
        with viewing as view, progress:
            task = progress.add_task(scene.scenario.name, total=total)
            run = run_sim(scene.scenario, scene.meshes, duration_s=duration, seed=seed, out_dir=out,
                          realtime=realtime, command_line=shlex.join(sys.argv), guidance=guidance,
                          on_tick=lambda t: progress.update(task, completed=t), view=view)
        flight = read_log(run.folder)
        report = flight_report(flight, read_meshes(run.folder))
    console = Console()
    for renderable in report_tables(report):
        console.print(renderable)
    console.print(f"log: {run.folder / 'log.csv'}", highlight=False, soft_wrap=True)
    console.print(sim_timing(run.result, scene.scenario.guidance.rate_hz, time.perf_counter() - started, realtime),
                  highlight=False, soft_wrap=True)
    if plot is not None:
        with _writing("--plot", plot):
            plot_flight(flight, read_meshes(run.folder), stored_scenario(run.folder), make_parent(plot))
        console.print(f"plot written to {plot}", highlight=False)
    if mcap is not None:
        _write_mcap(console, run.folder, mcap, grown_meshes(scene))
    raise typer.Exit(EXIT_OK if report.success else EXIT_FLIGHT_FAILED)


def _write_mcap(console, folder: Path, path: Path, grown=None) -> None:
    """Write the flight of log ``folder`` into the MCAP file ``path`` (checked by check_outputs) and say so."""
    from pgflow_cli.export.mcap import write_mcap
    from pgflow_cli.logs import LogError

    with _writing("--mcap", path), exit_on(LogError):
        export = write_mcap(folder, make_parent(path), grown=grown)
    console.print(f"MCAP written to {path} ({export.ticks} ticks, {export.events} events"
                  f"{'' if export.grown else ', no grown bodies'})", highlight=False, soft_wrap=True)


def replay(
    log_csv: Path = typer.Argument(..., metavar="LOG.csv", help="log.csv of a sim or fly log folder (or the folder)"),
    plot: Optional[Path] = typer.Option(None, "--plot", metavar="FILE.png",
                                        help="draw the flown paths (top and side view) into this PNG"),
    animate: Optional[Path] = typer.Option(None, "--animate", metavar="FILE.gif|.mp4",
                                           help="write an animation of the flight (MP4 needs ffmpeg)"),
    resimulate: bool = typer.Option(False, "--resimulate",
                                    help="recompute the guidance from the logged poses and compare with the logged commands"),
    check: bool = typer.Option(False, "--check",
                               help="exit 1 when the flight failed (collision, breach, goal not reached), as sim does"),
    mcap: Optional[Path] = typer.Option(None, "--mcap", metavar="FILE.mcap",
                                        help="write the flight as an MCAP file for Foxglove or PlotJuggler "
                                             "(the viz extra)"),
    live: bool = typer.Option(False, "--view", help=f"{VIEW_HELP}: in real time once a viewer subscribes"),
    view_port: int = typer.Option(VIEW_PORT, "--view-port", metavar="PORT", min=0, max=65535, help=VIEW_PORT_HELP),
) -> None:
    """Report, plot, animate or re-simulate a flight from its log folder alone.

    Damaged rows are skipped with a warning. Exits 0 when the log could be read, 2 when it cannot;
    with --check, 1 when the flight failed.
    """
    check_outputs(("--plot", "plot", plot), ("--animate", "animation", animate), ("--mcap", "mcap", mcap))
    check_view(live)
    from rich.console import Console

    from pgflow_cli.logs import LogError, read_log, read_meshes
    from pgflow_cli.plots import animate_flight, plot_flight
    from pgflow_cli.report import flight_report, stored_scenario
    from pgflow_cli.report import resimulate as resimulate_flight

    with exit_on(LogError), exit_on(OSError, f"{log_csv}: cannot read it: "):
        flight = read_log(log_csv)
        meshes = read_meshes(flight.folder)
    for warning in flight.warnings:
        typer.echo(f"warning: {warning}", err=True)
    console = Console()
    report = flight_report(flight, meshes)
    for renderable in report_tables(report):
        console.print(renderable)
    scenario = None
    if plot is not None or animate is not None or resimulate:
        try:
            scenario = stored_scenario(flight.folder, flight.setup)
        except LogError as exc:
            if resimulate:   # a refusal, so its reason is the one line
                fail(f"cannot re-simulate: {exc}")
            typer.echo(f"warning: {exc}", err=True)
    if plot is not None:
        with _writing("--plot", plot):
            plot_flight(flight, meshes, scenario, make_parent(plot))
        console.print(f"written to {plot}", highlight=False)
    if animate is not None:
        frames = frame_bar(Console(stderr=True))
        with _writing("--animate", animate), frames:
            task = frames.add_task(animate.name, total=None)
            animate_flight(flight, meshes, scenario, make_parent(animate),
                           on_frame=lambda done, total: frames.update(task, completed=done, total=total))
        console.print(f"written to {animate}", highlight=False)
    if resimulate:
        from pgflow_cli.guidance import Guidance

        # a stored scenario this version cannot mesh or guide
        with exit_on(ValueError, f"{flight.folder / 'scenario.yaml'}: cannot rebuild the guidance: "):
            guidance = Guidance.from_scenario(scenario)
        presumed_down_s = scenario.fly.mocap_land_age_s + scenario.fly.lost_landing_s
        console.print(resimulation(resimulate_flight(flight, guidance, presumed_down_s)), highlight=False,
                      soft_wrap=True)
    if mcap is not None:
        _write_mcap(console, flight.folder, mcap)
    if live:
        _replay_live(console, flight, meshes, view_port)
    if check and not report.success:
        raise typer.Exit(EXIT_FLIGHT_FAILED)


def _replay_live(console, flight, meshes, port: int) -> None:
    """Serve the logged flight live: wait for a viewer, then stream it in real time (Ctrl-C stops)."""
    from pgflow_cli.export.live import play, wait_for_client
    from pgflow_cli.export.mcap import grown_bodies
    from pgflow_cli.logs import LogError, read_events

    setup = flight.setup
    try:
        grown = grown_bodies(flight.folder)
    except LogError as exc:
        typer.echo(f"warning: {exc}; the live view has no grown bodies", err=True)
        grown = ()
    with live_view(console, setup.names, setup.radii, setup.follow, meshes, grown, setup.bounds, port,
                   f"pgflow replay {flight.folder.name}") as view:
        console.print("waiting for a viewer to subscribe (Ctrl-C to stop) ...", highlight=False)
        try:
            wait_for_client(view)
            play(view, flight, read_events(flight.folder))
        except KeyboardInterrupt:
            console.print("live view stopped", highlight=False)
            return
    console.print(f"live view: {len(flight.t)} ticks streamed", highlight=False)
