"""The scenario loader as a library: typed models, located errors, located warnings."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pydantic
import pytest

from pgflow_cli.scenario import (Box, Gate, RandomWalkTarget, Scenario, ScenarioError, load_scenario,
                                 load_scene, scenario_json_schema)

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"

HEAD = """\
name: t
arena: {bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]}
guidance: {panel_size: 0.5}
"""
ONE_DRONE = """\
drones:
  - {name: red, start: [-3, 0, 1], goals: [[3, 0, 1]]}
"""


def _file(tmp_path: Path, text: str, name: str = "s.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _error(path: Path) -> ScenarioError:
    with pytest.raises(ScenarioError) as caught:
        load_scenario(path)
    return caught.value


def test_paper_s1_loads_into_typed_frozen_models():
    scenario = load_scenario(SCENARIOS / "paper_s1_hexagon.yaml")
    red, blue = scenario.drones
    assert red.start == (-4.0, 2.0, 1.0) and red.goals == ((4.0, 2.0, 1.0), (-4.0, 2.0, 1.0))
    assert blue.start == (4.0, 2.0, 1.0) and blue.goals == ((-4.0, 2.0, 1.0), (4.0, 2.0, 1.0))
    assert (red.tello.ip, red.rigid_body, blue.rigid_body) == ("192.168.1.61", 1, 2)
    (hexagon,) = scenario.buildings
    assert (hexagon.shape, hexagon.sides, hexagon.center) == ("prism", 6, (0.0, 2.0, 0.0))
    assert scenario.base_dir == SCENARIOS
    assert "base_dir" not in scenario.model_dump()
    with pytest.raises(pydantic.ValidationError):
        scenario.name = "changed"
    assert hash(scenario) == hash(load_scenario(SCENARIOS / "paper_s1_hexagon.yaml"))


def test_s2_gate_opening_passes_a_drone_along_the_flight_path():
    scenario = load_scenario(SCENARIOS / "paper_s2_gate.yaml")
    (gate,) = scenario.buildings
    assert isinstance(gate, Gate) and gate.yaw_deg == 0.0  # passage along x, the drones' direction
    red = scenario.drones[0]
    assert gate.width >= 4 * red.radius and gate.height > red.start[2] + 2 * red.radius
    assert gate.center[1] == red.start[1] == red.goals[0][1]  # the gate stands on their path


def test_s4_roof_starts_sit_just_above_their_roofs():
    scene = load_scene(SCENARIOS / "paper_s4_moving_target.yaml")
    roofs = {b.name: b for b in scene.scenario.buildings if isinstance(b, Box)}
    drones = {d.name: d for d in scene.scenario.drones}
    for drone, roof in (("red", "red-roof"), ("green", "green-roof")):
        box = roofs[roof]
        assert drones[drone].start[:2] == box.center[:2]
        margin = drones[drone].start[2] - box.size[2]
        assert drones[drone].radius < margin <= 0.3
    (target,) = scene.scenario.targets
    assert isinstance(target, RandomWalkTarget) and {d.follow for d in drones.values()} == {target.name}


def test_error_carries_path_key_and_line(tmp_path):
    path = _file(tmp_path, HEAD + textwrap.dedent("""\
        buildings:
          - name: hut
            shape: cylinder
            radius: 0.5
            height: 0
            center: [0, 0, 0]
        """) + ONE_DRONE)
    error = _error(path)
    assert (error.path, error.key, error.line) == (path, "buildings[0].height", 8)
    assert str(error) == f"{path}:8: buildings[0].height: must be >= 0.001, got 0"


def test_target_kind_tag_is_not_part_of_the_key_path(tmp_path):
    path = _file(tmp_path, HEAD + textwrap.dedent("""\
        drones:
          - {name: red, start: [-3, 0, 1], follow: star}
        targets:
          - {name: star, kind: random_walk, start: [0, 0, 1], speed: -0.3}
        """))
    assert str(_error(path)) == f"{path}:7: targets[0].speed: must be > 0, got -0.3"


def test_unclosed_flow_mapping_points_at_where_it_started(tmp_path):
    path = _file(tmp_path, "name: t\narena: {bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]\n" + ONE_DRONE)
    message = str(_error(path))
    assert message.startswith(f"{path}:3: invalid YAML: ") and "started on line 2" in message


@pytest.mark.parametrize("text, expected", [
    ("", "expected a mapping with name, arena and drones, got an empty file"),
    ("- 1\n- 2\n", "expected a mapping with name, arena and drones, got [1, 2]"),
])
def test_top_level_must_be_a_mapping(tmp_path, text, expected):
    path = _file(tmp_path, text)
    assert str(_error(path)) == f"{path}:1: {expected}"


def test_non_utf8_file(tmp_path):
    path = tmp_path / "latin1.yaml"
    path.write_bytes("name: caf\xe9\n".encode("latin-1"))
    assert str(_error(path)).startswith(f"{path}: not UTF-8 text")


@pytest.mark.parametrize("building, key, words", [
    ("{name: ring, shape: torus, major_radius: 0.5, minor_radius: 0.5, center: [0, 0, 1.5]}",
     "buildings[0].minor_radius", "must be < major_radius 0.5"),
    ("{name: ring, shape: torus, major_radius: 0.5, minor_radius: 0.1, center: [0, 0, 1.5], axis: [0, 0, 0]}",
     "buildings[0].axis", "non-zero direction"),
    ("{name: tube, shape: tunnel, size: [2, 1, 1], opening: [1.2, 0.5], center: [0, 0, 0]}",
     "buildings[0].opening", "smaller than the block's width and height 1 x 1"),
    ("{name: hut, shape: prism, sides: 6.5, radius: 1, height: 1, center: [0, 0, 0]}",
     "buildings[0].sides", "expected a whole number, got 6.5"),
    ("{name: '', shape: box, size: [1, 1, 1], center: [0, 0, 0]}", "buildings[0].name", "must not be empty"),
    ("{name: hut, center: [0, 0, 0]}", "buildings[0].shape", "required key missing: one of box, cylinder"),
])
def test_building_field_checks(tmp_path, building, key, words):
    path = _file(tmp_path, HEAD + "buildings:\n  - " + building + "\n" + ONE_DRONE)
    message = str(_error(path))
    assert message.startswith(f"{path}:5: {key}: ") and words in message, message


@pytest.mark.parametrize("mocap, key, words", [
    ("{server: 10.0.0.1, group: 10.0.0.2}", "arena.mocap.group", "multicast"),
    ("{server: 10.0.0.1, up_axis: x}", "arena.mocap.up_axis", "expected 'y' or 'z', got 'x'"),
    ("{server: 10.0.0.1, data_port: 70000}", "arena.mocap.data_port", "must be <= 65535, got 70000"),
])
def test_mocap_checks(tmp_path, mocap, key, words):
    path = _file(tmp_path, "name: t\narena:\n  bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]\n"
                           f"  mocap: {mocap}\n" + ONE_DRONE)
    message = str(_error(path))
    assert message.startswith(f"{path}:4: {key}: ") and words in message, message


def test_scenario_name_cannot_escape_the_log_folder(tmp_path):
    path = _file(tmp_path, "name: ../../etc\narena: {bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]}\n" + ONE_DRONE)
    assert str(_error(path)).startswith(f"{path}:1: name: must not contain '/'")


def test_random_walk_start_inside_a_building(tmp_path):
    path = _file(tmp_path, HEAD + textwrap.dedent("""\
        buildings:
          - {name: hut, shape: box, size: [1, 1, 1], center: [0, 0, 0]}
        drones:
          - {name: red, start: [-3, 0, 1], follow: star}
        targets:
          - {name: star, kind: random_walk, start: [0.2, 0, 0.5], speed: 0.2, seed: 3}
        """))
    assert str(_error(path)) == f"{path}:9: targets[0].start: (0.2, 0, 0.5) is inside building 'hut'"


def test_warnings_name_key_and_line(tmp_path):
    path = _file(tmp_path, textwrap.dedent("""\
        name: risky
        arena: {bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 1.8]]}
        guidance: {panel_size: 0.5, speed: 0.3, ground: false}
        buildings:
          - {name: arch, shape: gate, width: 1.4, height: 1.6, thickness: 0.2, depth: 0.3, center: [0, 0, 0]}
        drones:
          - {name: red, start: [-4.4, 0, 1], goals: [[0.4, 0.8, 1]], tello: {ip: 192.168.1.61}}
          - {name: blue, start: [3, 0, 1], follow: star}
        targets:
          - {name: star, kind: waypoints, points: [[2, 2, 1]], speed: 0.4}
        """))
    scene = load_scene(path)
    assert all(w.path == path and str(w).startswith(f"{path}:{w.line}: {w.key}: ") for w in scene.warnings)

    def warned(key: str, line: int, words: str) -> bool:
        return any((w.key, w.line) == (key, line) and words in w.message for w in scene.warnings)

    assert warned("buildings[0]", 5, "panel size lowered from 0.5 to 0.2 m")
    assert warned("buildings[0]", 5, "reaches the arena ceiling (1.8 m)")
    assert warned("guidance.ground", 3, "below z = 0")
    assert warned("drones[0].start", 7, "within the drone radius (0.15 m) of the arena boundary")
    assert warned("drones[0].goals[0]", 7, "0.25 m from building 'arch': closer than the drone radius plus "
                                          "arrival_radius (0.3 m)")
    assert warned("drones[1].follow", 8, "not slower than guidance.speed 0.3 m/s")
    assert warned("arena", 2, "arena.mocap is missing")
    assert warned("drones[0].tello", 7, "without a rigid_body id")
    assert len(scene.warnings) == 8
    (gate,) = scene.meshes
    assert gate.panel_size == pytest.approx(0.2) and gate.min_thickness == pytest.approx(0.2)


def test_shipped_scenarios_give_no_warnings():
    for path in sorted(SCENARIOS.glob("*.yaml")):
        scene = load_scene(path)
        assert scene.warnings == (), (path, [str(w) for w in scene.warnings])
        assert sum(len(mesh.mesh.faces) for mesh in scene.meshes) <= 2000, path


def test_python_api_builds_scenarios_without_files():
    scenario = Scenario.model_validate({
        "name": "api", "arena": {"bounds": [[0, 0, 0], [1, 1, 1]]},
        "drones": [{"name": "a", "start": [0.5, 0.5, 0.5], "goals": [[0.6, 0.5, 0.5]]}]})
    assert scenario.guidance.rate_hz == 40.0 and scenario.base_dir == Path(".")
    assert "base_dir" not in str(scenario_json_schema())


@pytest.mark.parametrize("guidance, line, got", [
    ("guidance: {panel_size: 0.5, freestream: [0.2, 0, 0.1]}\n", 3, "[0.2, 0, 0.1]"),
    ("guidance:\n  panel_size: 0.5\n  ground: true\n  freestream: [0, 0, -0.3]\n", 3, "[0, 0, -0.3]"),
])
def test_a_vertical_freestream_over_the_ground_is_a_located_error(tmp_path, guidance, line, got):
    path = _file(tmp_path, "name: t\narena: {bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]}\n" + guidance + ONE_DRONE)
    error = _error(path)
    assert (error.key, error.line) == ("guidance", line)
    assert str(error) == (f"{path}:{line}: guidance: freestream must be horizontal when ground is on "
                          f"(a vertical stream would cross the ground wall), got {got}")


def test_a_vertical_freestream_without_the_ground_loads(tmp_path):
    path = _file(tmp_path, "name: t\narena: {bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]}\n"
                           "guidance: {ground: false, freestream: [0, 0, 0.1]}\n" + ONE_DRONE)
    assert load_scenario(path).guidance.freestream == (0.0, 0.0, 0.1)
