"""Scenario models: frozen, typed pydantic models of a scenario file (ENU metres, z up, degrees).

The models are pydantic models with ``frozen=True`` and ``extra="forbid"``, so
a scenario is immutable, hashable and every unknown key is an error.  Their
validators hold every rule that one block of the file can check on its own;
rules across blocks and those that need meshes are in
:mod:`pgflow_cli.scenario.checks`.  This module imports nothing else of pgflow's.
"""

from __future__ import annotations

import ipaddress
import math
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import (AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, Strict, ValidationInfo,
                      field_validator, model_validator)
from pydantic.json_schema import SkipJsonSchema
from pydantic_core import PydanticCustomError


# Numbers and flags are what YAML writes as such: pydantic alone would take a quoted "1e3" or a
# true for a number and "yes" for a flag, which the JSON Schema (and so an editor) refuses.
def _whole(value: Any) -> Any:
    """An integer, or a float without a fraction as the JSON Schema's integer allows (6.0); not text or a flag."""
    if isinstance(value, (str, bool)):
        raise PydanticCustomError("int_type", "Input should be a valid integer")
    return value


Number = Annotated[float, Strict()]  # strict: an int or a float, never text or a flag
Whole = Annotated[int, BeforeValidator(_whole)]  # bounds go before its validator (see rigid_body) or the schema loses them
Flag = Annotated[bool, Strict()]
COORDINATE_LIMIT_M = 10_000.0
"""No coordinate (or vector component) beyond this: a 20 km arena is far past any flight arena."""
MIN_LENGTH_M, MAX_LENGTH_M = 0.001, 1000.0
"""A building dimension, a drone radius, a panel size: a millimetre to a kilometre."""
Coordinate = Annotated[Number, Field(ge=-COORDINATE_LIMIT_M, le=COORDINATE_LIMIT_M)]
Point = tuple[Coordinate, Coordinate, Coordinate]
PositiveFloat = Annotated[Number, Field(gt=0)]
Length = Annotated[Number, Field(ge=MIN_LENGTH_M, le=MAX_LENGTH_M)]

# How many of each a scenario may hold: every count is checked before anything is meshed or flown, and
# `pgflow schema` states them (maxItems).  pgflow bench's largest scene has 100 buildings.
MAX_BUILDINGS = 100
MAX_DRONES = 256
MAX_TARGETS = 32
MAX_GOALS = 1000      # per drone
MAX_POINTS = 1000     # per waypoint target
ANGLE_LIMIT_DEG = 360.0
Angle = Annotated[Number, Field(ge=-ANGLE_LIMIT_DEG, le=ANGLE_LIMIT_DEG)]


NAME_MAX_CHARS = 64
"""The longest name (scenario, building, drone, target): names label log folders, tables and plots."""


def _brief(value: str) -> str:
    """``repr(value)``, cut to a readable length for a message."""
    return repr(value) if len(value) <= 40 else repr(value[:40]) + "..."


def _ipv4(address: str) -> str:
    try:
        ipaddress.IPv4Address(address)
    except ValueError:
        raise ValueError(f"expected an IPv4 address like 192.168.1.61, got {_brief(address)}") from None
    return address


def _multicast_ipv4(address: str) -> str:
    if not ipaddress.IPv4Address(_ipv4(address)).is_multicast:
        raise ValueError(f"expected a multicast IPv4 address (224.0.0.0 to 239.255.255.255), got {_brief(address)}")
    return address


def _plain_name(name: str) -> str:
    if not name.strip():
        raise ValueError("must not be empty")
    if any(c in name for c in "/\\") or any(ord(c) < 32 for c in name):
        raise ValueError(f"must not contain '/', '\\' or control characters (it names log files), got {_brief(name)}")
    return name


IPv4 = Annotated[str, AfterValidator(_ipv4), Field(json_schema_extra={"format": "ipv4"})]
MulticastIPv4 = Annotated[str, AfterValidator(_multicast_ipv4), Field(json_schema_extra={"format": "ipv4"})]
Name = Annotated[str, AfterValidator(_plain_name), Field(min_length=1, max_length=NAME_MAX_CHARS)]


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


# --------------------------------------------------------------------------- arena

