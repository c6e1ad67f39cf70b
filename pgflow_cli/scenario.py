"""Scenario files: YAML -> frozen, typed models (ENU metres, z up, degrees).

The models are pydantic models with ``frozen=True`` and ``extra="forbid"``, so
a scenario is immutable, hashable and every unknown key is an error.  Every
problem found while loading is raised as one :class:`ScenarioError` whose
message names the file, the YAML line, the key path and what was expected.
"""

from __future__ import annotations

import difflib
import ipaddress
import itertools
import logging
import math
import types
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Iterable, Literal, Union, get_args, get_origin

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationInfo, field_validator
from pydantic.json_schema import SkipJsonSchema

if TYPE_CHECKING:
    import yaml

    from pgflow_cli.geometry import BuildingMesh

log = logging.getLogger(__name__)

Point = tuple[float, float, float]
PositiveFloat = Annotated[float, Field(gt=0)]


def _ipv4(address: str) -> str:
    try:
        ipaddress.IPv4Address(address)
    except ValueError:
        raise ValueError(f"expected an IPv4 address like 192.168.1.61, got {address!r}") from None
    return address


def _multicast_ipv4(address: str) -> str:
    if not ipaddress.IPv4Address(_ipv4(address)).is_multicast:
        raise ValueError(f"expected a multicast IPv4 address (224.0.0.0 to 239.255.255.255), got {address!r}")
    return address


def _plain_name(name: str) -> str:
    if not name.strip():
        raise ValueError("must not be empty")
    if any(c in name for c in "/\\") or any(ord(c) < 32 for c in name):
        raise ValueError(f"must not contain '/', '\\' or control characters (it names log files), got {name!r}")
    return name


IPv4 = Annotated[str, AfterValidator(_ipv4), Field(json_schema_extra={"format": "ipv4"})]
MulticastIPv4 = Annotated[str, AfterValidator(_multicast_ipv4), Field(json_schema_extra={"format": "ipv4"})]
Name = Annotated[str, AfterValidator(_plain_name), Field(min_length=1)]


class ScenarioError(ValueError):
    """A scenario file is invalid; ``str(error)`` is one line for the user."""

    def __init__(self, message: str, *, path: Path | None = None,
                 key: str | None = None, line: int | None = None):
        super().__init__(message)
        self.path = path
        self.key = key
        self.line = line


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


# --------------------------------------------------------------------------- arena

