"""On-disk cache of expensive, deterministic build results (the guidance solver of a scene).

Building a scene's solver (the panel matrix's blocks and their tree
factorization, or the dense inverse) takes up to seconds; the result is fully determined by the building
triangles and a few config values. :func:`cached` stores it under

    cache_dir() / kind / key.npz

so the next ``pgflow sim``, ``fly`` or ``replay`` of the same scene starts in
milliseconds. ``key`` is normally a :func:`digest` of everything the build
depends on; the digest always mixes in this cache's format version, the
pgflow, numpy and Python versions, so an upgrade never reads an old entry;
:func:`source_digest` digests the source of the packages a build runs, so
an edit of that code never reads an entry its old code built.

The folder is :func:`cache_dir`: ``$PGFLOW_CACHE_DIR`` if set (an empty value
or ``off`` turns caching off), else ``$XDG_CACHE_HOME/pgflow``, else
``~/.cache/pgflow``. Delete it at any time; entries are rebuilt on demand.

Entries hold numbers, never code: an ``.npz`` file (read with
``allow_pickle=False``) of the object's arrays and a JSON layout of
everything else (numbers, strings, tuples, lists, dicts, and objects of
pgflow's own classes as their attributes, rebuilt without calling any code
the file names: :mod:`pgflow_cli.cache_layout`).  A folder (the cache's or a
kind's) or an entry that is not owned by this user or that others may
write is refused with a warning, and the run goes on without the cache.

The cache is best effort and never fails a run: an unreadable entry
(truncated, corrupt, from another format) is logged and rebuilt, a failed
write (read-only folder, full disk) is logged and the built object is still
returned. Writes are atomic (a temporary file in the same folder, then
:func:`os.replace`), so concurrent runs never read a half-written entry. Each
kind's folder is kept under :data:`MAX_KIND_BYTES` by deleting its least
recently used entries (a hit refreshes an entry's modification time).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import stat
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Callable, TypeVar

import numpy as np

import pgflow_cli
from pgflow_cli.cache_layout import LayoutError, from_layout, to_layout

log = logging.getLogger(__name__)

T = TypeVar("T")

# bump when the entry layout or the digest encoding changes: old entries are then never read
FORMAT_VERSION = 2
# a 1154-panel city scene's coupled solver is 36 MiB: this keeps a dozen such scenes
MAX_KIND_BYTES = 512 * 2**20
# a write takes well under a second; a temporary file older than this is from a killed run
STALE_TEMP_S = 3600.0

ENV_VAR = "PGFLOW_CACHE_DIR"
_OFF_VALUES = ("", "off")
_SUFFIX = ".npz"
# the member of an entry that holds its layout (JSON, as uint8), beside the arrays a0, a1, ...
_LAYOUT = "layout"
# entries of format 1 were pickles: never read, deleted when their folder is tidied
_OLD_SUFFIX = ".pickle"
_TEMP_SUFFIX = ".tmp"
# kinds and keys become file names: no separators, no hidden or relative names
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


def cache_dir() -> Path | None:
    """The cache folder (not created here), or None when caching is off.

    ``$PGFLOW_CACHE_DIR`` if set (``""`` or ``off``, in any case: None), else
    ``$XDG_CACHE_HOME/pgflow`` if that is set to an absolute path, else
    ``~/.cache/pgflow`` (None if there is no home folder).
    """
    value = os.environ.get(ENV_VAR)
    if value is not None:
        return None if value.strip().lower() in _OFF_VALUES else Path(value).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    # the XDG base-directory spec ignores a relative value
    if xdg and os.path.isabs(xdg):
        return Path(xdg) / "pgflow"
    try:
        return Path.home() / ".cache" / "pgflow"
    except RuntimeError:
        return None


def digest(*parts: object) -> str:
    """SHA-256 hex digest (64 characters) of ``parts``, for use as a :func:`cached` key.

    parts : each bytes (or bytearray, memoryview), str, int, float, bool,
        None, a numpy scalar (hashed as the Python scalar of the same value),
        a numpy array (its dtype, shape and values all count: the same bytes
        in another shape or dtype give another digest; a non-contiguous
        array digests as its contiguous copy), or a tuple or list of these
        (tuples and lists of the same items digest alike).

    Every part is type-tagged and length-prefixed, so ``("ab", "c")`` and
    ``("a", "bc")``, ``1`` and ``True``, ``"x"`` and ``b"x"`` all differ, and
    so does any reordering. The format version, the pgflow, numpy and
    Python versions are always mixed in. Raises TypeError for any other type
    (dicts, sets, arbitrary objects, object or structured arrays).
    """
    h = hashlib.sha256()
    _feed(h, ("pgflow-cache", FORMAT_VERSION, pgflow_cli.__version__, np.__version__,
              sys.implementation.cache_tag, sys.version))
    _feed(h, parts)
    return h.hexdigest()


def source_digest(*folders: Path) -> str:
    """A :func:`digest` of the Python source under ``folders``: every ``.py`` file in them, at any depth.

    Each file counts by its path relative to its folder's parent (``flow/kernel.py``) and its bytes, in
    sorted order: an edit, a new, removed or renamed file, or code moved between files, gives another digest.
    """
    files = []
    for folder in folders:
        folder = Path(folder)
        files += [(path.relative_to(folder.parent).as_posix(), path.read_bytes()) for path in folder.rglob("*.py")]
    return digest(sorted(files))


def _feed(h: "hashlib._Hash", part: object) -> None:
    """Add one tagged, length-prefixed part to the running hash ``h``."""
    if isinstance(part, np.generic) and not isinstance(part, (np.void, np.object_)):
        part = part.item()
    if isinstance(part, (tuple, list)):
        _chunk(h, b"l", len(part).to_bytes(8, "little"))
        for item in part:
            _feed(h, item)
    elif isinstance(part, np.ndarray):
        if part.dtype.hasobject or part.dtype.fields is not None:
            raise TypeError(f"digest: cannot hash an array of dtype {part.dtype}")
        _chunk(h, b"a", f"{part.dtype.str}{part.shape}".encode())
        _chunk(h, b"d", np.ascontiguousarray(part).reshape(-1).view(np.uint8))
    elif part is None:
        _chunk(h, b"n", b"")
    elif isinstance(part, bool):
        _chunk(h, b"b", b"1" if part else b"0")
    elif isinstance(part, int):
        _chunk(h, b"i", str(part).encode())
    elif isinstance(part, float):
        # hex is exact: every distinct float (and -0.0 from 0.0) hashes differently
        _chunk(h, b"f", part.hex().encode())
    elif isinstance(part, str):
        _chunk(h, b"s", part.encode("utf-8", "surrogatepass"))
    elif isinstance(part, (bytes, bytearray, memoryview)):
        _chunk(h, b"y", bytes(part))
    else:
        raise TypeError(f"digest: cannot hash a {type(part).__name__}")


def _chunk(h: "hashlib._Hash", tag: bytes, payload: "bytes | np.ndarray") -> None:
    """One tag byte, the payload's length (8 bytes, little-endian), then the payload."""
    h.update(tag + len(payload).to_bytes(8, "little"))
    h.update(payload)


