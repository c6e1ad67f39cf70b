"""guidance.flow_panel_size: auto -- each grown body's panel size follows its own geometry, and what it costs.

The cost is measured as the angle between the commands at the automatic size
and at half of it (pgflow_cli.resolution), at points along the drones' legs.
"""

from pathlib import Path

import numpy as np
import pytest

from pgflow_cli.geometry import GeometryError, scene_meshes
from pgflow_cli.geometry.budget import MAX_GUIDANCE_PANELS
from pgflow_cli.geometry.resolution import (AUTO_PANELS, FEATURE_PANELS, MAX_AUTO_PANEL_M, auto_panel_sizes,
                                           feature_length)
from pgflow_cli.resolution import direction_errors
from pgflow_cli.scenario import load_scene, standoff
from pgflow_cli.scenario.models import Scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def _scenario(buildings, panel_size=0.25, **guidance) -> Scenario:
    return Scenario.model_validate({
        "name": "auto", "arena": {"bounds": [[-4.5, -4.5, 0], [4.5, 4.5, 4]]},
        "guidance": {"panel_size": panel_size, **guidance}, "buildings": buildings,
        "drones": [{"name": "red", "start": [-3, 0.2, 1], "goals": [[3, -0.2, 1]]},
                   {"name": "blue", "start": [0.3, -3, 1.2], "goals": [[-0.2, 3, 0.8]]}]})


BOX = {"name": "b", "shape": "box", "size": [1, 1, 2], "center": [0, 0, 0]}


def test_auto_follows_the_grown_body_not_the_clearance_mesh():
    fine = _scenario([BOX], panel_size=0.05)
    meshes = scene_meshes(fine, standoff(fine))
    # a 1 x 1 x 2 m box grown by 0.25 m: 1.5 m is its smallest feature, so the cap sets the size
    assert meshes[0].panel_size == pytest.approx(MAX_AUTO_PANEL_M)
    assert len(meshes[0].mesh.faces) < 1500
    old = _scenario([BOX], panel_size=0.03, flow_panel_size=None)       # null: the clearance mesh's size
    with pytest.raises(GeometryError, match=f"over the limit of {MAX_GUIDANCE_PANELS:,}.*raise guidance.panel_size"):
        scene_meshes(old, standoff(old))


def test_auto_resolves_a_ring_by_its_hole_and_tube():
    ring = {"name": "r", "shape": "torus", "major_radius": 0.9, "minor_radius": 0.15, "center": [0, 0, 1.5],
            "axis": [1, 0, 0]}
    scenario = _scenario([ring])
    # grown by 0.25 m: tube radius 0.4 m, hole 1.0 m across
    assert feature_length(scenario.buildings[0], standoff(scenario), scenario.base_dir) == pytest.approx(0.4)
    assert scene_meshes(scenario, standoff(scenario))[0].panel_size == pytest.approx(min(0.4 / FEATURE_PANELS,
                                                                                          MAX_AUTO_PANEL_M))


def test_auto_keeps_a_crowded_scene_within_its_budget():
    towers = [{"name": f"t{i}", "shape": "cylinder", "radius": 0.2, "height": 3.0, "center": [x, y, 0]}
              for i, (x, y) in enumerate((x, y) for x in (-3, -1.5, 0, 1.5, 3) for y in (-3, -1.5, 0, 1.5, 3))]
    scenario = _scenario(towers, panel_size=0.5)
    meshes = scene_meshes(scenario, standoff(scenario))
    # coarsened past the geometry's own choice (the 0.2 m cap; half the grown radius is 0.225 m) to the budget's estimate,
    # which thin cylinders' meshing overshoots by 2.7x (8100 panels): still within the hard limit
    assert 0.3 < min(m.panel_size for m in meshes) and max(m.panel_size for m in meshes) <= 0.5
    assert AUTO_PANELS < sum(len(m.mesh.faces) for m in meshes) <= MAX_GUIDANCE_PANELS


