"""djitellopy's process-wide sockets, made to fit one fleet: real Tellos or loopback fakes, never both.

djitellopy (2.5) binds one client socket to 0.0.0.0:8889 and a state socket to
0.0.0.0:8890 for every ``Tello`` of a process (module globals ``client_socket``
and ``threads_initialized``), and matches replies to a drone by source IP in
its module dict ``drones[ip]``.  :func:`install_link` decides, once per process,
whether those are djitellopy's stock sockets (real Tellos) or two loopback
sockets of ours (fake Tellos on 127.0.0.x:8889, which the stock bind would
clash with); :class:`FleetTello` is a ``Tello`` whose finaliser leaves the
drone alone.  Used by :mod:`pgflow_cli.tello` only.
"""

from __future__ import annotations

import ipaddress
import logging
import socket
import threading
from dataclasses import dataclass

from djitellopy import tello as djitello

log = logging.getLogger(__name__)


class LinkConflict(RuntimeError):
    """This process already drives the other kind of fleet (real against loopback Tellos)."""


@dataclass(frozen=True)
class LoopbackSockets:
    client: socket.socket
    state: socket.socket


# djitellopy's sockets are process-wide, so which ones we installed is too.
_install_lock = threading.Lock()
_loopback: list[LoopbackSockets] = []


def is_loopback(ip: str) -> bool:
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


def install_link(loopback: bool) -> int | None:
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
                raise LinkConflict("this process already drives loopback (fake) Tellos; "
                                 "real Tellos need a fresh process")
            return _loopback[0].state.getsockname()[1]
        if djitello.threads_initialized:
            if loopback:
                raise LinkConflict("djitellopy already bound its stock sockets in this process; "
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
        _loopback.append(LoopbackSockets(client, state))
        log.info("loopback Tello link: replies on %s, state on %s", client.getsockname(), state.getsockname())
        return state.getsockname()[1]


class FleetTello(djitello.Tello):
    """A djitellopy ``Tello`` whose lifetime the fleet manages.

    djitellopy's finaliser would land a drone it thinks is flying with blocking retries and
    delete ``drones[ip]`` even if a newer object owns it; the fleet removes its own entry.
    """

    def __del__(self) -> None:
        pass
