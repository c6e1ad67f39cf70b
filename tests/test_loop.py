"""The shared loop: missions, contacts, safety responses and pacing, with simulated drones."""

import numpy as np
import pytest

from pgflow_cli.contacts import ContactMonitor, contacts
from pgflow_cli.loop import Action, Loop, SafetyResponse, State
from pgflow_cli.missions import MissionConfig, Missions, WaypointPath
from pgflow_cli.scenario import SimConfig
from pgflow_cli.sim import SimulatedDrones

RATE = 40.0
DT = 1.0 / RATE


class StraightLine:
    """A guidance law for loop tests: straight at the goal, braking linearly within ``brake_m``."""

    def __init__(self, speed_mps=0.5, brake_m=0.5):
        self.speed, self.brake = speed_mps, brake_m
        self.calls = []

    def commands(self, positions, goals):
        self.calls.append(positions.shape)
        offset = goals - positions
        distance = np.linalg.norm(offset, axis=1, keepdims=True)
        return offset / np.maximum(distance, 1e-12) * self.speed * np.minimum(1.0, distance / self.brake)


def make_loop(starts, goals, follow=None, targets=None, monitors=(), clock=None, guidance=None,
              config=MissionConfig(hover_s=1.0), sim=SimConfig(), recorder=None):
    starts = np.asarray(starts, dtype=float)
    names = [f"d{i}" for i in range(len(starts))]
    follow = follow or [None] * len(starts)
    drones = SimulatedDrones(starts, sim, DT, seed=0)
    missions = Missions(names, starts, goals, follow, targets or {}, config)
    guidance = guidance or StraightLine()
    return Loop(names, drones, drones, guidance, missions, RATE, monitors=monitors, recorder=recorder,
                clock=clock), drones, guidance


class Recorder:
    def __init__(self):
        self.ticks, self.events = [], []

    def write_tick(self, record):
        self.ticks.append(record)

    def write_events(self, events):
        self.events.extend(events)


def test_goals_in_order_then_hover_then_land():
    goals = [[[2.0, 0.0, 1.0], [2.0, 1.5, 1.5]]]
    recorder = Recorder()
    loop, drones, guidance = make_loop([[0.0, 0.0, 1.0]], goals, recorder=recorder)
    result = loop.run(60.0)
    kinds = [(e.kind, e.detail) for e in result.events]
    assert kinds[:3] == [("goal_reached", "goal 1/2"), ("goal_reached", "goal 2/2"), ("landing", "mission complete")]
    assert kinds[3][0] == "landed" and len(kinds) == 4
    reached = {e.detail: e for e in result.events if e.kind == "goal_reached"}
    positions = np.array([r.positions[0] for r in recorder.ticks])
    for k, (detail, goal) in enumerate(zip(("goal 1/2", "goal 2/2"), goals[0])):
        tick = reached[detail].tick
        distance = np.linalg.norm(positions - goal, axis=1)
        assert distance[tick] <= 0.15 < distance[tick - 1]
        # the guidance heads for the next goal from the tick the goal is reached
        np.testing.assert_array_equal(recorder.ticks[tick].goals[0], goals[0][min(k + 1, 1)])
    landing = next(e for e in result.events if e.kind == "landing")
    assert landing.tick - reached["goal 2/2"].tick == round(1.0 * RATE)       # hover_s
    landed = next(e for e in result.events if e.kind == "landed")
    assert positions[landed.tick, 2] <= 0.1 < positions[landed.tick - 1, 2]
    assert result.reason == "done" and result.ticks == landed.tick + 1
    states = [r.states[0] for r in recorder.ticks]
    assert states[reached["goal 2/2"].tick - 1] == State.FLYING
    assert set(states[reached["goal 2/2"].tick:landing.tick]) == {State.HOVERING}
    assert states[-1] == State.LANDED
    # commands are the guidance's while flying and zero after
    np.testing.assert_array_equal(recorder.ticks[landing.tick].commands, 0.0)
    assert guidance.calls == [(1, 3)] * result.ticks


def test_guidance_is_called_once_per_tick_for_all_drones():
    loop, _, guidance = make_loop([[0, 0, 1], [3, 0, 1], [0, 3, 1]],
                                  [[[1, 0, 1]], [[4, 0, 1]], [[0, 4, 1]]])
    result = loop.run(2.0)
    assert result.reason == "duration" and result.ticks == 81
    assert guidance.calls == [(3, 3)] * 81


