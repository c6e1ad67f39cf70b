"""Safety of `pgflow fly`, without sockets: pre-flight verdicts and in-flight monitors on arrays.

Thresholds are checked exactly at their boundary (``np.nextafter`` one ulp beyond it),
and the staged responses (hold, then land) tick by tick, alone and in the shared loop.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from pgflow_cli.geometry import inside_box
from pgflow_cli.fly import MocapPoses, sample_bodies
from pgflow_cli.loop import Action, Loop, Poses, State, TickView
from pgflow_cli.missions import MissionConfig, Missions
from pgflow_cli.natnet import RigidBodyPose
from pgflow_cli.safety import (Geofence, LandSwitch, MocapWatchdog, PreflightRefused, ProximityAlarm, Refusal,
                               TickClearance, check_batteries, check_mocap, check_plan, geofence_box)
from pgflow_cli.scenario import SimConfig, load_scenario
from pgflow_cli.sim import SimulatedDrones

BOUNDS = np.array([[-4.5, -4.5, 0.0], [4.5, 4.5, 4.0]])
RATE = 40.0
FLYING, HOLDING, LANDING, LANDED = State.FLYING, State.HOLDING, State.LANDING, State.LANDED


def view(positions, ages=None, states=None, t=0.0, tick=0):
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    n = len(positions)
    return TickView(tick, t, tuple(f"d{i}" for i in range(n)), positions, np.zeros((n, 3)),
                    np.zeros(n) if ages is None else np.asarray(ages, dtype=float),
                    np.full(n, FLYING, dtype=np.int8) if states is None else np.asarray(states, dtype=np.int8),
                    np.zeros((n, 3)))


def up(x: float) -> float:
    """The next float above x: one ulp beyond a boundary."""
    return float(np.nextafter(x, math.inf))


# --------------------------------------------------------------- mocap watchdog

def test_watchdog_thresholds_are_strict_and_vectorised():
    dog = MocapWatchdog(["a", "b", "c", "d", "e", "f"], hold_age_s=0.2, land_age_s=1.0)
    ages = [0.0, 0.2, up(0.2), 1.0, up(1.0), math.inf]
    response = dog.check(view(np.zeros((6, 3)) + [0, 0, 1], ages))
    np.testing.assert_array_equal(response.actions,
                                  [Action.NONE, Action.NONE, Action.HOLD, Action.HOLD, Action.LAND, Action.LAND])
    kinds = sorted((e.kind, e.drones) for e in response.events)
    assert kinds == [("mocap_lost", ("e",)), ("mocap_lost", ("f",)), ("mocap_stale", ("c",)), ("mocap_stale", ("d",))]


def test_watchdog_nan_age_counts_as_lost_and_landing_drones_are_left_alone():
    dog = MocapWatchdog(["a", "b", "c"], 0.2, 1.0)
    response = dog.check(view(np.ones((3, 3)), [math.nan, 5.0, 5.0], [FLYING, LANDING, LANDED]))
    np.testing.assert_array_equal(response.actions, [Action.LAND, Action.NONE, Action.NONE])
    assert [e.drones for e in response.events] == [("a",)]


def test_watchdog_stages_hold_then_land_tick_by_tick():
    """Mocap stops at t = 1 s: hold from the first tick older than 0.2 s, land at the first older than 1 s."""
    dog = MocapWatchdog(["a"], hold_age_s=0.2, land_age_s=1.0)
    actions, kinds = [], []
    for tick in range(40, 90):
        t = tick / RATE
        age = max(0.0, t - 1.0)
        response = dog.check(view([[0, 0, 1]], [age], [FLYING], t, tick))
        actions.append(int(response.actions[0]))
        kinds += [(tick, e.kind) for e in response.events]
        if response.actions[0] == Action.LAND:
            break
    # age = (tick - 40) / 40: > 0.2 first at tick 49 (0.225 s); > 1.0 first at tick 81 (1.025 s)
    assert actions.index(Action.HOLD) == 49 - 40
    assert actions.index(Action.LAND) == 81 - 40
    assert kinds == [(49, "mocap_stale"), (81, "mocap_lost")]


def test_watchdog_recovers_before_the_land_threshold():
    dog = MocapWatchdog(["a"], 0.2, 1.0)
    assert dog.check(view([[0, 0, 1]], [0.5])).actions[0] == Action.HOLD
    response = dog.check(view([[0, 0, 1]], [0.01], t=0.025, tick=1))
    assert response.actions[0] == Action.NONE
    assert [e.kind for e in response.events] == ["mocap_recovered"]


def test_watchdog_refuses_land_age_not_above_hold_age():
    with pytest.raises(ValueError):
        MocapWatchdog(["a"], 1.0, 1.0)


# ------------------------------------------------------------------- geofence

def test_geofence_box_shrinks_walls_and_ceiling_but_not_the_floor():
    box = geofence_box(BOUNDS, 0.3)
    np.testing.assert_allclose(box[0, :2], [-4.2, -4.2], rtol=0, atol=0)
    np.testing.assert_allclose(box[1], [4.2, 4.2, 3.7], rtol=0, atol=0)
    assert box[0, 2] == -math.inf
    points = np.array([[4.2, 0, 1], [up(4.2), 0, 1], [0, -4.2, 3.7], [0, 0, up(3.7)], [0, 0, -0.02],
                       [math.nan, 0, 1]])
    np.testing.assert_array_equal(inside_box(points, box), [True, False, True, False, True, False])


def test_geofence_holds_then_lands_after_hold_s_inclusive():
    fence = Geofence(["a", "b"], np.full(2, 0.15), BOUNDS, margin_m=0.3, hold_s=0.5)
    inside, outside = [0.0, 0.0, 1.0], [4.3, 0.0, 1.0]
    trace = []
    for tick in range(40, 70):
        t = tick / RATE
        response = fence.check(view([outside, inside], t=t, tick=tick))
        trace.append((tick, int(response.actions[0]), [e.kind for e in response.events]))
        assert response.actions[1] == Action.NONE
        if response.actions[0] == Action.LAND:
            break
    assert trace[0] == (40, Action.HOLD, ["geofence_hold"])
    assert all(a == Action.HOLD and not k for _, a, k in trace[1:-1])
    # breach began at t = 1.0 s; 1.5 s is tick 60, where t - since == hold_s exactly
    assert trace[-1] == (60, Action.LAND, ["geofence_land"])


def test_geofence_clears_when_back_inside_and_ignores_landing_drones():
    fence = Geofence(["a", "b"], np.full(2, 0.15), BOUNDS, margin_m=0.3, hold_s=0.5)
    out = [[4.3, 0, 1], [4.3, 0, 1]]
    first = fence.check(view(out, states=[FLYING, LANDING]))
    np.testing.assert_array_equal(first.actions, [Action.HOLD, Action.NONE])
    back = fence.check(view([[4.1, 0, 1], [4.3, 0, 1]], states=[HOLDING, LANDING], t=0.1, tick=4))
    np.testing.assert_array_equal(back.actions, [Action.NONE, Action.NONE])
    assert [(e.kind, e.drones) for e in back.events] == [("geofence_clear", ("a",))]
    # a new breach restarts the hold timer: no land 0.5 s after the first breach began
    assert fence.check(view(out, t=0.2, tick=8)).actions[0] == Action.HOLD
    assert fence.check(view(out, t=0.6, tick=24)).actions[0] == Action.HOLD
    assert fence.check(view(out, t=0.7, tick=28)).actions[0] == Action.LAND


def sphere_clearance(center, radius):
    """Exact clearance to a sphere: |p - c| - R (negative inside)."""
    center = np.asarray(center, dtype=float)
    return lambda points: np.linalg.norm(np.asarray(points, dtype=float) - center, axis=1) - radius


def test_geofence_building_clearance_boundary():
    # radius 0.25 + building margin 0.25 = 0.5 m (exact in binary): a gap of exactly 0.5 m is allowed
    fence = Geofence(["a", "b", "c"], np.full(3, 0.25), BOUNDS, margin_m=0.3,
                     clearance=sphere_clearance([0, 0, 1], 1.0), building_margin_m=0.25, hold_s=0.0)
    response = fence.check(view([[1.5, 0, 1], [0, -1.375, 1], [0, 0, 2.0]]))
    # gaps 0.5 (allowed), 0.375 (breach), 0.0 (on the surface, breach); hold_s = 0: land at once
    np.testing.assert_array_equal(response.actions, [Action.NONE, Action.LAND, Action.LAND])
    assert {e.kind for e in response.events} == {"geofence_land"}
    assert all("too close to a building" in e.detail for e in response.events)


def test_geofence_with_a_real_building_mesh():
    from pgflow_cli.geometry import ClearanceField, box

    mesh = box([1.0, 1.0, 2.0], 0.25)           # base on z = 0, centred on the origin
    fence = Geofence(["a", "b"], np.full(2, 0.15), BOUNDS, margin_m=0.3, clearance=ClearanceField([mesh]))
    outside, near = fence.breaches(np.array([[0.5 + 0.2, 0, 1], [0.5 + 0.1, 0, 1]]))
    np.testing.assert_array_equal(outside, [False, False])
    np.testing.assert_array_equal(near, [False, True])


# ---------------------------------------------------------- proximity, switch

def test_separation_alarm_is_strict_once_and_skips_landed_drones():
    alarm = ProximityAlarm(["a", "b", "c"], np.full(3, 0.15), separation_m=0.5, clearance_margin_m=0.1)
    first = alarm.check(view([[0, 0, 1], [0.5, 0, 1], [10, 0, 1]]))
    assert first.events == () and np.all(first.actions == Action.NONE)
    close = alarm.check(view([[0, 0, 1], [0.25, 0, 1], [0.0, 0.25, 1]], t=0.025, tick=1))
    assert sorted(e.drones for e in close.events) == [("a", "b"), ("a", "c"), ("b", "c")]
    assert close.events[0].detail.startswith("0.250 m apart")
    again = alarm.check(view([[0, 0, 1], [0.25, 0, 1], [0.0, 0.25, 1]], t=0.05, tick=2))
    assert again.events == ()
    landed = ProximityAlarm(["a", "b"], np.full(2, 0.15), 0.5, 0.1)
    assert landed.check(view([[0, 0, 0], [0.3, 0, 0]], states=[LANDED, FLYING])).events == ()


def test_clearance_alarm_margin():
    alarm = ProximityAlarm(["a", "b"], np.full(2, 0.15), 0.5, 0.1, clearance=sphere_clearance([0, 0, 1], 1.0))
    response = alarm.check(view([[1.25, 0, 1], [0, 1.2499, 1]]))
    assert [(e.kind, e.drones) for e in response.events] == [("clearance_alarm", ("b",))]


def test_land_switch_from_another_thread_and_at_its_deadline():
    switch = LandSwitch(["a", "b"])
    assert np.all(switch.check(view([[0, 0, 1], [1, 0, 1]])).actions == Action.NONE)
    worker = threading.Thread(target=switch.trigger, args=("Ctrl-C",))
    worker.start()
    worker.join()
    response = switch.check(view([[0, 0, 1], [1, 0, 0]], states=[FLYING, LANDED], t=0.5, tick=20))
    np.testing.assert_array_equal(response.actions, [Action.LAND, Action.NONE])
    assert [(e.kind, e.detail) for e in response.events] == [("land_all", "Ctrl-C: landing all")]
    assert switch.check(view([[0, 0, 1], [1, 0, 0]], t=0.525, tick=21)).events == ()

    timed = LandSwitch(["a"], deadline_s=2.0)
    assert timed.check(view([[0, 0, 1]], t=79 / RATE, tick=79)).actions[0] == Action.NONE
    response = timed.check(view([[0, 0, 1]], t=80 / RATE, tick=80))
    assert response.actions[0] == Action.LAND and "flight time 2 s is over" in response.events[0].detail


def test_tick_clearance_calls_once_per_set_of_points():
    calls = []

    def clearance(points):
        calls.append(len(points))
        return np.linalg.norm(points, axis=1)

    shared = TickClearance(clearance)
    p = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 2.0]])
    np.testing.assert_array_equal(shared(p), [5.0, 2.0])
    np.testing.assert_array_equal(shared(p.copy()), [5.0, 2.0])
    np.testing.assert_array_equal(shared(p + [0, 0, 1]), [math.sqrt(26), 3.0])
    assert calls == [2, 2]


# ------------------------------------------------------ the staged response in the loop

class StaleAfter:
    """A pose source around simulated drones whose drone 0 stops being measured at ``t_stop``."""

    def __init__(self, drones: SimulatedDrones, t_stop: float):
        self.drones, self.t_stop = drones, t_stop
        self._frozen: np.ndarray | None = None

    def poses(self, t):
        p = self.drones.poses(t)
        positions, ages = p.positions.copy(), p.ages.copy()
        if t >= self.t_stop:
            if self._frozen is None:
                self._frozen = positions[0].copy()
            positions[0] = self._frozen
            ages[0] = t - self.t_stop
        return Poses(positions, p.velocities, ages)

    def send(self, t, commands, states):
        self.drones.send(t, commands, states)


class Straight:
    def commands(self, positions, goals):
        offset = goals - positions
        distance = np.linalg.norm(offset, axis=1, keepdims=True)
        return offset / np.maximum(distance, 1e-12) * 0.5 * np.minimum(1.0, distance / 0.5)


def test_stale_mocap_in_the_loop_holds_then_lands_while_the_other_drone_finishes():
    starts = np.array([[0.0, 0.0, 1.0], [0.0, 2.0, 1.0]])
    goals = [[[3.0, 0.0, 1.0]], [[2.0, 2.0, 1.0]]]
    drones = SimulatedDrones(starts, SimConfig(), 1 / RATE, seed=0)
    source = StaleAfter(drones, t_stop=1.0)
    missions = Missions(["a", "b"], starts, goals, [None, None], {}, MissionConfig(hover_s=0.5))
    rows = []

    class Recorder:
        def write_tick(self, record):
            rows.append(record.states.copy())

        def write_events(self, events):
            pass

    loop = Loop(["a", "b"], source, source, Straight(), missions, RATE,
                monitors=(MocapWatchdog(["a", "b"], 0.2, 1.0),), recorder=Recorder())
    result = loop.run(30.0)
    states = np.array(rows)
    # drone a: flying until tick 48, holding (age > 0.2 s) from tick 49, landing from tick 81 (age > 1 s)
    assert np.all(states[:49, 0] == FLYING)
    assert np.all(states[49:81, 0] == HOLDING)
    assert states[81, 0] == LANDING
    assert np.all(states[81:, 0] == LANDING)   # never seen landing: mocap is gone
    # drone b reached its goal and landed
    assert states[-1, 1] == LANDED
    kinds = [(e.kind, e.drones) for e in result.events if e.kind.startswith("mocap")]
    assert kinds == [("mocap_stale", ("a",)), ("mocap_lost", ("a",))]


# ------------------------------------------------------------------ pre-flight

def test_check_mocap_boundaries_and_messages():
    names, bodies = ["a", "b", "c", "d", "e", "f"], [1, 2, 3, 4, 5, 6]
    starts = np.array([[-4.0, 2.0, 1.0]] * 6)
    positions = np.array([[-3.75, 2.0, 0.0], [-4.0, 2.0, 0.0], [-4.0, 2.0, 0.0], [up(-3.75), 2.0, 0.0],
                          [-4.0, 2.0, 0.0], [math.nan] * 3])
    refusals = check_mocap(names, bodies, starts,
                           seen=np.array([True, True, True, True, False, True]),
                           tracked=np.array([True, True, True, True, False, False]),
                           positions=positions, rates_hz=np.array([60.0, 59.999, 120, 120, 0, 0]),
                           ages_s=np.array([0.2, 0.01, up(0.2), 0.0, math.inf, math.inf]),
                           start_tolerance_m=0.25, min_rate_hz=60.0, max_age_s=0.2)
    by_drone = {r.drone: r.reason for r in refusals}
    assert "a" not in by_drone                       # offset, rate and age exactly at their limits
    assert by_drone["b"].startswith("rigid body 2 streams at 60 Hz, below fly.min_mocap_rate_hz")
    assert "latest pose is 0.20 s old" in by_drone["c"]
    assert "from its start (-4, 2, 1)" in by_drone["d"] and "0.25 m" in by_drone["d"]
    assert by_drone["e"] == "rigid body 5 is not in the mocap stream"
    assert by_drone["f"].startswith("rigid body 6 is not tracked")
    assert [r.drone for r in refusals] == ["b", "c", "d", "e", "f"]


def test_check_batteries_floor_is_enough():
    refusals = check_batteries(["a", "b"], [25, 24], [25, 25])
    assert refusals == [Refusal("b", "battery 24 % is below its floor 25 % (tello.battery_floor_pct)")]


def test_preflight_refused_is_one_line_naming_the_drones():
    exc = PreflightRefused([Refusal("blue", "Tello 'command': no reply from 127.0.0.5"), Refusal(None, "mocap: slow")])
    assert str(exc) == ("pre-flight refused: blue: Tello 'command': no reply from 127.0.0.5 "
                        "(and 1 more: mocap: slow)")
    assert exc.drones == ("blue",)


def test_check_plan_refuses_points_outside_the_geofence(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("""
name: fence
arena: {bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]], mocap: {server: 127.0.0.1}}
fly: {geofence_margin_m: 0.3}
drones:
  - {name: red, start: [-4, 2, 1], goals: [[4.3, 2, 1]], tello: {ip: 127.0.0.2}, rigid_body: 1}
  - {name: blue, start: [4, -2, 1], goals: [[-4, -2, 3.8]], rigid_body: 2}
