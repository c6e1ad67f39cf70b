"""Building shapes: one entry per shape holding everything that differs between shapes.

Each :class:`Shape` answers, for a building of its kind (a scenario building
model, or any object with the same dimension attributes):

- :meth:`Shape.validate`: the dimensions the scenario types cannot rule out;
- :meth:`Shape.thickness`: its thinnest wall (the panel size never exceeds it);
- :meth:`Shape.coarse`: an exact coarse polyhedron in the building's local
  frame (base on z = 0, centred on the origin; the passage of a gate or tunnel
  along x): boxes, regular prisms, equal-area polygonal cylinders, and gates
  and tunnels as an inverted-U cross-section extruded along x, so they are one
  solid by construction with no cut slivers; tori are built directly on an
  (angle, angle) grid of the right resolution;
- :meth:`Shape.grow`: the building grown outward by a margin (the body
  guidance steers around), and :meth:`Shape.offset` for a solid that cannot
  grow by its dimensions (a mesh file);
- :meth:`Shape.tilt`: a rotation before yaw (a torus's +z onto its axis).

:data:`SHAPES` maps a building's ``shape`` key to its entry (:func:`shape_of`);
the primitives :func:`box` ... :func:`torus` are the same entries called with
plain dimensions.  A new shape is one class here and one scenario model.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace
from typing import Sequence

import numpy as np
import trimesh

from pgflow_cli.geometry.files import mesh_file, offset_along_normals
from pgflow_cli.geometry.remesh import NODE_SPACING_FRACTION, finish
from pgflow_cli.geometry.solid import GeometryError, effective_panel, require_positive

MIN_CIRCLE_SEGMENTS = 16
"""Fewest polygon sides for a circle: an equal-area 16-gon is within 0.7 % of its circle's perimeter."""

MIN_RING_SEGMENTS = 24
"""Fewest segments around a torus's axis: the equal-volume 24-gon sweep is within 0.9 % of its area."""


# ------------------------------------------------------------ coarse polyhedra

def _extrude(polygon_xy: np.ndarray, height: float) -> trimesh.Trimesh:
    """Extrude a simple polygon ``(k, 2)`` from z = 0 to z = ``height``; outward, watertight."""
    from shapely.geometry import Polygon
    from shapely.geometry.polygon import orient

    mesh = trimesh.creation.extrude_polygon(orient(Polygon(polygon_xy)), height)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _box_coarse(size: Sequence[float]) -> trimesh.Trimesh:
    mesh = trimesh.creation.box(extents=np.asarray(size, dtype=float))
    mesh.apply_translation([0.0, 0.0, size[2] / 2.0])
    return mesh


def _regular_polygon(sides: int, radius: float) -> np.ndarray:
    """``(sides, 2)`` vertices of a regular polygon of circumradius ``radius``, the first on +x."""
    angles = 2.0 * np.pi * np.arange(sides) / sides
    return radius * np.column_stack([np.cos(angles), np.sin(angles)])


def _equal_area_radius(radius: float, sides: int) -> float:
    """Circumradius of the regular ``sides``-gon with the area of a circle of ``radius``."""
    step = 2.0 * np.pi / sides
    return radius * math.sqrt(step / math.sin(step))


def _circle_segments(radius: float, chord: float) -> int:
    """Sides of a polygon around a circle of ``radius`` whose sides are at most ``chord``."""
    if chord >= 2.0 * radius:
        return MIN_CIRCLE_SEGMENTS
    return max(MIN_CIRCLE_SEGMENTS, math.ceil(math.pi / math.asin(chord / (2.0 * radius))))


def _cylinder_coarse(radius: float, height: float, panel: float) -> trimesh.Trimesh:
    """A regular prism with the cylinder's cross-section area (so its exact volume)."""
    sides = _circle_segments(radius, NODE_SPACING_FRACTION * panel)
    while True:
        circumradius = _equal_area_radius(radius, sides)
        if 2.0 * circumradius * math.sin(math.pi / sides) <= NODE_SPACING_FRACTION * panel:
            break
        sides += 1
    return _extrude(_regular_polygon(sides, circumradius), height)


