"""The PGFlow guidance law for many vehicles among buildings (paper section III): flow, commands, surface guard.

Vehicle k's onset (:mod:`pgflow_cli.guidance.onsets`: the free stream, its
goal's sink, the other vehicles' sources) and the buildings' response to it
(:mod:`pgflow_cli.guidance.responses`) add up to the guidance flow at x_k
(its own source excluded). With the ground on, the buildings and the
vehicles' sources have mirror images about z = 0, so neither pushes flow
through the ground; the goal sinks are not mirrored unless
guidance.mirror_goals: a sink above the ground only ever draws flow up, out
of it, and its image would bend every long, low flight down toward the
ground (measured: an 8 m flight at 1 m dips to 0.31 m).

Commands are the flow direction times the cruise speed, ramped down
linearly inside the braking distance. Potential flow has stagnation points
(a drone straight in front of a wall, two drones head-on): where the flow
at a drone is weak compared with its goal's attraction, or points almost
straight away from the goal, a uniform sideways onset (to the left of the
goal direction, horizontal) is blended in. It is itself a potential-flow
onset with its own building response, so the tie-break never steers into a
building, and it depends only on the inputs: same inputs, same command.

For up to flow.batched.COMPILED_ROWS vehicles the coupled step, the command
law and the surface guard run in flow.compiled's numba kernels (the same
arithmetic in a few calls instead of a few hundred numpy calls; the numpy
code stays as their twin and as the path without numba or with PGFLOW_JIT=off).
The response is built (or read from the disk cache) and the BLAS threads
capped by :mod:`pgflow_cli.guidance.build`, which holds those effects.
"""

from __future__ import annotations

import copy
import logging
from typing import TYPE_CHECKING, Sequence

import numpy as np

from pgflow_cli.flow import COINCIDENT_SQ, FOUR_PI, VERTICAL_SINE, ground_faces, ground_images
from pgflow_cli.flow.batched import COMPILED_ROWS, SINGLE, compiled_kernels
from pgflow_cli.guidance.build import BlasThreads, cached_response, solver_method
from pgflow_cli.guidance.onsets import Onsets
from pgflow_cli.guidance.responses import box_distance
from pgflow_cli.scenario.models import Drone, GuidanceConfig, standoff

if TYPE_CHECKING:
    import trimesh

    from pgflow_cli.flow.hierarchical import Progress
    from pgflow_cli.scenario.models import Scenario

log = logging.getLogger(__name__)

_UP = np.array([0.0, 0.0, 1.0])
_EAST = np.array([1.0, 0.0, 0.0])


