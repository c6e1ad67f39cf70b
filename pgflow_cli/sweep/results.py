"""A sweep's results: one row per run, in ``DIR/runs.csv`` (appended as runs finish) and ``DIR/runs.parquet``.

A row holds the run's cell and run numbers, its seed, the value of every
varied key, and what the run gave (:data:`METRICS`).  ``runs.csv`` is the
record: a line is written and flushed as each run finishes, so an
interrupted sweep keeps every finished run, and :func:`read_rows` reads it
back for ``--resume`` (a line cut short by the interruption is dropped, a
run given twice counts once).  ``runs.parquet`` (pyarrow) holds the same
rows, rewritten whole (to a temporary file, then renamed) every few seconds
and at the end.  Varied values are JSON in the CSV; in the parquet file they
are numbers where every value of the key is one, JSON text otherwise.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Sequence

if TYPE_CHECKING:
    from pgflow_cli.loop import Event
    from pgflow_cli.report import FlightReport
    from pgflow_cli.sweep.cells import RunSpec

KEYS = ("cell", "run", "seed")
METRICS = ("exit", "clean", "refused", "goals_reached", "goals_total", "time_to_last_goal_s", "path_length_m",
           "min_separation_m", "min_clearance_m", "collisions", "breaches", "stalls", "wall_s", "log")
_INTS = {"cell", "run", "seed", "exit", "goals_reached", "goals_total", "collisions", "breaches", "stalls"}
_TEXT = {"refused", "log"}
PARQUET_EVERY_S = 5.0


def row_of(spec: "RunSpec", report: "FlightReport", events: Sequence["Event"], log: str, wall_s: float) -> dict:
    """The row of a run that flew: totals over its drones (minima for the distances)."""
    drones = report.drones
    reached = [e.t for e in events if e.kind == "goal_reached"]
    every_goal = all(d.goals_reached >= d.goals_total for d in drones)
    return {
        **_keys(spec), "exit": 0 if report.success else 1, "clean": report.success, "refused": "",
        "goals_reached": sum(d.goals_reached for d in drones), "goals_total": sum(d.goals_total for d in drones),
        "time_to_last_goal_s": max(reached) if reached and every_goal else math.nan,
        "path_length_m": sum(d.path_length_m for d in drones),
        "min_separation_m": min(d.min_separation_m for d in drones),
        "min_clearance_m": min(d.min_clearance_m for d in drones),
        "collisions": sum(d.collisions for d in drones), "breaches": sum(d.breaches for d in drones),
        "stalls": sum(1 for e in events if e.kind == "stalled"), "wall_s": wall_s, "log": log,
    }


def refusal_row(spec: "RunSpec", reason: str, wall_s: float) -> dict:
    """The row of a run whose varied scenario is invalid: exit 2, not clean, nothing flown."""
    return {**_keys(spec), "exit": 2, "clean": False, "refused": reason, "goals_reached": 0, "goals_total": 0,
            "time_to_last_goal_s": math.nan, "path_length_m": math.nan, "min_separation_m": math.nan,
            "min_clearance_m": math.nan, "collisions": 0, "breaches": 0, "stalls": 0, "wall_s": wall_s, "log": ""}


def _keys(spec: "RunSpec") -> dict:
    return {"cell": spec.cell, "run": spec.run, "seed": spec.seed, **{f"vary:{k}": v for k, v in spec.values.items()}}


def columns(vary_keys: Iterable[str]) -> list[str]:
    """The columns of a sweep's rows, in order (a varied key's column is ``vary:<key>``)."""
    return [*KEYS, *(f"vary:{key}" for key in vary_keys), *METRICS]


def _cell_text(column: str, value: Any) -> str:
    if column.startswith("vary:"):
        return json.dumps(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return str(value)


def _cell_value(column: str, text: str) -> Any:
    if column.startswith("vary:"):
        return json.loads(text)
    if column == "clean":
        return text == "true"
    if column in _INTS:
        return int(text)
    if column in _TEXT:
        return text
    return math.nan if text == "" else float(text)


def read_rows(path: Path, header: Sequence[str]) -> list[dict]:
    """The complete rows of ``runs.csv`` at ``path`` (each run once, its first row); [] when there is none.

    Raises ValueError when its header is not ``header`` (the folder was swept from another sweep file).
    """
    if not path.exists():
        return []
    text = path.read_text(encoding="utf-8")
    if not text.endswith("\n"):          # the last line was being written when the sweep stopped
        text = text[:text.rfind("\n") + 1]
    lines = list(csv.reader(io.StringIO(text)))
    if not lines:
        return []
    if lines[0] != list(header):
        raise ValueError(f"{path}: its columns are not this sweep's ({', '.join(lines[0][:6])}...)")
    rows, seen = [], set()
    for fields in lines[1:]:
        if len(fields) != len(header):
            continue
        row = {column: _cell_value(column, text) for column, text in zip(header, fields)}
        if (row["cell"], row["run"]) not in seen:
            seen.add((row["cell"], row["run"]))
            rows.append(row)
    return rows


def write_parquet(path: Path, header: Sequence[str], rows: Sequence[dict]) -> None:
    """All ``rows`` into the parquet file ``path`` at once (a temporary file renamed over it)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = {}
    for column in header:
        values = [row[column] for row in rows]
        if column.startswith("vary:"):
            numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
            arrays[column] = pa.array([float(v) for v in values] if numeric else [json.dumps(v) for v in values],
                                      pa.float64() if numeric else pa.string())
        elif column == "clean":
            arrays[column] = pa.array(values, pa.bool_())
        elif column in _INTS:
            arrays[column] = pa.array(values, pa.int64())
        elif column in _TEXT:
            arrays[column] = pa.array(values, pa.string())
        else:
            arrays[column] = pa.array(values, pa.float64())
    partial = path.with_name(path.name + ".partial")
    pq.write_table(pa.table(arrays), partial)
    os.replace(partial, path)


class ResultsWriter:
    """Appends rows to ``DIR/runs.csv`` as they come and keeps ``DIR/runs.parquet`` up to date."""

    def __init__(self, folder: Path, header: Sequence[str], previous: Sequence[dict] = ()):
        self.folder = Path(folder)
        self.header = list(header)
        self.rows: list[dict] = list(previous)
        self.csv_path, self.parquet_path = self.folder / "runs.csv", self.folder / "runs.parquet"
        self._written_at = time.monotonic()
        fresh = not self.csv_path.exists() or self.csv_path.stat().st_size == 0
        if not fresh:
            self._drop_partial_line()
        self._file = open(self.csv_path, "a", newline="", encoding="utf-8")
        self._csv = csv.writer(self._file, lineterminator="\n")
        if fresh:
            self._csv.writerow(self.header)
            self._file.flush()

    def _drop_partial_line(self) -> None:
        data = self.csv_path.read_bytes()
        if data and not data.endswith(b"\n"):
            with open(self.csv_path, "r+b") as file:
                file.truncate(data.rfind(b"\n") + 1)

    def add(self, row: dict) -> None:
        self.rows.append(row)
        self._csv.writerow([_cell_text(column, row[column]) for column in self.header])
        self._file.flush()
        if time.monotonic() - self._written_at >= PARQUET_EVERY_S:
            self.write_parquet()

    def write_parquet(self) -> None:
        ordered = sorted(self.rows, key=lambda row: (row["cell"], row["run"]))
        write_parquet(self.parquet_path, self.header, ordered)
        self._written_at = time.monotonic()

    def close(self) -> None:
        self._file.close()
        self.write_parquet()

    def __enter__(self) -> "ResultsWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
