"""The `pgflow` command line: a thin typer shell over the library.

Commands parse options, call the library and render with rich.  Heavy modules
(numpy, trimesh, matplotlib) are imported inside the commands so that
``pgflow --help`` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from pgflow_cli import __version__

app = typer.Typer(
    name="pgflow",
    help="3D PGFlow potential-flow guidance for drone swarms: simulate, fly, replay.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

EXIT_OK, EXIT_FLIGHT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def _version(value: bool) -> None:
    if value:
        typer.echo(f"pgflow {__version__}")
        raise typer.Exit(EXIT_OK)


@app.callback()
def _root(
    version: Optional[bool] = typer.Option(
        None, "--version", callback=_version, is_eager=True, help="Show the version and exit."),
) -> None:
    """3D PGFlow potential-flow guidance for drone swarms."""


# ------------------------------------------------------------------ check, schema

def _xyz(point) -> str:
    return "(" + ", ".join(f"{value:g}" for value in point) + ")"


def _scene_tables(scene) -> list:
    """Rich tables of a checked scene: buildings (meshes), drones, targets."""
    from rich.box import SIMPLE_HEAD
    from rich.table import Table

    import numpy as np

    from pgflow_cli.flow import ground_faces
    from pgflow_cli.guidance import standoff
    from pgflow_cli.scenario import WaypointTarget

    scenario = scene.scenario
    style = dict(title_justify="left", box=SIMPLE_HEAD, pad_edge=False, collapse_padding=True)
    buildings = Table(title="buildings", **style)
    for column, justify in (("name", "left"), ("shape", "left"), ("triangles", "right"),
                            ("watertight", "center"), ("volume m³", "right"),
                            ("thinnest m", "right"), ("panel m", "right"), ("merged", "left")):
        buildings.add_column(column, justify=justify, no_wrap=column == "name",
                             min_width=max(len(word) for word in column.split()))
    for mesh in scene.meshes:
        panel = f"{mesh.panel_size:.3g}"
        if mesh.panel_size < scenario.guidance.panel_size:
            panel = f"[yellow]{panel}[/] (< {scenario.guidance.panel_size:g})"
        buildings.add_row(mesh.names[0], " + ".join(mesh.shapes), str(len(mesh.mesh.faces)),
                          "yes" if mesh.mesh.is_watertight else "[red]no[/]", f"{mesh.mesh.volume:.3f}",
                          f"{mesh.min_thickness:.3g}", panel, ", ".join(mesh.names[1:]) or "-")
    # the panels guidance solves: the grown bodies' faces, less their bases on the ground when it is a wall
    guidance_panels = sum(int(np.count_nonzero(~ground_faces(mesh.mesh.triangles))) if scenario.guidance.ground
                          else len(mesh.mesh.faces) for mesh in scene.guidance_meshes)
    flow_panel = scenario.guidance.flow_panel_size or scenario.guidance.panel_size
    buildings.caption = (f"{sum(len(mesh.mesh.faces) for mesh in scene.meshes)} panels in all; guidance solves "
                         f"{guidance_panels} panels of the bodies grown by {standoff(scenario):g} m "
                         f"(panel size {flow_panel:g} m)")

    drones = Table(title="drones", **style)
    for column in ("name", "start", "goals / follow", "radius m", "tello", "rigid body"):
        drones.add_column(column, no_wrap=column in ("name", "start"))
    for drone in scenario.drones:
        mission = (" → ".join(_xyz(goal) for goal in drone.goals) if drone.goals
                   else f"follows {drone.follow}")
        drones.add_row(drone.name, _xyz(drone.start), mission, f"{drone.radius:g}",
                       drone.tello.ip if drone.tello else "-",
                       "-" if drone.rigid_body is None else str(drone.rigid_body))

    targets = Table(title="targets", **style)
    for column in ("name", "kind", "path / start", "speed m/s", "details"):
        targets.add_column(column)
    for target in scenario.targets:
        if isinstance(target, WaypointTarget):
            targets.add_row(target.name, target.kind, " → ".join(_xyz(p) for p in target.points),
                            f"{target.speed:g}", "loops" if target.loop else "once")
        else:
            targets.add_row(target.name, target.kind, _xyz(target.start), f"{target.speed:g}",
                            f"seed {target.seed}, new heading every {target.hold_s:g} s")
    return [table for table, rows in ((buildings, scene.meshes), (drones, scenario.drones),
                                      (targets, scenario.targets)) if rows]


@app.command()
def check(
    scenario: Path = typer.Argument(..., metavar="SCENARIO", help="the scenario YAML file"),
    plot: Optional[Path] = typer.Option(None, "--plot", metavar="FILE.png",
                                        help="also draw a top and a side view of the scene into this PNG"),
) -> None:
    """Validate a scenario and show its buildings (meshes, panels), drones and targets.

    Exits 0 for a valid file, 2 with one line FILE:LINE: KEY: PROBLEM for an invalid one.
    """
    from rich.console import Console

    from pgflow_cli.scenario import ScenarioError, load_scene

    try:
        scene = load_scene(scenario)
    except ScenarioError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(EXIT_BAD_INPUT) from None
    console = Console()
    arena, guidance = scene.scenario.arena, scene.scenario.guidance
    console.print(f"[bold]{scene.scenario.name}[/]  arena {_xyz(arena.bounds[0])} to {_xyz(arena.bounds[1])} m, "
                  f"{guidance.rate_hz:g} Hz, {guidance.speed:g} m/s, panel size {guidance.panel_size:g} m, "
                  f"ground {'on' if guidance.ground else 'off'}")
    for table in _scene_tables(scene):
        console.print(table)
    for warning in scene.warnings:
        console.print(f"[yellow]warning:[/] {warning}", highlight=False, soft_wrap=True)
    if plot is not None:
        from pgflow_cli.plots import save_scene

        try:
            save_scene(plot, scene.meshes, scene.scenario)
        except OSError as exc:
            typer.echo(f"{plot}: cannot write the plot: {exc.strerror or exc}", err=True)
            raise typer.Exit(EXIT_BAD_INPUT) from None
        console.print(f"plot written to {plot}", highlight=False)
    console.print(f"[green]valid[/]: {scenario} ({len(scene.warnings)} warnings)", highlight=False)


@app.command()
def schema() -> None:
    """Print the scenario JSON Schema, for editors: pgflow schema > pgflow.schema.json"""
    import json

    from pgflow_cli.scenario import scenario_json_schema

    typer.echo(json.dumps(scenario_json_schema(), indent=2))


# ------------------------------------------------------------------ sim, replay

def _report_tables(report) -> list:
    """The flight report (shared by sim and replay): a table per drone and a verdict line."""
    from rich import box
    from rich.table import Table

    table = Table(title=f"flight report: {report.ticks} ticks, {report.t_end_s:.2f} s", title_justify="left",
                  box=box.SIMPLE_HEAD, caption_justify="left",
                  caption="goals: reached/total, or the target followed and the distance to it at the end; "
                          "done: landed (goals) or done at a stopped target; sep: least distance to another "
                          "drone; clear: least clearance to a building; coll: collisions (drone, building, "
                          "ground); breach: geofence breaches")
    for column, justify in (("drone", "left"), ("goals", "left"), ("done s", "right"), ("path m", "right"),
                            ("sep m", "right"), ("to", "left"), ("clear m", "right"),
                            ("coll", "right"), ("breach", "right")):
        table.add_column(column, justify=justify)
    for d in report.drones:
        if d.follow is None:
            goals = f"{d.goals_reached}/{d.goals_total}"
        else:
            goals = f"{d.follow} {d.target_distance_m:.2f}"
        table.add_row(d.name, goals if d.finished else f"[red]{goals}[/]",
                      "-" if d.finish_time_s is None else f"{d.finish_time_s:.2f}", f"{d.path_length_m:.2f}",
                      "-" if d.nearest is None else f"{d.min_separation_m:.3f}", d.nearest or "-",
                      "-" if d.min_clearance_m == float("inf") else f"{d.min_clearance_m:.3f}",
                      f"[red]{d.collisions}[/]" if d.collisions else "0",
                      f"[red]{d.breaches}[/]" if d.breaches else "0")
    if report.success:
        verdict = "[green]flight OK[/]: every drone finished, no collision, no geofence breach"
    else:
        unfinished = [d.name for d in report.drones if not d.finished]
        hit = [d.name for d in report.drones if d.collisions or d.breaches]
        reasons = ([f"not finished: {', '.join(unfinished)}"] if unfinished else []) + \
                  ([f"collision or breach: {', '.join(hit)}"] if hit else [])
        verdict = "[red]flight FAILED[/]: " + "; ".join(reasons or ["no complete tick in the log"])
    return [table, verdict]


@app.command()
def sim(
    scenario: Path = typer.Argument(..., metavar="SCENARIO", help="the scenario YAML file"),
    duration: Optional[float] = typer.Option(None, "--duration", metavar="S", min=0,
                                             help="longest flight in simulated seconds [default: the scenario's sim.duration_s]"),
    seed: Optional[int] = typer.Option(None, "--seed", metavar="N", help="noise seed [default: the scenario's sim.seed]"),
    out: Path = typer.Option(Path("logs"), "--out", metavar="DIR", help="the log folder goes under this folder"),
    realtime: bool = typer.Option(False, "--realtime", help="pace the loop to the wall clock, as fly does"),
    plot: Optional[Path] = typer.Option(None, "--plot", metavar="FILE.png",
                                        help="draw the flown paths (top and side view) into this PNG"),
) -> None:
    """Simulate the flight through the 40 Hz loop, write a log folder and print the flight report.

    Exits 0 when every drone finished without collision or geofence breach, 1 otherwise, 2 for bad input.
    """
    import shlex
    import sys
    import time

    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from pgflow_cli.guidance import Guidance
    from pgflow_cli.logs import LogError, read_log, read_meshes
    from pgflow_cli.plots import plot_flight
    from pgflow_cli.report import flight_report, stored_scenario
    from pgflow_cli.scenario import ScenarioError, load_scene
    from pgflow_cli.sim import run_sim

    started = time.perf_counter()
    try:
        scene = load_scene(scenario)
        guidance = Guidance.from_scenario(scene.scenario)
    except (ScenarioError, ValueError) as exc:
        # ValueError: a guidance block the law refuses (e.g. a vertical free stream over the ground)
        typer.echo(str(exc) if isinstance(exc, ScenarioError) else f"{scenario}: guidance: {exc}", err=True)
        raise typer.Exit(EXIT_BAD_INPUT) from None
    total = scene.scenario.sim.duration_s if duration is None else duration
    errors = Console(stderr=True)
    progress = Progress(TextColumn("sim {task.description}"), BarColumn(),
                        TextColumn("{task.completed:.1f}/{task.total:.0f} s"), TimeElapsedColumn(),
                        console=errors, transient=True, disable=not errors.is_terminal)
    try:
        with progress:
            task = progress.add_task(scene.scenario.name, total=total)
            run = run_sim(scene.scenario, scene.meshes, duration_s=duration, seed=seed, out_dir=out,
                          realtime=realtime, command_line=shlex.join(sys.argv), guidance=guidance,
                          on_tick=lambda t: progress.update(task, completed=t))
        flight = read_log(run.folder)
        report = flight_report(flight, read_meshes(run.folder))
    except (OSError, LogError) as exc:
        typer.echo(f"{out}: cannot write the log: {getattr(exc, 'strerror', None) or exc}", err=True)
        raise typer.Exit(EXIT_BAD_INPUT) from None
    console = Console()
    for renderable in _report_tables(report):
        console.print(renderable)
    console.print(f"log: {run.folder / 'log.csv'}", highlight=False, soft_wrap=True)
    timing, ticks = run.result.timing, run.result.ticks
    flown = ticks / scene.scenario.guidance.rate_hz                     # simulated seconds
    whole = time.perf_counter() - started
    console.print(f"loop: {ticks} ticks, {1e3 * timing.total() / ticks:.2f} ms each (guidance "
                  f"{1e3 * timing.guidance / ticks:.2f}, rest {1e3 * (timing.total() - timing.guidance) / ticks:.2f}), "
                  f"{timing.total():.2f} s: {flown / max(timing.total(), 1e-9):.0f}x real time; with loading, "
                  f"set-up, log and report {whole:.2f} s: {flown / whole:.0f}x"
                  + (f", {timing.overruns} overruns" if realtime else ""),
                  highlight=False, soft_wrap=True)
    if plot is not None:
        try:
            plot_flight(flight, read_meshes(run.folder), stored_scenario(run.folder), plot)
        except (OSError, ValueError) as exc:
            typer.echo(f"{plot}: cannot write the plot: {getattr(exc, 'strerror', None) or exc}", err=True)
            raise typer.Exit(EXIT_BAD_INPUT) from None
        console.print(f"plot written to {plot}", highlight=False)
    raise typer.Exit(EXIT_OK if report.success else EXIT_FLIGHT_FAILED)


@app.command()
def replay(
    log_csv: Path = typer.Argument(..., metavar="LOG.csv", help="log.csv of a sim or fly log folder (or the folder)"),
    plot: Optional[Path] = typer.Option(None, "--plot", metavar="FILE.png",
                                        help="draw the flown paths (top and side view) into this PNG"),
    animate: Optional[Path] = typer.Option(None, "--animate", metavar="FILE.gif|.mp4",
                                           help="write an animation of the flight (MP4 needs ffmpeg)"),
    resimulate: bool = typer.Option(False, "--resimulate",
                                    help="recompute the guidance from the logged poses and compare with the logged commands"),
) -> None:
    """Report, plot, animate or re-simulate a flight from its log folder alone.

    Damaged rows are skipped with a warning. Exits 0 when the log could be read, 2 when it cannot.
    """
    from rich.console import Console

    from pgflow_cli.logs import LogError, read_log, read_meshes
    from pgflow_cli.plots import animate_flight, plot_flight
    from pgflow_cli.report import flight_report, stored_scenario
    from pgflow_cli.report import resimulate as resimulate_flight

    try:
        flight = read_log(log_csv)
        meshes = read_meshes(flight.folder)
    except LogError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(EXIT_BAD_INPUT) from None
    for warning in flight.warnings:
        typer.echo(f"warning: {warning}", err=True)
    console = Console()
    for renderable in _report_tables(flight_report(flight, meshes)):
        console.print(renderable)
    scenario = None
    if plot is not None or animate is not None or resimulate:
        try:
            scenario = stored_scenario(flight.folder)
        except LogError as exc:
            typer.echo(f"warning: {exc}", err=True)
    outputs = [(path, draw) for path, draw in ((plot, plot_flight), (animate, animate_flight)) if path is not None]
    for path, draw in outputs:
        try:
            draw(flight, meshes, scenario, path)
        except (OSError, ValueError) as exc:
            typer.echo(f"{path}: cannot write it: {getattr(exc, 'strerror', None) or exc}", err=True)
            raise typer.Exit(EXIT_BAD_INPUT) from None
        console.print(f"written to {path}", highlight=False)
    if resimulate:
        if scenario is None:
            typer.echo("cannot re-simulate without the log's scenario.yaml", err=True)
            raise typer.Exit(EXIT_BAD_INPUT)
        from pgflow_cli.guidance import Guidance

        try:
            guidance = Guidance.from_scenario(scenario)
        except ValueError as exc:       # a stored scenario this version cannot mesh or guide
            typer.echo(f"{flight.folder / 'scenario.yaml'}: cannot rebuild the guidance: {exc}", err=True)
            raise typer.Exit(EXIT_BAD_INPUT) from None
        result = resimulate_flight(flight, guidance)
        where = "" if result.drone is None else f" ({result.drone} at t = {result.at_t_s:.3f} s)"
        console.print(f"resimulated {result.commands_compared} guided commands: largest difference "
                      f"{result.max_difference_mps:.3e} m/s{where}", highlight=False, soft_wrap=True)


# ------------------------------------------------------------ fly, mocap, arena

def _load_scene_or_exit(scenario: Path):
    from pgflow_cli.scenario import ScenarioError, load_scene

    try:
        return load_scene(scenario)
    except ScenarioError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(EXIT_BAD_INPUT) from None


def _plan_table(scenario, pre):
    """The flight plan shown before take-off: what pre-flight measured, per drone."""
    import math

    from rich.table import Table

    table = Table(title=f"flight plan: {scenario.name}, {len(scenario.drones)} drones", title_justify="left")
    for column, justify in (("drone", "left"), ("tello", "left"), ("bat %", "right"), ("body", "right"),
                            ("at m (mocap)", "left"), ("off start m", "right"), ("Hz", "right"),
                            ("goals", "left")):
        table.add_column(column, justify=justify, no_wrap=True)
    for i, drone in enumerate(scenario.drones):
        position = pre.mocap.positions[i]
        offset = math.hypot(position[0] - drone.start[0], position[1] - drone.start[1])
        mission = str(len(drone.goals)) if drone.goals else f"follows {drone.follow}"
        battery = pre.batteries.get(drone.name)
        table.add_row(drone.name, drone.tello.ip, "-" if battery is None else str(battery), str(drone.rigid_body),
                      _xyz(position.round(2)), f"{offset:.2f}", f"{pre.mocap.rates_hz[i]:.0f}", mission)
    return table


@app.command()
def fly(
    scenario: Path = typer.Argument(..., metavar="SCENARIO", help="the scenario YAML file"),
    yes: bool = typer.Option(False, "--yes", "-y", help="take off without asking (pre-flight still runs)"),
    dry_run: bool = typer.Option(False, "--dry-run",
                                 help="run the whole loop on live mocap without taking off or sending rc"),
    out: Path = typer.Option(Path("logs"), "--out", metavar="DIR", help="the log folder goes under this folder"),
    duration: Optional[float] = typer.Option(None, "--duration", metavar="S", min=0,
                                             help="flight time, then every drone lands "
                                                  "(default: the scenario's fly.duration_s)"),
) -> None:
    """Fly real Tellos with OptiTrack mocap through the 40 Hz loop (or rehearse against `pgflow arena`).

    Pre-flight checks the mocap and every Tello, shows the plan and asks (unless --yes).
    In flight, Ctrl-C once lands every drone, twice sends emergency. The log replays with
    `pgflow replay`. Exits 0 when every drone finished, 1 when the flight failed, 2 for bad
    input or a refused pre-flight (nothing took off).
    """
    import os
    import shlex
    import sys

    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from pgflow_cli.fly import preflight, run_fly
    from pgflow_cli.guidance import Guidance
    from pgflow_cli.logs import LogError, read_log, read_meshes
    from pgflow_cli.natnet import NatNetClient
    from pgflow_cli.report import flight_report
    from pgflow_cli.safety import PreflightRefused, check_plan
    from pgflow_cli.tello import TelloError, TelloFleet

    scene = _load_scene_or_exit(scenario)
    plan = scene.scenario
    refusals = check_plan(plan)
    if refusals:
        typer.echo(f"{scenario}: {PreflightRefused(refusals)}", err=True)
        raise typer.Exit(EXIT_BAD_INPUT)
    try:
        out.mkdir(parents=True, exist_ok=True)
        if not os.access(out, os.W_OK):
            raise PermissionError(f"{out} is not writable")
    except OSError as exc:
        typer.echo(f"{out}: cannot write logs there: {exc.strerror or exc}", err=True)
        raise typer.Exit(EXIT_BAD_INPUT) from None
    # the panel solve is factorized here, before anything takes off
    guidance = Guidance.from_scenario(plan)
    errors = Console(stderr=True)
    mocap = plan.arena.mocap
    try:
        client = NatNetClient.from_mocap(mocap)
    except OSError as exc:
        typer.echo(f"{scenario}: arena.mocap: cannot listen on {mocap.local} "
                   f"({'multicast ' + mocap.group if mocap.multicast else 'unicast'}): {exc.strerror or exc}", err=True)
        raise typer.Exit(EXIT_BAD_INPUT) from None
    fleet = None
    try:
        try:
            fleet = TelloFleet.from_scenario(plan)
        except (ValueError, TelloError) as exc:
            typer.echo(f"{scenario}: drones: {exc}", err=True)
            raise typer.Exit(EXIT_BAD_INPUT) from None
        errors.print(f"pre-flight: mocap {mocap.server}:{mocap.command_port}, "
                     f"{len(plan.drones)} Tellos ...", highlight=False)
        try:
            pre = preflight(plan, client, fleet)
        except PreflightRefused as exc:
            typer.echo(f"{scenario}: {exc}", err=True)
            raise typer.Exit(EXIT_BAD_INPUT) from None
        except KeyboardInterrupt:
            typer.echo("interrupted during pre-flight: nothing took off", err=True)
            raise typer.Exit(EXIT_BAD_INPUT) from None
        console = Console()
        console.print(_plan_table(plan, pre))
        console.print(f"mocap: {pre.server.app_name} {'.'.join(map(str, pre.server.app_version))}, NatNet "
                      f"{'.'.join(map(str, pre.server.natnet_version[:2]))}, {pre.frame_rate_hz:.0f} frames/s; "
                      f"geofence margin {plan.fly.geofence_margin_m:g} m; flight time "
                      f"{plan.fly.duration_s if duration is None else duration:g} s", highlight=False)
        if dry_run:
            console.print("[yellow]dry run[/]: the loop runs on live mocap; nothing takes off, no rc is sent")
        elif not yes:
            try:
                confirmed = typer.confirm(f"Take off {len(plan.drones)} drones?", default=False)
            except (typer.Abort, KeyboardInterrupt, EOFError):
                confirmed = False
            if not confirmed:
                typer.echo("not confirmed: nothing took off", err=True)
                raise typer.Exit(EXIT_BAD_INPUT)
        total = plan.fly.duration_s if duration is None else duration
        progress = Progress(TextColumn("fly {task.description}"), BarColumn(),
                            TextColumn("{task.completed:.1f}/{task.total:.0f} s"), TimeElapsedColumn(),
                            console=errors, transient=True, disable=not errors.is_terminal)
        try:
            with progress:
                task = progress.add_task(plan.name, total=total)
                run = run_fly(plan, client, fleet, meshes=scene.meshes, duration_s=duration, dry_run=dry_run,
                              out_dir=out, command_line=shlex.join(sys.argv), preflight_result=pre,
                              guidance=guidance, on_tick=lambda t: progress.update(task, completed=t))
        except OSError as exc:
            typer.echo(f"flight aborted, every drone was sent land: {exc.strerror or exc}", err=True)
            raise typer.Exit(EXIT_FLIGHT_FAILED) from None
        except Exception as exc:
            typer.echo(f"flight aborted, every drone was sent land: {type(exc).__name__}: {exc}", err=True)
            raise typer.Exit(EXIT_FLIGHT_FAILED) from None
    finally:
        if fleet is not None:
            fleet.close()
        client.close()
    try:
        flight = read_log(run.folder)
        report = flight_report(flight, read_meshes(run.folder))
    except LogError as exc:
        typer.echo(f"{run.folder}: cannot read the flight log back: {exc}", err=True)
        raise typer.Exit(EXIT_FLIGHT_FAILED) from None
    for renderable in _report_tables(report):
        console.print(renderable)
    s = run.summary
    rc = ", ".join(f"{name} {rate:.1f}" for name, rate in s["rc_rate_hz"].items() if rate is not None)
    seen = ", ".join(f"{name} {rate:.0f}" for name, rate in s["mocap_rate_hz_mean"].items() if rate is not None)
    loop_rate = "-" if s["loop_rate_hz"] is None else f"{s['loop_rate_hz']:.2f}"
    console.print(f"loop {loop_rate} Hz of {s['rate_hz']:g} ({s['ticks']} ticks, {s['overruns']} overruns, "
                  f"worst {s['late_max_ms']:.1f} ms late); rc Hz: {rc or '-'}; mocap Hz: {seen or '-'}",
                  highlight=False)
    console.print(f"log: {run.folder / 'log.csv'}", highlight=False, soft_wrap=True)
    if run.failed:
        console.print(f"[red]flight stopped[/]: {run.outcome}", highlight=False)
        raise typer.Exit(EXIT_FLIGHT_FAILED)
    if dry_run:
        console.print("dry run complete: nothing flew")
        raise typer.Exit(EXIT_OK)
    raise typer.Exit(EXIT_OK if report.success else EXIT_FLIGHT_FAILED)


def _mocap_rows(latest, names: dict) -> list[dict]:
    """`pgflow mocap --json` entries, sorted by id (ENU, latest valid sample; null where never tracked)."""
    import math

    def finite(values) -> list | None:
        values = [float(v) for v in values]
        return values if all(math.isfinite(v) for v in values) else None

    return [{"id": body, "name": pose.name or names.get(body, ""), "frames": pose.frames,
             "rate_hz": round(pose.rate_hz, 3), "tracked": bool(pose.tracking_valid),
             "position": finite(pose.position_enu), "quaternion": finite(pose.quaternion_enu)}
            for body, pose in sorted(latest.items())]


def _mocap_table(rows: list[dict], drones: dict, title: str):
    import math

    from rich.table import Table

    table = Table(title=title, title_justify="left")
    for column, justify in (("id", "right"), ("name", "left"), ("drone", "left"), ("x m", "right"), ("y m", "right"),
                            ("z m", "right"), ("yaw °", "right"), ("tracked", "center"), ("rate Hz", "right"),
                            ("frames", "right")):
        table.add_column(column, justify=justify)
    for row in rows:
        p, q = row["position"], row["quaternion"]
        xyz = [f"{v:.3f}" for v in p] if p else ["-"] * 3
        yaw = "-"
        if q:
            x, y, z, w = q
            yaw = f"{math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))):.1f}"
        table.add_row(str(row["id"]), row["name"], drones.get(row["id"], "-"), *xyz, yaw,
                      "yes" if row["tracked"] else "[red]no[/]", f"{row['rate_hz']:.0f}", str(row["frames"]))
    return table


@app.command()
def mocap(
    scenario: Optional[Path] = typer.Argument(None, metavar="[SCENARIO]",
                                              help="take the mocap settings and drone names from this scenario"),
    server: Optional[str] = typer.Option(None, "--server", metavar="IP", help="Motive's address"),
    local: Optional[str] = typer.Option(None, "--local", metavar="IP",
                                        help="this computer's address on the mocap network"),
    multicast: Optional[bool] = typer.Option(None, "--multicast/--unicast",
                                             help="how Motive streams (default: the scenario's, else multicast)"),
    up_axis: Optional[str] = typer.Option(None, "--up-axis", metavar="y|z", help="Motive's up axis (default: y)"),
    command_port: Optional[int] = typer.Option(None, "--command-port", metavar="PORT",
                                               help="NatNet command port (default: 1510)"),
    data_port: Optional[int] = typer.Option(None, "--data-port", metavar="PORT",
                                            help="NatNet multicast data port (default: 1511)"),
    duration: Optional[float] = typer.Option(None, "--duration", metavar="S", min=0,
                                             help="listen this long (default: until Ctrl-C)"),
    as_json: bool = typer.Option(False, "--json", help="at the end, print one JSON list of the rigid bodies (ENU)"),
) -> None:
    """Show what the motion-capture system streams, live: rigid bodies, ENU positions, tracking, rates.

    Exits 0 when rigid bodies were received, 2 when nothing arrived within the duration or the input is bad.
    """
    import json
    import time

    from pydantic import ValidationError
    from rich.console import Console
    from rich.live import Live

    from pgflow_cli.natnet import NatNetClient
    from pgflow_cli.scenario import Mocap

    settings: dict = {}
    drones: dict[int, str] = {}
    if scenario is not None:
        plan = _load_scene_or_exit(scenario).scenario
        drones = {d.rigid_body: d.name for d in plan.drones if d.rigid_body is not None}
        if plan.arena.mocap is not None:
            settings = plan.arena.mocap.model_dump()
    overrides = {"server": server, "local": local, "multicast": multicast, "up_axis": up_axis,
                 "command_port": command_port, "data_port": data_port}
    settings.update({key: value for key, value in overrides.items() if value is not None})
    if "server" not in settings:
        typer.echo("mocap: give --server IP, or a SCENARIO with an arena.mocap block", err=True)
        raise typer.Exit(EXIT_BAD_INPUT)
    try:
        link = Mocap(**settings)
    except ValidationError as exc:
        error = exc.errors()[0]
        key = "--" + str(error["loc"][0]).replace("_", "-") if error["loc"] else "mocap"
        typer.echo(f"mocap: {key}: {error['msg']}", err=True)
        raise typer.Exit(EXIT_BAD_INPUT) from None
    where = f"{link.server}:{link.command_port} ({'multicast ' + link.group if link.multicast else 'unicast'})"
    try:
        client = NatNetClient.from_mocap(link)
    except OSError as exc:
        typer.echo(f"mocap: cannot listen on {link.local} for {where}: {exc.strerror or exc}", err=True)
        raise typer.Exit(EXIT_BAD_INPUT) from None
    screen = Console(stderr=as_json)
    live = Live(console=screen, auto_refresh=False, transient=as_json) if screen.is_terminal else None
    t0 = time.monotonic()
    title = f"mocap {where}"
    with client:
        try:
            if live is not None:
                live.start()
            refresh_s = 0.25
            while duration is None or time.monotonic() - t0 < duration:
                left = refresh_s if duration is None else t0 + duration - time.monotonic()
                time.sleep(max(0.0, min(refresh_s, left)))
                if live is not None:
                    live.update(_mocap_table(_mocap_rows(client.latest(), drones), drones, title), refresh=True)
        except KeyboardInterrupt:
            pass
        finally:
            if live is not None:
                live.stop()
        elapsed = time.monotonic() - t0
        stats, info, rows = client.stats(), client.server_info, _mocap_rows(client.latest(), drones)
    if stats.frames_received == 0:
        if stats.frames_without_version:
            why = "frames arrive but the server did not answer CONNECT, so their NatNet version is unknown"
        elif info is None:
            why = "no answer and no frames"
        else:
            why = f"{info.app_name} answered but sent no frames"
        typer.echo(f"mocap: {where}: {why} within {elapsed:.1f} s (is Motive streaming to this address?)", err=True)
        raise typer.Exit(EXIT_BAD_INPUT)
    if not rows:
        typer.echo(f"mocap: {where}: {stats.frames_received} frames in {elapsed:.1f} s but no rigid bodies "
                   "(enable rigid bodies in Motive's streaming settings)", err=True)
        raise typer.Exit(EXIT_BAD_INPUT)
    missing = sorted(set(drones) - {row["id"] for row in rows})
    for body in missing:
        typer.echo(f"warning: {drones[body]}'s rigid body {body} is not streamed", err=True)
    if as_json:
        typer.echo(json.dumps(rows))
    elif live is None:
        Console().print(_mocap_table(rows, drones, f"{title}: {stats.frames_received} frames in {elapsed:.1f} s"))


@app.command()
def arena(
    scenario: Path = typer.Argument(..., metavar="SCENARIO",
                                    help="a scenario whose mocap and Tello addresses are 127.0.0.x"),
    duration: Optional[float] = typer.Option(None, "--duration", metavar="S", min=0,
                                             help="run this long (default: until Ctrl-C)"),
    natnet: str = typer.Option("3.0", "--natnet", metavar="3.0|4.1", help="NatNet version of the mocap stream"),
    rate: float = typer.Option(120.0, "--rate", metavar="HZ", min=1, help="mocap frame rate"),
    takeoff_s: float = typer.Option(2.0, "--takeoff-s", metavar="S", min=0.01,
                                    help="how long a fake Tello takes to climb on take-off"),
    yaw: float = typer.Option(0.0, "--yaw", metavar="DEG", help="heading of every fake Tello, CCW from east"),
    mocap_drop: Optional[list[str]] = typer.Option(
        None, "--mocap-drop", metavar="NAME@T", help="mocap stops tracking NAME T s after its take-off (repeatable)"),
    silent: Optional[list[str]] = typer.Option(None, "--silent", metavar="NAME",
                                               help="this fake Tello never answers (repeatable)"),
    push: Optional[list[str]] = typer.Option(
        None, "--push", metavar="NAME@T:DX,DY,DZ",
        help="displace NAME by (DX, DY, DZ) m T s after its take-off (repeatable)"),
) -> None:
    """A virtual arena on loopback: a Motive-like NatNet server and one fake Tello per drone.

    It impersonates exactly the scenario's addresses (all must be 127.0.0.x), so
    `pgflow fly SCENARIO --yes` in another terminal rehearses the real flight end to end.
    Runs until Ctrl-C or --duration. Exits 0, or 2 for bad input.
    """
    import signal
    import threading
    import time

    from pgflow_cli.arena import ArenaError, ArenaFaults, VirtualArena, parse_mocap_drop, parse_push

    plan = _load_scene_or_exit(scenario).scenario
    versions = {"3.0": (3, 0), "4.1": (4, 1)}
    if natnet not in versions:
        typer.echo(f"--natnet {natnet!r}: expected 3.0 or 4.1", err=True)
        raise typer.Exit(EXIT_BAD_INPUT)
    try:
        faults = ArenaFaults(mocap_drops=tuple(parse_mocap_drop(text) for text in mocap_drop or ()),
                             silent=frozenset(silent or ()), pushes=tuple(parse_push(text) for text in push or ()))
        virtual = VirtualArena(plan, natnet_version=versions[natnet], rate_hz=rate, takeoff_s=takeoff_s,
                               yaw_deg=yaw, faults=faults)
    except ArenaError as exc:
        typer.echo(f"{scenario}: {exc}", err=True)
        raise typer.Exit(EXIT_BAD_INPUT) from None
    except OSError as exc:
        typer.echo(f"{scenario}: cannot bind the arena's addresses ({exc.strerror or exc}): "
                   "is another pgflow arena running?", err=True)
        raise typer.Exit(EXIT_BAD_INPUT) from None
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    mocap = plan.arena.mocap
    with virtual:
        stream = f"multicast {mocap.group}:{mocap.data_port}" if mocap.multicast else "unicast"
        typer.echo(f"virtual arena {plan.name}: Motive-like NatNet {natnet} server on "
                   f"{mocap.server}:{mocap.command_port} ({stream}, {rate:g} Hz, up axis {mocap.up_axis})")
        for drone in plan.drones:
            position, _ = virtual.fakes[drone.name].pose()
            typer.echo(f"  {drone.name}: fake Tello {drone.tello.ip}:8889, rigid body {drone.rigid_body}, "
                       f"landed at {_xyz(position)}")
        typer.echo(f"fly them from another terminal:  pgflow fly {scenario} --yes")
        typer.echo("Ctrl-C stops the arena." if duration is None else f"the arena stops after {duration:g} s.")
        modes = virtual.modes()
        try:
            while not stop.is_set() and (duration is None or time.monotonic() - virtual.started < duration):
                stop.wait(0.1)
                for at, note in virtual.notes():
                    typer.echo(f"[{at:7.2f} s] {note}")
                now_modes = virtual.modes()
                for name, mode in now_modes.items():
                    if mode != modes[name]:
                        typer.echo(f"[{time.monotonic() - virtual.started:7.2f} s] {name}: {modes[name]} -> {mode}")
                modes = now_modes
        except KeyboardInterrupt:
            pass
        finally:
            signal.signal(signal.SIGTERM, previous)
        typer.echo("arena closed: " + ", ".join(f"{name} {mode}" for name, mode in virtual.modes().items()))


#: Columns of the bench tables when printed to a file or a pipe.
_BENCH_WIDTH = 100


def _bench_tables(report) -> list:
    """Rich renderables of a bench report: the machine, the drones x buildings cases, the scale mode."""
    from rich import box
    from rich.table import Table

    style = dict(title_justify="left", box=box.SIMPLE_HEAD, caption_justify="left", pad_edge=False,
                 padding=(0, 1), collapse_padding=True)
    machine = (f"machine: GEMM {report.gemm_size}³ {report.gemm_f32_gflops:.0f} GFLOP/s float32, "
               f"{report.gemm_f64_gflops:.0f} GFLOP/s float64" + (" (quick run)" if report.quick else ""))
    cases = Table(title="one guidance step, coupled solve vs the paper's algorithm as written", **style,
                  caption="ms, p95: median and 95th percentile of one step (every drone's command); ref: the "
                          "reference's step (~: scaled from its first drones); max°: largest angle between the "
                          "two methods' commands; kept: A⁻ᵀ entries kept by the compression; GEMM: the "
                          "machine's float32 GFLOP/s at the solve's shape (drones, panels) @ (panels, panels); "
                          "step: 2 N n² / median, GFLOP/s" + "".join("\n" + note for note in report.notes))
    for column in ("drones", "bldgs", "panels", "ms", "p95", "ref ms", "speed", "max°", "kept", "GEMM", "step"):
        cases.add_column(column, justify="right")
    for r in report.cases:
        partial = r.reference_drones < r.drones
        cases.add_row(str(r.drones), str(r.buildings), str(r.panels), f"{1e3 * r.median_s:.2f}",
                      f"{1e3 * r.p95_s:.2f}", ("~" if partial else "") + f"{1e3 * r.reference_s:.0f}",
                      f"{r.speedup:.0f}x", f"{r.max_angle_deg:.1e}", f"{100 * r.kept_fraction:.0f}%",
                      f"{r.gemm_gflops:.0f}", f"{r.step_gflops:.0f}")
    tables = [machine, cases]
    if report.scale:
        scale = Table(title="scale mode step", **style,
                      caption="clusters of close buildings solved alone; each drone coupled to the clusters near "
                              "it or its goal, the others as dipoles")
        for column in ("drones", "bldgs", "panels", "ms", "p95", "rate Hz"):
            scale.add_column(column, justify="right")
        for r in report.scale:
            scale.add_row(str(r.drones), str(r.buildings), str(r.panels), f"{1e3 * r.median_s:.1f}",
                          f"{1e3 * r.p95_s:.1f}", f"{r.rate_hz:.1f}")
        tables.append(scale)
    if report.scale_errors:
        errors = Table(title="scale mode vs coupled solve", **style,
                       caption="max°, mean°: the angle between the two commands, over every drone of the scene")
        for column in ("drones", "bldgs", "panels", "max°", "mean°"):
            errors.add_column(column, justify="right")
        for r in report.scale_errors:
            errors.add_row(str(r.drones), str(r.buildings), str(r.panels), f"{r.max_angle_deg:.3f}",
                           f"{r.mean_angle_deg:.3f}")
        tables.append(errors)
    return tables


@app.command()
def bench(
    quick: bool = typer.Option(False, "--quick", help="fewer repeats and a small reference budget: under a minute"),
    json_out: bool = typer.Option(False, "--json", help="print the results as one JSON object instead of tables"),
) -> None:
    """Time one guidance step for 1-100 drones among 1-10 buildings against the paper's algorithm, and the scale mode.

    Scenes are generated from a fixed seed; the full run takes a few minutes.
    """
    import json

    from rich.console import Console

    from pgflow_cli.bench import run_bench

    errors = Console(stderr=True)
    with errors.status("bench") as status:
        report = run_bench(quick=quick, progress=lambda message: status.update(f"bench: {message}"))
    if json_out:
        typer.echo(json.dumps(report.as_dict(), indent=2))
        return
    console = Console()
    if not console.is_terminal:
        console = Console(width=max(console.width, _BENCH_WIDTH))     # files and pipes: the tables unwrapped
    for table in _bench_tables(report):
        console.print(table)


def main() -> None:
    app()
