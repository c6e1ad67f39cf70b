"""The installed CLI: version and help through the real entry points; the one refusal-to-exit mapping."""

import subprocess
import sys

import pytest
import typer

from pgflow_cli import __version__
from pgflow_cli.cli.errors import EXIT_BAD_INPUT, EXIT_FLIGHT_FAILED, exit_on


def test_version_through_python_dash_m():
    out = subprocess.run([sys.executable, "-m", "pgflow_cli", "--version"],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == f"pgflow {__version__}"


def test_help_lists_no_placeholder_commands():
    out = subprocess.run([sys.executable, "-m", "pgflow_cli", "--help"],
                         capture_output=True, text=True, check=True)
    assert "Usage" in out.stdout
    assert "not implemented" not in out.stdout.lower()


def test_exit_on_prints_one_line_and_the_inner_block_answers_first(capsys):
    with pytest.raises(typer.Exit) as exited:
        with exit_on(OSError, "out: cannot write: ", " (full?)"):
            raise FileNotFoundError(2, "No such file or directory", "out/x")
    assert exited.value.exit_code == EXIT_BAD_INPUT
    assert capsys.readouterr().err == "out: cannot write: No such file or directory (full?)\n"

    class Refused(ValueError):
        pass

    with pytest.raises(typer.Exit) as exited:
        with exit_on(ValueError, "guidance: ", code=EXIT_FLIGHT_FAILED), exit_on(Refused, "file:3: "):
            raise Refused("bad key")
    assert exited.value.exit_code == EXIT_BAD_INPUT            # the inner block's code, not the outer's
    assert capsys.readouterr().err == "file:3: bad key\n"

    with pytest.raises(typer.Exit) as exited:                  # an exit passes through a catch-all block
        with exit_on(Exception, "aborted: "):
            raise typer.Exit(0)
    assert exited.value.exit_code == 0 and capsys.readouterr().err == ""
