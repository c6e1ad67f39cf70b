"""NatNet conformance (issue 13, item 10) and the mocap speed bound (item 2), over real UDP on 127.0.0.96-99.

A raw socket plays the clients that talk to Motive in text (OptiTrack's sample client switches the bitstream
with "Bitstream,4.1"); a raw socket also plays a Motive that announces another stream than ours.
"""

from __future__ import annotations

import logging
import socket
import struct
import time

import numpy as np
import pytest

from pgflow_cli.natnet import (MessageId, MotiveServer, NatNetClient, ServerInfo, decode_frame_of_data, decode_header,
                               encode_connect, encode_request, encode_server_info)
from pgflow_cli.natnet.commands import INVALID_ARGUMENT, INVALID_OPERATION, encode_text_request
from pgflow_cli.natnet.jumps import JumpFilter, Verdict
from pgflow_cli.natnet.udp import stream_mismatch

SERVER, CLIENT, SAMPLE, MOTIVE = "127.0.0.96", "127.0.0.97", "127.0.0.98", "127.0.0.99"
POSITION = (0.5, 1.0, -2.0)      # Motive frame, m


def _poses():
    return [(1, POSITION, (0.0, 0.0, 0.0, 1.0), True)]


def _receive(sock: socket.socket, timeout_s: float = 2.0) -> list[tuple[int, bytes]]:
    """The packets waiting on ``sock`` (at least one, within ``timeout_s``): (message id, payload)."""
    sock.settimeout(timeout_s)
    packets = [decode_header(sock.recv(65535))]
    sock.setblocking(False)
    try:
        while True:
            packets.append(decode_header(sock.recv(65535)))
    except BlockingIOError:
        pass
    return packets


def _ask(sock: socket.socket, server: MotiveServer, command: str) -> tuple[int, bytes]:
    """Send ``command`` as a text REQUEST and return the server's RESPONSE / UNRECOGNIZED_REQUEST to it."""
    sock.sendto(encode_text_request(command), (server.address, server.command_port))
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        for message_id, payload in _receive(sock):
            if message_id in (MessageId.RESPONSE, MessageId.UNRECOGNIZED_REQUEST):
                return message_id, payload
    raise AssertionError(f"no answer to {command!r}")


@pytest.fixture
def sample_client():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((SAMPLE, 0))
        yield sock


def _int(payload: bytes) -> int:
    return struct.unpack("<i", payload)[0]


def _float(payload: bytes) -> float:
    return struct.unpack("<f", payload)[0]


# ------------------------------------------------------------------ text requests


def test_text_requests_get_motive_answers_not_unrecognized(sample_client):
    with MotiveServer(SERVER, _poses, command_port=0, rate_hz=50.0) as server:
        sample_client.sendto(encode_connect("sample"), (SERVER, server.command_port))
        assert _receive(sample_client)[0][0] == MessageId.SERVERINFO
        answers = {command: _ask(sample_client, server, command) for command in (
            "FrameRate", "UnitsToMillimeters", "CurrentMode", "TimelineStop", "TimelinePlay", "LiveMode",
            "SetPlaybackTakeName,take_007", "SetRecordTakeName,flight_1", "SetRecordTakeName", "Bitstream,2.9",
            "Bitstream,banana", "NoSuchCommand")}
    response = MessageId.RESPONSE
    assert answers["FrameRate"][0] == response and _float(answers["FrameRate"][1]) == 50.0
    assert _float(answers["UnitsToMillimeters"][1]) == 1000.0           # metres
    assert answers["CurrentMode"] == (response, struct.pack("<i", 0))   # live
    for done in ("TimelineStop", "TimelinePlay", "LiveMode", "SetRecordTakeName,flight_1"):
        assert answers[done] == (response, struct.pack("<i", 0)), done
    assert _int(answers["SetPlaybackTakeName,take_007"][1]) == INVALID_OPERATION     # no takes: refused, said so
    assert _int(answers["SetRecordTakeName"][1]) == INVALID_ARGUMENT
    assert _int(answers["Bitstream,2.9"][1]) == INVALID_ARGUMENT and _int(answers["Bitstream,banana"][1]) == 5
    assert answers["NoSuchCommand"] == (MessageId.UNRECOGNIZED_REQUEST, b"")


