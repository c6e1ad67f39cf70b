"""Reading a log folder back, whatever happened to it: every file sized and typed first, damage skipped or named."""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import zlib
from pathlib import Path

import numpy as np

from pgflow_cli.logs.records import (LOG_COLUMNS, MAX_LOG_BYTES, MAX_MESHES_BYTES, MAX_META_BYTES, SCHEMA_VERSION,
                                     STATE_CODES, FlightLog, FlightSetup, LogError, MeshRecord)
from pgflow_cli.loop import Event
from pgflow_cli.missions import MissionConfig
from pgflow_cli.reading import InputFileError, check_file, read_bytes, read_text

log = logging.getLogger(__name__)

# at most this many line numbers are listed in a warning about skipped rows
_LISTED_LINES = 5

def read_meta(folder: Path) -> dict:
    path = Path(folder) / "meta.json"
    try:
        meta = json.loads(read_text(path, MAX_META_BYTES, "meta.json"))
    except InputFileError as exc:
        raise LogError(str(exc)) from None
    except RecursionError:
        raise LogError(f"{path}: not valid JSON: nested too deep") from None
    except ValueError as exc:
        raise LogError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(meta, dict) or meta.get("schema_version") != SCHEMA_VERSION:
        raise LogError(f"{path}: not a pgflow log of schema version {SCHEMA_VERSION}")
    return meta


def read_setup(folder: Path) -> FlightSetup:
    """The flight set-up stored in ``folder/meta.json``."""
    meta = read_meta(folder)
    try:
        drones = meta["drones"]
        mission = MissionConfig(**meta["mission"])
        setup = FlightSetup(
            names=tuple(str(d["name"]) for d in drones),
            radii=np.array([float(d["radius"]) for d in drones]),
            goals=tuple(tuple(tuple(float(v) for v in g) for g in d["goals"]) for d in drones),
            follow=tuple(d["follow"] for d in drones),
            starts=np.array([[float(v) for v in d["start"]] for d in drones]).reshape(-1, 3),
            bounds=np.array(meta["bounds"], dtype=float).reshape(2, 3),
            rate_hz=float(meta["rate_hz"]),
            mission=mission,
            seed=meta.get("seed"),
            source=str(meta.get("source", "")),
        )
        problem = _setup_problem(setup)
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        problem = str(exc)
    if problem:
        raise LogError(f"{Path(folder) / 'meta.json'}: missing or invalid flight set-up ({problem[:200]})")
    return setup


def _setup_problem(setup: FlightSetup) -> str:
    """What makes a set-up unusable (the report divides by the rate, indexes drones by name), or ""."""
    n = len(setup.names)
    if n == 0 or len(set(setup.names)) != n:
        return "drone names missing or repeated"
    if len(setup.starts) != n or len(setup.goals) != n or len(setup.follow) != n:
        return "drone entries of different lengths"
    numbers = np.concatenate([setup.radii, setup.starts.ravel(), setup.bounds.ravel(),
                              [value for goals in setup.goals for goal in goals for value in goal]])
    if not np.isfinite(numbers).all():
        return "a number that is not finite"
    if not (setup.radii > 0).all() or not (setup.bounds[0] < setup.bounds[1]).all():
        return "a radius or the arena bounds out of range"
    if not 1.0 <= setup.rate_hz <= 1000.0:
        return f"rate_hz {setup.rate_hz:g} out of range"
    return ""


def read_meshes(folder: Path) -> tuple[MeshRecord, ...]:
    """The building meshes stored in ``folder/meshes.npz``: each (v, 3) finite vertices, (f, 3) faces indexing them.

    The archive's members are sized from its directory before anything is decompressed (a zip bomb is refused).
    """
    import zipfile

    path = Path(folder) / "meshes.npz"
    try:
        check_file(path, MAX_MESHES_BYTES, "meshes.npz")
        with zipfile.ZipFile(path) as archive:
            unpacked = sum(info.file_size for info in archive.infolist())
            if unpacked > MAX_MESHES_BYTES:
                raise ValueError(f"its arrays unpack to {unpacked:,} bytes, over the {MAX_MESHES_BYTES >> 20} MiB "
                                 "limit")
            for info in archive.infolist():
                _check_array_header(archive, info)
        with np.load(path, allow_pickle=False) as data:
            names = [str(n) for n in data["names"]]
            records = tuple(MeshRecord(name, data[f"vertices_{i}"], data[f"faces_{i}"]) for i, name in enumerate(names))
    except InputFileError as exc:
        raise LogError(str(exc)) from None
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise LogError(f"{path}: cannot read the building meshes ({str(exc)[:200] or type(exc).__name__})") from None
    for record in records:
        v, f = record.vertices, record.faces
        if not (v.ndim == 2 and v.shape[1] == 3 and v.dtype.kind == "f" and np.isfinite(v).all()
                and f.ndim == 2 and f.shape[1] == 3 and f.dtype.kind in "iu" and len(f) > 0
                and f.min() >= 0 and f.max() < len(v)):
            raise LogError(f"{path}: building {record.name[:64]!r}: not a triangle mesh "
                           f"(vertices {v.shape} {v.dtype}, faces {f.shape} {f.dtype})")
    return records


def _check_array_header(archive, info) -> None:
    """Refuse an array whose .npy header claims more bytes than its member holds (numpy would allocate them)."""
    with archive.open(info) as member:
        version = np.lib.format.read_magic(member)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(member)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(member)
    claimed = math.prod(shape) * dtype.itemsize
    if claimed > info.file_size:
        raise ValueError(f"{info.filename} claims {claimed:,} bytes of data in a {info.file_size:,}-byte member")


