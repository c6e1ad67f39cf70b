"""The per-tick fast paths of the loop give exactly what the plain computations give.

Lower clearance bounds never exceed the clearance; the contact monitor's skipped ticks record the same events as
checking every tick in full; the physics shortcuts are the full formula bit for bit; the loop's commands are
``np.where(guided, command, 0)`` bit for bit; log rows are the bytes that :mod:`csv` writes.
"""

import csv
import io
import math

import numpy as np
import pytest
import trimesh

from pgflow_cli.contacts import ContactMonitor
from pgflow_cli.dynamics import TelloDynamics
from pgflow_cli.geometry import ClearanceField, NearClearance
from pgflow_cli.logs import LogWriter
from pgflow_cli.loop import Action, Loop, SafetyResponse, State, TickRecord, TickView
from pgflow_cli.missions import MissionConfig, Missions
from pgflow_cli.scenario import SimConfig
from pgflow_cli.sim import SimulatedDrones

BOUNDS = np.array([[-3.0, -3.0, 0.0], [3.0, 3.0, 2.5]])


def buildings():
    """A box, a box turned 30 degrees (its bounding box is loose) and a ring with a hole through it."""
    box = trimesh.creation.box((1.0, 0.6, 1.2))
    box.apply_translation((-1.5, 0.0, 0.6))
    turned = trimesh.creation.box((0.8, 0.8, 1.5))
    turned.apply_transform(trimesh.transformations.rotation_matrix(math.radians(30), (0, 0, 1)))
    turned.apply_translation((1.2, 1.2, 0.75))
    ring = trimesh.creation.annulus(r_min=0.5, r_max=0.8, height=0.3)
    ring.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, (1, 0, 0)))
    ring.apply_translation((0.8, -1.5, 1.0))
    return [box, turned, ring]


def test_lower_bound_never_exceeds_the_clearance_and_is_exact_off_a_face():
    meshes = buildings()
    near = NearClearance(meshes, reach_m=0.3)
    exact = ClearanceField(meshes)
    rng = np.random.default_rng(0)
    points = rng.uniform(BOUNDS[0] - 0.5, BOUNDS[1] + 0.5, (4000, 3))
    assert np.all(near.lower_bound(points) <= exact(points) + 1e-12)
    # straight out from the middle of the box's +x face the nearest feature is that face: bound = distance
    out = np.array([[-1.0 + d, 0.0, 0.6] for d in (0.05, 0.2, 0.7)])
    np.testing.assert_allclose(near.lower_bound(out), [0.05, 0.2, 0.7], atol=1e-12)
    # inside the ring's hole the hull says nothing (negative), yet the exact clearance is 0.5 m
    assert near.lower_bound(np.array([[0.8, -1.5, 1.0]]))[0] < 0 < exact(np.array([[0.8, -1.5, 1.0]]))[0]


