"""MCAP files of flights (replay --mcap, sim --mcap), read back with the mcap reader: channels, schemas,
message counts per drone against log.csv's rows, triangles against the scene's meshes, flight time as log time."""

import csv
import json
import math
import sys

import numpy as np
import pytest

# a venv made before the viz extra and these test dependencies joined (pip install -e '.[test,viz]', as README
# and CI do) skips this file with that reason, instead of stopping the whole run at collection
for module in ("foxglove", "mcap", "mcap_protobuf"):
    pytest.importorskip(module, reason="needs pip install -e '.[test,viz]'")

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from typer.testing import CliRunner

from pgflow_cli.cli import app
from pgflow_cli.export.metrics import arena_edges, arrow_rotation, flight_metrics, separations
from pgflow_cli.export.mcap import write_mcap
from pgflow_cli.geometry import scene_meshes
from pgflow_cli.logs import read_events, read_log, read_meshes
from pgflow_cli.report import stored_scenario
from pgflow_cli.scenario import standoff
from pgflow_cli.sim import run_sim


@pytest.fixture(scope="module")
def flown(tmp_path_factory, block_and_target_scenario):
    """A simulated flight, its log folder and its MCAP file (written once for the module's tests)."""
    tmp_path = tmp_path_factory.mktemp("mcap")
    run = run_sim(block_and_target_scenario(tmp_path), duration_s=9.0, out_dir=tmp_path / "logs")
    path = tmp_path / "flight.mcap"
    export = write_mcap(run.folder, path)
    return run.folder, path, export, read_mcap(path)