class Mocap(_Model):
    """How to reach the motion-capture server (NatNet)."""

    server: IPv4 = Field(description="Motive (NatNet server) IPv4 address")
    local: IPv4 = Field("0.0.0.0", description="this computer's address on the mocap network")
    multicast: Flag = Field(True, description="receive frames by multicast (Motive's default) instead of unicast")
    group: MulticastIPv4 = Field("239.255.42.99", description="NatNet multicast group")
    command_port: Whole = Field(1510, ge=1, le=65535, description="NatNet command port")
    data_port: Whole = Field(1511, ge=1, le=65535, description="NatNet data port")
    up_axis: Literal["y", "z"] = Field("y", description="Motive's up axis: y maps (x, y, z) to ENU (x, -z, y)")


class Arena(_Model):
    """The flight volume (the geofence) and, for real flights, the mocap link."""

    bounds: tuple[Point, Point] = Field(description="[[xmin, ymin, zmin], [xmax, ymax, zmax]] in metres")
    mocap: Mocap | None = Field(None, description="motion-capture server, needed by fly, mocap and arena")

    @field_validator("bounds")
    @classmethod
    def _min_below_max(cls, bounds: tuple[Point, Point]) -> tuple[Point, Point]:
        flat = [axis for axis, low, high in zip("xyz", *bounds) if low >= high]
        if flat:
            raise ValueError(f"min must be < max on {', '.join(flat)}, "
                             f"got min {list(bounds[0])} and max {list(bounds[1])}")
        return bounds


# ------------------------------------------------------------------------ guidance

class GuidanceConfig(_Model):
    """Parameters of the PGFlow guidance law and its loop."""

    rate_hz: Number = Field(40.0, ge=1, le=200, description="guidance loop rate")
    speed: PositiveFloat = Field(0.5, description="commanded cruise speed, m/s")
    arrival_radius: PositiveFloat = Field(0.15, description="a goal is reached within this distance, m")
    braking_distance: PositiveFloat = Field(0.5, description="speed ramps down linearly inside this distance of the goal, m")
    panel_size: Length = Field(0.25, description="target edge length of building panels, m")
    flow_panel_size: Literal["auto"] | Length | None = Field(
        "auto", description="target edge length of the panels of the grown bodies guidance solves for, m; auto: each grown body's "
                            "own (two panels across its thinnest wall, narrowest opening or tightest radius, at most 0.2 m, a crowded scene "
                            "coarsened towards about 2200 panels but never past panel_size); null: panel_size. The set-up and each step cost grow with their count")
    freestream: Point = Field((0.0, 0.0, 0.0), description="uniform onset flow, m/s")
    ground: Flag = Field(True, description="treat z = 0 as a wall (method of images)")
    target_strength: PositiveFloat = Field(1.0, description="scale of the goal sink strength d^3 (paper Eq. 7)")
    vehicle_strength: PositiveFloat = Field(1.0, description="scale of the other-vehicle source strength 1/d^3 (paper Eq. 8)")
    stall_ratio: PositiveFloat = Field(0.3, description="the flow at a drone is stalling (a stagnation point: a wall face, a drone head-on) "
                                                        "below this fraction of its goal's own attraction; a sideways tie-break then blends in")
    stall_angle_deg: Number = Field(20.0, gt=0, le=90, description="a flow within this angle of straight away from the goal also counts as stalling, degrees")
    tiebreak_gain: PositiveFloat = Field(0.5, description="strength of the sideways tie-break onset (a uniform flow to the left of the goal "
                                                          "direction, so nothing enters a building) as a fraction of the goal's attraction")
    ground_clearance: PositiveFloat = Field(0.1, description="below this height the descent command shrinks linearly to zero at z = 0, m")
    standoff_margin: Number = Field(0.1, ge=0, description="guidance steers around the buildings grown by the largest drone radius "
                                                         "plus this margin, m (potential-flow paths graze the body they avoid)")
    goal_zone: Number = Field(1.0, ge=0, le=MAX_LENGTH_M, description="within this distance of its own goal a drone yields to the other drones' "
                                                     "sources only so far: their push at it is capped at goal_yield of its goal's pull at the goal, "
                                                     "the cap rising smoothly to none at the zone's edge (1/d^3 sources beat the d^3 sink near "
                                                     "the goal: drones with close goals held each other off them), except within a tenth of the "
                                                     "contact distance of touching; 0: the paper's law everywhere, m")
    goal_yield: Number = Field(0.5, gt=0, lt=1, description="the cap of the other drones' push at a drone at its goal, as a fraction of "
                                                            "its goal's pull (the flow then keeps within asin(goal_yield) of the goal)")
    stall_s: Number = Field(5.0, gt=0, le=3600, description="a drone whose distance to its goal has not shrunk for this long is "
                                                                    "logged as stalled (the event 'stalled'), s")
    guard_distance: PositiveFloat = Field(0.05, description="within this distance of a guidance body (or inside it) the command's "
                                                            "component into the body is removed, and inside it a push out is added, m")
    mirror_goals: Flag = Field(False, description="with the ground on, mirror the goal sinks too, so no flow at all crosses z = 0; "
                                                  "off, the ground only pushes flow up, and long low flights stay level instead of bowing down")
    solver: Literal["auto", "exact", "coupled", "scale"] = Field(
        "auto", description="how each step solves the buildings' response: exact (float64, the exact panel kernel everywhere), "
                            "coupled (every building with every other, a compressed float32 inverse and a Gauss-point far field: "
                            "within 0.01 degree of exact), scale (buildings closer than cluster_gap solved together, each cluster alone, "
                            "each drone coupled to the clusters within scale_radius: for large scenes), "
                            "auto (exact up to exact_panels panels, scale above scale_panels, coupled between)")
    exact_panels: Whole = Field(500, ge=0, description="solver auto: the exact path up to this many panels")
    scale_panels: Whole = Field(6000, ge=1, description="solver auto: the scale mode above this many panels")
    cluster_gap: PositiveFloat = Field(1.0, description="scale mode: buildings whose bounding boxes are closer than this are solved together, m")
    scale_radius: PositiveFloat = Field(3.0, description="scale mode: a drone is coupled to the clusters whose bounding boxes are within this distance "
                                                         "of it (farther ones answer its goal as dipoles), m")
    goal_radius: PositiveFloat = Field(4.5, description="scale mode: a drone is also coupled to the clusters within this distance of its goal "
                                                        "(they answer the goal's strong sink), m")
    blas_threads: Annotated[int, Field(ge=1), BeforeValidator(_whole)] | None = Field(1, description="BLAS threads during a guidance step (its matrix products are small: more threads "
                                                          "synchronise more than they gain); null leaves BLAS as configured")

    @field_validator("flow_panel_size", mode="wrap")
    @classmethod
    def _auto_or_length(cls, value: Any, handler):
        try:
            return handler(value)
        except ValueError:   # one line for the union, not one per branch
            raise ValueError(f"expected auto, null or a panel size from {MIN_LENGTH_M:g} to {MAX_LENGTH_M:g} m, "
                             f"got {value!r}") from None

    @model_validator(mode="after")
    def _horizontal_over_ground(self) -> GuidanceConfig:
        if self.ground and self.freestream[2] != 0.0:
            raise ValueError("freestream must be horizontal when ground is on (a vertical stream would cross "
                             f"the ground wall), got [{', '.join(f'{v:g}' for v in self.freestream)}]")
        return self


