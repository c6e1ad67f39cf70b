"""PGFlow: potential-flow guidance for many vehicles among buildings (paper section III).

For each vehicle k at x_k going to its goal g_k the onset flow is

    v_inf + sink at g_k of strength -target_strength * d_k^3      (Eq. 7, d_k = |x_k - g_k|)
          + for every other vehicle j a source at x_j of strength
            vehicle_strength / d_kj^3                             (Eq. 8, d_kj = |x_k - x_j|)

(fluid convention: sinks attract, sources repel). With the ground on, the
buildings and the vehicles' sources have mirror images about z = 0, so
neither pushes flow through the ground; the goal sinks are not mirrored
unless guidance.mirror_goals: a sink above the ground only ever draws flow
up, out of it, and its image would bend every long, low flight down
toward the ground (measured: an 8 m flight at 1 m dips to 0.31 m). The
buildings' panel densities sigma_k cancel that onset's normal flow on every panel
(Eq. 3-6); all vehicles are solved at once against one factorization. The
guidance flow of vehicle k is the total flow at x_k: buildings with sigma_k,
its goal, the other vehicles and the free stream (its own source excluded).

Commands are the flow direction times the cruise speed, ramped down
linearly inside the braking distance. Potential flow has stagnation points
(a drone straight in front of a wall, two drones head-on): where the flow
at a drone is weak compared with its goal's attraction, or points almost
straight away from the goal, a uniform sideways onset (to the left of the
goal direction, horizontal) is blended in. It is itself a potential-flow
onset with its own building response, so the tie-break never steers into a
building, and it depends only on the inputs: same inputs, same command.

The buildings' response is the dominant cost of a step. ``guidance.solver``
picks how it is computed (the physics is the same):

- ``exact``: A assembled with the exact panel kernel everywhere, A^-T dense
  (float64 by default), the flow at each vehicle by the exact kernel: the
  paper's algorithm batched, equal to it to round-off;
- ``coupled``: every building coupled with every other; A^-T compressed
  (dense blocks per body, low-rank blocks between bodies, float32), the
  right-hand sides and the flow at the vehicles as float32 matrix products
  with three Gauss points per panel (exact kernel close to a panel): within
  0.01 degree of exact;
- ``scale``: buildings closer than guidance.cluster_gap form a cluster,
  each cluster solved alone (a coupled solve of its own), and each vehicle
  coupled only to the clusters within guidance.scale_radius: for scenes of
  many buildings, where a full solve would be too large;
- ``auto``: exact for small scenes, scale for very large ones, coupled between.

For up to flow.batched.COMPILED_ROWS vehicles the coupled step, the command
law and the surface guard run in flow.compiled's numba kernels (the same
arithmetic in a few calls instead of a few hundred numpy calls; the numpy
code stays as their twin and as the path without numba or with PGFLOW_JIT=off).
"""

from __future__ import annotations

import contextlib
import functools
import logging
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from pgflow_cli.flow import (FAR_FIELD_FACTOR, PanelSolver, Panels, ground_faces, ground_images,
                             point_source_normal_influence)
from pgflow_cli.flow.batched import (SINGLE, CompressedInverse, NearPairs, PanelField, PointInfluence, body_labels,
                                     COMPILED_ROWS, compiled_kernels, panel_blocks)
from pgflow_cli.scenario import Drone, GuidanceConfig

if TYPE_CHECKING:
    from collections.abc import Sequence

    import trimesh

    from pgflow_cli.geometry import ClearanceField
    from pgflow_cli.scenario import Scenario

log = logging.getLogger(__name__)

_FOUR_PI = 4.0 * np.pi
_UP = np.array([0.0, 0.0, 1.0])
_EAST = np.array([1.0, 0.0, 0.0])

#: A goal within this sine (0.06 degrees) of straight above or below has no
#: "left": the tie-break then pushes east.
_VERTICAL_SINE = 1e-3

#: Point elements closer than this to a point (squared, m^2: 1 micrometre)
#: count as at it: it gets nothing from them.
_COINCIDENT_SQ = 1e-12

#: In the scale mode a vehicle farther than this many panel radii from a
#: cluster's box sees its panels as point sources at their centroids (1.3 %
#: per panel at the switch; measured: the largest scale-mode error on the
#: 200 x 20 bench scene stays 0.37 degree, as with 10 radii, 10 % faster).
SCALE_FAR_FACTOR = 6.0

