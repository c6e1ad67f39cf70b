"""Sweep files: the model of a ``pgflow sweep`` file, its JSON Schema, and loading it like a scenario.

A sweep file names a scenario file (``scenario:``) or a family of random
scenes (``family:``), how many ``runs`` each cell flies, a base ``seed``, and
``vary``: dotted scenario keys (``guidance.speed``, ``drones[0].radius``,
``drones[*].start``) each mapped to a grid (a list: one cell per value, the
cells are every combination) or a distribution drawn once per run
(``uniform: [a, b]``, ``choice: [...]``, ``jitter_m: d`` on a point).
:func:`load_sweep` reads it through the scenario loader's source
(:class:`~pgflow_cli.scenario.load.Source`), so every problem is one line
``<file>:<line>: <key path>: <problem>`` raised as a ScenarioError.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator
from pydantic.json_schema import SkipJsonSchema

from pgflow_cli.scenario.load import ScenarioError, Source, did_you_mean, is_model, type_options
from pgflow_cli.scenario.models import JSON_SCHEMA_DIALECT, Scenario

MAX_RUNS = 5000           # per cell, and in all (cells x runs): planning 5000 runs takes seconds, not minutes
MAX_JITTER_M = 100.0      # a jitter larger than any arena
MAX_DRAW = 1e9            # uniform: both ends within this, so the range is a finite number
MAX_CELLS = 10_000
_PART = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[(?:\d+|\*)\])*)$")
_INDEX = re.compile(r"\[(\d+|\*)\]")

Number = Annotated[float, Field(strict=True)]
Whole = Annotated[int, Field(strict=True)]


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Variation(_Model):
    """How a varied key takes its values: exactly one of these (a plain list is short for ``grid``)."""

    grid: tuple[Any, ...] | None = Field(None, min_length=1, description="one cell per value; cells are every combination of the grids")
    uniform: tuple[Annotated[Number, Field(ge=-MAX_DRAW, le=MAX_DRAW)],
                   Annotated[Number, Field(ge=-MAX_DRAW, le=MAX_DRAW)]] | None = Field(None, description="[low, high]: a number drawn uniformly, once per run")
    choice: tuple[Any, ...] | None = Field(None, min_length=1, description="one of these values, drawn once per run")
    jitter_m: Number | None = Field(None, ge=0, le=MAX_JITTER_M, description="a point moved by up to this much along each axis (uniform), "
                                                             "drawn per run and per entry, m")

    @model_validator(mode="after")
    def _one_kind(self) -> "Variation":
        given = [name for name in type(self).model_fields if getattr(self, name) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of grid (a list), uniform, choice, jitter_m; got {', '.join(given) or 'none'}")
        if self.uniform is not None and self.uniform[0] > self.uniform[1]:
            raise ValueError(f"uniform: expected [low, high] with low <= high, got [{self.uniform[0]:g}, {self.uniform[1]:g}]")
        return self

    @property
    def kind(self) -> str:
        return next(name for name in type(self).model_fields if getattr(self, name) is not None)


def _grid_list(value: Any) -> Any:
    """A plain YAML list is a grid."""
    return {"grid": value} if isinstance(value, (list, tuple)) else value


FamilyCount = Annotated[Whole, Field(ge=0, le=100)]      # a scenario holds at most 100 buildings
ArenaSide = Annotated[Number, Field(gt=0, le=1000)]


class Family(_Model):
    """A family of random scenes (pgflow_cli.families): each run flies the scene of its own seed."""

    name: Literal["fair"] = Field(description="fair: issue 12's random fair scenes (arena, 1-7 buildings, 2-8 crossing drones)")
    buildings: tuple[FamilyCount, FamilyCount] = Field((1, 7), description="[fewest, most] buildings")
    drones: tuple[FamilyCount, FamilyCount] = Field((2, 8), description="[fewest, most] drones")
    arena_m: tuple[ArenaSide, ArenaSide, ArenaSide] = Field((10.0, 10.0, 4.0), description="arena size (x, y, z), m")
    duration_s: Number = Field(90.0, gt=0, le=3600, description="longest flight of a run, s")

    @model_validator(mode="after")
    def _ranges(self) -> "Family":
        for name in ("buildings", "drones"):
            low, high = getattr(self, name)
            if not 0 <= low <= high or (name == "drones" and low < 1):
                raise ValueError(f"{name}: expected [fewest, most] with {'1' if name == 'drones' else '0'} <= "
                                 f"fewest <= most, got [{low}, {high}]")
        return self


class Sweep(_Model):
    """A pgflow sweep: Monte-Carlo runs of a scenario (or a family of scenes) over varied keys."""

    model_config = ConfigDict(title="pgflow sweep")

    name: str | None = Field(None, min_length=1, max_length=64, description="sweep name (default: the file's stem)")
    scenario: str | None = Field(None, min_length=1, description="the scenario file, relative to this file")
    family: Family | None = Field(None, description="a family of random scenes instead of a scenario file")
    runs: Annotated[Whole, Field(ge=1, le=MAX_RUNS)] = Field(description="runs per cell")
    seed: Annotated[Whole, Field(ge=0)] = Field(0, description="base seed: run i of cell c flies seeds derived from (seed, c, i)")
    duration_s: Number | None = Field(None, gt=0, description="longest flight of a run (default: the scenario's sim.duration_s), s")
    vary: dict[str, Annotated[Variation, BeforeValidator(_grid_list)]] = Field(
        {}, description="dotted scenario keys (guidance.speed, drones[0].radius, drones[*].start) -> a list or a distribution")
    base_dir: SkipJsonSchema[Path] = Field(Path("."), exclude=True)

    @model_validator(mode="after")
    def _one_scene_source(self) -> "Sweep":
        if (self.scenario is None) == (self.family is None):
            raise ValueError("give exactly one of scenario (a file) and family (random scenes)")
        cells = 1
        for variation in self.vary.values():
            cells *= len(variation.grid) if variation.grid is not None else 1
        if cells * self.runs > MAX_RUNS:
            raise ValueError(f"{cells:,} cells x {self.runs:,} runs is {cells * self.runs:,} runs, over the limit of "
                             f"{MAX_RUNS:,} a sweep: split it into several sweep files")
        return self


def sweep_json_schema() -> dict[str, Any]:
    """The JSON Schema of a sweep file (``pgflow schema --sweep``), as a dict."""
    schema = Sweep.model_json_schema()
    variation = schema["properties"]["vary"]["additionalProperties"]
    schema["properties"]["vary"]["additionalProperties"] = {"anyOf": [{"type": "array", "minItems": 1}, variation]}
    return {"$schema": JSON_SCHEMA_DIALECT, **schema}


# ------------------------------------------------------------------- dotted keys

Path_ = tuple[Union[str, int], ...]   # "*" stands for every entry of a list


def parse_key(text: str) -> Path_ | None:
    """``"drones[*].start"`` -> ``("drones", "*", "start")``; None when it is not a dotted key."""
    parts: list[str | int] = []
    for piece in text.split("."):
        match = _PART.match(piece)
        if match is None:
            return None
        parts.append(match.group(1))
        parts += [index if index == "*" else int(index) for index in _INDEX.findall(match.group(2))]
    return tuple(parts)


def key_text(parts: Path_) -> str:
    """A parsed key as written: ``("drones", "*", "start")`` -> ``drones[*].start``."""
    return "".join(f"[{part}]" if isinstance(part, int) or part == "*" else f".{part}" for part in parts).lstrip(".")


def leaf_types(parts: Path_) -> list:
    """The types a scenario key may hold; raises ValueError naming the first part no scenario has."""
    options: list = [Scenario]
    for depth, part in enumerate(parts):
        following: list = []
        if isinstance(part, str) and part != "*":
            fields = {name for option in options if is_model(option) for name in option.model_fields} - {"base_dir"}
            if not fields:
                raise ValueError(f"{key_text(parts[:depth])} holds no keys: .{part} cannot be in it")
            if part not in fields:
                where = key_text(parts[:depth]) or "a scenario"
                hint = did_you_mean(part, fields) or f"; {where} has: {', '.join(sorted(fields))}"
                raise ValueError(f"unknown scenario key {part!r}{hint}")
            following = [t for option in options if is_model(option) and part in option.model_fields
                         for t in type_options(option.model_fields[part].annotation)]
        else:
            lists = [option for option in options if get_origin(option) is tuple]
            if not lists:
                raise ValueError(f"{key_text(parts[:depth])} is not a list: [{part}] cannot index it")
            for option in lists:
                args = get_args(option)
                following += type_options(args[0]) if len(args) == 2 and args[1] is Ellipsis else \
                    [t for arg in args for t in type_options(arg)]
        options = following
    return options


def _is_number(options: list) -> bool:
    return bool(options) and all(option in (float, int) for option in options)


def _is_point(options: list) -> bool:
    return any(get_origin(option) is tuple and len(get_args(option)) == 3
               and _is_number([t for arg in get_args(option) for t in type_options(arg)]) for option in options)


def key_problem(key: str, variation: Variation, base: dict | None) -> str | None:
    """What is wrong with varying ``key`` so (None when nothing); ``base``: the scenario data, when a file."""
    parts = parse_key(key)
    if parts is None:
        return f"{key!r} is not a dotted scenario key like guidance.speed or drones[0].start"
    try:
        options = leaf_types(parts)
    except ValueError as exc:
        return str(exc)
    if variation.kind == "uniform" and not _is_number(options):
        return "uniform draws a number, but this key does not hold a number"
    if variation.kind == "jitter_m" and not _is_point(options):
        return "jitter_m moves a point, but this key does not hold a point (x, y, z)"
    if base is not None:
        node: Any = base
        for depth, part in enumerate(parts[:-1]):
            if isinstance(part, int) or part == "*":
                entries = node if isinstance(node, list) else []
                if part != "*" and part >= len(entries):
                    return f"{key_text(parts[:depth])} has {len(entries)} entries, no [{part}]"
                node = entries[0] if entries else {}
            else:
                node = node.get(part, {}) if isinstance(node, dict) else {}
    return None


# ------------------------------------------------------------------------ loading

def load_sweep(path: str | Path) -> tuple[Sweep, dict | None, Path | None]:
    """(the sweep, its scenario's data or None for a family, the scenario file or None); raises ScenarioError."""
    path = Path(path)
    source = Source.read(path, "runs and a scenario or family")
    sweep: Sweep = source.validate(Sweep)
    base, scenario_path = None, None
    if sweep.scenario is not None:
        from pgflow_cli.scenario import load_scenario

        scenario_path = sweep.base_dir / sweep.scenario
        try:
            load_scenario(scenario_path)    # the file itself must be valid, whatever is varied
        except ScenarioError as exc:
            raise source.error(("scenario",), f"the scenario is invalid: {exc}") from None
        base = Source.read(scenario_path).data
    for key, variation in sweep.vary.items():
        problem = key_problem(key, variation, base)
        if problem is not None:
            raise source.error(("vary", key), problem)
    cells = 1
    for variation in sweep.vary.values():
        cells *= len(variation.grid) if variation.grid is not None else 1
    if cells > MAX_CELLS:
        raise source.error(("vary",), f"its grids make {cells:,} cells, over the limit of {MAX_CELLS:,}")
    return sweep, base, scenario_path