# ----------------------------------------------------------------------- buildings

class _Building(_Model):
    name: Name = Field(description="unique building name")
    center: Point = Field(description="base centre on the ground (a torus: its centre; a mesh: where the centre of "
                                      "its bounding box's base goes), m")
    yaw_deg: Angle = Field(0.0, description="rotation about z, degrees counter-clockwise from east, -360 to 360")


class Box(_Building):
    """A rectangular block standing on its base centre."""

    shape: Literal["box"]
    size: tuple[Length, Length, Length] = Field(description="[x, y, z] extent, m")


class Prism(_Building):
    """A regular n-sided prism (e.g. the paper's hexagonal building)."""

    shape: Literal["prism"]
    sides: Whole = Field(ge=3, le=64, description="number of sides")
    radius: Length = Field(description="circumradius, m")
    height: Length = Field(description="height, m")


class Cylinder(_Building):
    """An upright circular cylinder."""

    shape: Literal["cylinder"]
    radius: Length = Field(description="radius, m")
    height: Length = Field(description="height, m")


class Gate(_Building):
    """An arch (two posts and a lintel, one solid) whose passage runs along x before yaw."""

    shape: Literal["gate"]
    width: Length = Field(description="width of the opening, m")
    height: Length = Field(description="height of the opening from the ground, m")
    thickness: Length = Field(description="thickness of the posts and the lintel, m")
    depth: Length = Field(description="extent along the passage (x before yaw), m")