def test_start_recording_flags_the_frames_and_the_mode(sample_client):
    with MotiveServer(SERVER, _poses, command_port=0, rate_hz=100.0) as server:
        sample_client.sendto(encode_connect("sample"), (SERVER, server.command_port))
        assert _ask(sample_client, server, "StartRecording") == (MessageId.RESPONSE, struct.pack("<i", 0))
        assert _int(_ask(sample_client, server, "CurrentMode")[1]) == 1
        time.sleep(0.05)
        frames = [decode_frame_of_data(p, (3, 0)) for m, p in _receive(sample_client) if m == MessageId.FRAMEOFDATA]
        _ask(sample_client, server, "StopRecording")
        assert _int(_ask(sample_client, server, "CurrentMode")[1]) == 0
    assert frames and all(f.is_recording for f in frames)


def test_a_bitstream_switch_happens_and_every_client_decodes_the_new_layout(sample_client):
    with MotiveServer(SERVER, _poses, command_port=0, rate_hz=200.0) as server, \
            NatNetClient(SERVER, local=CLIENT, multicast=False, command_port=server.command_port) as ours:
        assert ours.wait_for_frames(5, 3.0) and ours.natnet_version == (3, 0)
        sample_client.sendto(encode_connect("sample"), (SERVER, server.command_port))
        _receive(sample_client)
        assert _ask(sample_client, server, "Bitstream,4.1") == (MessageId.RESPONSE, struct.pack("<i", 0))
        assert server.natnet_version == (4, 1) and server.server_info().version == (4, 1)
        time.sleep(0.1)
        after = _receive(sample_client)
        assert ours.wait_for_frames(20, 3.0)
        stats, version = ours.stats(), ours.natnet_version
    frames = [decode_frame_of_data(p, (4, 1)) for m, p in after if m == MessageId.FRAMEOFDATA]
    assert frames and all(f.rigid_bodies[0].position == pytest.approx(POSITION) for f in frames)
    # the client already streamed to heard the new SERVERINFO before the first frame in the new layout
    assert version == (4, 1) and stats.decode_errors == 0


# ------------------------------------------------------------------ server info before frames


def test_a_new_unicast_client_hears_server_info_before_any_frame():
    with MotiveServer(SERVER, _poses, command_port=0, rate_hz=1000.0) as server:
        firsts = []
        for k in range(20):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                sock.bind((SAMPLE, 0))
                # CONNECT as every client does; a keep-alive from an endpoint the server does not know (a client
                # that outlived a server restart) used to join the stream without ever hearing SERVERINFO
                hello = encode_connect("sample") if k % 2 else encode_request(MessageId.KEEPALIVE)
                sock.sendto(hello, (SERVER, server.command_port))
                firsts.append(_receive(sock)[0][0])
    assert firsts == [MessageId.SERVERINFO] * 20


# ------------------------------------------------------------------ announced stream settings


class _Motive:
    """A raw-socket Motive that answers CONNECT with SERVERINFO announcing ``info``."""

    def __init__(self, info: ServerInfo):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((MOTIVE, 0))
        self.packet = encode_server_info(info)

    def answer(self, times: int) -> None:
        self.sock.settimeout(3.0)
        _, client = self.sock.recvfrom(65535)
        for _ in range(times):
            self.sock.sendto(self.packet, client)


def test_the_client_warns_once_and_counts_when_motive_announces_another_stream(caplog):
    announced = ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 10_000_000, 1512, True, "239.255.42.98")
    motive = _Motive(announced)
    with motive.sock, caplog.at_level(logging.WARNING, logger="pgflow_cli.natnet.client"), \
            NatNetClient(MOTIVE, local=CLIENT, multicast=False, command_port=motive.sock.getsockname()[1]) as ours:
        motive.answer(times=2)
        assert ours.wait_for_server_info(3.0) is not None
        deadline = time.monotonic() + 2.0
        while ours.stats().stream_mismatches < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        stats = ours.stats()
    warnings = [r.getMessage() for r in caplog.records if "announces" in r.getMessage()]
    assert stats.stream_mismatches == 2
    assert warnings == [f"NatNet server {MOTIVE} announces multicast 239.255.42.98:1512, but this client listens "
                        "for unicast (arena.mocap): frames may never arrive"]


@pytest.mark.parametrize("multicast, group, port, expected", [
    (True, "239.255.42.99", 1511, None),
    (True, "239.255.42.99", 1600, "multicast 239.255.42.99:1511, but this client listens for multicast "
                                  "239.255.42.99:1600"),
    (True, "239.1.1.1", 1511, "multicast 239.255.42.99:1511, but this client listens for multicast 239.1.1.1:1511"),
    (False, "239.255.42.99", 1511, "multicast 239.255.42.99:1511, but this client listens for unicast"),
])
def test_stream_mismatch_names_what_differs(multicast, group, port, expected):
    info = ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 1, 1511, True, "239.255.42.99")
    said = stream_mismatch(info, multicast, group, port)
    assert (said if said is None else said.split(" (arena.mocap)")[0]) == expected
    assert stream_mismatch(ServerInfo("Motive", (2, 1, 0, 0), (3, 0, 0, 0)), False, group, port) is None


