"""Families of random scenes: seeded generators of scenario data, for sweeps and robustness suites.

:func:`fair_scene` draws one "fair" scene of :class:`FairScenes`: an arena
(10 x 10 x 4 m by default) with a few buildings (boxes, cylinders, prisms of
3 to 8 sides, gates) at random yaw, far enough apart to fly between, and
drones of radius 0.15 m that start near the walls and cross the arena to a
goal on the far side.  Starts and goals keep clear of every footprint and of
each other.  The same seed always gives the same scene (numpy's PCG64 from
that seed); the result is plain scenario data (a dict as a scenario file
holds), so a sweep can vary its keys before it is validated like a file.
All lengths are metres, angles degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SHAPES = ("box", "cylinder", "prism", "gate")
PLACEMENT_TRIES = 400        # draws per building or drone before the scene makes do with fewer
GATE_THICKNESS_M = 0.3       # posts and lintel of a gate: as thick as a panel (thinner walls lower the panel size)
WALL_INSET_M = (0.6, 1.0)    # starts and goals lie this far inside the arena walls


@dataclass(frozen=True)
class FairScenes:
    """The parameters of the fair-scene family (issue 12's robustness family; defaults are its values)."""

    arena_m: tuple[float, float, float] = (10.0, 10.0, 4.0)
    buildings: tuple[int, int] = (1, 7)              # how many, inclusive
    drones: tuple[int, int] = (2, 8)                 # how many, inclusive
    footprint_m: tuple[float, float] = (0.5, 1.8)    # a building's width and depth
    height_m: tuple[float, float] = (0.8, 3.0)
    building_gap_m: float = 1.0                      # between two footprints
    radius_m: float = 0.15                           # drone radius
    footprint_clearance_m: float = 0.7               # starts and goals from every footprint
    point_spacing_m: float = 0.9                     # a start or goal from every other start and goal
    altitude_m: tuple[float, float] = (0.8, 1.6)     # of starts and goals
    panel_size_m: float = 0.3
    speed_mps: float = 0.5
    duration_s: float = 90.0

    def __post_init__(self) -> None:
        for name in ("buildings", "drones", "footprint_m", "height_m", "altitude_m"):
            low, high = getattr(self, name)
            if not 0 <= low <= high:
                raise ValueError(f"{name}: expected [low, high] with 0 <= low <= high, got [{low}, {high}]")
        if self.drones[0] < 1:
            raise ValueError(f"drones: a scene needs at least 1 drone, got [{self.drones[0]}, {self.drones[1]}]")


def _building(rng: np.random.Generator, family: FairScenes, index: int) -> tuple[dict, float]:
    """A building of a random shape at the origin: (scenario entry without its centre, footprint circumradius m)."""
    shape = SHAPES[int(rng.integers(len(SHAPES)))]
    low, high = family.footprint_m
    width, depth = (float(v) for v in rng.uniform(low, high, 2))
    height = float(rng.uniform(*family.height_m))
    entry: dict = {"name": f"b{index}", "shape": shape}
    if shape == "box":
        entry["size"] = [width, depth, height]
        reach = math.hypot(width, depth) / 2
    elif shape in ("cylinder", "prism"):
        entry.update(radius=width / 2, height=height)
        if shape == "prism":
            entry["sides"] = int(rng.integers(3, 9))
        reach = width / 2
    else:
        # the opening must stay open once guidance grows the posts by the drone's standoff
        opening = max(width, low) - 2 * GATE_THICKNESS_M
        entry.update(width=max(opening, 4 * family.radius_m + 0.3), height=max(height, 1.0) - GATE_THICKNESS_M,
                     thickness=GATE_THICKNESS_M, depth=min(depth, 0.5))
        half_width = entry["width"] / 2 + GATE_THICKNESS_M
        reach = math.hypot(half_width, entry["depth"] / 2)
    entry["yaw_deg"] = float(rng.uniform(-180.0, 180.0))
    return entry, reach


def _place_buildings(rng: np.random.Generator, family: FairScenes) -> tuple[list[dict], list[tuple[float, float, float]]]:
    """Buildings and their (x, y, reach) discs, at least ``building_gap_m`` apart, inside the starts' ring."""
    count = int(rng.integers(family.buildings[0], family.buildings[1] + 1))
    half = np.array(family.arena_m[:2]) / 2 - WALL_INSET_M[1] - family.footprint_clearance_m
    buildings: list[dict] = []
    discs: list[tuple[float, float, float]] = []
    for index in range(count):
        entry, reach = _building(rng, family, index)
        for _ in range(PLACEMENT_TRIES):
            x, y = (float(v) for v in rng.uniform(-half + reach, half - reach))
            if all(math.hypot(x - bx, y - by) >= reach + other + family.building_gap_m for bx, by, other in discs):
                entry["center"] = [x, y, 0.0]
                buildings.append(entry)
                discs.append((x, y, reach))
                break
    return buildings, discs


def _wall_point(rng: np.random.Generator, family: FairScenes, angle: float) -> list[float]:
    """A point near the wall in direction ``angle`` (rad) from the centre, at a random altitude."""
    half = np.array(family.arena_m[:2]) / 2 - rng.uniform(*WALL_INSET_M)
    direction = np.array([math.cos(angle), math.sin(angle)])
    scale = float(np.min(half / np.maximum(np.abs(direction), 1e-9)))   # to the inset square's edge
    x, y = direction * scale
    return [float(x), float(y), float(rng.uniform(*family.altitude_m))]


def _clear(point: list[float], discs: list, points: list[list[float]], family: FairScenes) -> bool:
    return (all(math.hypot(point[0] - x, point[1] - y) >= reach + family.footprint_clearance_m for x, y, reach in discs)
            and all(math.dist(point, other) >= family.point_spacing_m for other in points))


def fair_scene(seed: int, family: FairScenes = FairScenes()) -> dict:
    """The scenario data of the fair scene of ``seed`` (a dict like a scenario file's; see the module)."""
    rng = np.random.default_rng(seed)
    size_x, size_y, size_z = family.arena_m
    buildings, discs = _place_buildings(rng, family)
    count = int(rng.integers(family.drones[0], family.drones[1] + 1))
    points: list[list[float]] = []
    drones = []
    for index in range(count):
        for _ in range(PLACEMENT_TRIES):
            angle = float(rng.uniform(-math.pi, math.pi))
            start = _wall_point(rng, family, angle)
            goal = _wall_point(rng, family, angle + math.pi + float(rng.uniform(-0.6, 0.6)))
            if _clear(start, discs, points, family) and _clear(goal, discs, points + [start], family):
                points += [start, goal]
                drones.append({"name": f"d{index}", "start": start, "goals": [goal], "radius": family.radius_m})
                break
    if not drones:
        raise ValueError(f"fair scene {seed}: no drone start and goal fits between the buildings")
    return {
        "name": f"fair-{seed}"[:64],
        "arena": {"bounds": [[-size_x / 2, -size_y / 2, 0.0], [size_x / 2, size_y / 2, size_z]]},
        "guidance": {"speed": family.speed_mps, "panel_size": family.panel_size_m},
        "buildings": buildings,
        "drones": drones,
        "sim": {"seed": int(seed) % (1 << 63), "duration_s": family.duration_s},
    }
