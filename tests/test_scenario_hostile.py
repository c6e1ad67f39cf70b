"""Hostile scenario files (issue 14): each gives one located line and exit 2, never a traceback or a hang.

The inputs are sized so that the old loader would walk them for minutes or recurse until
``RecursionError``; the new one refuses them before any walk of that size.  No test is timed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jsonschema
import pytest
import yaml
from typer.testing import CliRunner

from pgflow_cli.cli import app
from pgflow_cli.scenario import ScenarioError, load_scenario
from pgflow_cli.scenario.load import MAX_MESSAGE_CHARS, MAX_SCENARIO_BYTES, MAX_YAML_DEPTH, MAX_YAML_NODES
from pgflow_cli.scenario.models import (COORDINATE_LIMIT_M, MAX_BUILDINGS, MAX_DRONES, MAX_GOALS, MAX_LENGTH_M, MIN_LENGTH_M,
                                         NAME_MAX_CHARS)

GOOD = """\
name: t
arena: {bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]}
guidance: {panel_size: 0.5}
drones:
  - {name: red, start: [-3, 0, 1], goals: [[3, 0, 1]]}
"""

runner = CliRunner()


def _file(tmp_path: Path, text: str, name: str = "s.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _check(path: Path) -> str:
    """``pgflow check path`` in-process: asserts exit 2 and one line on stderr, returns that line."""
    result = runner.invoke(app, ["check", str(path)])
    assert result.exit_code == 2, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr[:2000]
    assert lines[0].startswith(f"{path}"), lines[0]
    return lines[0]


def _bomb(levels: int, fanout: int) -> str:
    """``levels`` anchors, each a list of ``fanout`` aliases of the one before: fanout**levels values."""
    lines = ["extra:", "  a0: &a0 [x]"]
    for level in range(1, levels + 1):
        lines.append(f"  a{level}: &a{level} [{', '.join([f'*a{level - 1}'] * fanout)}]")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------ YAML composition

def test_an_alias_bomb_is_refused_before_anything_walks_it(tmp_path):
    # 10**9 values once expanded: the old duplicate-key walk took ~400 s on this one
    line = _check(_file(tmp_path, GOOD + _bomb(9, 10)))
    assert f"over the limit of {MAX_YAML_NODES:,}" in line
    assert ": extra.a" in line


def test_aliases_that_expand_a_little_still_load(tmp_path):
    path = _file(tmp_path, GOOD.replace("goals: [[3, 0, 1]]", "goals: [&g [3, 0, 1], *g]"))
    assert load_scenario(path).drones[0].goals == ((3.0, 0.0, 1.0), (3.0, 0.0, 1.0))


@pytest.mark.parametrize("extra, key", [("&r [*r]", "extra[0]"), ("&r {a: *r}", "extra.a"),
                                        ("&r [1, [2, *r]]", "extra[1][1]")])
def test_a_recursive_alias_is_one_line(tmp_path, extra, key):
    path = _file(tmp_path, GOOD + f"extra: {extra}\n")
    line = _check(path)
    assert line == f"{path}:6: {key}: a recursive alias (an anchor used inside itself) cannot be read"


@pytest.mark.parametrize("depth", [MAX_YAML_DEPTH + 1, 1_000, 100_000])
def test_deep_nesting_is_one_line_not_a_recursion_error(tmp_path, depth):
    path = _file(tmp_path, GOOD + "extra: " + "[" * depth + "]" * depth + "\n")
    assert _check(path) == f"{path}:6: invalid YAML: nested deeper than {MAX_YAML_DEPTH} levels"


def test_aliases_cannot_nest_past_the_depth_limit(tmp_path):
    # each anchor one level deeper than the last: 200 levels through 2 of text
    chain = "".join(f"  c{i}: &c{i} [*c{i - 1}]\n" for i in range(1, 200))
    line = _check(_file(tmp_path, GOOD + "extra:\n  c0: &c0 [1]\n" + chain))
    assert line.endswith(f"nested deeper than {MAX_YAML_DEPTH} levels (aliases followed)")


def test_nesting_within_the_limit_loads(tmp_path):
    depth = MAX_YAML_DEPTH - 3   # the root mapping and the extra key take two levels
    path = _file(tmp_path, GOOD + "extra: " + "[" * depth + "]" * depth + "\n")
    with pytest.raises(ScenarioError, match="unknown key 'extra'"):
        load_scenario(path)


def test_a_whole_number_too_long_to_read(tmp_path):
    path = _file(tmp_path, GOOD + "extra: " + "1" * 5000 + "\n")
    assert _check(path) == f"{path}:6: extra: a number of 5,000 characters is out of range"


# ------------------------------------------------------------------------ text

@pytest.mark.parametrize("char, column", [("\0", 3), ("\x07", 3), ("\x1b", 3)])
def test_control_characters_in_the_file(tmp_path, char, column):
    path = _file(tmp_path, GOOD.replace("name: t", f"na{char}me: t"))
    assert _check(path) == (f"{path}:1: control character U+{ord(char):04X} (column {column}); "
                            "a scenario file is plain text")


def test_a_lone_surrogate_in_a_name_is_refused_at_load(tmp_path):
    path = _file(tmp_path, GOOD.replace("name: red", 'name: "r\\uD800d"'))
    assert _check(path) == f'{path}:5: drones[0].name: text with a lone surrogate (like "\\uD800") is not valid Unicode'


def test_a_file_over_the_size_limit_is_not_read(tmp_path):
    path = _file(tmp_path, GOOD + "#" + "x" * MAX_SCENARIO_BYTES + "\n")
    line = _check(path)
    assert line == f"{path}: {path.stat().st_size:,} bytes, over the 256 KiB limit of a scenario file"


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs here")
def test_a_fifo_is_refused_without_blocking(tmp_path):
    path = tmp_path / "pipe.yaml"
    os.mkfifo(path)
    assert _check(path) == f"{path}: not a regular file; a scenario file must be one"


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="no /dev/zero here")
def test_a_device_is_refused_without_reading_it():
    assert _check(Path("/dev/zero")) == "/dev/zero: not a regular file; a scenario file must be one"


def test_windows_line_ends_still_give_the_right_lines(tmp_path):
    path = tmp_path / "crlf.yaml"
    path.write_bytes(GOOD.replace("\n", "\r\n").replace("panel_size: 0.5", "panel_size: -1").encode())
    assert _check(path).startswith(f"{path}:3: guidance.panel_size: ")


# --------------------------------------------------------------- long strings

@pytest.mark.parametrize("old, key, line", [("name: t", "name", 1), ("name: red", "drones[0].name", 5)])
def test_names_are_capped(tmp_path, old, key, line):
    path = _file(tmp_path, GOOD.replace(old, old.split(":")[0] + ": " + "x" * 200_000, 1))
    message = _check(path)
    assert message.startswith(f"{path}:{line}: {key}: must be at most {NAME_MAX_CHARS} characters, got 200000: 'xxx")
    assert len(message) - len(str(path)) < 150       # the value is cut short; the path is the test's own


def test_a_name_at_the_cap_loads(tmp_path):
    assert load_scenario(_file(tmp_path, GOOD.replace("name: t", "name: " + "t" * NAME_MAX_CHARS))).name


@pytest.mark.parametrize("text", [
    GOOD + "mocap: {server: " + "9" * 900_000 + "}\n",            # a value the model's own check refuses
    GOOD + "k" * 900_000 + ": 1\n",                                 # an unknown key
    GOOD + "mocap: {server: [" + ", ".join(["1"] * 20_000) + "]}\n",   # a long list where text is wanted
    GOOD.replace("goals: [[3, 0, 1]]", "goals: [[3, 0, 1]], follow: " + "f" * 900_000),
])
def test_a_huge_value_never_makes_a_huge_line(tmp_path, text):
    assert len(_check(_file(tmp_path, text))) <= MAX_MESSAGE_CHARS


def test_the_schema_states_the_name_cap_the_loader_applies(tmp_path):
    result = runner.invoke(app, ["schema"])
    assert result.exit_code == 0
    schema = json.loads(result.stdout)
    document = yaml.safe_load(GOOD)
    jsonschema.validate(document, schema)
    for where in ("scenario", "drone"):
        long = yaml.safe_load(GOOD)
        (long if where == "scenario" else long["drones"][0])["name"] = "n" * (NAME_MAX_CHARS + 1)
        with pytest.raises(jsonschema.ValidationError, match="is too long"):
            jsonschema.validate(long, schema)
        with pytest.raises(ScenarioError, match=f"must be at most {NAME_MAX_CHARS} characters"):
            load_scenario(_file(tmp_path, yaml.safe_dump(long)))
    text = json.dumps(schema)
    assert text.count(f'"maxLength": {NAME_MAX_CHARS}') >= 5   # scenario, building, drone, follow, 2 targets


# --------------------------------------------------------- counts and sizes

def _drone(i: int) -> str:
    return f"  - {{name: d{i}, start: [{-4 + (i % 40) * 0.2:.1f}, {-4 + (i // 40) * 0.4:.1f}, 1], goals: [[3, 0, 1]]}}\n"


@pytest.mark.parametrize("text, key, limit", [
    (GOOD.replace("goals: [[3, 0, 1]]", "goals: [" + ", ".join(["[3, 0, 1]"] * (MAX_GOALS + 1)) + "]"),
     "drones[0].goals", MAX_GOALS),
    (GOOD.split("drones:")[0] + "drones:\n" + "".join(_drone(i) for i in range(MAX_DRONES + 1)),
     "drones", MAX_DRONES),
    (GOOD + "buildings:\n" + "".join(f"  - {{name: b{i}, shape: box, size: [0.1, 0.1, 0.1], center: [{i * 0.01}, 4, 0]}}\n"
                                     for i in range(MAX_BUILDINGS + 1)), "buildings", MAX_BUILDINGS),
])
def test_counts_are_capped_before_anything_is_meshed(tmp_path, text, key, limit):
    path = _file(tmp_path, text)
    assert _check(path).endswith(f": {key}: allows at most {limit} item(s), got {limit + 1}")


@pytest.mark.parametrize("building, key, message", [
    ("{name: b, shape: gate, width: 1, height: 1e308, thickness: 0.3, depth: 0.4, center: [0, 2, 0]}",
     "buildings[0].height", f"must be <= {MAX_LENGTH_M:g}, got 1e+308"),
    ("{name: b, shape: prism, sides: 6, radius: 1e-300, height: 1, center: [0, 2, 0]}",
     "buildings[0].radius", f"must be >= {MIN_LENGTH_M:g}, got 1e-300"),
    ("{name: b, shape: box, size: [1e308, 1e308, 1e308], center: [0, 2, 0]}",
     "buildings[0].size[0]", f"must be <= {MAX_LENGTH_M:g}, got 1e+308"),
    ("{name: b, shape: box, size: [1, 1, 1], center: [1e300, 2, 0]}",
     "buildings[0].center[0]", f"must be <= {COORDINATE_LIMIT_M:g}, got 1e+300"),
])
def test_dimensions_are_bounded_by_the_schema(tmp_path, building, key, message):
    path = _file(tmp_path, GOOD + f"buildings:\n  - {building}\n")
    assert _check(path) == f"{path}:7: {key}: {message}"
