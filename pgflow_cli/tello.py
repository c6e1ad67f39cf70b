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

So this module uses djitellopy for its sockets, its reply receiver and its
state parser, and does the request/reply exchange itself: each blocking command
is sent with ``send_command_without_return`` and its reply awaited on the
drone's reply queue with our own float timeout and try count, per drone in
parallel threads, so a silent drone costs at most ``tries * timeout`` and is
reported by name (:class:`TelloUnreachable`).  rc packets are formatted here
and sent without a reply, one per drone per call, never dropped.

The rc sticks are computed by :mod:`pgflow_cli.rc`.
"""

from __future__ import annotations

import ipaddress
import logging
import socket
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import numpy as np
from djitellopy import tello as djitello

from pgflow_cli.rc import RC_LIMIT, enu_velocity_to_rc
from pgflow_cli.scenario.models import Drone, Scenario, TelloLink

log = logging.getLogger(__name__)

TELLO_VIDEO_PORT = 11111       # Tello SDK default video port, restated in the `port` command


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

    tries: int = 3                   # command / read tries per blocking call
    takeoff_timeout_s: float = 10.0  # a Tello answers `takeoff` only once it hovers, seconds later
    takeoff_tries: int = 1           # a flying Tello answers a repeated takeoff with an error
    state_timeout_s: float = 1.0     # wait for the first state packet after `command`
    poll_s: float = 0.002            # how often a waiting thread looks at its reply queue
    join_margin_s: float = 0.5       # extra wait for a worker beyond its own bound
    emergency_repeats: int = 3       # `emergency` is sent this many times (no reply is awaited)


# ------------------------------------------------------------- process-wide sockets

@dataclass(frozen=True)
class _LoopbackSockets:
    client: socket.socket
    state: socket.socket


# djitellopy's sockets are process-wide, so which ones we installed is too.
_install_lock = threading.Lock()
_loopback: list[_LoopbackSockets] = []


def _is_loopback(ip: str) -> bool:
    return ipaddress.IPv4Address(ip).is_loopback


def _state_receiver(sock: socket.socket) -> None:
    """Parse Tello state packets into djitellopy's per-drone dict (our loopback state socket)."""
    while True:
        try:
            data, (ip, _port) = sock.recvfrom(2048)
        except OSError:
            return
        entry = djitello.drones.get(ip)
        if entry is not None:
            entry["state"] = djitello.Tello.parse_state(data.decode("ascii", errors="replace"))


def _install_link(loopback: bool) -> int | None:
    """Make djitellopy's process-wide sockets fit this fleet; returns the loopback state port.

    Loopback trick (tests and `pgflow arena`): fake Tellos listen on 127.0.0.x:8889, so
    djitellopy's bind to 0.0.0.0:8889 would clash with them.  Before the first ``Tello``
    exists we set djitellopy's module globals ourselves: ``client_socket`` = a socket bound
    to 127.0.0.1:<ephemeral> and ``threads_initialized`` = True, then start djitellopy's own
    reply receiver on it and our state receiver on a second 127.0.0.1:<ephemeral> socket,
    whose port each drone is told with the SDK's ``port <state> <video>`` command.  No
    fixed port, no root.  Real (non-loopback) fleets keep djitellopy's stock sockets.
    """
    with _install_lock:
        if _loopback:
            if not loopback:
                raise TelloError("this process already drives loopback (fake) Tellos; "
                                 "real Tellos need a fresh process")
            return _loopback[0].state.getsockname()[1]
        if djitello.threads_initialized:
            if loopback:
                raise TelloError("djitellopy already bound its stock sockets in this process; "
                                 "loopback Tellos need a fresh process")
            return None
        if not loopback:
            return None
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.bind(("127.0.0.1", 0))
        state = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        state.bind(("127.0.0.1", 0))
        djitello.client_socket = client
        djitello.threads_initialized = True
        threading.Thread(target=djitello.Tello.udp_response_receiver, name="tello-replies", daemon=True).start()
        threading.Thread(target=_state_receiver, args=(state,), name="tello-state", daemon=True).start()
        _loopback.append(_LoopbackSockets(client, state))
        log.info("loopback Tello link: replies on %s, state on %s", client.getsockname(), state.getsockname())
        return state.getsockname()[1]


class _FleetTello(djitello.Tello):
    """A djitellopy ``Tello`` whose lifetime the fleet manages.

    djitellopy's finaliser would land a drone it thinks is flying with blocking retries and
    delete ``drones[ip]`` even if a newer object owns it; the fleet removes its own entry.
    """

    def __del__(self) -> None:
        pass


# --------------------------------------------------------------------------- fleet

@dataclass(frozen=True)
class _Member:
    name: str
    link: TelloLink
    tello: _FleetTello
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
        loopback = [_is_loopback(ip) for ip in ips]
        if any(loopback) and not all(loopback):
            raise ValueError("Tello addresses mix loopback (127.x) and real addresses: "
                             + ", ".join(f"{d.name}={d.tello.ip}" for d in drones))
        self.timing = timing
        self.loopback = all(loopback)
        # djitellopy logs every rc datagram at INFO through its own stderr handler.
        logging.getLogger("djitellopy").setLevel(logging.WARNING)
        self._state_port = _install_link(self.loopback)
        taken = [ip for ip in ips if ip in djitello.drones]
        if taken:
            raise ValueError(f"Tello address already linked in this process: {', '.join(taken)}")
        members = []
        try:
            for drone in drones:
                tello = _FleetTello(host=drone.tello.ip)
                members.append(_Member(drone.name, drone.tello, tello, djitello.drones[drone.tello.ip]))
        except OSError as exc:
            for m in members:
                djitello.drones.pop(m.link.ip, None)
            raise TelloError(f"cannot open djitellopy's Tello sockets (0.0.0.0:8889/8890): {exc}") from exc
        self._members: tuple[_Member, ...] = tuple(members)
        self._grounded = np.zeros(len(members), dtype=bool)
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
        """Take off every drone at once; returns when all hover (each replied ``ok``)."""
        def one(m: _Member) -> None:
            self._expect_ok(m, "takeoff", self.timing.takeoff_timeout_s, self.timing.takeoff_tries)

        self._grounded[:] = False
        self._on_all("takeoff", one, self.timing.takeoff_timeout_s * self.timing.takeoff_tries)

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
        with self._send_lock:
            for i in chosen:
                self._members[i].udp["responses"].clear()
                self._grounded[i] = True
                self._send(self._members[i], "land")
        pending = set(chosen)
        deadline = time.monotonic() + wait_s
        while pending and time.monotonic() < deadline:
            pending -= {i for i in pending if self._pop_reply(self._members[i]) is not None}
            time.sleep(self.timing.poll_s)
        return tuple(self._members[i].name for i in sorted(pending))

    def emergency_all(self) -> None:
        """Stop every motor now (``emergency``, sent ``emergency_repeats`` times, no reply awaited)."""
        with self._send_lock:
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
