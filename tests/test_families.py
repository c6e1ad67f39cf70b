"""The fair-scene family: seeded, and every scene keeps the spacing it promises."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from pgflow_cli.families import GATE_THICKNESS_M, FairScenes, fair_scene
from pgflow_cli.scenario.models import Scenario
from pgflow_cli.sweep import load_campaign


def footprint_radius(building: dict) -> float:
    """The radius of the disc around a building's footprint (its corners for a box and a gate)."""
    if building["shape"] == "box":
        return math.hypot(*building["size"][:2]) / 2
    if building["shape"] == "gate":
        return math.hypot(building["width"] / 2 + GATE_THICKNESS_M, building["depth"] / 2)
    return building["radius"]


def test_the_same_seed_gives_the_same_scene_and_another_seed_another():
    assert fair_scene(5) == fair_scene(5)
    assert fair_scene(5) != fair_scene(6)


@pytest.mark.parametrize("seed", range(40))
def test_a_fair_scene_keeps_its_spacing(seed):
    family = FairScenes()
    scene = fair_scene(seed, family)
    Scenario.model_validate(scene)
    buildings, drones = scene["buildings"], scene["drones"]
    assert 1 <= len(buildings) <= 7 and 1 <= len(drones) <= 8
    assert np.allclose(scene["arena"]["bounds"], [[-5, -5, 0], [5, 5, 4]])
    for one, other in itertools.combinations(buildings, 2):
        gap = math.dist(one["center"][:2], other["center"][:2]) - footprint_radius(one) - footprint_radius(other)
        assert gap >= 1.0 - 1e-9
    for building in buildings:
        height = building.get("height", building.get("size", [0, 0, 0])[-1])
        assert 0.5 <= 2 * footprint_radius(building) <= 1.8 * math.sqrt(2) + 1e-9
        assert 0.5 <= height <= 3.0 and building["shape"] in ("box", "cylinder", "prism", "gate")
        assert building["shape"] != "prism" or 3 <= building["sides"] <= 8
    points = [p for drone in drones for p in (drone["start"], *drone["goals"])]
    for point in points:
        assert max(abs(point[0]), abs(point[1])) >= 4.0 - 1e-9      # near a wall
        for building in buildings:
            assert math.dist(point[:2], building["center"][:2]) - footprint_radius(building) >= 0.7 - 1e-9
    assert all(math.dist(a, b) >= 0.9 - 1e-9 for a, b in itertools.combinations(points, 2))
    for drone in drones:      # crossing: the goal lies on the far side of the centre
        assert np.dot(drone["start"][:2], drone["goals"][0][:2]) < 0


def test_a_family_sweep_flies_the_same_scenes_in_every_cell(tmp_path):
    path = tmp_path / "fair.yaml"
    path.write_text("family: {name: fair, drones: [2, 3]}\nruns: 3\nseed: 4\nvary:\n  guidance.speed: [0.4, 0.6]\n")
    specs = load_campaign(path).specs
    scenes = {}
    for spec in specs:
        assert spec.data["guidance"]["speed"] == (0.4, 0.6)[spec.cell] and 2 <= len(spec.data["drones"]) <= 3
        scenes.setdefault(spec.run, []).append({k: v for k, v in spec.data.items() if k != "guidance"})
    assert all(first == second for first, second in scenes.values())
    assert len({spec.data["name"] for spec in specs}) == 3
