"""`pgflow fly`, `pgflow mocap` and `pgflow arena`: real drones, the motion-capture stream, and their loopback stand-in."""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path
from typing import Optional

import typer

from pgflow_cli.cli.errors import EXIT_FLIGHT_FAILED, EXIT_OK, exit_on, fail, located, reason
from pgflow_cli.cli.outputs import check_outputs
from pgflow_cli.cli.progress import FlightView, guidance_progress, stage
from pgflow_cli.cli.render import (fly_loop_summary, mocap_rows, mocap_table, plan_table, preflight_summary,
                                   report_tables)
from pgflow_cli.cli.view import VIEW_HELP, VIEW_PORT, VIEW_PORT_HELP, check_view, grown_meshes, live_view

#: The NatNet versions `pgflow arena` can stream, by their --natnet spelling.
NATNET_VERSIONS = {"3.0": (3, 0), "4.1": (4, 1)}


def _load_scene(scenario: Path):
    from pgflow_cli.scenario import ScenarioError, load_scene

    with exit_on(ScenarioError):
        return load_scene(scenario)


def flown_bodies(plan) -> set[int]:
    """The rigid-body ids a flight of ``plan`` reads: its drones', and any target's that follows a rigid body."""
    bodies = {d.rigid_body for d in plan.drones} | {getattr(t, "rigid_body", None) for t in plan.targets}
    return {int(b) for b in bodies if b is not None}


def _aborted(exc: BaseException) -> str:
    """Why a flight stopped with an exception: an OS error's text, else the error's type and message."""
    return reason(exc) if isinstance(exc, OSError) else f"{type(exc).__name__}: {exc}"