def cached(kind: str, key: str, build: Callable[[], T]) -> T:
    """The object stored under ``cache_dir()/kind/key.npz``, or ``build()`` stored there.

    kind : the folder of one sort of object (``"guidance"``); each kind has
        its own size bound
    key : the entry's name, normally a :func:`digest` of all the build's inputs
    build : makes the object when there is no readable entry; it is stored when
        :func:`~pgflow_cli.cache_layout.to_layout` can lay it out (else returned, not stored)

    A hit refreshes the entry's modification time (least recently used
    entries are evicted first). With caching off (:func:`cache_dir` None)
    this is just ``build()``, and so it is when the cache folder or the
    kind's folder is not this user's own or others may write it (warned).
    Raises ValueError if kind or key is not a plain file name (letters,
    digits, ``_ . -``, not starting with ``.``).
    """
    for label, name in (("kind", kind), ("key", key)):
        if not _NAME.fullmatch(name):
            raise ValueError(f"cache {label} must be a plain file name, got {name!r}")
    root = cache_dir()
    if root is None:
        return build()
    folder = root / kind
    path = folder / f"{key}{_SUFFIX}"
    for place in (root, folder):
        doubt = untrusted(place)
        if doubt:
            log.warning("cache: not using %s: %s", place, doubt)
            return build()
    found, obj = _load(path)
    if found:
        log.debug("cache hit: %s", path)
        return obj
    obj = build()
    try:
        if not root.exists():
            root.mkdir(parents=True, mode=0o700)
        folder.mkdir(mode=0o700, exist_ok=True)
        _store(path, obj)
    except Exception as exc:
        log.warning("cache: cannot write %s (%s: %s); continuing without caching it",
                    path, type(exc).__name__, exc)
        return obj
    log.debug("cache stored: %s", path)
    _evict(folder, keep=path)
    return obj