#: Squared separations from a matrix product carry about this many units of
#: round-off of the largest |x|^2 (a few additions of terms of that size).
_ROUND_OFF_ULPS = 8

#: Vehicle rows per chunk of the vehicle-vehicle interactions: (rows, N)
#: float64 temporaries of 256 kB at N = 1000, which stay in a core's cache.
_VEHICLE_CHUNK_ELEMENTS = 1 << 15

#: Up to this many vehicles the pairwise differences are formed directly,
#: (N, N, 3) float64 arrays of at most 96 kB: a third of the numpy calls of
#: the chunked product form, which a step of a few drones is made of.
_DIRECT_VEHICLES = 64


def standoff(scenario: "Scenario") -> float:
    """Metres by which buildings are grown for guidance: the largest drone radius plus ``standoff_margin``."""
    return max(d.radius for d in scenario.drones) + scenario.guidance.standoff_margin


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
            rows = np.nonzero((_box_distance(x, self._boxes) < reach).any(axis=1))[0]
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


def _body_boxes(triangles: np.ndarray) -> np.ndarray:
    """(b, 2, 3) axis-aligned bounding boxes (low, high) of the bodies (connected parts) of triangles (n, 3, 3)."""
    labels = np.repeat(body_labels(triangles), 3)
    corners = triangles.reshape(-1, 3)
    low = np.full((labels.max() + 1, 3), np.inf)
    high = np.full((labels.max() + 1, 3), -np.inf)
    np.minimum.at(low, labels, corners)
    np.maximum.at(high, labels, corners)
    return np.stack([low, high], axis=1)