class Mocap(_Model):
    """How to reach the motion-capture server (NatNet)."""

    server: IPv4 = Field(description="Motive (NatNet server) IPv4 address")
    local: IPv4 = Field("0.0.0.0", description="this computer's address on the mocap network")
    multicast: bool = Field(True, description="receive frames by multicast (Motive's default) instead of unicast")
    group: MulticastIPv4 = Field("239.255.42.99", description="NatNet multicast group")
    command_port: int = Field(1510, ge=1, le=65535, description="NatNet command port")
    data_port: int = Field(1511, ge=1, le=65535, description="NatNet data port")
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

    rate_hz: float = Field(40.0, ge=1, le=200, description="guidance loop rate")
    speed: PositiveFloat = Field(0.5, description="commanded cruise speed, m/s")
    arrival_radius: PositiveFloat = Field(0.15, description="a goal is reached within this distance, m")
    braking_distance: PositiveFloat = Field(0.5, description="speed ramps down linearly inside this distance of the goal, m")
    panel_size: PositiveFloat = Field(0.25, description="target edge length of building panels, m")
    flow_panel_size: PositiveFloat | None = Field(
        None, description="target edge length of the panels of the grown bodies guidance solves for, m; null: panel_size. "
                          "Grown walls are thicker by twice the standoff, so they allow coarser panels, and the solve per "
                          "step costs the square of their count")
    freestream: Point = Field((0.0, 0.0, 0.0), description="uniform onset flow, m/s")
    ground: bool = Field(True, description="treat z = 0 as a wall (method of images)")
    target_strength: PositiveFloat = Field(1.0, description="scale of the goal sink strength d^3 (paper Eq. 7)")
    vehicle_strength: PositiveFloat = Field(1.0, description="scale of the other-vehicle source strength 1/d^3 (paper Eq. 8)")
    stall_ratio: PositiveFloat = Field(0.3, description="the flow at a drone is stalling (a stagnation point: a wall face, a drone head-on) "
                                                        "below this fraction of its goal's own attraction; a sideways tie-break then blends in")
    stall_angle_deg: float = Field(20.0, gt=0, le=90, description="a flow within this angle of straight away from the goal also counts as stalling, degrees")
    tiebreak_gain: PositiveFloat = Field(0.5, description="strength of the sideways tie-break onset (a uniform flow to the left of the goal "
                                                          "direction, so nothing enters a building) as a fraction of the goal's attraction")
    ground_clearance: PositiveFloat = Field(0.1, description="below this height the descent command shrinks linearly to zero at z = 0, m")
    standoff_margin: float = Field(0.1, ge=0, description="guidance steers around the buildings grown by the largest drone radius "
                                                         "plus this margin, m (potential-flow paths graze the body they avoid)")
    guard_distance: PositiveFloat = Field(0.05, description="within this distance of a guidance body (or inside it) the command's "
                                                            "component into the body is removed, and inside it a push out is added, m")
    mirror_goals: bool = Field(False, description="with the ground on, mirror the goal sinks too, so no flow at all crosses z = 0; "
                                                  "off, the ground only pushes flow up, and long low flights stay level instead of bowing down")
    solver: Literal["auto", "exact", "coupled", "scale"] = Field(
        "auto", description="how each step solves the buildings' response: exact (float64, the exact panel kernel everywhere), "
                            "coupled (every building with every other, a compressed float32 inverse and a Gauss-point far field: "
                            "within 0.01 degree of exact), scale (buildings closer than cluster_gap solved together, each cluster alone, "
                            "each drone coupled to the clusters within scale_radius: for large scenes), "
                            "auto (exact up to exact_panels panels, scale above scale_panels, coupled between)")
    exact_panels: int = Field(500, ge=0, description="solver auto: the exact path up to this many panels")
    scale_panels: int = Field(6000, ge=1, description="solver auto: the scale mode above this many panels")
    cluster_gap: PositiveFloat = Field(1.0, description="scale mode: buildings whose bounding boxes are closer than this are solved together, m")
    scale_radius: PositiveFloat = Field(3.0, description="scale mode: a drone is coupled to the clusters whose bounding boxes are within this distance "
                                                         "of it (farther ones answer its goal as dipoles), m")
    goal_radius: PositiveFloat = Field(4.5, description="scale mode: a drone is also coupled to the clusters within this distance of its goal "
                                                        "(they answer the goal's strong sink), m")
    blas_threads: int | None = Field(1, ge=1, description="BLAS threads during a guidance step (its matrix products are small: more threads "
                                                          "synchronise more than they gain); null leaves BLAS as configured")


# ----------------------------------------------------------------------- buildings

class _Building(_Model):
    name: Name = Field(description="unique building name")
    center: Point = Field(description="base centre on the ground (a torus: its centre), m")
    yaw_deg: float = Field(0.0, description="rotation about z, degrees counter-clockwise from east")


class Box(_Building):
    """A rectangular block standing on its base centre."""

    shape: Literal["box"]
    size: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = Field(description="[x, y, z] extent, m")


class Prism(_Building):
    """A regular n-sided prism (e.g. the paper's hexagonal building)."""

    shape: Literal["prism"]
    sides: int = Field(ge=3, le=64, description="number of sides")
    radius: PositiveFloat = Field(description="circumradius, m")
    height: PositiveFloat = Field(description="height, m")


class Cylinder(_Building):
    """An upright circular cylinder."""

    shape: Literal["cylinder"]
    radius: PositiveFloat = Field(description="radius, m")
    height: PositiveFloat = Field(description="height, m")


class Gate(_Building):
    """An arch (two posts and a lintel, one solid) whose passage runs along x before yaw."""

    shape: Literal["gate"]
    width: PositiveFloat = Field(description="width of the opening, m")
    height: PositiveFloat = Field(description="height of the opening from the ground, m")
    thickness: PositiveFloat = Field(description="thickness of the posts and the lintel, m")
    depth: PositiveFloat = Field(description="extent along the passage (x before yaw), m")


