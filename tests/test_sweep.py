"""pgflow sweep: sweep files refused in one line, seeded runs, Dask against serial, a dead worker, --resume.

Short runs of a small scene (one box, two drones crossing it, a few seconds
of flight) keep each test to seconds; the tests that need a Dask cluster
share one, started by the module from the ``dask scheduler`` and ``dask
worker`` commands on 127.0.0.252 (this file's own loopback address).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pgflow_cli.cli import app
from pgflow_cli.scenario import ScenarioError
from pgflow_cli.sweep import Engine, load_campaign, open_folder, run_campaign
from pgflow_cli.sweep.cells import run_seed
from pgflow_cli.sweep.report import wilson_interval
from pgflow_cli.sweep.results import read_rows

HOST = "127.0.0.252"
DASK = Path(sys.executable).with_name("dask")

SCENE = """\
name: sweep-box
arena: {bounds: [[-3, -3, 0], [3, 3, 3]]}
guidance: {speed: 0.8, panel_size: 0.5}
buildings:
  - {name: block, shape: box, size: [0.6, 0.6, 1.2], center: [0, 0.4, 0]}
drones:
  - {name: red, start: [-1.5, 0, 1], goals: [[1.5, 0, 1]]}
  - {name: blue, start: [1.5, 0.3, 1], goals: [[-1.5, 0.3, 1]]}
sim: {duration_s: 5}
"""

SWEEP = """\
scenario: scene.yaml
runs: {runs}
seed: 11
vary:
  guidance.speed: [0.7, 0.9]
  sim.noise_std_m: {{uniform: [0, 0.01]}}
  drones[*].start: {{jitter_m: 0.05}}
"""


def write_sweep(folder: Path, text: str | None = None, runs: int = 4) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "scene.yaml").write_text(SCENE)
    path = folder / "sweep.yaml"
    path.write_text(text if text is not None else SWEEP.format(runs=runs))
    return path


def log_files(folder: Path) -> dict[str, bytes]:
    """A run's log folder as {file: bytes}, less what the wall clock writes: ticks.csv (wall time per tick)
    and meta.json's start_utc."""
    files = {}
    for path in sorted(folder.rglob("*")):
        if path.is_file() and path.name != "ticks.csv":
            data = path.read_bytes()
            if path.name == "meta.json":
                meta = json.loads(data)
                meta.pop("start_utc")
                data = json.dumps(meta, sort_keys=True).encode()
            files[path.relative_to(folder).as_posix()] = data
    return files


