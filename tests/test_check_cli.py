"""`pgflow check` and `pgflow schema` through the real CLI (typer app and `python -m pgflow_cli`).

Every invalid scenario is written into a temporary folder from one valid base, and
the test asserts the exit code 2, the file name, the key path and the YAML line of
the one-line error.  Line numbers are read back from the written text, so a test
fails if the loader points at any other line.
"""

from __future__ import annotations

import copy
import json
import struct
import subprocess
import sys
from pathlib import Path

import pytest
import trimesh
import yaml
from typer.testing import CliRunner

from pgflow_cli.cli import app
from pgflow_cli.scenario.models import MAX_BUILDINGS, MAX_DRONES, MAX_LENGTH_M, MIN_LENGTH_M

SCENARIOS = sorted((Path(__file__).resolve().parents[1] / "scenarios").glob("*.yaml"))

# One box in the middle, drones on either side; coarse panels keep meshing fast.
BASE = {
    "name": "base",
    "arena": {"bounds": [[-4.5, -4.5, 0.0], [4.5, 4.5, 4.0]]},
    "guidance": {"rate_hz": 40, "speed": 0.5, "panel_size": 0.5},
    "buildings": [
        {"name": "block", "shape": "box", "size": [1.0, 1.0, 1.0], "center": [0.0, 0.0, 0.0]},
        {"name": "silo", "shape": "cylinder", "radius": 0.4, "height": 1.5, "center": [0.0, 3.0, 0.0]},
    ],
    "drones": [
        {"name": "red", "start": [-3.0, 0.0, 1.0], "goals": [[3.0, 0.0, 1.0]],
         "tello": {"ip": "192.168.1.61"}, "rigid_body": 1},
        {"name": "blue", "start": [3.0, 0.0, 1.0], "goals": [[-3.0, 0.0, 1.0]],
         "tello": {"ip": "192.168.1.62"}, "rigid_body": 2},
        {"name": "green", "start": [0.0, -3.0, 1.0], "follow": "star", "rigid_body": 3},
    ],
    "targets": [{"name": "star", "kind": "waypoints", "points": [[-2.0, -2.0, 1.0], [2.0, -2.0, 1.5]],
                 "speed": 0.2, "loop": True}],
}

runner = CliRunner()


def _write(folder: Path, data: dict, name: str = "scenario.yaml") -> tuple[Path, str]:
    text = yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
    path = folder / name
    path.write_text(text)
    return path, text