def _box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(m, b) distance from points (m, 3) to boxes (b, 2, 3), 0 inside, m."""
    kernels = compiled_kernels()
    if kernels is not None:
        return kernels.box_distance(np.ascontiguousarray(points, dtype=float), np.ascontiguousarray(boxes, dtype=float))
    dist_sq = np.zeros((len(points), len(boxes)))
    for d in range(3):
        gap = np.maximum(boxes[None, :, 0, d] - points[:, None, d], points[:, None, d] - boxes[None, :, 1, d])
        np.maximum(gap, 0.0, out=gap)
        gap *= gap
        dist_sq += gap
    return np.sqrt(dist_sq)


def _point_flow_each(x: np.ndarray, sources: np.ndarray, strengths: np.ndarray) -> np.ndarray:
    """(N, 3): at each x_k, only source k (N, 3) of strength strengths[k]; nothing within 1 micrometre."""
    delta = x - sources
    dist_sq = np.einsum("kd,kd->k", delta, delta)
    far = dist_sq > _COINCIDENT_SQ
    scale = np.where(far, strengths, 0.0) / (_FOUR_PI * np.where(far, dist_sq, 1.0) ** 1.5)
    return scale[:, None] * delta


def _stall(x: np.ndarray, g: np.ndarray, flow: np.ndarray, target_strength: float, stall_ratio: float,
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
    attraction = target_strength * distance / _FOUR_PI          # the goal sink's speed at the vehicle
    flow_speed = np.linalg.norm(flow, axis=1)
    moving = flow_speed > 0.0
    weak = np.clip(1.0 - flow_speed / (stall_ratio * np.where(en_route, attraction, 1.0)), 0.0, 1.0)
    away = -np.einsum("nd,nd->n", flow, goal_dir) / np.where(moving, flow_speed, 1.0)
    backwards = np.clip((away - cos_stall) / max(1.0 - cos_stall, np.finfo(float).eps), 0.0, 1.0)
    stall = np.where(en_route, np.maximum(weak, np.where(moving, backwards, 0.0)), 0.0)
    left = np.cross(_UP, goal_dir)
    left_norm = np.linalg.norm(left, axis=1)
    left = np.where((left_norm >= _VERTICAL_SINE)[:, None], left / np.maximum(left_norm, _VERTICAL_SINE)[:, None],
                    _EAST)
    return distance, attraction, stall, left


def _command(x: np.ndarray, direction: np.ndarray, distance: np.ndarray, speed: float, braking_distance: float,
             ground_clearance: float) -> tuple[np.ndarray, np.ndarray]:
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


class _Onsets:
    """One step's point elements: goal sink strengths q (N,), vehicle source strengths (N, N) or None.

    Vehicle k sees its goal g_k as a sink of strength q_k = -target_strength d_k^3
    (and its image if guidance.mirror_goals with the ground) and every other
    vehicle j as a source of strength vehicles[k, j] (and its image with the
    ground) at sources[j]; vehicle_flow (N, 3) is the flow of those sources at
    each vehicle. ``dtype`` of the pairwise arrays (the strengths among them).
    """

    def __init__(self, x: np.ndarray, g: np.ndarray, config: GuidanceConfig, radii: np.ndarray | None,
                 dtype: type = np.float64):
        self.x, self.g = x, g
        self.q = -config.target_strength * np.linalg.norm(x - g, axis=1) ** 3
        self.vehicles = None
        self.sources = x                                                # the vehicles acting as sources
        self._vehicles32 = None
        self.vehicle_flow = np.zeros_like(x)
        if radii is not None and len(x):
            self._interact(config, radii, dtype)
        elif radii is not None:
            self.vehicles = np.zeros((0, 0), dtype=dtype)

    def _interact(self, config: GuidanceConfig, radii: np.ndarray, dtype: type) -> None:
        """Strengths (Eq. 8, capped at contact) and their flow, in row chunks that stay in cache.

        Separations come from one matrix product in horizontally centred
        coordinates, |x_k - x_j|^2 = (x_k, |x_k|^2, 1) . (-2 x_j, 1, |x_j|^2);
        the ground image x_j' = (x_j, y_j, -z_j) of a source is at
        |x_k - x_j'|^2 = |x_k - x_j|^2 + 4 z_k z_j. A vehicle within 1
        micrometre of a source (or within that product's round-off, about
        1 cm in float32 across a 30 m scene) gets nothing from it. ``dtype`` is
        that of the pairwise arrays (float32 halves their memory traffic for
        thousands of vehicles).
        """
        n = len(self.x)
        if n <= _DIRECT_VEHICLES and dtype is np.float64:
            self._interact_direct(config, radii)
            return
        xc = self.x - np.append(self.x[:, :2].mean(axis=0), 0.0)
        sq = np.einsum("kd,kd->k", xc, xc)
        rows_lifted = np.column_stack([xc, sq, np.ones(n)]).astype(dtype)
        columns = np.column_stack([-2.0 * xc, np.ones(n), sq]).T.astype(dtype)
        z = self.x[:, 2].astype(dtype)
        positions = xc.astype(dtype)
        sources = [(positions, None)] + ([(ground_images(xc).astype(dtype), 4.0 * z)] if config.ground else [])
        # the product's round-off in |x_k - x_j|^2 grows with |x|^2: below it two vehicles count as coincident
        coincident_sq = max(_COINCIDENT_SQ, _ROUND_OFF_ULPS * float(np.finfo(dtype).eps) * float(sq.max()))
        equal = bool(np.all(radii == radii[0]))
        contact_sq = dtype((2.0 * radii[0]) ** 2) if equal else None
        strength_scale = dtype(config.vehicle_strength)
        self.vehicles = np.empty((n, n), dtype=dtype)
        flow = np.zeros((n, 3))
        step = max(1, _VEHICLE_CHUNK_ELEMENTS // max(n, 1))
        for start in range(0, n, step):
            rows = slice(start, min(start + step, n))
            separation_sq = rows_lifted[rows] @ columns
            np.maximum(separation_sq, 0.0, out=separation_sq)
            if not equal:
                contact = radii[rows, None] + radii[None, :]
                contact_sq = (contact * contact).astype(dtype)
            cube = np.maximum(separation_sq, contact_sq)
            cube *= np.sqrt(cube)
            strength = np.divide(strength_scale, cube, out=self.vehicles[rows])   # / max(d, contact)^3
            strength[np.arange(rows.stop - rows.start), np.arange(rows.start, rows.stop)] = 0.0  # not its own
            for position, lift in sources:
                dist_sq = separation_sq if lift is None else separation_sq + lift[rows, None] * z[None, :]
                cube = np.sqrt(dist_sq)
                cube *= dist_sq
                weight = np.divide(strength, cube, out=np.zeros_like(cube), where=dist_sq > coincident_sq)
                flow[rows] += positions[rows] * weight.sum(axis=1, dtype=float)[:, None] - weight @ position
        self.vehicle_flow = flow / _FOUR_PI
        if dtype is SINGLE:
            self._vehicles32 = self.vehicles

    def _interact_direct(self, config: GuidanceConfig, radii: np.ndarray) -> None:
        """:meth:`_interact` for a few vehicles, from the pairwise differences themselves (no round-off floor)."""
        kernels = compiled_kernels()
        if kernels is not None:
            self.vehicles, flow = kernels.vehicle_onsets(np.ascontiguousarray(self.x), np.ascontiguousarray(radii),
                                                         config.vehicle_strength, config.ground)
            self.vehicle_flow = flow
            return
        x = self.x
        delta = x[:, None, :] - x[None, :, :]                          # (n, n, 3): x_k - x_j
        separation_sq = np.einsum("kjd,kjd->kj", delta, delta)
        contact = radii[:, None] + radii[None, :]
        cube = np.maximum(separation_sq, contact * contact)
        cube *= np.sqrt(cube)
        strength = config.vehicle_strength / cube                       # / max(d, contact)^3
        np.fill_diagonal(strength, 0.0)                                 # not its own
        self.vehicles = strength
        flow = np.zeros_like(x)
        for d in [delta] + ([x[:, None, :] - ground_images(x)[None, :, :]] if config.ground else []):
            dist_sq = np.einsum("kjd,kjd->kj", d, d)
            apart = dist_sq > _COINCIDENT_SQ
            dist_sq = np.where(apart, dist_sq, 1.0)
            flow += np.einsum("kj,kjd->kd", np.where(apart, strength, 0.0) / (dist_sq * np.sqrt(dist_sq)), d)
        self.vehicle_flow = flow / _FOUR_PI

    def take(self, index: np.ndarray, sources: np.ndarray) -> "_Onsets":
        """The onsets of the vehicles ``index`` with only the vehicles ``sources`` as sources (float32 strengths)."""
        part = object.__new__(_Onsets)
        part.x, part.g, part.q = self.x[index], self.g[index], self.q[index]
        part.sources, part.vehicles = self.x[sources], None
        if self.vehicles is not None:
            if self._vehicles32 is None:
                self._vehicles32 = self.vehicles.astype(SINGLE)
            part.vehicles = self._vehicles32.take(index, axis=0).take(sources, axis=1)
        return part

    def shared_goals(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(unique goals (u, 3), index (N,)) when lone vehicles share fewer goals than there are vehicles."""
        if self.vehicles is not None:
            return None
        unique, index = np.unique(self.g, axis=0, return_inverse=True)
        return (unique, index.reshape(-1)) if len(unique) < len(self.g) else None


