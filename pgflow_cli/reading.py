"""One way to read every file pgflow reads: its type and size first, then its bytes or its checked text.

A scenario, a mesh file, a log folder's CSVs, JSON and ``meshes.npz``: each is
opened by :func:`read_bytes` or :func:`read_text`, or, when a library reads it
by path (trimesh, numpy), first passed through :func:`check_file`.  All three
refuse with one :class:`InputFileError` line naming the file: not a regular
file (a folder, a FIFO that would block, ``/dev/zero`` that never ends), over
the stated size limit (checked before reading, and again while reading, for a
file that grows), unreadable (permissions, a name too long for the file
system).  :func:`read_text` also refuses text that is not UTF-8, holds a
control character or a lone surrogate.  This module imports nothing of ours.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

_NON_PRINTABLE = re.compile("[^\t\n\r\x20-\x7e\x85\xa0-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]")


class InputFileError(ValueError):
    """A file cannot be read as the input it should be; ``str(error)`` is one line starting with the path."""

    def __init__(self, message: str, *, path: Path, line: int | None = None):
        super().__init__(message)
        self.path = path
        self.line = line


SHOWN_PATH_CHARS = 160
"""A path longer than this is shown with its middle cut out, so that the reason after it stays on the line."""


def shown(path: Path) -> str:
    """``path`` as a message shows it: whole, or its first and last parts around an ellipsis."""
    text = str(path)
    if len(text) <= SHOWN_PATH_CHARS:
        return text
    half = (SHOWN_PATH_CHARS - 3) // 2
    return f"{text[:half]}...{text[-half:]}"


def size_text(size: int) -> str:
    """A byte count as people write a limit: ``1 MiB``, ``64 MiB``, ``512 KiB``, ``900 bytes``."""
    for unit, factor in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if size >= factor and size % factor == 0:
            return f"{size // factor} {unit}"
    return f"{size:,} bytes"


def check_file(path: Path, limit: int, what: str) -> int:
    """The size of ``path``, a regular file of at most ``limit`` bytes; :class:`InputFileError` otherwise.

    ``what`` names the kind of file in the message ("a scenario file", "meta.json").
    """
    try:
        info = path.stat()
    except OSError as exc:
        raise InputFileError(f"{shown(path)}: cannot read it: {exc.strerror or exc}", path=path) from None
    except ValueError:   # a NUL in the name: no file system has such a file
        raise InputFileError(f"{shown(path)!r}: not a file name (it holds a NUL character)", path=path) from None
    if stat.S_ISDIR(info.st_mode):
        raise InputFileError(f"{shown(path)}: is a folder, not {what}", path=path)
    if not stat.S_ISREG(info.st_mode):
        raise InputFileError(f"{shown(path)}: not a regular file; {what} must be one", path=path)
    if info.st_size > limit:
        raise InputFileError(f"{shown(path)}: {info.st_size:,} bytes, over the {size_text(limit)} limit of {what}", path=path)
    return info.st_size


def read_bytes(path: Path, limit: int, what: str) -> bytes:
    """The bytes of ``path`` (see :func:`check_file`); never more than ``limit`` + 1 are read."""
    check_file(path, limit, what)
    try:
        # O_NONBLOCK: a file swapped for a FIFO after the check must not block the open
        descriptor = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
        with os.fdopen(descriptor, "rb") as file:
            if not stat.S_ISREG(os.fstat(file.fileno()).st_mode):
                raise InputFileError(f"{shown(path)}: not a regular file; {what} must be one", path=path)
            data = file.read(limit + 1)
    except OSError as exc:
        raise InputFileError(f"{shown(path)}: cannot read it: {exc.strerror or exc}", path=path) from None
    if len(data) > limit:
        raise InputFileError(f"{shown(path)}: larger than the {size_text(limit)} limit of {what}", path=path)
    return data


def read_text(path: Path, limit: int, what: str) -> str:
    """The UTF-8 text of ``path`` with universal newlines: no control characters, no lone surrogates."""
    raw = read_bytes(path, limit, what)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputFileError(f"{shown(path)}: not UTF-8 text (byte {exc.start})", path=path) from None
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    bad = _NON_PRINTABLE.search(text)
    if bad is not None:
        line = text.count("\n", 0, bad.start()) + 1
        column = bad.start() - (text.rfind("\n", 0, bad.start()) + 1) + 1
        raise InputFileError(f"{shown(path)}:{line}: control character U+{ord(bad.group()):04X} (column {column}); "
                             f"{what} is plain text", path=path, line=line)
    return text