class _SurfaceGuard:
    """The signed distance to the nearest guidance body, each body's field asked only near its convex hull.

    bodies : closed meshes (rebuilt from the triangles (n, 3, 3), split into
    connected parts, if None). A point is at least as far from a body as
    from its bounding box, and as the body's
    :class:`pgflow_cli.geometry.HullBounds` says: the boxes screen first
    (cheap for thousands of drones among hundreds of bodies), the hull bounds
    then the points the boxes let through.
    """

    def __init__(self, triangles: np.ndarray, bodies):
        import trimesh

        from pgflow_cli.geometry import ClearanceField, HullBounds

        if bodies is None:
            whole = trimesh.Trimesh(triangles.reshape(-1, 3), np.arange(3 * len(triangles)).reshape(-1, 3),
                                    process=True)
            bodies = whole.split(only_watertight=False)
        self._fields = [ClearanceField([body]) for body in bodies]
        self._boxes = np.array([body.bounds for body in bodies], dtype=float).reshape(-1, 2, 3)
        self._hulls = HullBounds(bodies)

    def nearest(self, x: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows, distance, outward): the points of x (N, 3) within ``reach`` of a body's hull, their signed
        distance (k,) to the nearest such body (negative inside) and its outward direction (k, 3)."""
        kernels = compiled_kernels()
        if kernels is not None:
            close = kernels.near_bodies(np.ascontiguousarray(x, dtype=float), self._boxes, *self._hulls.planes, reach)
            rows = np.nonzero(close.any(axis=1))[0]
            close = close[rows]
        else:
            rows = np.nonzero((box_distance(x, self._boxes) < reach).any(axis=1))[0]
            close = self._hulls(x[rows]) < reach                                     # (rows, b)
            keep = close.any(axis=1)
            rows, close = rows[keep], close[keep]
        if not len(rows):
            return rows, np.zeros(0), np.zeros((0, 3))
        distance, outward = np.full(len(rows), np.inf), np.zeros((len(rows), 3))
        for b in np.nonzero(close.any(axis=0))[0]:
            at = np.nonzero(close[:, b])[0]
            if kernels is not None:
                d, u = kernels.signed_distance(np.ascontiguousarray(x[rows[at]], dtype=float),
                                               *self._fields[b].kernel_arrays)
            else:
                d, u = self._fields[b].nearest(x[rows[at]])
            better = d < distance[at]
            distance[at[better]], outward[at[better]] = d[better], u[better]
        return rows, distance, outward


def _point_flow_each(x: np.ndarray, sources: np.ndarray, strengths: np.ndarray) -> np.ndarray:
    """(N, 3): at each x_k, only source k (N, 3) of strength strengths[k]; nothing within 1 micrometre."""
    delta = x - sources
    dist_sq = np.einsum("kd,kd->k", delta, delta)
    far = dist_sq > COINCIDENT_SQ
    scale = np.where(far, strengths, 0.0) / (FOUR_PI * np.where(far, dist_sq, 1.0) ** 1.5)
    return scale[:, None] * delta


def stall_terms(x: np.ndarray, g: np.ndarray, flow: np.ndarray, target_strength: float, stall_ratio: float,
                cos_stall: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(distance (N,), attraction (N,), stall (N,), left (N, 3)): the command law's first half (flow.compiled.stall).

    The distance to the goal, the goal sink's speed there, how far the flow
    has stalled (0 to 1: weak against that attraction, or pointing away from
    the goal) and the unit horizontal left of the goal direction (east where
    the goal is straight above or below).
    """
    to_goal = g - x
    distance = np.linalg.norm(to_goal, axis=1)
    en_route = distance > 0.0
    goal_dir = to_goal / np.where(en_route, distance, 1.0)[:, None]
    attraction = target_strength * distance / FOUR_PI          # the goal sink's speed at the vehicle
    flow_speed = np.linalg.norm(flow, axis=1)
    moving = flow_speed > 0.0
    weak = np.clip(1.0 - flow_speed / (stall_ratio * np.where(en_route, attraction, 1.0)), 0.0, 1.0)
    away = -np.einsum("nd,nd->n", flow, goal_dir) / np.where(moving, flow_speed, 1.0)
    backwards = np.clip((away - cos_stall) / max(1.0 - cos_stall, np.finfo(float).eps), 0.0, 1.0)
    stall = np.where(en_route, np.maximum(weak, np.where(moving, backwards, 0.0)), 0.0)
    left = np.cross(_UP, goal_dir)
    left_norm = np.linalg.norm(left, axis=1)
    left = np.where((left_norm >= VERTICAL_SINE)[:, None], left / np.maximum(left_norm, VERTICAL_SINE)[:, None],
                    _EAST)
    return distance, attraction, stall, left


def command_velocity(x: np.ndarray, direction: np.ndarray, distance: np.ndarray, speed: float,
                     braking_distance: float, ground_clearance: float) -> tuple[np.ndarray, np.ndarray]:
    """(commands (N, 3), speed caps (N,)): the command law's second half (flow.compiled.command).

    The direction at the cap speed * min(d / braking_distance, 1), none where
    it is zero; below ground_clearance the descent rate shrinks with the
    height, so z decays and never reaches 0.
    """
    norm = np.linalg.norm(direction, axis=1)
    cap = speed * np.minimum(distance / braking_distance, 1.0)
    command = direction * (np.where(norm > 0.0, cap, 0.0) / np.where(norm > 0.0, norm, 1.0))[:, None]
    floor = -speed * np.clip(x[:, 2] / ground_clearance, 0.0, 1.0)
    command[:, 2] = np.maximum(command[:, 2], floor)
    return command, cap


