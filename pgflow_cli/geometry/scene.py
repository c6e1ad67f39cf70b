"""A scenario's buildings -> world meshes: placement, growing, and fusing the ones that touch.

Every building becomes ONE closed, outward-facing, non-self-intersecting
:class:`trimesh.Trimesh` in world ENU metres whose edges are at most the panel
size, and never coarser than the thinnest wall of the part (a wall of
thickness t meshed at panel size h gives cond(A) ~ h/t, DESIGN section 2):
its shape's coarse solid (:mod:`pgflow_cli.geometry.shapes`), posed (tilt,
yaw, then the centre), remeshed and refined (:mod:`pgflow_cli.geometry.remesh`).
Buildings that touch or overlap are fused by a boolean union, or refused.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import trimesh

from pgflow_cli.geometry.budget import check_budget, check_panels, panel_sizes
from pgflow_cli.geometry.remesh import finish
from pgflow_cli.geometry.shapes import grown, min_thickness, shape_of
from pgflow_cli.geometry.solid import GeometryError, effective_panel, touching, union

if TYPE_CHECKING:
    from pgflow_cli.scenario.models import Scenario

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BuildingMesh:
    """One solid of the scene: a building, or several that touch, fused into one."""

    names: tuple[str, ...]
    shapes: tuple[str, ...]
    mesh: trimesh.Trimesh
    """world ENU metres, watertight, outward, refined; shared by every caller: copy() before changing it"""
    panel_size: float
    """the edge length actually used, m"""
    min_thickness: float
    """the thinnest wall among the buildings, m"""


def _pose(building) -> np.ndarray:
    """(4, 4) local -> world ENU: the shape's tilt (a torus: +z onto its axis), yaw about +z, then the centre."""
    pose = trimesh.transformations.rotation_matrix(math.radians(building.yaw_deg), [0.0, 0.0, 1.0])
    tilt = shape_of(building).tilt(building)
    if tilt is not None:
        pose = pose @ tilt
    pose[:3, 3] = building.center
    return pose


def _world_solid(building, panel_size: float, base_dir: Path,
                 standoff_m: float = 0.0) -> tuple[trimesh.Trimesh, bool, float, float]:
    """(world solid, final?, effective panel, thickness) of one building, grown by ``standoff_m``."""
    shape = shape_of(building)
    building = grown(building, standoff_m)
    thickness = min_thickness(building, base_dir) + shape.offset_thickness(standoff_m)
    panel = effective_panel(panel_size, thickness)
    solid, final = shape.coarse(building, panel, base_dir)
    solid = shape.offset(solid, standoff_m)
    solid.apply_transform(_pose(building))
    return solid, final, panel, thickness


def building_mesh(building, panel_size: float, base_dir: Path = Path(".")) -> trimesh.Trimesh:
    """One building of a scenario as a refined, watertight, outward mesh in world ENU metres.

    The building is scaled (mesh files), yawed by ``yaw_deg`` about +z (a
    torus's +z is first turned onto its ``axis``, given before yaw) and moved
    to ``center``.  Edges are at most min(panel_size, min_thickness(building)).
    """
    solid, final, panel, _ = _world_solid(building, panel_size, base_dir)
    try:
        return finish(solid, panel, f"building {building.name!r}", final)
    except GeometryError as exc:
        raise GeometryError(str(exc), [building.name]) from None


@functools.lru_cache(maxsize=16)
def scene_meshes(scenario: "Scenario", standoff_m: float = 0.0) -> tuple[BuildingMesh, ...]:
    """Every building of the scenario meshed in world ENU; touching buildings fused into one solid.

    Groups of buildings that overlap, touch or come closer than
    ``TOUCH_TOLERANCE_M`` are united by a boolean union; a group that does not
    fuse into one solid raises :class:`GeometryError` naming its buildings.
    Results are in scenario order (a group at its first building) and cached
    per scenario: treat the meshes as read-only.  A scene over its panel budget
    (:mod:`pgflow_cli.geometry.budget`) is refused before it is meshed.  With ``standoff_m`` > 0 the
    buildings are first :func:`grown` by it (the bodies guidance solves for,
    meshed at guidance.flow_panel_size: :mod:`pgflow_cli.geometry.resolution`); grown buildings that come
    to touch are fused like touching buildings.
    """
    buildings = scenario.buildings
    check_budget(scenario, standoff_m)
    solids = [_world_solid(b, h, scenario.base_dir, standoff_m) for b, h in zip(buildings, panel_sizes(scenario, standoff_m))]
    parent = list(range(len(buildings)))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for i in range(len(buildings)):
        for j in range(i + 1, len(buildings)):
            if touching(solids[i][0], solids[j][0]):
                parent[root(j)] = root(i)
    groups: dict[int, list[int]] = {}
    for i in range(len(buildings)):
        groups.setdefault(root(i), []).append(i)

    out = []
    for members in sorted(groups.values(), key=lambda g: g[0]):
        names = tuple(buildings[i].name for i in members)
        quoted = [repr(n) for n in names]
        what = (f"buildings {', '.join(quoted[:-1])} and {quoted[-1]}" if len(names) > 1
                else f"building {quoted[0]}")
        panel = min(solids[i][2] for i in members)
        thickness = min(solids[i][3] for i in members)
        try:
            if len(members) == 1:
                solid, final = solids[members[0]][:2]
                mesh = finish(solid, panel, what, final)
            else:
                mesh = finish(union([solids[i][0] for i in members], what, names), panel, what)
        except GeometryError as exc:
            raise GeometryError(str(exc), names) from None
        log.debug("%s: %d triangles at panel %.3f m", what, len(mesh.faces), panel)
        out.append(BuildingMesh(names=names, shapes=tuple(buildings[i].shape for i in members),
                                mesh=mesh, panel_size=panel, min_thickness=thickness))
    check_panels(scenario, [len(solid.mesh.faces) for solid in out], [solid.names for solid in out], standoff_m)
    return tuple(out)
