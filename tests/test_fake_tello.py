"""FakeTello: the Tello SDK text protocol over real UDP on 127.0.0.7x, and its dynamics."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from djitellopy.tello import Tello

from pgflow_cli.fake_tello import FakeTello, FakeTelloFaults, FakeTelloParams, tello_state_string
from pgflow_cli.scenario import SimConfig
from pgflow_cli.dynamics import TelloDynamics

FAST = FakeTelloParams(takeoff_s=0.3, land_speed_mps=3.0)
QUICK = TelloDynamics(tau_s=0.1, max_speed_mps=1.0, max_accel_mps2=10.0)   # settles in 0.6 s


class Client:
    """A bare SDK client: command socket and state socket on 127.0.0.1, ephemeral ports."""

    def __init__(self, fake: FakeTello):
        self.addr = (fake.ip, fake.port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.state = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.state.bind(("127.0.0.1", 0))

    def send(self, text: str) -> None:
        self.sock.sendto(text.encode(), self.addr)

    def ask(self, text: str, timeout_s: float = 1.0) -> str | None:
        self.send(text)
        return self.reply(timeout_s)

    def reply(self, timeout_s: float) -> str | None:
        self.sock.settimeout(timeout_s)
        try:
            data, source = self.sock.recvfrom(2048)
        except TimeoutError:
            return None
        assert source == self.addr
        return data.decode()

    def enter_sdk(self) -> None:
        assert self.ask("command") == "ok"
        assert self.ask(f"port {self.state.getsockname()[1]} 11111") == "ok"

    def state_line(self, timeout_s: float = 1.0) -> str:
        """The next state packet sent after this call (older queued ones are dropped)."""
        self.state.setblocking(False)
        try:
            while True:
                self.state.recvfrom(2048)
        except BlockingIOError:
            pass
        self.state.settimeout(timeout_s)
        data, source = self.state.recvfrom(2048)
        assert source[0] == self.addr[0]
        return data.decode("ascii")

    def close(self) -> None:
        self.sock.close()
        self.state.close()


@pytest.fixture
def make():
    made = []

    def factory(ip: str, *args, **kwargs) -> tuple[FakeTello, Client]:
        fake = FakeTello(ip, *args, **kwargs)
        client = Client(fake)
        made.append((fake, client))
        return fake, client

    yield factory
    for fake, client in made:
        client.close()
        fake.close()


def wait_for(predicate, timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


# ----------------------------------------------------------------------- protocol

def test_nothing_is_answered_before_command(make):
    fake, client = make("127.0.0.71")
    assert fake.dynamics == TelloDynamics.from_sim_config(SimConfig())   # the simulator's Tello
    assert client.ask("battery?", timeout_s=0.2) is None
    assert client.ask("command") == "ok"
    assert client.ask("battery?") == "87"
    assert client.ask("land") == "error"            # not flying
    assert client.ask("flip x") == "unknown command: flip x"
    assert client.ask("port nope 11111") == "error"
    assert fake.received() == {"battery?": 2, "command": 1, "land": 1, "flip": 1, "port": 1}


def test_state_string_parses_with_djitellopy(make):
    fake, client = make("127.0.0.72", (1.0, 2.0, 0.0), 30.0, params=FakeTelloParams(battery_pct=64))
    client.enter_sdk()
    line = client.state_line()
    assert line.endswith(";\r\n")
    state = Tello.parse_state(line)
    assert state == {"pitch": 0, "roll": 0, "yaw": 0, "vgx": 0, "vgy": 0, "vgz": 0, "templ": 60,
                     "temph": 62, "tof": 10, "h": 0, "bat": 64, "baro": 0.0, "time": 0,
                     "agx": 0.0, "agy": 0.0, "agz": -1000.0}


def test_state_string_fields():
    line = tello_state_string(yaw_deg=-45.4, velocity_frd_mps=np.array([0.51, -0.2, 0.0]),
                              height_cm=87.6, tof_cm=87.6, battery_pct=55.5, baro_m=1.234,
                              motor_time_s=12.9, temperature_c=(70, 73),
                              accel_frd_mg=np.array([1.0, -2.0, -999.0]))
    assert line == ("pitch:0;roll:0;yaw:-45;vgx:5;vgy:-2;vgz:0;templ:70;temph:73;tof:88;h:88;"
                    "bat:56;baro:1.23;time:12;agx:1.00;agy:-2.00;agz:-999.00;\r\n")


def test_takeoff_rc_forward_at_yaw_90_flies_north_then_lands(make):
    fake, client = make("127.0.0.73", (2.0, -1.0, 0.25), 90.0, params=FAST, dynamics=QUICK)
    client.enter_sdk()
    assert client.ask("takeoff", timeout_s=2.0) == "ok"
    position, yaw = fake.pose()
    assert fake.mode == "flying"
    np.testing.assert_allclose(position, [2.0, -1.0, 0.25 + 0.9], atol=1e-12)
    assert yaw == pytest.approx(math.pi / 2)
    client.send("rc 0 50 0 0")                      # forward 0.5 m/s, held until the next rc
    time.sleep(0.6)                                 # 6 time constants: e^-6 = 0.25 % left
    np.testing.assert_allclose(fake.velocity(), [0.0, 0.5, 0.0], atol=0.005)
    position, _ = fake.pose()
    assert position[0] == pytest.approx(2.0, abs=1e-9)
    assert position[1] > -1.0 + 0.2
    state = Tello.parse_state(client.state_line())
    assert state["vgx"] == 5 and state["vgy"] == 0 and state["h"] == 90
    assert client.ask("land", timeout_s=2.0) == "ok"
    assert fake.mode == "landed"
    assert fake.pose()[0][2] == 0.25


def test_rc_right_and_yaw_clockwise(make):
    fake, client = make("127.0.0.74", (0.0, 0.0, 0.0), 0.0, params=FAST, dynamics=QUICK)
    client.enter_sdk()
    assert client.ask("takeoff", timeout_s=2.0) == "ok"
    client.send("rc 40 0 -20 0")                    # right 0.4 m/s at yaw 0 = south, down 0.2 m/s
    time.sleep(0.6)
    np.testing.assert_allclose(fake.velocity(), [0.0, -0.4, -0.2], atol=0.005)
    client.send("rc 0 0 0 100")                     # full clockwise yaw: 100 deg/s
    time.sleep(0.3)
    client.send("rc 0 0 0 0")
    time.sleep(0.05)                                # let the fake take the stop
    _, yaw = fake.pose()
    assert -math.radians(100) < yaw < -math.radians(10)
    assert Tello.parse_state(client.state_line())["yaw"] == pytest.approx(-math.degrees(yaw), abs=1)


def test_emergency_drops_the_drone(make):
    fake, client = make("127.0.0.75", params=FAST)
    client.enter_sdk()
    assert client.ask("takeoff", timeout_s=2.0) == "ok"
    assert client.ask("emergency") == "ok"
    # free fall from 0.9 m lasts sqrt(2 * 0.9 / 9.81) = 0.43 s
    assert wait_for(lambda: fake.mode == "landed", 2.0)
    assert fake.pose()[0][2] == 0.0
    assert client.ask("emergency") == "ok"          # harmless when landed


def test_lands_itself_without_commands(make):
    fake, client = make("127.0.0.76", params=FakeTelloParams(takeoff_s=0.2, land_speed_mps=3.0,
                                                             idle_land_s=0.4))
    client.enter_sdk()
    assert client.ask("takeoff", timeout_s=2.0) == "ok"
    assert fake.mode == "flying"
    client.ask("battery?")                          # a read does not count as a command
    assert wait_for(lambda: fake.mode == "landed", 3.0)
    assert fake.pose()[0][2] == 0.0
    assert client.reply(0.1) is None                # the self-landing is not answered


# ------------------------------------------------------------------------- faults

def test_silent_fake_answers_nothing(make):
    fake, client = make("127.0.0.77", faults=FakeTelloFaults(silent=True))
    assert client.ask("command", timeout_s=0.3) is None
    client.state.settimeout(0.3)
    with pytest.raises(TimeoutError):
        client.state.recvfrom(2048)
    assert fake.received() == {}


def test_error_replies_and_late_replies(make):
    fake, client = make("127.0.0.78", faults=FakeTelloFaults(error_on=frozenset({"takeoff"}),
                                                             reply_delay_s=0.3))
    assert client.ask("command", timeout_s=0.1) is None    # not before it is due
    assert client.reply(2.0) == "ok"
    assert client.ask("takeoff", timeout_s=2.0) == "error"
    assert fake.mode == "landed"


def test_loss_is_seeded_and_near_its_fraction(make):
    counts = []
    for ip in ("127.0.0.79", "127.0.0.80"):
        fake, client = make(ip, faults=FakeTelloFaults(loss=0.5, seed=7))
        for _ in range(200):
            client.send("keepalive")
        wait_for(lambda: False, 0.3)               # let the fake drain its socket
        counts.append(fake.received().get("keepalive", 0))
    # binomial(200, 0.5): mean 100, sd 7.1; +-4 sd
    assert 72 <= counts[0] <= 128
    assert counts[0] == counts[1]
