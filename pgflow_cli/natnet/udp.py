"""The UDP side shared by the server and the client: sockets, sends, polling bounds."""

from __future__ import annotations

import logging
import socket
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .messages import ServerInfo

log = logging.getLogger(__name__)


#: How often blocking loops wake to notice close(), s.
POLL_S = 0.05
#: Receive buffer asked of the kernel, so bursts at 240 Hz are not dropped, bytes.
_RECEIVE_BUFFER_BYTES = 1 << 20
#: Largest UDP datagram.
MAX_DATAGRAM = 65535 + 28
#: Log the first decode error and then one in this many.
DECODE_ERROR_LOG_EVERY = 100
#: How long close() waits for a thread before giving up on it, s.
JOIN_TIMEOUT_S = 2.0


def udp_socket() -> socket.socket:
    """An IPv4 UDP socket with a receive buffer large enough for bursts."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RECEIVE_BUFFER_BYTES)
    except OSError:
        log.debug("could not enlarge the UDP receive buffer")
    return sock


def send_datagram(sock: socket.socket, packet: bytes, address: tuple[str, int]) -> bool:
    """Send one datagram; False (logged at debug) if the OS refused it."""
    try:
        sock.sendto(packet, address)
        return True
    except OSError as exc:
        log.debug("sendto %s:%d failed: %s", address[0], address[1], exc)
        return False


def route_local(server: str, port: int) -> str:
    """This computer's address that the OS would send to ``server`` from (a routing look-up: nothing is sent).

    Raises OSError when there is no route to ``server``.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.connect((server, int(port)))
        return probe.getsockname()[0]


def describe_stream(multicast: bool, group: str, data_port: int | None = None) -> str:
    """How frames travel, in logs and messages: ``unicast``, or ``multicast GROUP`` (``:PORT`` when given)."""
    if not multicast:
        return "unicast"
    return f"multicast {group}:{data_port}" if data_port is not None else f"multicast {group}"


def stream_mismatch(info: ServerInfo, multicast: bool, group: str, data_port: int) -> str | None:
    """How the stream a SERVERINFO announces differs from the one a client listens for, in one phrase;
    None when it does not, or when the server did not say (NatNet before 3.0 sends no connection info)."""
    if info.multicast is None:
        return None
    ours = describe_stream(multicast, group, data_port)
    if info.multicast != multicast:
        theirs = describe_stream(info.multicast, info.multicast_group or "?", info.data_port)
    elif multicast and (info.multicast_group, info.data_port) != (group, data_port):
        theirs = describe_stream(True, info.multicast_group or "?", info.data_port)
    else:
        return None
    return f"{theirs}, but this client listens for {ours} (arena.mocap): frames may never arrive"
