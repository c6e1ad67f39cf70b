"""The buildings' response to a step's onsets: the panel densities that cancel its normal flow, and their flow.

The buildings' panel densities sigma_k cancel vehicle k's onset's normal flow
on every panel (Eq. 3-6); all vehicles are solved at once against one
factorization. This is the dominant cost of a step; guidance.solver picks
how it is computed (the physics is the same):

- :class:`ExactResponse` (``exact``): A assembled with the exact panel kernel
  everywhere, A^-T dense (float64 by default), the flow at each vehicle by
  the exact kernel: the paper's algorithm batched, equal to it to round-off;
- :class:`CoupledResponse` (``coupled``): every building coupled with every
  other; A^-1 as nested low-rank updates (flow.hierarchical: no dense
  matrix), per step in float32 either as that tree or, for several small
  buildings, as A^-T's blocks (flow.blocks: ranks of a few between
  buildings, a smaller product), the right-hand sides and the flow at the vehicles as
  float32 matrix products with three Gauss points per panel (exact kernel
  close to a panel): within 0.01 degree of exact;
- :class:`ScaleResponse` (``scale``): buildings closer than
  guidance.cluster_gap form a cluster, each cluster solved alone (a coupled
  solve of its own), and each vehicle coupled only to the clusters within
  guidance.scale_radius: for scenes of many buildings, where a full solve
  would be too large.

Each answers ``flow(onsets)`` (N, 3) and ``lateral(x, directions)`` (the
tie-break's uniform onsets) and says how many numbers of A^-T a step meets
(``entries``). Pure numerics: no files, environment or threads (the cache
and the method choice are :mod:`pgflow_cli.guidance.build`'s).
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from pgflow_cli.flow import (FAR_FIELD_FACTOR, FOUR_PI, HierarchicalSolver, PanelSolver, Panels, ground_images,
                             point_source_normal_influence)
from pgflow_cli.flow.batched import SINGLE, NearPairs, PanelField, PointInfluence, body_labels, compiled_kernels
from pgflow_cli.flow.blocks import CompressedInverse, block_form_suits, panel_blocks
from pgflow_cli.flow.hierarchical import Progress
from pgflow_cli.geometry.clearance import box_distance as numpy_box_distance

if TYPE_CHECKING:
    from pgflow_cli.guidance.onsets import Onsets
    from pgflow_cli.scenario.models import GuidanceConfig

log = logging.getLogger(__name__)

#: In the scale mode a vehicle farther than this many panel radii from a
#: cluster's box sees its panels as point sources at their centroids (1.3 %
#: per panel at the switch; measured: the largest scale-mode error on the
#: 200 x 20 bench scene stays 0.37 degree, as with 10 radii, 10 % faster).
SCALE_FAR_FACTOR = 6.0


def _body_boxes(triangles: np.ndarray) -> np.ndarray:
    """(b, 2, 3) axis-aligned bounding boxes (low, high) of the bodies (connected parts) of triangles (n, 3, 3)."""
    labels = np.repeat(body_labels(triangles), 3)
    corners = triangles.reshape(-1, 3)
    low = np.full((labels.max() + 1, 3), np.inf)
    high = np.full((labels.max() + 1, 3), -np.inf)
    np.minimum.at(low, labels, corners)
    np.maximum.at(high, labels, corners)
    return np.stack([low, high], axis=1)


def box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(m, b) distance from points (m, 3) to boxes (b, 2, 3), 0 inside, m: compiled, else geometry's numpy."""
    kernels = compiled_kernels()
    if kernels is not None:
        return kernels.box_distance(np.ascontiguousarray(points, dtype=float), np.ascontiguousarray(boxes, dtype=float))
    return numpy_box_distance(points, boxes)


class ExactResponse:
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

    def flow(self, onsets: Onsets) -> np.ndarray:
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


