"""A simulated Tello EDU that speaks the Tello SDK over real UDP, for tests and the virtual arena.

:class:`FakeTello` listens on ``<ip>:8889`` (a 127.0.0.x address), answers the SDK
text protocol like a Tello EDU, integrates rc sticks into a simulated drone and
streams its state string to the client at ~10 Hz.  Its pose (ENU position, yaw)
is readable from any thread, so the arena can publish it as mocap.

Flying, it moves by the simulator's model (``TelloDynamics``: first-order
velocity lag, speed and acceleration limits, ``SimConfig`` defaults) or any other
:class:`VelocityModel`; take-off, landing and an emergency fall are scripted here.
Its rc sticks and state velocities turn by the link's own rotation
(:func:`pgflow_cli.rc.body_velocity` and its inverse), so the two cannot disagree on the axes.
"""

from __future__ import annotations

import heapq
import logging
import math
import select
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from pgflow_cli.dynamics import TelloDynamics
from pgflow_cli.rc import RC_LIMIT, body_velocity, enu_velocity, wrap_angle
from pgflow_cli.scenario.models import SimConfig
from pgflow_cli.tello_sdk import (MOVES, READS, TELLO_COMMAND_PORT, TELLO_STATE_PORT, SdkCommand, SdkError,
                                  parse_command)

log = logging.getLogger(__name__)

GRAVITY_MPS2 = 9.81
TOF_MIN_CM = 10             # a Tello's time-of-flight sensor reads 10 cm on the ground
_RECV_BYTES = 2048


# ------------------------------------------------------------------------ dynamics