class Torus(_Building):
    """A ring to fly through; ``center`` is its centre (not its base)."""

    shape: Literal["torus"]
    major_radius: Length = Field(description="distance from the centre to the tube's centre line, m")
    minor_radius: Length = Field(description="radius of the tube, m")
    axis: Point = Field((0.0, 0.0, 1.0), description="direction of the ring's axis (the flight direction through it)")

    @field_validator("axis")
    @classmethod
    def _nonzero_axis(cls, axis: Point) -> Point:
        if math.hypot(*axis) == 0.0:
            raise ValueError("must be a non-zero direction, got [0, 0, 0]")
        return axis

    @field_validator("minor_radius")
    @classmethod
    def _open_ring(cls, minor_radius: float, info: ValidationInfo) -> float:
        major = info.data.get("major_radius")
        if major is not None and minor_radius >= major:
            raise ValueError(f"must be < major_radius {major:g} so the ring has a hole, got {minor_radius:g}")
        return minor_radius


class Tunnel(_Building):
    """A block with a rectangular passage from the ground up, along x before yaw."""

    shape: Literal["tunnel"]
    size: tuple[Length, Length, Length] = Field(description="[length, width, height] of the block, m")
    opening: tuple[Length, Length] = Field(description="[width, height] of the passage from the ground, m")

    @field_validator("opening")
    @classmethod
    def _opening_inside_block(cls, opening: tuple[float, float], info: ValidationInfo) -> tuple[float, float]:
        size = info.data.get("size")
        if size is not None and (opening[0] >= size[1] or opening[1] >= size[2]):
            raise ValueError(f"must be smaller than the block's width and height {size[1]:g} x {size[2]:g}, "
                             f"got {opening[0]:g} x {opening[1]:g}")
        return opening


class MeshFile(_Building):
    """A closed (watertight) triangle mesh from a file."""

    shape: Literal["mesh"]
    file: str = Field(description="STL/OBJ/PLY/GLB path, relative to the scenario file")
    scale: Number = Field(1.0, ge=1e-6, le=1e6, description="factor from file units to metres")


Building = Annotated[Union[Box, Prism, Cylinder, Gate, Torus, Tunnel, MeshFile],
                     Field(discriminator="shape")]


# -------------------------------------------------------------------------- drones

class TelloLink(_Model):
    """How to reach a Tello EDU and how to turn velocity commands into its rc sticks."""

    ip: IPv4 = Field(description="the Tello's IPv4 address")
    # The SDK does not document rc -> m/s; 100 (rc 100 ~ 1 m/s) is a guess matching the
    # SDK's 100 cm/s ceiling for `go`/`speed` and ENAC's P-gain of 100 rc per m/s.
    rc_per_mps: PositiveFloat = Field(100.0, description="rc units per m/s of body-frame velocity (a guess; calibrate)")
    velocity_gain: Number = Field(0.0, ge=0, description="P-gain on (commanded - mocap) velocity, rc per m/s; 0 = off, ENAC used 100")
    command_timeout_s: PositiveFloat = Field(1.0, description="wait for one reply to a blocking command (each of its tries), s")
    battery_floor_pct: Whole = Field(25, ge=0, le=100, description="pre-flight refuses a Tello below this battery, %")


class Drone(_Model):
    """A vehicle: where it starts and what it flies to (goals in turn, or a moving target)."""

    name: Name = Field(description="unique drone name")
    start: Point = Field(description="position where guidance takes over (after take-off), m")
    goals: tuple[Point, ...] | None = Field(None, min_length=1, max_length=MAX_GOALS, description="goals visited in order, m")
    follow: str | None = Field(None, max_length=NAME_MAX_CHARS,
                               description="name of a target to follow instead of goals")
    radius: Length = Field(0.15, description="collision radius, m (a Tello with guards)")
    tello: TelloLink | None = Field(None, description="the real drone, for fly")
    rigid_body: Annotated[int, Field(ge=0), BeforeValidator(_whole)] | None = Field(None, description="Motive rigid-body id")


# ------------------------------------------------------------------------- targets

class WaypointMotion(_Model):
    """Motion along straight legs between points."""

    kind: Literal["waypoints"]
    points: tuple[Point, ...] = Field(min_length=1, max_length=MAX_POINTS, description="path corners, m")
    speed: PositiveFloat = Field(description="m/s along the path")
    loop: Flag = Field(False, description="go back to the first point after the last one")


