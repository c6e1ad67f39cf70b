"""Outputs checked before any work (cli/outputs.py), and what long steps show (cli/progress.py, fly's view hooks)."""

import io
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console
from typer.testing import CliRunner

from pgflow_cli.cli import app
from pgflow_cli.cli.outputs import output_problem
from pgflow_cli.cli.progress import FlightView, event_line, stage
from pgflow_cli.fly import FlyStatus, SummaryRecorder
from pgflow_cli.loop import Event, State, TickRecord

ROOT = Path(__file__).resolve().parents[1]
RING = ROOT / "scenarios" / "ring.yaml"


# ------------------------------------------------------------------ output paths

def test_a_plot_takes_what_matplotlib_saves_in_a_folder_that_exists_or_can_be_made(tmp_path):
    assert output_problem("plot", tmp_path / "paths.png") is None
    assert output_problem("plot", tmp_path / "paths.PDF") is None
    assert output_problem("plot", tmp_path / "not" / "yet" / "paths.svg") is None    # made when written
    assert output_problem("plot", tmp_path / "paths.avi").startswith("matplotlib cannot write a .avi file; use .png")
    assert output_problem("plot", tmp_path / "paths").startswith("matplotlib cannot write a file without a suffix")
    (tmp_path / "taken.png").mkdir()
    assert output_problem("plot", tmp_path / "taken.png") == "is a folder; give a file name"
    blocker = tmp_path / "blocker"
    blocker.write_text("a file")
    assert output_problem("plot", blocker / "sub" / "paths.png") == f"{blocker} is a file, not a folder"


def test_an_animation_is_a_gif_or_an_mp4_with_ffmpeg(tmp_path, monkeypatch):
    assert output_problem("animation", tmp_path / "flight.gif") is None
    assert output_problem("animation", tmp_path / "flight.avi") == "an animation is a .gif or an .mp4 file, not .avi"
    monkeypatch.setattr(shutil, "which", lambda name: None)
    assert output_problem("animation", tmp_path / "flight.mp4") == (
        "MP4 needs ffmpeg, which is not on the PATH; install it or write a .gif")
    monkeypatch.setattr(shutil, "which", lambda name: f"/usr/bin/{name}")
    assert output_problem("animation", tmp_path / "flight.mp4") is None


def test_a_log_folder_may_be_missing_but_not_a_file(tmp_path):
    assert output_problem("logs", tmp_path / "logs" / "today") is None
    (tmp_path / "logs").write_text("a file")
    assert output_problem("logs", tmp_path / "logs" / "today") == f"{tmp_path / 'logs'} is a file, not a folder"


def test_check_refuses_a_bad_plot_before_meshing(tmp_path, monkeypatch):
    import pgflow_cli.scenario

    monkeypatch.setattr(pgflow_cli.scenario, "load_scene", lambda *a, **k: pytest.fail("meshed before the check"))
    done = CliRunner().invoke(app, ["check", str(RING), "--plot", str(tmp_path / "ring.avi")])
    assert done.exit_code == 2
    assert done.stderr.startswith(f"--plot {tmp_path / 'ring.avi'}: matplotlib cannot write a .avi file")
    assert done.stderr.count("\n") == 1 and done.stdout == ""


def test_fly_refuses_a_bad_out_before_loading_anything(tmp_path):
    blocker = tmp_path / "logs"
    blocker.write_text("a file")
    done = CliRunner().invoke(app, ["fly", str(RING), "--yes", "--out", str(blocker / "today")])
    assert done.exit_code == 2
    assert done.stderr == (f"--out {blocker / 'today'}: cannot write the log folders there: "
                           f"{blocker} is a file, not a folder\n")


# -------------------------------------------------------------------- progress

def terminal() -> tuple[Console, io.StringIO]:
    screen = io.StringIO()
    return Console(file=screen, force_terminal=True, width=80), screen


def test_a_stage_spins_on_a_terminal_and_says_nothing_elsewhere():
    console, screen = terminal()
    with stage(console, "meshing ring.yaml"):
        pass
    assert "meshing ring.yaml" in screen.getvalue()
    pipe = io.StringIO()
    with stage(Console(file=pipe, force_terminal=False), "meshing ring.yaml"):
        pass
    assert pipe.getvalue() == ""


def status(t=1.0):
    return FlyStatus(t, np.array([State.FLYING, State.FOLLOWING]), np.array([1, 0]), np.array([1.234, 0.5]),
                     np.array([0.008, math.inf]), np.array([120.0, 0.0]))