# ------------------------------------------------------------------ solvers

class _ExactResponse:
    """The buildings' response by the exact kernel everywhere and a dense A^-T (``dtype``)."""

    method = "exact"

    def __init__(self, triangles: np.ndarray, config: GuidanceConfig, dtype: type):
        self.config = config
        self.solver = PanelSolver(triangles, ground=config.ground, far_factor=None)
        freestream = np.array(config.freestream, dtype=float)
        self._freestream_rhs = -(self.solver.normals @ freestream)
        self._freestream_sigma = self.solver.solve_rhs(self._freestream_rhs)
        uniform = np.zeros((2, len(self.solver), 3))
        uniform[0, :, 0] = uniform[1, :, 1] = 1.0
        self._lateral_sigma = self.solver.solve(uniform)                            # (2, n) east, north
        self._inverse_t = self.solver.inverse_transpose().astype(dtype, copy=False)
        self.entries = self._inverse_t.size

    def _solve(self, rhs: np.ndarray) -> np.ndarray:
        return (rhs.astype(self._inverse_t.dtype, copy=False) @ self._inverse_t).astype(float, copy=False)

    def _influence(self, sources: np.ndarray, mirror: bool) -> np.ndarray:
        """(s, n) normal velocity at the centroids of unit sources (and their images if ``mirror``)."""
        return point_source_normal_influence(self.solver.centroids, self.solver.normals, sources, mirror_z=mirror).T

    def flow(self, onsets: _Onsets) -> np.ndarray:
        """(N, 3) velocity the buildings induce at each vehicle in response to its own onset, m/s."""
        mirror_goals = self.config.ground and self.config.mirror_goals
        shared = onsets.shared_goals()
        if shared is not None:
            unique, index = shared
            unit = self._solve(self._influence(unique, mirror_goals))               # (u, n)
            sigma = self._freestream_sigma - onsets.q[:, None] * unit[index]
        else:
            rhs = self._freestream_rhs - onsets.q[:, None] * self._influence(onsets.g, mirror_goals)
            if onsets.vehicles is not None:
                rhs -= onsets.vehicles @ self._influence(onsets.sources, self.config.ground)
            sigma = self._solve(rhs)
        return self.solver.velocity(onsets.x, sigma)

    def lateral(self, x: np.ndarray, lateral: np.ndarray) -> np.ndarray:
        """(m, 3) velocity the buildings induce at x (m, 3) for unit uniform onsets along lateral (m, 3)."""
        return self.solver.velocity(x, lateral[:, :2] @ self._lateral_sigma)