def _arch_coarse(length: float, outer_width: float, outer_height: float,
                 opening_width: float, opening_height: float) -> trimesh.Trimesh:
    """An inverted-U cross-section in the (y, z) plane extruded along x over ``length``.

    The passage (``opening_width`` x ``opening_height`` from the ground) runs
    along x through the middle of an ``outer_width`` x ``outer_height`` block.
    """
    wo, wi = outer_width / 2.0, opening_width / 2.0
    u_shape = np.array([[-wo, 0.0], [-wi, 0.0], [-wi, opening_height], [wi, opening_height],
                        [wi, 0.0], [wo, 0.0], [wo, outer_height], [-wo, outer_height]])
    mesh = _extrude(u_shape, length)
    # (y, z, x') -> (x, y, z): a cyclic permutation of the axes, a proper rotation
    to_local = np.array([[0.0, 0.0, 1.0, -length / 2.0],
                         [1.0, 0.0, 0.0, 0.0],
                         [0.0, 1.0, 0.0, 0.0],
                         [0.0, 0.0, 0.0, 1.0]])
    mesh.apply_transform(to_local)
    return mesh


def _torus_mesh(major_radius: float, minor_radius: float, panel: float) -> trimesh.Trimesh:
    """A torus about +z on a (major angle, minor angle) grid, every edge <= ``panel``.

    Each grid quad is a planar isosceles trapezoid.  The minor polygon has the
    area of the minor circle and the ring radius is stretched by theta/sin(theta),
    so the polyhedron has the torus's exact volume 2 pi^2 R r^2.
    """
    minor_chord = panel / math.sqrt(2.0)  # grid quads near square: both sides and diagonal <= panel
    n_minor = _circle_segments(minor_radius, minor_chord)
    while 2.0 * _equal_area_radius(minor_radius, n_minor) * math.sin(math.pi / n_minor) > minor_chord:
        n_minor += 1
    r_minor = _equal_area_radius(minor_radius, n_minor)
    b = 2.0 * r_minor * math.sin(math.pi / n_minor)
    major_chord = math.sqrt(panel**2 - b**2)
    n_major = max(MIN_RING_SEGMENTS, _circle_segments(major_radius + r_minor, major_chord))
    while True:
        step = 2.0 * math.pi / n_major
        r_major = major_radius * step / math.sin(step)
        if 2.0 * (r_major + r_minor) * math.sin(step / 2.0) <= major_chord:
            break
        n_major += 1
    u = 2.0 * np.pi * np.arange(n_major) / n_major
    v = 2.0 * np.pi * np.arange(n_minor) / n_minor
    rho = r_major + r_minor * np.cos(v)
    vertices = np.stack([np.outer(np.cos(u), rho), np.outer(np.sin(u), rho),
                         np.broadcast_to(r_minor * np.sin(v), (n_major, n_minor))], axis=-1).reshape(-1, 3)
    k, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    a = k * n_minor + j
    b_ = ((k + 1) % n_major) * n_minor + j
    c = ((k + 1) % n_major) * n_minor + (j + 1) % n_minor
    d = k * n_minor + (j + 1) % n_minor
    faces = np.concatenate([np.stack([a, b_, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)])
    return trimesh.Trimesh(vertices, faces, process=False)


def _prism_width(sides: int, radius: float) -> float:
    """Smallest width of a regular polygon of circumradius ``radius``."""
    if sides % 2 == 0:
        return 2.0 * radius * math.cos(math.pi / sides)
    return radius * (1.0 + math.cos(math.pi / sides))


def _tunnel_walls(size: Sequence[float], opening: Sequence[float]) -> float:
    length, width, height = size
    return min(length, (width - opening[0]) / 2.0, height - opening[1])


def _rotation_z_to(axis: Sequence[float]) -> np.ndarray:
    """(4, 4) rotation taking +z onto the unit vector along ``axis``."""
    axis = np.asarray(axis, dtype=float)
    return trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis / np.linalg.norm(axis))


# ---------------------------------------------------------------- the shapes

class Shape:
    """The contract of one building shape; ``b`` is a building of this shape (or its dimensions)."""

    name = ""

    def validate(self, b) -> None:
        """Raise :class:`GeometryError` with the reason alone for dimensions that cannot be meshed."""

    def thickness(self, b, base_dir: Path = Path(".")) -> float:
        """The thinnest wall, m; ``base_dir`` resolves mesh files."""
        raise NotImplementedError

    def coarse(self, b, panel: float, base_dir: Path = Path(".")) -> tuple[trimesh.Trimesh, bool]:
        """(the solid in the local frame, already final?) at the effective ``panel``."""
        raise NotImplementedError

    def grow(self, b, m: float):
        """``b`` grown outward by ``m`` > 0 metres: sides out, roof up, openings in, the base on the ground."""
        raise NotImplementedError

    def offset(self, solid: trimesh.Trimesh, m: float) -> trimesh.Trimesh:
        """The local solid pushed out by ``m`` metres where :meth:`grow` left it (as is: grown exactly)."""
        return solid

    def offset_thickness(self, m: float) -> float:
        """How much :meth:`offset` by ``m`` thickens the walls, m."""
        return 0.0

    def tilt(self, b) -> np.ndarray | None:
        """(4, 4) rotation of the local frame before yaw, or None."""
        return None

    def passage(self, b) -> tuple[np.ndarray, list[np.ndarray]] | None:
        """The way through a building, before yaw (base centre at the origin): the unit direction of the
        passage and polylines (p, 3) outlining it; None for a building one cannot fly through."""
        return None


