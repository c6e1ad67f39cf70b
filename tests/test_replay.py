"""Flight reports, plots and animations from a log folder; the replay command on damaged logs."""

from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from pgflow_cli.cli import app
from pgflow_cli.geometry import box
from pgflow_cli.logs import MeshRecord, read_events, read_log, read_meshes, start_log
from pgflow_cli.loop import State, TickRecord
from pgflow_cli.missions import MissionConfig
from pgflow_cli.plots import ANIMATION_FPS, animate_flight, plot_flight
from pgflow_cli.report import flight_report, stored_scenario
from pgflow_cli.scenario import Scenario
from pgflow_cli.sim import run_sim

RATE = 40.0


def scene(tmp_path, drones):
    return Scenario.model_validate({
        "name": "replaytest", "arena": {"bounds": [[-4, -4, 0], [4, 4, 3]]},
        "buildings": [{"name": "block", "shape": "box", "size": [1, 1, 2], "center": [0, 0, 0]}],
        "drones": drones, "base_dir": tmp_path})


def block_mesh():
    mesh = box((1.0, 1.0, 2.0), panel_size=0.5)    # standing on z = 0 at the origin, like the scenario's block
    return MeshRecord("block", np.asarray(mesh.vertices), np.asarray(mesh.faces))


@pytest.fixture
def analytic_log(tmp_path):
    """A log written from closed-form paths, so the report's numbers are known exactly.

    red and blue fly 6 m straight past the 1 x 1 x 2 m block (0.5 m clear of its sides) in
    opposite directions, 2 m apart when they pass, then land; green dips below the ground twice
    and once leaves the arena.
    """
    scenario = scene(tmp_path, [
        {"name": "red", "start": [-3, 1, 1], "goals": [[3, 1, 1]]},
        {"name": "blue", "start": [3, -1, 1], "goals": [[-3, -1, 1]]},
        {"name": "green", "start": [-3, -3, 1], "goals": [[3, -3, 1], [0, 0, 2.5]], "radius": 0.1}])
    writer = start_log(tmp_path / "logs", scenario, meshes=(block_mesh(),), mission=MissionConfig(), seed=0,
                       source="sim", command_line="test", now=datetime(2026, 1, 1, tzinfo=timezone.utc))
    ticks = 601                                            # 15 s
    t = np.arange(ticks) / RATE
    fly = np.minimum(t, 12.0)
    red = np.stack([-3 + 0.5 * fly, np.full(ticks, 1.0), np.ones(ticks)], axis=1)
    red[t > 12.0, 2] = np.maximum(1.0 - 0.4 * (t[t > 12.0] - 12.0), 0.0)
    blue = red * [-1, -1, 1]
    green = np.stack([-3 + 0.5 * fly, np.full(ticks, -3.0), np.ones(ticks)], axis=1)
    green[(t >= 2.0) & (t < 2.5), 2] = -0.05
    green[(t >= 4.0) & (t < 4.25), 2] = -0.05
    green[(t >= 6.0) & (t < 7.0), 1] = -4.5
    positions = np.stack([red, blue, green], axis=1)
    landed = np.maximum(red[:, 2], 0.0) <= 0.1
    first_landed = int(np.argmax(landed))
    with writer:
        for k in range(ticks):
            state = State.LANDED if landed[k] else (State.LANDING if t[k] > 12.0 else State.FLYING)
            states = np.array([state, state, State.FLYING], dtype=np.int8)
            goal_index = np.array([int(t[k] >= 12.0)] * 2 + [int(t[k] >= 12.0)])
            writer.write_tick(TickRecord(k, t[k], positions[k], np.zeros((3, 3)), np.zeros(3), np.zeros((3, 3)),
                                         positions[-1], goal_index, states, 0.0, 0.0, 0.0))
    return writer.folder, t[first_landed]


