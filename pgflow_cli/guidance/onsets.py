"""One guidance step's point elements: every vehicle's goal sink and the other vehicles' sources (Eq. 7, 8).

For each vehicle k at x_k going to its goal g_k the onset flow is

    v_inf + sink at g_k of strength -target_strength * d_k^3      (Eq. 7, d_k = |x_k - g_k|)
          + for every other vehicle j a source at x_j of strength
            vehicle_strength / d_kj^3                             (Eq. 8, d_kj = |x_k - x_j|)

(fluid convention: sinks attract, sources repel). :class:`Onsets` holds the
strengths of one step and the flow of the vehicles' sources at each
vehicle; the buildings' responses (:mod:`pgflow_cli.guidance.responses`)
answer them. Pure numerics: arrays in, arrays out.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from pgflow_cli.flow import COINCIDENT_SQ, FOUR_PI, ground_images
from pgflow_cli.flow.batched import SINGLE, compiled_kernels

if TYPE_CHECKING:
    from pgflow_cli.scenario.models import GuidanceConfig

#: Squared separations from a matrix product carry about this many units of
#: round-off of the largest |x|^2 (a few additions of terms of that size).
_ROUND_OFF_ULPS = 8

#: Vehicle rows per chunk of the vehicle-vehicle interactions: (rows, N)
#: float64 temporaries of 256 kB at N = 1000, which stay in a core's cache.
_VEHICLE_CHUNK_ELEMENTS = 1 << 15

#: Up to this many vehicles the pairwise differences are formed directly,
#: (N, N, 3) float64 arrays of at most 96 kB: a third of the numpy calls of
#: the chunked product form, which a step of a few drones is made of.
DIRECT_VEHICLES = 64

#: Within (1 + this) x the contact distance of another vehicle a drone near its goal yields in full again
#: (the paper's strength): the goal zone's cap never lets a drone press into one it nearly touches.
CONTACT_GUARD = 0.1


class Onsets:
    """One step's point elements: goal sink strengths q (N,), vehicle source strengths (N, N) or None.

    Vehicle k sees its goal g_k as a sink of strength q_k = -target_strength d_k^3
    (and its image if guidance.mirror_goals with the ground) and every other
    vehicle j as a source of strength vehicles[k, j] (and its image with the
    ground) at sources[j]; vehicle_flow (N, 3) is the flow of those sources at
    each vehicle. ``dtype`` of the pairwise arrays (the strengths among them).
    ``zoned`` (N,) bool: the vehicles whose goal zone caps their yield
    (guidance.goal_zone; None: every vehicle).
    """

    def __init__(self, x: np.ndarray, g: np.ndarray, config: GuidanceConfig, radii: np.ndarray | None,
                 dtype: type = np.float64, zoned: np.ndarray | None = None):
        self.x, self.g = x, g
        self.q = -config.target_strength * np.linalg.norm(x - g, axis=1) ** 3
        self.vehicles = None
        self.sources = x                                                # the vehicles acting as sources
        self._vehicles32 = None
        self.vehicle_flow = np.zeros_like(x)
        self.yielding = False                                           # a goal zone's cap acts at this step
        if radii is not None and len(x):
            self._interact(config, radii, dtype)
            if config.goal_zone > 0.0 and len(x) > 1:
                self._cap_near_goals(config, radii, zoned)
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
        if n <= DIRECT_VEHICLES and dtype is np.float64:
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
        coincident_sq = max(COINCIDENT_SQ, _ROUND_OFF_ULPS * float(np.finfo(dtype).eps) * float(sq.max()))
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
        self.vehicle_flow = flow / FOUR_PI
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
            apart = dist_sq > COINCIDENT_SQ
            dist_sq = np.where(apart, dist_sq, 1.0)
            flow += np.einsum("kj,kjd->kd", np.where(apart, strength, 0.0) / (dist_sq * np.sqrt(dist_sq)), d)
        self.vehicle_flow = flow / FOUR_PI

    def _cap_near_goals(self, config: GuidanceConfig, radii: np.ndarray, zoned: np.ndarray | None) -> None:
        """The goal zone (guidance.goal_zone, goal_yield): near its goal a drone yields to the others only so far.

        The paper's law deadlocks near close goals: the other vehicles' push at
        distance D grows as 1/D^5 (strength 1/D^3), the goal's pull t d / (4 pi)
        vanishes at the goal, so two drones whose goals are a little over a
        contact apart hover short of them for ever. Inside the zone (d < Z)
        vehicle k's row of source strengths is scaled so their direct push at
        it is at most goal_yield x pull / (1 - s(d / Z)), s the smoothstep from
        0 at the goal to 1 at the zone's edge: no cap at the edge (the paper's
        law outside), goal_yield x pull at the goal, so the flow always has a
        goal-ward part of (1 - goal_yield) x pull there and the drone arrives.
        Within (1 + CONTACT_GUARD) contact distances of another drone the row
        is back to full strength: the cap buys liveness, not contact. The
        scaling is of the strengths, so the buildings answer the same onset.
        Priority falls out of it: the drone nearer its goal (or parked at it)
        yields less to the others' push, whatever it is to them. ``zoned``
        (N,) bool: the vehicles that have a goal zone (not followers; None: all).
        """
        distance = np.cbrt(-self.q / config.target_strength)              # |x_k - g_k|, from the sink strength
        rows = np.flatnonzero((distance < config.goal_zone) & (True if zoned is None else zoned))
        if not len(rows):
            return
        edge = np.clip(distance[rows] / config.goal_zone, 0.0, 1.0)
        left = 1.0 - edge * edge * (3.0 - 2.0 * edge)                     # 1 - smoothstep: 1 at the goal, 0 at the edge
        pull = config.target_strength * distance[rows] / FOUR_PI
        push = np.linalg.norm(self.vehicle_flow[rows], axis=1)
        allowed = config.goal_yield * pull
        weight = np.where(push * left > allowed, allowed / np.where(push > 0.0, push * left, 1.0), 1.0)
        delta = self.x[rows, None, :] - self.x[None, :, :]                # (r, N, 3)
        apart = np.sqrt(np.einsum("rjd,rjd->rj", delta, delta))
        apart[np.arange(len(rows)), rows] = np.inf                        # not itself
        contact = radii[rows, None] + radii[None, :]
        guard = np.clip(((1.0 + CONTACT_GUARD) * contact - apart) / (CONTACT_GUARD * contact), 0.0, 1.0).max(axis=1)
        weight = np.maximum(weight, guard)
        capped = weight < 1.0
        if not np.any(capped):
            return
        rows, weight = rows[capped], weight[capped]
        self.yielding = True
        self.vehicles[rows] *= weight[:, None].astype(self.vehicles.dtype)
        self.vehicle_flow[rows] *= weight[:, None]

    def take(self, index: np.ndarray, sources: np.ndarray) -> "Onsets":
        """The onsets of the vehicles ``index`` with only the vehicles ``sources`` as sources (float32 strengths)."""
        part = object.__new__(Onsets)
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