def _rectangle_passage(length: float, width: float, height: float) -> tuple[np.ndarray, list[np.ndarray]]:
    """A ``width`` x ``height`` passage from the ground, ``length`` along x: its two ends and four corner lines."""
    ends = [np.array([[x, -width / 2, 0.0], [x, -width / 2, height], [x, width / 2, height],
                      [x, width / 2, 0.0], [x, -width / 2, 0.0]]) for x in (-length / 2, length / 2)]
    rungs = [np.stack([ends[0][k], ends[1][k]]) for k in range(4)]
    return np.array([1.0, 0.0, 0.0]), [*ends, *rungs]


#: Points on the drawn hole of a torus.
THROAT_POINTS = 64


def _open_after_growth(b, m: float, opening: Sequence[float]) -> None:
    if min(opening) <= 0.0:
        raise GeometryError(f"building {b.name!r}: its opening closes when grown by the guidance standoff "
                            f"{m:.3g} m (drone radius plus guidance.standoff_margin): make it wider", [b.name])


class BoxShape(Shape):
    """``size`` (x, y, z): its thinnest wall is its smallest side."""

    name = "box"

    def validate(self, b) -> None:
        require_positive(size_x=b.size[0], size_y=b.size[1], size_z=b.size[2])

    def thickness(self, b, base_dir: Path = Path(".")) -> float:
        return float(min(b.size))

    def coarse(self, b, panel: float, base_dir: Path = Path(".")) -> tuple[trimesh.Trimesh, bool]:
        return _box_coarse(b.size), False

    def grow(self, b, m: float):
        return b.model_copy(update={"size": (b.size[0] + 2 * m, b.size[1] + 2 * m, b.size[2] + m)})


class PrismShape(Shape):
    """``sides``, ``radius`` (circumradius), ``height``: min(height, smallest width of the polygon)."""

    name = "prism"

    def validate(self, b) -> None:
        if int(b.sides) != b.sides or b.sides < 3:
            raise GeometryError(f"a prism needs an integer number of sides >= 3, got {b.sides}")
        require_positive(radius=b.radius, height=b.height)

    def thickness(self, b, base_dir: Path = Path(".")) -> float:
        return float(min(b.height, _prism_width(int(b.sides), b.radius)))

    def coarse(self, b, panel: float, base_dir: Path = Path(".")) -> tuple[trimesh.Trimesh, bool]:
        return _extrude(_regular_polygon(int(b.sides), b.radius), b.height), False

    def grow(self, b, m: float):
        return b.model_copy(update={"radius": b.radius + m / math.cos(math.pi / b.sides), "height": b.height + m})


class CylinderShape(Shape):
    """``radius``, ``height``: min(diameter, height)."""

    name = "cylinder"

    def validate(self, b) -> None:
        require_positive(radius=b.radius, height=b.height)

    def thickness(self, b, base_dir: Path = Path(".")) -> float:
        return float(min(2.0 * b.radius, b.height))

    def coarse(self, b, panel: float, base_dir: Path = Path(".")) -> tuple[trimesh.Trimesh, bool]:
        return _cylinder_coarse(b.radius, b.height, panel), False

    def grow(self, b, m: float):
        return b.model_copy(update={"radius": b.radius + m, "height": b.height + m})