class CoupledResponse:
    """Every building coupled: A^-1 by flow.hierarchical (float32 per step), float32 right-hand sides and flow."""

    method = "coupled"

    def __init__(self, triangles: np.ndarray, config: GuidanceConfig, far_factor: float = FAR_FIELD_FACTOR,
                 progress: Progress | None = None):
        self.config = config
        self.solver = HierarchicalSolver(triangles, ground=config.ground, progress=progress)
        solver = self.solver
        if block_form_suits(solver.bodies):        # several small buildings: A^-T's blocks are the smaller form
            if progress:
                progress("blocks", 0, 1)
            self.inverse = CompressedInverse(solver.inverse_transpose(), panel_blocks(solver.triangles))
            if progress:
                progress("blocks", 1, 1)
        else:
            self.inverse = solver.inverse()
        order = self.inverse.order                                      # everything below in the inverse's order
        self._freestream = np.array(config.freestream, dtype=float)
        self._freestream_sigma = solver.solve_rhs(-(solver.normals @ self._freestream))[order].astype(SINGLE)
        uniform = np.zeros((3, len(solver), 3))
        uniform[0, :, 0] = uniform[1, :, 1] = uniform[2, :, 2] = 1.0
        response = solver.solve(uniform)                                           # (3, n) east, north, up
        self.lateral_sigma = response[:2, order].astype(SINGLE)
        solver.release()                                                # the float64 factors are not kept
        self.entries = self.inverse.stored
        panels = solver.panels.take(order)
        self.origin = np.append(solver.centroids[:, :2].mean(axis=0), 0.0)    # z = 0 keeps images exact mirrors
        self._influence = PointInfluence(panels.centroids, panels.normals, self.origin)
        self.field = PanelField(panels, config.ground, self.origin, far_factor)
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
        log.debug("coupled solve: %d panels in %d blocks, %.0f %% of n^2 stored", len(solver),
                  len(self.inverse.bounds) - 1, 100.0 * self.inverse.stored / len(solver) ** 2)

    def sigma(self, onsets: Onsets) -> np.ndarray:
        """(N, n) float32 densities, in the inverse's order, answering each vehicle's own onset."""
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

    def flow(self, onsets: Onsets) -> np.ndarray:
        """(N, 3) velocity the buildings induce at each vehicle in response to its own onset, m/s."""
        return self.field.velocity(onsets.x, self.sigma(onsets))

    def compiled_flow(self, kernels, x: np.ndarray, g: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """(N, 3) Guidance's whole flow at a few interacting vehicles in one call of flow.compiled (``kernels``)."""
        return kernels.coupled_flow(x, g, radii, *self._kernel_arguments)

    def lateral(self, x: np.ndarray, lateral: np.ndarray) -> np.ndarray:
        """(m, 3) velocity the buildings induce at x (m, 3) for unit uniform onsets along lateral (m, 3)."""
        return self.field.velocity(x, lateral[:, :2].astype(SINGLE) @ self.lateral_sigma)


class ScaleResponse:
    """Clusters of close buildings, each solved alone; each vehicle coupled to the clusters within a radius.

    Bodies (connected parts of the triangles) whose bounding boxes are
    closer than guidance.cluster_gap form one cluster (transitively). A
    vehicle is coupled to a cluster when it is within guidance.scale_radius
    of the cluster's bounding box; the cluster's densities then answer that
    vehicle's goal and the sources of the other vehicles coupled to it.
    """

    method = "scale"

    def __init__(self, triangles: np.ndarray, config: GuidanceConfig, progress: Progress | None = None):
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
        count = cluster.max() + 1
        for c in range(count):
            part = triangles[cluster == c]
            told = None if progress is None else (lambda stage, done, total, c=c:
                                                  progress(f"cluster {c + 1}/{count}, {stage}", done, total))
            self.clusters.append(CoupledResponse(part, config, SCALE_FAR_FACTOR, progress=told))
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

    def flow(self, onsets: Onsets) -> np.ndarray:
        """(N, 3) velocity the clusters induce at each vehicle in response to its own onset, m/s.

        A vehicle is coupled to the clusters within scale_radius of it or within
        goal_radius of its goal (a building by the goal answers the goal's strong
        sink); every other cluster answers as a dipole to the onset at its centre
        of the free stream and the vehicle's goal (:meth:`_far_flow`).
        """
        radius = self.config.scale_radius
        distance = box_distance(onsets.x, self.boxes)
        close = distance < radius
        coupled = close | (box_distance(onsets.g, self.boxes) < self.config.goal_radius)

        def densities(c: int, index: np.ndarray) -> np.ndarray:
            # the vehicles within scale_radius act on the cluster as sources
            return self.clusters[c].sigma(onsets.take(index, np.nonzero(close[:, c])[0]))

        near = self._induced(onsets.x, distance, coupled, densities)
        return near + self._far_flow(onsets, ~coupled)

    def _far_flow(self, onsets: Onsets, far: np.ndarray) -> np.ndarray:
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
            np.divide((onsets.q / FOUR_PI)[:, None], scale, out=scale)
            for d in range(3):
                onset[d] += scale * to_centre[d]
        p = self._polarizability
        moment = [onset[0] * p[:, 0, d] + onset[1] * p[:, 1, d] + onset[2] * p[:, 2, d] for d in range(3)]
        arm = [onsets.x[:, d, None] - self._bases[None, :, d] for d in range(3)]
        arm_sq = arm[0] ** 2 + arm[1] ** 2 + arm[2] ** 2
        # the field of a dipole p at distance r: (3 (p . r) r / r^2 - p) / (4 pi r^3)
        inverse_cube = np.where(far, 1.0 / (FOUR_PI * arm_sq * np.sqrt(arm_sq)), 0.0)
        along = (moment[0] * arm[0] + moment[1] * arm[1] + moment[2] * arm[2]) / arm_sq
        along *= 3.0
        along *= inverse_cube
        return np.column_stack([(along * arm[d] - inverse_cube * moment[d]).sum(axis=1) for d in range(3)])

    def lateral(self, x: np.ndarray, lateral: np.ndarray) -> np.ndarray:
        """(m, 3) velocity the coupled clusters induce at x (m, 3) for unit uniform onsets along lateral (m, 3)."""
        distance = box_distance(x, self.boxes)
        along = lateral[:, :2].astype(SINGLE)
        return self._induced(x, distance, distance < self.config.scale_radius,
                             lambda c, index: along[index] @ self.clusters[c].lateral_sigma)