""")
    refusals = check_plan(load_scenario(path))
    assert [r.drone for r in refusals] == ["red", "blue", "blue"]
    assert refusals[0].reason.startswith("goal 1 (4.3, 2, 1) is outside the geofence")
    assert refusals[1].reason == "has no tello: {ip: ...} block"
    assert refusals[2].reason.startswith("goal 1 (-4, -2, 3.8) is outside the geofence")
    ok = path.read_text().replace("4.3, 2, 1", "4.2, 2, 1").replace("3.8]]", "3.7]], tello: {ip: 127.0.0.3}")
    path.write_text(ok)
    assert check_plan(load_scenario(path)) == []


def test_shipped_loopback_twin_passes_the_plan_check():
    from pathlib import Path

    twin = load_scenario(Path(__file__).parents[1] / "scenarios" / "paper_s1_hexagon_loopback.yaml")
    original = load_scenario(Path(__file__).parents[1] / "scenarios" / "paper_s1_hexagon.yaml")
    assert check_plan(twin) == []
    assert twin.buildings == original.buildings and twin.guidance == original.guidance
    assert [(d.name, d.start, d.goals, d.rigid_body) for d in twin.drones] == \
        [(d.name, d.start, d.goals, d.rigid_body) for d in original.drones]


# ------------------------------------------------------------ the mocap pose source

def pose(body, position, received, tracked=True, rate=120.0, yaw=0.0, frames=10):
    q = np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
    return RigidBodyPose(body, f"rb{body}", np.asarray(position, dtype=float), q, yaw, 0.0, tracked, frames,
                         frames, received, rate)


def test_sample_bodies_orders_by_drone_and_ages_from_receive_time():
    latest = {2: pose(2, [1, 2, 3], 100.0, yaw=0.5), 1: pose(1, [4, 5, 6], 99.5, tracked=False)}
    sample = sample_bodies(latest, [2, 7, 1], now=100.25)
    np.testing.assert_array_equal(sample.positions[[0, 2]], [[1, 2, 3], [4, 5, 6]])
    assert np.all(np.isnan(sample.positions[1]))
    np.testing.assert_array_equal(sample.seen, [True, False, True])
    np.testing.assert_array_equal(sample.tracked, [True, False, False])
    np.testing.assert_array_equal(sample.ages_s, [0.25, math.inf, 0.75])
    assert sample.yaw_rad[0] == 0.5


def test_mocap_poses_velocity_is_the_difference_of_distinct_samples():
    class Stream:
        """What a NatNet client's latest() returns, scripted (the client is tested in test_natnet_net)."""

        def __init__(self):
            self.latest_poses = {}

        def latest(self):
            return dict(self.latest_poses)

    stream, now = Stream(), [10.0]
    source = MocapPoses(stream, [3], clock=lambda: now[0])
    stream.latest_poses = {3: pose(3, [0.0, 0.0, 1.0], 10.0)}
    first = source.poses(0.0)
    np.testing.assert_array_equal(first.velocities, [[0, 0, 0]])
    stream.latest_poses = {3: pose(3, [0.02, -0.01, 1.0], 10.025)}
    now[0] = 10.03
    second = source.poses(0.025)
    np.testing.assert_allclose(second.velocities, [[0.8, -0.4, 0.0]], rtol=1e-9)
    np.testing.assert_allclose(second.ages, [0.005], rtol=1e-9)
    now[0] = 10.5                       # no new sample: same velocity, older pose
    third = source.poses(0.05)
    np.testing.assert_allclose(third.velocities, [[0.8, -0.4, 0.0]], rtol=1e-9)
    np.testing.assert_allclose(third.ages, [0.475], rtol=1e-9)
    np.testing.assert_array_equal(source.lost_for(0.4), [True])
    np.testing.assert_array_equal(source.lost_for(0.5), [False])


def test_land_switch_event_is_available_after_announce_for_a_cut_short_tick():
    switch = LandSwitch(["red", "blue"])
    assert switch.event(0.0, 0) == ()
    switch.trigger("SIGINT received")
    first = switch.announce(0.5, 20)
    assert [e.kind for e in first] == ["land_all"] and switch.announce(0.525, 21) == ()
    # the emergency path re-creates the event when the tick that announced it was never recorded
    again = switch.event(0.55, 22)
    assert [(e.kind, e.drones, e.detail) for e in again] == [("land_all", ("red", "blue"),
                                                              "SIGINT received: landing all")]
