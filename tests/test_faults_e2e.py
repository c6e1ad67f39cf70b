"""Faults and hostile traffic in a rehearsed flight (issue 13): `pgflow fly` against a virtual arena.

The flights are test_fly_e2e's short variants of the paper's scenario 1 on loopback addresses of this
file's own (127.0.0.24 to .53); the verdicts come from the exit code, the flight log and flight.json.
"""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from pgflow_cli.arena import ArenaFaults, NanPose, VirtualArena
from pgflow_cli.logs import read_events, read_log
from pgflow_cli.loop import State
from pgflow_cli.scenario import load_scenario
from test_fly_e2e import (TAKEOFF_S, fly, free_port, loopback_multicast_works, only_log, replay_exit, short_scenario,
                          state_codes, summary, wait_until)

_next_block = iter(range(24, 54, 5))   # a block of five per call, six calls


def addresses() -> dict[str, str]:
    """Fresh loopback addresses for one test: mocap server, mocap local, two Tellos, a stranger."""
    base = next(_next_block)
    return {"server": f"127.0.0.{base}", "local": f"127.0.0.{base + 1}",
            "red": f"127.0.0.{base + 2}", "blue": f"127.0.0.{base + 3}", "stranger": f"127.0.0.{base + 4}"}


def test_a_nan_pose_for_one_drone_holds_and_lands_only_that_drone(tmp_path):
    ips = addresses()
    path = short_scenario(tmp_path, ips)
    faults = ArenaFaults(nan_poses=(NanPose("red", 1.0),))
    with VirtualArena(load_scenario(path), takeoff_s=TAKEOFF_S, faults=faults) as arena:
        flown = fly(path, tmp_path / "logs")
        assert wait_until(lambda: set(arena.modes().values()) == {"landed"}, 5.0), arena.modes()
    assert flown.returncode == 1, flown.stdout + flown.stderr
    folder = only_log(tmp_path / "logs")
    flight = read_log(folder)
    assert np.isfinite(flight.positions).all() and np.isfinite(flight.commands).all()
    red, blue = state_codes(flight, "red"), state_codes(flight, "blue")
    assert State.HOLDING in red and red[-1] == State.LANDING      # stale, then landed on its own
    assert blue[-1] == State.LANDED and flight.goal_index[-1, 1] == 1   # (a loaded host may hold it on stale mocap)
    kinds = [(e.kind, e.drones) for e in read_events(folder)]
    assert [k for k, drones in kinds if drones == ("red",)][:2] == ["mocap_stale", "mocap_lost"]
    assert not [k for k, _ in kinds if k.startswith(("geofence", "guidance_invalid"))], kinds
    counts = summary(folder)["mocap_packets"]
    assert counts["invalid_samples"] > 0 and counts["foreign_packets"] == 0 and counts["decode_errors"] == 0
    assert replay_exit(folder) == 0


def test_the_nan_pose_flag_parses():
    from pgflow_cli.arena import ArenaError, parse_nan_pose

    assert parse_nan_pose("red@2.5") == NanPose("red", 2.5)
    with pytest.raises(ArenaError, match="--nan-pose 'red:1': expected NAME@SECONDS"):
        parse_nan_pose("red:1")


# ------------------------------------------------------------------- trust only Motive

@pytest.mark.parametrize("multicast", [False, True], ids=["unicast", "multicast"])
def test_frames_from_another_address_never_move_a_body_and_are_counted(multicast):
    from pgflow_cli.natnet import FrameOfData, MotiveServer, NatNetClient, RigidBody, encode_frame_of_data
    from pgflow_cli.natnet.messages import RIGID_BODY_TRACKING_VALID

    ips = addresses()
    if multicast and not loopback_multicast_works(ips):
        pytest.skip("multicast does not reach members on loopback here")
    port = free_port(ips["local"])
    truth = [(1, (0.5, 1.0, -0.25), (0.0, 0.0, 0.0, 1.0), True)]
    with MotiveServer(ips["server"], lambda: truth, command_port=0, rate_hz=100.0, multicast=multicast,
                      data_port=port) as server, \
            NatNetClient(ips["server"], local=ips["local"], multicast=multicast, data_port=port,
                         command_port=server.command_port) as client, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as spoofer:
        assert client.wait_for_frames(5, 5.0)
        # the same body, well formed and tracked, 6 m east, numbered far ahead of the real stream
        forged = encode_frame_of_data(FrameOfData(frame_number=10**6, rigid_bodies=(
            RigidBody(1, (6.5, 1.0, -0.25), (0.0, 0.0, 0.0, 1.0), 0.0, RIGID_BODY_TRACKING_VALID),)),
            server.natnet_version)
        spoofer.bind((ips["stranger"], 0))
        if multicast:
            spoofer.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(ips["stranger"]))
        target = ("239.255.42.99", port) if multicast else client.local_address
        seen_x = []
        for _ in range(60):
            spoofer.sendto(forged, target)
            time.sleep(0.003)
            seen_x.append(float(client.latest()[1].position_enu[0]))
        assert client.wait_for_frames(3, 2.0)
        stats = client.stats()
    assert seen_x and max(seen_x) == 0.5                       # never the forged 6.5 m
    assert stats.foreign_packets == 60 and stats.decode_errors == 0


