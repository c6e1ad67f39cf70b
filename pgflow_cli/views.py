"""The orthographic views the figures draw a scene in, and what each view shows (ENU metres, pure numpy).

A :class:`View` looks along a unit ``direction``; its screen axes ``right`` and
``up`` make ``right x up = -direction``, so the screen faces the viewer.
:func:`scene_views` picks the views a scene needs: the top view, a side view
and, for each gate, tunnel or torus, the view along its passage, so an opening
is seen as a hole and not edge-on.  :func:`front_faces` and
:func:`outline_edges` give a solid's visible panels and silhouette in a view
(one translucent layer and a crisp outline, instead of every panel edge), and
:func:`opening_outlines` the wireframe of each passage.  :func:`closest_approaches`
finds where two drones pass closest in a flight.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from pgflow_cli.geometry.shapes import shape_of

if TYPE_CHECKING:
    import trimesh

    from pgflow_cli.scenario.models import Scenario

UP = np.array([0.0, 0.0, 1.0])
MAX_VIEWS = 4                 # the top view and up to three side views: more would not read
SAME_DIRECTION_COS = 0.999    # passages within ~2.5 degrees share one view
VERTICAL_SIN = 1e-6           # a passage this close to vertical is seen in the top view
FEATURE_EDGE_RAD = np.radians(80.0)   # creases sharper than this are outlined (a box's 90 degree edges)
_COMPASS = {(0, 1): "from the south", (0, -1): "from the north", (1, 0): "from the west", (-1, 0): "from the east"}
_AXIS_NAMES = ("x east [m]", "y north [m]", "z up [m]")


@dataclass(frozen=True)
class View:
    """An orthographic view looking along ``direction`` with screen axes ``right`` and ``up`` (unit, ENU)."""

    title: str
    direction: tuple[float, float, float]
    right: tuple[float, float, float]
    up: tuple[float, float, float]

    def project(self, points: np.ndarray) -> np.ndarray:
        """points (..., 3) -> screen coordinates (..., 2), m."""
        return np.asarray(points, dtype=float) @ np.array([self.right, self.up]).T

    @property
    def labels(self) -> tuple[str, str]:
        """Axis labels of the screen's x and y, a world axis where they are one."""
        return _axis_label(self.right), _axis_label(self.up)


def _axis_label(vector: Sequence[float]) -> str:
    v = np.asarray(vector)
    axis = int(np.argmax(np.abs(v)))
    if abs(v[axis]) > SAME_DIRECTION_COS and v[axis] > 0:
        return _AXIS_NAMES[axis]
    return "along ({:.2f}, {:.2f}, {:.2f}) [m]".format(*(v + 0.0))


TOP = View("top view", (0.0, 0.0, -1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))


def view_along(direction: Sequence[float], title: str = "view") -> View:
    """The view looking along ``direction`` (or its opposite: whichever puts ``right`` the positive way).

    ``up`` leans to +z; a horizontal ``direction`` gets the compass side it is
    seen from in its title, e.g. (0, 1, 0): "view (from the south)".  Raises
    ValueError for a vertical direction (that is :data:`TOP`).
    """
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    right = np.cross(d, UP)
    norm = np.linalg.norm(right)
    if norm < VERTICAL_SIN:
        raise ValueError(f"direction {tuple(direction)} is vertical: that is the top view")
    right /= norm
    if right[int(np.argmax(np.abs(right)))] < 0:     # look from the other side: right runs the positive way
        d, right = -d, -right
    up = np.cross(right, d)
    if np.max(np.abs(d[:2])) > 1.0 - 1e-9:           # along x or y: say which side it is seen from
        title = f"{title} ({_COMPASS[int(round(d[0])), int(round(d[1]))]})"
    return View(title, *(tuple(float(c) + 0.0 for c in v) for v in (d, right, up)))


SOUTH = view_along((0.0, 1.0, 0.0), "side view")
EAST = view_along((-1.0, 0.0, 0.0), "side view")


