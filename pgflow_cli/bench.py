"""``pgflow bench``: the guidance step's speed and accuracy, against the paper's algorithm as written.

A guidance step is :meth:`Guidance.commands` for every drone from their
positions and goals: the onsets, the batched solve of all drones' panel
densities and the evaluation of the flow at every drone. Each case runs the
same step through :class:`ReferenceGuidance`, a straightforward version of the
paper's algorithm (per drone: build its right-hand side, ``numpy.linalg.solve``
on the full exactly assembled matrix, the exact kernel at its position), and
reports the speed-up and the largest angle between the two methods' commands.
The machine's GEMM rate at each case's solve shape stands beside the rate the
step achieves on its 2 N n^2 solve flops.

Scenes are generated deterministically: blocks and hexagonal towers of about
200 panels each at the default panel size, on a square grid, never touching;
drones and goals at random free positions from a fixed seed.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Sequence

import numpy as np

from pgflow_cli.flow import ground_images, point_source_velocity, source_triangle_velocity
from pgflow_cli.guidance import Guidance
from pgflow_cli.scenario.models import Drone, GuidanceConfig

log = logging.getLogger(__name__)

#: The issue's grid of cases: drones x buildings.
DRONE_COUNTS = (1, 10, 50, 100)
BUILDING_COUNTS = (1, 3, 10)

#: The bench city's two building types: a square block (x, y, height) and a
#: hexagonal tower (sides, circumradius, height), m. At the default 0.25 m
#: panel size each has about 200 panels once its ground faces are dropped.
BLOCK_SIZE_M = (0.6, 0.6, 1.2)
TOWER_SHAPE = (6, 0.4, 1.2)

#: Grid spacing of the buildings' centres, m: 2.4 m gaps, about two building
#: heights (so the coupled solve matters, yet far buildings are separable).
PITCH_M = 3.0

#: Drones and goals keep at least this horizontal distance from a building's
#: bounding circle when below its roof plus this margin, m.
CLEARANCE_M = 0.3

#: Heights of the drones and goals, m.
FLIGHT_BAND_M = (0.3, 1.8)

#: The free region extends this far beyond the outermost buildings' centres, m.
MARGIN_M = PITCH_M / 2.0


@dataclass(frozen=True)
class BenchPlan:
    """What a bench run measures, and how long.

    cases : (drones, buildings) of the coupled solve against the reference
    scale, scale_errors : (drones, buildings) timed in the scale mode, and compared with the coupled solve
    repeats : timed repetitions of each step, after a warm-up step
    reference_budget_s : reference work per case, s; beyond it the reference runs on its first k drones
        only and its step time is scaled by N / k (its work per drone is the same for every drone)
    gemm_size, gemm_repeats : the headline GEMM's square size and repetitions
    """

    cases: tuple[tuple[int, int], ...]
    scale: tuple[tuple[int, int], ...]
    scale_errors: tuple[tuple[int, int], ...]
    repeats: int
    reference_budget_s: float
    gemm_size: int
    gemm_repeats: int


FULL_PLAN = BenchPlan(cases=tuple((d, b) for b in BUILDING_COUNTS for d in DRONE_COUNTS), scale=((1000, 100),),
                      scale_errors=((100, 10), (200, 20)), repeats=21, reference_budget_s=30.0,
                      gemm_size=2048, gemm_repeats=5)
#: ``--quick``: the grid's smallest and largest scenes, a quarter of the scale mode's city, shorter measurements.
QUICK_PLAN = BenchPlan(cases=tuple((d, b) for b in (1, 10) for d in (1, 10, 100)), scale=((1000, 25),),
                       scale_errors=((100, 10),), repeats=5, reference_budget_s=0.5, gemm_size=1024, gemm_repeats=3)

_CANDIDATE_BATCH = 4096

#: The drones x buildings grid runs the full coupled solve; the scale mode has its own cases.
COUPLED = GuidanceConfig(solver="coupled")
SCALE = GuidanceConfig(solver="scale")


# ------------------------------------------------------------------ scenes

@dataclass(frozen=True, eq=False)
class BenchScene:
    """A generated bench scene.

    triangles : (n, 3, 3) float, every building's panels (ground faces included), m
    centers : (b, 2) float, the buildings' base centres, m
    positions, goals : (N, 3) float, drones and their goals, m
    """

    triangles: np.ndarray
    centers: np.ndarray
    positions: np.ndarray
    goals: np.ndarray

    @property
    def buildings(self) -> int:
        return len(self.centers)

    def drones(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """The first ``count`` drones' positions and goals, (count, 3) each."""
        return self.positions[:count], self.goals[:count]


