"""TelloFleet over real djitellopy and real UDP against FakeTellos on 127.0.0.6x; rc mapping."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from pgflow_cli.fake_tello import FakeTello, FakeTelloFaults, FakeTelloParams
from pgflow_cli.rc import body_velocity, enu_velocity, enu_velocity_to_rc
from pgflow_cli.scenario import Drone, TelloLink
from pgflow_cli.dynamics import TelloDynamics
from pgflow_cli.tello import FleetTiming, TelloError, TelloFleet, TelloRefused, TelloUnreachable

FAST = FakeTelloParams(takeoff_s=0.3, land_speed_mps=3.0)
QUICK = TelloDynamics(tau_s=0.1, max_speed_mps=1.0, max_accel_mps2=10.0)   # settles in 0.6 s
TIMING = FleetTiming(takeoff_timeout_s=3.0, state_timeout_s=1.0)


# ------------------------------------------------------------------ rc mapping

def test_rc_at_yaw_zero_forward_is_east_and_right_is_south():
    rc = enu_velocity_to_rc([[0.5, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, -0.25]], [0.0, 0.0, 0.0], 100.0)
    np.testing.assert_array_equal(rc, [[0, 50, 0, 0], [-30, 0, 0, 0], [0, 0, -25, 0]])
    assert rc.dtype == np.int64


def test_rc_at_yaw_90_facing_north():
    rc = enu_velocity_to_rc([[0.5, 0.0, 0.0], [0.0, 0.5, 0.0]], [math.pi / 2] * 2, 100.0)
    np.testing.assert_array_equal(rc, [[50, 0, 0, 0], [0, 50, 0, 0]])


def test_rc_at_yaw_minus_135():
    # forward = (cos, sin)(-135 deg) = (-0.7071, -0.7071); right = (sin, -cos) = (-0.7071, 0.7071)
    # v = (0.4, 0.2, -0.1): forward -0.42426, right -0.14142, up -0.1; x 100 and rounded
    rc = enu_velocity_to_rc([[0.4, 0.2, -0.1]], [math.radians(-135)], 100.0)
    np.testing.assert_array_equal(rc, [[-14, -42, -10, 0]])


def test_body_velocity_and_its_inverse():
    # yaw 0: forward is east, right is south; yaw 90: forward is north, right is east
    body = [[0.3, 1.0, 0.5], [0.3, 1.0, 0.5]]
    enu = enu_velocity(body, [0.0, math.pi / 2])
    np.testing.assert_allclose(enu, [[1.0, -0.3, 0.5], [0.3, 1.0, 0.5]], atol=1e-15)
    yaw = np.radians([-135.0, 10.0, 170.0])
    v = np.array([[0.4, 0.2, -0.1], [-1.0, 2.0, 0.0], [0.0, 0.5, 0.25]])
    np.testing.assert_allclose(enu_velocity(body_velocity(v, yaw), yaw), v, atol=1e-15)


def test_rc_saturates_per_channel_and_scales_per_drone():
    rc = enu_velocity_to_rc([[3.0, 0.0, 0.0], [-2.0, -2.0, -2.0], [0.3, 0.0, 0.2]], [0.0, 0.0, 0.0],
                            np.array([100.0, 100.0, 70.0]))
    np.testing.assert_array_equal(rc, [[0, 100, 0, 0], [100, -100, -100, 0], [0, 21, 14, 0]])


def test_rc_velocity_p_loop_and_yaw_hold():
    # yaw 0: error (0.2, -0.1, 0) -> forward 0.2, right 0.1; rc = 100 * 0.5 + 100 * 0.2 ...
    rc = enu_velocity_to_rc([[0.5, 0.0, 0.0]], [0.0], 100.0, velocity_gain=100.0,
                            v_measured=[[0.3, 0.1, 0.0]])
    np.testing.assert_array_equal(rc, [[10, 70, 0, 0]])
    with pytest.raises(ValueError):
        enu_velocity_to_rc([[0.5, 0.0, 0.0]], [0.0], 100.0, velocity_gain=100.0)
    # yaw 170 deg wanting -170 deg: shortest turn is +20 deg CCW -> d = -50 * 0.349 = -17
    rc = enu_velocity_to_rc([[0.0, 0.0, 0.0]], [math.radians(170)], 100.0,
                            yaw_target_rad=[math.radians(-170)], yaw_gain_rc_per_rad=50.0)
    np.testing.assert_array_equal(rc, [[0, 0, 0, -17]])


# ----------------------------------------------------------------- fixtures

@pytest.fixture
def arena():
    """make(name, ip, position, yaw_deg, **fake_kwargs) -> (Drone, FakeTello); all closed after."""
    fakes: list[FakeTello] = []

    def make(name: str, ip: str, position=(0.0, 0.0, 0.0), yaw_deg: float = 0.0,
             link: dict | None = None, **kwargs) -> tuple[Drone, FakeTello]:
        kwargs.setdefault("params", FAST)
        fake = FakeTello(ip, position, yaw_deg, **kwargs)
        fakes.append(fake)
        link = {"command_timeout_s": 0.3, **(link or {})}
        return Drone(name=name, start=(position[0], position[1], 1.0), tello=TelloLink(ip=ip, **link)), fake

    yield make
    for fake in fakes:
        fake.close()


def stream(fleet: TelloFleet, fakes: list[FakeTello], v_enu: np.ndarray, duration_s: float,
           rate_hz: float = 40.0) -> None:
    """Send velocity commands at rate_hz for duration_s, yaw read from the fakes as mocap would."""
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        fleet.send_velocity(v_enu, np.array([f.pose()[1] for f in fakes]))
        time.sleep(1.0 / rate_hz)


# -------------------------------------------------------------------- fleet

def test_fleet_connects_flies_in_enu_and_lands(arena):
    red, red_fake = arena("red", "127.0.0.61", (0.0, 0.0, 0.0), 0.0, dynamics=QUICK)
    blue, blue_fake = arena("blue", "127.0.0.62", (2.0, 1.0, 0.0), -135.0, dynamics=QUICK,
                            params=FakeTelloParams(takeoff_s=0.3, land_speed_mps=3.0, battery_pct=64))
    fakes = [red_fake, blue_fake]
    with TelloFleet([red, blue], TIMING) as fleet:
        assert fleet.loopback
        times = fleet.connect()
        assert set(times) == {"red", "blue"}
        assert fleet.battery() == {"red": 87, "blue": 64}
        assert fleet.state("blue")["bat"] == 64           # state reached djitellopy's dict
        fleet.takeoff()
        assert [f.mode for f in fakes] == ["flying", "flying"]
        start = np.array([f.pose()[0] for f in fakes])
        np.testing.assert_allclose(start[:, 2], [0.9, 0.9], atol=1e-12)
        v_cmd = np.array([[0.4, 0.0, 0.0], [-0.2, 0.3, 0.1]])
        stream(fleet, fakes, v_cmd, 0.8)
        # the fakes move in the commanded ENU direction whatever their heading
        np.testing.assert_allclose(np.array([f.velocity() for f in fakes]), v_cmd, atol=0.01)
        moved = np.array([f.pose()[0] for f in fakes]) - start
        cosine = np.sum(moved * v_cmd, axis=1) / np.linalg.norm(moved, axis=1) / np.linalg.norm(v_cmd, axis=1)
        assert np.all(cosine > 0.999)
        np.testing.assert_array_equal(red_fake.rc, [0, 40, 0, 0])
        # blue at yaw -135: right = -0.7071*-0.2 + 0.7071*0.3, forward = -0.7071*(-0.2+0.3)
        np.testing.assert_array_equal(blue_fake.rc, [35, -7, 10, 0])
        assert fleet.land_all(wait_s=3.0) == ()
        assert [f.mode for f in fakes] == ["landed", "landed"]
        np.testing.assert_allclose([f.pose()[0][2] for f in fakes], [0.0, 0.0])
        rc_count = red_fake.received()["rc"]
        np.testing.assert_array_equal(fleet.send_velocity(v_cmd, [0.0, 0.0]), np.zeros((2, 4)))
        time.sleep(0.05)
        assert red_fake.received()["rc"] == rc_count       # nothing is sent to a landed drone


def test_silent_drone_fails_connect_by_name_within_our_bound(arena):
    red, _ = arena("red", "127.0.0.63")
    blue, _ = arena("blue", "127.0.0.64", faults=FakeTelloFaults(silent=True))
    timing = FleetTiming(tries=2)
    with TelloFleet([red, blue], timing) as fleet:
        t0 = time.monotonic()
        with pytest.raises(TelloUnreachable) as caught:
            fleet.connect()
        elapsed = time.monotonic() - t0
    assert caught.value.unreachable == ("blue",)
    assert caught.value.names == ("blue",)
    assert "blue" in str(caught.value) and "127.0.0.64" in str(caught.value)
    # never hangs: 2 tries x 0.3 s, plus the join margin (a generous bound, not a speed test)
    assert elapsed < 2 * 0.3 + timing.join_margin_s + 1.0


def test_error_reply_is_reported_by_name(arena):
    red, red_fake = arena("red", "127.0.0.65")
    blue, blue_fake = arena("blue", "127.0.0.66", faults=FakeTelloFaults(error_on=frozenset({"takeoff"})))
    with TelloFleet([red, blue], TIMING) as fleet:
        fleet.connect()
        with pytest.raises(TelloRefused) as caught:
            fleet.takeoff()
        assert caught.value.failures == {"blue": "replied 'error'"}
        assert red_fake.mode == "flying" and blue_fake.mode == "landed"
        assert fleet.land_all(wait_s=3.0) == ()          # blue answers 'error' (not flying): it answered
        assert red_fake.mode == "landed"


def test_lossy_links_work_through_retries(arena):
    # 25 % of commands and of replies lost; seeded, so the same datagrams are lost every run
    made = [arena(f"d{k}", f"127.0.0.{67 + k}", link={"command_timeout_s": 0.1},
                  faults=FakeTelloFaults(loss=0.25, seed=k)) for k in range(3)]
    with TelloFleet([d for d, _ in made], FleetTiming(tries=8)) as fleet:
        fleet.connect()
        assert fleet.battery() == {"d0": 87, "d1": 87, "d2": 87}
    received = sum(sum(f.received().values()) for _, f in made)
    assert received > 9                                   # some replies were lost and re-asked


def test_rc_stream_defeats_the_idle_landing_which_then_happens(arena):
    params = FakeTelloParams(takeoff_s=0.2, land_speed_mps=3.0, idle_land_s=0.5)
    red, fake = arena("red", "127.0.0.70", params=params)
    with TelloFleet([red], TIMING) as fleet:
        fleet.connect()
        fleet.takeoff()
        stream(fleet, [fake], np.zeros((1, 3)), 1.0)      # hover rc 0 0 0 0 for 2 x idle_land_s
        assert fake.mode == "flying"
        deadline = time.monotonic() + 3.0
        while fake.mode != "landed" and time.monotonic() < deadline:
            time.sleep(0.02)
        assert fake.mode == "landed"
        assert fake.pose()[0][2] == 0.0


def test_land_all_is_bounded_when_a_drone_vanished(arena):
    red, red_fake = arena("red", "127.0.0.58")
    blue, blue_fake = arena("blue", "127.0.0.59")
    with TelloFleet([red, blue], TIMING) as fleet:
        fleet.connect()
        fleet.takeoff()
        blue_fake.close()                                # out of range / battery gone
        t0 = time.monotonic()
        assert fleet.land_all(wait_s=1.0) == ("blue",)
        elapsed = time.monotonic() - t0
        assert red_fake.mode == "landed"
        assert elapsed < 1.0 + 1.0                      # bounded by wait_s (generous margin)
        t0 = time.monotonic()
        assert fleet.land_all() == ("red", "blue")      # wait_s=0: fire and return
        fleet.emergency_all()
        assert time.monotonic() - t0 < 0.5


def test_fleet_refuses_bad_address_sets(arena):
    red, _ = arena("red", "127.0.0.57")
    with TelloFleet([red], TIMING):
        pass                                              # the loopback link is installed now
    real = Drone(name="real", start=(0, 0, 1), tello=TelloLink(ip="192.168.1.61"))
    with pytest.raises(ValueError, match="mix loopback"):
        TelloFleet([red, real])
    with pytest.raises(ValueError, match="share the Tello address"):
        TelloFleet([red, red.model_copy(update={"name": "twin"})])
    with pytest.raises(ValueError, match="without a tello"):
        TelloFleet([Drone(name="sim", start=(0, 0, 1))])
    with pytest.raises(TelloError, match="fresh process"):
        TelloFleet([real])
