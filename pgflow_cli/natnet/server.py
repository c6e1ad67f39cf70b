"""A Motive-like NatNet server, for tests and ``pgflow arena``."""

from __future__ import annotations

import logging
import socket
import threading
import time
from typing import TYPE_CHECKING, Callable, Iterable, Mapping, Sequence

import numpy as np

from .commands import answer_request
from .decode import decode_header, decode_message
from .encode import (encode_echo_response, encode_frame_of_data, encode_model_definitions, encode_request,
                     encode_server_info, encoder_version)
from .messages import (DEFAULT_COMMAND_PORT, DEFAULT_DATA_PORT, DEFAULT_MULTICAST_GROUP, FRAME_IS_RECORDING,
                       RIGID_BODY_TRACKING_VALID, FrameOfData, MessageId, ModelDefinitions, NatNetDecodeError,
                       NatNetVersion, RigidBody, RigidBodyDescription, ServerInfo)
from .udp import (DECODE_ERROR_LOG_EVERY, JOIN_TIMEOUT_S, MAX_DATAGRAM, POLL_S, describe_stream, send_datagram,
                  udp_socket)

if TYPE_CHECKING:
    from numpy.typing import ArrayLike  # noqa: F401 (named in PoseSample's string annotations)

    from pgflow_cli.scenario.models import Mocap

log = logging.getLogger(__name__)

#: The server stamps frames with time.perf_counter_ns(), so its clock runs at 1 GHz.
_SERVER_CLOCK_HZ = 1_000_000_000
#: Fastest stream the server accepts (Motive cameras top out well below), Hz.
_MAX_RATE_HZ = 1000.0

PoseSample = tuple[int, "ArrayLike", "ArrayLike", bool]