def without_wall(row: dict) -> dict:
    """The row less its wall time and log folder name (a UTC time); NaN as None, so that equal rows compare equal."""
    return {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in row.items()
            if k not in ("wall_s", "log")}


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory):
    """A Dask scheduler and a 2-process worker started by the dask command line on HOST; its address."""
    folder = tmp_path_factory.mktemp("dask")
    file = folder / "scheduler.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    common = ["--no-dashboard"]
    processes = [subprocess.Popen([str(DASK), "scheduler", "--host", HOST, "--port", "0", "--scheduler-file",
                                   str(file), *common], cwd=folder, env=env, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(file.read_text())["address"]
        processes.append(subprocess.Popen([str(DASK), "worker", address, "--host", HOST, "--nworkers", "2",
                                           "--nthreads", "1", *common], cwd=folder, env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=90)
        yield address
    finally:
        for process in reversed(processes):
            process.terminate()
        for process in reversed(processes):
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()


# ------------------------------------------------------------------ bad files

@pytest.mark.parametrize("text, expected", [
    ("scenario: scene.yaml\nrunz: 3\n", "sweep.yaml:2: runz: unknown key 'runz'; did you mean 'runs'?"),
    ("scenario: scene.yaml\nruns: 2\nvary:\n  guidance.sped: [0.3, 0.5]\n",
     "sweep.yaml:4: vary.guidance.sped: unknown scenario key 'sped'; did you mean 'speed'?"),
    ("scenario: scene.yaml\nruns: 2\nvary:\n  drones[0].name: {uniform: [0, 1]}\n",
     "sweep.yaml:4: vary.drones[0].name: uniform draws a number, but this key does not hold a number"),
    ("scenario: scene.yaml\nruns: 0\n", "sweep.yaml:2: runs: must be >= 1, got 0"),
    # found by the fuzzer (issue 14): numpy overflowed on the draw; 9006 runs took minutes to plan
    ("scenario: scene.yaml\nruns: 2\nvary:\n  drones[*].start: {jitter_m: 1.0e+308}\n",
     "sweep.yaml:4: vary.drones[*].start.jitter_m: must be <= 100, got 1e+308"),
    ("scenario: scene.yaml\nruns: 2\nvary:\n  sim.noise_std_m: {uniform: [-1.0e+308, 1.0e+308]}\n",
     "sweep.yaml:4: vary.sim.noise_std_m.uniform[0]: must be >= -1e+09, got -1e+308"),
    ("scenario: \"a\\0b\"\nruns: 2\n",
     "sweep.yaml:1: scenario: the scenario is invalid: 'TMP/a\\x00b': not a file name (it holds a NUL character)"),
    ("family: {name: fair, drones: [2, 1000000000000000000000000000000]}\nruns: 2\n",
     "sweep.yaml:1: family.drones[1]: must be <= 100, got 1000000000000000000000000000000"),
    ("scenario: scene.yaml\nruns: 3\nvary:\n  guidance.speed: [" + ", ".join(["0.5"] * 3002) + "]\n",
     "sweep.yaml:1: 3,002 cells x 3 runs is 9,006 runs, over the limit of 5,000 a sweep: split it into several "
     "sweep files"),
    ("scenario: scene.yaml\nruns: 2\nvary:\n  drones[5].radius: [0.1]\n",
     "sweep.yaml:4: vary.drones[5].radius: drones has 2 entries, no [5]"),
    ("scenario: scene.yaml\nruns: 2\nvary:\n  guidance.speed: {jitter_m: 0.1}\n",
     "sweep.yaml:4: vary.guidance.speed: jitter_m moves a point, but this key does not hold a point (x, y, z)"),
    ("scenario: scene.yaml\nruns: 2\nvary:\n  guidance.speed: {unifrom: [0, 1]}\n",
     "sweep.yaml:4: vary.guidance.speed.unifrom: unknown key 'unifrom'; did you mean 'uniform'?"),
    ("runs: 2\n", "sweep.yaml:1: give exactly one of scenario (a file) and family (random scenes)"),
])
def test_a_bad_sweep_file_is_one_located_line_and_exit_2(tmp_path, text, expected):
    path = write_sweep(tmp_path, text)
    with pytest.raises(ScenarioError) as caught:
        load_campaign(path)
    expected = expected.replace("TMP", str(tmp_path))
    assert str(caught.value) == f"{tmp_path}/{expected}"
    result = CliRunner().invoke(app, ["sweep", str(path), "--out", str(tmp_path / "out"), "--workers", "0"])
    assert result.exit_code == 2
    assert result.output.strip() == f"{tmp_path}/{expected}"
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("options, expected", [
    (["--scheduler", "localhost:8786"], "--scheduler localhost:8786: expected a Dask scheduler address like "
                                        "tcp://127.0.0.1:8786"),
    (["--scheduler", "tcp://127.0.0.1:8786", "--workers", "2"], "--workers and --scheduler: give one (a scheduler "
                                                                 "has its own workers)"),
])
def test_bad_engine_options_are_one_line_and_exit_2(tmp_path, options, expected):
    path = write_sweep(tmp_path)
    result = CliRunner().invoke(app, ["sweep", str(path), "--out", str(tmp_path / "out"), *options])
    assert result.exit_code == 2 and result.output.strip() == expected
    assert not (tmp_path / "out").exists()


def test_the_sweep_schema_lists_its_keys():
    result = CliRunner().invoke(app, ["schema", "--sweep"])
    schema = json.loads(result.output)
    assert result.exit_code == 0
    assert {"scenario", "family", "runs", "seed", "vary"} <= set(schema["properties"])
    assert schema["properties"]["vary"]["additionalProperties"]["anyOf"][0] == {"type": "array", "minItems": 1}


# ------------------------------------------------------------------ the runs

def test_cells_and_seeds_are_a_function_of_the_file(tmp_path):
    campaign = load_campaign(write_sweep(tmp_path, runs=3))
    again = load_campaign(tmp_path / "sweep.yaml")
    assert [s.key for s in campaign.specs] == [(c, i) for c in range(2) for i in range(3)]
    assert [s.seed for s in campaign.specs] == [run_seed(11, c, i) for c in range(2) for i in range(3)]
    assert len({s.seed for s in campaign.specs}) == 6
    assert [s.data for s in campaign.specs] == [s.data for s in again.specs] and campaign.digest == again.digest
    speeds = [s.data["guidance"]["speed"] for s in campaign.specs]
    assert speeds == [0.7] * 3 + [0.9] * 3
    for spec in campaign.specs:
        noise = spec.data["sim"]["noise_std_m"]
        assert 0 <= noise <= 0.01 and spec.values["sim.noise_std_m"] == noise
        moved = [abs(a - b) for drone, start in zip(spec.data["drones"], ([-1.5, 0, 1], [1.5, 0.3, 1]))
                 for a, b in zip(drone["start"], start)]
        assert 0 < max(moved) <= 0.05


def test_an_invalid_combination_is_a_refusal_row_not_a_crash(tmp_path):
    text = "scenario: scene.yaml\nruns: 1\nduration_s: 1\nvary:\n  drones[0].start: [[-1.5, 0, 1], [0, 0.4, 0.5]]\n"
    campaign = load_campaign(write_sweep(tmp_path, text))
    folder, previous = open_folder(campaign, tmp_path / "out", None)
    rows, lost = run_campaign(campaign, folder, previous, Engine(workers=0))
    assert lost == 0 and [row["exit"] for row in rows] == [1, 2]
    assert rows[1]["refused"] == "drones[0].start: (0, 0.4, 0.5) is inside building 'block'"
    assert rows[1]["clean"] is False and rows[1]["log"] == ""


def test_two_dask_workers_give_the_rows_and_log_bytes_of_serial_runs(tmp_path):
    campaign = load_campaign(write_sweep(tmp_path, runs=4))
    serial_folder, _ = open_folder(campaign, tmp_path / "serial", None)
    serial, lost_serial = run_campaign(campaign, serial_folder, [], Engine(workers=0))
    dask_folder, _ = open_folder(campaign, tmp_path / "dask", None)
    arrived = []
    parallel, lost = run_campaign(campaign, dask_folder, [], Engine(workers=2), arrived.append)
    assert lost == lost_serial == 0 and len(parallel) == len(serial) == 8
    assert [without_wall(row) for row in parallel] == [without_wall(row) for row in serial]
    assert sorted((row["cell"], row["run"]) for row in arrived) == [s.key for s in campaign.specs]
    assert len({row["min_separation_m"] for row in serial}) == 8     # the seeds and draws differ run to run
    for one, other in zip(serial, parallel):
        assert log_files(serial_folder / one["log"]) == log_files(dask_folder / other["log"])
    on_disk = read_rows(dask_folder / "runs.csv", campaign.header)
    assert sorted(map(without_wall, on_disk), key=lambda r: (r["cell"], r["run"])) == list(map(without_wall, serial))
    import pyarrow.parquet as pq

    table = pq.read_table(dask_folder / "runs.parquet").to_pylist()
    assert [row["seed"] for row in table] == [row["seed"] for row in serial]
    assert table[5]["vary:guidance.speed"] == 0.9 and table[5]["clean"] == serial[5]["clean"]


def test_a_worker_killed_mid_sweep_leaves_every_run_exactly_once(tmp_path, scheduler):
    campaign = load_campaign(write_sweep(tmp_path, runs=4))
    folder, _ = open_folder(campaign, tmp_path / "out", None)
    killed = []

    def kill_a_busy_worker(client) -> None:
        deadline = time.monotonic() + 60
        while not killed and time.monotonic() < deadline:
            busy = [worker for worker, keys in client.processing().items() if keys]
            if busy:
                pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
            else:
                time.sleep(0.05)

    rows, lost = run_campaign(campaign, folder, [], Engine(scheduler=scheduler), on_start=kill_a_busy_worker)
    assert killed and lost == 0
    assert [(row["cell"], row["run"]) for row in rows] == [s.key for s in campaign.specs]
    lines = (folder / "runs.csv").read_text().splitlines()
    assert len(lines) == 1 + 8
    for row in rows:          # a run retried after its worker died flew once more from an empty folder
        assert len(list((folder / row["log"]).parent.iterdir())) == 1


def test_resume_runs_only_the_missing_runs(tmp_path):
    campaign = load_campaign(write_sweep(tmp_path, runs=3))
    folder, _ = open_folder(campaign, tmp_path / "out", None)

    class Interrupted(Exception):
        pass

    def stop_after_two(row: dict) -> None:
        if row["run"] == 1:
            raise Interrupted
    with pytest.raises(Interrupted):
        run_campaign(campaign, folder, [], Engine(workers=0), stop_after_two)
    with open(folder / "runs.csv", "a") as file:
        file.write("1,2,123,0.9,0.0")                  # a line cut short as the sweep stopped
    again, previous = open_folder(campaign, tmp_path / "out", folder)
    assert again == folder and [(row["cell"], row["run"]) for row in previous] == [(0, 0), (0, 1)]
    flown = []
    rows, lost = run_campaign(campaign, folder, previous, Engine(workers=0), flown.append)
    assert [(row["cell"], row["run"]) for row in flown] == [(0, 2), (1, 0), (1, 1), (1, 2)]
    assert lost == 0 and [(row["cell"], row["run"]) for row in rows] == [s.key for s in campaign.specs]
    assert len(read_rows(folder / "runs.csv", campaign.header)) == 6
    other = load_campaign(write_sweep(tmp_path / "other", SWEEP.format(runs=3).replace("seed: 11", "seed: 12")))
    from pgflow_cli.sweep import SweepError

    with pytest.raises(SweepError, match="swept from other runs"):
        open_folder(other, tmp_path / "out", folder)


def test_the_cli_sweeps_on_a_running_scheduler_and_reports_each_cell(tmp_path, scheduler):
    path = write_sweep(tmp_path, runs=2)
    plot = tmp_path / "sweep.png"
    done = subprocess.run([sys.executable, "-m", "pgflow_cli", "sweep", str(path), "--out", str(tmp_path / "out"),
                           "--scheduler", scheduler, "--plot", str(plot)], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode in (0, 1), done.stderr
    folder = next((tmp_path / "out").iterdir())
    rows = read_rows(folder / "runs.csv", load_campaign(path).header)
    assert done.returncode == (0 if all(row["clean"] for row in rows) else 1)
    assert len(rows) == 4 and plot.stat().st_size > 10_000
    for cell in (0, 1):
        clean = sum(row["clean"] for row in rows if row["cell"] == cell)
        low, high = wilson_interval(clean, 2)
        assert f"{clean}/2  {100 * low:.0f}-{100 * high:.0f} %" in done.stdout


def test_the_wilson_interval_matches_its_closed_form():
    assert wilson_interval(0, 2) == pytest.approx((0.0, 0.6576), abs=1e-4)
    assert wilson_interval(8, 10) == pytest.approx((0.4902, 0.9433), abs=1e-4)
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0) and wilson_interval(0, 0) == (0.0, 1.0)


@pytest.mark.parametrize("workers", ["0", "1"])
def test_ctrl_c_keeps_the_finished_runs_and_says_how_to_resume(tmp_path, workers):
    """The first Ctrl-C starts no new run (in process) or cancels the runs not yet arrived (a cluster)."""
    path = write_sweep(tmp_path, runs=20)
    process = subprocess.Popen([sys.executable, "-m", "pgflow_cli", "sweep", str(path), "--out", str(tmp_path / "out"),
                                "--workers", workers], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        rows_file = None
        while time.monotonic() < deadline and process.poll() is None:
            found = list((tmp_path / "out").glob("*/runs.csv"))
            if found and len(found[0].read_text().splitlines()) >= 2:
                rows_file = found[0]
                break
            time.sleep(0.1)
        assert rows_file is not None, process.communicate()
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    folder = rows_file.parent
    kept = read_rows(rows_file, load_campaign(path).header)
    assert process.returncode == 130 and 1 <= len(kept) < 40, stderr
    assert len({(row["cell"], row["run"]) for row in kept}) == len(kept)
    assert stderr.strip().splitlines()[-1] == (f"interrupted: {len(kept)} of 40 runs kept in {folder}; "
                                               f"pgflow sweep {path} --resume {folder} runs the rest")
    import pyarrow.parquet as pq

    assert len(pq.read_table(folder / "runs.parquet")) == len(kept)


def test_the_sweep_bench_times_every_way_on_the_same_runs():
    """pgflow bench --sweep: the reference and the sweep fly the same runs; rates and overheads are finite."""
    result = CliRunner().invoke(app, ["bench", "--sweep", "--runs", "2", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output[result.output.index("{"):])
    assert report["runs"] == 2 and report["reference_s_per_run"] > 0
    ways = [report["in_process"], *report["clusters"]]
    assert [entry["workers"] for entry in report["clusters"]] == [1, 2]
    for entry in ways:
        assert entry["runs_per_min"] > 0 and math.isfinite(entry["overhead_pct_of_run"])
