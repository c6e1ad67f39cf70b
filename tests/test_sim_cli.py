"""`pgflow sim` options on a small free-space scenario (real guidance, no buildings: fast)."""

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from pgflow_cli.cli import app
from pgflow_cli.logs import read_log

SCENARIO = """\
name: two in free space
arena: {bounds: [[-3, -3, 0], [3, 3, 3]]}
guidance: {rate_hz: 20}
sim: {noise_std_m: 0.002, mocap_latency_s: 0.1}
drones:
  - {name: red, start: [-2, 0, 1], goals: [[2, 0.2, 1.2]]}
  - {name: blue, start: [2, 0, 1], goals: [[-2, -0.2, 0.8]]}
"""


def run(tmp_path, *options):
    """Run `pgflow sim` in-process; return the result and the log folder it wrote."""
    path = tmp_path / "free.yaml"
    path.write_text(SCENARIO)
    out = tmp_path / "logs"
    before = set(out.glob("*"))
    result = CliRunner().invoke(app, ["sim", str(path), "--out", str(out), *options])
    (folder,) = set(out.glob("*")) - before
    return result, folder


def test_sim_flies_two_drones_past_each_other(tmp_path):
    result, folder = run(tmp_path, "--plot", str(tmp_path / "paths.png"))
    assert result.exit_code == 0, result.output
    assert folder.name.endswith("-two_in_free_space")
    flight = read_log(folder)
    assert flight.goal_index[-1].tolist() == [1, 1]
    gap = np.linalg.norm(flight.positions[:, 0] - flight.positions[:, 1], axis=1)
    assert gap.min() >= 0.3
    # the mocap latency is two ticks at 20 Hz, and the age column says so
    np.testing.assert_allclose(flight.ages[2:], 0.1, atol=1e-12)
    assert (tmp_path / "paths.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "flight OK" in result.stdout and "loop: " in result.stdout


def test_duration_seed_and_realtime_reach_the_log(tmp_path):
    result, folder = run(tmp_path, "--duration", "0.5", "--seed", "42", "--realtime")
    assert result.exit_code == 1                     # half a second is not enough to finish
    assert "not finished: red, blue" in result.stdout
    meta = json.loads((folder / "meta.json").read_text())
    assert (meta["seed"], meta["duration_s"], meta["realtime"], meta["rate_hz"]) == (42, 0.5, True, 20.0)
    ticks = list(csv.DictReader((folder / "ticks.csv").open()))
    assert [int(row["tick"]) for row in ticks] == list(range(11))
    assert all(float(row["late_ms"]) >= 0.0 for row in ticks)


def test_seeded_noise_differs_between_seeds_and_repeats_for_one(tmp_path):
    texts = [(run(tmp_path, "--duration", "2", "--seed", seed)[1] / "log.csv").read_bytes() for seed in "112"]
    assert texts[0] == texts[1] != texts[2]


def test_unwritable_out_dir_exits_2(tmp_path):
    blocker = tmp_path / "logs"
    blocker.write_text("a file, not a folder")
    path = tmp_path / "free.yaml"
    path.write_text(SCENARIO)
    result = CliRunner().invoke(app, ["sim", str(path), "--out", str(blocker)])
    assert result.exit_code == 2
    assert "cannot write the log" in result.stderr


def test_resimulate_finds_a_tampered_command(tmp_path):
    from pgflow_cli.guidance import Guidance
    from pgflow_cli.report import resimulate, stored_scenario

    _, folder = run(tmp_path)
    guidance = Guidance.from_scenario(stored_scenario(folder))
    exact = resimulate(read_log(folder), guidance)
    assert exact.max_difference_mps == 0.0 and exact.drone is None and exact.commands_compared > 300
    path = folder / "log.csv"
    lines = path.read_text().splitlines(keepends=True)
    fields = lines[102].split(",")                   # tick 50, blue (after the header and 50 ticks of 2 rows)
    assert (fields[0], fields[2]) == ("50", "blue")
    fields[10] = repr(float(fields[10]) + 1e-3)      # cmd_vy
    lines[102] = ",".join(fields)
    path.write_text("".join(lines))
    tampered = resimulate(read_log(folder), Guidance.from_scenario(stored_scenario(folder)))
    assert tampered.max_difference_mps == pytest.approx(1e-3, rel=1e-9)
    assert (tampered.drone, tampered.at_t_s) == ("blue", 2.5)
    replayed = CliRunner().invoke(app, ["replay", str(path), "--resimulate"])
    assert replayed.exit_code == 0 and "largest difference 1.000e-03 m/s (blue at t = 2.500 s)" in replayed.stdout


def test_a_guidance_block_the_law_refuses_exits_2(tmp_path):
    path = tmp_path / "vertical.yaml"
    path.write_text(SCENARIO.replace("guidance: {rate_hz: 20}", "guidance: {rate_hz: 20, freestream: [0, 0, 0.1]}"))
    result = CliRunner().invoke(app, ["sim", str(path), "--out", str(tmp_path / "logs")])
    assert result.exit_code == 2
    assert result.stderr.startswith(f"{path}:3: guidance: freestream ") and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "logs").exists()


@pytest.mark.parametrize("plot, problem", [
    ("blocker/paths.png", "{tmp}/blocker is a file, not a folder"),
    ("paths.avi", "matplotlib cannot write a .avi file; use .png (or "),
])
def test_a_bad_plot_path_exits_2_before_flying(tmp_path, monkeypatch, plot, problem):
    import pgflow_cli.sim

    monkeypatch.setattr(pgflow_cli.sim, "run_sim", lambda *a, **k: pytest.fail("flew before checking --plot"))
    (tmp_path / "blocker").write_text("a file, not a folder")
    path = tmp_path / "free.yaml"
    path.write_text(SCENARIO)
    out = tmp_path / "logs"
    result = CliRunner().invoke(app, ["sim", str(path), "--out", str(out), "--plot", str(tmp_path / plot)])
    assert result.exit_code == 2
    assert result.stderr.startswith(f"--plot {tmp_path / plot}: {problem.format(tmp=tmp_path)}")
    assert result.stderr.count("\n") == 1 and result.stdout == ""
    assert not out.exists()                          # no log folder, not even the folder above it


def test_a_plot_into_a_missing_folder_makes_the_folder(tmp_path):
    result, _ = run(tmp_path, "--duration", "0.5", "--plot", str(tmp_path / "figures" / "today" / "paths.png"))
    assert result.exit_code == 1, result.output      # half a second is not enough to finish
    assert (tmp_path / "figures" / "today" / "paths.png").read_bytes()[:4] == b"\x89PNG"
