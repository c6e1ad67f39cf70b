"""Safe landing: a drone sent to land above a building first moves off the building's footprint, then descends.

A building's *footprint* is its horizontal projection.  For a closed mesh it
is the union of the projections of its upward-facing triangles (every
vertical line through the solid leaves it through one; the vertical faces
project onto edges those triangles already have), so the 2-D distance of a
point to the footprint is the least distance to those triangles, 0 inside.
A drone's landing spot is *clear* when its centre is at least its radius
plus ``fly.landing_margin_m`` from every footprint: a Tello's ``land`` comes
straight down (and drifts a few centimetres), so a clear spot is one it can
descend from without touching a roof, a lintel or a ledge on the way.

:class:`SafeLanding` picks, for a drone that is not clear, the nearest clear
spot inside the geofence: the first ring around it (every 5 cm out, every 5
degrees round) with a clear point, and on that ring the point farthest from
the footprints, then 10 cm further on, so that the drone is clear before it
gets there.  The ring search finds the true nearest clear spot to within one
ring (5 cm) and one arc step (under 9 cm at 1 m): landing there instead is
what the margin is for.  All positions ENU metres.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from pgflow_cli.loop import LOOP_TIME_SLACK, Event

#: a triangle whose normal is closer than this to horizontal is a wall: it projects onto a segment
_UPWARD_NZ = 1e-6
#: projected triangles smaller than this (m^2) are dropped (a sliver adds nothing the others do not cover)
_MIN_AREA_M2 = 1e-12
#: the ring search around a drone: ring spacing (m), directions per ring
_RING_STEP_M = 0.05
_DIRECTIONS = 72
_FIRST_RINGS = 4          # rings asked first; each further batch doubles
#: the spot lies this far past the first clear ring, so that the drone is clear before it arrives, m
_PAST_EDGE_M = 0.1
#: candidates per distance evaluation (bounds the (points, triangles) work arrays)
_CHUNK_ELEMENTS = 1 << 20


class Footprints:
    """The buildings' footprints as 2-D triangles.

    triangles : (n, 3, 2) float, m (x, y), counter-clockwise or not;
    owners : n ints, the building (an index into ``names``) each triangle belongs to;
    names : the buildings' names, for events.
    """

    def __init__(self, triangles: np.ndarray, owners: np.ndarray, names: Sequence[str]):
        triangles = np.asarray(triangles, dtype=float).reshape(-1, 3, 2)
        owners = np.asarray(owners, dtype=int).reshape(-1)
        a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
        area = 0.5 * np.abs(_cross(b - a, c - a))
        keep = area > _MIN_AREA_M2
        self.triangles, self.owners, self.names = triangles[keep], owners[keep], tuple(names)
        self._boxes = np.stack([self.triangles.min(axis=1), self.triangles.max(axis=1)], axis=1)   # (n, 2, 2)

    @classmethod
    def from_meshes(cls, meshes: Sequence) -> "Footprints":
        """The footprints of building meshes (:class:`pgflow_cli.geometry.BuildingMesh`: ``mesh``, ``names``)."""
        triangles, owners, names = [], [], []
        for k, building in enumerate(meshes):
            mesh = building.mesh
            up = np.asarray(mesh.face_normals)[:, 2] > _UPWARD_NZ
            triangles.append(np.asarray(mesh.triangles)[up][:, :, :2])
            owners.append(np.full(int(np.count_nonzero(up)), k))
            names.append("+".join(building.names))
        if not triangles:
            return cls(np.zeros((0, 3, 2)), np.zeros(0, dtype=int), ())
        return cls(np.concatenate(triangles), np.concatenate(owners), names)

    def distance(self, points: np.ndarray, near: np.ndarray | None = None,
                 reach_m: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
        """(distance (m,) m, building (m,) int) of 2-D ``points`` (m, 2) to the nearest footprint (0 inside).

        With ``near`` (2,) and ``reach_m``, only the triangles whose bounding box
        comes within ``reach_m`` of ``near`` are asked (points within r of
        ``near`` get their exact distance wherever it is below ``reach_m - r``).
        With no buildings (or none asked) the distance is inf and the building -1.
        """
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        distance = np.full(len(p), math.inf)
        nearest = np.full(len(p), -1)
        asked = np.arange(len(self.triangles))
        if near is not None and math.isfinite(reach_m):
            gap = np.maximum(np.maximum(self._boxes[:, 0] - near, near - self._boxes[:, 1]), 0.0)
            asked = np.flatnonzero(np.hypot(gap[:, 0], gap[:, 1]) <= reach_m)
        if not len(asked) or not len(p):
            return distance, nearest
        triangles = self.triangles[asked]
        step = max(1, _CHUNK_ELEMENTS // len(triangles))
        for start in range(0, len(p), step):
            rows = slice(start, start + step)
            d = _point_triangle_distance(p[rows], triangles)               # (m, n)
            k = np.argmin(d, axis=1)
            distance[rows] = d[np.arange(len(k)), k]
            nearest[rows] = self.owners[asked[k]]
        return distance, nearest


class SafeLanding:
    """Where N drones may land: straight down where clear, else first to the nearest clear spot.

    names : N drones;  footprints : Footprints;  clear_m : (N,) m, radius + margin per drone;
    box : (2, 3) the geofence (its x, y bounds, shrunk by ``clear_m``, hold the spots);
    timeout_s : a drone not clear this long after it began to move lands where it is.

    The missions (:class:`pgflow_cli.missions.Missions`) ask :meth:`begin` when
    drones are sent to land and :meth:`advance` every tick while some are
    CLEARING; ``spots`` (N, 3) is where each is guided (NaN: none).  Events:
    ``landing_offset`` (it moves off, naming the building and the spot),
    ``landing_clear`` (clear: it lands), ``landing_unguided`` (it comes straight
    down above a building: pose stale, no clear spot, or out of time).
    """

    def __init__(self, names: Sequence[str], footprints: Footprints, clear_m: np.ndarray, box: np.ndarray,
                 timeout_s: float):
        self.names = tuple(names)
        self.footprints = footprints
        self.clear_m = np.asarray(clear_m, dtype=float).reshape(-1)
        self.box = np.asarray(box, dtype=float).reshape(2, 3)
        self.timeout_s = float(timeout_s)
        angles = np.arange(_DIRECTIONS) * (2.0 * math.pi / _DIRECTIONS)
        self._directions = np.column_stack([np.cos(angles), np.sin(angles)])   # (D, 2)
        self.spots = np.full((len(self.names), 3), math.nan)
        self._since = np.full(len(self.names), math.nan)     # loop time each began to move off, s

    def begin(self, tick: int, t: float, chosen: np.ndarray, positions: np.ndarray,
              stale: np.ndarray) -> tuple[np.ndarray, list[Event]]:
        """Drones ``chosen`` (k,) are sent to land: (clearing (k,) bool, events).

        ``positions`` (N, 3) m; ``stale`` (N,) bool, poses too old to guide by.
        """
        blocked, building = self.blocked(chosen, positions[chosen])
        clearing = np.zeros(len(chosen), dtype=bool)
        events: list[Event] = []
        for j, (i, over, k) in enumerate(zip(chosen, blocked, building)):
            if not over:
                continue
            spot = None if stale[i] else self.spot(i, positions[i])
            where = "above building {} at ({:.2f}, {:.2f}, {:.2f}) m".format(self.footprints.names[k], *positions[i])
            if spot is None:
                why = "its pose is stale, it cannot be guided" if stale[i] else "no clear spot in the geofence"
                events.append(Event(t, tick, "landing_unguided", (self.names[i],), f"{where} and {why}: straight down"))
                continue
            clearing[j] = True
            self.spots[i], self._since[i] = spot, t
            events.append(Event(t, tick, "landing_offset", (self.names[i],),
                                "{}: moving {:.2f} m to ({:.2f}, {:.2f}) m before landing".format(
                                    where, float(np.hypot(*(spot[:2] - positions[i, :2]))), *spot[:2])))
        return clearing, events

    def advance(self, tick: int, t: float, chosen: np.ndarray, positions: np.ndarray,
                stale: np.ndarray) -> tuple[np.ndarray, list[Event]]:
        """CLEARING drones ``chosen`` (k,): (done (k,) bool: clear, out of time or blind, they land; events)."""
        blocked, _ = self.blocked(chosen, positions[chosen])
        done = np.zeros(len(chosen), dtype=bool)
        events: list[Event] = []
        for j, (i, over) in enumerate(zip(chosen, blocked)):
            moving_s = t - self._since[i]
            if stale[i]:
                kind, detail = "landing_unguided", f"pose stale after {moving_s:.2f} s moving off: straight down"
            elif not over:
                kind, detail = "landing_clear", "clear of the buildings at ({:.2f}, {:.2f}) m after {:.2f} s: " \
                                                "landing".format(*positions[i, :2], moving_s)
            elif moving_s >= self.timeout_s - LOOP_TIME_SLACK:
                kind, detail = "landing_unguided", "not clear after {:.2f} s (fly.landing_offset_s): straight down " \
                                                   "at ({:.2f}, {:.2f}) m".format(moving_s, *positions[i, :2])
            else:
                continue
            done[j] = True
            self.spots[i] = math.nan
            events.append(Event(t, tick, kind, (self.names[i],), detail))
        return done, events

    def blocked(self, index: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(blocked (k,) bool, building (k,) int) for drones ``index`` (k,) at ``positions`` (k, 3)."""
        index = np.asarray(index, dtype=int).reshape(-1)
        gap, building = self.footprints.distance(np.asarray(positions, dtype=float).reshape(-1, 3)[:, :2])
        return ~(gap >= self.clear_m[index]), building

    def spot(self, i: int, position: np.ndarray) -> np.ndarray | None:
        """The nearest clear spot (3,) for drone ``i`` at ``position`` (3,), at its height; None: none in the fence."""
        here = np.asarray(position, dtype=float).reshape(3)
        clear = self.clear_m[i]
        low, high = self.box[0, :2] + clear, self.box[1, :2] - clear
        reach = float(np.hypot(*(self.box[1, :2] - self.box[0, :2])))
        rings = np.arange(1, int(math.ceil(reach / _RING_STEP_M)) + 1) * _RING_STEP_M
        start, count = 0, _FIRST_RINGS
        while start < len(rings):
            radii = rings[start:start + count]
            start, count = start + count, 2 * count          # most spots are a few rings out: ask those first
            candidates = (here[:2] + radii[:, None, None] * self._directions[None]).reshape(-1, 2)   # (R D, 2)
            inside = np.all((candidates >= low) & (candidates <= high), axis=1)
            gap = np.full(len(candidates), -math.inf)
            # a triangle farther than the outer ring + the clear distance + 1 m changes no verdict nor choice nearby
            gap[inside] = self.footprints.distance(candidates[inside], here[:2], radii[-1] + clear + 1.0)[0]
            ok = (gap >= clear).reshape(len(radii), _DIRECTIONS)
            rows = np.flatnonzero(ok.any(axis=1))
            if not len(rows):
                continue
            ring = rows[0]
            choice = int(np.argmax(np.where(ok[ring], gap.reshape(len(radii), -1)[ring], -math.inf)))
            direction = self._directions[choice]
            point = here[:2] + (radii[ring] + _PAST_EDGE_M) * direction
            if not (np.all((point >= low) & (point <= high)) and self.footprints.distance(point)[0][0] >= clear):
                point = here[:2] + radii[ring] * direction       # past the edge is fenced or built on: the ring itself
            return np.array([point[0], point[1], here[2]])
        return None


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _point_triangle_distance(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(m, n) 2-D distance of ``points`` (m, 2) to the filled ``triangles`` (n, 3, 2): 0 inside or on them."""
    px, py = points[:, 0:1], points[:, 1:2]                         # (m, 1)
    best = np.full((len(points), len(triangles)), math.inf)
    positive = np.ones(best.shape, dtype=bool)
    negative = np.ones(best.shape, dtype=bool)
    for k in range(3):
        u, v = triangles[:, k], triangles[:, (k + 1) % 3]          # (n, 2)
        ex, ey = v[:, 0] - u[:, 0], v[:, 1] - u[:, 1]
        ox, oy = px - u[:, 0], py - u[:, 1]                         # (m, n)
        side = ex * oy - ey * ox
        positive &= side >= 0.0
        negative &= side <= 0.0
        along = np.clip((ox * ex + oy * ey) / (ex * ex + ey * ey), 0.0, 1.0)
        gx, gy = ox - along * ex, oy - along * ey
        np.minimum(best, gx * gx + gy * gy, out=best)
    return np.where(positive | negative, 0.0, np.sqrt(best))