class VelocityModel(Protocol):
    """A drone following velocity commands: one fixed step of its dynamics."""

    def step(self, position: np.ndarray, velocity: np.ndarray, command: np.ndarray,
             dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """position, velocity, command : (..., 3) ENU m, m/s; returns the new (position, velocity)."""
        ...


# ------------------------------------------------------------------ configuration

@dataclass(frozen=True)
class FakeTelloParams:
    """How the simulated Tello behaves (real-Tello-like defaults)."""

    takeoff_height_m: float = 0.9          # a Tello climbs to ~0.8-1 m on takeoff
    takeoff_s: float = 2.0                 # ... in about 2 s, then answers ok
    land_speed_mps: float = SimConfig.model_fields["land_speed_mps"].default
    idle_land_s: float = 15.0              # Tello SDK: lands after 15 s without a command
    move_speed_cms: int = 100              # speed of move commands until `speed x` sets it (cm/s)
    serial_number: str = "0TQZFAKE000001"
    rc_per_mps: float = 100.0              # the fake's own rc -> m/s (the real mapping is undocumented)
    yaw_rate_dps: float = 100.0            # yaw rate at rc d = 100 (a guess; SDK undocumented)
    battery_pct: float = 87.0
    battery_drain_pct_per_s: float = 0.13  # ~13 min of flight on a full Tello battery
    state_rate_hz: float = 10.0            # a Tello streams state at ~10 Hz
    physics_rate_hz: float = 100.0         # integration steps of the simulated drone per second
    temperature_c: tuple[int, int] = (60, 62)   # templ, temph in the state string


@dataclass(frozen=True)
class FakeTelloFaults:
    """Failure injection.

    silent: never answers and never streams state (a drone that is off);
    error_on: command words (``"takeoff"``, ``"battery?"``, ...) answered ``error``;
    loss: fraction of datagrams lost, independently for commands in, replies out and
    state out (three generators seeded from ``seed``); reply_delay_s: replies are late.
    """

    silent: bool = False
    error_on: frozenset[str] = field(default_factory=frozenset)
    loss: float = 0.0
    reply_delay_s: float = 0.0
    seed: int = 0


# ---------------------------------------------------------------- state string

def tello_state_string(*, yaw_deg: float, velocity_frd_mps: np.ndarray, height_cm: float,
                       tof_cm: float, battery_pct: float, baro_m: float, motor_time_s: float,
                       temperature_c: tuple[int, int], accel_frd_mg: np.ndarray) -> str:
    """A Tello state line (SDK format, no mission-pad fields), ending in ``\\r\\n``.

    yaw_deg: clockwise from the start heading; velocity_frd_mps: (3,) forward, right,
    down, m/s (sent as dm/s); accel_frd_mg: (3,) in thousandths of g.
    """
    vgx, vgy, vgz = (int(round(v * 10)) for v in velocity_frd_mps)
    agx, agy, agz = (float(a) for a in accel_frd_mg)
    return (f"pitch:0;roll:0;yaw:{int(round(yaw_deg))};vgx:{vgx};vgy:{vgy};vgz:{vgz};"
            f"templ:{temperature_c[0]};temph:{temperature_c[1]};tof:{int(round(tof_cm))};"
            f"h:{int(round(height_cm))};bat:{int(round(battery_pct))};baro:{baro_m:.2f};"
            f"time:{int(motor_time_s)};agx:{agx:.2f};agy:{agy:.2f};agz:{agz:.2f};\r\n")


# ---------------------------------------------------------------------- the fake

LANDED, TAKING_OFF, FLYING, LANDING, FALLING = "landed", "taking_off", "flying", "landing", "falling"


class FakeTello:
    """A simulated Tello EDU on ``ip:port`` (UDP), started on construction.

    It starts landed at ``position`` (ENU m; its z is the floor) heading ``yaw_deg``
    (CCW from east).  Protocol (:mod:`pgflow_cli.tello_sdk` parses and range-checks every
    datagram; a refused one is answered ``error``, a bad ``rc`` is dropped): ``command`` ->
    ok (SDK mode; before it nothing else is answered), ``port <state> <video>`` -> ok,
    ``takeoff`` -> ok once it hovers at ``takeoff_height_m``, ``land`` -> ok on touchdown,
    the moves (``up``/``down``/``left``/``right``/``forward``/``back`` x, ``cw``/``ccw`` x,
    ``go`` x y z speed, ``flip`` d) -> ok once done (flown at ``speed`` cm/s, a flip
    ends where it began), ``emergency`` -> ok, motors off (it falls), ``stop`` /
    ``keepalive`` -> ok, ``speed x``, ``streamon``/``streamoff``/``mon``/``moff``/
    ``mdirection x`` -> ok, the reads djitellopy asks (``battery?``, ``speed?``,
    ``time?``, ``height?``, ``temp?``, ``attitude?``, ``baro?``, ``tof?``, ``wifi?``,
    ``sdk?``, ``sn?``) -> their value, ``rc a b c d`` -> no reply, flown until the next
    rc.  The SDK's idle timer: airborne with no command (any accepted one, reads
    included) for ``idle_land_s`` it lands by itself, counted from the end of the
    latest take-off, landing or move, never during one.  State goes to the client's IP
    on the state port at ``state_rate_hz`` after ``command``.
    """

    def __init__(self, ip: str, position: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 yaw_deg: float = 0.0, *, port: int = TELLO_COMMAND_PORT,
                 params: FakeTelloParams = FakeTelloParams(),
                 faults: FakeTelloFaults = FakeTelloFaults(),
                 dynamics: VelocityModel | None = None):
        """``dynamics`` defaults to the simulated Tello model with ``SimConfig`` defaults."""
        self.ip, self.port = ip, port
        self.params, self.faults = params, faults
        self.dynamics: VelocityModel = (dynamics if dynamics is not None
                                        else TelloDynamics.from_sim_config(SimConfig()))
        self.ground_z = float(position[2])
        self._lock = threading.Lock()
        self._position = np.array(position, dtype=float)
        self._velocity = np.zeros(3)
        self._yaw = math.radians(yaw_deg)
        self._yaw0 = self._yaw
        self._mode = LANDED
        self._rc = np.zeros(4, dtype=np.int64)
        self._battery = float(params.battery_pct)
        self._motor_time_s = 0.0
        self._sdk = False
        self._client: tuple[str, int] | None = None
        self._state_port = TELLO_STATE_PORT
        self._last_command_t = time.monotonic()
        self._maneuver_reply: tuple[str, int] | None = None   # where to send ok when takeoff/land/a move ends
        self._goto: tuple[np.ndarray, float] | None = None    # a move's target ENU position m, turn left rad
        self._speed_cms = int(params.move_speed_cms)
        self._counts: dict[str, int] = {}
        self._replies: list[tuple[float, int, bytes, tuple[str, int]]] = []
        self._reply_seq = 0
        rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(faults.seed).spawn(3)]
        self._rng_in, self._rng_out, self._rng_state = rngs
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((ip, port))
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"fake-tello-{ip}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ what tests read

    def pose(self) -> tuple[np.ndarray, float]:
        """(position (3,) ENU m, yaw rad CCW from east), consistent with each other."""
        with self._lock:
            return self._position.copy(), self._yaw

    def velocity(self) -> np.ndarray:
        """(3,) ENU velocity, m/s."""
        with self._lock:
            return self._velocity.copy()

    @property
    def mode(self) -> str:
        """One of landed, taking_off, flying, landing, falling."""
        with self._lock:
            return self._mode

    @property
    def battery_pct(self) -> float:
        with self._lock:
            return self._battery

    @property
    def rc(self) -> np.ndarray:
        """(4,) the rc sticks being flown (right, forward, up, yaw clockwise)."""
        with self._lock:
            return self._rc.copy()

    def received(self) -> dict[str, int]:
        """How many datagrams of each command word arrived (after injected loss)."""
        with self._lock:
            return dict(self._counts)

    def displace(self, offset_m: tuple[float, float, float]) -> None:
        """Push the drone by ``offset_m`` (ENU m): a gust, or a hand, for geofence tests."""
        with self._lock:
            self._position = self._position + np.asarray(offset_m, dtype=float)

    # --------------------------------------------------------------- life cycle

    def close(self) -> None:
        """Stop the thread and release the socket (idempotent)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join()
        self._sock.close()

    def __enter__(self) -> "FakeTello":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the loop

    def _run(self) -> None:
        dt = 1.0 / self.params.physics_rate_hz
        state_dt = 1.0 / self.params.state_rate_hz
        next_step = next_state = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            wake = min(next_step, next_state, self._replies[0][0] if self._replies else math.inf)
            readable, _, _ = select.select([self._sock], [], [], max(0.0, min(wake - now, dt)))
            if readable:
                self._drain()
            now = time.monotonic()
            if now - next_step > 1.0:
                next_step = now           # the process stalled: do not replay the gap step by step
            while next_step <= now:
                self._advance(dt, next_step)
                next_step += dt
            self._send_due_replies(now)
            if now >= next_state:
                self._send_state()
                next_state = max(next_state + state_dt, now)

    def _drain(self) -> None:
        while True:
            try:
                data, addr = self._sock.recvfrom(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if self.faults.silent or self._rng_in.random() < self.faults.loss:
                continue
            try:
                self._handle(data.decode("utf-8", errors="replace").strip(), addr)
            except Exception:   # whatever arrives, the drone flies on
                log.exception("fake Tello %s: failed to handle %r", self.ip, data[:64])
                self._reply("error", addr)

    def _reply(self, text: str, addr: tuple[str, int]) -> None:
        due = time.monotonic() + self.faults.reply_delay_s
        self._reply_seq += 1
        heapq.heappush(self._replies, (due, self._reply_seq, text.encode(), addr))

    def _send_due_replies(self, now: float) -> None:
        while self._replies and self._replies[0][0] <= now:
            _, _, data, addr = heapq.heappop(self._replies)
            if self._rng_out.random() < self.faults.loss:
                continue
            self._sendto(data, addr)

    def _sendto(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            self._sock.sendto(data, addr)
        except OSError as exc:
            log.debug("fake Tello %s: send to %s failed: %s", self.ip, addr, exc)

    def _handle(self, text: str, addr: tuple[str, int]) -> None:
        if not text:
            return
        try:
            command = parse_command(text)
        except SdkError as exc:   # a real Tello names an unknown word and says error to bad arguments
            command, refused = None, "error" if exc.word else str(exc)
            word = exc.word or "<unknown>"     # counted by known words only: junk cannot grow the table
        else:
            word = command.word
        with self._lock:
            self._counts[word] = self._counts.get(word, 0) + 1
            if word != "command" and not self._sdk:
                return
            if command is None:
                log.debug("fake Tello %s: refused %r", self.ip, text[:64])
                if word != "rc":   # rc is never answered, not even a bad one
                    self._reply(refused, addr)
                return
            self._last_command_t = time.monotonic()
            if word == "rc":
                if self._goto is None:
                    self._rc = np.array(command.args, dtype=np.int64)
                return
            if word in self.faults.error_on:
                self._reply("error", addr)
                return
            reply = self._execute(command, addr)
        if reply is not None:
            self._reply(reply, addr)

    def _execute(self, command: SdkCommand, addr: tuple[str, int]) -> str | None:
        """Run one SDK command (lock held); returns the immediate reply, None if deferred."""
        word, args = command.word, command.args
        airborne = self._mode in (TAKING_OFF, FLYING)
        if word in READS:
            return self._read(word)
        if word == "command":
            self._sdk, self._client, self._state_port = True, addr, TELLO_STATE_PORT
            return "ok"
        if word == "port":
            self._state_port = args[0]
            return "ok"
        if word == "speed":
            self._speed_cms = args[0]
            return "ok"
        if word in ("keepalive", "stop"):
            self._rc[:] = 0
            if word == "stop" and self._goto is not None:
                self._goto, self._maneuver_reply = None, None
            return "ok"
        if word == "takeoff":
            if self._mode != LANDED:
                return "error"
            self._mode, self._maneuver_reply, self._rc[:] = TAKING_OFF, addr, 0
            return None
        if word == "land":
            if not airborne:
                return "error"
            self._mode, self._maneuver_reply, self._goto = LANDING, addr, None
            return None
        if word == "emergency":
            if self._mode != LANDED:
                self._mode = FALLING
            self._maneuver_reply, self._goto = None, None
            return "ok"
        if word in MOVES:
            if self._mode != FLYING or self._goto is not None:
                return "error"
            self._goto, self._maneuver_reply, self._rc[:] = self._move_target(word, args), addr, 0
            return None
        return "ok"   # streamon, streamoff, mon, moff, mdirection: nothing to simulate

    def _move_target(self, word: str, args: tuple) -> tuple[np.ndarray, float]:
        """Where a move ends (lock held): ENU position m and the turn (rad, CCW) to fly; ``go`` sets its speed."""
        yaw = self._yaw
        if word in ("cw", "ccw"):
            return self._position.copy(), math.radians(args[0]) * (-1 if word == "cw" else 1)
        if word == "flip":
            return self._position.copy(), 0.0
        right, forward, up = {"up": (0, 0, 1), "down": (0, 0, -1), "left": (-1, 0, 0), "right": (1, 0, 0),
                              "forward": (0, 1, 0), "back": (0, -1, 0)}.get(word, (0, 0, 0))
        if word == "go":   # SDK: x forward, y left, z up
            forward, right, up = args[0], -args[1], args[2]
            self._speed_cms = args[3]
        else:
            right, forward, up = right * args[0], forward * args[0], up * args[0]
        step = enu_velocity(np.array([right, forward, up], dtype=float) / 100.0, yaw)[0]
        return self._position + step, 0.0

    def _read(self, word: str) -> str:
        """The answer to a read command (lock held), as djitellopy parses it."""
        height_cm = 100.0 * (self._position[2] - self.ground_z)
        if word == "attitude?":
            yaw_cw_deg = -math.degrees(wrap_angle(self._yaw - self._yaw0))
            return f"pitch:0;roll:0;yaw:{int(round(yaw_cw_deg))};"
        if word == "tof?":
            return f"{int(round(10 * max(TOF_MIN_CM, height_cm)))}mm"
        return str({"battery?": int(round(self._battery)), "speed?": self._speed_cms,
                    "time?": int(self._motor_time_s), "height?": int(round(height_cm)),
                    "temp?": self.params.temperature_c[1], "baro?": int(round(self._position[2])),
                    "wifi?": 90, "sdk?": 20, "sn?": self.params.serial_number}[word])

    # ----------------------------------------------------------------- physics

    def _advance(self, dt: float, now: float) -> None:
        p = self.params
        finished: tuple[str, int] | None = None
        with self._lock:
            if self._mode == FLYING and self._goto is None and now - self._last_command_t > p.idle_land_s:
                log.info("fake Tello %s: no command for %.1f s, landing", self.ip, p.idle_land_s)
                self._mode, self._maneuver_reply = LANDING, None
            if self._mode == LANDED:
                self._velocity[:] = 0.0
                return
            self._motor_time_s += dt
            self._battery = max(0.0, self._battery - p.battery_drain_pct_per_s * dt)
            top = self.ground_z + p.takeoff_height_m
            if self._mode == TAKING_OFF:
                climb = p.takeoff_height_m / p.takeoff_s
                self._velocity[:] = (0.0, 0.0, climb)
                self._position[2] = min(top, self._position[2] + climb * dt)
                if self._position[2] >= top:
                    self._mode, self._velocity[:], self._last_command_t = FLYING, 0.0, now
                    finished, self._maneuver_reply = self._maneuver_reply, None
            elif self._mode == LANDING:
                self._velocity[:] = (0.0, 0.0, -p.land_speed_mps)
                self._position[2] = max(self.ground_z, self._position[2] - p.land_speed_mps * dt)
                if self._position[2] <= self.ground_z:
                    self._mode, self._velocity[:], self._rc[:] = LANDED, 0.0, 0
                    finished, self._maneuver_reply = self._maneuver_reply, None
            elif self._mode == FALLING:
                self._velocity[:2] = 0.0
                self._velocity[2] -= GRAVITY_MPS2 * dt
                self._position[2] += self._velocity[2] * dt
                if self._position[2] <= self.ground_z:
                    self._position[2], self._mode, self._velocity[:], self._rc[:] = self.ground_z, LANDED, 0.0, 0
            elif self._goto is not None:
                if self._step_move(dt):
                    self._goto, self._last_command_t = None, now
                    finished, self._maneuver_reply = self._maneuver_reply, None
            else:
                self._fly(dt)
        if finished is not None:
            self._reply("ok", finished)

    def _step_move(self, dt: float) -> bool:
        """One step of a move toward its target at the set speed and yaw rate (lock held); True on arrival."""
        target, turn = self._goto
        gap = target - self._position
        distance, reach = float(np.linalg.norm(gap)), self._speed_cms / 100.0 * dt
        self._velocity = gap / distance * self._speed_cms / 100.0 if distance > reach else np.zeros(3)
        self._position = target.copy() if distance <= reach else self._position + gap / distance * reach
        step = math.copysign(min(abs(turn), math.radians(self.params.yaw_rate_dps) * dt), turn)
        self._yaw = float(wrap_angle(self._yaw + step))
        self._goto = (target, turn - step)
        return distance <= reach and turn == step

    def _fly(self, dt: float) -> None:
        """Integrate the rc sticks (lock held)."""
        p = self.params
        command = enu_velocity(self._rc[:3] / p.rc_per_mps, self._yaw)[0]
        self._position, self._velocity = self.dynamics.step(self._position, self._velocity, command, dt)
        if self._position[2] < self.ground_z:
            self._position[2] = self.ground_z
            self._velocity[2] = max(0.0, self._velocity[2])
        self._yaw = float(wrap_angle(self._yaw - math.radians(p.yaw_rate_dps) * self._rc[3] / RC_LIMIT * dt))

    def _send_state(self) -> None:
        with self._lock:
            if not self._sdk or self._client is None or self.faults.silent:
                return
            right, forward, up = body_velocity(self._velocity, self._yaw)[0]
            frd = np.array([forward, right, -up])
            height_cm = 100.0 * (self._position[2] - self.ground_z)
            yaw_cw_deg = -math.degrees(wrap_angle(self._yaw - self._yaw0))
            text = tello_state_string(
                yaw_deg=yaw_cw_deg, velocity_frd_mps=frd, height_cm=height_cm,
                tof_cm=max(TOF_MIN_CM, height_cm), battery_pct=self._battery,
                baro_m=self._position[2], motor_time_s=self._motor_time_s,
                temperature_c=self.params.temperature_c,
                accel_frd_mg=np.array([0.0, 0.0, -1000.0]))
            dest = (self._client[0], self._state_port)
        if self._rng_state.random() >= self.faults.loss:
            self._sendto(text.encode("ascii"), dest)