def test_the_budget_never_solves_a_scene_coarser_than_its_panel_size():
    # ten boxes at panel_size 0.3 (pgflow bench --setup's scene): the budget alone would take them to 0.5 m, where the
    # commands' p99 direction error was 49.6 degrees; auto stops at the scene's own panel_size (the old default)
    boxes = [{"name": f"b{i}", "shape": "box", "size": [1, 1, 2], "center": [3.0 * (i % 5) - 6, 3.0 * (i // 5), 0]}
             for i in range(10)]
    scenario = _scenario(boxes, panel_size=0.3)
    sizes = auto_panel_sizes(scenario, standoff(scenario), lambda building, h: 3 * 14.0 / h ** 2)
    assert sizes == pytest.approx([0.3] * 10)


@pytest.mark.parametrize("name, median_deg, p99_deg", [("paper_s2_gate.yaml", 0.5, 2.0),
                                                        ("paper_s1_hexagon.yaml", 0.5, 2.0)])
def test_auto_costs_little_command_direction_on_shipped_scenarios(name, median_deg, p99_deg):
    # measured: gate median 0.02, p99 0.35 (1746 panels); hexagon median 0.02, p99 0.93 (1044 panels)
    angles, facts = direction_errors(load_scene(SCENARIOS / name).scenario)
    assert facts["reference_panels"] > 2.5 * facts["panels"]
    assert len(angles) > 150
    assert np.median(angles) <= median_deg and np.percentile(angles, 99) <= p99_deg


def test_auto_costs_little_command_direction_around_a_box_at_a_fine_clearance_mesh():
    angles, facts = direction_errors(_scenario([BOX], panel_size=0.05))
    # measured: 1448 panels against 5064, median 0.02, p99 0.34 degrees
    assert facts["panels"] < 2000 and facts["reference_panels"] > 3 * facts["panels"]
    assert np.median(angles) <= 0.5 and np.percentile(angles, 99) <= 2.0


def test_check_prints_the_set_up_estimate_for_the_panels_guidance_solves(tmp_path):
    from typer.testing import CliRunner

    from pgflow_cli.cli import app
    from pgflow_cli.guidance.build import setup_estimate

    path = tmp_path / "box.yaml"
    path.write_text("name: box\narena: {bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]}\nguidance: {panel_size: 0.05}\n"
                    "buildings:\n  - {name: b, shape: box, size: [1, 1, 2], center: [0, 0, 0]}\n"
                    "drones:\n  - {name: red, start: [-3, 0, 1], goals: [[3, 0, 1]]}\n", encoding="utf-8")
    result = CliRunner().invoke(app, ["check", str(path)], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "(panel size 0.2 m); its set-up takes about 1 s and" in text, text
    # the fit reproduces what pgflow bench --setup measured (2184 panels: 0.6 s, 30 MiB; 5628: 1.1 s, 128 MiB;
    # 20736: 10.7 s, 1137 MiB)
    for panels, seconds, mib in ((2184, 0.6, 30), (5628, 1.1, 128), (20736, 10.7, 1137)):
        estimate_s, estimate_bytes = setup_estimate(panels, (panels,))
        assert estimate_s == pytest.approx(seconds, rel=0.2) and estimate_bytes / 2**20 == pytest.approx(mib, rel=0.2)
    # ten boxes of 534 panels: the tree, then A^-T's blocks (2.3-2.5 s and 300 MiB measured)
    estimate_s, estimate_bytes = setup_estimate(5340, (534,) * 10)
    assert estimate_s == pytest.approx(2.4, rel=0.2) and estimate_bytes / 2**20 == pytest.approx(300, rel=0.2)
    assert setup_estimate(5340, (534,) * 10)[0] > setup_estimate(5340, (5340,))[0] == setup_estimate(5340)[0]


def test_the_guidance_stage_states_the_panels_and_the_estimate():
    import dataclasses

    from pgflow_cli.cli.progress import GUIDANCE_STAGE, guidance_stage
    from pgflow_cli.guidance.build import setup_estimate

    scene = load_scene(SCENARIOS / "paper_s2_gate.yaml")
    text = guidance_stage(scene)
    assert text.startswith("building the guidance: ") and " panels, about " in text and "MiB" in text, text
    panels = int(text.split(": ")[1].split(" panels")[0].replace(",", ""))
    # 1746 grown faces, less the posts' bases on the ground
    assert 1500 < panels < 1746 and f"about {setup_estimate(panels, scene.guidance_bodies)[0]:.0f} s" in text
    assert guidance_stage(dataclasses.replace(scene, guidance_meshes=())) == GUIDANCE_STAGE


@pytest.mark.parametrize("value", ["fine", "0.0001", "true", "[0.2]", "2000"])
def test_a_bad_flow_panel_size_is_one_located_line(tmp_path, value):
    from typer.testing import CliRunner

    from pgflow_cli.cli import app

    path = tmp_path / "bad.yaml"
    path.write_text("name: bad\narena: {bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]}\n"
                    f"guidance: {{flow_panel_size: {value}}}\n"
                    "drones:\n  - {name: red, start: [-3, 0, 1], goals: [[3, 0, 1]]}\n", encoding="utf-8")
    result = CliRunner().invoke(app, ["check", str(path)])
    assert result.exit_code == 2
    assert result.stderr.startswith(f"{path}:3: guidance.flow_panel_size: expected auto, null or a panel size "
                                    "from 0.001 to 1000 m, got "), result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