class GateShape(Shape):
    """``width`` x ``height`` opening, posts and lintel of ``thickness``, ``depth`` along x: min(thickness, depth)."""

    name = "gate"

    def validate(self, b) -> None:
        require_positive(width=b.width, height=b.height, thickness=b.thickness, depth=b.depth)

    def thickness(self, b, base_dir: Path = Path(".")) -> float:
        return float(min(b.thickness, b.depth))

    def coarse(self, b, panel: float, base_dir: Path = Path(".")) -> tuple[trimesh.Trimesh, bool]:
        return _arch_coarse(b.depth, b.width + 2.0 * b.thickness, b.height + b.thickness, b.width, b.height), False

    def grow(self, b, m: float):
        update = {"width": b.width - 2 * m, "height": b.height - m,
                  "thickness": b.thickness + 2 * m, "depth": b.depth + 2 * m}
        _open_after_growth(b, m, (update["width"], update["height"]))
        return b.model_copy(update=update)

    def passage(self, b) -> tuple[np.ndarray, list[np.ndarray]]:
        return _rectangle_passage(b.depth, b.width, b.height)


class TunnelShape(Shape):
    """A block ``size`` (length, width, height) with a passage ``opening`` (width, height): min(length, wall, roof)."""

    name = "tunnel"

    def validate(self, b) -> None:
        size, opening = b.size, b.opening
        require_positive(length=size[0], width=size[1], height=size[2], opening_width=opening[0],
                         opening_height=opening[1])
        if opening[0] >= size[1] or opening[1] >= size[2]:
            raise GeometryError(f"the opening {list(opening)} must be narrower and lower than the block "
                                f"(width {size[1]}, height {size[2]})")

    def thickness(self, b, base_dir: Path = Path(".")) -> float:
        return float(_tunnel_walls(b.size, b.opening))

    def coarse(self, b, panel: float, base_dir: Path = Path(".")) -> tuple[trimesh.Trimesh, bool]:
        return _arch_coarse(*b.size, *b.opening), False

    def grow(self, b, m: float):
        update = {"size": (b.size[0] + 2 * m, b.size[1] + 2 * m, b.size[2] + m),
                  "opening": (b.opening[0] - 2 * m, b.opening[1] - m)}
        _open_after_growth(b, m, update["opening"])
        return b.model_copy(update=update)

    def passage(self, b) -> tuple[np.ndarray, list[np.ndarray]]:
        return _rectangle_passage(b.size[0], *b.opening)


class TorusShape(Shape):
    """``major_radius``, ``minor_radius``, ``axis``: the minor diameter; its +z is turned onto the axis."""

    name = "torus"

    def validate(self, b) -> None:
        require_positive(major_radius=b.major_radius, minor_radius=b.minor_radius)
        if b.minor_radius >= b.major_radius:
            raise GeometryError(f"minor_radius {b.minor_radius} must be smaller than major_radius {b.major_radius}")
        if not np.linalg.norm(b.axis) > 0:
            raise GeometryError("the torus axis must not be the zero vector")

    def thickness(self, b, base_dir: Path = Path(".")) -> float:
        return float(2.0 * b.minor_radius)

    def coarse(self, b, panel: float, base_dir: Path = Path(".")) -> tuple[trimesh.Trimesh, bool]:
        return _torus_mesh(b.major_radius, b.minor_radius, panel), True

    def grow(self, b, m: float):
        update = {"minor_radius": b.minor_radius + m}
        _open_after_growth(b, m, (b.major_radius - update["minor_radius"],))
        return b.model_copy(update=update)

    def tilt(self, b) -> np.ndarray | None:
        return _rotation_z_to(b.axis)

    def passage(self, b) -> tuple[np.ndarray, list[np.ndarray]]:
        axis = np.asarray(b.axis, dtype=float) / np.linalg.norm(b.axis)
        u = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(axis, u)
        angle = np.linspace(0.0, 2.0 * np.pi, THROAT_POINTS + 1)[:, None]
        return axis, [(b.major_radius - b.minor_radius) * (np.cos(angle) * u + np.sin(angle) * v)]


class MeshShape(Shape):
    """A ``file`` times ``scale``: an inward-ray wall estimate; grown along its vertex normals."""

    name = "mesh"

    def thickness(self, b, base_dir: Path = Path(".")) -> float:
        return mesh_file(b, base_dir)[1]

    def coarse(self, b, panel: float, base_dir: Path = Path(".")) -> tuple[trimesh.Trimesh, bool]:
        mesh = mesh_file(b, base_dir)[0]
        lo, hi = mesh.bounds
        # the file's footprint centre and lowest point become the base centre
        mesh.apply_translation([-(lo[0] + hi[0]) / 2.0, -(lo[1] + hi[1]) / 2.0, -lo[2]])
        return mesh, False

    def grow(self, b, m: float):
        return b

    def offset(self, solid: trimesh.Trimesh, m: float) -> trimesh.Trimesh:
        return offset_along_normals(solid, m) if m > 0.0 else solid

    def offset_thickness(self, m: float) -> float:
        return 2.0 * m