def test_follower_tracks_a_waypoint_target_and_is_done_when_it_stops():
    target = WaypointPath(np.array([[1.0, 0.0, 1.0], [3.0, 0.0, 1.0]]), speed_mps=0.2, loop=False)
    recorder = Recorder()
    loop, _, _ = make_loop([[0.0, 0.0, 1.0]], [()], follow=["star"], targets={"star": target},
                           config=MissionConfig(follow_radius_m=0.3), recorder=recorder)
    result = loop.run(60.0)
    done = [e for e in result.events if e.kind == "follow_done"]
    assert len(done) == 1 and result.reason == "done" and result.ticks == done[0].tick + 1
    assert done[0].t >= 10.0                                        # the target stops after 2 m at 0.2 m/s
    for record in recorder.ticks[::37]:
        np.testing.assert_array_equal(record.goals[0], target.position(record.t))
    last = recorder.ticks[-1]
    assert last.states[0] == State.HOVERING
    assert np.linalg.norm(last.positions[0] - [3.0, 0.0, 1.0]) <= 0.3


def test_contacts_closed_form():
    radii = np.array([0.15, 0.15, 0.2])
    bounds = np.array([[-1.0, -1.0, 0.0], [1.0, 1.0, 2.0]])
    p = np.array([[0.0, 0.0, 1.0], [0.29, 0.0, 1.0], [0.0, 0.0, 1.36]])

    def clearance(points):      # a wall at x = 0.5
        return 0.5 - points[:, 0]

    c = contacts(p, radii, bounds, clearance)
    assert c.separation[0, 1] == pytest.approx(0.29) and c.separation[0, 0] == np.inf
    assert c.pair[0, 1] and c.pair[1, 0] and not c.pair[0, 2]         # 0.36 > 0.15 + 0.2
    assert c.clearance == pytest.approx([0.5, 0.21, 0.5])
    assert not c.building.any()
    moved = p + [[0.0, 0.0, -1.01], [0.3, 0.0, 0.0], [0.0, 1.2, 0.0]]
    c = contacts(moved, radii, bounds, clearance)
    assert c.ground.tolist() == [True, False, False]
    assert c.building.tolist() == [False, True, False]                 # 0.5 - 0.59 < 0.15
    assert c.outside.tolist() == [True, False, True]
    # a landed drone measured a little below the floor has neither hit the ground nor left the arena
    c = contacts(moved, radii, bounds, clearance, landed=np.array([True, False, False]))
    assert c.ground.tolist() == [False, False, False] and c.outside.tolist() == [False, False, True]
    # the same function on a (T, N, 3) history
    history = contacts(np.stack([p, moved]), radii, bounds, clearance)
    assert history.pair.shape == (2, 3, 3) and history.ground.tolist() == [[False] * 3, [True, False, False]]


def test_contact_monitor_records_onsets_only():
    recorder = Recorder()
    starts = [[-1.0, 0.0, 1.0], [1.0, 0.0, 1.0]]
    # head-on on one line: the straight-line law flies them into each other
    monitor = ContactMonitor(["d0", "d1"], np.array([0.15, 0.15]), np.array([[-5, -5, 0], [5, 5, 3]]), None)
    loop, _, _ = make_loop(starts, [[[1.0, 0.0, 1.0]], [[-1.0, 0.0, 1.0]]], monitors=(monitor,),
                           recorder=recorder)
    result = loop.run(10.0)
    hits = [e for e in result.events if e.kind == "collision_drone"]
    assert len(hits) == 1 and hits[0].drones == ("d0", "d1")
    gap = [np.linalg.norm(r.positions[0] - r.positions[1]) for r in recorder.ticks]
    assert gap[hits[0].tick] < 0.3 <= gap[hits[0].tick - 1]
    assert recorder.events == list(result.events)


class LandAt:
    """A safety monitor asking one drone to land from a given time on."""

    def __init__(self, drone, t):
        self.drone, self.t = drone, t

    def check(self, view):
        actions = np.zeros(len(view.names), dtype=np.int8)
        if view.t >= self.t:
            actions[self.drone] = Action.LAND
        return SafetyResponse(actions)


class HoldBetween:
    def __init__(self, first, last):
        self.first, self.last = first, last

    def check(self, view):
        hold = self.first <= view.tick <= self.last
        return SafetyResponse(np.full(len(view.names), Action.HOLD if hold else Action.NONE, dtype=np.int8))


