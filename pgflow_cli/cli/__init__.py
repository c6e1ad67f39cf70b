"""The `pgflow` command line: a thin typer shell over the library.

Commands parse options, call the library and render with rich: ``scene``
(check, schema), ``flight`` (sim, replay), ``field`` (fly, mocap, arena) and
``bench`` declare them, ``render`` prints every table and report line, and
``errors`` turns the library's refusals into one stderr line and an exit code.
Heavy modules (numpy, trimesh, matplotlib) are imported inside the commands so
that ``pgflow --help`` stays fast.
"""

from pgflow_cli.cli.app import app, main

__all__ = ["app", "main"]
