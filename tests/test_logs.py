"""Log folders: exact round trips, byte determinism, damaged files, sidecars."""

import hashlib
import json
from datetime import datetime, timezone

import numpy as np
import pytest
import yaml

from pgflow_cli import __version__
from pgflow_cli.logs import (LOG_COLUMNS, SCHEMA_VERSION, LogError, LogWriter, MeshRecord, new_log_dir, read_events,
                             read_log, read_meshes, start_log)
from pgflow_cli.loop import Event, State, TickRecord
from pgflow_cli.missions import MissionConfig
from pgflow_cli.scenario import Scenario

NAMES = ("red", "blue")
WHEN = datetime(2026, 3, 4, 5, 6, 7, tzinfo=timezone.utc)


def scenario(tmp_path, mesh_file=None):
    buildings = []
    if mesh_file is not None:
        buildings = [{"name": "scan", "shape": "mesh", "file": mesh_file, "center": [0, 0, 0]}]
    return Scenario.model_validate({
        "name": "logtest", "arena": {"bounds": [[-3, -3, 0], [3, 3, 2.5]]},
        "buildings": buildings,
        "drones": [{"name": "red", "start": [-2, 0, 1], "goals": [[2, 0, 1], [-2, 0, 1]]},
                   {"name": "blue", "start": [2, 1, 1], "follow": "star", "radius": 0.2}],
        "targets": [{"name": "star", "kind": "waypoints", "points": [[0, 0, 1]], "speed": 0.2}],
        "base_dir": tmp_path})