def untrusted(path: Path) -> str:
    """Why ``path`` may not hold cache entries ("" when it may, or when it does not exist yet).

    On POSIX it must be this user's own and writable by no one else (group or others); elsewhere
    the platform's own folder permissions are left to decide.
    """
    if os.name != "posix":
        return ""
    try:
        info = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):   # not there yet (writing it will say what stops it)
        return ""
    except OSError as exc:
        return f"cannot check it ({exc})"
    if info.st_uid != os.geteuid():
        return f"owned by uid {info.st_uid}, not by this user (uid {os.geteuid()})"
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"others may write it (mode {stat.filemode(info.st_mode)})"
    return ""


def _load(path: Path) -> tuple[bool, object]:
    """(True, the stored object) if ``path`` is a readable entry, else (False, None).

    A missing file is a plain miss; anything else that stops the read is
    logged as a warning (the entry is then rebuilt and overwritten).
    """
    if not path.exists():
        return False, None
    doubt = untrusted(path)
    if doubt:
        log.warning("cache: not reading %s: %s; rebuilding", path, doubt)
        return False, None
    try:
        with np.load(path, allow_pickle=False) as entry:
            arrays = {name: entry[name] for name in entry.files}
        layout = json.loads(arrays.pop(_LAYOUT).tobytes().decode("utf-8"))
        if not isinstance(layout, dict) or layout.get("format") != FORMAT_VERSION:
            raise LayoutError(f"not an entry of format {FORMAT_VERSION}")
        obj = from_layout(layout.get("object"), arrays)
    except FileNotFoundError:
        return False, None
    except OSError as exc:
        log.warning("cache: cannot read %s (%s); rebuilding", path, exc)
        return False, None
    except (ValueError, KeyError, zipfile.BadZipFile, EOFError, RecursionError, UnicodeError) as exc:
        # a damaged zip, a pickled member (refused), bad JSON, a layout naming what it may not
        log.warning("cache: %s is not a readable entry (%s: %s); rebuilding", path, type(exc).__name__, exc)
        return False, None
    with contextlib.suppress(OSError):
        os.utime(path)
    return True, obj


def _store(path: Path, obj: object) -> None:
    """Write ``obj`` to ``path`` atomically: a temporary file in the same folder, then os.replace."""
    arrays: list[np.ndarray] = []
    layout = {"format": FORMAT_VERSION, "object": to_layout(obj, arrays)}
    members = {f"a{k}": array for k, array in enumerate(arrays)}
    members[_LAYOUT] = np.frombuffer(json.dumps(layout, separators=(",", ":")).encode("utf-8"), dtype=np.uint8)
    fd, temp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=_TEMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as file:
            np.savez(file, **members)   # to_layout lets no object array through: nothing is pickled
        os.replace(temp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(temp)
        raise


def _evict(folder: Path, keep: Path) -> None:
    """Delete the oldest entries of ``folder`` until it holds at most MAX_KIND_BYTES.

    ``keep`` (the entry just written) is never deleted, so the folder may
    exceed the bound by that one entry. Temporary files older than
    STALE_TEMP_S (left by killed runs) and entries of format 1 (pickles,
    never read) are deleted too. Entries that another
    run deletes meanwhile are skipped.
    """
    now = time.time()
    entries = []
    try:
        with os.scandir(folder) as it:
            for item in it:
                with contextlib.suppress(OSError):
                    if not item.is_file(follow_symlinks=False):
                        continue
                    info = item.stat(follow_symlinks=False)
                    if item.name.endswith(_SUFFIX):
                        entries.append((info.st_mtime, info.st_size, Path(item.path)))
                    elif item.name.endswith(_TEMP_SUFFIX) and now - info.st_mtime > STALE_TEMP_S:
                        os.unlink(item.path)
                    elif item.name.endswith(_OLD_SUFFIX):
                        os.unlink(item.path)
    except OSError as exc:
        log.warning("cache: cannot list %s (%s); not evicting", folder, exc)
        return
    total = sum(size for _, size, _ in entries)
    for _, size, path in sorted(entries, key=lambda entry: entry[0]):
        if total <= MAX_KIND_BYTES:
            break
        if path == keep:
            continue
        try:
            path.unlink()
        except FileNotFoundError:
            pass
        except OSError as exc:
            log.warning("cache: cannot evict %s (%s)", path, exc)
            continue
        total -= size
        log.debug("cache evicted: %s (%d bytes)", path, size)
