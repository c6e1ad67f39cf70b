"""Scenario checks across blocks and against the meshes, and the loader that runs them in order.

:func:`load_scene` reads a file (:mod:`pgflow_cli.scenario.load`), validates
it against the models, then checks references between its blocks (names,
follow targets, points inside the arena, mesh files), meshes the buildings,
checks every start, goal and target point clears the buildings, and collects
risky but valid choices as located warnings.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable

from pgflow_cli.scenario.load import (Loc, Problem, ScenarioWarning, Source, did_you_mean, format_point, key_path,
                                      show)
from pgflow_cli.scenario.models import MeshFile, Point, RigidBodyTarget, Scenario, WaypointMotion, motion, standoff

if TYPE_CHECKING:
    from pgflow_cli.geometry import BuildingMesh

log = logging.getLogger(__name__)

TELLO_INDOOR_SPEED_MPS = 1.0  # the Tello SDK's own `speed` command tops out at 100 cm/s
MANY_PANELS = 3000            # the panel solve is O(n^2) per step: above this a 40 Hz loop gets tight
START_SPACING_RADII = 2.0     # starts closer than this many summed radii make the 1/d^3 sources violent
FLOOR_TOLERANCE_M = 1e-6      # a building base at z = 0, up to rounding


@dataclass(frozen=True)
class Scene:
    """A validated scenario, its building meshes (world ENU) and the warnings found while checking it."""

    scenario: Scenario
    meshes: tuple[BuildingMesh, ...]
    warnings: tuple[ScenarioWarning, ...]
    guidance_meshes: tuple[BuildingMesh, ...] = ()   # the grown bodies guidance solves for

    @property
    def guidance_panels(self) -> int:
        """The panels guidance solves (:func:`solved_panels` of the grown bodies)."""
        return sum(self.guidance_bodies)

    @property
    def guidance_bodies(self) -> tuple[int, ...]:
        """The panels guidance solves of each grown body, one count per mesh (:func:`solved_panels` of each)."""
        return tuple(solved_panels((mesh,), self.scenario.guidance.ground) for mesh in self.guidance_meshes)


def solved_panels(grown: Iterable[BuildingMesh], ground: bool) -> int:
    """How many panels Guidance solves for the grown bodies: their faces, less those on z = 0 when the ground is on.

    The one count ``check``'s caption and warning and Guidance itself (``len(Guidance.triangles)``) agree on.
    """
    import numpy as np

    from pgflow_cli.flow import ground_faces

    return sum(int(np.count_nonzero(~ground_faces(mesh.mesh.triangles))) if ground else len(mesh.mesh.faces)
               for mesh in grown)


def load_scenario(path: str | Path) -> Scenario:
    """Read and fully validate a scenario file (building meshes included).

    Raises :class:`ScenarioError` with one line ``<file>:<line>: <key path>: <problem>``
    for the first problem in file order: unreadable file, bad YAML, unknown keys,
    wrong types or values, broken references between drones and targets, points
    outside the arena or too close to a building, bad or unmergeable meshes.
    """
    return load_scene(path).scenario


def load_scene(path: str | Path) -> Scene:
    """Like :func:`load_scenario`, also returning the meshes it built and the warnings."""
    return scene_of(Source.read(Path(path)))


def scene_of(source: Source, build: Callable[[Scenario], tuple[tuple, tuple]] | None = None) -> Scene:
    """:func:`load_scene` of a read (or built) ``source``; ``build`` makes (meshes, grown meshes) of its
    scenario in place of meshing it again (a sweep's worker keeps the meshes of a scene it flew before)."""
    scenario = source.validate()
    source.raise_first(_reference_problems(scenario))
    meshes, grown = _build_meshes(source, scenario, build)
    source.raise_first(_ground_problems(scenario, meshes, grown))
    source.raise_first(_clearance_problems(scenario, meshes))
    warnings = tuple(source.warning(loc, message) for loc, message in _risks(scenario, meshes, grown))
    log.debug("%s: %d buildings in %d solids, %d drones, %d warnings", source.path, len(scenario.buildings),
              len(meshes), len(scenario.drones), len(warnings))
    return Scene(scenario, meshes, warnings, grown)


def _build_meshes(source: Source, scenario: Scenario, build: Callable | None = None,
                  ) -> tuple[tuple[BuildingMesh, ...], tuple[BuildingMesh, ...]]:
    """(the buildings' meshes, the grown bodies' meshes guidance solves for); openings must stay open."""
    from pgflow_cli import geometry

    try:
        if build is not None:
            return build(scenario)
        meshes = geometry.scene_meshes(scenario)
        grown = geometry.scene_meshes(scenario, standoff(scenario)) if scenario.buildings else ()
        return meshes, grown
    except geometry.GeometryError as exc:
        raise source.error(_building_loc(scenario, exc), str(exc)) from None


# --------------------------------------------------------- cross-field checks

def _located_points(scenario: Scenario) -> list[tuple[Loc, Point, float]]:
    """Every point a drone must reach or start from: (loc, point, radius of the drone(s) there)."""
    default_radius = max(drone.radius for drone in scenario.drones)
    followers: dict[str, float] = {}
    for drone in scenario.drones:
        if drone.follow is not None:
            followers[drone.follow] = max(followers.get(drone.follow, 0.0), drone.radius)
    found: list[tuple[Loc, Point, float]] = []
    for index, drone in enumerate(scenario.drones):
        found.append((("drones", index, "start"), drone.start, drone.radius))
        found += [(("drones", index, "goals", k), goal, drone.radius) for k, goal in enumerate(drone.goals or ())]
    for index, target in enumerate(scenario.targets):
        radius = followers.get(target.name, default_radius)
        moves = motion(target)
        where = ("targets", index, "sim") if isinstance(target, RigidBodyTarget) else ("targets", index)
        if isinstance(moves, WaypointMotion):
            found += [((*where, "points", k), point, radius) for k, point in enumerate(moves.points)]
        else:
            found.append(((*where, "start"), moves.start, radius))
    return found


def _duplicates(items: Iterable[tuple[Loc, Any]], what: str) -> list[Problem]:
    first: dict[Any, Loc] = {}
    problems = []
    for loc, value in items:
        if value is None:
            continue
        if value in first:
            problems.append((loc, f"duplicate {what} {show(value)} (also {key_path(first[value])})"))
        else:
            first[value] = loc
    return problems


def _reference_problems(scenario: Scenario) -> list[Problem]:
    """Cross-field problems that need no geometry: names, links, arena bounds, mesh files."""
    problems: list[Problem] = []
    for group in ("buildings", "drones", "targets"):
        items = getattr(scenario, group)
        problems += _duplicates((((group, i, "name"), item.name) for i, item in enumerate(items)),
                                f"{group[:-1]} name")
    drones = scenario.drones
    bodies = [(("drones", i, "rigid_body"), d.rigid_body) for i, d in enumerate(drones)]
    bodies += [(("targets", i, "rigid_body"), t.rigid_body) for i, t in enumerate(scenario.targets)
               if isinstance(t, RigidBodyTarget)]
    problems += _duplicates(bodies, "rigid_body id")
    problems += _duplicates(((("drones", i, "tello", "ip"), d.tello.ip if d.tello else None)
                             for i, d in enumerate(drones)), "Tello address")
    target_names = [target.name for target in scenario.targets]
    for i, drone in enumerate(drones):
        if drone.goals is None and drone.follow is None:
            problems.append((("drones", i), "needs goals (a list of points) or follow (a target name)"))
        elif drone.goals is not None and drone.follow is not None:
            problems.append((("drones", i, "follow"), "give either goals or follow, not both"))
        elif drone.follow is not None and drone.follow not in target_names:
            known = f"targets are: {', '.join(target_names)}" if target_names else "no targets are defined"
            problems.append((("drones", i, "follow"),
                             f"unknown target {drone.follow!r}{did_you_mean(drone.follow, target_names)} ({known})"))
    low, high = scenario.arena.bounds
    for loc, point, _ in _located_points(scenario):
        if any(p < lo or p > hi for p, lo, hi in zip(point, low, high)):
            problems.append((loc, f"{format_point(point)} is outside the arena bounds {format_point(low)} to {format_point(high)}"))
    for (_, a), (j, b) in itertools.combinations(enumerate(drones), 2):
        gap = math.dist(a.start, b.start)
        if gap < a.radius + b.radius:
            problems.append((("drones", j, "start"), f"{format_point(b.start)} overlaps drone {a.name!r} at "
                             f"{format_point(a.start)}: {gap:.2f} m apart, radii sum to {a.radius + b.radius:g} m"))
    for i, building in enumerate(scenario.buildings):
        if isinstance(building, MeshFile):
            from pgflow_cli.geometry.files import mesh_file_problem

            problem = mesh_file_problem(scenario.base_dir / building.file)
            if problem is not None:
                problems.append((("buildings", i, "file"), problem))
    return problems


def _building_loc(scenario: Scenario, exc: Exception) -> Loc:
    """The key path of the building a geometry error is about (the last one it names)."""
    names = getattr(exc, "buildings", None) or [b.name for b in scenario.buildings if repr(b.name) in str(exc)]
    indices = [i for i, b in enumerate(scenario.buildings) if b.name in names]
    if not indices:
        return ("buildings",)
    index = max(indices)
    return ("buildings", index, "file") if isinstance(scenario.buildings[index], MeshFile) else ("buildings", index)


def _label(mesh: BuildingMesh) -> str:
    return " + ".join(repr(name) for name in mesh.names)


def _nearest(point: Point, meshes: tuple[BuildingMesh, ...]) -> BuildingMesh:
    """The building whose surface is nearest to ``point``."""
    from pgflow_cli.geometry import clearance

    gaps = [float(clearance([point], [mesh.mesh])[0]) for mesh in meshes]
    return meshes[gaps.index(min(gaps))]


def _ground_problems(scenario: Scenario, meshes: tuple[BuildingMesh, ...],
                     grown: tuple[BuildingMesh, ...]) -> list[Problem]:
    """With the ground on, z = 0 is a wall: no building (nor its grown body) may reach below it."""
    if not scenario.guidance.ground:
        return []
    index_of = {building.name: i for i, building in enumerate(scenario.buildings)}
    problems = []
    for mesh in (*meshes, *grown):
        lowest = float(mesh.mesh.bounds[0][2])
        if lowest < -FLOOR_TOLERANCE_M:
            problems.append((("buildings", index_of[mesh.names[0]], "center"),
                             f"building {_label(mesh)} reaches z = {lowest:.3g} m, below the ground (z = 0), which "
                             "is a wall when guidance.ground is on: raise it or set ground: false"))
    return problems


def _clearance_problems(scenario: Scenario, meshes: tuple[BuildingMesh, ...]) -> list[Problem]:
    """Starts, goals and target points inside a building or within the drone radius of one."""
    if not meshes:
        return []
    import numpy as np

    from pgflow_cli.geometry import clearance

    located = _located_points(scenario)
    points = np.array([point for _, point, _ in located], dtype=float)
    radii = np.array([radius for _, _, radius in located])
    gaps = clearance(points, [mesh.mesh for mesh in meshes])
    problems = []
    for i in np.flatnonzero(gaps <= radii):
        loc, point, radius = located[i]
        nearest = _nearest(point, meshes)
        if gaps[i] < 0:
            problems.append((loc, f"{format_point(point)} is inside building {_label(nearest)}"))
        else:
            problems.append((loc, f"{format_point(point)} is {gaps[i]:.2f} m from building {_label(nearest)}; "
                                  f"it must be more than the drone radius {radius:g} m clear"))
    return problems


# -------------------------------------------------------------------- warnings

def _risks(scenario: Scenario, meshes: tuple[BuildingMesh, ...], grown: tuple[BuildingMesh, ...]) -> list[Problem]:
    """Valid but risky choices, for ``pgflow check`` to show (``grown``: the bodies guidance solves for)."""
    import numpy as np

    guidance = scenario.guidance
    low, high = (np.asarray(corner, dtype=float) for corner in scenario.arena.bounds)
    index_of = {building.name: i for i, building in enumerate(scenario.buildings)}
    risks: list[Problem] = []
    for mesh in meshes:
        loc = ("buildings", index_of[mesh.names[0]])
        for name in mesh.names[1:]:
            risks.append((("buildings", index_of[name]), f"touches or overlaps building {mesh.names[0]!r}: merged into "
                                                         f"one solid {_label(mesh)}"))
        if mesh.panel_size < guidance.panel_size:
            risks.append((loc, f"panel size lowered from {guidance.panel_size:g} to {mesh.panel_size:.3g} m "
                               f"to resolve its thinnest wall ({mesh.min_thickness:.3g} m)"))
        lower, upper = mesh.mesh.bounds
        if upper[2] >= high[2]:
            risks.append((loc, f"its top (z = {upper[2]:.2f} m) reaches the arena ceiling ({high[2]:g} m): "
                               "no flying over it"))
        if np.any(lower[:2] < low[:2]) or np.any(upper[:2] > high[:2]):
            risks.append((loc, "it reaches outside the arena bounds"))
    panels = solved_panels(grown, guidance.ground)
    if panels > MANY_PANELS:
        risks.append((("buildings",), f"guidance solves {panels} panels: the O(n^2) solve per step will be slow; "
                                      "raise guidance.flow_panel_size"))
    if guidance.speed > TELLO_INDOOR_SPEED_MPS:
        risks.append((("guidance", "speed"), f"{guidance.speed:g} m/s is fast for a Tello indoors "
                                             f"(keep to {TELLO_INDOOR_SPEED_MPS:g} m/s or less)"))
    if not guidance.ground and any(mesh.mesh.bounds[0][2] <= FLOOR_TOLERANCE_M for mesh in meshes):
        risks.append((("guidance", "ground"), "buildings stand on the floor but ground is false: "
                                              "the flow may route drones below z = 0"))
    drones = scenario.drones
    for (_, a), (j, b) in itertools.combinations(enumerate(drones), 2):
        gap = math.dist(a.start, b.start)
        if a.radius + b.radius <= gap < START_SPACING_RADII * (a.radius + b.radius):
            risks.append((("drones", j, "start"), f"only {gap:.2f} m from drone {a.name!r}'s start"))
    for loc, point, radius in _located_points(scenario):
        margin = np.minimum(np.asarray(point) - low, high - np.asarray(point))
        if np.any(margin < radius):
            risks.append((loc, f"{format_point(point)} is within the drone radius ({radius:g} m) of the arena boundary"))
    if meshes:
        from pgflow_cli.geometry import clearance

        goals = [(("drones", i, "goals", k), goal, drone.radius)
                 for i, drone in enumerate(drones) for k, goal in enumerate(drone.goals or ())]
        if goals:
            gaps = clearance(np.array([goal for _, goal, _ in goals], dtype=float), [mesh.mesh for mesh in meshes])
            for (loc, goal, radius), gap in zip(goals, gaps):
                if gap - radius < guidance.arrival_radius:
                    risks.append((loc, f"{format_point(goal)} is {gap:.2f} m from building {_label(_nearest(goal, meshes))}: "
                                       f"closer than the drone radius plus arrival_radius "
                                       f"({radius + guidance.arrival_radius:g} m)"))
    speeds = {target.name: motion(target).speed for target in scenario.targets}
    for i, drone in enumerate(drones):
        if drone.follow in speeds and speeds[drone.follow] >= guidance.speed:
            risks.append((("drones", i, "follow"), f"target {drone.follow!r} moves at {speeds[drone.follow]:g} m/s, "
                                                   f"not slower than guidance.speed {guidance.speed:g} m/s"))
    if scenario.arena.mocap is None and any(drone.tello is not None for drone in drones):
        risks.append((("arena",), "drones have tello links but arena.mocap is missing: fly needs it"))
    for i, drone in enumerate(drones):
        if drone.tello is not None and drone.rigid_body is None:
            risks.append((("drones", i, "tello"), "a Tello without a rigid_body id cannot be tracked by fly"))
    return risks
