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
    assert client.ask("flip x") == "error"               # a known command with a bad argument
    assert client.ask("dance 3") == "unknown command: dance 3"
    assert client.ask("port nope 11111") == "error"
    assert fake.received() == {"battery?": 2, "command": 1, "land": 1, "flip": 1, "port": 1, "<unknown>": 1}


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


def test_lands_itself_without_commands_counted_from_the_end_of_take_off(make):
    # the SDK: "Tello lands automatically if it receives no command for 15 seconds", a read included
    fake, client = make("127.0.0.76", params=FakeTelloParams(takeoff_s=0.6, land_speed_mps=3.0,
                                                             idle_land_s=0.4))
    client.enter_sdk()
    assert client.ask("takeoff", timeout_s=2.0) == "ok"   # 0.6 s climbing: the idle timer waits for its end
    assert fake.mode == "flying"
    for _ in range(5):                              # reads every 0.2 s keep it up for 1 s
        assert client.ask("battery?") == "87"
        time.sleep(0.2)
        assert fake.mode == "flying"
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


# ------------------------------------------------------------- hostile datagrams

KILLERS = ["rc 1e23 0 0 0", "rc 100000000000000000000000 0 0 0", "rc 101 0 0 0", "rc nan 0 0 0", "rc 1 2 3",
           "port 99999 11111", "port -1 11111", "port 0 0", "forward 1e9", "go 0 0 0 50", "cw 361", "speed 0",
           "battery? now", "\x00\xff\xfe garbage", "x" * 4000, "command " * 300, "flip", "takeoff 1"]


def test_the_fake_survives_any_datagram_and_flies_on(make):
    fake, client = make("127.0.0.81", params=FAST, dynamics=QUICK)
    client.enter_sdk()
    assert client.ask("takeoff", timeout_s=2.0) == "ok"
    client.send("rc 0 50 0 0")
    for text in KILLERS:
        answer = client.ask(text, timeout_s=0.3)
        assert answer in (None, "error") or answer.startswith("unknown command: "), (text, answer)
        if text.startswith("rc"):
            assert answer is None                   # rc is never answered
    client.sock.sendto(bytes(range(256)), client.addr)
    assert client.reply(1.0).isprintable()            # named back without its control bytes
    assert client.ask("battery?") == "87"           # the thread is alive and answers
    np.testing.assert_array_equal(fake.rc, [0, 50, 0, 0])   # no refused rc changed the sticks
    state = Tello.parse_state(client.state_line())   # still streaming to the port it was given
    assert state["h"] == 90
    assert client.ask("land", timeout_s=2.0) == "ok" and fake.mode == "landed"
    assert len(fake.received()) <= 12                # junk is counted as <unknown>, not one word each


def test_the_reads_djitellopy_asks_parse_as_it_parses_them(make):
    fake, client = make("127.0.0.82", (0.0, 0.0, 0.0), 0.0, params=FAST)
    client.enter_sdk()
    assert client.ask("takeoff", timeout_s=2.0) == "ok"
    integers = {word: int(client.ask(word)) for word in ("battery?", "speed?", "time?", "height?", "temp?",
                                                          "baro?", "wifi?", "sdk?")}
    assert integers["battery?"] == 87 and integers["speed?"] == 100 and integers["height?"] == 90
    assert integers["sdk?"] == 20 and integers["temp?"] == 62 and integers["baro?"] == 1
    assert Tello.parse_state(client.ask("attitude?")) == {"pitch": 0, "roll": 0, "yaw": 0}
    assert int(client.ask("tof?")[:-2]) / 10 == 90.0     # djitellopy: cm from "900mm"
    assert client.ask("sn?") == FAST.serial_number
    assert client.ask("speed 50") == "ok" and client.ask("speed?") == "50"


def test_moves_fly_their_distance_and_answer_when_done(make):
    fake, client = make("127.0.0.83", (0.0, 0.0, 0.0), 90.0, params=FAST)   # heading north
    client.enter_sdk()
    assert client.ask("takeoff", timeout_s=2.0) == "ok"
    client.send("forward 50")                         # 0.5 m at 1 m/s
    assert client.reply(0.2) is None                  # not before it is there
    assert client.reply(1.0) == "ok"
    np.testing.assert_allclose(fake.pose()[0], [0.0, 0.5, 0.9], atol=1e-9)
    assert client.ask("go 0 30 -20 50", timeout_s=2.0) == "ok"   # SDK go: x forward, y left, z up
    np.testing.assert_allclose(fake.pose()[0], [-0.3, 0.5, 0.7], atol=1e-9)
    assert client.ask("cw 90", timeout_s=2.0) == "ok"            # 100 deg/s
    assert fake.pose()[1] == pytest.approx(0.0, abs=1e-9)
    assert client.ask("up 20", timeout_s=0.1) is None and client.ask("left 20", timeout_s=0.1) == "error"   # busy
    assert client.reply(1.0) == "ok"
    assert client.ask("land", timeout_s=2.0) == "ok"
    assert client.ask("forward 50") == "error"        # not flying


@pytest.mark.parametrize("text, why", [
    ("rc 1e23 0 0 0", "rc argument 1: '1e23' is not an integer"),
    ("rc 0 0 0 -101", "rc argument 4: -101 is outside -100..100"),
    ("port 99999 11111", "port argument 1: 99999 is outside 1..65535"),
    ("forward 19", "forward argument 1: 19 is outside 20..500"),
    ("go 20 -20 0 10", "go: x, y and z may not all lie within -20..20 cm"),
    ("flip up", "flip argument 1: expected one of l, r, f, b"),
    ("land now", "land takes 0 arguments, got 1"),
    ("sn? 1", "sn? takes no arguments"),
    ("warp 9", "unknown command: warp 9"),
])
def test_sdk_parsing_refuses_what_the_sdk_does_not_allow(text, why):
    from pgflow_cli.tello_sdk import SdkError, parse_command

    with pytest.raises(SdkError) as refused:
        parse_command(text)
    assert str(refused.value) == why


def test_sdk_parsing_reads_the_commands_it_allows():
    from pgflow_cli.tello_sdk import SdkCommand, parse_command

    assert parse_command("RC -100 +5 0 100") == SdkCommand("rc", (-100, 5, 0, 100))
    assert parse_command("go 0 30 -20 50") == SdkCommand("go", (0, 30, -20, 50))
    assert parse_command("flip L") == SdkCommand("flip", ("l",))
    assert parse_command("  tof?  ") == SdkCommand("tof?", ())
