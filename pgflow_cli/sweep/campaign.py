"""A sweep from its file to its folder: load it, make (or resume) ``DIR``, run what is missing, keep every row.

``DIR`` holds ``sweep.yaml`` (a copy of the file swept), ``sweep.json``
(the digest of the runs planned, so ``--resume`` refuses a folder swept from
other runs), ``runs.csv`` and ``runs.parquet`` (:mod:`.results`) and
``logs/c<cell>-r<run>/<UTC time>-<name>/`` (each run's log folder).
"""

from __future__ import annotations

import json
import shutil
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from pgflow_cli.sweep.cells import RunSpec, plan_digest, plan_runs
from pgflow_cli.sweep.engine import Engine, run_sweep
from pgflow_cli.sweep.results import ResultsWriter, columns, read_rows
from pgflow_cli.sweep.spec import Sweep, load_sweep


class SweepError(ValueError):
    """A sweep folder cannot be used (``--resume`` of another sweep's folder, a damaged ``runs.csv``)."""


@dataclass(frozen=True)
class Campaign:
    """A loaded sweep file and every run it plans."""

    path: Path
    sweep: Sweep
    specs: tuple[RunSpec, ...]
    digest: str

    @property
    def name(self) -> str:
        return self.sweep.name or self.path.stem

    @property
    def header(self) -> list[str]:
        return columns(self.sweep.vary)

    @property
    def grid_keys(self) -> list[str]:
        return [key for key, variation in self.sweep.vary.items() if variation.grid is not None]

    @property
    def drawn(self) -> dict[str, bool]:
        """Each varied key: True when drawn per run, False for a grid."""
        return {key: variation.grid is None for key, variation in self.sweep.vary.items()}


def load_campaign(path: str | Path) -> Campaign:
    """The sweep file at ``path`` and its runs; raises ScenarioError (one located line) for a bad file."""
    path = Path(path)
    sweep, base, scenario_path = load_sweep(path)
    specs = tuple(plan_runs(sweep, base, scenario_path))
    return Campaign(path, sweep, specs, plan_digest(list(specs)))


def open_folder(campaign: Campaign, out: Path, resume: Path | None) -> tuple[Path, list[dict]]:
    """(the sweep's folder, the rows it already holds): ``resume`` itself, or a new ``out/<UTC time>-<name>/``."""
    from pgflow_cli.logs import new_log_dir

    if resume is None:
        folder = new_log_dir(out, campaign.name)
        shutil.copyfile(campaign.path, folder / "sweep.yaml")
        record = {"digest": campaign.digest, "runs": len(campaign.specs), "sweep": str(campaign.path)}
        (folder / "sweep.json").write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
        return folder, []
    record_path = resume / "sweep.json"
    try:
        record = json.loads(record_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise SweepError(f"--resume {resume}: not a sweep folder (no readable sweep.json: "
                         f"{getattr(exc, 'strerror', None) or exc})") from None
    if not isinstance(record, dict) or record.get("digest") != campaign.digest:
        raise SweepError(f"--resume {resume}: swept from other runs than {campaign.path} plans "
                         f"(its sweep.yaml is the file it ran)")
    try:
        rows = read_rows(resume / "runs.csv", campaign.header)
    except ValueError as exc:
        raise SweepError(f"--resume {exc}") from None
    planned = {spec.key for spec in campaign.specs}
    return resume, [row for row in rows if (row["cell"], row["run"]) in planned]


def run_campaign(campaign: Campaign, folder: Path, previous: list[dict], engine: Engine,
                 on_row: Callable[[dict], None] = lambda row: None,
                 on_start: Callable[[object], None] = lambda client: None,
                 stop: threading.Event | None = None) -> tuple[list[dict], int]:
    """Fly the runs of ``campaign`` that ``previous`` lacks into ``folder``; (every row, in run order; runs lost).

    Once ``stop`` is set no more runs start (see :func:`pgflow_cli.sweep.engine.run_sweep`); the rows are those
    that finished."""
    done = {(row["cell"], row["run"]) for row in previous}
    missing = [spec for spec in campaign.specs if spec.key not in done]
    with ResultsWriter(folder, campaign.header, previous) as writer:
        def arrived(row: dict) -> None:
            writer.add(row)
            on_row(row)

        lost = run_sweep(missing, folder, engine, arrived, on_start, stop)
        rows = sorted(writer.rows, key=lambda row: (row["cell"], row["run"]))
    return rows, lost
