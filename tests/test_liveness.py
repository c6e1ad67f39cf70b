"""Liveness (issue 12 item 2): drones near their goals are not held off them, and no progress is logged as stalled.

The goal zone's cap is checked against its closed form (the other drones' push
at a drone near its goal against its goal's pull), the stall watch tick by tick
on a hand-made track, and the canyon with close goals is flown by run_sim: with
the paper's law alone (goal_zone: 0) it deadlocks and logs stalls, with the
default zone every drone lands, without contact.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pgflow_cli.flow import FOUR_PI
from pgflow_cli.guidance import Guidance
from pgflow_cli.guidance.onsets import CONTACT_GUARD, Onsets
from pgflow_cli.logs import read_events, read_log, read_meshes
from pgflow_cli.loop import State, TickView
from pgflow_cli.report import flight_report
from pgflow_cli.stalls import STALL_PROGRESS_M, StallWatch
from pgflow_cli.scenario import load_scenario
from pgflow_cli.scenario.models import GuidanceConfig
from pgflow_cli.sim import run_sim

CANYON = Path(__file__).parent / "scenarios" / "canyon_close_goals.yaml"


def _free_config(**keys) -> GuidanceConfig:
    return GuidanceConfig(ground=False, **keys)


def _point_push(x: np.ndarray, radii: np.ndarray, k: int) -> np.ndarray:
    """The paper's push (Eq. 8) of every other vehicle at vehicle k, free space: sum of s / D^3 sources."""
    push = np.zeros(3)
    for j in range(len(x)):
        if j != k:
            d = x[k] - x[j]
            distance = np.linalg.norm(d)
            push += d / (FOUR_PI * max(distance, radii[k] + radii[j]) ** 3 * distance ** 3)
    return push


def test_goal_zone_caps_the_push_near_the_goal_and_leaves_the_paper_law_outside():
    radii = np.full(3, 0.15)
    # drone 0 is 0.2 m from its goal with drone 1 0.5 m away (a push 12x its pull); drone 2 is far from its goal
    x = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0], [3.0, 3.0, 1.0]])
    g = np.array([[-0.2, 0.0, 1.0], [0.5, 0.5, 1.0], [6.0, 3.0, 1.0]])
    paper = Onsets(x, g, _free_config(goal_zone=0.0), radii)
    zoned = Onsets(x, g, _free_config(), radii)
    for k in range(3):
        np.testing.assert_allclose(paper.vehicle_flow[k], _point_push(x, radii, k), rtol=1e-12)
    edge = 0.2 / 1.0
    allowed = 0.5 * (0.2 / FOUR_PI) / (1.0 - edge * edge * (3.0 - 2.0 * edge))
    assert np.linalg.norm(paper.vehicle_flow[0]) > 10 * allowed
    np.testing.assert_allclose(np.linalg.norm(zoned.vehicle_flow[0]), allowed, rtol=1e-12)
    np.testing.assert_allclose(zoned.vehicles[0], paper.vehicles[0] * allowed / np.linalg.norm(paper.vehicle_flow[0]),
                               rtol=1e-12)
    np.testing.assert_array_equal(zoned.vehicles[2], paper.vehicles[2])     # outside its zone: the paper's law
    np.testing.assert_array_equal(zoned.vehicle_flow[2], paper.vehicle_flow[2])
    assert zoned.yielding and not paper.yielding


def test_goal_zone_keeps_full_strength_near_contact():
    radii = np.full(2, 0.15)
    near = (1.0 + CONTACT_GUARD / 2) * 0.3                                  # inside the contact guard
    x = np.array([[0.0, 0.0, 1.0], [near, 0.0, 1.0]])
    g = np.array([[-0.1, 0.0, 1.0], [near + 0.1, 0.0, 1.0]])
    paper = Onsets(x, g, _free_config(goal_zone=0.0), radii)
    zoned = Onsets(x, g, _free_config(), radii)
    assert np.all(zoned.vehicles >= 0.5 * paper.vehicles)                  # half the ramp at least
    assert np.all(zoned.vehicles[paper.vehicles > 0] > 0.4 * paper.vehicles[paper.vehicles > 0])
    apart = Onsets(x * [1.5, 1, 1], g, _free_config(), radii)               # 0.47 m: well outside the guard
    assert apart.yielding


