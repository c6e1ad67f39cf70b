"""`pgflow bench`: one guidance step timed against the paper's algorithm, printed as tables or JSON."""

from __future__ import annotations

import typer

from pgflow_cli.cli.render import BENCH_WIDTH, bench_tables


def bench(
    quick: bool = typer.Option(False, "--quick", help="half the cases, fewer repeats, a smaller GEMM and scale-mode "
                                                      "city: about 25 s on a quiet machine"),
    json_out: bool = typer.Option(False, "--json", help="print the results as one JSON object instead of tables"),
    setup: bool = typer.Option(False, "--setup", help="time guidance's set-up instead (cold and from the disk cache, "
                                                      "peak memory) at ~2 000, 5 000 and 20 000 panels and on ten "
                                                      "boxes with 100 drones: about a minute"),
    sweep: bool = typer.Option(False, "--sweep", help="instead: a sweep's runs per minute in process and on 1 and 2 "
                                                      "Dask workers against a plain run_sim loop"),
    runs: int = typer.Option(8, "--runs", metavar="N", min=1, max=200, help="runs of the paper's first scenario "
                                                                            "for --sweep"),
) -> None:
    """Time one guidance step for 1-100 drones among 1-10 buildings against the paper's algorithm, and the scale mode.

    Scenes are generated from a fixed seed; the full run takes a few minutes. --sweep times the sweep
    engine instead (about a minute with 8 runs on a quiet 2-core machine), --setup guidance's set-up.
    """
    import json

    from rich.console import Console

    if sweep:
        from pgflow_cli.sweep.bench import bench_sweep, summary_lines

        with Console(stderr=True).status(f"bench --sweep: {runs} runs, four ways"):
            result = bench_sweep(runs=runs)
        typer.echo(json.dumps(result, indent=2) if json_out else "\n".join(summary_lines(result)))
        return

    from pgflow_cli.bench import run_bench

    errors = Console(stderr=True)
    if setup:
        from pgflow_cli.bench_setup import run_setup_bench
        from pgflow_cli.cli.render import setup_table

        with errors.status("bench") as status:
            setup_report = run_setup_bench(lambda message: status.update(f"bench: {message}"))
        if json_out:
            typer.echo(json.dumps(setup_report.as_dict(), indent=2))
        else:
            Console(width=max(Console().width, BENCH_WIDTH)).print(setup_table(setup_report))
        return
    with errors.status("bench") as status:
        report = run_bench(quick=quick, progress=lambda message: status.update(f"bench: {message}"))
    if json_out:
        typer.echo(json.dumps(report.as_dict(), indent=2))
        return
    console = Console()
    if not console.is_terminal:
        console = Console(width=max(console.width, BENCH_WIDTH))     # files and pipes: the tables unwrapped
    for table in bench_tables(report):
        console.print(table)