def records(count, seed=0):
    rng = np.random.default_rng(seed)
    tricky = np.array([0.1 + 0.2, 1e-300, -0.0, 1 / 3, 2.5e17, -7.000000000000001])
    out = []
    for k in range(count):
        values = rng.normal(size=(4, 2, 3)) * 10.0 ** rng.integers(-6, 3)
        values.flat[:len(tricky)] = tricky
        out.append(TickRecord(k, k / 40.0, values[0], values[1], np.array([0.0, k * 1e-3]), values[2], values[3],
                              np.array([k // 10, 0]), np.array([State.FLYING, State.FOLLOWING], dtype=np.int8),
                              loop_s=1e-3, guidance_s=5e-4, late_s=0.0))
    return out


@pytest.fixture
def folder(tmp_path):
    writer = start_log(tmp_path / "logs", scenario(tmp_path), meshes=(), mission=MissionConfig(), seed=3,
                       source="sim", command_line="pgflow sim x.yaml", now=WHEN)
    with writer:
        for record in records(50):
            writer.write_tick(record)
        writer.write_events([Event(0.5, 20, "goal_reached", ("red",), "goal 1/2"),
                             Event(0.75, 30, "collision_drone", ("red", "blue"), "0.2, or so")])
    return writer.folder


def test_floats_round_trip_exactly(folder):
    flight = read_log(folder / "log.csv")
    expected = records(50)
    assert flight.warnings == ()
    assert flight.tick.tolist() == list(range(50))
    np.testing.assert_array_equal(flight.t, [r.t for r in expected])
    for field in ("positions", "velocities", "commands", "goals", "ages", "goal_index", "states"):
        np.testing.assert_array_equal(getattr(flight, field), np.array([getattr(r, field) for r in expected]))
    assert np.signbit(flight.positions.flat[2])          # -0.0 survives
    assert flight.setup.names == NAMES and flight.setup.radii.tolist() == [0.15, 0.2]
    assert flight.setup.goals == (((2.0, 0.0, 1.0), (-2.0, 0.0, 1.0)), ())
    assert flight.setup.follow == (None, "star") and flight.setup.rate_hz == 40.0


def test_rows_are_byte_deterministic(tmp_path):
    texts = []
    for run in ("a", "b"):
        (tmp_path / run).mkdir()
        with LogWriter(tmp_path / run, NAMES) as writer:
            for record in records(30, seed=9):
                writer.write_tick(record)
        texts.append((tmp_path / run / "log.csv").read_bytes())
    assert texts[0] == texts[1]
    header, red, blue = texts[0].decode().splitlines()[:3]
    assert header == ",".join(LOG_COLUMNS)
    assert red.startswith("0,0.0,red,0.30000000000000004,1e-300,-0.0,")
    assert blue.startswith("0,0.0,blue,0.3333333333333333,2.5e+17,-7.000000000000001,")


def test_a_log_cut_mid_line_keeps_the_complete_ticks(folder):
    path = folder / "log.csv"
    data = path.read_bytes()
    lines = data.split(b"\n")
    # cut inside the second row of tick 40 (header + 80 rows + 1 row + part of a row)
    cut = len(b"\n".join(lines[:82])) + 1 + 17
    path.write_bytes(data[:cut])
    flight = read_log(path)
    assert flight.tick.tolist() == list(range(40))
    assert any("cut short" in w for w in flight.warnings)
    assert any("incomplete" in w and "tick 40" in w for w in flight.warnings)
    np.testing.assert_array_equal(flight.positions, np.array([r.positions for r in records(50)[:40]]))


def test_garbage_rows_are_skipped_and_named(folder):
    path = folder / "log.csv"
    lines = path.read_text().splitlines()
    lines[5] = "garbage, not a row"                          # tick 2
    lines[9] = lines[9].replace("red", "nobody")             # tick 4
    lines[20] = ",".join(["9", "0.225", "blue", "nan", *lines[20].split(",")[4:]])   # tick 9
    lines.insert(30, "\x00\x00\x00\x00")
    lines.insert(31, '"an open quote that never closes')
    path.write_text("\n".join(lines) + "\n")
    flight = read_log(path)
    dropped = {2, 4, 9}
    assert flight.tick.tolist() == [k for k in range(50) if k not in dropped]
    skipped = next(w for w in flight.warnings if "unreadable" in w)
    assert "skipped 5 unreadable row(s) (line 6, 10, 21, 31, 32)" in skipped


def test_a_missing_or_foreign_file_is_an_error(tmp_path, folder):
    with pytest.raises(LogError, match="no such log file"):
        read_log(tmp_path / "nowhere" / "log.csv")
    (folder / "log.csv").write_text("a,b,c\n1,2,3\n")
    with pytest.raises(LogError, match="not a pgflow log"):
        read_log(folder)
    (folder / "meta.json").write_text("{")
    with pytest.raises(LogError, match="meta.json: not valid JSON"):
        read_log(folder)


def test_log_folder_names_are_unique(tmp_path):
    folders = [new_log_dir(tmp_path, "paper-s1", WHEN) for _ in range(3)]
    assert [f.name for f in folders] == ["20260304T050607Z-paper-s1", "20260304T050607Z-paper-s1-2",
                                         "20260304T050607Z-paper-s1-3"]
    assert all(f.is_dir() for f in folders)


def test_sidecars_make_the_folder_self_contained(tmp_path):
    import trimesh

    (tmp_path / "meshes").mkdir()
    tower = trimesh.creation.box(extents=(1, 1, 2))
    tower.export(tmp_path / "meshes" / "tower.STL")
    original = scenario(tmp_path, mesh_file="meshes/tower.STL")
    record = MeshRecord("scan", tower.vertices, tower.faces)
    writer = start_log(tmp_path / "logs", original, meshes=(record,), mission=MissionConfig(hover_s=2.0), seed=11,
                       source="sim", command_line="pgflow sim s.yaml --seed 11", now=WHEN,
                       extra={"duration_s": 30.0})
    writer.close()
    folder = writer.folder
    copy = folder / "meshes" / "scan.stl"
    assert copy.read_bytes() == (tmp_path / "meshes" / "tower.STL").read_bytes()
    stored = yaml.safe_load((folder / "scenario.yaml").read_text())
    assert stored["buildings"][0]["file"] == "meshes/scan.stl"
    assert Scenario.model_validate({**stored, "base_dir": folder}) == original.model_copy(
        update={"base_dir": folder, "buildings": (original.buildings[0].model_copy(update={"file": "meshes/scan.stl"}),)})
    meta = json.loads((folder / "meta.json").read_text())
    digest = hashlib.sha256((folder / "scenario.yaml").read_bytes() + copy.read_bytes()).hexdigest()
    assert meta["scenario_sha256"] == digest
    assert (meta["schema_version"], meta["pgflow_version"], meta["seed"], meta["rate_hz"]) == \
        (SCHEMA_VERSION, __version__, 11, 40.0)
    assert meta["frame"] == "ENU metres, z up" and meta["start_utc"] == "2026-03-04T05:06:07Z"
    assert meta["command_line"] == "pgflow sim s.yaml --seed 11" and meta["duration_s"] == 30.0
    assert meta["mission"]["hover_s"] == 2.0
    (stored_mesh,) = read_meshes(folder)
    assert stored_mesh.name == "scan" and stored_mesh.mesh.volume == pytest.approx(2.0)
    np.testing.assert_array_equal(stored_mesh.vertices, tower.vertices)


def test_events_round_trip_and_tolerate_a_cut(folder):
    events = read_events(folder)
    assert events == (Event(0.5, 20, "goal_reached", ("red",), "goal 1/2"),
                      Event(0.75, 30, "collision_drone", ("red", "blue"), "0.2, or so"))
    path = folder / "events.csv"
    path.write_bytes(path.read_bytes()[:-5])
    assert read_events(folder) == events[:1]
