"""Drawings of a scene: a top view (x-y) and a side view (x-z), ENU metres.

``draw_scene`` draws into axes the caller owns, so ``check --plot`` and the
replay plots share one picture of the buildings, the arena and the missions;
``save_scene`` makes a PNG of it.  Matplotlib is used through its object API
(``Figure``), never pyplot, so no global backend state is touched.
"""

from __future__ import annotations

from itertools import cycle
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Sequence

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from pgflow_cli.geometry import BuildingMesh
    from pgflow_cli.scenario import Scenario

BUILDING_FACE = "0.78"     # light grey fill, so the panel edges stay visible
BUILDING_EDGE = "0.45"
PANEL_EDGE_WIDTH = 0.15    # thin: a 2000-panel city should still read as solids
TARGET_COLOR = "goldenrod"
FALLBACK_COLORS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple",
                   "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")


def drone_colors(names: Iterable[str]) -> dict[str, str]:
    """A colour per drone: its own name if that is a colour (the paper's red, blue, green), else a palette."""
    from matplotlib.colors import is_color_like

    palette = cycle(FALLBACK_COLORS)
    return {name: name if is_color_like(name) else next(palette) for name in names}


def draw_scene(ax_top: Axes, ax_side: Axes, meshes: Sequence[BuildingMesh],
               scenario: Scenario | None = None) -> dict[str, str]:
    """Draw the buildings' panels projected on x-y (``ax_top``) and x-z (``ax_side``).

    With a scenario, also the arena bounds, each drone's start (circle), goals
    (numbered crosses, joined in order) or the target it follows, and the targets
    (stars, with a waypoint path dashed).  Returns the drone colours used, so that
    a caller drawing trajectories on top can match them.
    """
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Rectangle

    from pgflow_cli.scenario import WaypointTarget

    for mesh in meshes:
        triangles = mesh.mesh.triangles  # (n, 3, 3) world ENU
        for ax, columns in ((ax_top, [0, 1]), (ax_side, [0, 2])):
            ax.add_collection(PolyCollection(triangles[:, :, columns], facecolors=BUILDING_FACE,
                                             edgecolors=BUILDING_EDGE, linewidths=PANEL_EDGE_WIDTH))
    colors: dict[str, str] = {}
    if scenario is not None:
        (x0, y0, z0), (x1, y1, z1) = scenario.arena.bounds
        for ax, (a0, b0, a1, b1) in ((ax_top, (x0, y0, x1, y1)), (ax_side, (x0, z0, x1, z1))):
            ax.add_patch(Rectangle((a0, b0), a1 - a0, b1 - b0, fill=False, linestyle="--", color="0.3"))
        colors = drone_colors(drone.name for drone in scenario.drones)
        targets = {target.name: target for target in scenario.targets}
        for target in scenario.targets:
            path = target.points if isinstance(target, WaypointTarget) else (target.start,)
            for ax, (a, b) in ((ax_top, (0, 1)), (ax_side, (0, 2))):
                ax.plot([p[a] for p in path], [p[b] for p in path], "--*", color=TARGET_COLOR,
                        markersize=12, label=f"target {target.name}" if ax is ax_top else None)
        for drone in scenario.drones:
            color = colors[drone.name]
            if drone.goals:
                route = (drone.start, *drone.goals)
            else:
                followed = targets.get(drone.follow)
                route = (drone.start, followed.points[0] if isinstance(followed, WaypointTarget) else followed.start)
            for ax, (a, b) in ((ax_top, (0, 1)), (ax_side, (0, 2))):
                ax.plot([p[a] for p in route], [p[b] for p in route], ":", color=color, linewidth=1)
                ax.plot(drone.start[a], drone.start[b], "o", color=color, markersize=7,
                        label=drone.name if ax is ax_top else None)
                for k, goal in enumerate(drone.goals or ()):
                    ax.plot(goal[a], goal[b], "x", color=color, markersize=8, markeredgewidth=2)
                    ax.annotate(str(k + 1), (goal[a], goal[b]), textcoords="offset points",
                                xytext=(4, 4), color=color, fontsize=8)
    for ax, (xlabel, ylabel) in ((ax_top, ("x east [m]", "y north [m]")), (ax_side, ("x east [m]", "z up [m]"))):
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_aspect("equal")
        ax.autoscale_view()
        ax.grid(True, linewidth=0.3)
    ax_top.set_title("top view")
    ax_side.set_title("side view (from the south)")
    if scenario is not None:
        ax_top.legend(loc="upper right", fontsize=8)
    return colors


def save_scene(path: str | Path, meshes: Sequence[BuildingMesh], scenario: Scenario | None = None,
               *, dpi: int = 120) -> Path:
    """Write a PNG with the top and side views of the scene; returns the path written."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(12, 6), layout="constrained")
    ax_top, ax_side = figure.subplots(1, 2)
    draw_scene(ax_top, ax_side, meshes, scenario)
    if scenario is not None:
        figure.suptitle(scenario.name)
    path = Path(path)
    figure.savefig(path, dpi=dpi)
    return path