def _parse_row(fields: list[str], drone_index: dict[str, int]):
    if len(fields) != len(LOG_COLUMNS):
        raise ValueError("wrong number of fields")
    floats = [float(v) for v in fields[3:15]]
    age = float(fields[17])
    t = float(fields[1])
    if not all(math.isfinite(v) for v in (*floats, age, t)):
        raise ValueError("non-finite value")
    tick, goal_index = int(fields[0]), int(fields[16])
    if not (0 <= tick < 2**62 and 0 <= goal_index < 2**31):
        raise ValueError("tick or goal index out of range")
    return (tick, t, drone_index[fields[2]], floats, STATE_CODES[fields[15]], goal_index, age)


def _line_list(lines: list[int]) -> str:
    shown = ", ".join(str(n) for n in lines[:_LISTED_LINES])
    return shown + (", ..." if len(lines) > _LISTED_LINES else "")


def read_log(path: str | Path) -> FlightLog:
    """Read ``log.csv`` (or a log folder) with its set-up; tolerate damage.

    Rows that do not parse, a last line cut mid-way and ticks that lack a
    drone are skipped and described in ``warnings``.  Raises :class:`LogError`
    when the file is missing or is not a pgflow log at all.
    """
    given = path = Path(path)
    if path.is_dir():
        path = path / "log.csv"
        if not path.is_file():
            raise LogError(f"{given}: not a log.csv or a log folder (no log.csv in it)")
    if not path.is_file():
        raise LogError(f"{path}: no such log file")
    folder = path.parent
    meta = folder / "meta.json"
    if not meta.exists() and not meta.is_symlink():   # a scenario, a plot, any other file: do not blame a meta.json
        raise LogError(f"{given}: not a log.csv or a log folder (no meta.json beside it)")
    setup = read_setup(folder)
    try:
        text = read_bytes(path, MAX_LOG_BYTES, "log.csv").decode("utf-8", errors="replace")
    except InputFileError as exc:
        raise LogError(str(exc)) from None
    lines = text.split("\n")
    warnings: list[str] = []
    if lines and lines[-1] == "":
        lines.pop()
    elif lines:
        warnings.append(f"{path.name}: line {len(lines)} is cut short (no line end); skipped it")
        lines.pop()
    if not lines or lines[0].rstrip("\r").split(",") != list(LOG_COLUMNS):
        raise LogError(f"{path}: not a pgflow log (expected the header {','.join(LOG_COLUMNS)})")

    drone_index = {name: i for i, name in enumerate(setup.names)}
    bad_lines: list[int] = []
    ticks: dict[int, dict] = {}
    for number, line in enumerate(lines[1:], start=2):
        line = line.rstrip("\r")
        if not line:
            continue
        try:
            fields = line.split(",") if '"' not in line else next(csv.reader(io.StringIO(line)))
            row = _parse_row(fields, drone_index)
        except (ValueError, KeyError, csv.Error, StopIteration):
            bad_lines.append(number)
            continue
        entry = ticks.setdefault(row[0], {"t": row[1], "rows": {}, "conflict": False})
        if row[2] in entry["rows"] or row[1] != entry["t"]:
            entry["conflict"] = True
        entry["rows"][row[2]] = row
    if bad_lines:
        warnings.append(f"{path.name}: skipped {len(bad_lines)} unreadable row(s) (line {_line_list(bad_lines)})")

    n = len(setup.names)
    complete = sorted(k for k, e in ticks.items() if len(e["rows"]) == n and not e["conflict"])
    dropped = sorted(set(ticks) - set(complete))
    if dropped:
        warnings.append(f"{path.name}: dropped {len(dropped)} incomplete or conflicting tick(s) "
                        f"(tick {_line_list(dropped)})")
    for message in warnings:
        log.info(message)  # returned to the caller too, which shows them

    count = len(complete)
    floats = np.empty((count, n, 12))
    states = np.empty((count, n), dtype=np.int8)
    goal_index = np.empty((count, n), dtype=int)
    ages = np.empty((count, n))
    times = np.empty(count)
    for k, tick in enumerate(complete):
        entry = ticks[tick]
        times[k] = entry["t"]
        for i, row in entry["rows"].items():
            floats[k, i] = row[3]
            states[k, i] = row[4]
            goal_index[k, i] = row[5]
            ages[k, i] = row[6]
    return FlightLog(folder, setup, np.array(complete, dtype=int), times,
                     floats[..., 0:3], floats[..., 3:6], floats[..., 6:9], floats[..., 9:12],
                     states, goal_index, ages, tuple(warnings))


def read_events(folder: Path) -> tuple[Event, ...]:
    """The events of ``folder/events.csv`` (unreadable rows are skipped; no file: none)."""
    path = Path(folder) / "events.csv"
    try:
        text = read_bytes(path, MAX_LOG_BYTES, "events.csv").decode("utf-8", errors="replace")
    except InputFileError:
        return ()
    events = []
    # the header is line 1; the last piece is empty or a line cut short
    for line in text.split("\n")[1:-1]:
        try:
            t, tick, kind, drones, detail = next(csv.reader(io.StringIO(line.rstrip("\r"))))
            events.append(Event(float(t), int(tick), kind, tuple(d for d in drones.split(";") if d), detail))
        except (ValueError, csv.Error, StopIteration):
            continue
    return tuple(events)
