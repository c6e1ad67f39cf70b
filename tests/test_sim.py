"""Simulated Tellos and moving targets against closed-form motion."""

import math

import numpy as np
import pytest

from pgflow_cli.loop import State
from pgflow_cli.scenario import SimConfig
from pgflow_cli.dynamics import TelloDynamics
from pgflow_cli.missions import RandomWalk, WaypointPath
from pgflow_cli.sim import SimulatedDrones

DT = 1.0 / 40.0


def fly(drones: SimulatedDrones, command, ticks: int, state=State.FLYING):
    """Hold one command for all drones for ``ticks`` loop ticks; return the last true state."""
    n = len(drones.positions)
    for k in range(ticks):
        drones.poses(k * DT)
        drones.send(k * DT, np.tile(command, (n, 1)), np.full(n, state))
    drones.poses(ticks * DT)
    return drones.positions.copy(), drones.velocities.copy()


def test_velocity_lag_step_response_is_exact():
    tau, u = 0.3, 0.5
    config = SimConfig(velocity_lag_s=tau, max_accel_mps2=1e9, max_speed_mps=10.0, substeps=3)
    drones = SimulatedDrones(np.array([[0.0, 0.0, 1.0]]), config, DT, seed=0)
    position, velocity = fly(drones, [u, 0.0, 0.0], 80)
    t = 80 * DT
    assert velocity[0, 0] == pytest.approx(u * (1 - math.exp(-t / tau)), abs=1e-12)
    assert position[0, 0] == pytest.approx(u * (t - tau * (1 - math.exp(-t / tau))), abs=1e-12)
    assert position[0, 1:] == pytest.approx([0.0, 1.0], abs=0.0)


def test_acceleration_limit_gives_a_linear_ramp():
    # a very fast lag: the acceleration limit alone shapes the start of the response
    config = SimConfig(velocity_lag_s=1e-3, max_accel_mps2=1.0, max_speed_mps=10.0, substeps=4)
    drones = SimulatedDrones(np.zeros((1, 3)), config, DT, seed=0)
    position, velocity = fly(drones, [0.0, 0.8, 0.0], 20)   # t = 0.5 s < 0.8 s of ramp
    assert velocity[0, 1] == pytest.approx(0.5, abs=1e-12)
    assert position[0, 1] == pytest.approx(0.5 * 1.0 * 0.5 ** 2, abs=1e-12)


def test_commands_are_clipped_to_max_speed():
    config = SimConfig(velocity_lag_s=0.1, max_speed_mps=1.0, max_accel_mps2=100.0)
    drones = SimulatedDrones(np.zeros((1, 3)), config, DT, seed=0)
    _, velocity = fly(drones, [3.0, 4.0, 0.0], 200)          # 5 m/s asked, 5 s = 50 lag constants
    assert velocity[0] == pytest.approx([0.6, 0.8, 0.0], abs=1e-12)


def test_dynamics_step_matches_the_velocity_model_protocol_shapes():
    dynamics = TelloDynamics(tau_s=0.25, max_speed_mps=1.0, max_accel_mps2=2.0)
    position, velocity = dynamics.step(np.zeros((4, 2, 3)), np.zeros((4, 2, 3)), np.ones((4, 2, 3)), 0.01)
    assert position.shape == velocity.shape == (4, 2, 3)
    # 1.73 m/s asked is clipped to 1 m/s; the step is acceleration-limited: 2 m/s^2 * 0.01 s
    assert np.linalg.norm(velocity[0, 0]) == pytest.approx(0.02, rel=1e-12)


def test_land_manoeuvre_descends_to_the_ground_and_stays():
    config = SimConfig(velocity_lag_s=0.2, land_speed_mps=0.4, max_accel_mps2=100.0)
    drones = SimulatedDrones(np.array([[1.0, 2.0, 1.0]]), config, DT, seed=0)
    position, velocity = fly(drones, [0.3, 0.0, 0.0], 200, state=State.LANDING)
    assert position[0] == pytest.approx([1.0, 2.0, 0.0], abs=0.0)
    assert velocity[0] == pytest.approx([0.0, 0.0, 0.0], abs=0.0)
    # before touching down it descends at the land speed (after the lag settles)
    drones = SimulatedDrones(np.array([[0.0, 0.0, 3.0]]), config, DT, seed=0)
    _, velocity = fly(drones, [0.0, 0.0, 0.0], 80, state=State.LANDING)
    assert velocity[0, 2] == pytest.approx(-0.4 * (1 - math.exp(-2.0 / 0.2)), abs=1e-12)


def test_mocap_latency_reports_the_pose_of_an_earlier_tick():
    commands = [np.array([[0.2 * math.sin(0.1 * k), 0.1, 0.0]]) for k in range(60)]
    late = SimulatedDrones(np.zeros((1, 3)), SimConfig(mocap_latency_s=0.1), DT, seed=0)
    truth = SimulatedDrones(np.zeros((1, 3)), SimConfig(), DT, seed=0)
    seen, true = [], []
    for k, command in enumerate(commands):
        seen.append(late.poses(k * DT))
        true.append(truth.poses(k * DT))
        late.send(k * DT, command, np.array([State.FLYING]))
        truth.send(k * DT, command, np.array([State.FLYING]))
    for k in range(4, 60):
        np.testing.assert_array_equal(seen[k].positions, true[k - 4].positions)
        np.testing.assert_array_equal(seen[k].velocities, true[k - 4].velocities)
        assert seen[k].ages[0] == pytest.approx(0.1, abs=1e-12)


