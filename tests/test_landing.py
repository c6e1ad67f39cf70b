"""Safe landing (issue 13 item 5) and the lost drone's source (item 6): footprints, spots, missions, sim.

Footprint distances are checked against the closed form of a hexagon and a box; a simulated drone
whose last goal is above a roof moves off it and lands beside it, not on it.
"""

import math

import numpy as np
import pytest

from pgflow_cli.geometry import scene_meshes
from pgflow_cli.landing import Footprints, SafeLanding
from pgflow_cli.logs import read_events, read_log
from pgflow_cli.loop import Loop, State
from pgflow_cli.missions import MissionConfig, Missions
from pgflow_cli.scenario import SimConfig, load_scenario
from pgflow_cli.sim import SimulatedDrones, run_sim

HEX_R = 0.6                                  # circumradius, m
APOTHEM = HEX_R * math.cos(math.radians(30))
BOX = (1.0, 2.0)                             # x, y size of the box, centred at (2, -1)

SCENE = f"""
name: roof-landing
arena: {{bounds: [[-3, -3, 0], [3, 3, 2.5]]}}
guidance: {{rate_hz: 40, speed: 0.8, arrival_radius: 0.15, panel_size: 0.25, ground: true}}
sim: {{land_speed_mps: 1.0, duration_s: 30}}
buildings:
  - {{name: hex, shape: prism, sides: 6, radius: {HEX_R}, height: 0.5, center: [0, 0, 0]}}
  - {{name: block, shape: box, size: [{BOX[0]}, {BOX[1]}, 1.0], center: [2, -1, 0]}}
drones:
  - {{name: red, start: [-2, 0, 1], goals: [[0.05, 0.02, 1.2]]}}
  - {{name: blue, start: [-2, -2.4, 1], goals: [[-1, -2.4, 1]]}}
"""


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    path = tmp_path_factory.mktemp("landing") / "roof.yaml"
    path.write_text(SCENE)
    return load_scenario(path)


@pytest.fixture(scope="module")
def footprints(scenario):
    return Footprints.from_meshes(scene_meshes(scenario))


def test_footprint_distances_match_the_closed_form_of_a_hexagon_and_a_box(footprints):
    assert footprints.names == ("hex", "block")
    # hexagon with a vertex on +x: edge normals at 30 + 60 k degrees, vertices at 60 k
    out = np.array([[math.cos(math.radians(30)), math.sin(math.radians(30))],
                    [0.0, -1.0], [-1.0, 0.0]]) * 0.9
    d, k = footprints.distance(out)
    assert np.allclose(d, [0.9 - APOTHEM, 0.9 - APOTHEM, 0.9 - HEX_R], atol=1e-9) and list(k) == [0, 0, 0]
    # the box: beside a face, beyond a corner, inside
    d, k = footprints.distance(np.array([[2.0, 0.4], [2.9, -2.4], [2.2, -1.3]]))
    assert np.allclose(d, [0.4, math.hypot(0.4, 0.4), 0.0], atol=1e-9) and list(k) == [1, 1, 1]
    d, _ = footprints.distance(np.array([[0.1, -0.2], [APOTHEM, 0.0]]))
    assert np.allclose(d, [0.0, 0.0], atol=1e-12)
    # with no buildings nothing is ever near one
    none = Footprints(np.zeros((0, 3, 2)), np.zeros(0, dtype=int), ())
    assert np.all(np.isinf(none.distance(np.zeros((2, 2)))[0]))


