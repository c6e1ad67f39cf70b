"""`pgflow mocap` against our Motive-like server over real UDP on 127.0.0.14x.

Every server is started and closed by its test; the NatNet client is the command's own.
Positions cross the wire as float32 and the Y-up -> ENU map only permutes and negates,
so the ENU values printed are exactly the float32 values, permuted.
"""

from __future__ import annotations

import json
import math
import socket
import numpy as np
import pytest
from typer.testing import CliRunner

from pgflow_cli.cli import app
from pgflow_cli.natnet import MotiveServer

runner = CliRunner()
SERVER, CLIENT = "127.0.0.141", "127.0.0.142"
RED_MOTIVE = (0.75, 1.0, 2.0)                 # Motive Y-up: 1 m up, 2 m south
RED_YAW = math.radians(30.0)                  # about Motive's up axis (y)
RED_Q_MOTIVE = (0.0, math.sin(RED_YAW / 2), 0.0, math.cos(RED_YAW / 2))
BLUE_MOTIVE = (-1.5, 0.3, -0.25)


def f32(values) -> list[float]:
    return np.asarray(values, dtype=np.float32).astype(float).tolist()


def poses():
    return [(1, RED_MOTIVE, RED_Q_MOTIVE, True), (2, BLUE_MOTIVE, (0.0, 0.0, 0.0, 1.0), True),
            (3, (9.0, 9.0, 9.0), (0.0, 0.0, 0.0, 1.0), False)]


def run_mocap(*args: str):
    return runner.invoke(app, ["mocap", *args])


def test_json_lists_ids_names_and_enu_positions():
    with MotiveServer(SERVER, poses, rigid_bodies={1: "red", 2: "blue", 3: "ghost"}, natnet_version=(4, 1),
                      command_port=0, rate_hz=120.0) as server:
        result = run_mocap("--server", SERVER, "--local", CLIENT, "--unicast", "--command-port",
                           str(server.command_port), "--duration", "1.0", "--json")
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    assert [(r["id"], r["name"], r["tracked"]) for r in rows] == [(1, "red", True), (2, "blue", True),
                                                                  (3, "ghost", False)]
    red, blue, ghost = rows
    x, y, z = f32(RED_MOTIVE)
    assert red["position"] == [x, -z, y] == [0.75, -2.0, 1.0]
    qx, qy, qz, qw = f32(RED_Q_MOTIVE)
    assert red["quaternion"] == [qx, -qz, qy, qw]
    # a yaw of 30 degrees about Motive's up axis is a yaw of 30 degrees about ENU z
    assert math.isclose(2 * math.atan2(red["quaternion"][2], red["quaternion"][3]), RED_YAW, abs_tol=1e-6)
    bx, by, bz = f32(BLUE_MOTIVE)
    assert blue["position"] == [bx, -bz, by]
    assert ghost["position"] is None and ghost["quaternion"] is None and ghost["frames"] == 0
    # 1 s of a 120 Hz stream, less the start-up (CONNECT, SERVERINFO): every frame sent is counted once (on
    # loopback none is lost), and the rate is in frames per second; a loaded host makes the server skip frames,
    # so the bounds do not assume the full 120 Hz (tests/test_natnet_net.py checks the rate against what was sent)
    assert 0.9 * server.frames_sent - 2 <= red["frames"] <= server.frames_sent and red["frames"] >= 30
    assert 30 <= red["rate_hz"] <= 150
    assert set(red) == {"id", "name", "frames", "rate_hz", "tracked", "position", "quaternion"}


def test_up_axis_z_takes_motive_axes_and_the_scenario_gives_settings(tmp_path):
    path = tmp_path / "s.yaml"
    with MotiveServer(SERVER, poses, rigid_bodies={1: "red-motive"}, natnet_version=(3, 0), command_port=0,
                      rate_hz=100.0) as server:
        path.write_text(f"""
name: mocap-settings
arena:
  bounds: [[-4, -4, 0], [4, 4, 3]]
  mocap: {{server: {SERVER}, local: {CLIENT}, multicast: false, command_port: {server.command_port}, up_axis: z}}
drones:
  - {{name: red, start: [0.75, 1, 1], goals: [[1, 1, 1]], rigid_body: 1}}
  - {{name: blue, start: [-1, 1, 1], goals: [[1, -1, 1]], rigid_body: 2}}
  - {{name: lost, start: [-1, -1, 1], goals: [[1, -1, 1]], rigid_body: 7}}
""")
        result = run_mocap(str(path), "--duration", "0.8", "--json")
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    by_id = {r["id"]: r for r in rows}
    assert by_id[1]["position"] == f32(RED_MOTIVE) and by_id[1]["quaternion"] == f32(RED_Q_MOTIVE)
    # Motive's names (MODELDEF) first, else the scenario drone flying that rigid body
    assert [(r["id"], r["name"]) for r in rows] == [(1, "red-motive"), (2, "blue"), (3, "")]
    assert "warning: lost's rigid body 7 is not streamed" in result.stderr