def read_mcap(path):
    """(summary, [(channel topic, schema name, log time ns, decoded message)]); JSON decoded as dicts."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        messages, decoders, factory = [], {}, DecoderFactory()
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                decoded = json.loads(message.data)
            else:
                if schema.id not in decoders:
                    decoders[schema.id] = factory.decoder_for(channel.message_encoding, schema)
                decoded = decoders[schema.id](message.data)
            messages.append((channel.topic, schema.name, message.log_time, decoded))
    return summary, messages


def log_rows(folder):
    with open(folder / "log.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_channels_and_schemas(flown):
    summary, _ = flown[3]
    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    drone = {"pose": "foxglove.PoseInFrame", "markers": "foxglove.SceneUpdate", "path": "foxglove.SceneUpdate",
             "metrics": "pgflow.DroneMetrics"}
    assert topics == {"/scene": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransforms", "/events": "foxglove.Log",
                      **{f"/drones/{name}/{what}": schema for name in ("red", "blue") for what, schema in drone.items()},
                      "/targets/star/pose": "foxglove.PoseInFrame", "/targets/star/markers": "foxglove.SceneUpdate"}
    assert {c.message_encoding for c in summary.channels.values()} == {"protobuf", "json"}


def test_message_counts_per_drone_are_the_log_rows(flown):
    folder, _, export, (summary, _) = flown
    counts = {c.topic: summary.statistics.channel_message_counts[i] for i, c in summary.channels.items()}
    rows = log_rows(folder)
    for name in ("red", "blue"):
        per_drone = sum(row["drone"] == name for row in rows)
        assert per_drone > 100
        assert counts[f"/drones/{name}/pose"] == counts[f"/drones/{name}/markers"] == per_drone
        assert counts[f"/drones/{name}/metrics"] == per_drone
    ticks = len({row["tick"] for row in rows})
    assert counts["/tf"] == counts["/targets/star/pose"] == ticks == export.ticks
    assert counts["/events"] == len(read_events(folder)) == export.events > 0
    assert counts["/scene"] == 1


def test_mesh_triangles_are_the_scenes(flown):
    folder, _, export, (_, messages) = flown
    (scene,) = [m for topic, _, _, m in messages if topic == "/scene"]
    entities = {e.id: e for e in scene.entities}
    assert set(entities) == {"buildings", "grown", "arena"}
    triangles = {key: sum(len(t.points) for t in e.triangles) // 3 for key, e in entities.items()}
    stored = stored_scenario(folder)
    assert triangles["buildings"] == sum(len(m.faces) for m in read_meshes(folder)) > 0
    assert triangles["grown"] == sum(len(m.mesh.faces) for m in scene_meshes(stored, standoff(stored))) > 0
    assert export.grown
    first = entities["buildings"].triangles[0].points[:3]
    mesh = read_meshes(folder)[0]
    assert [[p.x, p.y, p.z] for p in first] == mesh.vertices[mesh.faces[0]].tolist()
    arena = entities["arena"].lines[0].points
    assert len(arena) == 24 and {(p.x, p.y, p.z) for p in arena} == {
        (x, y, z) for x in (-3.0, 3.0) for y in (-3.0, 3.0) for z in (0.0, 2.5)}


def test_log_time_is_flight_time_and_poses_are_the_logs(flown):
    folder, _, _, (_, messages) = flown
    flight = read_log(folder)
    poses = [(ns, m) for topic, _, ns, m in messages if topic == "/drones/blue/pose"]
    assert [ns for ns, _ in poses] == [round(t * 1e9) for t in flight.t]
    k = len(poses) // 2
    ns, pose = poses[k]
    assert pose.timestamp.seconds * 10**9 + pose.timestamp.nanos == ns
    assert [pose.pose.position.x, pose.pose.position.y, pose.pose.position.z] == flight.positions[k, 1].tolist()
    star = [m for topic, _, _, m in messages if topic == "/targets/star/pose"]
    assert [star[k].pose.position.x, star[k].pose.position.y] == flight.goals[k, 1, :2].tolist()


def test_metrics_are_the_logs_numbers(flown):
    folder, _, _, (_, messages) = flown
    flight = read_log(folder)
    metrics = [m for topic, _, _, m in messages if topic == "/drones/red/metrics"]
    k = len(metrics) // 3
    row = metrics[k]
    assert row["t"] == flight.t[k] and row["state"] == "flying"
    assert row["speed_mps"] == pytest.approx(float(np.linalg.norm(flight.velocities[k, 0])), abs=1e-12)
    assert row["goal_distance_m"] == pytest.approx(float(np.linalg.norm(flight.goals[k, 0] - flight.positions[k, 0])))
    assert row["separation_m"] == pytest.approx(float(np.linalg.norm(flight.positions[k, 0] - flight.positions[k, 1])))
    # the block is 0.8 m wide at the origin: red passes 0.3 m off its axis, so clearance stays under 2 m
    clearances = [m["clearance_m"] for m in metrics]
    assert 0 < min(clearances) < 0.5 and max(clearances) < 2.5


def test_events_are_logs_with_levels(flown):
    folder, _, _, (_, messages) = flown
    logs = [(ns, m) for topic, _, ns, m in messages if topic == "/events"]
    events = read_events(folder)
    assert [m.name for _, m in logs] == [e.kind for e in events]
    assert [ns for ns, _ in logs] == [round(e.t * 1e9) for e in events]
    reached = [m for _, m in logs if m.name == "goal_reached"]
    assert reached and reached[0].level == 2 and "red" in reached[0].message   # INFO


def test_metric_geometry_in_closed_form():
    positions = np.array([[[0, 0, 0], [3, 4, 0], [0, 0, 1]]], dtype=float)
    assert separations(positions).tolist() == [[1.0, 5.0, 1.0]]
    assert separations(positions[:, :1]).tolist() == [[math.inf]]
    for d in ([1, 0, 0], [0, 2, 0], [0, 0, -3], [-1, 0, 0], [1, -2, 0.5]):
        x, y, z, w = arrow_rotation(np.array(d, dtype=float))
        q = np.array([x, y, z])
        v = np.array([1.0, 0, 0])
        turned = v + 2 * w * np.cross(q, v) + 2 * np.cross(q, np.cross(q, v))
        assert turned == pytest.approx(np.array(d) / np.linalg.norm(d), abs=1e-12)
    edges = arena_edges(np.array([[0, 0, 0], [1, 2, 3]], dtype=float)).reshape(12, 2, 3)
    assert sorted(np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1).tolist()) == [1.0] * 4 + [2.0] * 4 + [3.0] * 4
    m = flight_metrics(positions, np.ones((1, 3, 3)), np.zeros((1, 3, 3)), positions + [0, 0, 2], np.zeros((1, 3)),
                       None)
    assert m.row(0, 0) == {"speed_mps": math.sqrt(3), "goal_distance_m": 2.0, "clearance_m": None,
                           "separation_m": 1.0, "mocap_age_s": 0.0, "command_mps": 0.0}


def test_replay_and_sim_write_mcap(flown, tmp_path):
    folder = flown[0]
    runner = CliRunner()
    done = runner.invoke(app, ["replay", str(folder), "--mcap", str(tmp_path / "out" / "replayed.mcap")])
    assert done.exit_code == 0, done.output
    assert "replayed.mcap" in done.output
    summary, _ = read_mcap(tmp_path / "out" / "replayed.mcap")
    assert summary.statistics.message_count == flown[3][0].statistics.message_count
    source = tmp_path / "s.yaml"
    source.write_text((folder / "scenario.yaml").read_text())
    done = runner.invoke(app, ["sim", str(source), "--duration", "1", "--out", str(tmp_path / "logs"),
                               "--mcap", str(tmp_path / "sim.mcap")])
    assert done.exit_code == 1, done.output                     # 1 s is too short to finish: the flight failed
    summary, messages = read_mcap(tmp_path / "sim.mcap")
    counts = {c.topic: summary.statistics.channel_message_counts[i] for i, c in summary.channels.items()}
    assert counts["/drones/red/pose"] == 41
    (scene,) = [m for topic, _, _, m in messages if topic == "/scene"]
    assert [e.id for e in scene.entities if e.triangles and e.triangles[0].points] == ["buildings", "grown"]


def test_mcap_option_refuses_a_wrong_suffix_and_a_missing_sdk(flown, tmp_path, monkeypatch):
    folder = flown[0]
    runner = CliRunner()
    done = runner.invoke(app, ["replay", str(folder), "--mcap", str(tmp_path / "flight.txt")])
    assert done.exit_code == 2 and "--mcap" in done.output and ".mcap" in done.output
    monkeypatch.setitem(sys.modules, "foxglove", None)           # as if foxglove-sdk were not installed
    done = runner.invoke(app, ["replay", str(folder), "--mcap", str(tmp_path / "flight.mcap")])
    assert done.exit_code == 2, done.output
    (line,) = done.output.strip().splitlines()
    assert line.startswith(f"--mcap {tmp_path / 'flight.mcap'}: ") and "pgflow-cli[viz]" in line
    assert not (tmp_path / "flight.mcap").exists()
