"""What a new user reads: every command's help, the README's command list, and the tables at 80 columns."""

from __future__ import annotations

import functools
import inspect
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import typer
from rich.console import Console
from typer.testing import CliRunner

from pgflow_cli.bench import BenchReport, CaseResult, ScaleError, ScaleResult
from pgflow_cli.cli import app
from pgflow_cli.cli.render import (bench_tables, mocap_table, ms_cell, plan_table, rate_cell, report_tables,
                                   scene_summary, scene_tables)
from pgflow_cli.report import DroneReport, FlightReport
from pgflow_cli.scenario import load_scene as load_scene_uncached

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = sorted((ROOT / "scenarios").glob("*.yaml"))
COMMANDS = typer.main.get_command(app).commands
runner = CliRunner()
ANSI = re.compile(r"\x1b\[[0-9;]*m")
#: A point's tuple opened on a line and not closed on it: "(3.5, -3.5," then a line break.
BROKEN_TUPLE = re.compile(r"\(-?[\d.]+,[^()]*$")
load_scene = functools.lru_cache(maxsize=None)(load_scene_uncached)     # each shipped scene meshed once


def _help(*args: str, width: int = 80) -> str:
    result = runner.invoke(app, [*args], env={"COLUMNS": str(width)})
    assert result.exit_code == 0, result.output
    return ANSI.sub("", result.stdout)


def test_the_command_list_is_the_one_the_readme_documents():
    assert list(COMMANDS) == ["check", "schema", "sim", "replay", "sweep", "fly", "mocap", "arena", "bench"]


def test_dash_h_is_help_for_the_app_and_every_command():
    assert "Usage: pgflow [OPTIONS] COMMAND" in _help("-h")
    for name in COMMANDS:
        text = _help(name, "-h")
        assert f"Usage: pgflow {name} [OPTIONS]" in text and text == _help(name, "--help")
    out = subprocess.run([sys.executable, "-m", "pgflow_cli", "sim", "-h"], capture_output=True, text=True)
    assert out.returncode == 0 and "sim [OPTIONS] SCENARIO" in ANSI.sub("", out.stdout)


@pytest.mark.parametrize("name", ["", *COMMANDS])
def test_help_has_no_type_labels_on_flags_and_plain_usage(name):
    text = _help(*filter(None, [name]), "--help")
    assert "<bool>" not in text
    usage = next(line for line in text.splitlines() if "Usage:" in line)
    assert "{" not in usage and "[[" not in usage, usage
    if name in ("check", "sim", "fly", "arena"):
        assert usage.strip().endswith("[OPTIONS] SCENARIO")
    if name == "mocap":
        assert usage.strip().endswith("[OPTIONS] [SCENARIO]")


@pytest.mark.parametrize("name", list(COMMANDS))
def test_help_paragraphs_wrap_at_the_terminal_not_at_the_source_line_breaks(name):
    text = _help(name, "--help", width=400)
    for paragraph in inspect.cleandoc(COMMANDS[name].callback.__doc__).split("\n\n"):
        assert " ".join(paragraph.split()) in text, paragraph          # one line at 400 columns


def test_fly_help_at_80_columns_breaks_a_line_only_where_the_next_word_would_not_fit():
    prose = [line.strip() for line in _help("fly", "--help").split("╭")[0].splitlines()[3:]]
    assert "In flight, Ctrl-C once lands every drone" in " ".join(prose)
    for line, following in zip(prose, prose[1:]):
        if line and following:                                       # within a paragraph
            assert len(line) + 1 + len(following.split()[0]) > 76, (line, following)


def test_sim_help_says_what_duration_and_seed_default_to():
    text = _help("sim", "--help", width=200)
    assert "(default: the scenario's sim.duration_s)" in text
    assert "(default: the scenario's sim.seed)" in text


def _readme_commands() -> dict[str, str]:
    """The README's command list, one chunk of text per command (usage and description)."""
    text = (ROOT / "README.md").read_text()
    block = text.split("## Commands\n", 1)[1].split("\n## ", 1)[0]
    chunks: dict[str, str] = {}
    name = None
    for line in block.splitlines():
        start = re.match(r" {4}pgflow (\S+)", line)
        if start:
            name = start.group(1)
            chunks[name] = ""
        if name is not None and line.startswith("    "):
            chunks[name] += line + "\n"
    return chunks


def test_readme_lists_every_option_of_every_command_and_no_other():
    chunks = _readme_commands()
    assert "--version" in chunks
    for name, command in COMMANDS.items():
        chunk = chunks[name]
        documented = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", chunk))
        options = set()
        for param in command.params:
            if isinstance(param, typer.core.TyperArgument):
                assert param.metavar in chunk, (name, param.metavar)
                continue
            longs = [opt for opt in [*param.opts, *param.secondary_opts] if opt.startswith("--")]
            options.update(longs)
            if param.is_flag:
                assert "/".join(longs) in chunk, (name, longs)
            else:
                assert f"{longs[0]} {param.metavar}" in chunk, (name, longs[0], param.metavar)
            for short in (opt for opt in param.opts if not opt.startswith("--")):
                assert short in chunk, (name, short)
        assert documented == options, name


# ------------------------------------------------------------------ tables at 80 columns

def _render(*renderables) -> str:
    console = Console(width=80, record=True, color_system=None)
    for renderable in renderables:
        console.print(renderable)
    return console.export_text()