class _CoupledResponse:
    """Every building coupled: compressed float32 A^-T, float32 right-hand sides and flow (flow.batched)."""

    method = "coupled"

    def __init__(self, triangles: np.ndarray, config: GuidanceConfig, far_factor: float = FAR_FIELD_FACTOR):
        self.config = config
        self.solver = PanelSolver(triangles, ground=config.ground)
        solver = self.solver
        self.inverse = CompressedInverse(solver.inverse_transpose(), panel_blocks(solver.triangles))
        self.entries = self.inverse.stored
        order = self.inverse.order                                           # everything below in block order
        panels = solver.panels.take(order)
        self.origin = np.append(solver.centroids[:, :2].mean(axis=0), 0.0)    # z = 0 keeps images exact mirrors
        self._influence = PointInfluence(panels.centroids, panels.normals, self.origin)
        self.field = PanelField(panels, config.ground, self.origin, far_factor)
        self._freestream = np.array(config.freestream, dtype=float)
        self._freestream_sigma = solver.solve_rhs(-(solver.normals @ self._freestream))[order].astype(SINGLE)
        uniform = np.zeros((3, len(solver), 3))
        uniform[0, :, 0] = uniform[1, :, 1] = uniform[2, :, 2] = 1.0
        response = solver.solve(uniform)                                           # (3, n) east, north, up
        self.lateral_sigma = response[:2, order].astype(SINGLE)
        # far away the buildings answer a uniform onset u as a dipole p = u @ polarizability (3, 3), at
        # the base centre with the ground images (whose vertical moments cancel theirs)
        low, high = solver.triangles.reshape(-1, 3).min(axis=0), solver.triangles.reshape(-1, 3).max(axis=0)
        self.centre = (low + high) / 2.0
        self.base = np.array([self.centre[0], self.centre[1], 0.0]) if config.ground else self.centre
        arms = solver.centroids - self.base
        if config.ground:
            arms = arms + ground_images(solver.centroids) - self.base
        self.polarizability = (response * solver.areas) @ arms
        # everything flow.compiled.coupled_flow reads besides the vehicles, in its order
        self._kernel_arguments = (config.target_strength, config.vehicle_strength, config.ground,
                                  config.ground and config.mirror_goals, self._freestream, self.origin,
                                  *self._influence.kernel_arrays, *self.inverse.kernel_arrays, self._freestream_sigma,
                                  *self.field.kernel_arrays)
        log.debug("coupled solve: %d panels in %d blocks, %.0f %% of A^-T stored", len(solver),
                  len(self.inverse.bounds) - 1, 100.0 * self.inverse.stored / len(solver) ** 2)

    def sigma(self, onsets: _Onsets) -> np.ndarray:
        """(N, n) float32 densities, in block order, answering each vehicle's own onset."""
        cfg = self.config
        mirror_goals = cfg.ground and cfg.mirror_goals
        shared = onsets.shared_goals()
        if shared is not None:
            unique, index = shared
            unit = self.inverse.apply(self._influence.with_images(unique, mirror_goals))   # (u, n)
            sigma = unit[index]
            sigma *= (-onsets.q).astype(SINGLE)[:, None]
        else:
            rhs = self._influence.right_hand_sides(onsets.g, onsets.q, onsets.sources, onsets.vehicles,
                                                   mirror_goals=mirror_goals, ground=cfg.ground)
            sigma = self.inverse.apply(rhs)
        sigma += self._freestream_sigma
        return sigma

    def flow(self, onsets: _Onsets) -> np.ndarray:
        """(N, 3) velocity the buildings induce at each vehicle in response to its own onset, m/s."""
        return self.field.velocity(onsets.x, self.sigma(onsets))

    def compiled_flow(self, kernels, x: np.ndarray, g: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """(N, 3) Guidance's whole flow at a few interacting vehicles in one call of flow.compiled (``kernels``)."""
        return kernels.coupled_flow(x, g, radii, *self._kernel_arguments)

    def lateral(self, x: np.ndarray, lateral: np.ndarray) -> np.ndarray:
        """(m, 3) velocity the buildings induce at x (m, 3) for unit uniform onsets along lateral (m, 3)."""
        return self.field.velocity(x, lateral[:, :2].astype(SINGLE) @ self.lateral_sigma)


class _ScaleResponse:
    """Clusters of close buildings, each solved alone; each vehicle coupled to the clusters within a radius.

    Bodies (connected parts of the triangles) whose bounding boxes are
    closer than guidance.cluster_gap form one cluster (transitively). A
    vehicle is coupled to a cluster when it is within guidance.scale_radius
    of the cluster's bounding box; the cluster's densities then answer that
    vehicle's goal and the sources of the other vehicles coupled to it.
    """

    method = "scale"

    def __init__(self, triangles: np.ndarray, config: GuidanceConfig):
        self.config = config
        self.solver = None
        labels = body_labels(triangles)
        boxes = _body_boxes(triangles)
        gap = np.linalg.norm(np.maximum(np.maximum(boxes[None, :, 0] - boxes[:, None, 1],
                                                   boxes[:, None, 0] - boxes[None, :, 1]), 0.0), axis=2)
        _, cluster_of_body = scipy.sparse.csgraph.connected_components(
            scipy.sparse.csr_matrix(gap < config.cluster_gap), directed=False)
        cluster = cluster_of_body[labels]
        self.clusters = []
        self.boxes = np.empty((cluster.max() + 1, 2, 3))
        for c in range(cluster.max() + 1):
            part = triangles[cluster == c]
            self.clusters.append(_CoupledResponse(part, config, SCALE_FAR_FACTOR))
            self.boxes[c] = part.reshape(-1, 3).min(axis=0), part.reshape(-1, 3).max(axis=0)
        self.entries = sum(c.entries for c in self.clusters)
        self._freestream = np.array(config.freestream, dtype=float)
        self._centres = np.array([c.centre for c in self.clusters])
        self._bases = np.array([c.base for c in self.clusters])
        self._polarizability = np.array([c.polarizability for c in self.clusters])
        self._sources = Panels.from_triangles(np.concatenate([c.field.sources.vertices for c in self.clusters]))
        self._offsets = np.concatenate([[0], np.cumsum([len(c.field.sources) for c in self.clusters])])
        log.debug("scale mode: %d bodies in %d clusters, largest %d panels", len(boxes), len(self.clusters),
                  max(len(c.solver) for c in self.clusters))

    def _induced(self, x: np.ndarray, distance: np.ndarray, coupled: np.ndarray, densities) -> np.ndarray:
        """(m, 3) velocity at x (m, 3) of every cluster c's densities(c, index) for its coupled points x[index].

        distance (m, clusters) from each point to each cluster's box; vehicles
        beyond a cluster's far-field distance (SCALE_FAR_FACTOR) see its panels as
        point sources at their centroids, the others as Gauss points, with
        the exact kernel for the closest pairs (corrected for all clusters at once).
        """
        out = np.zeros((len(x), 3))
        near = []
        for c in np.nonzero(coupled.any(axis=0))[0]:
            index = np.nonzero(coupled[:, c])[0]
            cluster = self.clusters[c]
            sigma = densities(c, index)
            far = distance[index, c] > cluster.field.far_distance
            for part, is_far in ((np.nonzero(~far)[0], False), (np.nonzero(far)[0], True)):
                if len(part):
                    velocity, pairs = cluster.field.velocity_apart(x[index[part]], sigma[part], far=is_far)
                    out[index[part]] += velocity
                    near.append((pairs, index[part], self._offsets[c]))
        pairs = NearPairs.join(near, self._sources)
        if len(pairs.rows):
            out += pairs.correction(len(x))
        return out

    def flow(self, onsets: _Onsets) -> np.ndarray:
        """(N, 3) velocity the clusters induce at each vehicle in response to its own onset, m/s.

        A vehicle is coupled to the clusters within scale_radius of it or within
        goal_radius of its goal (a building by the goal answers the goal's strong
        sink); every other cluster answers as a dipole to the onset at its centre
        of the free stream and the vehicle's goal (:meth:`_far_flow`).
        """
        radius = self.config.scale_radius
        distance = _box_distance(onsets.x, self.boxes)
        close = distance < radius
        coupled = close | (_box_distance(onsets.g, self.boxes) < self.config.goal_radius)

        def densities(c: int, index: np.ndarray) -> np.ndarray:
            # the vehicles within scale_radius act on the cluster as sources
            return self.clusters[c].sigma(onsets.take(index, np.nonzero(close[:, c])[0]))

        near = self._induced(onsets.x, distance, coupled, densities)
        return near + self._far_flow(onsets, ~coupled)

    def _far_flow(self, onsets: _Onsets, far: np.ndarray) -> np.ndarray:
        """(N, 3) dipole flow of the clusters far (N, clusters) from each vehicle, answering its goal and the stream.

        Component by component on (N, clusters) arrays.
        """
        cfg = self.config
        goals = [onsets.g] + ([ground_images(onsets.g)] if cfg.ground and cfg.mirror_goals else [])
        onset = [np.full(far.shape, self._freestream[d]) for d in range(3)]
        for goal in goals:
            to_centre = [self._centres[None, :, d] - goal[:, d, None] for d in range(3)]
            scale = to_centre[0] ** 2 + to_centre[1] ** 2 + to_centre[2] ** 2
            scale *= np.sqrt(scale)
            np.divide((onsets.q / _FOUR_PI)[:, None], scale, out=scale)
            for d in range(3):
                onset[d] += scale * to_centre[d]
        p = self._polarizability
        moment = [onset[0] * p[:, 0, d] + onset[1] * p[:, 1, d] + onset[2] * p[:, 2, d] for d in range(3)]
        arm = [onsets.x[:, d, None] - self._bases[None, :, d] for d in range(3)]
        arm_sq = arm[0] ** 2 + arm[1] ** 2 + arm[2] ** 2
        # the field of a dipole p at distance r: (3 (p . r) r / r^2 - p) / (4 pi r^3)
        inverse_cube = np.where(far, 1.0 / (_FOUR_PI * arm_sq * np.sqrt(arm_sq)), 0.0)
        along = (moment[0] * arm[0] + moment[1] * arm[1] + moment[2] * arm[2]) / arm_sq
        along *= 3.0
        along *= inverse_cube
        return np.column_stack([(along * arm[d] - inverse_cube * moment[d]).sum(axis=1) for d in range(3)])

    def lateral(self, x: np.ndarray, lateral: np.ndarray) -> np.ndarray:
        """(m, 3) velocity the coupled clusters induce at x (m, 3) for unit uniform onsets along lateral (m, 3)."""
        distance = _box_distance(x, self.boxes)
        along = lateral[:, :2].astype(SINGLE)
        return self._induced(x, distance, distance < self.config.scale_radius,
                             lambda c, index: along[index] @ self.clusters[c].lateral_sigma)


@functools.lru_cache(maxsize=1)
def _code_digest() -> str:
    """A digest of the solver's source (this module and flow/): a cached response never outlives its code."""
    from pathlib import Path

    from pgflow_cli.cache import digest

    here = Path(__file__).parent
    return digest(*(path.read_bytes() for path in [here / "guidance.py", *sorted((here / "flow").glob("*.py"))]))


def _cached_response(triangles: np.ndarray, config: GuidanceConfig, method: str, dtype: type):
    """The buildings' response for ``method``, from the on-disk cache (pgflow_cli.cache) when built before.

    The key is everything the build reads: the triangles, the whole guidance
    config, the method and dtype, the solver's source and scipy's version (its
    LAPACK factors the matrix).
    """
    import scipy

    from pgflow_cli.cache import cached, digest

    def build():
        if method == "exact":
            return _ExactResponse(triangles, config, dtype)
        if method == "coupled":
            return _CoupledResponse(triangles, config)
        return _ScaleResponse(triangles, config)

    key = digest(triangles, config.model_dump_json(), method, np.dtype(dtype).str, scipy.__version__, _code_digest())
    return cached("guidance", key, build)


def _method(config: GuidanceConfig, panels: int) -> str:
    """The solver guidance.solver asks for, ``auto`` resolved by the panel count."""
    if config.solver != "auto":
        return config.solver
    if panels <= config.exact_panels:
        return "exact"
    return "scale" if panels > config.scale_panels else "coupled"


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

    Attributes: method (the solver in use: "exact", "coupled" or "scale"),
    solver (the PanelSolver of all panels; None in the scale mode).
    """

    def __init__(self, triangles: np.ndarray, config: GuidanceConfig = GuidanceConfig(),
                 drone_radii: np.ndarray | None = None, *, dtype: type = np.float64,
                 bodies: "Sequence[trimesh.Trimesh] | None" = None):
        self.config = config
        self._freestream = np.array(config.freestream, dtype=float)
        if config.ground and self._freestream[2] != 0.0:
            raise ValueError("guidance.freestream must be horizontal when guidance.ground is on "
                             "(a vertical stream would cross the ground wall)")
        self._radii = None if drone_radii is None else np.ascontiguousarray(drone_radii, dtype=float).reshape(-1)
        if self._radii is not None and np.any(~(self._radii > 0.0)):
            raise ValueError("drone radii must be positive")
        tri = np.asarray(triangles, dtype=float).reshape(-1, 3, 3)
        panels = tri[~ground_faces(tri)] if config.ground else tri
        if len(tri) and not len(panels):
            raise ValueError("every triangle lies on the ground (z = 0)")
        self._triangles = panels
        self.method = _method(config, len(panels)) if len(panels) else "exact"
        self._response = None
        if len(panels):
            self._response = _cached_response(tri, config, self.method, dtype)
        self.solver = None if self._response is None else self._response.solver
        compiled_kernels()                      # compiled (or loaded) now: the set-up, not a first step, pays
        self._cos_stall = np.cos(np.radians(config.stall_angle_deg))
        self._blas = None
        self._pinned = False
        # the surface guard: centroid collocation leaks a little between collocation points, and a
        # drone that lags its command can cross a body's surface, inside which the flow is meaningless
        self._guard = _SurfaceGuard(tri, bodies) if len(tri) else None
        log.debug("guidance: %d panels, %s solver, ground %s", len(panels), self.method,
                  "on" if config.ground else "off")

    @classmethod
    def from_scenario(cls, scenario: "Scenario") -> "Guidance":
        """The guidance law of a scenario: its buildings' meshes, its drones' radii, its ``guidance:``."""
        from pgflow_cli.geometry import scene_meshes

        meshes = scene_meshes(scenario, standoff(scenario))
        triangles = (np.concatenate([m.mesh.triangles for m in meshes]) if meshes
                     else np.zeros((0, 3, 3)))
        return cls(triangles, scenario.guidance, np.array([d.radius for d in scenario.drones]),
                   bodies=[m.mesh for m in meshes])

    @property
    def triangles(self) -> np.ndarray:
        """(n, 3, 3) float: the building panels solved for (images and ground faces excluded), m."""
        return self._triangles

    @property
    def inverse_entries(self) -> int:
        """How many numbers of A^-T (dense, or its compressed blocks) each vehicle's right-hand side meets per step."""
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

    def _onsets(self, x: np.ndarray, g: np.ndarray, interact: bool) -> _Onsets:
        radii = self._vehicle_radii(len(x)) if interact else None
        # thousands of vehicles in the scale mode: the pairwise arrays in float32
        return _Onsets(x, g, self.config, radii, SINGLE if self.method == "scale" else np.float64)

    @contextlib.contextmanager
    def threads(self):
        """A context capping the BLAS threads at guidance.blas_threads (a no-op for null).

        Every step enters it; a loop that enters it once around all its steps
        spares each step the cost of capping and restoring (about 60 us).
        """
        if self.config.blas_threads is None or self._pinned:
            yield
            return
        if self._blas is None:
            from threadpoolctl import ThreadpoolController

            self._blas = ThreadpoolController()
        with self._blas.limit(limits=self.config.blas_threads, user_api="blas"):
            self._pinned = True
            try:
                yield
            finally:
                self._pinned = False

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
        if interact and self.method == "coupled" and 0 < len(x) <= COMPILED_ROWS:
            kernels = compiled_kernels()
            if kernels is not None:
                return self._response.compiled_flow(kernels, np.ascontiguousarray(x), np.ascontiguousarray(g),
                                                    self._vehicle_radii(len(x)))
        onsets = self._onsets(x, g, interact)
        cfg = self.config
        # the goal sink -t d^3 at distance d pulls at t d / (4 pi), straight at the goal
        v = self._freestream + cfg.target_strength * (g - x) / _FOUR_PI
        if cfg.ground and cfg.mirror_goals:
            v = v + _point_flow_each(x, ground_images(g), onsets.q)
        v = v + onsets.vehicle_flow
        if self._response is not None:
            v = v + self._response.flow(onsets)
        return v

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
        distance, attraction, stall, left = (_stall if kernels is None else kernels.stall)(
            x, g, flow, cfg.target_strength, cfg.stall_ratio, self._cos_stall)
        direction = flow
        stalled = np.nonzero(stall > 0.0)[0]
        if len(stalled):
            tiebreak = (cfg.tiebreak_gain * attraction[stalled] * stall[stalled])[:, None]
            direction = flow.copy()
            direction[stalled] += tiebreak * self._lateral_flow(x[stalled], left[stalled])
        command, speed = (_command if kernels is None else kernels.command)(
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
