"""Flights for the tools of the field: MCAP files and a live Foxglove view (the optional ``viz`` extra).

- :mod:`~pgflow_cli.export.metrics`: the numeric channels and the scene's little geometry (numpy only);
- :mod:`~pgflow_cli.export.publish`: the Foxglove channels of a flight and the publisher that fills them;
- :mod:`~pgflow_cli.export.mcap`: one MCAP file per flight, from its log folder.

Only :mod:`~pgflow_cli.export.metrics` works without ``foxglove-sdk``;
:func:`viz_missing` says how to install it.
"""

from __future__ import annotations

import importlib.util

#: how to get the optional dependencies of this package
VIZ_INSTALL = "pip install 'pgflow-cli[viz]' (or, from the repository, pip install -e '.[viz]')"


def viz_missing() -> str | None:
    """Why an MCAP file or a live view cannot be made here (foxglove-sdk not installed), or None."""
    try:
        found = importlib.util.find_spec("foxglove") is not None
    except (ImportError, ValueError):   # a module that hides it (sys.modules entry None) or a broken one
        found = False
    return None if found else f"needs the Foxglove SDK, which is not installed: {VIZ_INSTALL}"
