"""What a sweep's rows say: per-cell summaries (clean rate with its Wilson interval, medians) and a figure.

Pure functions over the rows of :mod:`pgflow_cli.sweep.results`; the tables
are drawn by :mod:`pgflow_cli.cli.render`.  The figure (matplotlib, imported
where it is drawn) puts each varied key on the x axis of a column: the clean
rate with its 95 % interval above, every run's minimum separation below.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

Z_95 = 1.959963984540054     # the standard normal's 97.5 % quantile
BINS = 8                     # a drawn (not gridded) key is binned into this many quantiles for its clean rate


def wilson_interval(clean: int, runs: int, z: float = Z_95) -> tuple[float, float]:
    """The Wilson score interval of a rate of ``clean`` in ``runs`` (95 % by default); (0, 1) for no runs."""
    if runs == 0:
        return 0.0, 1.0
    rate = clean / runs
    scale = 1 + z * z / runs
    centre = (rate + z * z / (2 * runs)) / scale
    half = z * math.sqrt(rate * (1 - rate) / runs + z * z / (4 * runs * runs)) / scale
    return max(0.0, centre - half), min(1.0, centre + half)


def _median(values: Sequence[float]) -> float:
    finite = [v for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    return float(np.median(finite)) if finite else math.nan


@dataclass(frozen=True)
class CellSummary:
    """One cell of a sweep: its grid values and what its runs gave."""

    cell: int
    grid: dict[str, Any]              # the gridded keys' values
    runs: int
    clean: int
    refused: int
    interval: tuple[float, float]     # 95 % Wilson interval of the clean rate
    time_to_last_goal_s: float        # medians over the runs that have one
    min_separation_m: float
    min_clearance_m: float
    path_length_m: float
    wall_s: float

    @property
    def rate(self) -> float:
        return self.clean / self.runs if self.runs else math.nan


def summarize(rows: Sequence[dict], grid_keys: Sequence[str]) -> list[CellSummary]:
    """A summary per cell of ``rows``, in cell order; ``grid_keys`` are the varied keys that make the cells."""
    by_cell: dict[int, list[dict]] = {}
    for row in rows:
        by_cell.setdefault(row["cell"], []).append(row)
    summaries = []
    for cell in sorted(by_cell):
        runs = by_cell[cell]
        clean = sum(1 for row in runs if row["clean"])

        def median(column: str) -> float:
            return _median([row[column] for row in runs])

        summaries.append(CellSummary(
            cell, {key: runs[0][f"vary:{key}"] for key in grid_keys}, len(runs), clean,
            sum(1 for row in runs if row["exit"] == 2), wilson_interval(clean, len(runs)),
            median("time_to_last_goal_s"), median("min_separation_m"), median("min_clearance_m"),
            median("path_length_m"), median("wall_s")))
    return summaries


def _axis(values: list[Any], drawn: bool) -> tuple[np.ndarray | None, list[str]]:
    """(numeric x per run, or None, and the category labels when not numeric)."""
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return np.asarray(values, dtype=float), []
    labels = sorted({json.dumps(v) for v in values})
    return None, labels


def plot_sweep(rows: Sequence[dict], vary: dict[str, bool], path: Path) -> None:
    """Draw the clean rate and the minimum separation against each varied key into ``path`` (PNG).

    ``vary`` maps each varied key to True when it is drawn per run (binned) and False for a grid.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(vary) or ["run"]
    figure, axes = plt.subplots(2, len(keys), figsize=(4.2 * len(keys), 6.4), squeeze=False)
    clean = np.array([bool(row["clean"]) for row in rows])
    separation = np.array([row["min_separation_m"] for row in rows], dtype=float)
    for column, key in enumerate(keys):
        values = [row["run"] if key == "run" else row[f"vary:{key}"] for row in rows]
        x, labels = _axis(values, vary.get(key, False))
        if x is None:
            x = np.array([labels.index(json.dumps(v)) for v in values], dtype=float)
            centres = np.arange(len(labels), dtype=float)
            groups = [x == c for c in centres]
        elif vary.get(key, False) and len(set(x.tolist())) > BINS:
            edges = np.quantile(x, np.linspace(0, 1, BINS + 1))
            which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, BINS - 1)
            groups = [which == b for b in range(BINS)]
            centres = np.array([x[g].mean() if g.any() else math.nan for g in groups])
        else:
            centres = np.array(sorted(set(x.tolist())))
            groups = [x == c for c in centres]
        counts = np.array([g.sum() for g in groups])
        kept = counts > 0
        rates = np.array([clean[g].mean() if g.any() else math.nan for g in groups])
        bounds = np.array([wilson_interval(int(clean[g].sum()), int(g.sum())) for g in groups])
        top, bottom = axes[0, column], axes[1, column]
        top.errorbar(centres[kept], rates[kept], yerr=[rates[kept] - bounds[kept, 0], bounds[kept, 1] - rates[kept]],
                     fmt="o-", capsize=3, color="tab:blue")
        top.set_ylim(-0.05, 1.05)
        top.set_ylabel("clean rate (95 % Wilson)")
        top.set_title(key)
        finite = np.isfinite(separation)
        bottom.scatter(x[finite], separation[finite], s=10, c=np.where(clean[finite], "tab:green", "tab:red"))
        bottom.set_ylabel("min separation, m")
        bottom.set_xlabel(key)
        if labels:
            for axis in (top, bottom):
                axis.set_xticks(range(len(labels)), labels, rotation=30, fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