def test_pgflow_mocap_listens_on_the_routed_address_unless_told_every_interface():
    from typer.testing import CliRunner

    from pgflow_cli.cli import app
    from pgflow_cli.natnet import MotiveServer

    ips = addresses()
    with MotiveServer(ips["server"], lambda: [(1, (0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0), True)], command_port=0,
                      rate_hz=100.0) as server:
        runs = [CliRunner().invoke(app, ["mocap", "--server", ips["server"], "--unicast", "--command-port",
                                         str(server.command_port), "--duration", "0.5", "--json", *local])
                for local in ((), ("--local", "0.0.0.0"))]
    routed, every = runs
    assert routed.exit_code == 0 and every.exit_code == 0, routed.output + every.output
    assert "mocap: listened on 127.0.0.1: " in routed.stderr          # the loopback route, not every interface
    assert "mocap: listened on 0.0.0.0: " in every.stderr              # only when asked by name
    assert "; dropped 0 datagrams from other hosts, 0 undecodable, 0 invalid samples" in routed.stderr


# ------------------------------------------------------------------- floods and jumps

def flood_frame(first_id: int, count: int, version) -> bytes:
    """A tracked FRAMEOFDATA of ``count`` rigid bodies with ids from ``first_id`` (1680 fill a 64 KB datagram)."""
    from pgflow_cli.natnet import FrameOfData, RigidBody, encode_frame_of_data
    from pgflow_cli.natnet.messages import RIGID_BODY_TRACKING_VALID

    bodies = tuple(RigidBody(first_id + k, (0.1 * k, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0, RIGID_BODY_TRACKING_VALID)
                   for k in range(count))
    return encode_frame_of_data(FrameOfData(frame_number=first_id, rigid_bodies=bodies), version)


@pytest.mark.parametrize("asked", [True, False], ids=["scenario-bodies", "any-bodies"])
def test_a_flood_of_new_rigid_bodies_grows_no_table(asked):
    from pgflow_cli.natnet import MotiveServer, NatNetClient
    from pgflow_cli.natnet.client import MAX_BODIES

    ips = addresses()
    truth = [(1, (0.5, 1.0, -0.25), (0.0, 0.0, 0.0, 1.0), True)]
    with MotiveServer(ips["server"], lambda: truth, command_port=0, rate_hz=100.0) as server, \
            NatNetClient(ips["server"], local=ips["local"], multicast=False, command_port=server.command_port,
                         rigid_bodies={1} if asked else None) as client, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as flood:
        assert client.wait_for_frames(5, 5.0)
        flood.bind((ips["server"], 0))          # from the server's own address: past the source check
        for k in range(40):
            flood.sendto(flood_frame(1000 + 1700 * k, 1680, server.natnet_version), client.local_address)
        assert client.wait_for_frames(5, 3.0)
        time.sleep(0.2)
        latest, stats = client.latest(), client.stats()
    assert set(latest) == {1} if asked else len(latest) <= MAX_BODIES
    assert latest[1].position_enu[0] == 0.5 and latest[1].tracking_valid
    # every flooded body was read and left out, or its whole frame was superseded unread by a newer one
    assert stats.ignored_bodies + 1680 * stats.superseded_frames >= 40 * 1680 - MAX_BODIES
    assert stats.ignored_bodies > 0 and stats.decode_errors == 0