def test_safety_land_aborts_the_mission():
    recorder = Recorder()
    loop, drones, _ = make_loop([[0, 0, 1], [0, 2, 1]], [[[4, 0, 1]], [[1, 2, 1]]],
                                monitors=(LandAt(0, 1.0),), recorder=recorder)
    result = loop.run(30.0)
    assert result.reason == "done"
    assert recorder.ticks[40].states[0] == State.LANDING and recorder.ticks[39].states[0] == State.FLYING
    assert recorder.ticks[-1].goal_index.tolist() == [0, 1]
    assert recorder.ticks[-1].states.tolist() == [State.LANDED, State.LANDED]
    assert drones.positions[0, 2] == 0.0 and drones.positions[0, 0] < 1.0


def test_safety_hold_zeroes_commands_and_the_mission_resumes():
    recorder = Recorder()
    loop, _, _ = make_loop([[0, 0, 1]], [[[3, 0, 1]]], monitors=(HoldBetween(10, 19),), recorder=recorder)
    result = loop.run(30.0)
    held = [r for r in recorder.ticks if r.states[0] == State.HOLDING]
    assert [r.tick for r in held] == list(range(10, 20))
    assert all(np.all(r.commands == 0.0) for r in held)
    assert recorder.ticks[20].commands[0, 0] == pytest.approx(0.5)
    assert result.reason == "done"


def test_non_finite_guidance_holds_the_drone():
    class Broken(StraightLine):
        def commands(self, positions, goals):
            out = super().commands(positions, goals)
            out[1] = np.nan
            return out

    recorder = Recorder()
    loop, _, _ = make_loop([[0, 0, 1], [0, 2, 1]], [[[1, 0, 1]], [[1, 2, 1]]], guidance=Broken(), recorder=recorder)
    result = loop.run(1.0)
    assert {e.kind for e in result.events} == {"guidance_invalid"}
    assert all(r.states[1] == State.HOLDING and np.all(r.commands[1] == 0) for r in recorder.ticks)
    assert all(r.states[0] == State.FLYING for r in recorder.ticks)


class FakeClock:
    """A clock that only moves when told: sleeping jumps to the deadline, work costs ``work_s``."""

    def __init__(self, start, work_s):
        self.time, self.work_s = start, work_s
        self.deadlines = []

    def now(self):
        return self.time

    def sleep_until(self, deadline):
        self.deadlines.append(deadline)
        self.time = max(self.time, deadline)


class SlowSink:
    """Wraps the simulated drones' sink; each send costs the fake clock some time."""

    def __init__(self, drones, clock, slow_ticks, slow_s):
        self.drones, self.clock, self.slow_ticks, self.slow_s = drones, clock, slow_ticks, slow_s
        self.tick = 0

    def send(self, t, commands, states):
        self.clock.time += self.slow_s if self.tick in self.slow_ticks else self.clock.work_s
        self.tick += 1
        self.drones.send(t, commands, states)


def test_paced_loop_sleeps_to_absolute_deadlines_and_records_overruns():
    clock = FakeClock(start=100.0, work_s=0.010)
    loop, drones, _ = make_loop([[0, 0, 1]], [[[3, 0, 1]]], clock=clock)
    loop.sink = SlowSink(drones, clock, slow_ticks={3}, slow_s=0.060)
    result = loop.run(0.5)
    assert result.ticks == 21
    # deadlines never drift, even after the 60 ms tick
    assert clock.deadlines == [100.0 + k * DT for k in range(1, 21)]
    overruns = [e for e in result.events if e.kind == "overrun"]
    # tick 3 runs 100.075-100.135 (due 100.100); tick 4 starts late, 100.135-100.145 (due 100.125);
    # tick 5 100.145-100.155 (due 100.150); tick 6 100.155-100.165 is on time again (due 100.175)
    assert [e.tick for e in overruns] == [3, 4, 5] and result.timing.overruns == 3
    assert [e.detail for e in overruns] == [f"tick ended {ms} ms after its deadline" for ms in ("35.0", "20.0", "5.0")]


def test_mission_config_takes_the_scenario_arrival_radius():
    class Guidance:
        arrival_radius = 0.3

    class Scenario:
        guidance = Guidance()

    assert MissionConfig.from_scenario(Scenario()).arrival_radius_m == 0.3