def test_the_spot_is_the_nearest_clear_one_within_a_ring_and_past_the_edge(footprints):
    clear = 0.3
    box = np.array([[-2.7, -2.7, -np.inf], [2.7, 2.7, 2.2]])
    landing = SafeLanding(["a"], footprints, np.array([clear]), box, timeout_s=5.0)
    blocked, k = landing.blocked(np.array([0]), np.array([[0.0, 0.0, 1.0]]))
    assert blocked[0] and k[0] == 0
    spot = landing.spot(0, np.array([0.0, 0.0, 1.0]))
    # the true nearest clear spot from the centre is APOTHEM + clear away along an edge normal; the search
    # lands on the first clear ring (5 cm rings) and goes 10 cm further on
    distance = math.hypot(*spot[:2])
    assert APOTHEM + clear + 0.1 <= distance <= APOTHEM + clear + 0.1 + 0.05 + 1e-9
    angle = math.degrees(math.atan2(spot[1], spot[0])) % 60
    assert abs(angle - 30) <= 5 + 1e-9 and spot[2] == 1.0
    assert footprints.distance(spot[:2])[0][0] >= clear
    # above the box's north end it goes north; above its east half it would go east, but there the fence
    # (x <= 2.7 - clear) leaves no room: it goes west, across the box
    north = landing.spot(0, np.array([2.0, -0.2, 1.5]))
    assert north[1] >= clear and abs(north[0] - 2.0) < 0.05
    west = landing.spot(0, np.array([2.3, -1.0, 1.5]))
    assert west[0] <= 1.5 - clear and abs(west[1] + 1.0) < 0.05
    # a drone already clear needs no spot: not blocked
    assert not landing.blocked(np.array([0]), np.array([[-1.5, 0.0, 1.0]]))[0][0]


def test_no_clear_spot_inside_the_fence_lands_straight_down_and_says_so(footprints):
    tight = np.array([[-0.7, -0.7, -np.inf], [0.7, 0.7, 2.0]])   # the fence barely larger than the hexagon
    landing = SafeLanding(["a"], footprints, np.array([0.3]), tight, timeout_s=5.0)
    assert landing.spot(0, np.array([0.0, 0.0, 1.0])) is None
    missions = Missions(["a"], np.array([[0.0, 0.0, 1.0]]), [[[0.5, 0.5, 1.0]]], [None], {},
                        MissionConfig(hover_s=0.0), landing=landing)
    missions.update(0, 0.0, np.array([[0.0, 0.0, 1.0]]))
    events = missions.land(np.array([True]), 1, 0.025)
    assert missions.states[0] == State.LANDING
    assert [e.kind for e in events] == ["landing_unguided"] and "no clear spot" in events[0].detail


def hex_landing(footprints, timeout_s=5.0, stale=None):
    box = np.array([[-2.7, -2.7, -np.inf], [2.7, 2.7, 2.2]])
    landing = SafeLanding(["a", "b"], footprints, np.array([0.3, 0.3]), box, timeout_s)
    starts = np.array([[0.0, 0.0, 1.0], [-2.0, 2.0, 1.0]])
    missions = Missions(["a", "b"], starts, [[[2.5, 2.5, 1.0]], [[-2.0, 1.0, 1.0]]], [None, None], {},
                        MissionConfig(), landing=landing, stale=stale)
    return missions, starts


def test_land_moves_a_drone_off_a_roof_and_lands_it_once_clear(footprints):
    missions, starts = hex_landing(footprints)
    missions.update(0, 0.0, starts)
    events = missions.land(np.array([True, True]), 0, 0.0)
    assert list(missions.states) == [State.CLEARING, State.LANDING]     # b is clear: straight down
    assert [(e.kind, e.drones) for e in events] == [("landing_offset", ("a",))]
    assert "above building hex" in events[0].detail
    goals, _ = missions.update(1, 0.025, starts)
    spot = goals[0]
    assert spot[2] == 1.0 and math.hypot(*spot[:2]) > APOTHEM + 0.3
    assert missions.land(np.array([True, True]), 1, 0.025) == [] and missions.states[0] == State.CLEARING
    # half way out it is still over the grown footprint; at the spot it is clear and lands
    goals, events = missions.update(2, 0.05, np.array([0.5 * spot, starts[1]]))
    assert missions.states[0] == State.CLEARING and events == []
    _, events = missions.update(3, 0.075, np.array([spot, starts[1]]))
    assert missions.states[0] == State.LANDING and [e.kind for e in events] == ["landing_clear"]