BOX, PRISM, CYLINDER, GATE, TUNNEL, TORUS, MESH = (BoxShape(), PrismShape(), CylinderShape(), GateShape(),
                                                   TunnelShape(), TorusShape(), MeshShape())
SHAPES: dict[str, Shape] = {shape.name: shape for shape in (BOX, PRISM, CYLINDER, GATE, TUNNEL, TORUS, MESH)}
"""Every building shape by its scenario ``shape`` key."""


def shape_of(building) -> Shape:
    """The entry of a building's ``shape``; :class:`GeometryError` naming the building for an unknown one."""
    try:
        return SHAPES[building.shape]
    except KeyError:
        raise GeometryError(f"building {building.name!r}: unknown shape {building.shape!r}", [building.name]) from None


def min_thickness(building, base_dir: Path = Path(".")) -> float:
    """Thinnest wall of a building in metres (the panel size never exceeds it); validates it first.

    Each shape's rule is on its entry in :data:`SHAPES`; ``base_dir`` resolves mesh files.
    """
    shape = shape_of(building)
    try:
        shape.validate(building)
    except GeometryError as exc:
        raise GeometryError(f"building {building.name!r}: {exc}", [building.name]) from None
    return shape.thickness(building, base_dir)


def grown(building, margin_m: float):
    """The building grown outward by ``margin_m`` metres: the body that guidance steers around.

    Potential-flow paths graze the body they avoid, so guidance solves for
    buildings grown by a standoff (the drone radius plus a margin) and the
    drone's centre stays about that far from the real surface.  Primitives
    grow exactly (sides out, roof up, openings in; the base stays on the
    ground); a mesh file is returned as is and offset along its vertex normals
    (:meth:`Shape.offset`).  Raises :class:`GeometryError` when an opening closes.
    """
    m = float(margin_m)
    if m == 0.0:
        return building
    return shape_of(building).grow(building, m)


# ---------------------------------------------------------------- primitives

def _primitive(shape: Shape, dims: SimpleNamespace, panel_size: float) -> trimesh.Trimesh:
    """One shape in its local frame from plain dimensions, meshed at min(panel_size, its thickness)."""
    shape.validate(dims)
    panel = effective_panel(panel_size, shape.thickness(dims))
    solid, final = shape.coarse(dims, panel)
    return finish(solid, panel, shape.name, final)


def box(size: Sequence[float], panel_size: float) -> trimesh.Trimesh:
    """A box of ``size`` (x, y, z) m standing on z = 0, centred on the z axis."""
    return _primitive(BOX, SimpleNamespace(size=size), panel_size)


def prism(sides: int, radius: float, height: float, panel_size: float) -> trimesh.Trimesh:
    """A right regular prism of circumradius ``radius`` (a vertex on +x), base on z = 0."""
    return _primitive(PRISM, SimpleNamespace(sides=sides, radius=radius, height=height), panel_size)


def cylinder(radius: float, height: float, panel_size: float) -> trimesh.Trimesh:
    """A circular cylinder (an equal-area regular prism, sides <= panel) standing on z = 0."""
    return _primitive(CYLINDER, SimpleNamespace(radius=radius, height=height), panel_size)


def gate(width: float, height: float, thickness: float, depth: float,
         panel_size: float) -> trimesh.Trimesh:
    """An arch: an opening ``width`` x ``height`` from the ground, framed by two posts and a lintel
    of ``thickness``, extending ``depth`` along x (the passage).  One closed solid."""
    return _primitive(GATE, SimpleNamespace(width=width, height=height, thickness=thickness, depth=depth),
                      panel_size)


def tunnel(size: Sequence[float], opening: Sequence[float], panel_size: float) -> trimesh.Trimesh:
    """A block ``size`` = (length along x, width, height) with a passage ``opening`` = (width, height)
    from the ground running through it along x."""
    return _primitive(TUNNEL, SimpleNamespace(size=size, opening=opening), panel_size)


def torus(major_radius: float, minor_radius: float, panel_size: float) -> trimesh.Trimesh:
    """A ring torus centred on the origin with its axis along +z (exact volume, edges <= panel)."""
    return _primitive(TORUS, SimpleNamespace(major_radius=major_radius, minor_radius=minor_radius,
                                             axis=(0.0, 0.0, 1.0)), panel_size)
