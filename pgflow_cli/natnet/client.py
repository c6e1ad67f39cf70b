"""A threaded NatNet client keeping the latest ENU pose of every rigid body."""

from __future__ import annotations

import collections
import logging
import math
import selectors
import socket
import sys
import threading
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Collection, Sequence

import numpy as np

from .decode import decode_frame_of_data, decode_header, decode_model_definitions, decode_server_info
from .encode import encode_connect, encode_request, encoder_version
from .frames import check_up_axis, motive_to_enu, yaw_from_quaternion
from .jumps import JumpFilter, Verdict
from .messages import (DEFAULT_COMMAND_PORT, DEFAULT_DATA_PORT, DEFAULT_MULTICAST_GROUP, FrameOfData, MessageId,
                       ModelDefinitions, NatNetDecodeError, NatNetVersion, ServerInfo, checked_version)
from .udp import (DECODE_ERROR_LOG_EVERY, JOIN_TIMEOUT_S, MAX_DATAGRAM, POLL_S, describe_stream, route_local,
                  send_datagram, stream_mismatch, udp_socket)

if TYPE_CHECKING:
    from pgflow_cli.scenario.models import Mocap

log = logging.getLogger(__name__)

#: Packets handled per socket before the loop looks at its clock again.
_MAX_DRAIN = 256
#: Rigid bodies a client keeps at most when it is not told which: a flood of new ids cannot grow its table.
MAX_BODIES = 256
#: The first bytes of a FRAMEOFDATA packet (its message id), to pick the newest frame of a drain unread.
_FRAME_ID = int(MessageId.FRAMEOFDATA).to_bytes(2, "little")
#: Frame bytes decoded per drain, at most: hundreds of Motive's frames (a few hundred bytes to a few KB each),
#: four flooded 64 KB ones; past it only the newest frame waiting is decoded.
_DECODE_BYTES_PER_DRAIN = 1 << 18


@dataclass(frozen=True, eq=False)
class RigidBodyPose:
    """The latest valid sample of one rigid body, in ENU.

    position_enu : (3,) m, NaN until a tracked sample arrives.
    quaternion_enu : (4,) (qx, qy, qz, qw).
    yaw_rad : ENU yaw of quaternion_enu.
    tracking_valid : whether the most recent frame that held the body had it
        tracked at a finite pose; an untracked frame (or a tracked one at a
        NaN or infinite pose, counted in ``ClientStats.invalid_samples``) does
        not move the pose.
    frame : Motive frame number of the latest valid sample; frames : how many
        valid samples arrived; received_monotonic : ``time.monotonic()`` of the
        latest valid sample (NaN if none); rate_hz : valid samples per second
        over the client's rate window.
    """

    id: int
    name: str
    position_enu: np.ndarray
    quaternion_enu: np.ndarray
    yaw_rad: float
    mean_error: float
    tracking_valid: bool
    frame: int
    frames: int
    received_monotonic: float
    rate_hz: float


@dataclass(frozen=True)
class ClientStats:
    """Counters of a :class:`NatNetClient` (rates over its rate window)."""

    frames_received: int
    frames_without_version: int
    decode_errors: int
    invalid_samples: int             # rigid-body samples flagged tracked with a non-finite pose, dropped
    foreign_packets: int             # datagrams from any address but the configured server's, dropped unread
    superseded_frames: int           # frames that a newer frame of the same drain replaced, dropped unread
    ignored_bodies: int              # rigid-body samples of bodies not tracked (not asked for, or past MAX_BODIES)
    jump_samples: int                # samples farther from the body's last one than max_speed_m_s allows, dropped
    reacquisitions: int              # bodies confirmed (3 samples) where their last pose could not have reached
    stream_mismatches: int           # SERVERINFOs announcing another stream (unicast/multicast, group, port) than ours
    last_frame_number: int | None
    last_frame_monotonic: float
    frame_rate_hz: float


