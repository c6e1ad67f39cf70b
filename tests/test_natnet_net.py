"""NatNet client against our Motive-like server over real UDP on 127.0.0.x.

Every server and client is started and closed by its test; commands use
ephemeral ports, multicast uses a fresh port and a group per test.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from natnet_fixtures import fixtures_dir
from pgflow_cli.natnet import (
    ConnectRequest, MessageId, MotiveServer, NatNetClient, decode_message, encode_request, motive_to_enu,
    yaw_from_quaternion,
)
from pgflow_cli.scenario import Mocap

SERVER, CLIENT, STRANGER = "127.0.0.21", "127.0.0.22", "127.0.0.23"
RATE_HZ = 120.0
STREAM_S = 0.5
#: Motive frame, metres: body 1 (tracked) 1 m up, 2 m south of the origin, yawed 30 deg about up.
POSITION_1 = (0.75, 1.0, 2.0)
YAW_1 = math.radians(30.0)
QUATERNION_1 = (0.0, math.sin(YAW_1 / 2), 0.0, math.cos(YAW_1 / 2))
POSITION_2 = (-1.5, 0.5, 0.25)


def _free_udp_port(address: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind((address, 0))
        return probe.getsockname()[1]


def _loopback_multicast_problem(group: str) -> str | None:
    """None if a datagram sent to ``group`` out of 127.0.0.21 reaches a member joined on 127.0.0.22."""
    port = _free_udp_port(CLIENT)
    flags = Path("/sys/class/net/lo/flags")
    lo_flags = flags.read_text().strip() if flags.exists() else "unknown"
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as member, \
                socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            member.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            member.bind((group, port))
            member.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                              socket.inet_aton(group) + socket.inet_aton(CLIENT))
            member.settimeout(0.5)
            sender.bind((SERVER, 0))
            sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(SERVER))
            sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            sender.sendto(b"probe", (group, port))
            member.recvfrom(16)
    except OSError as exc:
        return (f"multicast on loopback does not work here ({type(exc).__name__}: {exc}); "
                f"lo flags {lo_flags} (0x1000 = IFF_MULTICAST)")
    return None


class _Poses:
    """Thread-safe pose source for the server: body 1 tracked (or not), body 2 never tracked."""

    def __init__(self):
        self._lock = threading.Lock()
        self.position_1 = POSITION_1
        self.tracked_1 = True

    def set(self, position, tracked):
        with self._lock:
            self.position_1, self.tracked_1 = position, tracked

    def __call__(self):
        with self._lock:
            return [(1, self.position_1, QUATERNION_1, self.tracked_1),
                    (2, POSITION_2, (0.0, 0.0, 0.0, 1.0), False)]


def _wait_until(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def _expected_enu(position, quaternion, up_axis):
    # The wire carries float32; the ENU mapping only permutes and negates, so it is exact.
    p32 = np.asarray(position, np.float32).astype(float)
    q32 = np.asarray(quaternion, np.float32).astype(float)
    return motive_to_enu(p32, q32, up_axis)


def _stream_and_check(version, multicast, group, up_axis="y"):
    data_port = _free_udp_port(CLIENT)
    with MotiveServer(SERVER, _Poses(), rigid_bodies={1: "red", 2: "blue"}, natnet_version=version,
                      command_port=0, rate_hz=RATE_HZ, multicast=multicast, group=group,
                      data_port=data_port) as server:
        mocap = Mocap(server=SERVER, local=CLIENT, multicast=multicast, group=group,
                      command_port=server.command_port, data_port=data_port, up_axis=up_axis)
        client = NatNetClient.from_mocap(mocap)
        try:
            info = client.wait_for_server_info(1.0)
            assert info is not None and info.version == version and info.multicast == multicast
            assert client.natnet_version == version
            assert client.wait_for_frames(1, 1.0)
            started, sent_before = time.monotonic(), server.frames_sent
            assert client.wait_for_frames(int(RATE_HZ * STREAM_S), 2 * STREAM_S)
            elapsed = time.monotonic() - started
            # what the server achieved: on a loaded host it skips frames rather than burst (as cameras do)
            sent_hz = (server.frames_sent - sent_before) / elapsed
            assert _wait_until(lambda: client.model is not None, 1.0)
            poses = client.latest()
            stats = client.stats()
        finally:
            client.close()
        assert not client.running
        if not multicast:
            assert _wait_until(lambda: server.clients == (), 1.0), "DISCONNECT should drop the unicast client"
    assert stats.decode_errors == 0
    if not multicast:
        # Unicast frames start after CONNECT, so SERVERINFO always comes first; a multicast
        # stream may deliver a frame before it, which is dropped and counted.
        assert stats.frames_without_version == 0
    assert sent_hz > 0.5 * RATE_HZ, sent_hz                 # the stream ran (a host far too busy fails here)
    assert abs(stats.frame_rate_hz - sent_hz) < 0.2 * sent_hz, (stats.frame_rate_hz, sent_hz, elapsed)
    red, blue = poses[1], poses[2]
    position, quaternion = _expected_enu(POSITION_1, QUATERNION_1, up_axis)
    assert red.name == "red" and red.tracking_valid
    assert np.array_equal(red.position_enu, position) and np.array_equal(red.quaternion_enu, quaternion)
    if up_axis == "y":
        assert red.position_enu.tolist() == [0.75, -2.0, 1.0]
        assert math.isclose(red.yaw_rad, YAW_1, abs_tol=1e-6)
    assert red.yaw_rad == float(yaw_from_quaternion(quaternion))
    assert red.frames >= RATE_HZ * STREAM_S and abs(red.rate_hz - sent_hz) < 0.2 * sent_hz
    assert red.frame == stats.last_frame_number
    assert blue.name == "blue" and not blue.tracking_valid and blue.frames == 0
    assert np.isnan(blue.position_enu).all() and math.isnan(blue.received_monotonic)


@pytest.mark.parametrize("version", [(3, 0), (4, 1)], ids=["natnet3.0", "natnet4.1"])
def test_unicast_stream(version):
    _stream_and_check(version, multicast=False, group="239.255.42.99")


@pytest.mark.parametrize("version", [(3, 0), (4, 1)], ids=["natnet3.0", "natnet4.1"])
def test_multicast_stream_on_loopback(version):
    group = "239.255.42.131" if version == (3, 0) else "239.255.42.141"
    problem = _loopback_multicast_problem(group)
    if problem:
        pytest.skip(problem)
    _stream_and_check(version, multicast=True, group=group)


def test_up_axis_z_keeps_motive_axes():
    _stream_and_check((4, 1), multicast=False, group="239.255.42.99", up_axis="z")


def test_untracked_frames_do_not_move_the_pose():
    poses = _Poses()
    with MotiveServer(SERVER, poses, rigid_bodies={1: "red"}, natnet_version=(4, 1), command_port=0,
                      rate_hz=RATE_HZ) as server, \
            NatNetClient(SERVER, local=CLIENT, multicast=False, command_port=server.command_port) as client:
        assert client.wait_for_frames(10, 1.5)
        before = client.latest()[1]
        poses.set((9.0, 9.0, 9.0), tracked=False)
        assert _wait_until(lambda: not client.latest()[1].tracking_valid, 1.0)
        assert client.wait_for_frames(5, 1.0)
        untracked = client.latest()[1]
        assert client.wait_for_frames(10, 1.0)
        later = client.latest()[1]
        poses.set((0.5, 1.5, -0.5), tracked=True)
        assert _wait_until(lambda: client.latest()[1].tracking_valid, 1.0)
        again = client.latest()[1]
    assert before.tracking_valid and not untracked.tracking_valid and not later.tracking_valid
    assert untracked.position_enu.tolist() == later.position_enu.tolist() == [0.75, -2.0, 1.0]
    assert later.received_monotonic == untracked.received_monotonic
    assert later.frames == untracked.frames and later.frame == untracked.frame
    assert again.position_enu.tolist() == [0.5, 0.5, 1.5] and again.frames > later.frames


def test_bad_packets_are_counted_and_the_receiver_survives():
    with MotiveServer(SERVER, _Poses(), natnet_version=(3, 0), command_port=0, rate_hz=RATE_HZ) as server, \
            NatNetClient(SERVER, local=CLIENT, multicast=False, command_port=server.command_port) as client, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as garbled:
        assert client.wait_for_frames(5, 1.5)
        stranger.bind((STRANGER, 0))
        garbled.bind((SERVER, 0))           # from the server's address: read, and found bad
        bad = [b"", b"\x07", b"\x07\x00\xff\xff", b"\x07\x00\x08\x00\x01\x00\x00\x00\xff\xff\xff\x7f",
               b"\x05\x00\x04\x00\xff\xff\xff\xff"]
        for packet in bad:
            garbled.sendto(packet, client.local_address)
            stranger.sendto(packet, client.local_address)     # from anywhere else: dropped unread
        # The two streams interleave: wait for both counts, not one and then read the other.
        def counted():
            stats = client.stats()
            return (stats.decode_errors, stats.foreign_packets) == (len(bad), len(bad))
        assert _wait_until(counted, 5.0), client.stats()
        assert client.wait_for_frames(10, 1.0) and client.running
        assert client.latest()[1].tracking_valid
        assert server.clients == (client.local_address,)


def test_client_decodes_captured_motive_packets_over_udp():
    fixtures = fixtures_dir()
    single, stream = fixtures / "v3-motive-2.1", fixtures / "v3-motive-2.1-stream"
    frames = [(stream / f"{i:04d}.bin").read_bytes() for i in range(0, 518, 7)]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as motive:
        motive.bind((SERVER, 0))
        motive.settimeout(1.0)
        with NatNetClient(SERVER, local=CLIENT, multicast=False, command_port=motive.getsockname()[1]) as client:
            connect, endpoint = motive.recvfrom(2048)
            assert isinstance(decode_message(connect), ConnectRequest) and endpoint == client.local_address
            motive.sendto((single / "serverinfo_packet_v3.bin").read_bytes(), endpoint)
            request, _ = motive.recvfrom(2048)
            assert request == encode_request(MessageId.REQUEST_MODELDEF)
            motive.sendto((single / "modeldef_packet_v3.bin").read_bytes(), endpoint)
            assert _wait_until(lambda: client.model is not None, 1.0)
            for packet in frames:
                motive.sendto(packet, endpoint)
            assert _wait_until(lambda: client.stats().frames_received == len(frames), 1.0), client.stats()
            pose = client.latest()[2]
    last = decode_message(frames[-1], (3, 0)).rigid_bodies[0]
    position, quaternion = _expected_enu(last.position, last.quaternion, "y")
    assert pose.name == "RaceQuad" and pose.tracking_valid and pose.frames == len(frames)
    assert pose.frame == decode_message(frames[-1], (3, 0)).frame_number
    assert np.array_equal(pose.position_enu, position) and np.array_equal(pose.quaternion_enu, quaternion)
    assert pose.mean_error == last.mean_error
