"""Running a sweep: one run as a task, on an embedded Dask LocalCluster, an existing scheduler, or in process.

:func:`fly_run` is a run's task: it validates its varied scenario as a file
is validated (a combination that is invalid gives a refusal row, exit 2,
not an error), simulates it through :func:`pgflow_cli.sim.run_sim` (the one
run preamble of :mod:`pgflow_cli.run`), writes its log folder under
``DIR/logs/c<cell>-r<run>/`` and returns its row (:mod:`.results`).  Each
Dask worker keeps the meshes of the scenes it flew (:class:`SceneCache`,
put on the worker by :class:`SceneCachePlugin`), so the runs of a cell mesh
once per worker; the solver itself comes from pgflow's disk cache.
:func:`run_sweep` submits the runs not yet in ``DIR/runs.csv`` and writes
each row as it arrives: a task whose worker dies is run again elsewhere
(Dask reschedules it; its folder is emptied first), and each run is written
once, when its result first arrives.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import shutil
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from pgflow_cli.sweep.cells import RunSpec

log = logging.getLogger(__name__)

SCENES_PER_WORKER = 16        # meshes a worker keeps; a family's sweep flies a new scene every run
PLUGIN_NAME = "pgflow-scenes"
POLL_S = 0.05                 # how often the results are looked at while none has arrived
EXIT_CLEAN, EXIT_NOT_CLEAN, EXIT_REFUSED = 0, 1, 2


class SceneCache:
    """The building meshes (as flown, and grown for guidance) of the last few scenes, least recently used out."""

    def __init__(self, size: int = SCENES_PER_WORKER):
        self.size = size
        self.hits = self.misses = 0
        self._entries: OrderedDict[str, tuple[tuple, tuple]] = OrderedDict()

    @staticmethod
    def key(scenario) -> str:
        """What the meshes depend on: the buildings, the panel sizes, the standoff and the mesh files' folder."""
        from pgflow_cli.scenario.models import standoff

        guidance = scenario.guidance
        text = json.dumps([[b.model_dump(mode="json") for b in scenario.buildings], guidance.panel_size,
                           guidance.flow_panel_size, standoff(scenario), str(scenario.base_dir)], sort_keys=True)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    def build(self, scenario) -> tuple[tuple, tuple]:
        """(meshes, grown meshes) of ``scenario``: from the cache, or meshed and kept."""
        from pgflow_cli.geometry import scene_meshes
        from pgflow_cli.scenario.models import standoff

        key = self.key(scenario)
        if key in self._entries:
            self.hits += 1
            self._entries.move_to_end(key)
            return self._entries[key]
        self.misses += 1
        meshes = scene_meshes(scenario)
        grown = scene_meshes(scenario, standoff(scenario)) if scenario.buildings else ()
        self._entries[key] = meshes, grown
        while len(self._entries) > self.size:
            self._entries.popitem(last=False)
        return meshes, grown


def run_folder(out: Path, spec: RunSpec) -> Path:
    """Where run ``spec`` writes its log folder."""
    return Path(out) / "logs" / f"c{spec.cell:03d}-r{spec.run:04d}"


def fly_run(spec: RunSpec, out: Path, cache: SceneCache) -> dict:
    """Validate, simulate and report one run; its row (see :func:`pgflow_cli.sweep.results.row_of`)."""
    import yaml

    from pgflow_cli.guidance import Guidance
    from pgflow_cli.logs import read_events, read_log, read_meshes
    from pgflow_cli.report import flight_report
    from pgflow_cli.scenario.checks import scene_of
    from pgflow_cli.scenario.load import ScenarioError, Source
    from pgflow_cli.sim import run_sim
    from pgflow_cli.sweep.results import refusal_row, row_of

    started = time.perf_counter()
    folder = run_folder(out, spec)
    if folder.exists():               # a run begun by a worker that died: start it afresh
        shutil.rmtree(folder)
    path = spec.base_dir / Path(spec.label).name    # mesh files resolve beside the scenario
    try:
        scene = scene_of(Source.parse(path, yaml.safe_dump(spec.data, sort_keys=False)), cache.build)
        guidance = Guidance.from_scenario(scene.scenario, scene.guidance_meshes)
    except (ScenarioError, ValueError) as exc:
        # "<file>:<line>: key: problem" of a text the user never saw: the key and the problem say it all
        reason = re.sub(rf"^{re.escape(str(path))}(:\d+)?: ", "", str(exc))
        return refusal_row(spec, reason, time.perf_counter() - started)
    run = run_sim(scene.scenario, scene.meshes, duration_s=spec.duration_s, seed=spec.seed, out_dir=folder,
                  command_line=f"pgflow sweep (cell {spec.cell}, run {spec.run})", guidance=guidance)
    events = read_events(run.folder)
    report = flight_report(read_log(run.folder), read_meshes(run.folder), events)
    return row_of(spec, report, events, run.folder.relative_to(out).as_posix(), time.perf_counter() - started)


