"""How many panels a scene will take, known before it is meshed, and the limits it must keep.

A building meshed at panel size h gets about :data:`PANELS_PER_AREA` x area / h^2
triangles (measured on every primitive shape at 0.1 to 0.02 m: 2.6 for a box,
3 to 3.5 for a gate, 4.7 to 4.9 for a cylinder or torus).  The area comes from
the shape's coarse solid at a coarse resolution, which costs microseconds
whatever the dimensions, so a millimetre panel on a 9 m box or a wall 1 µm
thick is refused before a single fine triangle exists.  :func:`check_budget`
refuses a scene whose estimate is over twice its limit (the estimate is within
a factor of two); :func:`check_panels` refuses the meshed scene over the limit.

The limits: :data:`MAX_MESH_PANELS` for the buildings' own meshes (clearance
and contacts: meshing 66 000 triangles takes ~6 s here), and
:data:`MAX_GUIDANCE_PANELS` for the grown bodies guidance solves for (its
set-up, flow.hierarchical, holds one coupling of half the panels at a time: measured
10 to 18 s and 1.1 to 1.5 GiB at 20 736 panels on this 2-core machine, so 25 000
stays within 30 s and 4 GiB: guidance.build.setup_estimate).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Sequence

from pgflow_cli.geometry.resolution import flow_panel_sizes
from pgflow_cli.geometry.shapes import grown, min_thickness, shape_of
from pgflow_cli.geometry.solid import GeometryError, effective_panel

if TYPE_CHECKING:
    from pgflow_cli.scenario.models import Scenario

PANELS_PER_AREA = 3.0
"""Triangles per (area / panel size^2): the middle of what the shapes measure (2.6 to 4.9)."""

ESTIMATE_SLACK = 2.0
"""Before meshing, a scene is refused when its estimate is over this times the limit."""

MAX_MESH_PANELS = 60_000
"""The buildings' meshes (``guidance.panel_size``), the whole scene."""

MAX_GUIDANCE_PANELS = 25_000
"""The grown bodies guidance solves for (at ``guidance.flow_panel_size``), the whole scene."""

_COARSE_PANEL_M = 1e6   # a panel larger than any building: the coarsest solid of each shape


def panel_key(scenario: Scenario, standoff_m: float) -> str:
    """The scenario key that sets the panel size of the buildings' meshes (0) or of the grown bodies (> 0)."""
    if standoff_m > 0 and scenario.guidance.flow_panel_size is not None:
        return "guidance.flow_panel_size"
    return "guidance.panel_size"


def panel_sizes(scenario: Scenario, standoff_m: float = 0.0) -> list[float]:
    """Each building's panel size, m: guidance.panel_size for the meshes, the grown bodies' own for ``standoff_m`` > 0."""
    if standoff_m > 0:
        return flow_panel_sizes(scenario, standoff_m,
                                lambda b, h: estimate(b, h, scenario.base_dir, standoff_m)[0])
    return [float(scenario.guidance.panel_size)] * len(scenario.buildings)


def estimate(building, panel_size: float, base_dir, standoff_m: float = 0.0) -> tuple[float, float]:
    """(about how many triangles, the effective panel size m) of one building grown by ``standoff_m``."""
    shape = shape_of(building)
    body = grown(building, standoff_m)
    thickness = min_thickness(body, base_dir) + shape.offset_thickness(standoff_m)
    panel = effective_panel(panel_size, thickness)
    solid, _ = shape.coarse(body, _COARSE_PANEL_M, base_dir)
    area = float(shape.offset(solid, standoff_m).area)
    return PANELS_PER_AREA * area / panel**2, panel


def _limit(standoff_m: float) -> tuple[int, str]:
    return (MAX_GUIDANCE_PANELS, "guidance") if standoff_m > 0 else (MAX_MESH_PANELS, "the buildings' meshes")


def check_budget(scenario: Scenario, standoff_m: float = 0.0) -> None:
    """Raise :class:`GeometryError` naming the largest building when the scene would be meshed far past its limit."""
    buildings = scenario.buildings
    if not buildings:
        return
    sizes = panel_sizes(scenario, standoff_m)
    estimates = [estimate(b, h, scenario.base_dir, standoff_m) for b, h in zip(buildings, sizes)]
    total = sum(count for count, _ in estimates)
    limit, what = _limit(standoff_m)
    if not total <= ESTIMATE_SLACK * limit:   # NaN and infinity fail too
        worst = max(range(len(buildings)), key=lambda i: estimates[i][0] if math.isfinite(estimates[i][0]) else math.inf)
        raise GeometryError(_over(buildings[worst], estimates[worst], sizes[worst], total, limit, what,
                                  panel_key(scenario, standoff_m)), [buildings[worst].name])


def check_panels(scenario: Scenario, counts: Sequence[int], names: Sequence[Sequence[str]],
                 standoff_m: float = 0.0) -> None:
    """Raise :class:`GeometryError` when the meshed scene (``counts`` triangles per solid) is over its limit."""
    limit, what = _limit(standoff_m)
    total = sum(counts)
    if total > limit:
        worst = max(range(len(counts)), key=lambda i: counts[i])
        key = panel_key(scenario, standoff_m)
        here = f" ({counts[worst]:,} of them on {' + '.join(map(repr, names[worst]))})" if len(counts) > 1 else ""
        raise GeometryError(f"{total:,} panels for {what}, over the limit of {limit:,}{here}: raise {key}",
                            list(names[worst]))


def _over(building, estimated: tuple[float, float], panel_size: float, total: float, limit: int, what: str,
          key: str) -> str:
    count, panel = estimated
    why = (f"its thinnest wall ({panel:.3g} m) sets the panel size: thicken it or" if panel < panel_size
           else f"at {panel:.3g} m panels:")
    about = f"about {total:,.0f}" if math.isfinite(total) else "too many"
    here = f" ({count:,.0f} of them here)" if count < total else ""
    return f"building {building.name!r}: {about} panels for {what}{here}, over the limit of {limit:,}; {why} raise {key}"
