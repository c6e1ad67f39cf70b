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
    buildings.caption = f"{sum(len(mesh.mesh.faces) for mesh in scene.meshes)} panels in all"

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



def main() -> None:
    app()