class Torus(_Building):
    """A ring to fly through; ``center`` is its centre (not its base)."""

    shape: Literal["torus"]
    major_radius: PositiveFloat = Field(description="distance from the centre to the tube's centre line, m")
    minor_radius: PositiveFloat = Field(description="radius of the tube, m")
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
    size: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = Field(description="[length, width, height] of the block, m")
    opening: tuple[PositiveFloat, PositiveFloat] = Field(description="[width, height] of the passage from the ground, m")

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
    scale: PositiveFloat = Field(1.0, description="factor from file units to metres")


Building = Annotated[Union[Box, Prism, Cylinder, Gate, Torus, Tunnel, MeshFile],
                     Field(discriminator="shape")]


# -------------------------------------------------------------------------- drones

class TelloLink(_Model):
    """How to reach a Tello EDU and how to turn velocity commands into its rc sticks."""

    ip: IPv4 = Field(description="the Tello's IPv4 address")
    # The SDK does not document rc -> m/s; 100 (rc 100 ~ 1 m/s) is a guess matching the
    # SDK's 100 cm/s ceiling for `go`/`speed` and ENAC's P-gain of 100 rc per m/s.
    rc_per_mps: PositiveFloat = Field(100.0, description="rc units per m/s of body-frame velocity (a guess; calibrate)")
    velocity_gain: float = Field(0.0, ge=0, description="P-gain on (commanded - mocap) velocity, rc per m/s; 0 = off, ENAC used 100")
    command_timeout_s: PositiveFloat = Field(1.0, description="wait for one reply to a blocking command (each of its tries), s")
    battery_floor_pct: int = Field(25, ge=0, le=100, description="pre-flight refuses a Tello below this battery, %")


class Drone(_Model):
    """A vehicle: where it starts and what it flies to (goals in turn, or a moving target)."""

    name: Name = Field(description="unique drone name")
    start: Point = Field(description="position where guidance takes over (after take-off), m")
    goals: tuple[Point, ...] | None = Field(None, min_length=1, description="goals visited in order, m")
    follow: str | None = Field(None, description="name of a target to follow instead of goals")
    radius: PositiveFloat = Field(0.15, description="collision radius, m (a Tello with guards)")
    tello: TelloLink | None = Field(None, description="the real drone, for fly")
    rigid_body: int | None = Field(None, ge=0, description="Motive rigid-body id")


# ------------------------------------------------------------------------- targets

class WaypointTarget(_Model):
    """A target moving along straight legs between points."""

    name: Name = Field(description="unique target name")
    kind: Literal["waypoints"]
    points: tuple[Point, ...] = Field(min_length=1, description="path corners, m")
    speed: PositiveFloat = Field(description="m/s along the path")
    loop: bool = Field(False, description="go back to the first point after the last one")


class RandomWalkTarget(_Model):
    """A target moving randomly but reproducibly (seeded) inside the arena."""

    name: Name = Field(description="unique target name")
    kind: Literal["random_walk"]
    start: Point = Field(description="initial position, m")
    speed: PositiveFloat = Field(description="m/s")
    seed: int = Field(0, description="random seed: the same seed gives the same walk")
    hold_s: PositiveFloat = Field(5.0, description="time between heading changes, s")


Target = Annotated[Union[WaypointTarget, RandomWalkTarget], Field(discriminator="kind")]


# ---------------------------------------------------------------------- simulation

class SimConfig(_Model):
    """The simulated drones of `pgflow sim`: a Tello following velocity commands."""

    velocity_lag_s: PositiveFloat = Field(0.25, description="time constant of the first-order velocity response to a command, s")
    max_speed_mps: PositiveFloat = Field(1.0, description="commands are clipped to this speed, m/s")
    max_accel_mps2: PositiveFloat = Field(2.0, description="acceleration limit of the simulated drone, m/s^2")
    land_speed_mps: PositiveFloat = Field(0.4, description="descent speed of the land manoeuvre, m/s")
    noise_std_m: float = Field(0.0, ge=0, description="standard deviation of Gaussian noise on mocap positions, m")
    mocap_latency_s: float = Field(0.0, ge=0, le=1, description="age of the mocap pose the loop sees, s")
    substeps: int = Field(1, ge=1, le=100, description="physics steps per loop tick (the lag is integrated exactly over each)")
    seed: int = Field(0, description="seed of the noise generator (pgflow sim --seed overrides it)")
    duration_s: PositiveFloat = Field(120.0, description="longest simulated flight (pgflow sim --duration overrides it), s")
    target_margin_m: float = Field(0.5, ge=0, description="a random-walk target keeps this far from buildings and arena walls, m")