def _line(text: str, needle: str, after: str | None = None) -> int:
    """1-based number of the first line containing ``needle`` (after the first containing ``after``)."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if after in line) if after else 0
    return next(i for i, line in enumerate(lines[start:], start) if needle in line) + 1


def _check(path: Path, *extra: str):
    return runner.invoke(app, ["check", str(path), *extra])


def _error_line(result) -> str:
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.output
    return lines[0]


def _open_box_stl(folder: Path) -> Path:
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2], process=False)  # one side missing
    assert not open_box.is_watertight
    path = folder / "open_box.stl"
    open_box.export(path)
    return path


# ----------------------------------------------------------------- invalid files

def _set(path: tuple, value):
    def mutate(data: dict) -> None:
        node = data
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return mutate


def _rename(path: tuple, new_key: str):
    def mutate(data: dict) -> None:
        node = data
        for key in path[:-1]:
            node = node[key]
        node[new_key] = node.pop(path[-1])
    return mutate


def _drop(path: tuple):
    def mutate(data: dict) -> None:
        node = data
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]
    return mutate


# (id, mutation, expected key path, (needle, after) locating the line, words the message must contain)
INVALID = [
    ("unknown-key", _rename(("guidance", "speed"), "sped"), "guidance.sped", ("sped:", None),
     ["unknown key 'sped'", "did you mean 'speed'"]),
    ("rate-hz-500", _set(("guidance", "rate_hz"), 500), "guidance.rate_hz", ("rate_hz: 500", None),
     ["must be <= 200", "got 500"]),
    ("negative-radius", _set(("buildings", 1, "radius"), -1), "buildings[1].radius", ("radius: -1", None),
     ["must be >= 0.001", "got -1"]),
    ("wrong-type", _set(("drones", 0, "start"), [-3.0, "west", 1.0]), "drones[0].start[1]", ("west", None),
     ["expected a number", "'west'"]),
    ("short-point", _set(("drones", 1, "goals"), [[-3.0, 0.0]]), "drones[1].goals[0]", ("[-3.0, 0.0]", "blue"),
     ["expected 3 values, got 2"]),
    ("unknown-shape", _set(("buildings", 0, "shape"), "boxx"), "buildings[0].shape", ("shape: boxx", None),
     ["unknown shape 'boxx'", "did you mean 'box'"]),
    ("duplicate-drone-name", _set(("drones", 1, "name"), "red"), "drones[1].name", ("name: red", "rigid_body: 1"),
     ["duplicate drone name 'red'", "drones[0].name"]),
    ("duplicate-building-name", _set(("buildings", 1, "name"), "block"), "buildings[1].name",
     ("name: block", "size: [1.0, 1.0, 1.0]"), ["duplicate building name 'block'"]),
    ("duplicate-rigid-body", _set(("drones", 2, "rigid_body"), 1), "drones[2].rigid_body",
     ("rigid_body: 1", "green"), ["duplicate rigid_body id 1", "drones[0].rigid_body"]),
    ("duplicate-tello-ip", _set(("drones", 1, "tello", "ip"), "192.168.1.61"), "drones[1].tello.ip",
     ("ip: 192.168.1.61", "blue"), ["duplicate Tello address"]),
    ("bad-tello-ip", _set(("drones", 0, "tello", "ip"), "192.168.1.300"), "drones[0].tello.ip",
     ("192.168.1.300", None), ["IPv4", "'192.168.1.300'"]),
    ("bad-mocap-ip", _set(("arena", "mocap"), {"server": "motive.local"}), "arena.mocap.server",
     ("motive.local", None), ["IPv4"]),
    ("unknown-follow", _set(("drones", 2, "follow"), "starr"), "drones[2].follow", ("follow: starr", None),
     ["unknown target 'starr'", "did you mean 'star'"]),
    ("neither-goals-nor-follow", _drop(("drones", 2, "follow")), "drones[2]", ("name: green", None),
     ["needs goals", "or follow"]),
    ("goals-and-follow", _set(("drones", 0, "follow"), "star"), "drones[0].follow", ("follow: star", "red"),
     ["not both"]),
    ("bounds-min-above-max", _set(("arena", "bounds"), [[-4.5, 4.5, 0.0], [4.5, -4.5, 4.0]]), "arena.bounds",
     ("bounds:", None), ["min must be < max on y"]),
    ("goal-outside-arena", _set(("drones", 1, "goals"), [[-5.0, 0.0, 1.0]]), "drones[1].goals[0]",
     ("[-5.0, 0.0, 1.0]", None), ["outside the arena bounds"]),
    ("target-outside-arena", _set(("targets", 0, "points", 1), [2.0, -2.0, 4.5]), "targets[0].points[1]",
     ("[2.0, -2.0, 4.5]", None), ["outside the arena bounds"]),
    ("start-inside-building", _set(("drones", 0, "start"), [0.1, 0.2, 0.5]), "drones[0].start",
     ("[0.1, 0.2, 0.5]", None), ["inside building 'block'"]),
    ("goal-too-close-to-building", _set(("drones", 1, "goals"), [[-0.6, 0.0, 0.5]]), "drones[1].goals[0]",
     ("[-0.6, 0.0, 0.5]", None), ["0.10 m from building 'block'", "drone radius 0.15"]),
    ("target-inside-building", _set(("targets", 0, "points", 0), [0.0, 3.0, 1.0]), "targets[0].points[0]",
     ("[0.0, 3.0, 1.0]", None), ["inside building 'silo'"]),
    ("roof-start-too-low", _set(("drones", 0, "start"), [0.0, 0.0, 1.1]), "drones[0].start",
     ("[0.0, 0.0, 1.1]", None), ["0.10 m from building 'block'"]),
    ("overlapping-starts", _set(("drones", 1, "start"), [-3.0, 0.2, 1.0]), "drones[1].start",
     ("[-3.0, 0.2, 1.0]", None), ["overlaps drone 'red'"]),
    ("missing-mesh-file", lambda d: d["buildings"].append(
        {"name": "scan", "shape": "mesh", "file": "meshes/nope.stl", "center": [3.0, 3.0, 0.0]}),
     "buildings[2].file", ("meshes/nope.stl", None), ["mesh file not found", "nope.stl"]),
    ("missing-required-key", _drop(("buildings", 0, "size")), "buildings[0].size", ("name: block", None),
     ["required key missing"]),
    ("base-dir-not-a-key", _set(("base_dir",), "/etc"), "base_dir", ("base_dir:", None), ["unknown key 'base_dir'"]),
]


@pytest.mark.parametrize("case_id, mutate, key, where, words", INVALID, ids=[case[0] for case in INVALID])
def test_invalid_scenario_names_file_line_and_key(tmp_path, case_id, mutate, key, where, words):
    data = copy.deepcopy(BASE)
    mutate(data)
    path, text = _write(tmp_path, data, f"{case_id}.yaml")
    message = _error_line(_check(path))
    line = _line(text, *where)
    assert message.startswith(f"{path}:{line}: {key}: "), message
    for word in words:
        assert word in message, message


def test_non_watertight_mesh_file_is_refused_at_its_key(tmp_path):
    data = copy.deepcopy(BASE)
    stl = _open_box_stl(tmp_path)
    data["buildings"].append({"name": "scan", "shape": "mesh", "file": stl.name, "center": [3.0, 3.0, 0.0]})
    path, text = _write(tmp_path, data)
    message = _error_line(_check(path))
    assert message.startswith(f"{path}:{_line(text, 'open_box.stl')}: buildings[2].file: "), message
    assert "not watertight" in message and "'scan'" in message


def test_unreadable_mesh_file_is_refused_at_its_key(tmp_path):
    data = copy.deepcopy(BASE)
    (tmp_path / "garbage.stl").write_bytes(b"solid nothing\nthis is not an stl\n")
    data["buildings"].append({"name": "scan", "shape": "mesh", "file": "garbage.stl", "center": [3.0, 3.0, 0.0]})
    path, text = _write(tmp_path, data)
    message = _error_line(_check(path))
    assert message.startswith(f"{path}:{_line(text, 'garbage.stl')}: buildings[2].file: "), message
    assert "'scan'" in message


def test_buildings_touching_along_an_edge_are_refused_naming_both(tmp_path):
    data = copy.deepcopy(BASE)
    data["buildings"].append({"name": "annex", "shape": "box", "size": [1.0, 1.0, 1.0], "center": [1.0, 1.0, 0.0]})
    path, text = _write(tmp_path, data)
    message = _error_line(_check(path))
    assert message.startswith(f"{path}:{_line(text, 'name: annex')}: buildings[2]: "), message
    assert "'block'" in message and "'annex'" in message


def test_gate_too_narrow_for_the_guidance_standoff_is_refused(tmp_path):
    data = copy.deepcopy(BASE)
    # 0.4 m wide: a 0.15 m drone fits, but the guidance body (grown by 0.15 + 0.1 m) closes it
    data["buildings"].append({"name": "slot", "shape": "gate", "width": 0.4, "height": 1.6, "thickness": 0.2,
                              "depth": 0.3, "center": [2.5, -2.5, 0.0]})
    path, text = _write(tmp_path, data)
    message = _error_line(_check(path))
    assert message.startswith(f"{path}:{_line(text, 'name: slot')}: buildings[2]: "), message
    assert "opening closes" in message and "standoff" in message


def test_overlapping_buildings_are_merged_into_one_row(tmp_path):
    data = copy.deepcopy(BASE)
    data["buildings"].append({"name": "annex", "shape": "box", "size": [1.0, 1.0, 0.5], "center": [0.8, 0.3, 0.0]})
    path, _ = _write(tmp_path, data)
    result = _check(path)
    assert result.exit_code == 0, result.output
    row = next(line.split() for line in result.stdout.splitlines() if line.split()[:1] == ["block"])
    # 1 m^3 block + 0.5 m^3 annex - their 0.2 x 0.7 x 0.5 m overlap
    assert row == ["block", "box", "+", "box", row[4], "yes", "1.430", "0.5", "0.5", "annex"]
    assert "buildings[2]: touches or overlaps building 'block': merged into one solid 'block' + 'annex'" in result.stdout


def test_buildings_sharing_a_face_are_merged_with_a_located_warning(tmp_path):
    data = copy.deepcopy(BASE)
    # the block spans x in [-0.5, 0.5]: the annex's west face is the block's east face
    data["buildings"].append({"name": "annex", "shape": "box", "size": [1.0, 1.0, 1.0], "center": [1.0, 0.0, 0.0]})
    path, text = _write(tmp_path, data)
    result = _check(path)
    assert result.exit_code == 0, result.output
    assert result.stderr == ""
    warning = (f"warning: {path}:{_line(text, 'name: annex')}: buildings[2]: touches or overlaps building "
               "'block': merged into one solid 'block' + 'annex'")
    assert warning in " ".join(result.stdout.split()), result.stdout
    assert result.stdout.count("merged into one solid") == 1


def test_misspelt_key_in_block_mapping_beats_the_missing_key_it_causes(tmp_path):
    data = copy.deepcopy(BASE)
    data["buildings"][0]["sizee"] = data["buildings"][0].pop("size")
    path, text = _write(tmp_path, data)
    message = _error_line(_check(path))
    assert message.startswith(f"{path}:{_line(text, 'sizee')}: buildings[0].sizee: "), message
    assert "did you mean 'size'" in message


YAML_SYNTAX_ERROR = """\
name: broken
arena:
  bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]