def fly(
    scenario: Path = typer.Argument(..., metavar="SCENARIO", help="the scenario YAML file"),
    yes: bool = typer.Option(False, "--yes", "-y", help="take off without asking (pre-flight still runs)"),
    dry_run: bool = typer.Option(False, "--dry-run",
                                 help="run the whole loop on live mocap without taking off or sending rc"),
    out: Path = typer.Option(Path("logs"), "--out", metavar="DIR", help="the log folder goes under this folder"),
    duration: Optional[float] = typer.Option(None, "--duration", metavar="S", min=0, max=3600,
                                             help="flight time, then every drone lands "
                                                  "(default: the scenario's fly.duration_s)"),
    live: bool = typer.Option(False, "--view", help=VIEW_HELP),
    view_port: int = typer.Option(VIEW_PORT, "--view-port", metavar="PORT", min=0, max=65535, help=VIEW_PORT_HELP),
) -> None:
    """Fly real Tellos with OptiTrack mocap through the 40 Hz loop (or rehearse against `pgflow arena`).

    Pre-flight checks the mocap and every Tello, shows the plan and asks (unless --yes).
    In flight, Ctrl-C once lands every drone, twice sends emergency. The log replays with
    `pgflow replay`. Exits 0 when every drone finished, 1 when the flight failed, 2 for bad
    input or a refused pre-flight (nothing took off).
    """
    check_outputs(("--out", "logs", out))
    check_view(live)
    import shlex
    import sys

    from rich.console import Console

    from pgflow_cli.fly import preflight, run_fly
    from pgflow_cli.guidance import Guidance
    from pgflow_cli.logs import LogError, read_log, read_meshes
    from pgflow_cli.natnet import NatNetClient, describe_stream
    from pgflow_cli.report import flight_report
    from pgflow_cli.safety import PreflightRefused, check_plan
    from pgflow_cli.tello import TelloError, TelloFleet

    errors = Console(stderr=True)
    with stage(errors, f"meshing {scenario}"):
        scene = _load_scene(scenario)
    plan = scene.scenario
    refusals = check_plan(plan)
    if refusals:
        fail(f"{scenario}: {PreflightRefused(refusals)}")
    # made before anything takes off, so that a flight never fails for want of its log folder
    with exit_on(OSError, f"--out {out}: cannot write the log folders there: "):
        out.mkdir(parents=True, exist_ok=True)
    # the panel solve is factorized here, before anything takes off
    with exit_on(ValueError, describe=lambda exc: located(scenario, exc)), guidance_progress(errors, scene) as told:
        guidance = Guidance.from_scenario(plan, progress=told)
    mocap = plan.arena.mocap
    listen = mocap.local if "local" in mocap.model_fields_set else f"the address routed to {mocap.server}"
    with exit_on(OSError, f"{scenario}: arena.mocap: cannot listen on {listen} "
                          f"({describe_stream(mocap.multicast, mocap.group)}): "):
        # only the bodies this flight flies by or follows: a flood of other ids costs no table and no work
        client = NatNetClient.from_mocap(mocap, rigid_bodies=flown_bodies(plan),
                                         max_speed_m_s=plan.fly.mocap_max_speed_m_s)
    fleet = None
    viewing = ExitStack()
    try:
        # before pre-flight: a port in use is found before anything flies, and Foxglove can connect meanwhile
        feed = viewing.enter_context(live_view(
            errors, [d.name for d in plan.drones], [d.radius for d in plan.drones], [d.follow for d in plan.drones],
            [m.mesh for m in scene.meshes], grown_meshes(scene), plan.arena.bounds, view_port,
            f"pgflow fly {plan.name}")) if live else None
        with exit_on((ValueError, TelloError), f"{scenario}: drones: "):
            fleet = TelloFleet.from_scenario(plan)
        errors.print(f"pre-flight: mocap {mocap.server}:{mocap.command_port}, "
                     f"{len(plan.drones)} Tellos ...", highlight=False)
        try:
            with exit_on(PreflightRefused, f"{scenario}: "):
                pre = preflight(plan, client, fleet)
        except KeyboardInterrupt:
            fail("interrupted during pre-flight: nothing took off")
        console = Console()
        console.print(plan_table(plan, pre))
        console.print(preflight_summary(plan, pre, duration), highlight=False)
        if dry_run:
            console.print("[yellow]dry run[/]: the loop runs on live mocap; nothing takes off, no rc is sent")
        elif not yes:
            try:
                confirmed = typer.confirm(f"Take off {len(plan.drones)} drones?", default=False)
            except (typer.Abort, KeyboardInterrupt, EOFError):
                confirmed = False
            if not confirmed:
                fail("not confirmed: nothing took off")
        total = plan.fly.duration_s if duration is None else duration
        view = FlightView(errors, plan.name, [d.name for d in plan.drones], [len(d.goals or ()) for d in plan.drones],
                          total)
        with exit_on(Exception, "flight aborted, every drone was sent land: ", code=EXIT_FLIGHT_FAILED,
                     describe=_aborted):
            with view:
                run = run_fly(plan, client, fleet, meshes=scene.meshes, duration_s=duration, dry_run=dry_run,
                              out_dir=out, command_line=shlex.join(sys.argv), preflight_result=pre,
                              guidance=guidance, on_event=view.event, on_status=view.status, view=feed)
    finally:
        if fleet is not None:
            fleet.close()
        client.close()
        viewing.close()
    with exit_on(LogError, f"{run.folder}: cannot read the flight log back: ", code=EXIT_FLIGHT_FAILED):
        flight = read_log(run.folder)
        report = flight_report(flight, read_meshes(run.folder))
    table, verdict = report_tables(report)
    console.print(table)
    if not run.failed:              # a flight cut short has its own verdict below, whatever the drones did
        console.print(verdict)
    console.print(fly_loop_summary(run.summary), highlight=False)
    console.print(f"log: {run.folder / 'log.csv'}", highlight=False, soft_wrap=True)
    if run.failed:
        console.print(f"[red]flight stopped[/]: {run.outcome}", highlight=False)
        raise typer.Exit(EXIT_FLIGHT_FAILED)
    if dry_run:
        console.print("dry run complete: nothing flew")
        raise typer.Exit(EXIT_OK)
    raise typer.Exit(EXIT_OK if report.success else EXIT_FLIGHT_FAILED)