def test_position_noise_is_seeded_gaussian():
    def samples(seed):
        drones = SimulatedDrones(np.zeros((3, 3)), SimConfig(noise_std_m=0.01), DT, seed=seed)
        return np.array([drones.poses(k * DT).positions for k in range(2000)])

    a, b, c = samples(3), samples(3), samples(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # 18000 samples: the standard deviation is estimated to ~0.5 %, the mean to ~0.75e-4 m
    assert a.std() == pytest.approx(0.01, rel=0.03)
    assert abs(a.mean()) < 4e-4


def test_waypoint_path_moves_at_constant_speed_along_its_legs():
    square = np.array([[0, 0, 1], [2, 0, 1], [2, 1, 1]], dtype=float)
    once = WaypointPath(square, speed_mps=0.5, loop=False)
    assert once.length_m == pytest.approx(3.0)
    assert once.position(1.0) == pytest.approx([0.5, 0.0, 1.0])
    assert once.position(5.0) == pytest.approx([2.0, 0.5, 1.0])
    assert once.position(100.0) == pytest.approx([2.0, 1.0, 1.0])
    assert not once.finished(5.9) and once.finished(6.0)
    looped = WaypointPath(square, speed_mps=0.5, loop=True)
    closing = math.hypot(2, 1)
    assert looped.length_m == pytest.approx(3.0 + closing)
    # halfway along the closing leg (2, 1) -> (0, 0), then again one lap later
    halfway = (3.0 + closing / 2) / 0.5
    assert looped.position(halfway) == pytest.approx([1.0, 0.5, 1.0])
    assert looped.position(halfway + looped.length_m / 0.5) == pytest.approx([1.0, 0.5, 1.0])
    assert not looped.finished(1e6)
    assert WaypointPath(square[:1], 0.3, False).position(7.0) == pytest.approx(square[0])


def box_clearance(center, half):
    """Signed distance to an axis-aligned box (closed form): the test's building."""
    center, half = np.asarray(center, float), np.asarray(half, float)

    def clearance(points):
        q = np.abs(np.asarray(points, float) - center) - half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        return outside + np.minimum(q.max(axis=-1), 0.0)
    return clearance


def walk(seed, clearance=None, margin=0.5, start=(0.0, -2.0, 1.0)):
    bounds = np.array([[-4.0, -4.0, 0.0], [4.0, 4.0, 3.0]])
    return RandomWalk(np.array(start), speed_mps=0.5, hold_s=2.0, seed=seed, bounds=bounds,
                      clearance=clearance, margin_m=margin, dt_s=DT)


def test_random_walk_stays_inside_the_arena_and_off_the_building():
    clearance = box_clearance([0.0, 0.0, 0.75], [1.0, 1.0, 0.75])   # a 2 x 2 x 1.5 m block
    target = walk(7, clearance)
    path = np.array([target.position(k * DT) for k in range(8000)])  # 200 s
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    moving = steps > 0
    assert steps[moving] == pytest.approx(0.5 * DT, rel=1e-9)
    assert moving.mean() > 0.95
    assert np.all(path[:, 2] == 1.0)
    assert np.all(np.abs(path[:, :2]) <= 3.5 + 0.5 * DT)
    assert clearance(path).min() >= 0.5 - 1e-12
    # it explores: all four quadrants visited
    assert {(bool(x > 0), bool(y > 0)) for x, y in path[:, :2]} == {(a, b) for a in (0, 1) for b in (0, 1)}


def test_random_walk_is_deterministic_for_a_seed():
    def path(seed, every=1):
        target = walk(seed)
        return np.array([target.position(k * DT) for k in range(0, 2000, every)])

    a = path(5)
    np.testing.assert_array_equal(a[::7], path(5, every=7))   # sampled less often: the same walk
    c = path(6)
    assert np.abs(a - c).max() > 0.5


def test_random_walk_starting_inside_the_margin_moves_out():
    clearance = box_clearance([0.0, 0.0, 0.75], [1.0, 1.0, 0.75])
    target = walk(1, clearance, start=(0.0, -1.2, 1.0))      # 0.2 m from the block, margin 0.5 m
    path = np.array([target.position(k * DT) for k in range(400)])
    gaps = clearance(path)
    assert np.all(np.diff(gaps[gaps < 0.5]) > 0) and gaps[-1] >= 0.5


def test_near_clearance_is_exact_near_buildings_and_a_lower_bound_elsewhere():
    from pgflow_cli.geometry import ClearanceField, NearClearance, box

    left = box((1.0, 1.0, 2.0), panel_size=0.5)
    right = box((1.0, 2.0, 1.0), panel_size=0.5)
    right.apply_translation([3.0, 0.0, 0.0])
    rng = np.random.default_rng(2)
    points = rng.uniform([-2, -2, 0], [5, 2, 3], size=(400, 3))
    exact = ClearanceField([left, right])(points)
    near = NearClearance([left, right], reach_m=0.3)(points)
    close = exact < 0.3
    assert close.sum() > 20 and (~close).sum() > 200
    np.testing.assert_allclose(near[close], exact[close], atol=1e-12)
    assert np.all(near[~close] >= 0.3 - 1e-12) and np.all(near[~close] <= exact[~close] + 1e-12)
    assert (exact < 0).sum() >= 5
    # the smallest clearance is found exactly, however deep or far it is
    field = NearClearance([left, right], reach_m=0.3)
    assert field.minimum(points) == pytest.approx(exact.min(), abs=1e-12) and exact.min() < 0
    outside = points[exact > 0.8]
    assert field.minimum(outside) == pytest.approx(exact[exact > 0.8].min(), abs=1e-12)
    # closed form: straight above the left block's top face, and beside the right block
    np.testing.assert_allclose(NearClearance([left, right], 0.5)(np.array([[0, 0, 2.2], [3, 1.25, 0.5]])),
                               [0.2, 0.25], atol=1e-12)
