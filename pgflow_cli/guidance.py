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
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from pgflow_cli.flow import PanelSolver, ground_images, point_source_normal_influence, point_source_velocity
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


def _merge_duplicates(sources: np.ndarray, strengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coincident point elements as one: sources (s, 3), strengths (N, s) -> (u, 3), (N, u)."""
    unique, index = np.unique(sources, axis=0, return_inverse=True)
    if len(unique) == len(sources):
        return sources, strengths
    merged = np.zeros((len(strengths), len(unique)))
    for_each = np.broadcast_to(index.reshape(-1), strengths.shape)
    np.add.at(merged, (np.arange(len(strengths))[:, None], for_each), strengths)
    return unique, merged


def standoff(scenario: "Scenario") -> float:
    """Metres by which buildings are grown for guidance: the largest drone radius plus ``standoff_margin``."""
    return max(d.radius for d in scenario.drones) + scenario.guidance.standoff_margin


def _surface_guard(triangles: np.ndarray, bodies) -> "ClearanceField":
    """The signed-distance field of the guidance bodies (closed meshes; rebuilt from the triangles if not given)."""
    import trimesh

    from pgflow_cli.geometry import ClearanceField

    if bodies is None:
        bodies = [trimesh.Trimesh(triangles.reshape(-1, 3), np.arange(3 * len(triangles)).reshape(-1, 3),
                                  process=True)]
    return ClearanceField(bodies)


class Guidance:
    """The PGFlow guidance law for a static set of buildings.

    triangles : (n, 3, 3) float, every building's panels in world ENU, m
        (watertight, outward meshes; empty for free space)
    config : the scenario's ``guidance:`` block
    drone_radii : (N,) float, each vehicle's collision radius (m), in the
        order of the positions given to :meth:`flow`; None: every vehicle
        has the default Drone radius. Vehicle-vehicle strengths (Eq. 8) are
        capped at contact (distance = sum of the radii).
    dtype : float type of the per-step solve (sigma = RHS A^-T). float64 is
        exact to round-off; float32 halves the memory traffic of that product,
        the dominant cost per step, for a relative error of order 1e-6.
    """

    def __init__(self, triangles: np.ndarray, config: GuidanceConfig = GuidanceConfig(),
                 drone_radii: np.ndarray | None = None, *, dtype: type = np.float64,
                 bodies: "Sequence[trimesh.Trimesh] | None" = None):
        self.config = config
        self._freestream = np.array(config.freestream, dtype=float)
        if config.ground and self._freestream[2] != 0.0:
            raise ValueError("guidance.freestream must be horizontal when guidance.ground is on "
                             "(a vertical stream would cross the ground wall)")
        self._radii = None if drone_radii is None else np.asarray(drone_radii, dtype=float).reshape(-1)
        if self._radii is not None and np.any(~(self._radii > 0.0)):
            raise ValueError("drone radii must be positive")
        tri = np.asarray(triangles, dtype=float).reshape(-1, 3, 3)
        self.solver = PanelSolver(tri, ground=config.ground) if len(tri) else None
        if self.solver is not None:
            normals = self.solver.normals
            self._freestream_rhs = -(normals @ self._freestream)                    # (n,)
            # the building response to unit uniform flows east and north (the tie-break onsets)
            uniform = np.zeros((2, len(self.solver), 3))
            uniform[0, :, 0] = uniform[1, :, 1] = 1.0
            self._lateral_sigma = self.solver.solve(uniform)                        # (2, n)
            self._inverse_t = self.solver.inverse_transpose().astype(dtype, copy=False)  # sigma = rhs A^-T
            self._freestream_sigma = self.solver.solve_rhs(self._freestream_rhs)
        self._cos_stall = np.cos(np.radians(config.stall_angle_deg))
        # the surface guard: centroid collocation leaks a little between collocation points, and a
        # drone that lags its command can cross a body's surface, inside which the flow is meaningless
        self._guard = _surface_guard(tri, bodies) if len(tri) else None
        log.debug("guidance: %d panels, ground %s", 0 if self.solver is None else len(self.solver),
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
        return np.zeros((0, 3, 3)) if self.solver is None else self.solver.triangles

    # ------------------------------------------------------------------ flow

    def _check(self, positions: np.ndarray, goals: np.ndarray, interact: bool) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(positions, dtype=float)
        g = np.asarray(goals, dtype=float)
        if x.ndim != 2 or x.shape[1] != 3 or g.shape != x.shape:
            raise ValueError(f"positions and goals must both have shape (N, 3), got {x.shape} and {g.shape}")
        if interact and self._radii is not None and len(self._radii) != len(x):
            raise ValueError(f"{len(x)} positions for {len(self._radii)} drone radii")
        return x, g

    def _elements(self, x: np.ndarray, g: np.ndarray, interact: bool) -> tuple[np.ndarray, np.ndarray]:
        """Every vehicle's point elements: sources (s, 3) and strengths (N, s), images included.

        The sources are the goals, the vehicles (if they interact) and, with
        the ground on, the vehicles' images (and the goals' if guidance.mirror_goals).
        """
        cfg = self.config
        n = len(x)
        goal_distance = np.linalg.norm(x - g, axis=1)
        goal = np.diag(-cfg.target_strength * goal_distance ** 3)
        images = cfg.ground and cfg.mirror_goals
        if not interact:
            return (np.concatenate([g, ground_images(g)]) if images else g,
                    np.concatenate([goal, goal], axis=1) if images else goal)
        radii = (np.full(n, Drone.model_fields["radius"].default) if self._radii is None else self._radii)
        separation = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
        contact = radii[:, None] + radii[None, :]
        vehicle = cfg.vehicle_strength / np.maximum(separation, contact) ** 3
        np.fill_diagonal(vehicle, 0.0)                                 # its own source is not in its flow
        sources, strengths = [g, x], [goal, vehicle]
        if cfg.ground:
            sources.append(ground_images(x))
            strengths.append(vehicle)
        if images:
            sources.append(ground_images(g))
            strengths.append(goal)
        return np.concatenate(sources), np.concatenate(strengths, axis=1)

    def _building_sigma(self, sources: np.ndarray, strengths: np.ndarray) -> np.ndarray:
        """(N, n) panel densities for every vehicle's onset, in one multi-right-hand-side solve.

        sigma_k = A^-1 RHS_k, RHS_k = -(v_inf + sum_s strengths[k, s] v_s) . n: solved per
        vehicle (N right-hand sides), or per source when there are fewer sources
        than vehicles (a field of lone vehicles sharing a goal).
        """
        influence = point_source_normal_influence(self.solver.centroids, self.solver.normals, sources)
        dtype = self._inverse_t.dtype
        if len(sources) < len(strengths):
            unit = influence.T.astype(dtype, copy=False) @ self._inverse_t                  # (s, n)
            return self._freestream_sigma - strengths @ unit.astype(float, copy=False)
        rhs = self._freestream_rhs - strengths @ influence.T                            # (N, n)
        return (rhs.astype(dtype, copy=False) @ self._inverse_t).astype(float, copy=False)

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
        sources, strengths = _merge_duplicates(*self._elements(x, g, interact))
        v = self._freestream + point_source_velocity(x, sources, strengths)
        if self.solver is not None:
            v = v + self.solver.velocity(x, self._building_sigma(sources, strengths))
        return v

    # -------------------------------------------------------------- commands

    def _lateral_flow(self, x: np.ndarray, lateral: np.ndarray) -> np.ndarray:
        """(m, 3) flow at x of unit uniform onsets along the horizontal directions lateral (m, 3)."""
        if self.solver is None:
            return lateral
        return lateral + self.solver.velocity(x, lateral[:, :2] @ self._lateral_sigma)

    def commands(self, positions: np.ndarray, goals: np.ndarray, *, interact: bool = True) -> np.ndarray:
        """Velocity commands, ENU m/s, one per vehicle: (N, 3) from positions and goals (N, 3) m.

        The flow direction times guidance.speed, scaled by d / braking_distance
        inside the braking distance (zero at the goal), never longer than the
        speed; where the flow stalls, a sideways potential-flow onset breaks
        the tie; below guidance.ground_clearance the descent rate is limited
        so that z = 0 is never crossed. ``interact`` as in :meth:`flow`.
        """
        cfg = self.config
        x, g = self._check(positions, goals, interact)
        flow = self.flow(x, g, interact=interact)
        to_goal = g - x
        distance = np.linalg.norm(to_goal, axis=1)
        en_route = distance > 0.0
        goal_dir = to_goal / np.where(en_route, distance, 1.0)[:, None]
        attraction = cfg.target_strength * distance / _FOUR_PI          # the goal sink's speed at the vehicle
        flow_speed = np.linalg.norm(flow, axis=1)
        moving = flow_speed > 0.0
        weak = np.clip(1.0 - flow_speed / (cfg.stall_ratio * np.where(en_route, attraction, 1.0)), 0.0, 1.0)
        away = -np.einsum("nd,nd->n", flow, goal_dir) / np.where(moving, flow_speed, 1.0)
        backwards = np.clip((away - self._cos_stall) / max(1.0 - self._cos_stall, np.finfo(float).eps),
                            0.0, 1.0)
        stall = np.where(en_route, np.maximum(weak, np.where(moving, backwards, 0.0)), 0.0)
        direction = flow.copy()
        stalled = np.nonzero(stall > 0.0)[0]
        if len(stalled):
            left = np.cross(_UP, goal_dir[stalled])
            left_norm = np.linalg.norm(left, axis=1)
            left = np.where((left_norm >= _VERTICAL_SINE)[:, None],
                            left / np.maximum(left_norm, _VERTICAL_SINE)[:, None], _EAST)
            tiebreak = (cfg.tiebreak_gain * attraction[stalled] * stall[stalled])[:, None]
            direction[stalled] += tiebreak * self._lateral_flow(x[stalled], left)
        norm = np.linalg.norm(direction, axis=1)
        speed = cfg.speed * np.minimum(distance / cfg.braking_distance, 1.0)
        command = direction * (np.where(norm > 0.0, speed, 0.0) / np.where(norm > 0.0, norm, 1.0))[:, None]
        # below ground_clearance the descent rate shrinks with the height: z decays, never reaching 0
        floor = -cfg.speed * np.clip(x[:, 2] / cfg.ground_clearance, 0.0, 1.0)
        command[:, 2] = np.maximum(command[:, 2], floor)
        if self._guard is not None:
            command = self._guarded(x, command, speed)
        return command

    def _guarded(self, x: np.ndarray, command: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """Commands with no component into a guidance body near its surface, and a push out from inside.

        x, command (N, 3); speed (N,) m/s, the cap.  Within guard_distance of a
        body the inward normal component is removed; inside a body the push out
        grows linearly to the full speed at guard_distance deep.
        """
        guard = self.config.guard_distance
        distance, outward = self._guard.nearest(x)
        near = np.nonzero(distance < guard)[0]
        if not len(near):
            return command
        c, n, d = command[near], outward[near], distance[near]
        c = c - np.minimum(np.einsum("nd,nd->n", c, n), 0.0)[:, None] * n
        c = c + (speed[near] * np.clip(-d / guard, 0.0, 1.0))[:, None] * n
        norm = np.linalg.norm(c, axis=1)
        scale = np.where(norm > speed[near], speed[near] / np.where(norm > 0.0, norm, 1.0), 1.0)
        guarded = command.copy()
        guarded[near] = c * scale[:, None]
        return guarded