# ------------------------------------------------------------------ the speed bound


RATE = 120.0


def _stream(gate: JumpFilter, positions, t0: float = 0.0) -> list[Verdict]:
    return [gate.check(np.asarray(p, dtype=float), t0 + k / RATE) for k, p in enumerate(positions)]


def test_a_one_frame_glitch_is_dropped_and_the_track_goes_on():
    gate = JumpFilter(10.0)
    path = [(0.01 * k, 0.0, 1.0) for k in range(10)]
    path[5] = (3.0, 0.0, 1.0)          # one garbled sample 3 m away (360 m/s)
    verdicts = _stream(gate, path)
    assert verdicts[:3] == [Verdict.UNCONFIRMED, Verdict.UNCONFIRMED, Verdict.ACCEPTED]   # the first fix: 3 samples
    assert verdicts[3:] == [Verdict.ACCEPTED, Verdict.ACCEPTED, Verdict.JUMP] + [Verdict.ACCEPTED] * 4


def test_two_identical_garbled_samples_cannot_fly_it_either():
    gate = JumpFilter(10.0)
    path = [(0.0, 0.0, 1.0)] * 5 + [(6.0, 0.0, 1.0)] * 2 + [(0.0, 0.0, 1.0)] * 3
    assert _stream(gate, path)[5:] == [Verdict.JUMP, Verdict.JUMP] + [Verdict.ACCEPTED] * 3


def test_a_sustained_real_move_is_accepted_after_three_samples():
    gate = JumpFilter(10.0)
    path = [(0.0, 0.0, 1.0)] * 5 + [(0.0, -1.9, 1.0)] * 5      # pushed 1.9 m in one frame, and stays there
    assert _stream(gate, path)[5:] == [Verdict.JUMP, Verdict.JUMP, Verdict.REACQUIRED, Verdict.ACCEPTED,
                                       Verdict.ACCEPTED]


def test_a_body_reappearing_far_away_after_a_loss_is_reacquired_not_locked_out():
    gate = JumpFilter(1.0)
    _stream(gate, [(0.0, 0.0, 1.0)] * 5)
    # back 0.5 s later 4 m away (8 m/s: impossible at 1 m/s), and moving on at 0.6 m/s
    back = [(4.0 + 0.005 * k, 0.0, 1.0) for k in range(6)]
    verdicts = _stream(gate, back, t0=0.5)
    assert verdicts == [Verdict.UNCONFIRMED, Verdict.UNCONFIRMED, Verdict.REACQUIRED] + [Verdict.ACCEPTED] * 3
    # a lone sample after a loss is not a fix either, however near the old pose it is
    lone = JumpFilter(1.0)
    _stream(lone, [(0.0, 0.0, 1.0)] * 3)
    assert lone.check(np.array([0.1, 0.0, 1.0]), 1.0) is Verdict.UNCONFIRMED
    # ... and a pause in the stream with no move is confirmed again without counting as a re-acquisition
    assert _stream(lone, [(0.1, 0.0, 1.0)] * 2, t0=1.0 + 1 / RATE) == [Verdict.UNCONFIRMED, Verdict.ACCEPTED]


def test_the_client_drops_a_glitched_frame_for_that_body_only():
    glitch = {"frame": None}

    def poses():
        # body 1 streams a 3 m glitch in one frame, 0.3 s into the stream; body 2 stays put
        frame = glitch["frame"] = (glitch["frame"] or 0) + 1
        x = 3.0 if frame == 30 else 0.0
        return [(1, (x, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0), True), (2, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0, 1.0), True)]

    with MotiveServer(SERVER, poses, command_port=0, rate_hz=100.0) as server, \
            NatNetClient(SERVER, local=CLIENT, multicast=False, command_port=server.command_port,
                         max_speed_m_s=10.0) as ours:
        assert ours.wait_for_frames(60, 5.0)
        stats, latest = ours.stats(), ours.latest()
    assert glitch["frame"] >= 60
    assert stats.jump_samples == 1 and stats.reacquisitions == 0
    assert latest[1].position_enu[0] == 0.0 and latest[2].frames - latest[1].frames == 1


def test_a_speed_bound_that_is_not_a_positive_number_is_refused():
    with pytest.raises(ValueError, match="max_speed_m_s must be a positive number"):
        NatNetClient(SERVER, local=CLIENT, multicast=False, max_speed_m_s=0.0)
