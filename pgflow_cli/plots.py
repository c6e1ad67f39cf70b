"""Figures of a scene and of a flight: a top view (x-y) and a side view (x-z), ENU metres.

``draw_scene`` draws into axes the caller owns, so ``check --plot`` and the
flight figures share one picture of the buildings, the arena and the missions;
``save_scene`` makes a PNG of it.  ``plot_flight`` draws a logged flight's
paths over that picture and ``animate_flight`` animates it (GIF or MP4), from
a log folder alone.  Matplotlib is used through its object API (``Figure``),
never pyplot, so no global backend state is touched.
"""

from __future__ import annotations

from itertools import cycle
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Sequence

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from pgflow_cli.geometry import BuildingMesh
    from pgflow_cli.logs import FlightLog, MeshRecord
    from pgflow_cli.scenario.models import Scenario

BUILDING_FACE = "0.78"     # light grey fill, so the panel edges stay visible
BUILDING_EDGE = "0.45"
PANEL_EDGE_WIDTH = 0.15    # thin: a 2000-panel city should still read as solids
TARGET_COLOR = "goldenrod"
FALLBACK_COLORS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple",
                   "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")
ANIMATION_FPS = 10           # frames per second of flight shown, and played
ANIMATION_MAX_FRAMES = 300   # longer flights are sampled more sparsely (a GIF stays a few MB)
ANIMATION_DPI = 80
PLOT_DPI = 120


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

    from pgflow_cli.scenario.models import WaypointTarget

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
               *, dpi: int = PLOT_DPI) -> Path:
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


def _flight_figure(flight: FlightLog, meshes: Sequence[MeshRecord], scenario: Scenario | None, dpi: int):
    """The scene figure a flight is drawn on, titled, with a colour per drone."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(12, 6), layout="constrained", dpi=dpi)
    ax_top, ax_side = figure.subplots(1, 2)
    colors = draw_scene(ax_top, ax_side, meshes, scenario) or drone_colors(flight.setup.names)
    figure.suptitle(_title(flight, scenario))
    return figure, ax_top, ax_side, colors


def plot_flight(flight: FlightLog, meshes: Sequence[MeshRecord], scenario: Scenario | None,
                path: str | Path) -> Path:
    """Top and side view of the flown paths over the buildings (the paper's figure style); PNG."""
    figure, ax_top, ax_side, colors = _flight_figure(flight, meshes, scenario, PLOT_DPI)
    p = flight.positions
    for i, name in enumerate(flight.setup.names):
        for ax, (a, b) in ((ax_top, (0, 1)), (ax_side, (0, 2))):
            ax.plot(p[:, i, a], p[:, i, b], "-", color=colors[name], linewidth=1.6)
            ax.plot(p[-1:, i, a], p[-1:, i, b], "s", color=colors[name], markersize=5)
        if flight.setup.follow[i] is not None:
            ax_top.plot(flight.goals[:, i, 0], flight.goals[:, i, 1], ":", color=TARGET_COLOR, linewidth=1)
            ax_side.plot(flight.goals[:, i, 0], flight.goals[:, i, 2], ":", color=TARGET_COLOR, linewidth=1)
    for ax in (ax_top, ax_side):
        ax.autoscale_view()
    path = Path(path)
    figure.savefig(path)
    return path


def _title(flight: FlightLog, scenario: Scenario | None) -> str:
    name = scenario.name if scenario is not None else flight.folder.name
    t_end = float(flight.t[-1]) if len(flight.t) else 0.0
    return f"{name}: {flight.setup.source} log, {t_end:.1f} s"


def animate_flight(flight: FlightLog, meshes: Sequence[MeshRecord], scenario: Scenario | None,
                   path: str | Path) -> Path:
    """An animation of the flight: GIF (always) or MP4 (needs ffmpeg); raises ValueError otherwise.

    The scene is drawn once and each frame only redraws the drones (blitting),
    so a minute of flight takes seconds, not minutes.
    """
    import shutil

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"{path}: the animation must be a .gif or an .mp4 file")
    ffmpeg = shutil.which("ffmpeg") if suffix == ".mp4" else None
    if suffix == ".mp4" and ffmpeg is None:
        raise ValueError(f"{path}: MP4 needs ffmpeg, which is not installed; write a .gif instead")
    if len(flight.t) == 0:
        raise ValueError(f"{flight.folder}: the log has no complete tick to animate")

    figure, ax_top, ax_side, colors = _flight_figure(flight, meshes, scenario, ANIMATION_DPI)
    canvas = FigureCanvasAgg(figure)
    stride = max(1, round(flight.setup.rate_hz / ANIMATION_FPS))
    frames = np.arange(0, len(flight.t), stride)
    if len(frames) > ANIMATION_MAX_FRAMES:
        frames = np.linspace(0, len(flight.t) - 1, ANIMATION_MAX_FRAMES).round().astype(int)
    p = flight.positions
    moving = []
    for name in flight.setup.names:
        for ax in (ax_top, ax_side):
            trail, = ax.plot([], [], "-", color=colors[name], linewidth=1.4, animated=True)
            head, = ax.plot([], [], "o", color=colors[name], markersize=7, markeredgecolor="black", animated=True)
            moving.append((trail, head))
    clock = ax_top.text(0.02, 0.97, "", transform=ax_top.transAxes, va="top", animated=True)
    canvas.draw()
    figure.set_layout_engine("none")          # the layout is settled: frames must not move the axes
    background = canvas.copy_from_bbox(figure.bbox)

    def render(k: int) -> np.ndarray:
        canvas.restore_region(background)
        for index, (trail, head) in enumerate(moving):
            i, (a, b) = index // 2, ((0, 1), (0, 2))[index % 2]
            trail.set_data(p[:k + 1, i, a], p[:k + 1, i, b])
            head.set_data(p[k:k + 1, i, a], p[k:k + 1, i, b])
            figure.draw_artist(trail)
            figure.draw_artist(head)
        clock.set_text(f"t = {flight.t[k]:.1f} s")
        figure.draw_artist(clock)
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()

    if suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(render(k)) for k in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / ANIMATION_FPS), loop=0)
        return path
    import subprocess

    height, width = render(0).shape[:2]
    command = [ffmpeg, "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{height}",
               "-r", str(ANIMATION_FPS), "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2",
               "-pix_fmt", "yuv420p", str(path)]
    with subprocess.Popen(command, stdin=subprocess.PIPE) as encoder:
        for k in frames:
            encoder.stdin.write(render(k).tobytes())
        encoder.stdin.close()
        if encoder.wait() != 0:
            raise ValueError(f"{path}: ffmpeg failed (exit {encoder.returncode})")
    return path