def test_the_flight_view_off_a_terminal_is_one_line_per_event_and_no_table():
    pipe = io.StringIO()
    view = FlightView(Console(file=pipe, force_terminal=False, width=80), "short", ["red", "blue"], [2, 0], 40)
    with view:
        view.event(Event(0.0, 0, "takeoff", ("red", "blue"), "airborne after 0.31 s"))
        view.status(status())
        view.event(Event(0.5, 20, "overrun", (), "tick ended 3.0 ms after its deadline"))
        view.event(Event(3.25, 130, "goal_reached", ("red",), "goal 1/2"))
    assert pipe.getvalue().splitlines() == ["[   0.00 s] red, blue: take-off: airborne after 0.31 s",
                                            "[   3.25 s] red: goal reached: goal 1/2"]
    assert view.overruns == 1


def test_the_flight_view_on_a_terminal_draws_each_drone():
    console, screen = terminal()
    view = FlightView(console, "short", ["red", "blue"], [2, 0], 40)
    with view:
        view.event(Event(0.0, 0, "takeoff", ("red", "blue"), ""))
        view.status(status(1.0))
    text = screen.getvalue()
    assert "[   0.00 s] red, blue: take-off" in text and "fly short:   1.0 / 40 s, 0 overruns" in text
    red = next(line for line in text.splitlines() if "red " in line and "flying" in line)
    assert red.split("│")[3:7] == ["   1/2 ", "      1.23 ", "            8 ", "      120 "]
    assert "lost" in next(line for line in text.splitlines() if "blue" in line and "following" in line)
    assert event_line(Event(2.0, 80, "landed", ("blue",), "")) == "[   2.00 s] blue: landed"


# ------------------------------------------------------------- fly's view hooks

class Writer:
    def __init__(self):
        self.ticks, self.events = 0, []

    def write_tick(self, record):
        self.ticks += 1

    def write_events(self, events):
        self.events.extend(events)


def tick(k: int) -> TickRecord:
    positions = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
    goals = np.array([[3.0, 4.0, 1.0], [1.0, 0.0, 1.0]])
    return TickRecord(k, k / 40, positions, np.zeros((2, 3)), np.array([0.01, 0.02]), np.zeros((2, 3)), goals,
                      np.array([0, 1]), np.array([State.FLYING, State.HOVERING], dtype=np.int8), 0.0, 0.0, 0.0)


def test_the_recorder_calls_the_view_at_its_own_pace_and_every_event():
    shown, seen = [], []
    slow = SummaryRecorder(Writer(), on_status=shown.append, on_event=seen.append, status_period_s=3600.0)
    for k in range(100):
        slow.write_tick(tick(k))
        slow.write_events([Event(k / 40, k, "goal_reached", ("red",), "")] if k in (10, 60) else [])
    assert len(shown) == 1 and shown[0].t == 0.0                 # the first tick, then not again within the hour
    np.testing.assert_allclose(shown[0].to_goal_m, [5.0, 0.0])
    np.testing.assert_array_equal(shown[0].mocap_age_s, [0.01, 0.02])
    assert [e.tick for e in seen] == [10, 60]
    every = []
    eager = SummaryRecorder(Writer(), on_status=every.append, status_period_s=0.0)
    for k in range(5):
        eager.write_tick(tick(k))
    assert [s.t for s in every] == [k / 40 for k in range(5)]


def test_a_view_that_fails_is_switched_off_and_the_log_goes_on():
    def broken(_):
        raise RuntimeError("a rendering bug")

    writer = Writer()
    recorder = SummaryRecorder(writer, on_status=broken, on_event=broken, status_period_s=0.0)
    for k in range(3):
        recorder.write_tick(tick(k))
        recorder.write_events([Event(k / 40, k, "goal_reached", ("red",), "")])
    assert writer.ticks == 3 and len(writer.events) == 3 and recorder.on_status is None


def test_an_emergency_stop_raised_inside_the_view_is_not_swallowed():
    from pgflow_cli.safety import EmergencyStop

    def interrupted(_):
        raise EmergencyStop("SIGINT received twice: emergency sent to every drone")

    recorder = SummaryRecorder(Writer(), on_event=interrupted)
    with pytest.raises(EmergencyStop):
        recorder.write_events([Event(0.0, 0, "takeoff", ("red",), "")])