def _building_types(panel_size: float) -> list[tuple[np.ndarray, float, float]]:
    """(triangles (t, 3, 3) centred on the z axis, bounding radius m, height m) of each building type."""
    from pgflow_cli import geometry

    block = geometry.box(BLOCK_SIZE_M, panel_size)
    sides, radius, height = TOWER_SHAPE
    tower = geometry.prism(sides, radius, height, panel_size)
    return [(block.triangles, math.hypot(*BLOCK_SIZE_M[:2]) / 2.0, BLOCK_SIZE_M[2]),
            (tower.triangles, radius, height)]


def grid_centers(buildings: int, pitch_m: float = PITCH_M) -> np.ndarray:
    """(b, 2) base centres of b buildings on a square grid of ``pitch_m``, row by row, m."""
    columns = max(1, math.ceil(math.sqrt(buildings)))
    index = np.arange(buildings)
    return np.column_stack([index % columns, index // columns]).astype(float) * pitch_m


def free_positions(count: int, centers: np.ndarray, radii: np.ndarray, heights: np.ndarray,
                   rng: np.random.Generator) -> np.ndarray:
    """(count, 3) uniform random points of the free region around the buildings, m.

    centers (b, 2), radii (b,) bounding radii and heights (b,) of the
    buildings, m. A point is free when it keeps CLEARANCE_M horizontally
    from every building's bounding circle or is CLEARANCE_M above its roof.
    """
    low = np.append(centers.min(axis=0) - MARGIN_M, FLIGHT_BAND_M[0])
    high = np.append(centers.max(axis=0) + MARGIN_M, FLIGHT_BAND_M[1])
    found: list[np.ndarray] = []
    total = 0
    while total < count:
        candidates = rng.uniform(low, high, size=(_CANDIDATE_BATCH, 3))
        horizontal = np.linalg.norm(candidates[:, None, :2] - centers[None], axis=2)
        blocked = (horizontal < radii + CLEARANCE_M) & (candidates[:, None, 2] < heights + CLEARANCE_M)
        free = candidates[~blocked.any(axis=1)]
        found.append(free)
        total += len(free)
    return np.concatenate(found)[:count]


def bench_scene(buildings: int, drones: int, *, seed: int = 0,
                panel_size: float = GuidanceConfig().panel_size, pitch_m: float = PITCH_M) -> BenchScene:
    """A deterministic bench scene: ``buildings`` on a grid, ``drones`` with goals at free positions.

    Even-numbered buildings are blocks, odd ones towers, each turned by a
    different yaw. The same arguments always give the same scene; the first
    k drones of a scene are the drones of the same scene with k drones.
    """
    if buildings < 1 or drones < 1:
        raise ValueError(f"a bench scene needs at least one building and one drone, got {buildings} and {drones}")
    types = _building_types(panel_size)
    centers = grid_centers(buildings, pitch_m)
    kinds = np.arange(buildings) % len(types)
    # a golden-angle yaw per building: no two neighbours aligned, the same every run
    yaws = np.arange(buildings) * math.pi * (3.0 - math.sqrt(5.0))
    placed = []
    for (x, y), kind, yaw in zip(centers, kinds, yaws):
        c, s = math.cos(yaw), math.sin(yaw)
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        placed.append(types[kind][0] @ rotation.T + np.array([x, y, 0.0]))
    radii = np.array([types[k][1] for k in kinds])
    heights = np.array([types[k][2] for k in kinds])
    # separate streams, so that the first k drones and goals do not depend on the count
    positions = free_positions(drones, centers, radii, heights, np.random.default_rng([seed, 0]))
    goals = free_positions(drones, centers, radii, heights, np.random.default_rng([seed, 1]))
    return BenchScene(triangles=np.concatenate(placed), centers=centers, positions=positions, goals=goals)


# --------------------------------------------------------------- reference

class ReferenceGuidance:
    """The paper's algorithm as written: one drone at a time, nothing precomputed but the matrix.

    guidance : the Guidance whose panels (``guidance.triangles``), ``config``
        and command law it shares.
    drone_radii : (N,) float collision radii, m (None: the default Drone radius).

    The matrix is assembled with the exact kernel everywhere (a_ii = 1/2,
    with the ground, each panel's mirror image added). For each drone k its
    onset (free stream, its goal's sink, every other drone's source, images
    where the ground is on) gives the right-hand side at the centroids;
    ``numpy.linalg.solve`` on the full matrix gives sigma_k; the flow at x_k
    is the onset there plus the exact kernel of every panel (and image).
    """

    def __init__(self, guidance: Guidance, drone_radii: np.ndarray | None = None):
        self.guidance = guidance
        self.config = guidance.config
        self._radii = None if drone_radii is None else np.asarray(drone_radii, dtype=float).reshape(-1)
        self._freestream = np.array(self.config.freestream, dtype=float)
        self.panels = panels = guidance.triangles
        if len(panels):
            self.centroids = panels.mean(axis=1)
            cross = np.cross(panels[:, 1] - panels[:, 0], panels[:, 2] - panels[:, 0])
            self.normals = cross / np.linalg.norm(cross, axis=1, keepdims=True)
            self.sources = np.concatenate([panels, _mirrored(panels)]) if self.config.ground else panels
            self.matrix = self._assemble()

    def _assemble(self) -> np.ndarray:
        """(n, n) a_ij = v_j(c_i) . n_i by the exact kernel, a_ii = 1/2, images folded in."""
        n = len(self.panels)
        rows_per_chunk = max(1, (1 << 21) // len(self.sources))
        matrix = np.empty((n, len(self.sources)))
        for start in range(0, n, rows_per_chunk):
            rows = slice(start, min(start + rows_per_chunk, n))
            velocity = source_triangle_velocity(self.centroids[rows], self.sources)
            matrix[rows] = np.einsum("rsd,rd->rs", velocity, self.normals[rows])
        matrix[np.arange(n), np.arange(n)] = 0.5
        return matrix[:, :n] + matrix[:, n:] if self.config.ground else matrix

    def _radius(self, count: int) -> np.ndarray:
        if self._radii is None:
            return np.full(count, Drone.model_fields["radius"].default)
        return self._radii

    def _elements(self, k: int, x: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Drone k's point elements: sources (s, 3) and strengths (s,), images included."""
        cfg = self.config
        radii = self._radius(len(x))
        sources = [g[k:k + 1]]
        strengths = [np.array([-cfg.target_strength * np.linalg.norm(x[k] - g[k]) ** 3])]
        if cfg.ground and cfg.mirror_goals:
            sources.append(ground_images(g[k:k + 1]))
            strengths.append(strengths[0])
        others = np.delete(np.arange(len(x)), k)
        distance = np.maximum(np.linalg.norm(x[others] - x[k], axis=1), radii[others] + radii[k])
        vehicle = cfg.vehicle_strength / distance ** 3
        sources.append(x[others])
        strengths.append(vehicle)
        if cfg.ground:
            sources.append(ground_images(x[others]))
            strengths.append(vehicle)
        return np.concatenate(sources), np.concatenate(strengths)

    def flow_of(self, k: int, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """(3,) total flow at drone k of positions, goals (N, 3), m/s."""
        x = np.asarray(positions, dtype=float)
        g = np.asarray(goals, dtype=float)
        sources, strengths = self._elements(k, x, g)
        flow = self._freestream + point_source_velocity(x[k:k + 1], sources, strengths)[0]
        if len(self.panels):
            onset = self._freestream + point_source_velocity(self.centroids, sources, strengths)   # (n, 3)
            rhs = -np.einsum("nd,nd->n", onset, self.normals)
            sigma = np.linalg.solve(self.matrix, rhs)
            if self.config.ground:
                sigma = np.concatenate([sigma, sigma])
            flow = flow + sigma @ source_triangle_velocity(x[k:k + 1], self.sources)[0]
        return flow

    def flow(self, positions: np.ndarray, goals: np.ndarray, drones: Sequence[int] | None = None) -> np.ndarray:
        """(k, 3) total flow at the given drones (default: all) of positions, goals (N, 3), m/s."""
        index = range(len(positions)) if drones is None else drones
        return np.array([self.flow_of(k, positions, goals) for k in index]).reshape(-1, 3)


def _mirrored(triangles: np.ndarray) -> np.ndarray:
    """Mirror images about z = 0 of triangles (n, 3, 3), vertex order reversed to keep them outward."""
    image = triangles[:, ::-1].copy()
    image[..., 2] *= -1.0
    return image


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(k,) angles between vectors a and b (k, 3), degrees; 0 where either is zero."""
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    dot = np.einsum("kd,kd->k", a, b)
    both = (np.linalg.norm(a, axis=1) > 0.0) & (np.linalg.norm(b, axis=1) > 0.0)
    return np.where(both, np.degrees(np.arctan2(cross, dot)), 0.0)


# ------------------------------------------------------------------ timing

def timed(step: Callable[[], object], repeats: int, *, warm_up: bool = True) -> np.ndarray:
    """(repeats,) wall seconds of ``step()``, after one untimed warm-up call unless ``warm_up`` is False."""
    if warm_up:
        step()
    out = np.empty(repeats)
    for r in range(repeats):
        start = time.perf_counter()
        step()
        out[r] = time.perf_counter() - start
    return out


def gemm_gflops(m: int, k: int, n: int, *, dtype=np.float32, repeats: int = 5) -> float:
    """The machine's measured rate of one (m, k) @ (k, n) matrix product, GFLOP/s (median of repeats)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((m, k)).astype(dtype)
    b = rng.standard_normal((k, n)).astype(dtype)
    seconds = float(np.median(timed(lambda: a @ b, repeats)))
    return 2.0 * m * k * n / seconds / 1e9


# ------------------------------------------------------------------ results

@dataclass(frozen=True)
class CaseResult:
    """One case of the drones x buildings grid.

    median_s, p95_s : the guidance step (all drones' commands), s
    reference_s : the reference's step, s, scaled from its first
        ``reference_drones`` drones when fewer than ``drones`` were run
    max_angle_deg : the largest angle between the two methods' commands
        over the drones the reference ran for
    kept_fraction : the share of A^-T's n^2 numbers the solve multiplies with
    gemm_gflops : the machine's float32 GEMM rate at the solve's shape
        (drones, panels) @ (panels, panels); step_gflops: 2 N n^2 / median_s
        (the dense solve's flops over the whole step)
    """

    drones: int
    buildings: int
    panels: int
    solver: str
    median_s: float
    p95_s: float
    repeats: int
    reference_s: float
    reference_drones: int
    speedup: float
    max_angle_deg: float
    kept_fraction: float
    gemm_gflops: float
    step_gflops: float


@dataclass(frozen=True)
class ScaleResult:
    """The scale mode's step on a large scene: median_s, p95_s over ``repeats``, rate_hz = 1 / median_s."""

    drones: int
    buildings: int
    panels: int
    median_s: float
    p95_s: float
    repeats: int
    rate_hz: float


@dataclass(frozen=True)
class ScaleError:
    """The scale mode against the full coupled solve on a scene both handle: angles between their commands."""

    drones: int
    buildings: int
    panels: int
    max_angle_deg: float
    mean_angle_deg: float


@dataclass(frozen=True)
class BenchReport:
    """Everything ``pgflow bench`` measured; ``as_dict()`` is its JSON form."""

    quick: bool
    gemm_size: int
    gemm_f32_gflops: float
    gemm_f64_gflops: float
    cases: tuple[CaseResult, ...]
    scale: tuple[ScaleResult, ...]
    scale_errors: tuple[ScaleError, ...]
    notes: tuple[str, ...] = field(default=())

    def as_dict(self) -> dict:
        return asdict(self)


# ------------------------------------------------------------------ running

def _reference_commands(guidance: Guidance, reference: ReferenceGuidance, positions: np.ndarray,
                        goals: np.ndarray, budget_s: float, repeats: int) -> tuple[np.ndarray, float, int]:
    """The reference's commands for its first k drones, its step time (scaled to all drones if k < N), and k.

    After one untimed warm-up drone, drones are run one by one until
    ``budget_s`` is spent (at least one); when all were run, whole steps are
    repeated while the budget lasts (up to ``repeats``) and the median taken.
    """
    reference.flow_of(0, positions, goals)
    flows, spent = [], 0.0
    for k in range(len(positions)):
        start = time.perf_counter()
        flows.append(reference.flow_of(k, positions, goals))
        spent += time.perf_counter() - start
        if spent >= budget_s:
            break
    done = len(flows)
    commands = guidance.commands_from_flow(positions[:done], goals[:done], np.array(flows))
    if done < len(positions):
        return commands, spent * len(positions) / done, done
    steps = [spent]
    while len(steps) < repeats and sum(steps) < budget_s:
        steps.append(float(timed(lambda: reference.flow(positions, goals), 1, warm_up=False)[0]))
    return commands, float(np.median(steps)), done


def _case(guidance: Guidance, reference: ReferenceGuidance, scene: BenchScene, drones: int,
          repeats: int, budget_s: float) -> CaseResult:
    x, g = scene.drones(drones)
    fast = guidance.commands(x, g)
    seconds = timed(lambda: guidance.commands(x, g), repeats)
    ref_commands, ref_s, ref_drones = _reference_commands(guidance, reference, x, g, budget_s, repeats)
    n = len(guidance.triangles)
    median = float(np.median(seconds))
    return CaseResult(
        drones=drones, buildings=scene.buildings, panels=n, solver=guidance.method,
        median_s=median, p95_s=float(np.percentile(seconds, 95)), repeats=repeats,
        reference_s=ref_s, reference_drones=ref_drones, speedup=ref_s / median,
        max_angle_deg=float(angle_deg(fast[:ref_drones], ref_commands).max()),
        kept_fraction=guidance.inverse_entries / n ** 2,
        gemm_gflops=gemm_gflops(drones, n, n, repeats=repeats),
        step_gflops=2.0 * drones * n * n / median / 1e9)


def _scale(drones: int, buildings: int, repeats: int, seed: int) -> ScaleResult:
    """Time the scale mode's step on drones x buildings."""
    scene = bench_scene(buildings, drones, seed=seed)
    guidance = Guidance(scene.triangles, SCALE)
    x, g = scene.drones(drones)
    seconds = timed(lambda: guidance.commands(x, g), repeats)
    median = float(np.median(seconds))
    return ScaleResult(drones=drones, buildings=buildings, panels=len(guidance.triangles), median_s=median,
                       p95_s=float(np.percentile(seconds, 95)), repeats=repeats, rate_hz=1.0 / median)


def _scale_error(drones: int, buildings: int, seed: int, coupled: Guidance | None) -> ScaleError:
    """The scale mode's commands against the coupled solve's (``coupled``, or built here) on drones x buildings."""
    scene = bench_scene(buildings, drones, seed=seed)
    exact = coupled or Guidance(scene.triangles, COUPLED)
    x, g = scene.drones(drones)
    angles = angle_deg(Guidance(scene.triangles, SCALE).commands(x, g), exact.commands(x, g))
    return ScaleError(drones=drones, buildings=buildings, panels=len(exact.triangles),
                      max_angle_deg=float(angles.max()), mean_angle_deg=float(angles.mean()))


def run_bench(*, quick: bool = False, cases: Sequence[tuple[int, int]] | None = None,
              scale: Sequence[tuple[int, int]] | None = None, scale_errors: Sequence[tuple[int, int]] | None = None,
              seed: int = 0, gemm_size: int | None = None,
              progress: Callable[[str], None] | None = None) -> BenchReport:
    """Run the FULL_PLAN, or the QUICK_PLAN when ``quick``; cases, scale, scale_errors and gemm_size
    replace the plan's when given. progress is called with a short description before each measurement."""
    def say(message: str) -> None:
        log.debug("bench: %s", message)
        if progress is not None:
            progress(message)

    plan = QUICK_PLAN if quick else FULL_PLAN
    repeats, budget = plan.repeats, plan.reference_budget_s
    cases, scale = plan.cases if cases is None else cases, plan.scale if scale is None else scale
    scale_errors = plan.scale_errors if scale_errors is None else scale_errors
    gemm_size = plan.gemm_size if gemm_size is None else gemm_size
    say(f"GEMM {gemm_size}^3")
    gemm32 = gemm_gflops(gemm_size, gemm_size, gemm_size, dtype=np.float32, repeats=plan.gemm_repeats)
    gemm64 = gemm_gflops(gemm_size, gemm_size, gemm_size, dtype=np.float64, repeats=plan.gemm_repeats)
    results = []
    coupled: dict[int, Guidance] = {}
    for buildings in sorted({b for _, b in cases}):
        counts = sorted(d for d, b in cases if b == buildings)
        scene = bench_scene(buildings, max(counts), seed=seed)
        say(f"{buildings} buildings: assembling and factorizing")
        guidance = Guidance(scene.triangles, COUPLED)
        coupled[buildings] = guidance
        reference = ReferenceGuidance(guidance)
        for drones in counts:
            say(f"{drones} drones x {buildings} buildings")
            results.append(_case(guidance, reference, scene, drones, repeats, budget))
    scale_results = []
    for drones, buildings in scale:
        say(f"scale mode: {drones} drones x {buildings} buildings")
        scale_results.append(_scale(drones, buildings, repeats, seed))
    errors = []
    for drones, buildings in scale_errors:
        say(f"scale mode against the coupled solve: {drones} drones x {buildings} buildings")
        errors.append(_scale_error(drones, buildings, seed, coupled.get(buildings)))
    notes = []
    partial = [r for r in results if r.reference_drones < r.drones]
    if partial:
        notes.append(f"~ the reference timed on its first k drones and scaled by N / k ({budget:g} s per case): "
                     + ", ".join(f"{r.drones}x{r.buildings} on {r.reference_drones}" for r in partial))
    return BenchReport(quick=quick, gemm_size=gemm_size, gemm_f32_gflops=gemm32, gemm_f64_gflops=gemm64,
                       cases=tuple(results), scale=tuple(scale_results), scale_errors=tuple(errors),
                       notes=tuple(notes))
