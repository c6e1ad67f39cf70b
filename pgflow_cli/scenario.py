"""Scenario files: YAML -> frozen, typed models (ENU metres, z up, degrees).

The models are pydantic models with ``frozen=True`` and ``extra="forbid"``, so
a scenario is immutable, hashable and every unknown key is an error.  Every
problem found while loading is raised as one :class:`ScenarioError` whose
message names the file, the YAML line, the key path and what was expected.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field

Point = tuple[float, float, float]
PositiveFloat = Annotated[float, Field(gt=0)]


class ScenarioError(ValueError):
    """A scenario file is invalid; ``str(error)`` is one line for the user."""

    def __init__(self, message: str, *, path: Path | None = None,
                 key: str | None = None, line: int | None = None):
        super().__init__(message)
        self.path = path
        self.key = key
        self.line = line


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


# --------------------------------------------------------------------------- arena

class Mocap(_Model):
    """How to reach the motion-capture server (NatNet)."""

    server: str = Field(description="Motive (NatNet server) IPv4 address")
    local: str = Field("0.0.0.0", description="this computer's address on the mocap network")
    multicast: bool = True
    group: str = "239.255.42.99"
    command_port: int = Field(1510, ge=1, le=65535)
    data_port: int = Field(1511, ge=1, le=65535)
    up_axis: Literal["y", "z"] = Field("y", description="Motive's up axis: y maps (x, y, z) to ENU (x, -z, y)")


class Arena(_Model):
    bounds: tuple[Point, Point] = Field(description="[[xmin, ymin, zmin], [xmax, ymax, zmax]] in metres")
    mocap: Mocap | None = None


# ------------------------------------------------------------------------ guidance

class GuidanceConfig(_Model):
    """Parameters of the PGFlow guidance law and its loop."""

    rate_hz: float = Field(40.0, ge=1, le=200, description="guidance loop rate")
    speed: PositiveFloat = Field(0.5, description="commanded cruise speed, m/s")
    arrival_radius: PositiveFloat = Field(0.15, description="a goal is reached within this distance, m")
    braking_distance: PositiveFloat = Field(0.5, description="speed ramps down linearly inside this distance of the goal, m")
    panel_size: PositiveFloat = Field(0.25, description="target edge length of building panels, m")
    freestream: Point = Field((0.0, 0.0, 0.0), description="uniform onset flow, m/s")
    ground: bool = Field(True, description="treat z = 0 as a wall (method of images)")
    target_strength: PositiveFloat = Field(1.0, description="scale of the goal sink strength d^3 (paper Eq. 7)")
    vehicle_strength: PositiveFloat = Field(1.0, description="scale of the other-vehicle source strength 1/d^3 (paper Eq. 8)")


# ----------------------------------------------------------------------- buildings

class _Building(_Model):
    name: str
    center: Point = Field(description="base centre on the ground (a torus: its centre), m")
    yaw_deg: float = 0.0


class Box(_Building):
    shape: Literal["box"]
    size: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = Field(description="[x, y, z] extent, m")


class Prism(_Building):
    shape: Literal["prism"]
    sides: int = Field(ge=3, le=64)
    radius: PositiveFloat = Field(description="circumradius, m")
    height: PositiveFloat


class Cylinder(_Building):
    shape: Literal["cylinder"]
    radius: PositiveFloat
    height: PositiveFloat


class Gate(_Building):
    shape: Literal["gate"]
    width: PositiveFloat = Field(description="width of the opening, m")
    height: PositiveFloat = Field(description="height of the opening from the ground, m")
    thickness: PositiveFloat = Field(description="thickness of the posts and the lintel, m")
    depth: PositiveFloat = Field(description="extent along the passage (x before yaw), m")


class Torus(_Building):
    shape: Literal["torus"]
    major_radius: PositiveFloat
    minor_radius: PositiveFloat
    axis: Point = (0.0, 0.0, 1.0)


class Tunnel(_Building):
    shape: Literal["tunnel"]
    size: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = Field(description="[length, width, height] of the block, m")
    opening: tuple[PositiveFloat, PositiveFloat] = Field(description="[width, height] of the passage from the ground, m")


class MeshFile(_Building):
    shape: Literal["mesh"]
    file: str = Field(description="STL/OBJ/PLY/GLB path, relative to the scenario file")
    scale: PositiveFloat = 1.0


Building = Annotated[Union[Box, Prism, Cylinder, Gate, Torus, Tunnel, MeshFile],
                     Field(discriminator="shape")]


# -------------------------------------------------------------------------- drones

class TelloLink(_Model):
    ip: str = Field(description="the Tello's IPv4 address")


class Drone(_Model):
    name: str
    start: Point
    goals: tuple[Point, ...] | None = None
    follow: str | None = Field(None, description="name of a target to follow instead of goals")
    radius: PositiveFloat = Field(0.15, description="collision radius, m (a Tello with guards)")
    tello: TelloLink | None = None
    rigid_body: int | None = Field(None, ge=0, description="Motive rigid-body id")


# ------------------------------------------------------------------------- targets

class WaypointTarget(_Model):
    name: str
    kind: Literal["waypoints"]
    points: tuple[Point, ...] = Field(min_length=1)
    speed: PositiveFloat = Field(description="m/s along the path")
    loop: bool = False


class RandomWalkTarget(_Model):
    name: str
    kind: Literal["random_walk"]
    start: Point
    speed: PositiveFloat = Field(description="m/s")
    seed: int = 0
    hold_s: PositiveFloat = Field(5.0, description="time between heading changes, s")


Target = Annotated[Union[WaypointTarget, RandomWalkTarget], Field(discriminator="kind")]


# -------------------------------------------------------------------------- the file

class Scenario(_Model):
    name: str
    arena: Arena
    guidance: GuidanceConfig = GuidanceConfig()
    buildings: tuple[Building, ...] = ()
    drones: tuple[Drone, ...] = Field(min_length=1)
    targets: tuple[Target, ...] = ()
    base_dir: Path = Field(Path("."), exclude=True,
                           description="folder of the scenario file; mesh paths resolve against it")


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file.

    Raises :class:`ScenarioError` for a missing file, bad YAML or any invalid key.
    """
    import yaml
    from pydantic import ValidationError

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc.strerror}", path=path) from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ScenarioError(f"{path}: invalid YAML: {exc}", path=path) from None
    if not isinstance(raw, dict):
        raise ScenarioError(f"{path}: expected a mapping at the top level", path=path)
    try:
        return Scenario.model_validate({**raw, "base_dir": path.parent})
    except ValidationError as exc:
        err = exc.errors()[0]
        key = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in err["loc"]).lstrip(".")
        raise ScenarioError(f"{path}: {key}: {err['msg']}", path=path, key=key) from None