def test_a_stale_pose_or_the_time_bound_lands_it_where_it_is(footprints):
    stale = np.array([True, False])
    missions, starts = hex_landing(footprints, stale=lambda: stale)
    missions.update(0, 0.0, starts)
    events = missions.land(np.array([True, False]), 0, 0.0)
    assert missions.states[0] == State.LANDING and "its pose is stale" in events[0].detail
    # fresh when sent, stale on the way: straight down from there
    stale[0] = False
    missions, starts = hex_landing(footprints, stale=lambda: stale)
    missions.update(0, 0.0, starts)
    missions.land(np.array([True, False]), 0, 0.0)
    stale[0] = True
    _, events = missions.update(1, 0.025, starts)
    assert missions.states[0] == State.LANDING and [e.kind for e in events] == ["landing_unguided"]
    # never clear (held on the roof): straight down once fly.landing_offset_s is over, not before
    stale[0] = False
    missions, starts = hex_landing(footprints, timeout_s=0.5)
    missions.update(0, 0.0, starts)
    missions.land(np.array([True, False]), 0, 0.0)
    missions.update(19, 0.475, starts)
    assert missions.states[0] == State.CLEARING
    _, events = missions.update(20, 0.5, starts)
    assert missions.states[0] == State.LANDING and "not clear after 0.50 s" in events[0].detail


def test_sim_lands_a_drone_beside_the_roof_of_its_last_goal(scenario, tmp_path):
    run = run_sim(scenario, out_dir=tmp_path)
    flight, events = read_log(run.folder), read_events(run.folder)
    kinds = [(e.kind, e.drones) for e in events]
    assert not [k for k in kinds if k[0].startswith("collision")], kinds
    assert ("landing_offset", ("red",)) in kinds and ("landing_clear", ("red",)) in kinds
    red = flight.states[:, 0]
    clearing = np.flatnonzero(red == State.CLEARING)
    assert len(clearing) and np.all(red[clearing[-1] + 1:clearing[-1] + 2] == State.LANDING)
    assert red[-1] == State.LANDED and run.result.reason == "done"
    footprints = Footprints.from_meshes(scene_meshes(scenario))
    clear = scenario.drones[0].radius + scenario.fly.landing_margin_m
    # clear when it began to descend, and clear where it touched down
    began = clearing[-1] + 1
    assert footprints.distance(flight.positions[began, 0, :2])[0][0] >= clear
    assert footprints.distance(flight.positions[-1, 0, :2])[0][0] >= clear
    # guided there at no more than the cruise speed, at its height
    speed = np.linalg.norm(flight.commands[clearing, 0], axis=1)
    assert speed.max() <= scenario.guidance.speed + 1e-9
    assert np.ptp(flight.positions[clearing, 0, 2]) < 0.15
    # the clearing commands are the guidance's own: replay --resimulate recomputes them exactly
    from pgflow_cli.guidance import Guidance
    from pgflow_cli.report import resimulate

    check = resimulate(flight, Guidance.from_scenario(scenario))
    flying = np.count_nonzero(np.isin(flight.states, (State.FLYING, State.FOLLOWING)))
    assert check.max_difference_mps == 0.0 and check.commands_compared == flying + len(clearing)
    # blue, already clear, came straight down (no offset)
    assert not [k for k in kinds if k[1] == ("blue",) and k[0].startswith("landing_")]


class Watch:
    """A guidance law that records the positions it is asked about (and flies nowhere)."""

    def __init__(self):
        self.seen = []

    def commands(self, positions, goals):
        self.seen.append(np.array(positions))
        return np.ones_like(positions)


