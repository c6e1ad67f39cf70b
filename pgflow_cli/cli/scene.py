"""`pgflow check` and `pgflow schema`: a scenario file, validated and shown."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from pgflow_cli.cli.errors import exit_on
from pgflow_cli.cli.outputs import check_outputs, make_parent
from pgflow_cli.cli.progress import stage
from pgflow_cli.cli.render import scene_summary, scene_tables


def check(
    scenario: Path = typer.Argument(..., metavar="SCENARIO", help="the scenario YAML file"),
    plot: Optional[Path] = typer.Option(None, "--plot", metavar="FILE.png",
                                        help="also draw a top and a side view of the scene into this PNG"),
) -> None:
    """Validate a scenario and show its buildings (meshes, panels), drones and targets.

    Exits 0 for a valid file, 2 with one line FILE:LINE: KEY: PROBLEM for an invalid one.
    """
    check_outputs(("--plot", "plot", plot))
    from rich.console import Console

    from pgflow_cli.scenario import ScenarioError, load_scene

    with exit_on(ScenarioError), stage(Console(stderr=True), f"meshing {scenario}"):
        scene = load_scene(scenario)
    console = Console()
    console.print(scene_summary(scene.scenario))
    for table in scene_tables(scene):
        console.print(table)
    for warning in scene.warnings:
        console.print(f"[yellow]warning:[/] {warning}", highlight=False, soft_wrap=True)
    if plot is not None:
        from pgflow_cli.plots import save_scene

        with exit_on(OSError, f"--plot {plot}: cannot write it: "):
            save_scene(make_parent(plot), scene.meshes, scene.scenario)
        console.print(f"plot written to {plot}", highlight=False)
    console.print(f"[green]valid[/]: {scenario} ({len(scene.warnings)} warnings)", highlight=False)


def schema(
    sweep: bool = typer.Option(False, "--sweep", help="the schema of a sweep file (pgflow sweep) instead"),
) -> None:
    """Print the scenario JSON Schema, for editors: pgflow schema > pgflow.schema.json"""
    import json

    if sweep:
        from pgflow_cli.sweep.spec import sweep_json_schema

        typer.echo(json.dumps(sweep_json_schema(), indent=2))
        return
    from pgflow_cli.scenario import scenario_json_schema

    typer.echo(json.dumps(scenario_json_schema(), indent=2))
