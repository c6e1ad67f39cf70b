"""The live view (--view): a Foxglove WebSocket server on 127.0.0.1 (ephemeral ports only, see
tests/test_suite_setup.py) streaming the channels of an MCAP file while a flight runs; a client on loopback
receives every advertised channel; the loop never waits for the viewer."""

import json
import os
import re
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

# a venv made before the viz extra joined skips this file, naming the install command (see test_export.py)
for module in ("foxglove", "websockets"):
    pytest.importorskip(module, reason="needs pip install -e '.[test,viz]'")

from typer.testing import CliRunner
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from pgflow_cli.cli import app
from pgflow_cli.export.live import QUEUE_TICKS, LiveView
from pgflow_cli.geometry import scene_meshes
from pgflow_cli.loop import Event, TickRecord
from pgflow_cli.scenario import standoff
from pgflow_cli.sim import run_sim

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01   # the protocol's binary opcode of a message on a subscription


def receive(url: str, deadline_s: float = 20.0):
    """Connect, subscribe to every advertised channel, return ({topic: channel}, {topic: [(log time, payload)]})
    once each channel has a message (or the deadline passes)."""
    channels, received, by_subscription = {}, {}, {}
    with connect(url, subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
        end = time.monotonic() + deadline_s
        while time.monotonic() < end:
            try:
                frame = ws.recv(timeout=max(0.05, end - time.monotonic()))
            except (TimeoutError, ConnectionClosed):     # a replay closes its server once it has streamed the log
                break
            if isinstance(frame, str):
                message = json.loads(frame)
                if message.get("op") == "advertise":
                    fresh = [c for c in message["channels"] if c["topic"] not in channels]
                    for c in fresh:
                        channels[c["topic"]] = c
                        by_subscription[c["id"]] = c["topic"]
                    if fresh:
                        ws.send(json.dumps({"op": "subscribe",
                                            "subscriptions": [{"id": c["id"], "channelId": c["id"]} for c in fresh]}))
                continue
            if frame[0] == MESSAGE_DATA:
                subscription, log_time = struct.unpack_from("<IQ", frame, 1)
                received.setdefault(by_subscription[subscription], []).append((log_time, frame[13:]))
                if channels and set(received) == set(channels):
                    break
    return channels, received


EXPECTED = {"/scene", "/tf", "/events", "/targets/star/pose", "/targets/star/markers",
            *(f"/drones/{name}/{what}" for name in ("red", "blue") for what in ("pose", "markers", "path", "metrics"))}


def test_a_client_receives_every_channel_while_sim_flies(tmp_path, block_and_target_scenario):
    plan = block_and_target_scenario(tmp_path)
    meshes = scene_meshes(plan)
    view = LiveView.from_scenario(plan, [m.mesh for m in meshes],
                                  [m.mesh for m in scene_meshes(plan, standoff(plan))], port=0)
    done = {}
    with view:
        assert view.url.startswith("ws://127.0.0.1:") and view.port > 0
        flight = threading.Thread(target=lambda: done.setdefault("run", run_sim(
            plan, meshes, duration_s=4.0, out_dir=tmp_path / "logs", realtime=True, view=view)))
        flight.start()
        channels, received = receive(view.url)
        flight.join(timeout=30)
    assert set(channels) == EXPECTED
    assert {topic: c["schemaName"] for topic, c in channels.items() if topic.startswith("/drones/red")} == {
        "/drones/red/pose": "foxglove.PoseInFrame", "/drones/red/markers": "foxglove.SceneUpdate",
        "/drones/red/path": "foxglove.SceneUpdate", "/drones/red/metrics": "pgflow.DroneMetrics"}
    assert {topic for topic, messages in received.items() if messages} == EXPECTED
    log_time, payload = received["/drones/red/metrics"][-1]
    metrics = json.loads(payload)
    assert metrics["t"] * 1e9 == pytest.approx(log_time, abs=1) and metrics["state"] in ("flying", "hovering")
    assert done["run"].result.ticks > 100 and view.dropped == 0


def test_the_loop_never_waits_for_a_viewer_that_does_not_keep_up():
    view = LiveView(["red"], [0.1], [None], [], [], np.array([[0, 0, 0], [1, 1, 1]], dtype=float), port=0)
    # never started: no thread takes anything off the queue, as if the viewer were stuck
    ticks = QUEUE_TICKS + 250
    for k in range(ticks):
        view.write_tick(TickRecord(k, k / 40, np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1), np.zeros((1, 3)),
                                   np.zeros((1, 3)), np.zeros(1, dtype=int), np.zeros(1, dtype=np.int8), 0, 0, 0))
        view.write_events([Event(k / 40, k, "overrun", (), "")])
    assert view.dropped == 250 and view.pending() == (QUEUE_TICKS, ticks)   # every event kept


def test_replay_view_streams_a_log_once_a_viewer_subscribes(tmp_path, block_and_target_scenario):
    plan = block_and_target_scenario(tmp_path)
    run = run_sim(plan, duration_s=4.0, out_dir=tmp_path / "logs")   # blue is done at 3.4 s: an event
    process = subprocess.Popen([sys.executable, "-m", "pgflow_cli", "replay", str(run.folder), "--view",
                                "--view-port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        url = None
        for line in process.stdout:
            if (found := re.search(r"live view: (ws://127\.0\.0\.1:\d+)", line)):
                url = found.group(1)
                break
        assert url is not None, process.stderr.read()
        channels, received = receive(url)
        assert set(channels) == EXPECTED
        assert set(received) == EXPECTED, sorted(EXPECTED - set(received))
        out, err = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 0, err
    assert "161 ticks streamed" in out


def test_view_without_the_extra_or_on_a_taken_port_is_one_line(tmp_path, monkeypatch, block_and_target_scenario):
    import socket

    plan = block_and_target_scenario(tmp_path)
    run = run_sim(plan, duration_s=0.5, out_dir=tmp_path / "logs")
    runner = CliRunner()
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = runner.invoke(app, ["replay", str(run.folder), "--view", "--view-port", str(port)])
    assert done.exit_code == 2, done.output
    assert done.output.strip().splitlines()[-1].startswith(f"--view-port {port}: cannot serve the live view")
    monkeypatch.setitem(sys.modules, "foxglove", None)
    source = Path(tmp_path / "s.yaml")
    source.write_text((run.folder / "scenario.yaml").read_text())
    for command in (["sim", str(source)], ["replay", str(run.folder)], ["fly", str(source)]):
        done = runner.invoke(app, [*command, "--view"])
        assert done.exit_code == 2, done.output
        (line,) = done.output.strip().splitlines()
        assert line.startswith("--view: the live view needs the Foxglove SDK") and "pgflow-cli[viz]" in line
