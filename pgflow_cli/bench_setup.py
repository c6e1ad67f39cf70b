"""`pgflow bench --setup`: what guidance's set-up costs, cold and from the disk cache, by panel count.

Each case meshes a scene's grown bodies, then times ``Guidance`` built from
them with the disk cache off (cold) and, for the issue's ten-box scene, read
back from a fresh cache folder (warm), with the peak of the memory numpy
allocated during a second, traced build (tracemalloc slows the first). Cases: one 1.9 x 1.9 x 2.55 m
grown block at the flow panel size that gives about 2 000, 5 000 and 20 000
panels (the old dense path, solver ``exact``, timed beside where it fits), and
ten 1 x 1 x 2 m boxes at panel_size 0.3 with the automatic flow panel size and
100 drones, whose step is timed too. The machine's load (os.getloadavg) is
reported with the figures: it is shared.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
import tracemalloc
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np

from pgflow_cli.bench import bench_scene, timed

#: Target panel counts of the one-block cases; the old dense path is timed up to REFERENCE_PANELS.
PANEL_TARGETS = (2000, 5000, 20000)
REFERENCE_PANELS = 2500
BLOCK_M = (1.9, 1.9, 2.55)          # a 1 x 1 x 2 m box grown by 0.45 m (no roof growth above the ground)


@dataclass(frozen=True)
class SetupResult:
    """One case: its panels, the cold set-up (s) and peak numpy memory (MiB), or why it was not built."""

    case: str
    panels: int
    method: str
    cold_s: float | None
    peak_mib: float | None
    reference_s: float | None = None
    warm_s: float | None = None
    step_ms: float | None = None
    refused: str = ""


@dataclass(frozen=True)
class SetupReport:
    load: tuple[float, float, float]
    results: tuple[SetupResult, ...]

    def as_dict(self) -> dict:
        return {"load": list(self.load), "results": [asdict(r) for r in self.results]}


def _cache_off(value: str | None):
    previous = os.environ.get("PGFLOW_CACHE_DIR")
    os.environ["PGFLOW_CACHE_DIR"] = "off" if value is None else value
    return previous


def _restore(previous: str | None) -> None:
    if previous is None:
        os.environ.pop("PGFLOW_CACHE_DIR", None)
    else:
        os.environ["PGFLOW_CACHE_DIR"] = previous


def _built(make: Callable[[], object], cache: str | None = None, traced: bool = True) -> tuple[object, float, float]:
    """(the object, wall seconds, peak MiB numpy allocated) of ``make()`` with the cache at ``cache`` (None: off).

    The time comes from a run of its own: tracemalloc slows Python-heavy code (a cache read by 2-3x), so
    with ``traced`` the peak is taken from a second, traced build.
    """
    previous = _cache_off(cache)
    try:
        start = time.perf_counter()
        made = make()
        seconds = time.perf_counter() - start
        peak = math.nan
        if traced:
            tracemalloc.start()
            try:
                make()
                peak = tracemalloc.get_traced_memory()[1] / 2**20
            finally:
                tracemalloc.stop()
    finally:
        _restore(previous)
    return made, seconds, peak


def _block(panels: int) -> np.ndarray:
    """(n, 3, 3) triangles of the grown block meshed to about ``panels`` panels, 5 cm off the ground."""
    from pgflow_cli.geometry import box

    x, y, z = BLOCK_M
    area = 2.0 * (x * y + x * z + y * z)
    mesh = box(BLOCK_M, math.sqrt(2.6 * area / panels))
    mesh.apply_translation([0.0, 0.0, 0.05])
    return mesh.triangles


def _block_case(target: int) -> SetupResult:
    from pgflow_cli.geometry.budget import MAX_GUIDANCE_PANELS
    from pgflow_cli.guidance import Guidance
    from pgflow_cli.scenario.models import GuidanceConfig

    triangles = _block(target)
    case = f"one block, ~{target:,} panels"
    if len(triangles) > MAX_GUIDANCE_PANELS:
        return SetupResult(case, len(triangles), "-", None, None,
                           refused=f"over MAX_GUIDANCE_PANELS ({MAX_GUIDANCE_PANELS:,}): refused by check and sim")
    guidance, seconds, peak = _built(lambda: Guidance(triangles, GuidanceConfig()))
    reference = None
    if len(triangles) <= REFERENCE_PANELS:
        reference = _built(lambda: Guidance(triangles, GuidanceConfig(solver="exact")), traced=False)[1]
    return SetupResult(case, len(triangles), guidance.method, seconds, peak, reference_s=reference)


def _city_case() -> SetupResult:
    """The issue's scene: ten 1 x 1 x 2 m boxes at panel_size 0.3 (flow panel size auto), 100 drones."""
    from pgflow_cli.geometry import scene_meshes
    from pgflow_cli.guidance import Guidance
    from pgflow_cli.scenario import standoff
    from pgflow_cli.scenario.models import Scenario

    scene = bench_scene(10, 100, panel_size=0.3)
    boxes = [{"name": f"b{i}", "shape": "box", "size": [1, 1, 2], "center": [float(x), float(y), 0.0]}
             for i, (x, y) in enumerate(scene.centers)]
    drones = [{"name": f"d{i}", "start": p.tolist(), "goals": [g.tolist()]}
              for i, (p, g) in enumerate(zip(scene.positions, scene.goals))]
    low = scene.centers.min(axis=0) - 3.0
    high = scene.centers.max(axis=0) + 3.0
    scenario = Scenario.model_validate({"name": "setup", "guidance": {"panel_size": 0.3}, "buildings": boxes,
                                        "drones": drones,
                                        "arena": {"bounds": [[*low.tolist(), 0.0], [*high.tolist(), 4.0]]}})

    def build():
        scene_meshes.cache_clear()
        return Guidance.from_scenario(scenario, scene_meshes(scenario, standoff(scenario)))

    guidance, seconds, peak = _built(build)
    with tempfile.TemporaryDirectory() as folder:
        _built(build, folder, traced=False)
        warm = _built(lambda: Guidance.from_scenario(scenario, scene_meshes(scenario, standoff(scenario))), folder,
                      traced=False)[1]
    with guidance.threads():
        step = timed(lambda: guidance.commands(scene.positions, scene.goals), 20)
    return SetupResult("ten 1x1x2 m boxes, panel_size 0.3, 100 drones", len(guidance.triangles), guidance.method,
                       seconds, peak, warm_s=warm, step_ms=1e3 * float(np.median(step)))


def run_setup_bench(progress: Callable[[str], None] = lambda message: None, *,
                    targets: tuple[int, ...] = PANEL_TARGETS, city: bool = True) -> SetupReport:
    """The one-block cases at ``targets`` panels and (``city``) the ten-box scene; ``progress`` hears which runs."""
    results = []
    for target in targets:
        progress(f"set-up, one block of ~{target:,} panels")
        results.append(_block_case(target))
    if city:
        progress("set-up, ten boxes and 100 drones")
        results.append(_city_case())
    return SetupReport(load=os.getloadavg(), results=tuple(results))
