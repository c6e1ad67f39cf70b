"""The installed CLI: version and help, through the real entry points."""

import subprocess
import sys

from pgflow_cli import __version__


def test_version_through_python_dash_m():
    out = subprocess.run([sys.executable, "-m", "pgflow_cli", "--version"],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == f"pgflow {__version__}"


def test_help_lists_no_placeholder_commands():
    out = subprocess.run([sys.executable, "-m", "pgflow_cli", "--help"],
                         capture_output=True, text=True, check=True)
    assert "Usage" in out.stdout
    assert "not implemented" not in out.stdout.lower()
