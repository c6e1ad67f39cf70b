"""`pgflow sweep`: a Monte-Carlo campaign of simulated runs, on an embedded Dask cluster or a running scheduler."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer

from pgflow_cli.cli.errors import EXIT_FLIGHT_FAILED, EXIT_OK, exit_on, fail
from pgflow_cli.cli.outputs import check_outputs, make_parent


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def sweep(
    sweep_file: Path = typer.Argument(..., metavar="SWEEP.yaml", help="the sweep file (pgflow schema --sweep)"),
    out: Path = typer.Option(Path("sweeps"), "--out", metavar="DIR",
                             help="the sweep's folder (runs.parquet, runs.csv, log folders) goes under this folder"),
    workers: Optional[int] = typer.Option(None, "--workers", metavar="N", min=0,
                                          help="worker processes of the embedded Dask cluster (default: the cores; "
                                               "0: every run in this process)"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", metavar="ADDRESS",
                                            help="run on the Dask scheduler at tcp://host:port instead"),
    resume: Optional[Path] = typer.Option(None, "--resume", metavar="DIR",
                                          help="a sweep folder of this file: run only the runs it lacks"),
    plot: Optional[Path] = typer.Option(None, "--plot", metavar="FILE.png",
                                        help="draw the clean rate and min separation against each varied key"),
) -> None:
    """Fly every run of a sweep file (cells of varied scenario keys, runs per cell) and report each cell.

    Exits 0 when every run was clean, 1 when some were not (or were lost), 2 for bad input.
    """
    check_outputs(("--out", "logs", out), ("--plot", "plot", plot))
    if scheduler is not None and workers is not None:
        fail("--workers and --scheduler: give one (a scheduler has its own workers)")
    if resume is not None and not resume.is_dir():
        fail(f"--resume {resume}: not a folder")
    from rich.console import Console

    from pgflow_cli.cli.render import sweep_bar, sweep_table
    from pgflow_cli.scenario import ScenarioError
    from pgflow_cli.sweep import Engine, SweepError, load_campaign, open_folder, run_campaign
    from pgflow_cli.sweep.report import plot_sweep, summarize

    with exit_on(ScenarioError):
        campaign = load_campaign(sweep_file)
    with exit_on(SweepError), exit_on(OSError, f"{resume or out}: cannot write the sweep: "):
        folder, previous = open_folder(campaign, out, resume)
    engine = Engine(workers=_cores() if workers is None else workers, scheduler=scheduler)
    errors = Console(stderr=True)
    bar = sweep_bar(errors)
    failed = [sum(1 for row in previous if not row["clean"])]
    with exit_on(OSError, f"{scheduler or folder}: "), bar:
        task = bar.add_task(campaign.name, total=len(campaign.specs), completed=len(previous), failed=failed[0])

        def arrived(row: dict) -> None:
            failed[0] += not row["clean"]
            bar.update(task, advance=1, failed=failed[0])

        rows, lost = run_campaign(campaign, folder, previous, engine, arrived)
    console = Console()
    console.print(sweep_table(campaign.name, summarize(rows, campaign.grid_keys), campaign.grid_keys))
    refused = [row for row in rows if row["exit"] == 2]
    for row in refused[:5]:
        console.print(f"refused: cell {row['cell']} run {row['run']}: {row['refused']}", highlight=False,
                      soft_wrap=True)
    if lost:
        errors.print(f"{lost} runs lost (their workers died on every try): --resume {folder} runs them",
                     highlight=False, soft_wrap=True)
    console.print(f"results: {folder / 'runs.parquet'} ({len(rows)} runs)", highlight=False, soft_wrap=True)
    if plot is not None:
        with exit_on((OSError, ValueError), f"--plot {plot}: cannot write it: "):
            plot_sweep(rows, campaign.drawn, make_parent(plot))
        console.print(f"plot written to {plot}", highlight=False)
    clean = not lost and len(rows) == len(campaign.specs) and all(row["clean"] for row in rows)
    raise typer.Exit(EXIT_OK if clean else EXIT_FLIGHT_FAILED)