def test_report_numbers_from_closed_form_paths(analytic_log):
    folder, landed_at = analytic_log
    flight = read_log(folder / "log.csv")
    report = flight_report(flight, read_meshes(folder))
    red, blue, green = report.drones
    assert report.ticks == 601 and report.t_end_s == 15.0 and not report.success
    assert (red.goals_reached, red.goals_total, red.finished, red.finish_time_s) == (1, 1, True, landed_at)
    assert red.path_length_m == pytest.approx(6.0 + 1.0, abs=1e-9)          # 6 m along, 1 m down
    assert red.min_separation_m == pytest.approx(2.0, abs=1e-12) and red.nearest == "blue"
    assert red.min_clearance_m == pytest.approx(0.5, abs=1e-9)
    assert (red.collisions, red.breaches) == (0, 0) and (blue.collisions, blue.breaches) == (0, 0)
    assert blue.nearest == "red" and blue.min_separation_m == red.min_separation_m
    assert (green.goals_reached, green.goals_total, green.finished) == (1, 2, False)
    assert (green.collisions, green.breaches) == (2, 3)     # two dips; out of bounds on y and twice below z = 0
    # to blue, 2 m apart on y; at t = 6 s green is off to y = -4.5, so the closest is one tick before
    assert green.min_separation_m == pytest.approx(np.hypot(2 * 0.5 / RATE, 2.0), abs=1e-12)


def test_plot_and_gif_are_written(analytic_log, tmp_path):
    folder, _ = analytic_log
    flight = read_log(folder)
    meshes = read_meshes(folder)
    scenario = stored_scenario(folder)
    png = plot_flight(flight, meshes, scenario, tmp_path / "paths.png")
    with Image.open(png) as image:
        assert image.format == "PNG" and image.size[0] > 600 and image.size[1] > 300
        colours = np.asarray(image.convert("RGB")).reshape(-1, 3)
    # the paths are drawn in the drones' colours: some pure-ish red pixels exist
    assert np.sum((colours[:, 0] > 200) & (colours[:, 1] < 60) & (colours[:, 2] < 60)) > 100
    # the first 5 s (200 ticks) are enough to check the frames
    path = folder / "log.csv"
    path.write_text("".join(path.read_text().splitlines(keepends=True)[:1 + 3 * 200]))
    gif = animate_flight(read_log(folder), meshes, scenario, tmp_path / "flight.gif")
    with Image.open(gif) as image:
        assert image.format == "GIF"
        assert image.n_frames == len(range(0, 200, round(RATE / ANIMATION_FPS)))
    with pytest.raises(ValueError, match=r"\.gif or an \.mp4"):
        animate_flight(flight, meshes, scenario, tmp_path / "flight.avi")


def test_replay_command_on_a_cut_log_warns_and_exits_0(analytic_log):
    folder, _ = analytic_log
    path = folder / "log.csv"
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2 + 7])
    result = CliRunner().invoke(app, ["replay", str(path)])
    assert result.exit_code == 0, result.output
    assert "warning: log.csv: line" in result.stderr and "cut short" in result.stderr
    assert "flight report" in result.stdout and "red" in result.stdout


def test_replay_command_on_a_missing_file_exits_2(tmp_path):
    result = CliRunner().invoke(app, ["replay", str(tmp_path / "logs" / "nothing" / "log.csv")])
    assert result.exit_code == 2
    assert result.stderr.strip().endswith("no such log file") and len(result.stderr.strip().splitlines()) == 1


class StraightLine:
    """Straight at the goal, no avoidance: the guidance a collision test needs."""

    def commands(self, positions, goals):
        offset = goals - positions
        distance = np.linalg.norm(offset, axis=1, keepdims=True)
        return offset / np.maximum(distance, 1e-12) * 0.5 * np.minimum(1.0, distance / 0.5)


def test_flying_into_a_building_is_a_failed_flight_with_the_event_logged(tmp_path):
    scenario = scene(tmp_path, [{"name": "red", "start": [-3, 0, 1], "goals": [[3, 0, 1]]},
                                {"name": "blue", "start": [-3, 2, 1], "goals": [[3, 2, 1]]}])
    meshes = (block_mesh(),)
    run = run_sim(scenario, meshes, out_dir=tmp_path / "logs", duration_s=20.0, guidance=StraightLine())
    events = read_events(run.folder)
    hits = [e for e in events if e.kind == "collision_building"]
    assert [e.drones for e in hits] == [("red",)]
    # the straight line meets the block's face (x = -0.5) at the drone radius 0.15
    flight = read_log(run.folder)
    x_at_hit = flight.positions[hits[0].tick, 0, 0]
    assert -0.65 <= x_at_hit < -0.65 + 0.5 / RATE
    report = flight_report(flight, read_meshes(run.folder))
    assert not report.success
    assert report.drones[0].collisions == 1 and report.drones[0].min_clearance_m < 0
    assert report.drones[1].collisions == 0 and report.drones[1].finished