drones:
  - name: red
    start: [-3, 0, 1]]
    goals: [[3, 0, 1]]
"""


def test_yaml_syntax_error_through_python_dash_m(tmp_path):
    """The installed entry point: exit 2, one line on stderr with the line of the stray bracket, no traceback."""
    path = tmp_path / "broken.yaml"
    path.write_text(YAML_SYNTAX_ERROR)
    out = subprocess.run([sys.executable, "-m", "pgflow_cli", "check", str(path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert out.stdout == ""
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr
    assert out.stderr.startswith(f"{path}:6: invalid YAML: "), out.stderr


@pytest.mark.parametrize("text, line, problem", [
    ("name: tabs\narena:\n\tbounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]\n", 3,
     "tabs are not allowed in YAML indentation; use spaces"),
    ("name: tabs\narena:\n  bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]\ndrones:\n  - name: red\n  \t start: [0, 0, 1]\n", 6,
     "tabs are not allowed in YAML indentation; use spaces"),
    ("name:\ttabs\n", 1, "a tab (column 6) cannot separate YAML values here; use spaces"),
])
def test_tabs_in_yaml_are_named_with_their_line(tmp_path, text, line, problem):
    path = tmp_path / "tabs.yaml"
    path.write_text(text)
    assert _error_line(_check(path)) == f"{path}:{line}: invalid YAML: {problem}"


def test_duplicate_yaml_key_names_both_lines(tmp_path):
    path = tmp_path / "twice.yaml"
    path.write_text(YAML_SYNTAX_ERROR.replace("start: [-3, 0, 1]]", "start: [-3, 0, 1]\n    start: [-2, 0, 1]"))
    message = _error_line(_check(path))
    assert message == f"{path}:7: drones[0].start: duplicate key 'start' (first given on line 6)"


def test_missing_file_exits_2(tmp_path):
    message = _error_line(_check(tmp_path / "nowhere.yaml"))
    assert message.startswith(f"{tmp_path / 'nowhere.yaml'}: cannot read")


# ------------------------------------------------------------------- valid files

def test_base_scenario_is_valid(tmp_path):
    path, _ = _write(tmp_path, BASE)
    result = _check(path)
    assert result.exit_code == 0, result.output
    assert result.stderr == ""
    assert "block" in result.stdout and "silo" in result.stdout and "follows star" in result.stdout


@pytest.mark.parametrize("path", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_shipped_scenarios_pass_check(path):
    result = _check(path)
    assert result.exit_code == 0, result.output
    assert f"valid: {path}" in result.stdout


def test_shipped_scenarios_cover_the_paper_and_the_through_holes():
    names = {p.stem for p in SCENARIOS}
    assert {"paper_s1_hexagon", "paper_s2_gate", "paper_s3_city", "paper_s4_moving_target",
            "ring", "tunnel"} <= names


def test_warnings_are_shown_with_their_line(tmp_path):
    data = copy.deepcopy(BASE)
    data["guidance"]["speed"] = 2.0            # fast for a Tello indoors
    data["drones"][1]["start"] = [-3.0, 0.45, 1.0]  # 0.45 m from red: not overlapping, but close
    path, text = _write(tmp_path, data)
    result = _check(path)
    assert result.exit_code == 0, result.output
    out = " ".join(result.stdout.split())
    assert f"{path}:{_line(text, 'speed: 2.0')}: guidance.speed: 2 m/s is fast" in out
    assert f"{path}:{_line(text, '[-3.0, 0.45, 1.0]')}: drones[1].start: only 0.45 m from drone 'red'" in out


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_plot_writes_a_png_of_the_scene(tmp_path):
    out = tmp_path / "scene.png"
    result = _check(SCENARIOS[0], "--plot", str(out))
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 20_000  # two views with panels, not an empty canvas
    assert _png_size(out) == (12 * 120, 6 * 120)  # 12 x 6 inches at 120 dpi


# ----------------------------------------------------------------------- schema

def _schema() -> dict:
    result = runner.invoke(app, ["schema"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_schema_has_the_shapes_bounds_and_no_internal_field():
    schema = _schema()
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert set(schema["required"]) >= {"name", "arena", "drones"}
    assert schema["additionalProperties"] is False
    items = schema["properties"]["buildings"]["items"]
    assert items["discriminator"]["propertyName"] == "shape"
    assert set(items["discriminator"]["mapping"]) == {"box", "prism", "cylinder", "gate", "torus", "tunnel", "mesh"}
    rate = schema["$defs"]["GuidanceConfig"]["properties"]["rate_hz"]
    assert (rate["minimum"], rate["maximum"]) == (1, 200)
    radius = schema["$defs"]["Cylinder"]["properties"]["radius"]
    assert (radius["minimum"], radius["maximum"]) == (MIN_LENGTH_M, MAX_LENGTH_M)
    assert schema["properties"]["drones"]["maxItems"] == MAX_DRONES
    assert schema["properties"]["buildings"]["maxItems"] == MAX_BUILDINGS
    assert "base_dir" not in json.dumps(schema)


def test_schema_validates_the_shipped_scenarios_and_rejects_bad_ones():
    from jsonschema import Draft202012Validator

    validator = Draft202012Validator(_schema())
    for path in SCENARIOS:
        assert list(validator.iter_errors(yaml.safe_load(path.read_text()))) == [], path
    bad = copy.deepcopy(BASE)
    bad["guidance"]["rate_hz"] = 500
    bad["buildings"][0]["sizee"] = bad["buildings"][0].pop("size")
    paths = sorted("/".join(map(str, error.absolute_path)) for error in validator.iter_errors(bad))
    assert paths == ["buildings/0", "guidance/rate_hz"]


NUMBERS = """\
name: numbers
arena: {{bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]}}
guidance: {{panel_size: 0.5, speed: {speed}, ground: {ground}}}
buildings:
  - {{name: hex, shape: prism, sides: {sides}, radius: 0.5, height: 1, center: [0, {y}, 0], yaw_deg: {yaw}}}
