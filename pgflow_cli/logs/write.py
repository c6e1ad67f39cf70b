"""Writing a log folder: its name, the resolved scenario and sidecars, and the per-tick recorder."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import shutil
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from pgflow_cli import __version__
from pgflow_cli.logs.records import (EVENT_COLUMNS, FRAME, LOG_COLUMNS, SCHEMA_VERSION, TICK_COLUMNS, LogError,
                                     MeshRecord)
from pgflow_cli.loop import STATE_NAMES, Event, TickRecord
from pgflow_cli.missions import MissionConfig

if TYPE_CHECKING:
    from pgflow_cli.scenario.models import Scenario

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