# ------------------------------------------------------------------------- Dask

def _plugin_class():
    """The worker plugin that gives each worker its :class:`SceneCache` (distributed imported only to sweep)."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class SceneCachePlugin(WorkerPlugin):
        name = PLUGIN_NAME

        def setup(self, worker) -> None:
            self.cache = SceneCache()

    return SceneCachePlugin


def run_task(spec: RunSpec, out: str) -> dict:
    """A run as a Dask task: :func:`fly_run` with the worker's scene cache."""
    from distributed import get_worker

    plugin = get_worker().plugins.get(PLUGIN_NAME)
    cache = getattr(plugin, "cache", None) or SceneCache()
    return fly_run(spec, Path(out), cache)


@dataclass(frozen=True)
class Engine:
    """Where the runs go: ``workers`` processes of an embedded LocalCluster (0: in this process, no Dask),
    or the Dask scheduler at ``scheduler`` (``tcp://host:port``)."""

    workers: int = 1
    scheduler: str | None = None
    host: str = "127.0.0.1"          # the embedded cluster listens on loopback only


def _client(engine: Engine):
    """(client, cluster or None): connected to ``engine``'s scheduler, or to a LocalCluster started here."""
    from distributed import Client

    if engine.scheduler is not None:
        return Client(engine.scheduler, timeout="10s"), None
    cluster = local_cluster(engine.workers, engine.host)
    return Client(cluster), cluster


def local_cluster(workers: int, host: str = "127.0.0.1"):
    """An embedded Dask cluster of ``workers`` one-thread processes, every server of it (the scheduler's
    HTTP one too, on a free port: 8787 may be another sweep's) listening on ``host`` only."""
    from distributed import LocalCluster

    return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host=host,
                        dashboard_address=f"{host}:0", silence_logs=logging.ERROR)


def run_sweep(specs: Sequence[RunSpec], out: Path, engine: Engine,
              on_row: Callable[[dict], None] = lambda row: None,
              on_start: Callable[[object], None] = lambda client: None,
              stop: threading.Event | None = None) -> int:
    """Fly ``specs`` (those not to be skipped already) and hand each row to ``on_row`` as it arrives.

    Returns how many runs were lost (their task failed on every worker it was tried on: Dask's
    ``allowed-failures``); ``on_start`` gets the Dask client once the runs are submitted (tests kill a worker).
    Once ``stop`` is set (Ctrl-C) no run starts: in process the run under way finishes first; on a cluster
    the runs not yet arrived are cancelled (their rows are not written, so ``--resume`` runs them).
    """
    out = Path(out).resolve()
    stop = stop or threading.Event()
    if engine.scheduler is None and engine.workers == 0:
        cache = SceneCache()
        for spec in specs:
            if stop.is_set():
                break
            on_row(fly_run(spec, out, cache))
        return 0
    from distributed import as_completed

    client, cluster = _client(engine)
    lost = 0
    try:
        client.register_plugin(_plugin_class()(), name=PLUGIN_NAME)
        tag = hashlib.sha256(str(out).encode("utf-8")).hexdigest()[:8]
        futures = [client.submit(run_task, spec, str(out), key=f"pgflow-run-{tag}-c{spec.cell}-r{spec.run}",
                                 pure=False, retries=1) for spec in specs]
        on_start(client)
        arriving = as_completed(futures)
        while not arriving.is_empty() and not stop.is_set():
            batch = arriving.next_batch(block=False)
            if not batch:
                stop.wait(POLL_S)
            for future in batch:
                try:
                    row = future.result()
                except Exception as exc:      # noqa: BLE001 - a task that failed everywhere: counted, not fatal
                    lost += 1
                    log.warning("%s: lost (%s: %s)", future.key, type(exc).__name__, exc)
                else:
                    on_row(row)
                future.release()
        if stop.is_set():
            client.cancel([future for future in futures if not future.done()])
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return lost