def test_table_without_json():
    with MotiveServer(SERVER, poses, rigid_bodies={1: "red", 2: "blue", 3: "ghost"}, command_port=0,
                      rate_hz=120.0) as server:
        result = run_mocap("--server", SERVER, "--local", CLIENT, "--unicast", "--command-port",
                           str(server.command_port), "--duration", "0.6")
    assert result.exit_code == 0, result.output
    lines = {line.split()[0]: line for line in result.stdout.splitlines()
             if len(line.split()) > 2 and line.split()[0].isdigit()}
    assert "0.750" in lines["1"] and "-2.000" in lines["1"] and "30.0" in lines["1"]


def test_no_server_is_one_line_and_exit_2():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind((SERVER, 0))
        port = probe.getsockname()[1]           # nobody listens here once the probe closes
    result = run_mocap("--server", SERVER, "--local", CLIENT, "--unicast", "--command-port", str(port),
                       "--duration", "0.5", "--json")
    assert result.exit_code == 2
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"mocap: {SERVER}:{port} (unicast): no answer and no frames")


@pytest.mark.parametrize("args, message", [
    ((), "mocap: give --server IP, or a SCENARIO with an arena.mocap block"),
    (("--server", "10.0.0.300"), "mocap: --server: "),
    (("--server", SERVER, "--up-axis", "x"), "mocap: --up-axis: "),
])
def test_bad_input_exits_2(args, message):
    result = run_mocap(*args, "--duration", "0.1")
    assert result.exit_code == 2
    assert result.stderr.startswith(message) and result.stderr.count("\n") == 1, result.stderr


def test_multicast_on_loopback():
    """Motive's default group, on a data port of its own (so no other stream reaches it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind((CLIENT, 0))
        data_port = probe.getsockname()[1]
    try:
        server = MotiveServer(SERVER, poses, rigid_bodies={1: "red"}, command_port=0, rate_hz=120.0,
                              multicast=True, data_port=data_port)
    except OSError as exc:
        pytest.skip(f"multicast on loopback not available: {exc}")
    with server:
        result = run_mocap("--server", SERVER, "--local", CLIENT, "--multicast", "--command-port",
                           str(server.command_port), "--data-port", str(data_port), "--duration", "0.8", "--json")
    if result.exit_code == 2 and "no answer" not in result.stderr:
        pytest.skip(f"multicast on loopback does not deliver here: {result.stderr.strip()}")
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    assert rows[0]["id"] == 1 and rows[0]["position"] == [0.75, -2.0, 1.0]


def test_mocap_help_lists_the_documented_options():
    result = runner.invoke(app, ["mocap", "--help"])
    for option in ("--server", "--local", "--multicast", "--unicast", "--up-axis", "--duration", "--json"):
        assert option in result.stdout


def test_virtual_arena_streams_its_fake_tellos_as_motive_would(tmp_path):
    """`pgflow arena`'s mocap: each fake Tello, landed below its start, read back in ENU by `pgflow mocap`."""
    from pgflow_cli.arena import VirtualArena
    from pgflow_cli.scenario import load_scenario

    path = tmp_path / "arena.yaml"
    path.write_text(f"""
name: arena-mocap
arena:
  bounds: [[-3, -3, 0], [3, 3, 2.5]]
  mocap: {{server: {SERVER}, local: {CLIENT}, multicast: false, up_axis: y}}
drones:
  - {{name: red, start: [-1.5, 1.25, 1], goals: [[1, 1, 1]], tello: {{ip: 127.0.0.143}}, rigid_body: 4}}
  - {{name: blue, start: [2, -0.5, 1], goals: [[-1, -1, 1]], tello: {{ip: 127.0.0.144}}, rigid_body: 9}}
""")
    with VirtualArena(load_scenario(path), natnet_version=(4, 1), yaw_deg=120.0):
        result = run_mocap(str(path), "--duration", "0.8", "--json")
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    assert [(r["id"], r["name"], r["tracked"]) for r in rows] == [(4, "red", True), (9, "blue", True)]
    assert rows[0]["position"] == [-1.5, 1.25, 0.0] and rows[1]["position"] == [2.0, -0.5, 0.0]
    for row in rows:
        qx, qy, qz, qw = row["quaternion"]
        assert qx == qy == 0.0
        assert math.isclose(math.degrees(2 * math.atan2(qz, qw)), 120.0, abs_tol=1e-4)
