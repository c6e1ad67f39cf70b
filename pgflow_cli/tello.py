"""The link to DJI Tello EDUs over djitellopy: ENU velocity -> body-frame rc, bounded commands.

One process owns every drone.  djitellopy (2.5) keeps process-wide state that
shapes this module:

- the first ``Tello`` object binds one client socket to 0.0.0.0:8889 and a
  state socket to 0.0.0.0:8890 (module global ``client_socket``, flag
  ``threads_initialized``) shared by every ``Tello``; replies are matched to a
  drone by their source IP only, into the module dict ``drones[ip]``;
- its blocking calls wait up to 7 s (20 s for take-off) per try, retry three
  times, and report a timeout as a returned string; ``timeout`` must be an
  ``int`` (its type checker rejects floats);
- ``send_rc_control`` silently drops a call closer than 1 ms to the previous one
  *of the same object*, and its type checker rejects numpy integers;
- ``Tello.__del__`` removes ``drones[ip]``, even when a newer ``Tello`` for the
  same address created that entry.

So this module uses djitellopy for its sockets (fitted to the fleet by
:mod:`pgflow_cli.tello_link`), its reply receiver and its state parser, and does the request/reply exchange itself: each blocking command
is sent with ``send_command_without_return`` and its reply awaited on the
drone's reply queue with our own float timeout and try count, per drone in
parallel threads, so a silent drone costs at most ``tries * timeout`` and is
reported by name (:class:`TelloUnreachable`).  rc packets are formatted here
and sent without a reply, one per drone per call, never dropped.

The rc sticks are computed by :mod:`pgflow_cli.rc`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import numpy as np
from djitellopy import tello as djitello

from pgflow_cli.rc import RC_LIMIT, enu_velocity_to_rc
from pgflow_cli.scenario.models import Drone, Scenario, TelloLink
from pgflow_cli.tello_link import FleetTello, LinkConflict, install_link, is_loopback

log = logging.getLogger(__name__)

TELLO_VIDEO_PORT = 11111       # Tello SDK default video port, restated in the `port` command
CLIMB_CM = 10.0                # state height above which a drone has left the floor
LANDED_CM = 15.0               # state height below which a landing drone is down


# ------------------------------------------------------------------------ errors

class TelloError(RuntimeError):
    """Talking to the Tellos failed (sockets, or a fleet this process cannot drive)."""


class TelloCommandError(TelloError):
    """A command failed for some drones; ``failures`` maps drone name -> what happened."""

    def __init__(self, command: str, failures: dict[str, str]):
        self.command = command
        self.failures = dict(failures)
        detail = "; ".join(f"{name}: {why}" for name, why in self.failures.items())
        super().__init__(f"'{command}' failed for {', '.join(self.failures)}: {detail}")

    @property
    def names(self) -> tuple[str, ...]:
        """Names of the drones that failed, in fleet order."""
        return tuple(self.failures)


class TelloUnreachable(TelloCommandError):
    """At least one drone gave no reply within our bounded tries (others may have refused)."""

    @property
    def unreachable(self) -> tuple[str, ...]:
        return tuple(name for name, why in self.failures.items() if why.startswith(_NO_REPLY))


class TelloRefused(TelloCommandError):
    """Every drone answered, but some answered with an error (their replies are in ``failures``)."""


_NO_REPLY = "no reply"


class _NoReply(Exception):
    pass


class _BadReply(Exception):
    pass


# ------------------------------------------------------------------------ timing

@dataclass(frozen=True)
class FleetTiming:
    """Bounds of the blocking exchanges (per-drone reply timeouts come from ``TelloLink``)."""

    # At 20 % loss each way a try fails 1 - 0.8^2 = 36 % of the time: 3 tries fail 4.7 %, 6 tries 0.2 %.
    tries: int = 6                   # command / read tries per blocking call (each is idempotent)
    takeoff_timeout_s: float = 10.0  # a Tello answers `takeoff` only once it hovers, seconds later
    takeoff_tries: int = 3           # resent only while the state stream shows the drone still on the floor
    takeoff_climb_s: float = 3.0     # no climb this long after `takeoff`: it was lost, send it again
    airborne_cm: float = 40.0        # state height above which a drone is up (a Tello hovers at ~80 cm)
    land_resend_s: float = 0.5       # a landing drone not coming down this long after `land` gets it again
    land_tries: int = 6              # `land` sends at most, per landing
    state_timeout_s: float = 1.0     # wait for the first state packet after `command`
    poll_s: float = 0.002            # how often a waiting thread looks at its reply queue
    join_margin_s: float = 0.5       # extra wait for a worker beyond its own bound
    emergency_repeats: int = 3       # `emergency` is sent this many times (no reply is awaited)


# --------------------------------------------------------------------------- fleet

@dataclass(frozen=True)
class _Member:
    name: str
    link: TelloLink
    tello: FleetTello
    udp: dict            # djitellopy's drones[ip] entry: {'responses': [...], 'state': {...}}


class TelloFleet:
    """All the Tellos of one flight, driven from one process.

    Blocking calls (:meth:`connect`, :meth:`battery`, :meth:`takeoff`) run one
    thread per drone, each bounded by its tries and timeouts, and raise
    :class:`TelloUnreachable` / :class:`TelloRefused` naming the drones that failed.
    :meth:`send_rc`, :meth:`send_velocity`, :meth:`land_all` and :meth:`emergency_all`
    only send UDP datagrams and return at once.
    """

    def __init__(self, drones: Sequence[Drone], timing: FleetTiming = FleetTiming()):
        missing = [d.name for d in drones if d.tello is None]
        if missing:
            raise ValueError(f"drones without a tello: block: {', '.join(missing)}")
        if not drones:
            raise ValueError("a fleet needs at least one drone")
        ips = [d.tello.ip for d in drones]
        duplicated = sorted({ip for ip in ips if ips.count(ip) > 1})
        if duplicated:
            raise ValueError(f"several drones share the Tello address {', '.join(duplicated)}")
        loopback = [is_loopback(ip) for ip in ips]
        if any(loopback) and not all(loopback):
            raise ValueError("Tello addresses mix loopback (127.x) and real addresses: "
                             + ", ".join(f"{d.name}={d.tello.ip}" for d in drones))
        self.timing = timing
        self.loopback = all(loopback)
        # djitellopy logs every rc datagram at INFO through its own stderr handler.
        logging.getLogger("djitellopy").setLevel(logging.WARNING)
        try:
            self._state_port = install_link(self.loopback)
        except LinkConflict as exc:
            raise TelloError(str(exc)) from exc
        taken = [ip for ip in ips if ip in djitello.drones]
        if taken:
            raise ValueError(f"Tello address already linked in this process: {', '.join(taken)}")
        members = []
        try:
            for drone in drones:
                tello = FleetTello(host=drone.tello.ip)
                members.append(_Member(drone.name, drone.tello, tello, djitello.drones[drone.tello.ip]))
        except OSError as exc:
            for m in members:
                djitello.drones.pop(m.link.ip, None)
            raise TelloError(f"cannot open djitellopy's Tello sockets (0.0.0.0:8889/8890): {exc}") from exc
        self._members: tuple[_Member, ...] = tuple(members)
        self._grounded = np.zeros(len(members), dtype=bool)
        # landings sent (not emergencies): when `land` was last sent, how often, from what state height
        self._landing = np.zeros(len(members), dtype=bool)
        self._land_sent_at = np.full(len(members), -math.inf)
        self._land_sends = np.zeros(len(members), dtype=int)
        self._land_height = np.full(len(members), math.inf)
        self._sends = {m.name: {"takeoff": 0, "land": 0} for m in members}    # a lossy link shows as resends
        # rc must never follow a land or emergency sent from another thread (a Ctrl-C handler)
        self._send_lock = threading.Lock()
        self._rc_per_mps = np.array([m.link.rc_per_mps for m in members])
        self._velocity_gain = np.array([m.link.velocity_gain for m in members])

    @classmethod
    def from_scenario(cls, scenario: Scenario, timing: FleetTiming = FleetTiming()) -> "TelloFleet":
        """The fleet of every drone of the scenario (each must have a ``tello:`` block)."""
        return cls(scenario.drones, timing)

    # ------------------------------------------------------------------ properties

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self._members)

    @property
    def rc_per_mps(self) -> np.ndarray:
        """(N,) rc units per m/s, per drone."""
        return self._rc_per_mps.copy()

    @property
    def velocity_gain(self) -> np.ndarray:
        """(N,) P-gain on velocity error, rc per m/s, per drone."""
        return self._velocity_gain.copy()

    @property
    def grounded(self) -> np.ndarray:
        """(N,) bool: the drone was sent land or emergency; rc is no longer sent to it."""
        return self._grounded.copy()

    def sends(self) -> dict[str, dict[str, int]]:
        """How often ``takeoff`` and ``land`` were sent to each drone (more than once: resent on a lossy link)."""
        return {name: dict(counts) for name, counts in self._sends.items()}

    def state(self, name: str) -> dict:
        """Latest state packet of a drone, parsed by djitellopy (empty before the first)."""
        return dict(self._member(name).udp["state"])

    # -------------------------------------------------------------- blocking calls

    def connect(self) -> dict[str, float]:
        """Enter SDK mode on every drone; returns each drone's connect time, s.

        In loopback mode each drone is also told our state port.  A drone whose state does
        not arrive within ``state_timeout_s`` is only logged (control does not need it).
        """
        def one(m: _Member) -> float:
            t0 = time.monotonic()
            self._expect_ok(m, "command", m.link.command_timeout_s, self.timing.tries)
            if self._state_port is not None:
                self._expect_ok(m, f"port {self._state_port} {TELLO_VIDEO_PORT}",
                                m.link.command_timeout_s, self.timing.tries)
            return time.monotonic() - t0

        sends = 2 if self._state_port is not None else 1
        times = self._on_all("command", one, sends * self._command_bound_s())
        self._grounded[:] = False
        deadline = time.monotonic() + self.timing.state_timeout_s
        while time.monotonic() < deadline and not all(m.udp["state"] for m in self._members):
            time.sleep(self.timing.poll_s)
        silent = [m.name for m in self._members if not m.udp["state"]]
        if silent:
            log.warning("no Tello state packets yet from %s", ", ".join(silent))
        return times

    def battery(self) -> dict[str, int]:
        """Battery of every drone by the ``battery?`` query, %."""
        def one(m: _Member) -> int:
            reply = self._exchange(m, "battery?", m.link.command_timeout_s, self.timing.tries)
            try:
                return int(reply)
            except ValueError:
                raise _BadReply(f"replied {reply!r}") from None

        return self._on_all("battery?", one, self._command_bound_s())

    def takeoff(self) -> None:
        """Take off every drone at once; returns when all hover.

        A drone hovers when it replies ``ok`` or when its state stream shows it up and still (the
        ``ok`` may be lost).  ``takeoff`` is sent again only while the state shows the drone on the
        floor ``takeoff_climb_s`` after the last send (the command was lost): a Tello in the air
        answers a second ``takeoff`` with ``error``, which then means "up already".
        """
        timing = self.timing

        def one(m: _Member) -> None:
            for attempt in range(timing.takeoff_tries):
                m.udp["responses"].clear()
                self._send(m, "takeoff")
                self._sends[m.name]["takeoff"] += 1
                sent = time.monotonic()
                while time.monotonic() < sent + timing.takeoff_timeout_s:
                    reply = self._pop_reply(m)
                    height = self._height_cm(m)
                    if reply is not None and (reply.lower() == "ok" or height >= timing.airborne_cm):
                        return
                    if reply is not None:
                        raise _BadReply(f"replied {reply!r}")
                    if self._hovering(m):
                        return
                    if time.monotonic() - sent > timing.takeoff_climb_s and not height >= CLIMB_CM:
                        log.info("%s (%s): still on the floor %.1f s after takeoff (try %d of %d)",
                                 m.name, m.link.ip, timing.takeoff_climb_s, attempt + 1, timing.takeoff_tries)
                        break
                    time.sleep(timing.poll_s)
                else:
                    break         # climbing but never settled or answered: a second takeoff would not help
            raise _NoReply(f"{_NO_REPLY} from {m.link.ip}: not up after {timing.takeoff_tries} takeoff sends")

        self._grounded[:] = False
        self._landing[:] = False
        self._on_all("takeoff", one, timing.takeoff_timeout_s * timing.takeoff_tries)

    # ---------------------------------------------------------- non-blocking calls

    def send_rc(self, rc: np.ndarray) -> np.ndarray:
        """Send one ``rc a b c d`` per drone that is not grounded; returns what was sent.

        rc : (N, 4), rounded to integers and clamped to -100..100 here.  Returns (N, 4) int64, zeros for
        grounded drones (nothing is sent to them).
        """
        rc = np.asarray(rc, dtype=float).reshape(len(self._members), 4)
        rc = np.clip(np.rint(rc), -RC_LIMIT, RC_LIMIT).astype(np.int64)
        with self._send_lock:
            rc[self._grounded] = 0
            for i in np.flatnonzero(~self._grounded):
                a, b, c, d = rc[i].tolist()
                self._send(self._members[i], f"rc {a} {b} {c} {d}")
        return rc

    def send_velocity(self, v_enu: np.ndarray, yaw_rad: np.ndarray,
                      v_measured: np.ndarray | None = None) -> np.ndarray:
        """ENU velocity commands (N, 3) m/s with mocap yaw (N,) rad -> rc sent (N, 4).

        Uses each drone's ``rc_per_mps`` and ``velocity_gain``; ``v_measured`` (N, 3) m/s (the
        mocap velocity) is required when any gain is non-zero (ValueError otherwise).
        """
        rc = enu_velocity_to_rc(v_enu, yaw_rad, self._rc_per_mps, velocity_gain=self._velocity_gain,
                                v_measured=v_measured)
        return self.send_rc(rc)

    def land_all(self, names: Iterable[str] | None = None, wait_s: float = 0.0) -> tuple[str, ...]:
        """Send ``land`` to the named drones (default: all) and stop their rc; never hangs.

        Waits at most ``wait_s`` for their replies (a Tello answers ``land`` on touchdown) and
        returns the names that did not answer in that time (all of them when ``wait_s`` is 0).
        """
        chosen = self._select(names)
        now = time.monotonic()
        with self._send_lock:
            for i in chosen:
                self._members[i].udp["responses"].clear()
                self._grounded[i] = True
                if not self._landing[i]:
                    self._landing[i], self._land_sends[i] = True, 0
                self._send_land(i, now)
        pending = set(chosen)
        deadline = time.monotonic() + wait_s
        while pending and time.monotonic() < deadline:
            pending -= {i for i in pending if self._pop_reply(self._members[i]) is not None}
            time.sleep(self.timing.poll_s)
        return tuple(self._members[i].name for i in sorted(pending))

    def confirm_landings(self) -> tuple[str, ...]:
        """Send ``land`` again to each landing drone whose state shows it not coming down (a lost ``land``).

        Called every tick; a drone is sent ``land`` again ``land_resend_s`` after the last send if its
        state height has not dropped 5 cm since then, at most ``land_tries`` sends in all (a Tello
        already landing answers ``error`` and lands on).  Returns the names sent ``land`` now.
        """
        now = time.monotonic()
        again = []
        with self._send_lock:
            for i in np.flatnonzero(self._landing & (self._land_sends < self.timing.land_tries)):
                if now - self._land_sent_at[i] < self.timing.land_resend_s:
                    continue
                height = self._height_cm(self._members[i])
                if height < LANDED_CM or height < self._land_height[i] - 5.0:     # False for NaN
                    self._land_height[i] = height                       # coming down: compare with here next
                    self._land_sent_at[i] = now
                    continue
                self._send_land(i, now)
                again.append(self._members[i].name)
        if again:
            log.info("land sent again to %s: not coming down", ", ".join(again))
        return tuple(again)

    def emergency_all(self) -> None:
        """Stop every motor now (``emergency``, sent ``emergency_repeats`` times, no reply awaited)."""
        with self._send_lock:
            self._landing[:] = False
            self._grounded[:] = True
            for _ in range(self.timing.emergency_repeats):
                for m in self._members:
                    self._send(m, "emergency")

    # ---------------------------------------------------------------- life cycle

    def close(self) -> None:
        """Forget the drones (djitellopy's per-address entries); does not land them."""
        for m in self._members:
            if djitello.drones.get(m.link.ip) is m.udp:
                del djitello.drones[m.link.ip]

    def __enter__(self) -> "TelloFleet":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _member(self, name: str) -> _Member:
        for m in self._members:
            if m.name == name:
                return m
        raise KeyError(f"no drone named {name!r} in the fleet")

    def _select(self, names: Iterable[str] | None) -> list[int]:
        if names is None:
            return list(range(len(self._members)))
        wanted = set(names)
        unknown = wanted - set(self.names)
        if unknown:
            raise KeyError(f"no drone named {', '.join(sorted(unknown))} in the fleet")
        return [i for i, m in enumerate(self._members) if m.name in wanted]

    def _send_land(self, i: int, now: float) -> None:
        """``land`` to member ``i`` (send lock held), noting when and from what height."""
        height = self._height_cm(self._members[i])
        self._land_sent_at[i], self._land_sends[i] = now, self._land_sends[i] + 1
        self._land_height[i] = math.inf if math.isnan(height) else height
        self._sends[self._members[i].name]["land"] += 1
        self._send(self._members[i], "land")

    @staticmethod
    def _height_cm(m: _Member) -> float:
        """The drone's height above its take-off point by its latest state packet, cm (NaN before any, or not finite)."""
        value = m.udp["state"].get("h")
        return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else math.nan

    def _hovering(self, m: _Member) -> bool:
        """By the state stream: up (``airborne_cm`` or higher) and still (no vertical speed)."""
        speed = m.udp["state"].get("vgz")
        return self._height_cm(m) >= self.timing.airborne_cm and isinstance(speed, (int, float)) and abs(speed) <= 1

    def _send(self, m: _Member, command: str) -> None:
        try:
            m.tello.send_command_without_return(command)
        except OSError as exc:
            log.error("sending %r to %s (%s) failed: %s", command, m.name, m.link.ip, exc)

    def _command_bound_s(self) -> float:
        """Longest a blocking command can take on the slowest-configured drone, s."""
        return self.timing.tries * max(m.link.command_timeout_s for m in self._members)

    @staticmethod
    def _pop_reply(m: _Member) -> str | None:
        responses = m.udp["responses"]
        if not responses:
            return None
        return responses.pop(0).decode("utf-8", errors="replace").strip()

    def _exchange(self, m: _Member, command: str, timeout_s: float, tries: int) -> str:
        """Send ``command`` and return the first reply; up to ``tries`` sends of ``timeout_s`` each."""
        for attempt in range(tries):
            # a late reply to an earlier command must not be taken for this one
            m.udp["responses"].clear()
            self._send(m, command)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                reply = self._pop_reply(m)
                if reply is not None:
                    log.debug("%s %r -> %r (try %d)", m.name, command, reply, attempt + 1)
                    return reply
                time.sleep(self.timing.poll_s)
            log.info("%s (%s): no reply to %r within %.2f s (try %d of %d)",
                     m.name, m.link.ip, command, timeout_s, attempt + 1, tries)
        raise _NoReply(f"{_NO_REPLY} from {m.link.ip} after {tries} x {timeout_s:g} s")

    def _expect_ok(self, m: _Member, command: str, timeout_s: float, tries: int) -> None:
        reply = self._exchange(m, command, timeout_s, tries)
        if reply.lower() != "ok":
            raise _BadReply(f"replied {reply!r}")

    def _on_all(self, command: str, one: Callable[[_Member], object], bound_s: float) -> dict:
        """Run ``one(member)`` for every drone in parallel threads; raise naming the failures."""
        results: dict[str, object] = {}
        failures: dict[str, str] = {}

        def worker(m: _Member) -> None:
            try:
                results[m.name] = one(m)
            except _NoReply as exc:
                failures[m.name] = str(exc)
            except _BadReply as exc:
                failures[m.name] = str(exc)

        threads = [threading.Thread(target=worker, args=(m,), name=f"tello-{m.name}", daemon=True)
                   for m in self._members]
        for t in threads:
            t.start()
        deadline = time.monotonic() + bound_s + self.timing.join_margin_s
        for t, m in zip(threads, self._members):
            t.join(max(0.0, deadline - time.monotonic()))
            if t.is_alive() and m.name not in failures:
                failures[m.name] = f"{_NO_REPLY} within {bound_s:g} s"
        if failures:
            ordered = {m.name: failures[m.name] for m in self._members if m.name in failures}
            unreachable = any(why.startswith(_NO_REPLY) for why in ordered.values())
            raise (TelloUnreachable if unreachable else TelloRefused)(command, ordered)
        return {m.name: results[m.name] for m in self._members}
