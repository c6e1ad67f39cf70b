"""The `pgflow` typer app: the root options and the commands, in the order ``--help`` lists them."""

from __future__ import annotations

from typing import Optional

import typer

from pgflow_cli import __version__
from pgflow_cli.cli.bench import bench
from pgflow_cli.cli.errors import EXIT_OK
from pgflow_cli.cli.field import arena, fly, mocap
from pgflow_cli.cli.flight import replay, sim
from pgflow_cli.cli.scene import check, schema

app = typer.Typer(
    name="pgflow",
    help="3D PGFlow potential-flow guidance for drone swarms: simulate, fly, replay.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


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


for command in (check, schema, sim, replay, fly, mocap, arena, bench):
    app.command()(command)


def main() -> None:
    app()