class Counting:
    """A clearance or its bound, counting its calls (the ticks the contact monitor skips do not call it)."""

    def __init__(self, function):
        self.function, self.calls = function, 0

    def __call__(self, points):
        self.calls += 1
        return self.function(points)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_contact_monitor_that_skips_records_what_checking_every_tick_records(seed):
    near = NearClearance(buildings(), reach_m=0.5)
    rng = np.random.default_rng(seed)
    n, ticks = 3, 1500
    names = [f"d{i}" for i in range(n)]
    radii = np.array([0.15, 0.2, 0.1])
    skipping = Counting(near)
    full = ContactMonitor(names, radii, BOUNDS, near)
    fast = ContactMonitor(names, radii, BOUNDS, skipping, near.lower_bound)
    # walk at 2 cm a tick towards random aims: into and through the buildings, out of the arena, into each other
    pos = rng.uniform(BOUNDS[0] + 0.5, BOUNDS[1] - 0.5, (n, 3))
    aim = rng.uniform(BOUNDS[0] - 0.3, BOUNDS[1] + 0.3, (n, 3))
    kinds = set()
    for k in range(ticks):
        if k % 80 == 0:
            aim = rng.uniform(BOUNDS[0] - 1.0, BOUNDS[1] + 1.0, (n, 3))
            aim[k // 80 % n] = pos[(k // 80 + 1) % n]
        step = aim - pos
        pos = pos + 0.02 * step / np.maximum(np.linalg.norm(step, axis=1), 1e-9)[:, None]
        states = np.where(rng.random(n) < 0.05, State.LANDED, State.FLYING).astype(np.int8)
        view = TickView(k, k / 40, tuple(names), pos.copy(), np.zeros((n, 3)), np.zeros(n), states, pos.copy())
        expected, got = full.check(view), fast.check(view)
        assert [(e.kind, e.drones, e.detail) for e in got.events] == [(e.kind, e.drones, e.detail)
                                                                      for e in expected.events]
        kinds.update(e.kind for e in expected.events)
    assert {"collision_building", "collision_drone", "geofence_breach"} <= kinds
    assert skipping.calls < ticks / 2   # most ticks are surely clear and skip the exact clearance


def test_a_contact_that_ends_and_begins_again_is_recorded_again():
    near = NearClearance(buildings(), reach_m=0.5)
    monitor = ContactMonitor(["d0"], np.array([0.15]), BOUNDS, near, near.lower_bound)
    clear, inside_box = np.array([[0.0, 0.0, 1.0]]), np.array([[-1.5, 0.0, 0.6]])
    kinds = []
    for k, p in enumerate([clear, inside_box, clear, inside_box]):
        view = TickView(k, k / 40, ("d0",), p, np.zeros((1, 3)), np.zeros(1), np.zeros(1, np.int8), p)
        kinds.append([(e.kind, e.detail) for e in monitor.check(view).events])
    # the box's nearest face is 0.3 m from its centre (half of its 0.6 m width)
    assert kinds == [[], [("collision_building", "clearance -0.300 m")], [], [("collision_building",
                                                                                 "clearance -0.300 m")]]


def test_rooms_end_at_the_walls_the_ceiling_and_the_floor_unless_landed():
    near = NearClearance(buildings(), reach_m=0.5)
    names, radii = ("d0", "d1", "d2"), np.array([0.15, 0.2, 0.1])
    bound = Counting(near.lower_bound)
    full = ContactMonitor(names, radii, BOUNDS, near)
    fast = ContactMonitor(names, radii, BOUNDS, near, bound)
    # d0 goes out through the +x wall and back, then up through the ceiling; d1 down through the floor and back
    # up; d2 sits landed on the floor, then 3 mm below it (mocap noise), and takes off from there at tick 300
    pos = np.array([[2.5, -0.5, 1.0], [-0.5, 2.0, 1.0], [2.0, -2.5, 0.0]])
    states = np.array([State.FLYING, State.FLYING, State.LANDED], dtype=np.int8)
    velocity = {100: [[0.007, 0, 0], [0, 0, -0.015], [0, 0, 0]], 200: [[-0.007, 0, 0], [0, 0, 0.015], [0, 0, 0]],
                300: [[0, 0, 0.017], [0, 0, 0], [0, 0, 0.01]]}
    onsets, still_ticks_computed = [], 0
    for k in range(400):
        pos = pos + np.array(velocity.get(k // 100 * 100, np.zeros((3, 3))))
        if 100 <= k <= 300:
            pos[2, 2] = -0.003 * (k % 2 == 0)
        if k == 300:
            states[2] = State.FLYING
        calls = bound.calls
        view = TickView(k, k / 40, names, pos.copy(), np.zeros((3, 3)), np.zeros(3), states.copy(), pos.copy())
        expected, got = full.check(view), fast.check(view)
        assert [(e.kind, e.drones, e.detail) for e in got.events] == [(e.kind, e.drones, e.detail)
                                                                      for e in expected.events]
        onsets += [(e.kind, e.drones[0], e.tick) for e in expected.events]
        if 0 < k < 100:
            still_ticks_computed += bound.calls - calls
    # d0 is past x = 3 after 72 steps of 7 mm (tick 171); d1 below z = 0 after 67 of 15 mm (tick 166); d2 is
    # flying 3 mm below the floor at tick 300 (landed there, it had no contact); d0 above 2.5 m after 89 of 17 mm
    assert onsets == [("collision_ground", "d1", 166), ("geofence_breach", "d1", 166),
                      ("geofence_breach", "d0", 171), ("collision_ground", "d2", 300),
                      ("geofence_breach", "d2", 300), ("geofence_breach", "d0", 388)]
    assert still_ticks_computed == 0   # standing still, landed on the floor included: every tick is skipped


class RecordedLaw:
    """Straight at the goal at 0.5 m/s, braking within 0.5 m, with z = -0.0 (a bit the loop must keep)."""

    def __init__(self):
        self.outputs = []

    def commands(self, positions, goals):
        offset = goals - positions
        distance = np.linalg.norm(offset, axis=1, keepdims=True)
        out = offset / np.maximum(distance, 1e-12) * 0.5 * np.minimum(1.0, distance / 0.5)
        out[:, 2] = -0.0
        self.outputs.append(out.copy())
        return out


class HoldDrone:
    """Holds one drone from tick ``first`` to tick ``last``."""

    def __init__(self, drone, first, last):
        self.drone, self.first, self.last = drone, first, last

    def check(self, view):
        actions = np.zeros(len(view.names), dtype=np.int8)
        actions[self.drone] = Action.HOLD if self.first <= view.tick <= self.last else Action.NONE
        return SafetyResponse(actions)


class KeepTicks:
    def __init__(self):
        self.ticks = []

    def write_tick(self, record):
        self.ticks.append(record)

    def write_events(self, events):
        pass


def test_loop_commands_are_the_guided_drones_commands_bit_for_bit_and_zero_for_the_others():
    starts = np.array([[0.0, 0.0, 1.0], [0.0, 2.0, 1.0]])
    goals = [[[1.5, 0.0, 1.0], [0.0, 0.0, 1.0]], [[0.5, 2.0, 1.0]]]
    law, recorder = RecordedLaw(), KeepTicks()
    drones = SimulatedDrones(starts, SimConfig(), 1 / 40, seed=0)
    missions = Missions(("d0", "d1"), starts, goals, [None, None], {}, MissionConfig(hover_s=0.5))
    loop = Loop(("d0", "d1"), drones, drones, law, missions, 40, monitors=(HoldDrone(0, 20, 29),), recorder=recorder)
    result = loop.run(30.0)
    assert result.reason == "done" and len(recorder.ticks) == len(law.outputs) == result.ticks
    kinds = {"all guided": 0, "some guided": 0}
    for record, out in zip(recorder.ticks, law.outputs):
        guided = (record.states == State.FLYING) | (record.states == State.FOLLOWING)
        assert record.commands.tobytes() == np.where(guided[:, None], out, 0.0).tobytes()
        kinds["all guided" if guided.all() else "some guided"] += 1
    seen = {int(s) for r in recorder.ticks for s in r.states}
    assert seen == {State.FLYING, State.HOVERING, State.LANDING, State.LANDED, State.HOLDING}
    assert [r.states[0] for r in recorder.ticks[20:30]] == [State.HOLDING] * 10
    assert kinds["all guided"] > 20 and kinds["some guided"] > 20


class LandDrone:
    """Lands one drone from loop time ``t`` on."""

    def __init__(self, drone, t):
        self.drone, self.t = drone, t

    def check(self, view):
        actions = np.zeros(len(view.names), dtype=np.int8)
        actions[self.drone] = Action.LAND if view.t >= self.t else Action.NONE
        return SafetyResponse(actions)


def test_a_drone_a_monitor_lands_is_landed_at_the_first_tick_at_the_landed_height():
    starts = np.array([[0.0, 0.0, 1.0], [0.0, 2.0, 1.0]])
    recorder = KeepTicks()
    drones = SimulatedDrones(starts, SimConfig(), 1 / 40, seed=0)
    # the other drone's goal is 4 m away at 0.5 m/s: no mission lands anyone within the 6 s
    missions = Missions(("d0", "d1"), starts, [[[4.0, 0.0, 1.0]], [[4.0, 2.0, 1.0]]], [None, None], {},
                        MissionConfig())
    loop = Loop(("d0", "d1"), drones, drones, RecordedLaw(), missions, 40, monitors=(LandDrone(0, 1.0),),
                recorder=recorder)
    result = loop.run(6.0)
    assert [(e.kind, e.drones) for e in result.events] == [("landed", ("d0",))]
    z = [r.positions[0, 2] for r in recorder.ticks]
    tick = result.events[0].tick
    assert z[tick] <= 0.1 < z[tick - 1] and recorder.ticks[tick].states[0] == State.LANDED
    # 0.9 m down at the 0.4 m/s land speed, after the velocity lag: a little over 2.25 s after t = 1 s
    assert 1.0 + 2.25 < tick / 40 < 1.0 + 2.25 + 0.5


def reference_step(dynamics, position, velocity, command, dt_s):
    """TelloDynamics.step as first written: every norm and both branches on every call."""
    speed = np.linalg.norm(command, axis=-1, keepdims=True)
    command = command * np.minimum(1.0, dynamics.max_speed_mps / np.maximum(speed, 1e-300))
    decay = math.exp(-dt_s / dynamics.tau_s)
    dv = (command - velocity) * (1.0 - decay)
    dv_norm = np.linalg.norm(dv, axis=-1, keepdims=True)
    dv_max = dynamics.max_accel_mps2 * dt_s
    limited = dv_norm > dv_max
    dv_limited = dv * (dv_max / np.maximum(dv_norm, 1e-300))
    lag_step = command * dt_s + (velocity - command) * (dynamics.tau_s * (1.0 - decay))
    accel_step = (velocity + 0.5 * dv_limited) * dt_s
    return position + np.where(limited, accel_step, lag_step), velocity + np.where(limited, dv_limited, dv)


def test_dynamics_shortcuts_are_the_full_formula_bit_for_bit():
    rng = np.random.default_rng(4)
    dynamics = TelloDynamics(tau_s=0.25, max_speed_mps=1.0, max_accel_mps2=2.0)
    for trial in range(3000):
        scale = 10.0 ** rng.integers(-3, 2)   # from well inside both limits to far beyond them
        p, v, c = (rng.normal(size=(4, 3)) * scale for _ in range(3))
        if trial % 10 == 0:
            c[0, 1] = np.nan
        got, want = dynamics.step(p, v, c, 0.025), reference_step(dynamics, p, v, c, 0.025)
        assert got[0].tobytes() == want[0].tobytes() and got[1].tobytes() == want[1].tobytes()


def test_log_rows_are_the_bytes_csv_writes(tmp_path):
    names = ("red", 'q"uote', "a,b")
    tricky = [0.1 + 0.2, 1e-300, -0.0, 0.0, 1 / 3, 2.5e17, 1e16, 1e-5, -7.000000000000001, np.inf, np.nan]
    rng = np.random.default_rng(5)
    expected = io.StringIO()
    reference = csv.writer(expected, lineterminator="\n")
    reference.writerow(("tick", "t", "drone", "x", "y", "z", "vx", "vy", "vz", "cmd_vx", "cmd_vy", "cmd_vz",
                        "goal_x", "goal_y", "goal_z", "state", "goal_index", "mocap_age"))
    with LogWriter(tmp_path, names) as writer:
        goals = rng.normal(size=(3, 3))
        for k in range(60):
            values = rng.normal(size=(3, 12)) * 10.0 ** rng.integers(-6, 6)
            values.flat[rng.integers(0, 36, 5)] = rng.choice(tricky, 5)
            values[:, 9:] = goals if k % 7 else -0.0 * goals   # the same goals, and ones equal to them but signed
            states = rng.integers(0, len(State), 3).astype(np.int8)
            record = TickRecord(k, k / 40, values[:, :3], values[:, 3:6], np.full(3, k * 1e-3), values[:, 6:9],
                                values[:, 9:], np.array([k // 20, 0, 1]), states, 1e-3, 5e-4, 0.0)
            writer.write_tick(record)
            for i, name in enumerate(names):
                reference.writerow([k, k / 40, name, *values[i].tolist(), State(states[i]).name.lower(),
                                    k // 20 if i == 0 else i - 1, k * 1e-3])
    assert (tmp_path / "log.csv").read_text(encoding="utf-8") == expected.getvalue()
