"""Flight logs: the folder ``DIR/<UTC time>-<name>/`` written by ``sim`` and ``fly``.

Files in a log folder:

``log.csv``
    One row per drone per tick, columns :data:`LOG_COLUMNS`.  Floats are
    written as Python's shortest round-trip repr, so reading a log gives back
    exactly the float64 values the loop used (``replay --resimulate`` relies
    on it) and the same run always gives the same bytes.  Written through to
    the operating system at every tick (:class:`LogWriter` has the policy).
``events.csv``
    :data:`EVENT_COLUMNS`: goals reached, landings, collisions, geofence
    breaches, overruns, safety responses.  Flushed as written.
``ticks.csv``
    :data:`TICK_COLUMNS`: wall-clock timing of each tick (not deterministic,
    which is why it is not in ``log.csv``).  Written through every tick.
``scenario.yaml``
    The resolved scenario, every default written out; mesh files are copied
    to ``meshes/`` and the scenario points at the copies.
``meshes.npz``
    The building meshes as flown (``names``, ``vertices_<i>``, ``faces_<i>``).
``meta.json``
    Schema version, pgflow version, scenario hash, seed, rate, frame
    convention, start time, command line, and the flight set-up that the
    report needs (drones, radii, goals, arena bounds, mission rules).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import math
import shutil
from dataclasses import dataclass
from functools import cached_property
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from pgflow_cli import __version__
from pgflow_cli.loop import STATE_NAMES, Event, TickRecord
from pgflow_cli.missions import MissionConfig

if TYPE_CHECKING:
    import trimesh

    from pgflow_cli.scenario.models import Scenario

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
FRAME = "ENU metres, z up"
LOG_COLUMNS = ("tick", "t", "drone", "x", "y", "z", "vx", "vy", "vz", "cmd_vx", "cmd_vy", "cmd_vz",
               "goal_x", "goal_y", "goal_z", "state", "goal_index", "mocap_age")
EVENT_COLUMNS = ("t", "tick", "kind", "drones", "detail")
TICK_COLUMNS = ("tick", "t", "loop_ms", "guidance_ms", "late_ms")
_STATE_CODES = {name: code for code, name in enumerate(STATE_NAMES)}
# at most this many line numbers are listed in a warning about skipped rows
_LISTED_LINES = 5


class LogError(Exception):
    """A log folder cannot be read at all (missing file, not a pgflow log)."""


@dataclass(frozen=True)
class MeshRecord:
    """One building as flown: a name and its triangle mesh (world ENU metres)."""

    name: str
    vertices: np.ndarray  # (v, 3) float
    faces: np.ndarray     # (f, 3) int

    @cached_property
    def mesh(self) -> "trimesh.Trimesh":
        """The mesh as a trimesh, as drawn and measured (not re-processed)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.name.split(" + "))


def mesh_records(meshes: Sequence) -> tuple[MeshRecord, ...]:
    """Records of :class:`pgflow_cli.geometry.BuildingMesh` es, to store with :func:`start_log`."""
    return tuple(MeshRecord(" + ".join(m.names), np.asarray(m.mesh.vertices), np.asarray(m.mesh.faces))
                 for m in meshes)


@dataclass(frozen=True)
class FlightSetup:
    """What the report needs to know about a flight, from ``meta.json``."""

    names: tuple[str, ...]
    radii: np.ndarray                         # (N,) m
    goals: tuple[tuple[tuple[float, float, float], ...], ...]
    follow: tuple[str | None, ...]
    starts: np.ndarray                        # (N, 3) m
    bounds: np.ndarray                        # (2, 3) m
    rate_hz: float
    mission: MissionConfig
    seed: int | None
    source: str                               # "sim" or "fly"


@dataclass(frozen=True)
class FlightLog:
    """A log read back: T complete ticks of N drones (arrays indexed [tick, drone])."""

    folder: Path
    setup: FlightSetup
    tick: np.ndarray        # (T,) int
    t: np.ndarray           # (T,) s
    positions: np.ndarray   # (T, N, 3) m
    velocities: np.ndarray  # (T, N, 3) m/s
    commands: np.ndarray    # (T, N, 3) m/s
    goals: np.ndarray       # (T, N, 3) m
    states: np.ndarray      # (T, N) State codes
    goal_index: np.ndarray  # (T, N) goals reached so far
    ages: np.ndarray        # (T, N) s
    warnings: tuple[str, ...]


# --------------------------------------------------------------------- writing

def new_log_dir(out_dir: str | Path, name: str, now: datetime | None = None) -> Path:
    """Create and return ``out_dir/<UTC time>-<name>/``, with a ``-2``, ``-3``... suffix if it exists."""
    now = now or datetime.now(timezone.utc)
    stem = f"{now.astimezone(timezone.utc):%Y%m%dT%H%M%SZ}-{name.replace(' ', '_')}"
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for suffix in range(1, 10_000):
        folder = out_dir / (stem if suffix == 1 else f"{stem}-{suffix}")
        try:
            folder.mkdir()
        except FileExistsError:
            continue
        return folder
    raise LogError(f"{out_dir}: too many log folders named {stem}")


