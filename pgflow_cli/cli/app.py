"""The `pgflow` typer app: the root options and the commands, in the order ``--help`` lists them."""

from __future__ import annotations

from typing import Optional

import typer
from typer.core import TyperArgument, TyperCommand, TyperGroup

from pgflow_cli import __version__
from pgflow_cli.cli.bench import bench
from pgflow_cli.cli.errors import EXIT_OK, guarded
from pgflow_cli.cli.field import arena, fly, mocap
from pgflow_cli.cli.flight import replay, sim
from pgflow_cli.cli.scene import check, schema
from pgflow_cli.cli.sweep import sweep

#: Every command, and the app itself, answers -h as well as --help.
CONTEXT = {"help_option_names": ["-h", "--help"]}


def _unwrapped(text: str | None) -> str | None:
    """Help text with each paragraph on one line, so that rich wraps it to the terminal and not at the source's breaks."""
    if text is None:
        return None
    return "\n\n".join(" ".join(line.strip() for line in paragraph.splitlines() if line.strip())
                       for paragraph in text.strip().split("\n\n"))


def _plain_flags(params: list) -> list:
    """The parameters with their flags' ``<bool>`` type label blanked: a flag takes no value."""
    for param in params:
        if getattr(param, "is_flag", False) and param.metavar is None:
            param.metavar = ""
    return params


class Command(TyperCommand):
    """A pgflow command: help reflowed, flags without a type label, arguments as ``SCENARIO`` / ``[SCENARIO]`` in usage."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.help = _unwrapped(self.help)

    def get_params(self, ctx):
        return _plain_flags(super().get_params(ctx))

    def collect_usage_pieces(self, ctx) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        for param in self.get_params(ctx):
            if isinstance(param, TyperArgument):
                name = param.display_name_raw + ("..." if param.nargs != 1 else "")
                pieces.append(name if param.required else f"[{name}]")
            else:
                pieces.extend(param.get_usage_pieces(ctx))
        return pieces


class Group(TyperGroup):
    """The pgflow app: like :class:`Command`, its own --version and --help without a type label."""

    def get_params(self, ctx):
        return _plain_flags(super().get_params(ctx))


app = typer.Typer(
    name="pgflow",
    cls=Group,
    help="3D PGFlow potential-flow guidance for drone swarms: simulate, fly, replay.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings=CONTEXT,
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


for command in (check, schema, sim, replay, sweep, fly, mocap, arena, bench):
    app.command(cls=Command, context_settings=CONTEXT)(command)


def main() -> None:
    guarded(app)
