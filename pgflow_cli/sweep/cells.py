"""The runs of a sweep: cells (every combination of the grids), seeds, and each run's scenario data.

Cell ``c`` is the ``c``-th combination of the grids, in the order the
``vary`` keys are written (the last key changes fastest).  Run ``i`` of cell
``c`` flies with the seed :func:`run_seed` derives from ``(seed, c, i)``:
the simulated mocap noise, and the draws of its distributions (uniform,
choice, jitter) come from it.  A family's scene depends on ``(seed, i)``
only, so every cell flies the same scenes and cells compare like with like.
Nothing here reads a clock or a file: a sweep file always gives the same runs.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pgflow_cli.sweep.spec import Sweep, Variation, parse_key

SEED_MASK = (1 << 63) - 1     # seeds stay below 2**63: they go through YAML, JSON and int64 columns
_SCENE_STREAM = 1             # the sub-stream of a run's seeds that a family's scene is drawn from
_DRAW_STREAM = 2              # ... and its distributions


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep, everything its task needs (picklable, no open files)."""

    cell: int
    run: int
    seed: int                                 # the simulated noise seed
    data: dict = field(compare=False)         # the scenario data with the cell's and the run's values applied
    label: str                                # names the scenario in messages (its file, or the family's scene)
    base_dir: Path                            # mesh files resolve against it
    duration_s: float | None
    values: dict = field(compare=False)       # vary key -> the value this run flew (jitter: the largest offset, m)

    @property
    def key(self) -> tuple[int, int]:
        return self.cell, self.run


def run_seed(seed: int, *streams: int) -> int:
    """A seed in [0, 2**63) derived from ``seed`` and ``streams`` (numpy's SeedSequence: well mixed, stable)."""
    state = np.random.SeedSequence([seed, *streams]).generate_state(2, np.uint32)
    return int((int(state[0]) << 32 | int(state[1])) & SEED_MASK)


def cells(sweep: Sweep) -> list[dict[str, Any]]:
    """Every combination of the grids: a list of {key: value} (one empty cell when nothing is a grid)."""
    grids = [(key, variation.grid) for key, variation in sweep.vary.items() if variation.grid is not None]
    return [dict(zip((key for key, _ in grids), combination))
            for combination in itertools.product(*(values for _, values in grids))]


def _set(node: Any, parts: tuple, value: Any) -> None:
    """Set ``parts`` (a parsed key, "*" for every entry) in the data ``node`` to ``value`` (missing maps made)."""
    head, rest = parts[0], parts[1:]
    if head == "*" or isinstance(head, int):
        entries = range(len(node)) if head == "*" else [head]
        for index in entries:
            if rest:
                _set(node[index], rest, value)
            else:
                node[index] = copy.deepcopy(value)
    elif rest:
        if not isinstance(node.get(head), (dict, list)):
            node[head] = {}
        _set(node[head], rest, value)
    else:
        node[head] = copy.deepcopy(value)


def _jitter(node: Any, parts: tuple, offset_m: float, rng: np.random.Generator) -> float:
    """Move every point at ``parts`` by a uniform draw in [-offset_m, offset_m] per axis; the largest move, m."""
    head, rest = parts[0], parts[1:]
    if head == "*" or isinstance(head, int):
        indices = range(len(node)) if head == "*" else [head]
        if not rest:
            moved = 0.0
            for index in indices:
                delta = rng.uniform(-offset_m, offset_m, 3)
                node[index] = [float(v) for v in np.asarray(node[index], dtype=float) + delta]
                moved = max(moved, float(np.linalg.norm(delta)))
            return moved
        return max((_jitter(node[index], rest, offset_m, rng) for index in indices), default=0.0)
    if not rest:
        delta = rng.uniform(-offset_m, offset_m, 3)
        node[head] = [float(v) for v in np.asarray(node[head], dtype=float) + delta]
        return float(np.linalg.norm(delta))
    return _jitter(node[head], rest, offset_m, rng)


def _draw(variation: Variation, rng: np.random.Generator) -> Any:
    if variation.uniform is not None:
        return float(rng.uniform(*variation.uniform))
    return copy.deepcopy(variation.choice[int(rng.integers(len(variation.choice)))])


def plan_runs(sweep: Sweep, base: dict | None, scenario_path: Path | None) -> list[RunSpec]:
    """Every run of ``sweep``, cell by cell; ``base`` is its scenario's data (None: a family of scenes)."""
    from pgflow_cli.families import FairScenes, fair_scene

    family = None
    if sweep.family is not None:
        family = FairScenes(arena_m=sweep.family.arena_m, buildings=sweep.family.buildings,
                            drones=sweep.family.drones, duration_s=sweep.family.duration_s)
    parsed = {key: parse_key(key) for key in sweep.vary}
    specs = []
    for c, grid_values in enumerate(cells(sweep)):
        for i in range(sweep.runs):
            seed = run_seed(sweep.seed, c, i)
            if family is not None:
                scene_seed = run_seed(sweep.seed, _SCENE_STREAM, i)
                data, label = fair_scene(scene_seed, family), f"family {sweep.family.name} scene {scene_seed}"
            else:
                data, label = copy.deepcopy(base), str(scenario_path)
            rng = np.random.default_rng(run_seed(sweep.seed, c, i, _DRAW_STREAM))
            values: dict[str, Any] = {}
            for key, variation in sweep.vary.items():
                if variation.jitter_m is not None:
                    values[key] = _jitter(data, parsed[key], variation.jitter_m, rng)
                    continue
                values[key] = grid_values[key] if variation.grid is not None else _draw(variation, rng)
                _set(data, parsed[key], values[key])
            base_dir = scenario_path.resolve().parent if scenario_path is not None else sweep.base_dir
            specs.append(RunSpec(c, i, seed, data, label, base_dir, sweep.duration_s, values))
    return specs


def plan_digest(specs: list[RunSpec]) -> str:
    """sha256 of what the runs fly: a folder swept from other runs cannot be resumed."""
    digest = hashlib.sha256()
    for spec in specs:
        digest.update(json.dumps([spec.cell, spec.run, spec.seed, spec.data, spec.duration_s],
                                 sort_keys=True, default=str).encode("utf-8"))
    return digest.hexdigest()
