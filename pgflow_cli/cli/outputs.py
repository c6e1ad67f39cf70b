"""The files and folders a command will write, checked before it does any work.

Every command checks its outputs first (``--plot``, ``--animate``, ``--out``)
with :func:`check_outputs`, so that a bad path costs a second, not a flight:
one line on stderr naming the option and the path, exit 2, and nothing meshed,
flown or written.  A folder that does not exist yet is fine, as ``--out`` has
always been: it is created when the output is written (:func:`make_parent`),
so the check asks that the nearest existing folder above the path is a folder
this user may write in.  A plot takes what matplotlib can save, an animation
is a ``.gif`` or an ``.mp4``, and an ``.mp4`` needs ffmpeg on the PATH; an
MCAP file (``--mcap``) is a ``.mcap`` and needs the ``viz`` extra (foxglove-sdk).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pgflow_cli.cli.errors import fail

#: What an output is: a figure (matplotlib), an animation (GIF, or MP4 through ffmpeg), an MCAP file (Foxglove's
#: SDK), or a folder of log folders.
Kind = Literal["plot", "animation", "mcap", "logs"]


def animation_suffixes() -> tuple[str, ...]:
    """The animation files :func:`pgflow_cli.plots.animate_flight` writes (``.gif``, ``.mp4``)."""
    from pgflow_cli.plots import ANIMATION_SUFFIXES

    return ANIMATION_SUFFIXES


def plot_suffixes() -> tuple[str, ...]:
    """The file types matplotlib's image backend can save, as suffixes (``.png``, ``.pdf``, ``.svg``, ...)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    return tuple(f".{name}" for name in sorted(FigureCanvasAgg.get_supported_filetypes()))


def _nearest_existing(path: Path) -> Path:
    """``path`` itself, or the first of its parents that exists (the folder a missing one would be made in)."""
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _folder_problem(folder: Path) -> str | None:
    """Why files cannot be written into ``folder`` (made first if missing), or None."""
    existing = _nearest_existing(folder)
    if not existing.is_dir():
        return f"{existing} is a file, not a folder"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"{existing} is not writable"
    return None


def _ffmpeg_found() -> bool:
    import shutil   # here, not at the top: `pgflow --help` imports this module

    return shutil.which("ffmpeg") is not None


def output_problem(kind: Kind, path: Path) -> str | None:
    """Why ``path`` cannot take this ``kind`` of output, in the user's words; None when it can."""
    if kind == "logs":
        return _folder_problem(path)
    suffix = path.suffix.lower()
    if kind == "mcap":
        from pgflow_cli.export import viz_missing

        if suffix != ".mcap":
            return f"an MCAP file ends in .mcap, not {suffix or 'nothing'}"
        if (missing := viz_missing()) is not None:
            return f"an MCAP file {missing}"
    elif kind == "plot":
        known = plot_suffixes()
        if suffix not in known:
            what = f"a {suffix} file" if suffix else "a file without a suffix"
            return f"matplotlib cannot write {what}; use .png (or {', '.join(s for s in known if s != '.png')})"
    elif suffix not in animation_suffixes():
        return f"an animation is a .gif or an .mp4 file, not {suffix or 'a file without a suffix'}"
    elif suffix == ".mp4" and not _ffmpeg_found():
        return "MP4 needs ffmpeg, which is not on the PATH; install it or write a .gif"
    if path.is_dir():
        return "is a folder; give a file name"
    if path.exists() and not os.access(path, os.W_OK):
        return "exists and is not writable"
    return _folder_problem(path.parent)


def check_outputs(*outputs: tuple[str, Kind, Path | None]) -> None:
    """Refuse the first unusable output of ``(option, kind, path)`` triples (None: not asked for); exit 2.

    The line is ``OPTION PATH: PROBLEM``; nothing is created.
    """
    for option, kind, path in outputs:
        if path is None:
            continue
        try:
            problem = output_problem(kind, Path(path))
        except OSError as exc:     # a name too long for the file system, a loop of links
            problem = exc.strerror or str(exc)
        if problem is not None:
            fail(f"{option} {path}: {'cannot write the log folders there: ' if kind == 'logs' else ''}{problem}")


def make_parent(path: Path) -> Path:
    """Create the folder ``path`` will be written in (checked by :func:`check_outputs`); return ``path``."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return path