class RandomWalkMotion(_Model):
    """Random but reproducible (seeded) motion inside the arena."""

    kind: Literal["random_walk"]
    start: Point = Field(description="initial position, m")
    speed: PositiveFloat = Field(description="m/s")
    seed: Whole = Field(0, description="random seed: the same seed gives the same walk")
    hold_s: PositiveFloat = Field(5.0, description="time between heading changes, s")


class WaypointTarget(WaypointMotion):
    """A target moving along straight legs between points."""

    name: Name = Field(description="unique target name")


class RandomWalkTarget(RandomWalkMotion):
    """A target moving randomly but reproducibly (seeded) inside the arena."""

    name: Name = Field(description="unique target name")


Motion = Annotated[Union[WaypointMotion, RandomWalkMotion], Field(discriminator="kind")]


class RigidBodyTarget(_Model):
    """A target carried in the arena (a wand, a helmet): fly reads it from the mocap; sim, replay
    and pgflow arena move its stand-in ``sim``."""

    name: Name = Field(description="unique target name")
    kind: Literal["rigid_body"]
    rigid_body: Annotated[int, Field(ge=0), BeforeValidator(_whole)] = Field(
        description="Motive rigid-body id of the carried target (distinct from the drones')")
    sim: Motion = Field(description="the stand-in motion sim and pgflow arena give it (waypoints or random_walk)")


Target = Annotated[Union[WaypointTarget, RandomWalkTarget, RigidBodyTarget], Field(discriminator="kind")]


def motion(target: WaypointTarget | RandomWalkTarget | RigidBodyTarget) -> WaypointMotion | RandomWalkMotion:
    """How a target moves where nothing tracks it: itself, or a rigid body's stand-in."""
    return target.sim if isinstance(target, RigidBodyTarget) else target


# ---------------------------------------------------------------------- simulation

class SimConfig(_Model):
    """The simulated drones of `pgflow sim`: a Tello following velocity commands."""

    velocity_lag_s: PositiveFloat = Field(0.25, description="time constant of the first-order velocity response to a command, s")
    max_speed_mps: PositiveFloat = Field(1.0, description="commands are clipped to this speed, m/s")
    max_accel_mps2: PositiveFloat = Field(2.0, description="acceleration limit of the simulated drone, m/s^2")
    land_speed_mps: PositiveFloat = Field(0.4, description="descent speed of the land manoeuvre, m/s")
    noise_std_m: Number = Field(0.0, ge=0, description="standard deviation of Gaussian noise on mocap positions, m")
    mocap_latency_s: Number = Field(0.0, ge=0, le=1, description="age of the mocap pose the loop sees, s")
    substeps: Whole = Field(1, ge=1, le=100, description="physics steps per loop tick (the lag is integrated exactly over each)")
    seed: Whole = Field(0, description="seed of the noise generator (pgflow sim --seed overrides it)")
    duration_s: Number = Field(120.0, gt=0, le=3600, description="longest simulated flight (pgflow sim --duration overrides it), s")
    target_margin_m: Number = Field(0.5, ge=0, description="a random-walk target keeps this far from buildings and arena walls, m")


