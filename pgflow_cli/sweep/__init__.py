"""``pgflow sweep``: Monte-Carlo campaigns of simulated runs over varied scenario keys, on Dask.

- :mod:`~pgflow_cli.sweep.spec`: the sweep file's model, its schema and loading it (located errors);
- :mod:`~pgflow_cli.sweep.cells`: cells (every combination of the grids), seeds, each run's scenario data;
- :mod:`~pgflow_cli.sweep.engine`: a run as a task; the embedded LocalCluster, a scheduler, or in process;
- :mod:`~pgflow_cli.sweep.results`: ``runs.csv`` and ``runs.parquet``, read back for ``--resume``;
- :mod:`~pgflow_cli.sweep.report`: per-cell clean rates (Wilson intervals), medians, the figure;
- :mod:`~pgflow_cli.sweep.campaign`: a sweep file to its folder, resumed or new.
"""

from pgflow_cli.sweep.campaign import Campaign, SweepError, load_campaign, open_folder, run_campaign
from pgflow_cli.sweep.engine import Engine
from pgflow_cli.sweep.spec import sweep_json_schema

__all__ = ["Campaign", "Engine", "SweepError", "load_campaign", "open_folder", "run_campaign", "sweep_json_schema"]