drones:
  - {{name: red, start: [-3, 0, 1], goals: [[3, 0, 1]]}}
"""
NUMBERS_OK = {"speed": "0.5", "ground": "true", "sides": "6", "y": "0", "yaw": "0"}
NUMBERS_LINE = {"speed": 3, "ground": 3, "sides": 5, "y": 5, "yaw": 5}


@pytest.mark.parametrize("key, value, valid", [
    ("yaw", "1e308", False), ("yaw", "1e3", False), ("yaw", '"1e3"', False), ("yaw", ".inf", False),
    ("yaw", "-.inf", False), ("yaw", ".nan", False), ("yaw", "720", False), ("yaw", "-360.5", False),
    ("yaw", "-360", True), ("yaw", "360", True), ("yaw", "1e2", True), ("yaw", "2.5e1", True), ("yaw", "45", True),
    ("yaw", "true", False), ("yaw", '"45"', False),
    ("speed", "5e-1", True), ("speed", ".inf", False), ("speed", '"0.5"', False), ("speed", "1e400", False),
    ("y", ".nan", False), ("y", "-1e1", True), ("y", "1.5e0", True),
    ("sides", "6.0", True), ("sides", "6.5", False), ("sides", '"6"', False), ("sides", "true", False),
    ("ground", '"true"', False), ("ground", "1", False), ("ground", "false", True),
])
def test_the_loader_and_the_json_schema_agree(tmp_path, key, value, valid):
    """What the loader accepts is what `pgflow schema` accepts, for the file as YAML 1.2 reads it (as editors do)."""
    from jsonschema import Draft202012Validator

    from pgflow_cli.scenario import ScenarioError, load_scenario
    from pgflow_cli.scenario.load import yaml_loader

    text = NUMBERS.format(**{**NUMBERS_OK, key: value})
    path = tmp_path / "numbers.yaml"
    path.write_text(text)
    try:
        load_scenario(path)
        loader_error = None
    except ScenarioError as error:
        loader_error = str(error)
    schema_errors = [error.message for error in Draft202012Validator(_schema()).iter_errors(
        yaml.load(text, Loader=yaml_loader()))]
    assert (loader_error is None, not schema_errors) == (valid, valid), (loader_error, schema_errors)
    if not valid:
        assert loader_error.startswith(f"{path}:{NUMBERS_LINE[key]}: "), loader_error


@pytest.mark.parametrize("value, problem", [
    ("1e308", "must be <= 360, got 1e+308"), ('"1e3"', "expected a number, got '1e3' (drop the quotes)"),
    (".nan", "expected a finite number, got nan"),
])
def test_yaw_errors_say_what_is_wrong(tmp_path, value, problem):
    path = tmp_path / "yaw.yaml"
    path.write_text(NUMBERS.format(**{**NUMBERS_OK, "yaw": value}))
    assert _error_line(_check(path)) == f"{path}:5: buildings[0].yaw_deg: {problem}"


def test_check_counts_the_panels_guidance_solves_at_the_flow_panel_size(tmp_path):
    from pgflow_cli.guidance import Guidance
    from pgflow_cli.scenario import load_scenario

    data = copy.deepcopy(BASE)
    data["guidance"]["flow_panel_size"] = 0.8
    path, _ = _write(tmp_path, data)
    result = _check(path)
    assert result.exit_code == 0, result.output
    solved = len(Guidance.from_scenario(load_scenario(path)).triangles)   # base faces on the ground excluded
    caption = " ".join(result.stdout.split())                            # however rich wrapped it
    assert f"guidance solves {solved} panels of the bodies grown by 0.25 m (panel size 0.8 m)" in caption


def test_check_caption_and_warning_count_the_same_guidance_panels(tmp_path):
    """Issue 12: the caption counted the grown bodies less their bases on the ground, the warning every face."""
    from pgflow_cli.guidance import Guidance
    from pgflow_cli.scenario import load_scenario

    data = copy.deepcopy(BASE)
    data["guidance"]["panel_size"] = 0.2
    data["guidance"]["flow_panel_size"] = None           # the grown bodies at panel_size: auto would budget them
    data["buildings"][0]["size"] = [4.0, 2.0, 1.5]       # a broad base on the ground: many faces the ground replaces
    data["buildings"][1]["center"] = [0.0, 3.5, 0.0]
    path, _ = _write(tmp_path, data)
    result = _check(path)
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    solved = len(Guidance.from_scenario(load_scenario(path)).triangles)
    assert solved > 3000                                                 # over the warning's threshold
    assert f"guidance solves {solved} panels of the bodies grown" in text
    assert f"buildings: guidance solves {solved} panels: the O(n^2) solve" in text