def _option_problem(exc) -> str:
    """A mocap setting pydantic refused, named as the option that gave it: ``--up-axis: Input should be ...``."""
    error = exc.errors()[0]
    key = "--" + str(error["loc"][0]).replace("_", "-") if error["loc"] else "mocap"
    return f"{key}: {error['msg']}"


def _silence(stats, info) -> str:
    """Why no frame was decoded: frames of unknown version, no answer at all, or an answer without frames."""
    if stats.frames_without_version:
        return "frames arrive but the server did not answer CONNECT, so their NatNet version is unknown"
    if info is None:
        return "no answer and no frames"
    return f"{info.app_name} answered but sent no frames"


def mocap(
    scenario: Optional[Path] = typer.Argument(None, metavar="SCENARIO",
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

    from pgflow_cli.mocap import mocap_counters
    from pgflow_cli.natnet import NatNetClient, describe_stream
    from pgflow_cli.scenario import Mocap
    from pgflow_cli.scenario.models import FlyConfig

    settings: dict = {}
    drones: dict[int, str] = {}
    max_speed = FlyConfig().mocap_max_speed_m_s
    if scenario is not None:
        plan = _load_scene(scenario).scenario
        max_speed = plan.fly.mocap_max_speed_m_s
        drones = {d.rigid_body: d.name for d in plan.drones if d.rigid_body is not None}
        drones.update({t.rigid_body: f"{t.name} (target)" for t in plan.targets if t.kind == "rigid_body"})
        if plan.arena.mocap is not None:
            # a local address the scenario did not name is routed to, never every interface (NatNetClient.from_mocap)
            settings = plan.arena.mocap.model_dump(include=plan.arena.mocap.model_fields_set | {"server"})
    overrides = {"server": server, "local": local, "multicast": multicast, "up_axis": up_axis,
                 "command_port": command_port, "data_port": data_port}
    settings.update({key: value for key, value in overrides.items() if value is not None})
    if "server" not in settings:
        fail("mocap: give --server IP, or a SCENARIO with an arena.mocap block")
    with exit_on(ValidationError, "mocap: ", describe=_option_problem):
        link = Mocap(**settings)
    where = f"{link.server}:{link.command_port} ({describe_stream(link.multicast, link.group)})"
    listen = link.local if "local" in link.model_fields_set else f"the address routed to {link.server}"
    with exit_on(OSError, f"mocap: cannot listen on {listen} for {where}: "):
        client = NatNetClient.from_mocap(link, max_speed_m_s=max_speed)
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
                    live.update(mocap_table(mocap_rows(client.latest(), drones), drones, title), refresh=True)
        except KeyboardInterrupt:
            pass
        finally:
            if live is not None:
                live.stop()
        elapsed = time.monotonic() - t0
        stats, info, rows = client.stats(), client.server_info, mocap_rows(client.latest(), drones)
    if stats.frames_received == 0:
        fail(f"mocap: {where}: {_silence(stats, info)} within {elapsed:.1f} s (is Motive streaming to this address?)")
    if not rows:
        fail(f"mocap: {where}: {stats.frames_received} frames in {elapsed:.1f} s but no rigid bodies "
             "(enable rigid bodies in Motive's streaming settings)")
    missing = sorted(set(drones) - {row["id"] for row in rows})
    for body in missing:
        typer.echo(f"warning: {drones[body]}'s rigid body {body} is not streamed", err=True)
    counts = mocap_counters(stats)
    typer.echo(f"mocap: listened on {client.local_address[0]}: {counts['frames']} frames; dropped "
               f"{counts['foreign_packets']} datagrams from other hosts, {counts['decode_errors']} undecodable, "
               f"{counts['invalid_samples']} invalid samples, {counts['jump_samples']} impossible jumps "
               f"(> {max_speed:g} m/s; {counts['reacquisitions']} re-acquired)", err=True)
    if as_json:
        typer.echo(json.dumps(rows))
    elif live is None:
        Console().print(mocap_table(rows, drones, f"{title}: {stats.frames_received} frames in {elapsed:.1f} s"))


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
    nan_pose: Optional[list[str]] = typer.Option(
        None, "--nan-pose", metavar="NAME@T",
        help="mocap streams NAME as tracked at a NaN pose from T s after its take-off (repeatable)"),
    silent: Optional[list[str]] = typer.Option(None, "--silent", metavar="NAME",
                                               help="this fake Tello never answers (repeatable)"),
    push: Optional[list[str]] = typer.Option(
        None, "--push", metavar="NAME@T:DX,DY,DZ",
        help="displace NAME by (DX, DY, DZ) m T s after its take-off (repeatable)"),
    glitch: Optional[list[str]] = typer.Option(
        None, "--glitch", metavar="NAME@T:DX,DY,DZ",
        help="one mocap frame streams NAME displaced by (DX, DY, DZ) m T s after its take-off (repeatable)"),
    tello_loss: float = typer.Option(0.0, "--tello-loss", metavar="P", min=0.0, max=0.9,
                                     help="every fake Tello loses this fraction of datagrams, each way (lossy "
                                          "Wi-Fi)"),
) -> None:
    """A virtual arena on loopback: a Motive-like NatNet server and one fake Tello per drone.

    It impersonates exactly the scenario's addresses (all must be 127.0.0.x), so
    `pgflow fly SCENARIO --yes` in another terminal rehearses the real flight end to end.
    Runs until Ctrl-C or --duration. Exits 0, or 2 for bad input.
    """
    import signal
    import threading
    import time

    from pgflow_cli.arena import (ArenaError, ArenaFaults, VirtualArena, parse_glitch, parse_mocap_drop, parse_nan_pose,
                                  parse_push)
    from pgflow_cli.tello_sdk import TELLO_COMMAND_PORT
    from pgflow_cli.natnet import describe_stream
    from pgflow_cli.scenario.load import format_point

    plan = _load_scene(scenario).scenario
    if natnet not in NATNET_VERSIONS:
        fail(f"--natnet {natnet!r}: expected 3.0 or 4.1")
    with exit_on(ArenaError, f"{scenario}: "), \
            exit_on(OSError, f"{scenario}: cannot bind the arena's addresses (", "): is another pgflow arena running?"):
        faults = ArenaFaults(mocap_drops=tuple(parse_mocap_drop(text) for text in mocap_drop or ()),
                             silent=frozenset(silent or ()), pushes=tuple(parse_push(text) for text in push or ()),
                             nan_poses=tuple(parse_nan_pose(text) for text in nan_pose or ()),
                             glitches=tuple(parse_glitch(text) for text in glitch or ()), tello_loss=tello_loss)
        virtual = VirtualArena(plan, natnet_version=NATNET_VERSIONS[natnet], rate_hz=rate, takeoff_s=takeoff_s,
                               yaw_deg=yaw, faults=faults)
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    mocap = plan.arena.mocap
    with virtual:
        stream = describe_stream(mocap.multicast, mocap.group, mocap.data_port)
        typer.echo(f"virtual arena {plan.name}: Motive-like NatNet {natnet} server on "
                   f"{mocap.server}:{mocap.command_port} ({stream}, {rate:g} Hz, up axis {mocap.up_axis})")
        for drone in plan.drones:
            position, _ = virtual.fakes[drone.name].pose()
            typer.echo(f"  {drone.name}: fake Tello {drone.tello.ip}:{TELLO_COMMAND_PORT}, rigid body {drone.rigid_body}, "
                       f"landed at {format_point(position)}")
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