class FlyConfig(_Model):
    """Real flights (`pgflow fly`): flight length, pre-flight checks and in-flight safety thresholds."""

    duration_s: PositiveFloat = Field(120.0, description="longest flight (pgflow fly --duration overrides it); then all land, s")
    mocap_hold_age_s: PositiveFloat = Field(0.2, description="a drone whose mocap pose is older than this holds (rc 0), s")
    mocap_land_age_s: PositiveFloat = Field(1.0, description="... and older than this lands, s (more than mocap_hold_age_s)")
    lost_landing_s: PositiveFloat = Field(5.0, description="a drone sent to land without mocap counts as down this long after, s")
    geofence_margin_m: float = Field(0.3, ge=0, description="the geofence is the arena bounds shrunk by this on every side, m")
    building_margin_m: float = Field(0.0, ge=0, description="closer than radius + this to a building breaches the geofence, m")
    breach_hold_s: float = Field(0.5, ge=0, description="a drone outside the geofence holds this long, then lands, s")
    separation_alarm_m: float = Field(0.5, ge=0, description="an alarm is logged when two drones' centres come closer, m")
    clearance_alarm_m: float = Field(0.1, ge=0, description="an alarm is logged within radius + this of a building, m")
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
    buildings: tuple[Building, ...] = Field((), description="closed obstacles; touching ones are merged")
    drones: tuple[Drone, ...] = Field(min_length=1, description="the vehicles")
    targets: tuple[Target, ...] = Field((), description="moving targets that drones can follow")
    sim: SimConfig = Field(SimConfig(), description="simulated drones for pgflow sim")
    fly: FlyConfig = Field(FlyConfig(), description="real flights: pre-flight checks and safety thresholds of pgflow fly")
    # internal, set by load_scenario: not a YAML key and not in the JSON Schema
    base_dir: SkipJsonSchema[Path] = Field(Path("."), exclude=True,
                                           description="folder of the scenario file; mesh paths resolve against it")


# ------------------------------------------------------------------------- loading

Loc = tuple[Union[str, int], ...]
"""A key path as a tuple: ``("buildings", 2, "radius")`` is ``buildings[2].radius``."""

Problem = tuple[Loc, str]
"""Where something is wrong (or risky) and what."""

TELLO_INDOOR_SPEED_MPS = 1.0  # the Tello SDK's own `speed` command tops out at 100 cm/s
MANY_PANELS = 3000            # the panel solve is O(n^2) per step: above this a 40 Hz loop gets tight
START_SPACING_RADII = 2.0     # starts closer than this many summed radii make the 1/d^3 sources violent
FLOOR_TOLERANCE_M = 1e-6      # a building base at z = 0, up to rounding
_DISCRIMINATORS = ("shape", "kind")  # the keys that pick a building's or target's model


@dataclass(frozen=True)
class ScenarioWarning:
    """A risky but valid choice, located like a :class:`ScenarioError`."""

    path: Path
    line: int | None
    key: str
    message: str

    def __str__(self) -> str:
        return _located(self.path, self.line, self.key, self.message)


@dataclass(frozen=True)
class Scene:
    """A validated scenario, its building meshes (world ENU) and the warnings found while checking it."""

    scenario: Scenario
    meshes: tuple[BuildingMesh, ...]
    warnings: tuple[ScenarioWarning, ...]
    guidance_meshes: tuple[BuildingMesh, ...] = ()   # the grown bodies guidance solves for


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
    source = _Source.read(Path(path))
    scenario = source.validate()
    meshes, grown = source.build_meshes(scenario)
    source.raise_first(_clearance_problems(scenario, meshes))
    warnings = tuple(source.warning(loc, message) for loc, message in _risks(scenario, meshes, grown))
    log.debug("%s: %d buildings in %d solids, %d drones, %d warnings", source.path, len(scenario.buildings),
              len(meshes), len(scenario.drones), len(warnings))
    return Scene(scenario, meshes, warnings, grown)


JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"  # what pydantic emits


def scenario_json_schema() -> dict[str, Any]:
    """The JSON Schema of a scenario file (for editors' YAML plugins), as a dict."""
    return {"$schema": JSON_SCHEMA_DIALECT, **Scenario.model_json_schema()}


def _located(path: Path, line: int | None, key: str, message: str) -> str:
    where = f"{path}:{line}" if line is not None else f"{path}"
    return f"{where}: {key}: {message}" if key else f"{where}: {message}"


def _key_path(parts: Iterable[str | int]) -> str:
    text = "".join(f"[{part}]" if isinstance(part, int) else f".{part}" for part in parts)
    return text.lstrip(".")


class _Source:
    """A scenario file's text as data plus its YAML node tree, to put line numbers on key paths."""

    def __init__(self, path: Path, root: yaml.Node, data: dict):
        self.path = path
        self.root = root
        self.data = data

    @classmethod
    def read(cls, path: Path) -> _Source:
        import yaml

        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ScenarioError(f"{path}: cannot read: {exc.strerror or exc}", path=path) from None
        except UnicodeDecodeError as exc:
            raise ScenarioError(f"{path}: not UTF-8 text (byte {exc.start})", path=path) from None
        loader = yaml.SafeLoader(text)
        try:
            root = loader.get_single_node()
            data = loader.construct_document(root) if root is not None else None
        except yaml.MarkedYAMLError as exc:
            mark = exc.problem_mark or exc.context_mark
            line = mark.line + 1 if mark is not None else None
            problem = (exc.problem or exc.context or "syntax error").removeprefix("but ")
            if exc.context and exc.problem and exc.context_mark is not None:
                problem += f" ({exc.context} started on line {exc.context_mark.line + 1})"
            raise ScenarioError(_located(path, line, "", f"invalid YAML: {problem}"), path=path, line=line) from None
        except yaml.YAMLError as exc:
            raise ScenarioError(f"{path}: invalid YAML: {exc}", path=path) from None
        finally:
            loader.dispose()
        if not isinstance(data, dict):
            line = root.start_mark.line + 1 if root is not None else 1
            got = "an empty file" if data is None else f"{_show(data)}"
            raise ScenarioError(_located(path, line, "", f"expected a mapping with name, arena and drones, got {got}"),
                                path=path, line=line)
        source = cls(path, root, data)
        source._refuse_duplicate_keys(root, ())
        return source

    # -- locating

    def where(self, loc: Loc) -> tuple[str, int]:
        """Key path text and 1-based line of ``loc`` (a pydantic loc or a plain key path).

        Parts that name a discriminator tag (pydantic inserts ``"box"`` after ``buildings[0]``)
        are dropped; a key that is missing from the file gets the line of its parent.
        """
        import yaml

        node, anchor, parts = self.root, self.root, []
        for element in loc:
            if isinstance(node, yaml.MappingNode) and isinstance(element, str):
                entry = next(((k, v) for k, v in node.value if k.value == element), None)
                if entry is None and any(k.value in _DISCRIMINATORS and v.value == element for k, v in node.value):
                    continue
                parts.append(element)
                if entry is None:
                    node = None
                else:
                    anchor, node = entry
            elif isinstance(node, yaml.SequenceNode) and isinstance(element, int):
                parts.append(element)
                if 0 <= element < len(node.value):
                    anchor = node = node.value[element]
                else:
                    node = None
            else:
                parts.append(element)
                node = None
        return _key_path(parts), anchor.start_mark.line + 1

    def error(self, loc: Loc, message: str) -> ScenarioError:
        key, line = self.where(loc)
        return ScenarioError(_located(self.path, line, key, message), path=self.path, key=key, line=line)

    def warning(self, loc: Loc, message: str) -> ScenarioWarning:
        key, line = self.where(loc)
        return ScenarioWarning(self.path, line, key, message)

    def raise_first(self, problems: Iterable[Problem]) -> None:
        """Raise the problem that comes first in the file, if any."""
        located = [(self.where(loc)[1], order, loc, message) for order, (loc, message) in enumerate(problems)]
        if located:
            _, _, loc, message = min(located, key=lambda item: item[:2])
            raise self.error(loc, message)

    # -- the checks

    def _refuse_duplicate_keys(self, node: yaml.Node, loc: Loc) -> None:
        import yaml

        if isinstance(node, yaml.MappingNode):
            seen: dict[str, int] = {}
            for key_node, value_node in node.value:
                key = key_node.value
                if key in seen and key != "<<":
                    line = key_node.start_mark.line + 1
                    message = f"duplicate key {key!r} (first given on line {seen[key]})"
                    raise ScenarioError(_located(self.path, line, _key_path((*loc, key)), message),
                                        path=self.path, key=_key_path((*loc, key)), line=line)
                seen[key] = key_node.start_mark.line + 1
                self._refuse_duplicate_keys(value_node, (*loc, key))
        elif isinstance(node, yaml.SequenceNode):
            for index, item in enumerate(node.value):
                self._refuse_duplicate_keys(item, (*loc, index))

    def validate(self) -> Scenario:
        """The typed scenario; raises for schema problems, then for cross-field problems."""
        from pydantic import ValidationError

        problems: list[Problem] = []
        if "base_dir" in self.data:
            problems.append((("base_dir",), _unknown_key("base_dir", _field_names(()))))
        scenario = None
        try:
            scenario = Scenario.model_validate({**self.data, "base_dir": self.path.resolve().parent})
        except ValidationError as exc:
            problems += [_pydantic_problem(error) for error in _root_causes(exc.errors())]
        self.raise_first(problems)
        self.raise_first(_reference_problems(scenario))
        return scenario

    def build_meshes(self, scenario: Scenario) -> tuple[tuple[BuildingMesh, ...], tuple[BuildingMesh, ...]]:
        """(the buildings' meshes, the grown bodies' meshes guidance solves for); openings must stay open."""
        from pgflow_cli import geometry

        from pgflow_cli.guidance import standoff

        try:
            meshes = geometry.scene_meshes(scenario)
            grown = geometry.scene_meshes(scenario, standoff(scenario)) if scenario.buildings else ()
            return meshes, grown
        except geometry.GeometryError as exc:
            raise self.error(_building_loc(scenario, exc), str(exc)) from None