def test_goal_zone_flow_keeps_a_goal_ward_part_at_the_goal():
    """Free space, two drones head-on beyond goals 0.36 m apart: the flow leads into the goal (the paper's: out)."""
    guidance = Guidance(np.zeros((0, 3, 3)), _free_config(), np.full(2, 0.15))
    for d in (0.4, 0.2, 0.1, 0.05):
        x = np.array([[0.0, 0.18 + d, 1.0], [0.0, -0.18 - d, 1.0]])
        g = np.array([[0.0, 0.18, 1.0], [0.0, -0.18, 1.0]])
        flow = guidance.flow(x, g)
        toward = np.einsum("kd,kd->k", flow, (g - x) / d)
        pull, left = d / FOUR_PI, 1.0 - d * d * (3.0 - 2.0 * d)             # zone 1 m: smoothstep(d / 1 m)
        np.testing.assert_allclose(toward, pull * (1.0 - 0.5 / left), rtol=1e-9)   # the cap binds, head-on
        assert np.all(toward > 0.0)
        paper = Guidance(np.zeros((0, 3, 3)), _free_config(goal_zone=0.0), np.full(2, 0.15)).flow(x, g)
        assert np.all(np.einsum("kd,kd->k", paper, g - x) < 0.0)            # the paper's law pushes both back


def _view(t: float, distance: float, state: State = State.FLYING, goal=(0.0, 0.0, 1.0)) -> TickView:
    goals = np.array([goal])
    return TickView(int(round(t * 40)), t, ("red",), goals + [distance, 0.0, 0.0], np.zeros((1, 3)), np.zeros(1),
                    np.array([state], dtype=np.int8), goals)


def test_stall_watch_reports_once_per_stall_and_rearms_on_progress():
    watch = StallWatch(["red"], stall_s=2.0)
    kinds = []
    track = [(0.0, 2.0), (0.5, 1.5), (1.0, 1.2)]                            # progress up to t = 1 s
    track += [(1.0 + 0.025 * i, 1.2 + 0.004 * np.sin(i)) for i in range(1, 161)]   # jitter < 1 cm to t = 5 s
    track += [(5.5, 1.0)]                                                   # progress: armed again
    track += [(5.5 + 0.025 * i, 1.0) for i in range(1, 81)]                 # still to t = 7.5 s
    for t, distance in track:
        kinds.extend((t, e.kind, e.detail) for e in watch.check(_view(t, distance)).events)
    assert [(round(t, 3), kind) for t, kind, _ in kinds] == [(3.0, "stalled"), (7.5, "stalled")]
    assert kinds[0][2] == f"1.20 m from its goal, no closer by {STALL_PROGRESS_M:g} m for 2 s"


@pytest.mark.parametrize("state", [State.HOVERING, State.FOLLOWING, State.HOLDING, State.LANDING])
def test_stall_watch_watches_only_flying_drones(state):
    watch = StallWatch(["red"], stall_s=1.0)
    assert not any(watch.check(_view(0.025 * i, 1.0, state)).events for i in range(200))


def test_stall_watch_restarts_the_clock_at_a_new_goal():
    watch = StallWatch(["red"], stall_s=1.0)
    events = [e for i in range(80) for e in watch.check(_view(0.025 * i, 1.0, goal=(0.0, 0.0, 1.0 + (i >= 30)))).events]
    assert [round(e.t, 3) for e in events] == [1.75]                        # 1 s after the goal changed at 0.75 s


def _fly(scenario, tmp_path, name):
    run = run_sim(scenario, out_dir=tmp_path / name)
    flight = read_log(run.folder)
    return flight_report(flight, read_meshes(run.folder)), read_events(run.folder)


def test_canyon_close_goals_deadlocks_with_the_paper_law_and_flies_clean_with_the_goal_zone(tmp_path):
    scenario = load_scenario(CANYON)
    paper = scenario.model_copy(update={"guidance": scenario.guidance.model_copy(update={"goal_zone": 0.0}),
                                        "sim": scenario.sim.model_copy(update={"duration_s": 40.0})})
    stuck, stuck_events = _fly(paper, tmp_path, "paper")
    assert not stuck.success
    unfinished = {d.name for d in stuck.drones if not d.finished}
    assert {"red", "green"} <= unfinished
    assert {"red", "green"} <= {name for e in stuck_events if e.kind == "stalled" for name in e.drones}

    report, _ = _fly(scenario, tmp_path, "zoned")
    assert report.success, report
    assert all(d.finished and d.goals_reached == 1 and d.collisions == 0 for d in report.drones)
    assert min(d.min_separation_m for d in report.drones) > 0.30 * (1.0 + CONTACT_GUARD)
    assert min(d.min_clearance_m for d in report.drones) > 0.15
    assert report.t_end_s < 60.0
