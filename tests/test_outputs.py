"""Outputs checked before any work (cli/outputs.py)."""

import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pgflow_cli.cli import app
from pgflow_cli.cli.outputs import output_problem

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