def _yaw(yaw_deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def passage_direction(building) -> np.ndarray | None:
    """Unit world direction of a building's passage (a gate's, tunnel's or torus's), else None."""
    passage = shape_of(building).passage(building)
    return None if passage is None else _yaw(building.yaw_deg) @ passage[0]


def scene_views(scenario: Scenario | None) -> list[View]:
    """The views a scene is drawn in: the top view, a side view and one view along each passage.

    The side view is from the south (x-z), or from the east (y-z) when the first
    passage runs more along y than along x, so it looks across it.  Passages that
    share a direction (up to sign) share a view, the side view's too; a vertical
    one is the top view; at most :data:`MAX_VIEWS` views are made.
    """
    passages: list[tuple[str, np.ndarray]] = []
    for building in scenario.buildings if scenario is not None else ():
        d = passage_direction(building)
        if d is not None and np.linalg.norm(np.cross(d, UP)) >= VERTICAL_SIN:
            passages.append((building.name, d))
    # the side view stays on a world axis (x-z or y-z), the one more across the first passage (south on a tie)
    side = EAST if passages and abs(passages[0][1][1]) > abs(passages[0][1][0]) + 1e-9 else SOUTH
    groups: list[tuple[np.ndarray, list[str]]] = [(np.asarray(side.direction), [])]   # the side view's own
    for name, d in passages:
        group = next((g for g in groups if abs(float(np.dot(g[0], d))) > SAME_DIRECTION_COS), None)
        if group is None and len(groups) < MAX_VIEWS - 1:
            group = (d, [])
            groups.append(group)
        if group is not None:
            group[1].append(name)
    views = [TOP, side if not groups[0][1] else view_along(side.direction, f"through {', '.join(groups[0][1])}")]
    return views + [view_along(d, f"through {', '.join(names)}") for d, names in groups[1:]]


def front_faces(mesh: trimesh.Trimesh, view: View) -> np.ndarray:
    """(f,) bool: the faces of a closed ``mesh`` turned towards the viewer of ``view``."""
    return np.asarray(mesh.face_normals) @ np.asarray(view.direction) < -1e-9


def outline_edges(mesh: trimesh.Trimesh, view: View) -> np.ndarray:
    """(e, 2, 3) world segments outlining ``mesh`` in ``view``: its silhouette and its sharp visible creases.

    An edge is drawn where a face turned to the viewer meets one that is not
    (the silhouette, the rim of a hole) or where two visible faces meet at more
    than :data:`FEATURE_EDGE_RAD`.
    """
    front = front_faces(mesh, view)
    pairs = np.asarray(mesh.face_adjacency)
    if len(pairs) == 0:
        return np.zeros((0, 2, 3))
    a, b = front[pairs[:, 0]], front[pairs[:, 1]]
    keep = (a != b) | (a & b & (np.asarray(mesh.face_adjacency_angles) > FEATURE_EDGE_RAD))
    return np.asarray(mesh.vertices)[np.asarray(mesh.face_adjacency_edges)[keep]]


def opening_outlines(scenario: Scenario | None) -> list[np.ndarray]:
    """Polylines (p, 3) of every opening, world ENU: a passage's two ends and its corner lines, a torus's hole."""
    lines: list[np.ndarray] = []
    for b in scenario.buildings if scenario is not None else ():
        passage = shape_of(b).passage(b)
        if passage is not None:
            rotation, center = _yaw(b.yaw_deg), np.asarray(b.center, dtype=float)
            lines += [line @ rotation.T + center for line in passage[1]]
    return lines


def outline_hull(points: np.ndarray) -> np.ndarray:
    """(h, 2) convex hull of 2-D ``points`` (n, 2), counter-clockwise (the arena box's outline in a view)."""
    pts = sorted({(round(float(x), 12), round(float(y), 12)) for x, y in points})
    if len(pts) < 3:
        return np.array(pts)

    def half(sequence):
        chain: list[tuple[float, float]] = []
        for p in sequence:
            while len(chain) >= 2 and ((chain[-1][0] - chain[-2][0]) * (p[1] - chain[-2][1])
                                       - (chain[-1][1] - chain[-2][1]) * (p[0] - chain[-2][0])) <= 0:
                chain.pop()
            chain.append(p)
        return chain[:-1]

    return np.array(half(pts) + half(reversed(pts)))


@dataclass(frozen=True)
class Approach:
    """Two drones at their closest: ``tick`` of the log, centre ``distance_m``, ``midpoint`` (3,) ENU."""

    first: int
    second: int
    tick: int
    distance_m: float
    midpoint: np.ndarray


def closest_approaches(positions: np.ndarray, limit: int) -> list[Approach]:
    """The ``limit`` closest pairs of a flight ``positions`` (T, N, 3) at their closest tick, nearest first."""
    p = np.asarray(positions, dtype=float)
    n = p.shape[1] if p.ndim == 3 else 0
    found = []
    for i in range(n):
        for j in range(i + 1, n):
            distance = np.linalg.norm(p[:, i] - p[:, j], axis=-1)
            if len(distance) == 0 or not np.isfinite(distance).any():
                continue
            k = int(np.nanargmin(distance))
            found.append(Approach(i, j, k, float(distance[k]), (p[k, i] + p[k, j]) / 2.0))
    return sorted(found, key=lambda a: a.distance_m)[:limit]
