"""The `pgflow` command line: a thin typer shell over the library.

Commands parse options, call the library and render with rich.  Heavy modules
(numpy, trimesh, matplotlib) are imported inside the commands so that
``pgflow --help`` stays fast.
"""

from __future__ import annotations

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


def main() -> None:
    app()