class FlyConfig(_Model):
    """Real flights (`pgflow fly`): flight length, pre-flight checks and in-flight safety thresholds."""

    duration_s: Number = Field(120.0, gt=0, le=3600, description="longest flight (pgflow fly --duration overrides it); then all land, s")
    mocap_hold_age_s: PositiveFloat = Field(0.2, description="a drone whose mocap pose is older than this holds (rc 0), s")
    mocap_land_age_s: PositiveFloat = Field(1.0, description="... and older than this lands, s (more than mocap_hold_age_s)")
    mocap_max_speed_m_s: PositiveFloat = Field(10.0, le=1000, description="a mocap sample farther from the drone's last one than this speed allows is dropped until 3 consistent samples confirm it (a Tello tops out near 8 m/s), m/s")
    lost_landing_s: PositiveFloat = Field(5.0, description="a drone sent to land without mocap counts as down this long after, s")
    geofence_margin_m: Number = Field(0.3, ge=0, description="the geofence is the arena bounds shrunk by this on every side, m")
    building_margin_m: Number = Field(0.0, ge=0, description="closer than radius + this to a building breaches the geofence, m")
    landing_margin_m: Number = Field(0.2, ge=0, le=10, description="a landing drone closer (horizontally) than radius + this to a building's footprint first moves off it, m")
    landing_offset_s: PositiveFloat = Field(10.0, le=600, description="a drone moving off a building to land comes straight down if not clear this long after, s")
    breach_hold_s: Number = Field(0.5, ge=0, description="a drone outside the geofence holds this long, then lands, s")
    separation_alarm_m: Number = Field(0.5, ge=0, description="an alarm is logged when two drones' centres come closer, m")
    clearance_alarm_m: Number = Field(0.1, ge=0, description="an alarm is logged within radius + this of a building, m")
    start_tolerance_m: PositiveFloat = Field(0.3, description="pre-flight: each rigid body this close (horizontally) to its start, m")
    min_mocap_rate_hz: PositiveFloat = Field(60.0, description="pre-flight: every rigid body streams at least this rate, Hz")
    preflight_mocap_s: PositiveFloat = Field(1.0, description="pre-flight: listen to the mocap this long before judging it, s")
    mocap_timeout_s: PositiveFloat = Field(3.0, description="pre-flight: wait this long for the mocap server to answer, s")

    @field_validator("mocap_land_age_s")
    @classmethod
    def _land_after_hold(cls, land_age: float, info: ValidationInfo) -> float:
        hold_age = info.data.get("mocap_hold_age_s")
        if hold_age is not None and land_age <= hold_age:
            raise ValueError(f"must be more than mocap_hold_age_s ({hold_age:g} s), got {land_age:g}")
        return land_age


# -------------------------------------------------------------------------- the file

class Scenario(_Model):
    """A pgflow scenario: an arena, its buildings, drones and moving targets (ENU metres, z up)."""

    model_config = ConfigDict(title="pgflow scenario")

    name: Name = Field(description="scenario name (used in log folder names)")
    arena: Arena
    guidance: GuidanceConfig = GuidanceConfig()
    buildings: tuple[Building, ...] = Field((), max_length=MAX_BUILDINGS, description="closed obstacles; ones that overlap or share a face are merged into one "
                                                          "solid (with a warning); ones that touch only along an edge or at a "
                                                          "corner, or stand less than 1 cm apart, are refused")
    drones: tuple[Drone, ...] = Field(min_length=1, max_length=MAX_DRONES, description="the vehicles")
    targets: tuple[Target, ...] = Field((), max_length=MAX_TARGETS, description="moving targets that drones can follow")
    sim: SimConfig = Field(SimConfig(), description="simulated drones for pgflow sim")
    fly: FlyConfig = Field(FlyConfig(), description="real flights: pre-flight checks and safety thresholds of pgflow fly")
    # internal, set by load_scenario: not a YAML key and not in the JSON Schema
    base_dir: SkipJsonSchema[Path] = Field(Path("."), exclude=True,
                                           description="folder of the scenario file; mesh paths resolve against it")


def standoff(scenario: Scenario) -> float:
    """Metres by which buildings are grown for guidance: the largest drone radius plus ``standoff_margin``."""
    return max(d.radius for d in scenario.drones) + scenario.guidance.standoff_margin


JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"  # what pydantic emits


LARGEST_FLOAT = 1.7976931348623157e308
NON_FINITE = {
    "description": "NaN or an infinity (YAML's .nan, .inf): only NaN is both >= 1 and <= 0, only an infinity is beyond "
                   "the largest float. Every number refers to this in a 'not', as the loader refuses them too",
    "anyOf": [{"minimum": 1, "maximum": 0}, {"exclusiveMinimum": LARGEST_FLOAT}, {"exclusiveMaximum": -LARGEST_FLOAT}],
}


def _refuse_non_finite(node: Any) -> None:
    """Add ``not: NonFinite`` to every number schema under ``node`` (JSON has no NaN, YAML has)."""
    if isinstance(node, dict):
        if node.get("type") == "number":
            node["not"] = {"$ref": "#/$defs/NonFinite"}
        for value in node.values():
            _refuse_non_finite(value)
    elif isinstance(node, list):
        for item in node:
            _refuse_non_finite(item)


def scenario_json_schema() -> dict[str, Any]:
    """The JSON Schema of a scenario file (for editors' YAML plugins), as a dict."""
    schema = Scenario.model_json_schema()
    _refuse_non_finite(schema)
    schema["$defs"]["NonFinite"] = NON_FINITE
    return {"$schema": JSON_SCHEMA_DIALECT, **schema}
