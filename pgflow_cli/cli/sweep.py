"""`pgflow sweep`: a Monte-Carlo campaign of simulated runs, on an embedded Dask cluster or a running scheduler."""

from __future__ import annotations

import os
import signal
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional

import typer

from pgflow_cli.cli.errors import EXIT_FLIGHT_FAILED, EXIT_INTERRUPTED, EXIT_OK, exit_on, fail
from pgflow_cli.cli.outputs import check_outputs, make_parent


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@contextmanager
def _first_ctrl_c_stops(stop: threading.Event, errors) -> Iterator[None]:
    """While the runs go: the first Ctrl-C sets ``stop`` (no run starts after it), a second one interrupts.

    A flag, not an exception: the rows and files of the runs that finished are written whole whatever
    the sweep was doing when the key was pressed."""
    def first(signum, frame) -> None:
        stop.set()
        errors.print("stopping: no new run starts; Ctrl-C again to stop at once", highlight=False)
        signal.signal(signal.SIGINT, previous)

    previous = signal.signal(signal.SIGINT, first)
    try:
        yield
    except KeyboardInterrupt:        # the second Ctrl-C: what finished is kept all the same
        stop.set()
    finally:
        signal.signal(signal.SIGINT, previous)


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
    if scheduler is not None and "://" not in scheduler:
        fail(f"--scheduler {scheduler}: expected a Dask scheduler address like tcp://127.0.0.1:8786")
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
    stop = threading.Event()
    with exit_on((OSError, ValueError), f"{scheduler or folder}: "), bar, _first_ctrl_c_stops(stop, errors):
        task = bar.add_task(campaign.name, total=len(campaign.specs), completed=len(previous), failed=failed[0])

        def arrived(row: dict) -> None:
            kept.append(row)
            failed[0] += not row["clean"]
            bar.update(task, advance=1, failed=failed[0])

        kept = list(previous)
        rows, lost = run_campaign(campaign, folder, previous, engine, arrived, stop=stop)
    if stop.is_set():
        fail(f"interrupted: {len(kept)} of {len(campaign.specs)} runs kept in {folder}; "
             f"pgflow sweep {sweep_file} --resume {folder} runs the rest", EXIT_INTERRUPTED)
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