def test_mp4_needs_ffmpeg(analytic_log, tmp_path):
    import shutil

    folder, _ = analytic_log
    path = folder / "log.csv"
    path.write_text("".join(path.read_text().splitlines(keepends=True)[:1 + 3 * 40]))   # one second
    flight, meshes = read_log(folder), read_meshes(folder)
    if shutil.which("ffmpeg") is None:
        with pytest.raises(ValueError, match="MP4 needs ffmpeg, which is not installed; write a .gif instead"):
            animate_flight(flight, meshes, None, tmp_path / "flight.mp4")
    else:
        out = animate_flight(flight, meshes, None, tmp_path / "flight.mp4")
        assert out.read_bytes()[4:8] == b"ftyp"


def test_replay_of_a_scenario_file_says_it_is_not_a_log():
    scenario = Path(__file__).resolve().parents[1] / "scenarios" / "ring.yaml"
    result = CliRunner().invoke(app, ["replay", str(scenario)])
    assert result.exit_code == 2
    assert result.stderr == f"{scenario}: not a log.csv or a log folder (no meta.json beside it)\n"
    result = CliRunner().invoke(app, ["replay", str(scenario.parent)])
    assert result.exit_code == 2
    assert result.stderr == f"{scenario.parent}: not a log.csv or a log folder (no log.csv in it)\n"


def test_replay_check_exits_1_for_a_failed_flight_and_0_for_a_clean_one(analytic_log, tmp_path):
    failed, _ = analytic_log                                # green hit the ground and left the arena
    assert CliRunner().invoke(app, ["replay", str(failed)]).exit_code == 0
    checked = CliRunner().invoke(app, ["replay", str(failed), "--check"])
    assert checked.exit_code == 1 and "flight FAILED" in checked.stdout
    scenario = scene(tmp_path, [{"name": "red", "start": [-3, 2, 1], "goals": [[3, 2, 1]]}])
    clean = run_sim(scenario, (block_mesh(),), out_dir=tmp_path / "clean", duration_s=20.0, guidance=StraightLine())
    checked = CliRunner().invoke(app, ["replay", str(clean.folder), "--check"])
    assert checked.exit_code == 0 and "flight OK" in checked.stdout


@pytest.mark.parametrize("option, name, problem", [
    ("--animate", "flight.avi", "an animation is a .gif or an .mp4 file, not .avi"),
    ("--animate", "flight.mp4", "MP4 needs ffmpeg, which is not on the PATH; install it or write a .gif"),
    ("--plot", "paths.avi", "matplotlib cannot write a .avi file; use .png (or "),
])
def test_replay_refuses_a_bad_output_before_the_report(analytic_log, tmp_path, monkeypatch, option, name, problem):
    import shutil

    monkeypatch.setattr(shutil, "which", lambda command: None)      # no ffmpeg, whatever this machine has
    folder, _ = analytic_log
    result = CliRunner().invoke(app, ["replay", str(folder), option, str(tmp_path / name)])
    assert result.exit_code == 2
    assert result.stderr.startswith(f"{option} {tmp_path / name}: {problem}")
    assert result.stderr.count(str(tmp_path / name)) == 1 and result.stderr.count("\n") == 1
    assert result.stdout == ""                                        # before the report, not after


def test_an_mp4_that_ffmpeg_fails_to_write_is_one_line_naming_it_once(analytic_log, tmp_path, monkeypatch):
    fake = tmp_path / "bin" / "ffmpeg"
    fake.parent.mkdir()
    fake.write_text("#!/bin/sh\ncat > /dev/null\nexit 3\n")
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake.parent}:/usr/bin:/bin")
    folder, _ = analytic_log
    path = folder / "log.csv"
    path.write_text("".join(path.read_text().splitlines(keepends=True)[:1 + 3 * 40]))   # one second
    movie = tmp_path / "flight.mp4"
    result = CliRunner().invoke(app, ["replay", str(folder), "--animate", str(movie)])
    assert result.exit_code == 2
    assert result.stderr == f"{movie}: ffmpeg failed (exit 3)\n"


def test_animation_frames_are_reported_as_they_are_drawn(analytic_log, tmp_path):
    folder, _ = analytic_log
    path = folder / "log.csv"
    path.write_text("".join(path.read_text().splitlines(keepends=True)[:1 + 3 * 40]))   # one second
    calls = []
    animate_flight(read_log(folder), read_meshes(folder), None, tmp_path / "flight.gif",
                   on_frame=lambda done, total: calls.append((done, total)))
    frames = len(range(0, 40, round(RATE / ANIMATION_FPS)))
    assert calls == [(k, frames) for k in range(1, frames + 1)]