class Guidance:
    """The PGFlow guidance law for a static set of buildings.

    triangles : (n, 3, 3) float, every building's panels in world ENU, m
        (watertight, outward meshes; empty for free space)
    config : the scenario's ``guidance:`` block (``solver`` picks the solver)
    drone_radii : (N,) float, each vehicle's collision radius (m), in the
        order of the positions given to :meth:`flow`; None: every vehicle
        has the default Drone radius. Vehicle-vehicle strengths (Eq. 8) are
        capped at contact (distance = sum of the radii).
    dtype : float type of the exact solver's per-step product sigma = RHS A^-T
        (float64: exact to round-off; float32: half the memory traffic, a
        relative error of order 1e-6). The coupled and scale solvers use float32.
    bodies : the closed meshes of the buildings, for the surface guard
        (rebuilt from the triangles if not given).
    followers : (N,) bool, the vehicles following a moving target: they
        keep the paper's law inside guidance.goal_zone too (followers of one
        target settle around it by their sources; None: no followers).
    progress : progress(stage, done, total) hears a cold coupled or scale
        set-up's stages (flow.hierarchical.Progress); None: nothing.

    Attributes: method (the solver in use: "exact", "coupled" or "scale"),
    solver (the panels' solver: PanelSolver for exact, HierarchicalSolver for
    coupled; None in the scale mode).
    """

    def __init__(self, triangles: np.ndarray, config: GuidanceConfig = GuidanceConfig(),
                 drone_radii: np.ndarray | None = None, *, dtype: type = np.float64,
                 bodies: "Sequence[trimesh.Trimesh] | None" = None, followers: np.ndarray | None = None,
                 progress: "Progress | None" = None):
        self.config = config
        self._freestream = np.array(config.freestream, dtype=float)
        self._radii = None if drone_radii is None else np.ascontiguousarray(drone_radii, dtype=float).reshape(-1)
        if self._radii is not None and np.any(~(self._radii > 0.0)):
            raise ValueError("drone radii must be positive")
        self._zoned = None if followers is None else ~np.asarray(followers, dtype=bool).reshape(-1)
        tri = np.asarray(triangles, dtype=float).reshape(-1, 3, 3)
        panels = tri[~ground_faces(tri)] if config.ground else tri
        if len(tri) and not len(panels):
            raise ValueError("every triangle lies on the ground (z = 0)")
        self._triangles = panels
        self.method = solver_method(config, len(panels)) if len(panels) else "exact"
        self._response = None
        if len(panels):
            self._response = cached_response(tri, config, self.method, dtype, progress)
        self.solver = None if self._response is None else self._response.solver
        compiled_kernels()                      # compiled (or loaded) now: the set-up, not a first step, pays
        self._cos_stall = np.cos(np.radians(config.stall_angle_deg))
        self._blas = BlasThreads(config.blas_threads)
        # the surface guard: centroid collocation leaks a little between collocation points, and a
        # drone that lags its command can cross a body's surface, inside which the flow is meaningless
        self._guard = _SurfaceGuard(tri, bodies) if len(tri) else None
        log.debug("guidance: %d panels, %s solver, ground %s", len(panels), self.method,
                  "on" if config.ground else "off")

    @classmethod
    def from_scenario(cls, scenario: "Scenario", grown: Sequence | None = None,
                      progress: "Progress | None" = None) -> "Guidance":
        """The guidance law of a scenario: its buildings' meshes, its drones' radii, its ``guidance:``.

        ``grown`` are its buildings grown by the standoff (``Scene.guidance_meshes``), meshed here if None;
        ``progress(stage, done, total)`` hears the set-up's stages (flow.hierarchical.Progress).
        """
        from pgflow_cli.geometry import scene_meshes

        meshes = scene_meshes(scenario, standoff(scenario)) if grown is None else grown
        triangles = (np.concatenate([m.mesh.triangles for m in meshes]) if meshes
                     else np.zeros((0, 3, 3)))
        return cls(triangles, scenario.guidance, np.array([d.radius for d in scenario.drones]),
                   bodies=[m.mesh for m in meshes], followers=np.array([d.follow is not None for d in scenario.drones]),
                   progress=progress)

    def among(self, active: np.ndarray) -> "Guidance":
        """This law for the vehicles ``active`` (N,) bool only, in their order (their radii and goal zones).

        The others are no sources for them: :class:`pgflow_cli.loop.Loop` flies
        the drones that are not presumed down with it.  The buildings' response is shared, not rebuilt.
        """
        index = np.flatnonzero(np.asarray(active, dtype=bool))
        part = copy.copy(self)
        part._radii = None if self._radii is None else self._radii[index]
        part._zoned = None if self._zoned is None else self._zoned[index]
        return part

    @property
    def triangles(self) -> np.ndarray:
        """(n, 3, 3) float: the building panels solved for (images and ground faces excluded), m."""
        return self._triangles

    @property
    def inverse_entries(self) -> int:
        """How many numbers of A^-T (dense, or the tree's float32 factors) a vehicle's right-hand side meets a step."""
        return 0 if self._response is None else self._response.entries

    # ------------------------------------------------------------------ flow

    def _check(self, positions: np.ndarray, goals: np.ndarray, interact: bool) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(positions, dtype=float)
        g = np.asarray(goals, dtype=float)
        if x.ndim != 2 or x.shape[1] != 3 or g.shape != x.shape:
            raise ValueError(f"positions and goals must both have shape (N, 3), got {x.shape} and {g.shape}")
        if interact and self._radii is not None and len(self._radii) != len(x):
            raise ValueError(f"{len(x)} positions for {len(self._radii)} drone radii")
        return x, g

    def _vehicle_radii(self, count: int) -> np.ndarray:
        return np.full(count, Drone.model_fields["radius"].default) if self._radii is None else self._radii

    def _onsets(self, x: np.ndarray, g: np.ndarray, interact: bool) -> Onsets:
        radii = self._vehicle_radii(len(x)) if interact else None
        # thousands of vehicles in the scale mode: the pairwise arrays in float32
        zoned = self._zoned if interact and self._zoned is not None and len(self._zoned) == len(x) else None
        return Onsets(x, g, self.config, radii, SINGLE if self.method == "scale" else np.float64, zoned)

    def threads(self):
        """A context capping the BLAS threads at guidance.blas_threads (a no-op for null).

        Every step enters it; a loop that enters it once around all its steps
        spares each step the cost of capping and restoring (about 60 us).
        """
        return self._blas.limit()

    def flow(self, positions: np.ndarray, goals: np.ndarray, *, interact: bool = True) -> np.ndarray:
        """Total flow velocity at each vehicle.

        positions, goals : (N, 3) float, ENU m (vehicle k goes to goals[k]).
        interact : False treats every row as a lone vehicle (no vehicle
            sources): the guidance field of one vehicle at many points, for
            streamlines and plots.
        Returns (N, 3) float: for vehicle k, the free stream + its goal's
        sink + every other vehicle's source + the buildings' response to
        that onset (with the ground images described above), at x_k.
        Units: m/s for unit strength scales.
        """
        x, g = self._check(positions, goals, interact)
        with self.threads():
            return self._flow(x, g, interact)

    def _flow(self, x: np.ndarray, g: np.ndarray, interact: bool) -> np.ndarray:
        onsets = None
        if interact and self.method == "coupled" and 0 < len(x) <= COMPILED_ROWS:
            kernels = compiled_kernels()
            # the compiled step is the paper's law: a step where a goal zone caps a drone's yield takes the numpy twin
            if kernels is not None and self._near_goals(x, g):
                onsets = self._onsets(x, g, interact)
            if kernels is not None and (onsets is None or not onsets.yielding):
                return self._response.compiled_flow(kernels, np.ascontiguousarray(x), np.ascontiguousarray(g),
                                                    self._vehicle_radii(len(x)))
        if onsets is None:
            onsets = self._onsets(x, g, interact)
        cfg = self.config
        # the goal sink -t d^3 at distance d pulls at t d / (4 pi), straight at the goal
        v = self._freestream + cfg.target_strength * (g - x) / FOUR_PI
        if cfg.ground and cfg.mirror_goals:
            v = v + _point_flow_each(x, ground_images(g), onsets.q)
        v = v + onsets.vehicle_flow
        if self._response is not None:
            v = v + self._response.flow(onsets)
        return v

    def _near_goals(self, x: np.ndarray, g: np.ndarray) -> bool:
        """Whether two or more drones fly and one with a goal (not a follower) is inside its goal zone."""
        zone = self.config.goal_zone
        offset = x - g
        near = np.einsum("kd,kd->k", offset, offset) < zone * zone
        if self._zoned is not None and len(self._zoned) == len(x):
            near &= self._zoned
        return len(x) > 1 and bool(np.any(near))

    # -------------------------------------------------------------- commands

    def _lateral_flow(self, x: np.ndarray, lateral: np.ndarray) -> np.ndarray:
        """(m, 3) flow at x of unit uniform onsets along the horizontal directions lateral (m, 3)."""
        if self._response is None:
            return lateral
        return lateral + self._response.lateral(x, lateral)

    def commands(self, positions: np.ndarray, goals: np.ndarray, *, interact: bool = True) -> np.ndarray:
        """Velocity commands, ENU m/s, one per vehicle: (N, 3) from positions and goals (N, 3) m.

        The flow direction times guidance.speed, scaled by d / braking_distance
        inside the braking distance (zero at the goal), never longer than the
        speed; where the flow stalls, a sideways potential-flow onset breaks
        the tie; below guidance.ground_clearance the descent rate is limited
        so that z = 0 is never crossed. ``interact`` as in :meth:`flow`.
        """
        x, g = self._check(positions, goals, interact)
        with self.threads():
            return self.commands_from_flow(x, g, self._flow(x, g, interact))

    def commands_from_flow(self, positions: np.ndarray, goals: np.ndarray, flow: np.ndarray) -> np.ndarray:
        """The command law of :meth:`commands` applied to given flows (N, 3) at positions, goals (N, 3).

        Each row is independent of the others, so any subset of the vehicles
        can be passed (e.g. a reference method's flows for a few of them).
        """
        cfg = self.config
        x = np.ascontiguousarray(positions, dtype=float)
        g = np.ascontiguousarray(goals, dtype=float)
        flow = np.ascontiguousarray(flow, dtype=float)
        kernels = compiled_kernels()
        distance, attraction, stall, left = (stall_terms if kernels is None else kernels.stall)(
            x, g, flow, cfg.target_strength, cfg.stall_ratio, self._cos_stall)
        direction = flow
        stalled = np.nonzero(stall > 0.0)[0]
        if len(stalled):
            tiebreak = (cfg.tiebreak_gain * attraction[stalled] * stall[stalled])[:, None]
            direction = flow.copy()
            direction[stalled] += tiebreak * self._lateral_flow(x[stalled], left[stalled])
        command, speed = (command_velocity if kernels is None else kernels.command)(
            x, direction, distance, cfg.speed, cfg.braking_distance, cfg.ground_clearance)
        if self._guard is not None:
            command = self._guarded(x, command, speed)
        return command

    def _guarded(self, x: np.ndarray, command: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """Commands with no component into a guidance body near its surface, and a push out from inside.

        x, command (N, 3); speed (N,) m/s, the cap.  Within guard_distance of a
        body the inward normal component is removed; inside a body the push out
        grows linearly to the full speed at guard_distance deep.  Only vehicles
        within guard_distance of a body's bounding box are looked at closely.
        """
        guard = self.config.guard_distance
        candidates, distance, outward = self._guard.nearest(x, guard)
        if not len(candidates):
            return command
        inner = np.nonzero(distance < guard)[0]
        if not len(inner):
            return command
        near = candidates[inner]
        c, n, d = command[near], outward[inner], distance[inner]
        c = c - np.minimum(np.einsum("nd,nd->n", c, n), 0.0)[:, None] * n
        c = c + (speed[near] * np.clip(-d / guard, 0.0, 1.0))[:, None] * n
        norm = np.linalg.norm(c, axis=1)
        scale = np.where(norm > speed[near], speed[near] / np.where(norm > 0.0, norm, 1.0), 1.0)
        guarded = command.copy()
        guarded[near] = c * scale[:, None]
        return guarded