def test_a_drone_presumed_down_is_no_source_for_the_others():
    starts = np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 1.0]])
    lost = np.array([False, False])
    drones = SimulatedDrones(starts, SimConfig(), 1 / 40, seed=0)
    missions = Missions(["a", "b"], starts, [[[3.0, 0.0, 1.0]], [[-2.0, 0.0, 1.0]]], [None, None], {},
                        MissionConfig(), lost=lambda: lost)
    law = Watch()
    loop = Loop(["a", "b"], drones, drones, law, missions, 40.0)
    missions.land(np.array([True, False]), 0, 0.0)     # a lands ...
    loop.run(0.1)
    assert law.seen[-1].shape == (2, 3)                 # ... seen: still a source where it is
    lost[0] = True                                     # ... then lost long enough to be presumed down
    assert list(missions.down()) == [True, False]
    loop.run(0.1)
    assert law.seen[-1].shape == (1, 3) and law.seen[-1][0, 0] == pytest.approx(2.0, abs=0.2)


def test_guidance_among_some_drones_is_the_law_of_those_drones_alone(scenario):
    from pgflow_cli.guidance import Guidance

    three = scenario.model_copy(update={"drones": scenario.drones + (scenario.drones[1].model_copy(
        update={"name": "green", "start": (1.0, 1.5, 1.0), "radius": 0.15}),)})
    law = Guidance.from_scenario(three)
    x = np.array([[-1.0, 0.2, 1.0], [-0.6, 0.3, 1.1], [1.0, 1.5, 1.0]])
    g = np.array([[2.0, 0.0, 1.0], [-2.0, 0.0, 1.0], [-1.0, 1.5, 1.0]])
    keep = np.array([True, False, True])
    alone = Guidance.from_scenario(three.model_copy(update={"drones": (three.drones[0], three.drones[2])}))
    assert np.allclose(law.among(keep).commands(x[keep], g[keep]), alone.commands(x[keep], g[keep]), atol=1e-12)
    # and the dropped drone did push: with it, red's command differs
    assert not np.allclose(law.commands(x, g)[0], alone.commands(x[keep], g[keep])[0], atol=1e-3)


def test_without_buildings_every_landing_is_straight_down_and_silent():
    landing = SafeLanding(["a"], Footprints.from_meshes(()), np.array([0.3]),
                          np.array([[-2.0, -2.0, -np.inf], [2.0, 2.0, 2.0]]), timeout_s=5.0)
    clearing, events = landing.begin(0, 0.0, np.array([0]), np.array([[0.0, 0.0, 1.0]]), np.array([False]))
    assert list(clearing) == [False] and events == []


def test_fly_lands_a_follower_done_at_a_stopped_target_through_the_missions(footprints):
    from pgflow_cli.missions import WaypointPath

    box = np.array([[-2.7, -2.7, -np.inf], [2.7, 2.7, 2.2]])
    stopped = WaypointPath(np.array([[0.1, 0.0, 1.6]]), 0.3, loop=False)     # a target at rest above the roof
    here = np.array([[0.0, 0.0, 1.2]])

    def missions(land_followers):
        landing = SafeLanding(["f"], footprints, np.array([0.3]), box, timeout_s=5.0)
        return Missions(["f"], here, [()], ["wand"], {"wand": stopped}, MissionConfig(hover_s=0.5),
                        landing=landing, land_followers=land_followers)

    sim = missions(False)                   # sim: its mission ends hovering there
    _, events = sim.update(0, 0.0, here)
    assert [e.kind for e in events] == ["follow_done"] and sim.terminal()[0]
    flown = missions(True)                  # fly: it hovers hover_s, then lands off the roof like a goal mission
    flown.update(0, 0.0, here)
    assert flown.states[0] == State.HOVERING and not flown.terminal()[0]
    flown.update(19, 0.475, here)
    assert flown.states[0] == State.HOVERING
    _, events = flown.update(20, 0.5, here)
    assert [e.kind for e in events] == ["landing", "landing_offset"] and flown.states[0] == State.CLEARING
