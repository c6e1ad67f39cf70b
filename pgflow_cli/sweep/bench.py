"""Sweep throughput and scheduling overhead: ``pgflow bench --sweep [--runs N] [--json]``.

The same ``runs`` runs of a scenario (the paper's first by default; the mocap
noise drawn per run, so no two are alike) are flown four ways, each timed:

- the reference: a plain loop over :func:`pgflow_cli.sim.run_sim` in this
  process, the scenario meshed once (what a shell loop over ``pgflow sim``
  does at best);
- the sweep in this process (``--workers 0``): the reference plus the
  sweep's own work per run (validating the varied scenario, reading the
  log back for its row, writing runs.csv); the two are timed twice, in the
  order reference, sweep, sweep, reference, so a load that drifts while
  the bench runs weighs on both alike;
- the sweep on a LocalCluster of 1 and of 2 worker processes, each
  cluster started and warmed (one run per worker) before the clock starts.

The overhead per run on a cluster is the worker time the tasks did not use
(the sweep's time times the workers, less the ``wall_s`` its tasks report),
over the runs: scheduling, moving specs and rows, writing the results, and
workers idle at the end; in process it is the sweep's time per run less the
reference's.  Both are given as a share of the reference's time per run.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

DEFAULT_SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / "paper_s1_hexagon.yaml"
SWEEP = "scenario: {scenario}\nruns: {runs}\nseed: 1\nvary:\n  sim.noise_std_m: {{uniform: [0, 0.005]}}\n"


def _reference(specs, scenario_path: Path, folder: Path) -> list[float]:
    """Each run of ``specs`` by run_sim in a plain loop (scene meshed once); seconds per run."""
    from pgflow_cli.scenario import load_scene
    from pgflow_cli.scenario.models import Scenario
    from pgflow_cli.sim import run_sim

    scene = load_scene(scenario_path)
    times = []
    for spec in specs:
        started = time.perf_counter()
        scenario = Scenario.model_validate({**spec.data, "base_dir": scene.scenario.base_dir})
        run_sim(scenario, scene.meshes, seed=spec.seed, out_dir=folder)
        times.append(time.perf_counter() - started)
    return times


def _sweep(campaign, folder: Path, engine) -> tuple[float, list[dict]]:
    from pgflow_cli.sweep import open_folder, run_campaign

    sweep_folder, _ = open_folder(campaign, folder, None)
    started = time.perf_counter()
    rows, lost = run_campaign(campaign, sweep_folder, [], engine)
    elapsed = time.perf_counter() - started
    if lost:
        raise RuntimeError(f"{lost} runs lost")
    return elapsed, rows


def _on_cluster(campaign, folder: Path, workers: int) -> dict:
    from distributed import Client

    from pgflow_cli.sweep import Engine
    from pgflow_cli.sweep.engine import local_cluster, run_task

    started = time.perf_counter()
    with local_cluster(workers) as cluster, Client(cluster) as client:
        client.wait_for_workers(workers)
        start_s = time.perf_counter() - started
        warm = folder / f"warm-{workers}"
        addresses = list(client.scheduler_info()["workers"])
        client.gather([client.submit(run_task, campaign.specs[0], str(warm), workers=[address], pure=False,
                                     key=f"warm-{address}") for address in addresses])
        elapsed, rows = _sweep(campaign, folder / f"workers-{workers}", Engine(scheduler=cluster.scheduler_address))
    tasks_s = sum(row["wall_s"] for row in rows)
    return {"workers": workers, "cluster_start_s": start_s, "elapsed_s": elapsed,
            "runs_per_min": 60 * len(rows) / elapsed, "task_s": tasks_s / len(rows),
            "overhead_per_run_s": (elapsed - tasks_s / workers) / len(rows) * workers}


def bench_sweep(scenario_path: Path = DEFAULT_SCENARIO, runs: int = 8) -> dict:
    """Time the four ways (see the module); a dict of seconds and rates."""
    from pgflow_cli.sweep import Engine, load_campaign

    with tempfile.TemporaryDirectory(prefix="pgflow-sweep-bench-") as scratch:
        folder = Path(scratch)
        path = folder / "bench.yaml"
        path.write_text(SWEEP.format(scenario=json.dumps(str(scenario_path.resolve())), runs=runs))
        campaign = load_campaign(path)
        _reference(campaign.specs[:1], scenario_path, folder / "warm")    # numba's kernels and the solver loaded
        # reference, sweep, sweep, reference: a load that drifts during the bench weighs on both alike
        first = _reference(campaign.specs, scenario_path, folder / "reference-1")
        in_process = [_sweep(campaign, folder / f"in-process-{k}", Engine(workers=0))[0] for k in (1, 2)]
        reference = first + _reference(campaign.specs, scenario_path, folder / "reference-2")
        in_process = statistics.mean(in_process)
        clusters = [_on_cluster(campaign, folder, workers) for workers in (1, 2)]
    per_run = statistics.mean(reference)
    result = {
        "scenario": str(scenario_path), "runs": runs, "reference_s_per_run": per_run,
        "reference_runs_per_min": 60 / per_run,
        "in_process": {"elapsed_s": in_process, "runs_per_min": 60 * runs / in_process,
                       "overhead_per_run_s": in_process / runs - per_run},
        "clusters": clusters,
    }
    for entry in [result["in_process"], *clusters]:
        entry["overhead_pct_of_run"] = 100 * entry["overhead_per_run_s"] / per_run
    return result


def summary_lines(result: dict) -> list[str]:
    """What ``pgflow bench --sweep`` prints of :func:`bench_sweep`'s result."""
    lines = [f"{result['scenario']}: {result['runs']} runs",
             f"reference (run_sim in a loop): {result['reference_s_per_run']:.2f} s a run, "
             f"{result['reference_runs_per_min']:.1f} runs/min"]
    entry = result["in_process"]
    lines.append(f"sweep in process: {entry['runs_per_min']:.1f} runs/min, overhead "
                 f"{entry['overhead_per_run_s'] * 1e3:.0f} ms a run ({entry['overhead_pct_of_run']:.1f} % of a run)")
    for entry in result["clusters"]:
        lines.append(f"sweep on {entry['workers']} worker(s): {entry['runs_per_min']:.1f} runs/min (cluster start "
                     f"{entry['cluster_start_s']:.1f} s, not counted), overhead "
                     f"{entry['overhead_per_run_s'] * 1e3:.0f} ms a run ({entry['overhead_pct_of_run']:.1f} % of a run)")
    return lines