def _resolved_scenario(scenario: "Scenario", folder: Path) -> tuple[str, list[Path]]:
    """The scenario as YAML text with mesh files copied into ``folder/meshes/``; also the copies."""
    import yaml

    data = scenario.model_dump(mode="json")
    copies: list[Path] = []
    for building, entry in zip(scenario.buildings, data.get("buildings", [])):
        if entry.get("shape") == "mesh":
            source = Path(scenario.base_dir) / building.file
            copy = folder / "meshes" / f"{building.name}{source.suffix.lower()}"
            copy.parent.mkdir(exist_ok=True)
            shutil.copyfile(source, copy)
            entry["file"] = copy.relative_to(folder).as_posix()
            copies.append(copy)
    text = yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100)
    return text, copies


def _setup_json(scenario: "Scenario", mission: MissionConfig) -> dict:
    return {
        "drones": [{"name": d.name, "radius": d.radius, "start": list(d.start),
                    "goals": [list(g) for g in (d.goals or ())], "follow": d.follow}
                   for d in scenario.drones],
        "bounds": [list(b) for b in scenario.arena.bounds],
        "mission": {"arrival_radius_m": mission.arrival_radius_m, "hover_s": mission.hover_s,
                    "landed_height_m": mission.landed_height_m, "follow_radius_m": mission.follow_radius_m},
    }


def _csv_field(value: str) -> str:
    """``value`` as :mod:`csv` writes it inside a row (quoted where it must be)."""
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerow([value, ""])
    return out.getvalue()[:-2]   # less the "," of the empty last field and the line end