class _RateWindow:
    """Receive times within the last ``window_s``, and the rate they imply."""

    def __init__(self, window_s: float):
        self.window_s = window_s
        self.times: collections.deque[float] = collections.deque()

    def add(self, t: float) -> None:
        self.times.append(t)
        self.prune(t)

    def prune(self, now: float) -> None:
        while self.times and now - self.times[0] > self.window_s:
            self.times.popleft()

    def rate_hz(self, now: float) -> float:
        self.prune(now)
        if len(self.times) < 2 or self.times[-1] <= self.times[0]:
            return 0.0
        return (len(self.times) - 1) / (self.times[-1] - self.times[0])


class _BodyTrack:
    __slots__ = ("pose", "rate", "jumps")

    def __init__(self, pose: RigidBodyPose, window_s: float, max_speed_m_s: float | None):
        self.pose = pose
        self.rate = _RateWindow(window_s)
        self.jumps = JumpFilter(max_speed_m_s) if max_speed_m_s is not None else None


class NatNetClient:
    """Threaded NatNet receiver keeping the latest ENU pose of every rigid body.

    Unicast (``multicast=False``): one command socket bound to ``(local, 0)``
    sends CONNECT to ``(server, command_port)`` and keep-alives every
    ``keepalive_interval_s``; Motive streams frames back to that endpoint.
    Multicast: CONNECT and REQUEST_MODELDEF still go out of the command socket
    (to learn the NatNet version and body names); frames arrive on a socket
    bound to ``(group, data_port)`` that joined ``group`` on the interface
    ``local``.  Frames are decoded once SERVERINFO gave the version, unless
    ``natnet_version`` forces one.  Only Motive is trusted: a datagram whose
    source address is not ``server`` (on either socket) is counted in
    ``foreign_packets`` and dropped unread.  Work per read is bounded
    whatever arrives: past :data:`_DECODE_BYTES_PER_DRAIN` of frames in one
    read of a socket only the newest frame waiting is decoded (the older ones
    are counted in ``superseded_frames``), and only the
    ``rigid_bodies`` asked for are kept (all, up to :data:`MAX_BODIES`, when
    None; the rest counted in ``ignored_bodies``).  With ``max_speed_m_s`` a
    sample the body could not have reached at that speed is dropped for that
    body only (``jump_samples``) until a chain of consistent samples confirms
    it (``reacquisitions``; :mod:`.jumps` argues the rule).  A SERVERINFO that
    announces another stream than this client listens to (unicast/multicast,
    group, data port) is warned about in one line and counted
    (``stream_mismatches``); one that announces another NatNet version switches
    the decoder, and a frame that does not decode asks the server for SERVERINFO
    again.  A bad packet is counted and logged; it never stops the receiver.
    Starts on construction; ``close()`` stops it.
    """

    def __init__(self, server: str, *, local: str = "0.0.0.0", multicast: bool = True,
                 group: str = DEFAULT_MULTICAST_GROUP, command_port: int = DEFAULT_COMMAND_PORT,
                 data_port: int = DEFAULT_DATA_PORT, up_axis: str = "y",
                 natnet_version: Sequence[int] | None = None, keepalive_interval_s: float = 1.0,
                 rate_window_s: float = 1.0, client_name: str = "pgflow",
                 rigid_bodies: Collection[int] | None = None, max_speed_m_s: float | None = None):
        check_up_axis(up_axis)
        if max_speed_m_s is not None:
            JumpFilter(max_speed_m_s)   # refuses a bound that is not a positive number, here rather than per body
        self._max_speed_m_s = max_speed_m_s
        self._server = (server, int(command_port))
        self._multicast = bool(multicast)
        self._group, self._data_port = group, int(data_port)
        self._up_axis = up_axis
        self._forced_version = encoder_version(natnet_version) if natnet_version is not None else None
        self._keepalive_interval_s = keepalive_interval_s
        self._rate_window_s = rate_window_s
        self._client_name = client_name
        self._lock = threading.Lock()
        self._frame_arrived = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._server_info: ServerInfo | None = None
        self._model: ModelDefinitions | None = None
        self._names: dict[int, str] = {}
        self._tracks: dict[int, _BodyTrack] = {}
        self._frame_rate = _RateWindow(rate_window_s)
        self._frames_received = 0
        self._frames_without_version = 0
        self._decode_errors = 0
        self._invalid_samples = 0
        self._foreign_packets = 0
        self._superseded_frames = 0
        self._ignored_bodies = 0
        self._jump_samples = 0
        self._reacquisitions = 0
        self._stream_mismatches = 0
        self._warned_mismatch: str | None = None
        self._info_wanted = False
        self._wanted = frozenset(int(b) for b in rigid_bodies) if rigid_bodies is not None else None
        self._last_frame_number: int | None = None
        self._last_frame_monotonic = math.nan
        self._model_wanted = True
        self._sockets: list[socket.socket] = []
        try:
            self._command = udp_socket()
            self._sockets.append(self._command)
            self._command.bind((local, 0))
            self._command.setblocking(False)
            self._data: socket.socket | None = None
            if self._multicast:
                self._data = udp_socket()
                self._sockets.append(self._data)
                self._data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                # Linux delivers multicast by destination address, so bind the group
                # itself; Windows cannot bind a group address and takes the interface.
                self._data.bind((local if sys.platform == "win32" else group, int(data_port)))
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                                      socket.inet_aton(group) + socket.inet_aton(local))
                self._data.setblocking(False)
        except OSError:
            self._close_sockets()
            raise
        self._local_address = self._command.getsockname()
        self._thread = threading.Thread(target=self._run, name="natnet-client", daemon=True)
        self._thread.start()
        log.info("NatNet client for %s:%d on %s:%d (%s)", server, command_port, *self._local_address,
                 describe_stream(multicast, group, data_port))

    @classmethod
    def from_mocap(cls, mocap: Mocap, **overrides) -> NatNetClient:
        """A client for a scenario's ``arena.mocap`` block (keywords override it).

        A block that does not name ``local`` listens on the address the OS routes to the server from, never
        on every interface (0.0.0.0 only when asked for by name); OSError when there is no route.
        """
        local = mocap.local if "local" in mocap.model_fields_set else route_local(mocap.server, mocap.command_port)
        settings = dict(server=mocap.server, local=local, multicast=mocap.multicast, group=mocap.group,
                        command_port=mocap.command_port, data_port=mocap.data_port, up_axis=mocap.up_axis)
        settings.update(overrides)
        return cls(**settings)

    # -- public
    @property
    def local_address(self) -> tuple[str, int]:
        """The command socket's endpoint (where unicast frames arrive)."""
        return self._local_address

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    @property
    def server_info(self) -> ServerInfo | None:
        with self._lock:
            return self._server_info

    @property
    def model(self) -> ModelDefinitions | None:
        with self._lock:
            return self._model

    @property
    def natnet_version(self) -> NatNetVersion | None:
        """The version frames are decoded with (forced, or from SERVERINFO)."""
        with self._lock:
            return self._decode_version()

    def stats(self) -> ClientStats:
        with self._lock:
            return ClientStats(self._frames_received, self._frames_without_version, self._decode_errors,
                               self._invalid_samples, self._foreign_packets, self._superseded_frames,
                               self._ignored_bodies, self._jump_samples, self._reacquisitions,
                               self._stream_mismatches, self._last_frame_number, self._last_frame_monotonic,
                               self._frame_rate.rate_hz(time.monotonic()))

    def latest(self) -> dict[int, RigidBodyPose]:
        """Rigid body id -> its latest pose, names and rates as of now."""
        now = time.monotonic()
        with self._lock:
            return {body_id: replace(track.pose, name=self._names.get(body_id, track.pose.name),
                                     rate_hz=track.rate.rate_hz(now))
                    for body_id, track in self._tracks.items()}

    def wait_for_server_info(self, timeout_s: float) -> ServerInfo | None:
        """Block until SERVERINFO arrived (or timeout); returns it or None."""
        deadline = time.monotonic() + timeout_s
        with self._frame_arrived:
            while self._server_info is None and not self._stop.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._frame_arrived.wait(left)
            return self._server_info

    def wait_for_frames(self, count: int, timeout_s: float) -> bool:
        """Block until ``count`` more frames were decoded; False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._frame_arrived:
            target = self._frames_received + count
            while self._frames_received < target and not self._stop.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._frame_arrived.wait(left)
            return self._frames_received >= target

    def close(self) -> None:
        """Stop the receiver thread and close the sockets (idempotent)."""
        if not self._stop.is_set():
            self._stop.set()
            if self._server_info is not None and not self._multicast:
                send_datagram(self._command, encode_request(MessageId.DISCONNECT), self._server)
        with self._frame_arrived:
            self._frame_arrived.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join(JOIN_TIMEOUT_S)
        self._close_sockets()

    def __enter__(self) -> NatNetClient:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # -- internals
    def _close_sockets(self) -> None:
        for sock in self._sockets:
            sock.close()

    def _decode_version(self) -> NatNetVersion | None:
        if self._forced_version is not None:
            return self._forced_version
        return self._server_info.version if self._server_info is not None else None

    def _run(self) -> None:
        selector = selectors.DefaultSelector()
        for sock in self._sockets:
            selector.register(sock, selectors.EVENT_READ)
        next_periodic = 0.0
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_periodic:
                    self._send_periodic()
                    next_periodic = now + self._keepalive_interval_s
                for key, _ in selector.select(min(POLL_S, max(0.0, next_periodic - now))):
                    self._drain(key.fileobj)
        finally:
            selector.close()

    def _send_periodic(self) -> None:
        with self._lock:
            connected = self._server_info is not None and not self._info_wanted
            want_model = self._model_wanted
        if not connected:
            send_datagram(self._command, encode_connect(self._client_name), self._server)
            return
        if not self._multicast:
            send_datagram(self._command, encode_request(MessageId.KEEPALIVE), self._server)
        if want_model:
            send_datagram(self._command, encode_request(MessageId.REQUEST_MODELDEF), self._server)

    def _drain(self, sock: socket.socket) -> None:
        server = self._server[0]
        newest: tuple[bytes, float] | None = None   # frames are whole snapshots: past the budget the latest will do
        budget = _DECODE_BYTES_PER_DRAIN
        for _ in range(_MAX_DRAIN):
            try:
                packet, (source, _) = sock.recvfrom(MAX_DATAGRAM)
            except BlockingIOError:
                break
            except OSError as exc:
                # e.g. ECONNREFUSED from an ICMP reply while the server is not up yet.
                log.debug("client socket: %s", exc)
                break
            if source != server:   # a spoofed pose from another host must never reach a drone
                with self._lock:
                    self._foreign_packets += 1
                    foreign = self._foreign_packets
                if foreign % DECODE_ERROR_LOG_EVERY == 1:
                    log.warning("NatNet client: dropped a datagram from %s, not the server %s (%d so far)",
                                source, server, foreign)
                continue
            if packet[:2] == _FRAME_ID and (newest is not None or len(packet) > budget):   # past the budget
                if newest is not None:
                    with self._lock:
                        self._superseded_frames += 1
                newest = (packet, time.monotonic())
                continue
            if packet[:2] == _FRAME_ID:
                budget -= len(packet)
            self._handle_safely(packet, time.monotonic())
        if newest is not None:
            self._handle_safely(*newest)

    def _handle_safely(self, packet: bytes, now: float) -> None:
        """:meth:`_handle`, with every failure counted and logged: no packet stops the receiver."""
        try:
            self._handle(packet, now)
        except NatNetDecodeError as exc:
            with self._lock:
                self._decode_errors += 1
                errors = self._decode_errors
                # another client may have switched the server's bitstream: ask which version it streams now
                self._info_wanted |= packet[:2] == _FRAME_ID and self._forced_version is None
            if errors % DECODE_ERROR_LOG_EVERY == 1:
                log.warning("NatNet decode error (%d so far): %s", errors, exc)
        except Exception:
            with self._lock:
                self._decode_errors += 1
            log.exception("NatNet client: failed to handle a packet")

    def _handle(self, packet: bytes, now: float) -> None:
        message_id, payload = decode_header(packet)
        if message_id == MessageId.FRAMEOFDATA:
            with self._lock:
                version = self._decode_version()
                if version is None:
                    self._frames_without_version += 1
                    return
            self._on_frame(decode_frame_of_data(payload, version), now)
        elif message_id == MessageId.SERVERINFO:
            info = decode_server_info(payload)
            checked_version(info.version, "SERVERINFO")
            mismatch = stream_mismatch(info, self._multicast, self._group, self._data_port)
            with self._frame_arrived:
                previous = self._server_info
                self._server_info = info
                self._info_wanted = False
                self._stream_mismatches += mismatch is not None
                self._frame_arrived.notify_all()
            if mismatch is not None and mismatch != self._warned_mismatch:   # one line per distinct difference
                self._warned_mismatch = mismatch
                log.warning("NatNet server %s announces %s", self._server[0], mismatch)
            if previous is None or previous.version != info.version:
                log.info("NatNet server %s %s streams NatNet %s", info.app_name,
                         ".".join(map(str, info.app_version)), ".".join(map(str, info.natnet_version)))
                send_datagram(self._command, encode_request(MessageId.REQUEST_MODELDEF), self._server)
        elif message_id == MessageId.MODELDEF:
            with self._lock:
                version = self._decode_version()
            if version is None:
                return
            model = decode_model_definitions(payload, version)
            with self._lock:
                self._model = model
                self._names = model.rigid_body_names()
                self._model_wanted = False
        else:
            log.debug("NatNet client: ignoring message %d (%d bytes)", message_id, len(payload))

    def _on_frame(self, frame: FrameOfData, now: float) -> None:
        bodies = frame.rigid_bodies
        with self._lock:
            if self._wanted is not None:
                kept = [b for b in bodies if b.id in self._wanted]
            else:   # the bodies already tracked, and new ones while the table has room
                kept, room = [], MAX_BODIES - len(self._tracks)
                for body in bodies:
                    if body.id in self._tracks or room > 0:
                        room -= body.id not in self._tracks
                        kept.append(body)
            self._ignored_bodies += len(bodies) - len(kept)
        bodies = tuple(kept)
        if bodies:
            positions, quaternions = motive_to_enu([b.position for b in bodies], [b.quaternion for b in bodies],
                                                   self._up_axis)
            yaws = yaw_from_quaternion(quaternions)
            # a NaN or infinite pose flagged tracked is no measurement: it leaves the body's pose where it was
            finite = np.isfinite(positions).all(axis=1) & np.isfinite(quaternions).all(axis=1) & np.isfinite(yaws)
            # Poses hand out views of these arrays: make them read-only so no caller can alter another's.
            positions.setflags(write=False)
            quaternions.setflags(write=False)
        with self._frame_arrived:
            self._frames_received += 1
            self._last_frame_number = frame.frame_number
            self._last_frame_monotonic = now
            self._frame_rate.add(now)
            if frame.tracked_models_changed:
                self._model_wanted = True
            for index, body in enumerate(bodies):
                track = self._tracks.get(body.id)
                if track is None:
                    track = self._tracks[body.id] = _BodyTrack(
                        RigidBodyPose(body.id, self._names.get(body.id, ""), np.full(3, np.nan), np.full(4, np.nan),
                                      math.nan, body.mean_error, False, frame.frame_number, 0, math.nan, 0.0),
                        self._rate_window_s, self._max_speed_m_s)
                valid = body.tracking_valid and bool(finite[index])
                if body.tracking_valid and not valid:
                    self._invalid_samples += 1
                if valid and track.jumps is not None:
                    verdict = track.jumps.check(positions[index], now)
                    self._jump_samples += verdict is Verdict.JUMP
                    self._reacquisitions += verdict is Verdict.REACQUIRED
                    if verdict in (Verdict.JUMP, Verdict.UNCONFIRMED):
                        continue   # not a measurement: the pose stays where it was and ages
                if valid:
                    track.pose = RigidBodyPose(body.id, self._names.get(body.id, ""), positions[index],
                                               quaternions[index], float(yaws[index]), body.mean_error, True,
                                               frame.frame_number, track.pose.frames + 1, now, 0.0)
                    track.rate.add(now)
                else:
                    track.pose = replace(track.pose, tracking_valid=False)
            self._frame_arrived.notify_all()