def _assert_fits(text: str, tables) -> None:
    """Every header whole on one line, nothing cropped, no point's tuple broken across lines."""
    lines = text.splitlines()
    assert all(len(line.rstrip()) <= 80 for line in lines)
    assert "…" not in text, text
    for table in tables:
        headers = [str(column.header) for column in table.columns]
        assert any(all(header in line for header in headers) for line in lines), (headers, text)
    broken = [line for line in lines if BROKEN_TUPLE.search(line)]
    assert not broken, text


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda path: path.stem)
def test_check_tables_fit_80_columns(path):
    scene = load_scene(path)
    tables = scene_tables(scene)
    text = _render(scene_summary(scene.scenario), *tables)
    _assert_fits(text, tables)
    for drone in scene.scenario.drones:
        assert drone.name in text


def _preflight(count: int):
    positions = np.tile([-3.5123, -3.4987, 1.2345], (count, 1))
    return SimpleNamespace(mocap=SimpleNamespace(positions=positions, rates_hz=np.full(count, 119.7)),
                           batteries={}, frame_rate_hz=120.0)


def test_fly_plan_fits_80_columns():
    flown = [path for path in SCENARIOS if all(drone.tello for drone in load_scene(path).scenario.drones)]
    assert len(flown) >= 5
    for path in flown:
        plan = load_scene(path).scenario
        pre = _preflight(len(plan.drones))
        pre.batteries.update({drone.name: 100 for drone in plan.drones})
        table = plan_table(plan, pre)
        text = _render(table)
        _assert_fits(text, [table])
        assert "(-3.51, -3.5, 1.23)" in text


def test_flight_report_fits_80_columns():
    drones = (DroneReport("green", None, 12, 12, True, 1238.125, 1021.345, 0.512, "blue", 0.312, 0, 0, None),
              DroneReport("red", "star", 0, 0, False, None, 121.345, 10.512, "green", 0.012, 13, 120, 12.345),
              DroneReport("blue", None, 1, 2, False, None, 0.0, float("inf"), None, float("inf"), 0, 0, None))
    renderables = report_tables(FlightReport(drones, 123456, 3086.30, False))
    text = _render(*renderables)
    _assert_fits(text, renderables[:1])
    assert "star 12.35" in text and "1238.12" in text


def test_mocap_table_fits_80_columns():
    rows = [{"id": 12, "name": "tello-green", "frames": 1234567, "rate_hz": 119.9, "tracked": True,
             "position": [-12.345, -13.1, 1.0], "quaternion": [0.0, 0.0, -0.5 ** 0.5, 0.5 ** 0.5]},
            {"id": 3, "name": "", "frames": 2, "rate_hz": 0.5, "tracked": False, "position": None, "quaternion": None}]
    table = mocap_table(rows, {12: "green"}, "mocap 192.168.1.10:1510 (multicast 239.255.42.99:1511)")
    text = _render(table)
    _assert_fits(text, [table])
    assert "-12.345" in text and "1234567" in text and "-90.0" in text


def _bench_report() -> BenchReport:
    cases = (CaseResult(1, 1, 226, "coupled", 0.000194, 0.000401, 5, 0.211, 1, 1087.0, 1.5e-3, 1.0, 0.2077, 0.0527),
             CaseResult(100, 10, 2030, "coupled", 0.10612, 0.12345, 5, 180.367, 1, 16996.0, 1.1e-3, 0.14, 6.54, 7.8),
             CaseResult(10, 10, 2030, "coupled", 0.00195, 0.0194, 5, 21.306, 1, 10926.0, 0.0, 0.14, 0.0, 42.3))
    return BenchReport(quick=True, gemm_size=1024, gemm_f32_gflops=34.2, gemm_f64_gflops=0.04, cases=cases,
                       scale=(ScaleResult(1000, 100, 20300, 0.689, 0.9176, 5, 1.45),),
                       scale_errors=(ScaleError(100, 10, 2030, 0.392, 0.063),),
                       notes=("~ the reference timed on its first k drones and scaled by N / k (0.5 s per case): "
                              "100x10 on 1, 10x10 on 1",))


def test_bench_tables_fit_80_columns_and_print_no_meaningless_zero_rate():
    renderables = bench_tables(_bench_report())
    text = _render(*renderables)
    _assert_fits(text, [r for r in renderables if not isinstance(r, str)])
    assert "34 GFLOP/s float32, 0.04 GFLOP/s float64" in text
    rows = {tuple(line.split()[:2]): line.split() for line in text.splitlines() if len(line.split()) == 11}
    assert rows[("1", "1")][-2:] == ["0.21", "0.053"]
    assert rows[("100", "10")][3:6] == ["106", "123", "~180367"] and rows[("100", "10")][-2:] == ["6.5", "7.8"]
    assert rows[("10", "10")][-2:] == ["-", "42"]                # no measurement is a dash, not 0
    assert rows[("10", "10")][7] == "0" and rows[("1", "1")][7] == "1.5e-3"


def test_step_times_keep_three_digits_in_at_most_five_columns():
    assert [ms_cell(seconds) for seconds in (0.000194, 0.0019449, 0.02012, 0.10612, 0.9994)] == \
        ["0.19", "1.94", "20.1", "106", "999"]


def test_rate_cells_keep_two_digits_of_small_rates():
    assert [rate_cell(value) for value in (1234.4, 13.6, 3.1356, 0.2077, 0.000521)] == \
        ["1234", "14", "3.1", "0.21", "0.00052"]
    assert [rate_cell(value) for value in (0.0, -1.0, float("nan"), float("inf"))] == ["-"] * 4
