"""The panel size of the grown bodies guidance solves for: ``guidance.flow_panel_size: auto`` (or a number).

The grown bodies are thicker and rounder than the buildings, so their panel
size follows their own geometry, not the clearance mesh's ``panel_size``: each
grown body gets :data:`FEATURE_PANELS` panels across its smallest feature
(:func:`feature_length`: the thinnest wall, the narrowest opening, the
tightest curvature radius), at most :data:`MAX_AUTO_PANEL_M`; a scene
estimated over :data:`AUTO_PANELS` panels is coarsened as a whole towards that
budget, but never past the larger of :data:`MAX_AUTO_PANEL_M` and the
buildings' own ``panel_size`` (the old default: a scene is never solved
coarser than before) nor past a body's thinnest wall (a wall of thickness t
at panel size h gives cond(A) ~ h/t). What this costs in command direction against
solves at half these sizes is measured in tests/test_flow_resolution.py and
stated in the README.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pgflow_cli.geometry.shapes import grown, min_thickness, shape_of

if TYPE_CHECKING:
    from pgflow_cli.scenario.models import Scenario

#: Panels across a grown body's smallest feature (its thinnest wall, narrowest opening or tightest radius).
FEATURE_PANELS = 2.0

#: The coarsest automatic panel, m: the faces of large grown blocks keep a few panels per metre.
MAX_AUTO_PANEL_M = 0.2

#: The automatic sizes are coarsened together until the scene's estimate is at most this many panels.
AUTO_PANELS = 2200


def feature_length(building, standoff_m: float, base_dir) -> float:
    """The smallest feature of ``building`` grown by ``standoff_m``, m: thinnest wall, opening, curvature radius."""
    shape = shape_of(building)
    body = grown(building, standoff_m)
    lengths = [min_thickness(body, base_dir) + shape.offset_thickness(standoff_m)]
    if shape.name == "cylinder":
        lengths.append(body.radius)
    elif shape.name == "gate":
        lengths += [body.width, body.height]
    elif shape.name == "tunnel":
        lengths += list(body.opening)
    elif shape.name == "torus":
        lengths += [body.minor_radius, 2.0 * (body.major_radius - body.minor_radius)]   # tube radius, hole width
    return float(min(lengths))


def auto_panel_sizes(scenario: Scenario, standoff_m: float, estimate) -> list[float]:
    """Each building's automatic grown-body panel size, m (``estimate(building, panel)`` -> panels, for the budget)."""
    sizes = [min(MAX_AUTO_PANEL_M, feature_length(b, standoff_m, scenario.base_dir) / FEATURE_PANELS)
             for b in scenario.buildings]
    total = sum(estimate(b, h) for b, h in zip(scenario.buildings, sizes))
    if total > AUTO_PANELS:
        scale = math.sqrt(total / AUTO_PANELS)        # panels go as 1 / h^2
        # never coarser than the old default (the buildings' panel_size) or the automatic cap: a budget bought
        # with 0.5 m panels on the ten-box bench scene cost a p99 of 49.6 degrees in command direction
        coarsest = max(MAX_AUTO_PANEL_M, scenario.guidance.panel_size)
        sizes = [max(h, min(h * scale, coarsest)) for h in sizes]
    return sizes


def flow_panel_sizes(scenario: Scenario, standoff_m: float, estimate) -> list[float]:
    """Each building's panel size for the bodies grown by ``standoff_m`` > 0, m (see :func:`auto_panel_sizes`).

    guidance.flow_panel_size: ``auto`` chooses them, a number is every body's,
    null is the buildings' own guidance.panel_size.
    """
    guidance = scenario.guidance
    if guidance.flow_panel_size == "auto":
        return auto_panel_sizes(scenario, standoff_m, estimate)
    return [float(guidance.flow_panel_size or guidance.panel_size)] * len(scenario.buildings)