class MotiveServer:
    """A Motive-like NatNet server for tests and ``pgflow arena``.

    Binds its command socket to ``(address, command_port)`` (0 picks a free
    port), answers CONNECT/DISCOVERY with SERVERINFO, REQUEST_MODELDEF with
    MODELDEF, ECHOREQUEST with ECHORESPONSE, a text REQUEST as
    :func:`~.commands.answer_request` says (``Bitstream,X.Y`` switches the
    stream's NatNet version for every client, ``StartRecording`` sets the frames'
    recording flag, take playback is refused, an unknown string answers
    UNRECOGNIZED_REQUEST), and streams FRAMEOFDATA at ``rate_hz`` in the
    ``natnet_version`` layout, (3, 0) or (4, 1):

    * unicast: to every client endpoint that sent CONNECT or a keep-alive in
      the last ``client_timeout_s``, from the command socket, as Motive does;
      an endpoint is sent SERVERINFO before it is streamed to (a keep-alive from
      an endpoint not known is answered SERVERINFO first), and after a
      ``Bitstream`` switch every unicast client gets the new SERVERINFO before
      the first frame in the new layout;
    * multicast: to ``(group, data_port)`` out of the interface ``address``
      (a 127.0.0.x address keeps it on loopback).

    poses : called once per frame; returns (id, position (3,), quaternion (4,)
        (qx, qy, qz, qw), tracking_valid) per rigid body, in Motive's frame, m.
    rigid_bodies : id -> name for MODELDEF; by default the ids seen, named rb<id>.
    """

    def __init__(self, address: str, poses: Callable[[], Iterable[PoseSample]], *,
                 rigid_bodies: Mapping[int, str] | None = None, natnet_version: Sequence[int] = (3, 0),
                 command_port: int = DEFAULT_COMMAND_PORT, rate_hz: float = 120.0, multicast: bool = False,
                 group: str = DEFAULT_MULTICAST_GROUP, data_port: int = DEFAULT_DATA_PORT,
                 app_name: str = "Motive", app_version: Sequence[int] | None = None,
                 client_timeout_s: float = 10.0):
        self._version = encoder_version(natnet_version)
        if not 0 < rate_hz <= _MAX_RATE_HZ:
            raise ValueError(f"rate_hz must be in (0, {_MAX_RATE_HZ:g}], got {rate_hz}")
        self._poses = poses
        self._names = dict(rigid_bodies) if rigid_bodies is not None else None
        self._seen_ids: set[int] = set()
        self._rate_hz = float(rate_hz)
        self._multicast = bool(multicast)
        self._group, self._data_port = group, int(data_port)
        self._client_timeout_s = client_timeout_s
        # Motive 2.1 streams NatNet 3.0; Motive 3.1 introduced NatNet 4.1.
        default_app = (2, 1, 0, 0) if self._version < (4, 0) else (3, 1, 0, 0)
        self._app_name = app_name
        self._app_version = tuple(app_version) if app_version is not None else default_app
        self._clients: dict[tuple[str, int], float] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._frames_sent = 0
        self._pose_errors = 0
        self._recording = False
        self._sockets: list[socket.socket] = []
        try:
            self._command = udp_socket()
            self._sockets.append(self._command)
            self._command.bind((address, command_port))
            self._command.settimeout(POLL_S)
            self._data = self._command
            if self._multicast:
                self._data = udp_socket()
                self._sockets.append(self._data)
                self._data.bind((address, 0))
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(address))
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
                # One hop: the stream stays on the mocap network segment.
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
        except OSError:
            self._close_sockets()
            raise
        self._address = address
        self._command_port = self._command.getsockname()[1]
        self._threads = [threading.Thread(target=self._serve_commands, name="natnet-server-commands", daemon=True),
                         threading.Thread(target=self._stream, name="natnet-server-stream", daemon=True)]
        for thread in self._threads:
            thread.start()
        log.info("Motive-like NatNet %d.%d server on %s:%d, %s at %g Hz", *self._version, address,
                 self._command_port, describe_stream(multicast, group, data_port), rate_hz)

    @classmethod
    def from_mocap(cls, mocap: Mocap, poses: Callable[[], Iterable[PoseSample]], **overrides) -> MotiveServer:
        """A server on the addresses of a scenario's ``arena.mocap`` block (keywords override it)."""
        settings = dict(address=mocap.server, command_port=mocap.command_port, multicast=mocap.multicast,
                        group=mocap.group, data_port=mocap.data_port)
        settings.update(overrides)
        return cls(poses=poses, **settings)

    # -- public
    @property
    def address(self) -> str:
        return self._address

    @property
    def command_port(self) -> int:
        """The bound command port (the real one when 0 was asked for)."""
        return self._command_port

    @property
    def data_port(self) -> int:
        return self._data_port

    @property
    def natnet_version(self) -> NatNetVersion:
        """The layout frames are streamed in now (a client's ``Bitstream`` request may have changed it)."""
        with self._lock:
            return self._version

    @property
    def frames_sent(self) -> int:
        return self._frames_sent

    @property
    def clients(self) -> tuple[tuple[str, int], ...]:
        """Unicast client endpoints currently streamed to."""
        with self._lock:
            return tuple(self._clients)

    def server_info(self) -> ServerInfo:
        with self._lock:
            return self._current_info()

    def model_definitions(self) -> ModelDefinitions:
        names = self._names if self._names is not None else {i: f"rb{i}" for i in sorted(self._seen_ids)}
        return ModelDefinitions(tuple(RigidBodyDescription(name, body_id) for body_id, name in names.items()))

    def close(self) -> None:
        """Stop streaming and answering, close the sockets (idempotent)."""
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(JOIN_TIMEOUT_S)
        self._close_sockets()

    def __enter__(self) -> MotiveServer:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # -- internals
    def _close_sockets(self) -> None:
        for sock in self._sockets:
            sock.close()

    def _serve_commands(self) -> None:
        while not self._stop.is_set():
            try:
                packet, sender = self._command.recvfrom(MAX_DATAGRAM)
            except (socket.timeout, BlockingIOError):
                continue
            except OSError as exc:
                if self._stop.is_set():
                    return
                log.debug("server command socket: %s", exc)
                continue
            try:
                self._answer(packet, sender)
            except NatNetDecodeError as exc:
                log.warning("server: ignoring bad packet from %s:%d: %s", sender[0], sender[1], exc)
            except Exception:
                log.exception("server: failed to answer %s:%d", sender[0], sender[1])

    def _current_info(self) -> ServerInfo:
        """SERVERINFO as of now (the caller holds the lock)."""
        return ServerInfo(self._app_name, self._app_version, (*self._version, 0, 0),
                          clock_frequency_hz=_SERVER_CLOCK_HZ, data_port=self._data_port,
                          multicast=self._multicast, multicast_group=self._group)

    def _answer(self, packet: bytes, sender: tuple[str, int]) -> None:
        message_id, payload = decode_header(packet)
        now = time.monotonic()
        if message_id in (MessageId.CONNECT, MessageId.KEEPALIVE):
            with self._lock:
                known = sender in self._clients
            if message_id == MessageId.CONNECT or not known:
                # SERVERINFO goes out before the endpoint joins the stream: no frame can reach it first
                send_datagram(self._command, encode_server_info(self.server_info()), sender)
            with self._lock:
                self._clients[sender] = now
        elif message_id == MessageId.DISCOVERY:
            send_datagram(self._command, encode_server_info(self.server_info()), sender)
        elif message_id == MessageId.DISCONNECT:
            with self._lock:
                self._clients.pop(sender, None)
        elif message_id == MessageId.REQUEST_MODELDEF:
            send_datagram(self._command, encode_model_definitions(self.model_definitions(), self.natnet_version),
                          sender)
        elif message_id == MessageId.REQUEST_FRAMEOFDATA:
            frame = self._frame(self._frames_sent, time.perf_counter_ns())
            if frame is not None:
                send_datagram(self._command, frame, sender)
        elif message_id == MessageId.ECHOREQUEST:
            request = decode_message(packet)
            send_datagram(self._command, encode_echo_response(request.client_ticks, time.perf_counter_ns()), sender)
        elif message_id == MessageId.REQUEST:
            self._answer_text(payload, sender)
        else:
            send_datagram(self._command, encode_request(MessageId.UNRECOGNIZED_REQUEST), sender)

    def _answer_text(self, payload: bytes, sender: tuple[str, int]) -> None:
        with self._lock:
            answer = answer_request(payload, rate_hz=self._rate_hz, recording=self._recording)
            if answer.recording is not None:
                self._recording = answer.recording
            switched = answer.bitstream is not None and answer.bitstream != self._version
            if switched:
                # under the stream's lock: every unicast client hears the new version before a frame in it
                self._version = answer.bitstream
                info = encode_server_info(self._current_info())
                for endpoint in self._clients:
                    send_datagram(self._command, info, endpoint)
        send_datagram(self._command, answer.reply, sender)
        if switched:
            log.info("server: %s:%d switched the stream to NatNet %d.%d", *sender, *answer.bitstream)

    def _frame(self, frame_number: int, exposure_ticks: int) -> bytes | None:
        try:
            bodies = tuple(
                RigidBody(int(body_id), tuple(float(c) for c in np.reshape(position, 3)),
                          tuple(float(c) for c in np.reshape(quaternion, 4)), 0.0,
                          RIGID_BODY_TRACKING_VALID if tracking_valid else 0)
                for body_id, position, quaternion, tracking_valid in self._poses())
            self._seen_ids.update(b.id for b in bodies)
            frame = FrameOfData(frame_number=frame_number, rigid_bodies=bodies, timestamp=frame_number / self._rate_hz,
                                camera_mid_exposure_ticks=exposure_ticks, camera_data_received_ticks=exposure_ticks,
                                transmit_ticks=time.perf_counter_ns(),
                                params=FRAME_IS_RECORDING if self._recording else 0)
            return encode_frame_of_data(frame, self._version)
        except Exception:
            self._pose_errors += 1
            if self._pose_errors % DECODE_ERROR_LOG_EVERY == 1:
                log.exception("server: could not build frame %d from poses() (%d failures)",
                              frame_number, self._pose_errors)
            return None

    def _targets(self, now: float) -> list[tuple[str, int]]:
        """Where the next frame goes (the caller holds the lock)."""
        if self._multicast:
            return [(self._group, self._data_port)]
        for endpoint, heard in list(self._clients.items()):
            if now - heard > self._client_timeout_s:
                log.info("server: dropping silent unicast client %s:%d", *endpoint)
                del self._clients[endpoint]
        return list(self._clients)

    def _stream(self) -> None:
        period = 1.0 / self._rate_hz
        next_due = time.monotonic()
        frame_number = 0
        while not self._stop.wait(max(0.0, next_due - time.monotonic())):
            now = time.monotonic()
            # encoded and sent under the lock: a Bitstream switch (and its SERVERINFO) falls between two frames
            with self._lock:
                targets = self._targets(now)
                packet = self._frame(frame_number, time.perf_counter_ns()) if targets else None
                if packet is not None:
                    for target in targets:
                        send_datagram(self._data, packet, target)
                    self._frames_sent += 1
            frame_number += 1
            next_due += period
            # Fell behind (a stalled thread): skip frames, as cameras would, instead of bursting.
            if now - next_due > period:
                next_due = now + period