# ------------------------------------------------------------- pydantic errors

def _root_causes(errors: list[dict]) -> list[dict]:
    """Drop errors that another error explains.

    An error on a container is explained by an error inside it; a missing key by an
    unknown key in the same mapping (most likely the same key, misspelt).
    """
    locs = [tuple(error["loc"]) for error in errors]
    misspelt_in = {loc[:-1] for error, loc in zip(errors, locs) if error["type"] == "extra_forbidden"}
    return [error for error, loc in zip(errors, locs)
            if not any(len(other) > len(loc) and other[:len(loc)] == loc for other in locs)
            and not (error["type"] == "missing" and loc[:-1] in misspelt_in)]


def _options(annotation: Any) -> list:
    """The concrete types an annotation allows (Annotated, Optional and unions unwrapped)."""
    origin = get_origin(annotation)
    if origin is Annotated:
        return _options(get_args(annotation)[0])
    if origin is Union or origin is types.UnionType:
        return [option for arg in get_args(annotation) for option in _options(arg)]
    return [] if annotation is type(None) else [annotation]


def _is_model(option: Any) -> bool:
    return isinstance(option, type) and issubclass(option, BaseModel)


def _tags(model: type[BaseModel]) -> set[str]:
    """The values of the model's Literal fields (its discriminator tag)."""
    return {value for field in model.model_fields.values() if get_origin(field.annotation) is Literal
            for value in get_args(field.annotation)}


def _types_at(loc: Loc) -> list:
    """The types that a pydantic loc (tags included) may hold."""
    options: list = [Scenario]
    for element in loc:
        following: list = []
        for option in options:
            if _is_model(option):
                if element in option.model_fields:
                    following += _options(option.model_fields[element].annotation)
                elif element in _tags(option):
                    following.append(option)
            elif get_origin(option) is tuple and isinstance(element, int):
                args = get_args(option)
                if len(args) == 2 and args[1] is Ellipsis:
                    following += _options(args[0])
                elif element < len(args):
                    following += _options(args[element])
        options = following
    return options