class LogWriter:
    """The flight recorder of :mod:`pgflow_cli.loop`: writes ``log.csv``, ``events.csv``, ``ticks.csv``.

    Use :func:`start_log` to create the folder with its sidecar files.

    Flush policy (the design wants a crash to lose at most a second of log):
    every :meth:`write_tick` ends with ``log.csv`` and ``ticks.csv`` handed to
    the operating system (one write each, the tick's rows whole), and every
    :meth:`write_events` with ``events.csv``; so a crash, a kill or Ctrl-C
    loses nothing already written, and a cut can only fall in the last tick's rows.

    The tick rows are formatted here rather than by :mod:`csv`, with the
    same bytes: every number is its ``repr`` (a float's shortest round-trip
    repr), text fields are quoted as :mod:`csv` quotes them.
    """

    def __init__(self, folder: Path, names: Sequence[str]):
        self.folder = Path(folder)
        self.names = tuple(names)
        self.log_path = self.folder / "log.csv"
        # unbuffered binary files: one write is one system call, so nothing waits in a buffer between ticks
        self._log_file = open(self.log_path, "wb", buffering=0)
        self._ticks_file = open(self.folder / "ticks.csv", "wb", buffering=0)
        self._events_file = open(self.folder / "events.csv", "w", newline="", encoding="utf-8")
        self._events = csv.writer(self._events_file, lineterminator="\n")
        self._name_fields = [_csv_field(name) for name in self.names]
        self._state_fields = [_csv_field(name) for name in STATE_NAMES]
        self._goal_key = None              # the goals of the last tick (bits and dtypes)...
        self._goal_fields: list[str] = []  # ...and their text, per drone: goals rarely change
        self._write(self._log_file, ",".join(LOG_COLUMNS) + "\n")
        self._write(self._ticks_file, ",".join(TICK_COLUMNS) + "\n")
        self._events.writerow(EVENT_COLUMNS)
        self._events_file.flush()

    @staticmethod
    def _write(file, text: str) -> None:
        data = text.encode("utf-8")
        written = file.write(data)
        while written < len(data):   # a regular file takes it all at once; a short write goes on where it stopped
            written += file.write(memoryview(data)[written:])

    def write_tick(self, record: TickRecord) -> None:
        """Append N rows (one per drone) to ``log.csv`` and the tick's timing to ``ticks.csv``; hand both to the OS."""
        # one array as before, so every column has the dtype it always had; tolist() gives Python numbers
        values = np.concatenate([record.positions, record.velocities, record.commands, record.goals], axis=1)
        rows = values.tolist()
        goals = np.asarray(record.goals)
        # the goals' bits and dtypes give their text (equal floats may differ in it: 0.0 and -0.0)
        key = (goals.tobytes(), goals.dtype, values.dtype)
        if key != self._goal_key:
            self._goal_key = key
            self._goal_fields = [",".join(map(repr, row[9:])) for row in rows]
        states = record.states.tolist()
        goal_index = record.goal_index.tolist()
        ages = record.ages.tolist()
        head = f"{record.tick},{float(record.t)!r},"   # both files' rows begin with it
        state_fields, goal_fields = self._state_fields, self._goal_fields
        self._write(self._log_file, "".join([
            f"{head}{name},{','.join(map(repr, rows[i][:9]))},{goal_fields[i]},{state_fields[states[i]]},"
            f"{goal_index[i]!r},{ages[i]!r}\n" for i, name in enumerate(self._name_fields)]))
        self._write(self._ticks_file, f"{head}{record.loop_s * 1e3:.3f},"
                                      f"{record.guidance_s * 1e3:.3f},{record.late_s * 1e3:.3f}\n")

    def write_events(self, events: Sequence[Event]) -> None:
        if not events:
            return
        self._events.writerows([float(e.t), e.tick, e.kind, ";".join(e.drones), e.detail] for e in events)
        self._events_file.flush()

    def close(self) -> None:
        for f in (self._log_file, self._events_file, self._ticks_file):
            f.close()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def start_log(out_dir: str | Path, scenario: "Scenario", *, meshes: Sequence[MeshRecord], mission: MissionConfig,
              seed: int | None, source: str, command_line: str, extra: dict | None = None,
              now: datetime | None = None) -> LogWriter:
    """Create a log folder for ``scenario``, write its sidecar files, return the open writer.

    ``meshes`` are the buildings as flown; ``extra`` adds keys to ``meta.json``
    (duration, realtime...).
    """
    now = now or datetime.now(timezone.utc)
    folder = new_log_dir(out_dir, scenario.name, now)
    text, copies = _resolved_scenario(scenario, folder)
    (folder / "scenario.yaml").write_text(text, encoding="utf-8")
    digest = hashlib.sha256(text.encode("utf-8"))
    for copy in copies:
        digest.update(copy.read_bytes())
    arrays: dict[str, np.ndarray] = {"names": np.array([m.name for m in meshes], dtype=str)}
    for i, m in enumerate(meshes):
        arrays[f"vertices_{i}"] = np.asarray(m.vertices, dtype=float)
        arrays[f"faces_{i}"] = np.asarray(m.faces, dtype=np.int64)
    np.savez_compressed(folder / "meshes.npz", **arrays)
    meta = {
        "schema_version": SCHEMA_VERSION,
        "pgflow_version": __version__,
        "scenario_name": scenario.name,
        # sha256 of scenario.yaml followed by the bytes of each copied mesh file, in building order
        "scenario_sha256": digest.hexdigest(),
        "source": source,
        "seed": seed,
        "rate_hz": scenario.guidance.rate_hz,
        "frame": FRAME,
        "start_utc": now.astimezone(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z"),
        "command_line": command_line,
        **_setup_json(scenario, mission),
        **(extra or {}),
    }
    (folder / "meta.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return LogWriter(folder, [d.name for d in scenario.drones])


# --------------------------------------------------------------------- reading

def read_meta(folder: Path) -> dict:
    path = Path(folder) / "meta.json"
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror}") from None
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
        return FlightSetup(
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
    except (KeyError, TypeError, ValueError) as exc:
        raise LogError(f"{Path(folder) / 'meta.json'}: missing or invalid flight set-up ({exc})") from None


def read_meshes(folder: Path) -> tuple[MeshRecord, ...]:
    """The building meshes stored in ``folder/meshes.npz``."""
    path = Path(folder) / "meshes.npz"
    try:
        with np.load(path, allow_pickle=False) as data:
            names = [str(n) for n in data["names"]]
            return tuple(MeshRecord(name, data[f"vertices_{i}"], data[f"faces_{i}"]) for i, name in enumerate(names))
    except (OSError, KeyError, ValueError) as exc:
        raise LogError(f"{path}: cannot read the building meshes ({exc})") from None


def _parse_row(fields: list[str], drone_index: dict[str, int]):
    if len(fields) != len(LOG_COLUMNS):
        raise ValueError("wrong number of fields")
    floats = [float(v) for v in fields[3:15]]
    age = float(fields[17])
    t = float(fields[1])
    if not all(math.isfinite(v) for v in (*floats, age, t)):
        raise ValueError("non-finite value")
    return (int(fields[0]), t, drone_index[fields[2]], floats, _STATE_CODES[fields[15]], int(fields[16]), age)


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
    if not (folder / "meta.json").is_file():   # a scenario, a plot, any other file: do not blame a meta.json
        raise LogError(f"{given}: not a log.csv or a log folder (no meta.json beside it)")
    setup = read_setup(folder)
    try:
        text = path.read_bytes().decode("utf-8", errors="replace")
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror}") from None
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
        text = path.read_bytes().decode("utf-8", errors="replace")
    except OSError:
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