def _field_names(loc: Loc) -> list[str]:
    names = {name for option in _types_at(loc) if _is_model(option) for name in option.model_fields}
    return sorted(names - {"base_dir"})


def _fixed_length(loc: Loc) -> int | None:
    lengths = {len(get_args(option)) for option in _types_at(loc)
               if get_origin(option) is tuple and Ellipsis not in get_args(option)}
    return lengths.pop() if len(lengths) == 1 else None


def _did_you_mean(word: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(str(word), list(choices), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def _unknown_key(key: Any, fields: list[str]) -> str:
    hint = _did_you_mean(key, fields)
    return f"unknown key {key!r}{hint}" if hint else f"unknown key {key!r}; expected one of: {', '.join(fields)}"


def _show(value: Any) -> str:
    """A short YAML-like rendering of a value for messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        text = "[" + ", ".join(_show(item) for item in value) + "]"
    elif isinstance(value, dict):
        text = "{" + ", ".join(f"{key}: {_show(item)}" for key, item in value.items()) + "}"
    elif isinstance(value, str):
        text = repr(value)
    else:
        text = str(value)
    limit = 60  # keep the message on one readable line
    return text if len(text) <= limit else text[:limit - 3] + "..."


_BOUND_WORDS = {"greater_than": ("gt", ">"), "greater_than_equal": ("ge", ">="),
                "less_than": ("lt", "<"), "less_than_equal": ("le", "<=")}
_EXPECTED = {
    "float_parsing": "a number", "float_type": "a number",
    "int_parsing": "a whole number", "int_type": "a whole number", "int_from_float": "a whole number",
    "bool_parsing": "true or false", "bool_type": "true or false",
    "tuple_type": "a list", "list_type": "a list",
    "model_type": "a mapping (key: value pairs)", "dict_type": "a mapping (key: value pairs)",
    "model_attributes_type": "a mapping (key: value pairs)",
    "finite_number": "a finite number",
}


def _pydantic_problem(error: dict) -> Problem:
    """One pydantic error as (loc, readable message)."""
    kind, loc = error["type"], tuple(error["loc"])
    ctx, got = error.get("ctx") or {}, error.get("input")
    if kind == "extra_forbidden":
        return loc, _unknown_key(loc[-1], _field_names(loc[:-1]))
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        key = str(ctx.get("discriminator", "")).strip("'\"")
        tags = sorted(tag for option in _types_at(loc) if _is_model(option) for tag in _tags(option))
        if kind == "union_tag_not_found":
            return (*loc, key), f"required key missing: one of {', '.join(tags)}"
        return (*loc, key), f"unknown {key} {ctx.get('tag')!r}{_did_you_mean(ctx.get('tag'), tags)} " \
                            f"(expected one of: {', '.join(tags)})"
    if kind == "missing":
        if loc and isinstance(loc[-1], int):
            return loc[:-1], f"expected {_fixed_length(loc[:-1]) or 'more'} values, got {len(got)}: {_show(got)}"
        return loc, "required key missing"
    if kind in ("too_short", "too_long"):
        fixed = _fixed_length(loc)
        count = ctx.get("actual_length")
        if fixed is not None:
            return loc, f"expected {fixed} values, got {count}: {_show(got)}"
        if kind == "too_short":
            return loc, f"needs at least {ctx.get('min_length')} item(s), got {count}"
        return loc, f"allows at most {ctx.get('max_length')} item(s), got {count}"
    if kind in _BOUND_WORDS:
        name, word = _BOUND_WORDS[kind]
        return loc, f"must be {word} {_show(ctx.get(name))}, got {_show(got)}"
    if kind in _EXPECTED:
        return loc, f"expected {_EXPECTED[kind]}, got {_show(got)}"
    if kind == "string_type":
        quote = " (quote it)" if isinstance(got, (int, float)) else ""
        return loc, f"expected a text string, got {_show(got)}{quote}"
    if kind == "string_too_short":
        return loc, "must not be empty"
    if kind == "literal_error":
        return loc, f"expected {ctx.get('expected')}, got {_show(got)}"
    if kind == "value_error":
        return loc, str(error["msg"]).removeprefix("Value error, ")
    message = str(error["msg"])
    return loc, f"{message[:1].lower()}{message[1:]}, got {_show(got)}"


# --------------------------------------------------------- cross-field checks

def _point(point: Iterable[float]) -> str:
    return "(" + ", ".join(f"{value:g}" for value in point) + ")"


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
        if isinstance(target, WaypointTarget):
            found += [(("targets", index, "points", k), point, radius) for k, point in enumerate(target.points)]
        else:
            found.append((("targets", index, "start"), target.start, radius))
    return found


def _duplicates(items: Iterable[tuple[Loc, Any]], what: str) -> list[Problem]:
    first: dict[Any, Loc] = {}
    problems = []
    for loc, value in items:
        if value is None:
            continue
        if value in first:
            problems.append((loc, f"duplicate {what} {_show(value)} (also {_key_path(first[value])})"))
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
    problems += _duplicates(((("drones", i, "rigid_body"), d.rigid_body) for i, d in enumerate(drones)),
                            "rigid_body id")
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
                             f"unknown target {drone.follow!r}{_did_you_mean(drone.follow, target_names)} ({known})"))
    low, high = scenario.arena.bounds
    for loc, point, _ in _located_points(scenario):
        if any(p < lo or p > hi for p, lo, hi in zip(point, low, high)):
            problems.append((loc, f"{_point(point)} is outside the arena bounds {_point(low)} to {_point(high)}"))
    for (_, a), (j, b) in itertools.combinations(enumerate(drones), 2):
        gap = math.dist(a.start, b.start)
        if gap < a.radius + b.radius:
            problems.append((("drones", j, "start"), f"{_point(b.start)} overlaps drone {a.name!r} at "
                             f"{_point(a.start)}: {gap:.2f} m apart, radii sum to {a.radius + b.radius:g} m"))
    for i, building in enumerate(scenario.buildings):
        if isinstance(building, MeshFile):
            file = scenario.base_dir / building.file
            if not file.is_file():
                problems.append((("buildings", i, "file"), f"mesh file not found: {file}"))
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
            problems.append((loc, f"{_point(point)} is inside building {_label(nearest)}"))
        else:
            problems.append((loc, f"{_point(point)} is {gaps[i]:.2f} m from building {_label(nearest)}; "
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
        if mesh.panel_size < guidance.panel_size:
            risks.append((loc, f"panel size lowered from {guidance.panel_size:g} to {mesh.panel_size:.3g} m "
                               f"to resolve its thinnest wall ({mesh.min_thickness:.3g} m)"))
        lower, upper = mesh.mesh.bounds
        if upper[2] >= high[2]:
            risks.append((loc, f"its top (z = {upper[2]:.2f} m) reaches the arena ceiling ({high[2]:g} m): "
                               "no flying over it"))
        if np.any(lower[:2] < low[:2]) or np.any(upper[:2] > high[:2]):
            risks.append((loc, "it reaches outside the arena bounds"))
    panels = sum(len(mesh.mesh.faces) for mesh in grown)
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
            risks.append((loc, f"{_point(point)} is within the drone radius ({radius:g} m) of the arena boundary"))
    if meshes:
        from pgflow_cli.geometry import clearance

        goals = [(("drones", i, "goals", k), goal, drone.radius)
                 for i, drone in enumerate(drones) for k, goal in enumerate(drone.goals or ())]
        if goals:
            gaps = clearance(np.array([goal for _, goal, _ in goals], dtype=float), [mesh.mesh for mesh in meshes])
            for (loc, goal, radius), gap in zip(goals, gaps):
                if gap - radius < guidance.arrival_radius:
                    risks.append((loc, f"{_point(goal)} is {gap:.2f} m from building {_label(_nearest(goal, meshes))}: "
                                       f"closer than the drone radius plus arrival_radius "
                                       f"({radius + guidance.arrival_radius:g} m)"))
    speeds = {target.name: target.speed for target in scenario.targets}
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
