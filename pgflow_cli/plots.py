"""Figures of a scene and of a flight: a top view, a side view and a view through each opening, ENU metres.

``draw_scene`` draws into axes the caller owns, one per view of
:func:`pgflow_cli.views.scene_views`, so ``check --plot`` and the flight
figures share one picture of the buildings (translucent, outlined, openings
dashed), the arena and the missions; ``save_scene`` makes a PNG of it.
``plot_flight`` draws a logged flight's paths over that picture, marks where
drones pass closest, and ``animate_flight`` animates it (GIF or MP4), from a
log folder alone.  Matplotlib is used through its object API (``Figure``),
never pyplot, so no global backend state is touched.
"""

from __future__ import annotations

from itertools import cycle
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable, Sequence

import numpy as np

from pgflow_cli.views import View, closest_approaches, front_faces, opening_outlines, outline_edges, outline_hull, \
    scene_views

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from pgflow_cli.geometry import BuildingMesh
    from pgflow_cli.logs import FlightLog, MeshRecord
    from pgflow_cli.scenario.models import Scenario

BUILDING_FACE = "0.45"     # one translucent layer of the faces seen: paths behind a building stay visible
BUILDING_ALPHA = 0.28
BUILDING_EDGE = "0.2"      # the silhouette and sharp creases, not every panel: a city still reads as solids
BUILDING_EDGE_WIDTH = 0.7
OPENING_COLOR = "teal"
OPENING_STYLE = (0, (4, 2))
ARENA_COLOR = "0.3"
KEY_COLOR = "0.25"         # the legend's markers stand for every drone's
TARGET_COLOR = "goldenrod"
FALLBACK_COLORS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple",
                   "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")
PATH_WIDTHS = (3.6, 1.2)   # first drone widest and lowest, last thinnest on top: coinciding paths all show
PATH_ALPHA = 0.85
APPROACH_MARKS = 3         # the closest pairs marked on a flight
GOAL_MERGE_M = 0.2         # goals nearer than this on screen share one label position
LABEL_STEP_PT = 9          # labels sharing a position stack this far apart
ANIMATION_FPS = 10           # frames per second of flight shown, and played
ANIMATION_MAX_FRAMES = 300   # longer flights are sampled more sparsely (a GIF stays a few MB)
ANIMATION_DPI = 80
ANIMATION_SUFFIXES = (".gif", ".mp4")   # GIF by Pillow, MP4 by ffmpeg
PLOT_DPI = 120


def drone_colors(names: Iterable[str]) -> dict[str, str]:
    """A colour per drone: its own name if that is a colour (the paper's red, blue, green), else a palette."""
    from matplotlib.colors import is_color_like

    palette = cycle(FALLBACK_COLORS)
    return {name: name if is_color_like(name) else next(palette) for name in names}


def path_widths(count: int) -> np.ndarray:
    """(count,) line widths, pt, in draw order: from :data:`PATH_WIDTHS` widest down to thinnest."""
    if count == 1:
        return np.array([sum(PATH_WIDTHS) / 2])
    return np.linspace(*PATH_WIDTHS, count)


def _draw_buildings(ax: Axes, view: View, meshes: Sequence) -> None:
    from matplotlib.collections import LineCollection
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath

    for mesh in meshes:
        triangles = view.project(mesh.mesh.triangles[front_faces(mesh.mesh, view)])   # (n, 3, 2)
        if len(triangles) == 0:
            continue
        # one path of all the faces seen, all wound the same way: filled non-zero, that is their union, so the
        # solid is one even translucent layer (no seams, no darker overlaps) with its holes left open
        codes = np.tile([MplPath.MOVETO, MplPath.LINETO, MplPath.LINETO, MplPath.CLOSEPOLY], len(triangles))
        vertices = np.concatenate([triangles, triangles[:, :1]], axis=1).reshape(-1, 2)
        ax.add_patch(PathPatch(MplPath(vertices, codes), facecolor=BUILDING_FACE, alpha=BUILDING_ALPHA,
                               linewidth=0, zorder=1))
        ax.add_collection(LineCollection(view.project(outline_edges(mesh.mesh, view)), colors=BUILDING_EDGE,
                                         linewidths=BUILDING_EDGE_WIDTH, zorder=1.1))


def _label_goals(ax: Axes, view: View, scenario: Scenario, colors: dict[str, str]) -> None:
    """Number each drone's goals; numbers of one drone at one spot merge ("1, 3"), other drones' stack above."""
    spots: list[tuple[np.ndarray, dict[str, list[int]]]] = []
    for drone in scenario.drones:
        for k, goal in enumerate(drone.goals or ()):
            xy = view.project(goal)
            spot = next((s for s in spots if np.hypot(*(s[0] - xy)) <= GOAL_MERGE_M), None)
            if spot is None:
                spot = (xy, {})
                spots.append(spot)
            spot[1].setdefault(drone.name, []).append(k + 1)
    for xy, numbers in spots:
        for row, (name, ks) in enumerate(numbers.items()):
            ax.annotate(", ".join(map(str, ks)), tuple(xy), textcoords="offset points",
                        xytext=(5, 4 + LABEL_STEP_PT * row), color=colors[name], fontsize=8, gid="goal-label",
                        bbox={"boxstyle": "square,pad=0.05", "facecolor": "white", "edgecolor": "none",
                              "alpha": 0.7})


def draw_scene(axes: Sequence[Axes], views: Sequence[View], meshes: Sequence[BuildingMesh],
               scenario: Scenario | None = None) -> dict[str, str]:
    """Draw the buildings (translucent, outlined) and the openings (dashed) in each of ``views`` on its axes.

    With a scenario, also the arena bounds, each drone's start (circle), goals
    (numbered crosses, joined in order) or the target it follows, and the targets
    (stars, with a waypoint path dashed).  Returns the drone colours used, so that
    a caller drawing trajectories on top can match them.
    """
    from matplotlib.patches import Polygon

    colors: dict[str, str] = {}
    if scenario is not None:
        colors = drone_colors(drone.name for drone in scenario.drones)
        bounds = np.asarray(scenario.arena.bounds, dtype=float)
        corners = np.array([[bounds[i, 0], bounds[j, 1], bounds[k, 2]]
                            for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    for ax, view in zip(axes, views):
        _draw_buildings(ax, view, meshes)
        for line in opening_outlines(scenario):
            ax.plot(*view.project(line).T, color=OPENING_COLOR, linestyle=OPENING_STYLE, linewidth=1.0, zorder=1.2)
        if scenario is not None:
            ax.add_patch(Polygon(outline_hull(view.project(corners)), closed=True, fill=False, linestyle="--",
                                 color=ARENA_COLOR, zorder=1))
            _draw_missions(ax, view, scenario, colors)
        ax.set_xlabel(view.labels[0])
        ax.set_ylabel(view.labels[1])
        ax.set_title(view.title)
        ax.set_aspect("equal")
        ax.autoscale_view()
        ax.grid(True, linewidth=0.3)
    return colors


def _draw_missions(ax: Axes, view: View, scenario: Scenario, colors: dict[str, str]) -> None:
    from pgflow_cli.scenario.models import WaypointMotion, motion

    targets = {target.name: motion(target) for target in scenario.targets}
    for moves in targets.values():
        path = view.project(moves.points if isinstance(moves, WaypointMotion) else (moves.start,))
        ax.plot(path[:, 0], path[:, 1], "--*", color=TARGET_COLOR, markersize=12, zorder=2.5)
    for drone in scenario.drones:
        color = colors[drone.name]
        if drone.goals:
            route = (drone.start, *drone.goals)
        else:
            followed = targets.get(drone.follow)
            route = (drone.start, followed.points[0] if isinstance(followed, WaypointMotion) else followed.start)
        route = view.project(route)
        ax.plot(route[:, 0], route[:, 1], ":", color=color, linewidth=1, zorder=2.5)
        ax.plot(*route[0], "o", color=color, markersize=7, zorder=3.5, gid="start")
        if drone.goals:
            ax.plot(route[1:, 0], route[1:, 1], "x", linestyle="none", color=color, markersize=8,
                    markeredgewidth=2, zorder=3.5, gid="goal")
    _label_goals(ax, view, scenario, colors)


def add_legend(figure: Figure, colors: dict[str, str], scenario: Scenario | None, *, buildings: bool,
               keys: Sequence[str] = ()) -> None:
    """The key below the views: the drones' colours, then what each marker and line stands for.

    ``keys`` adds the flight's own markers: "landing" (the last logged position),
    "approach" (the closest approaches) and "now" (the animated drone).
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Line2D([], [], color=color, linewidth=2.5, label=name) for name, color in colors.items()]
    if scenario is not None and scenario.targets:
        handles.append(Line2D([], [], color=TARGET_COLOR, linestyle="--", marker="*", markersize=10,
                              label="target (its path)"))
    markers = {"start": ("o", "start"), "goal": ("x", "goal (numbered in order)"),
               "landing": ("s", "landing / end of log")}
    shown = (("start", "goal") if scenario is not None else ()) + tuple(k for k in keys if k in markers)
    handles += [Line2D([], [], linestyle="none", marker=markers[k][0], color=KEY_COLOR, markersize=7,
                       markeredgewidth=2, label=markers[k][1]) for k in shown]
    if "now" in keys:
        handles.append(Line2D([], [], linestyle="none", marker="o", color=KEY_COLOR, markeredgecolor="black",
                              markersize=7, label="drone now (with its trail)"))
    if "approach" in keys and len(colors) > 1:
        handles.append(Line2D([], [], linestyle="none", marker="D", markerfacecolor="white", markeredgecolor="black",
                              label="closest approach (centres, m)"))
    if buildings:
        handles.append(Patch(facecolor=BUILDING_FACE, alpha=BUILDING_ALPHA + 0.2, edgecolor=BUILDING_EDGE,
                             label="building (see-through)"))
    if opening_outlines(scenario):
        handles.append(Line2D([], [], color=OPENING_COLOR, linestyle=OPENING_STYLE, label="opening"))
    if scenario is not None:
        handles.append(Line2D([], [], color=ARENA_COLOR, linestyle="--", label="arena bounds"))
    figure.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 6), fontsize=8,
                  frameon=False)


def scene_figure(views: Sequence[View], dpi: int = PLOT_DPI) -> tuple[Figure, list[Axes]]:
    """An empty figure with one axes per view: the first (the top view) on the left, the others stacked right."""
    from matplotlib.figure import Figure

    size = (12, 6) if len(views) <= 2 else (13, 8.5)
    figure = Figure(figsize=size, layout="constrained", dpi=dpi)
    names = [str(k) for k in range(len(views))]
    mosaic = [[names[0], name] for name in names[1:]] or [[names[0]]]
    axes = figure.subplot_mosaic(mosaic)
    return figure, [axes[name] for name in names]


def save_scene(path: str | Path, meshes: Sequence[BuildingMesh], scenario: Scenario | None = None,
               *, dpi: int = PLOT_DPI) -> Path:
    """Write a PNG with the views of the scene (top, side, through each opening); returns the path written."""
    views = scene_views(scenario)
    figure, axes = scene_figure(views, dpi)
    colors = draw_scene(axes, views, meshes, scenario)
    add_legend(figure, colors, scenario, buildings=bool(meshes))
    if scenario is not None:
        figure.suptitle(scenario.name)
    path = Path(path)
    figure.savefig(path, dpi=dpi)
    return path


def _flight_figure(flight: FlightLog, meshes: Sequence[MeshRecord], scenario: Scenario | None, dpi: int,
                   keys: Sequence[str]):
    """The scene figure a flight is drawn on, titled, with a legend (the flight's ``keys`` too), a colour per drone."""
    views = scene_views(scenario)
    figure, axes = scene_figure(views, dpi)
    colors = draw_scene(axes, views, meshes, scenario) or drone_colors(flight.setup.names)
    add_legend(figure, colors, scenario, buildings=bool(meshes), keys=keys)
    figure.suptitle(_title(flight, scenario))
    return figure, axes, views, colors


def flight_figure(flight: FlightLog, meshes: Sequence[MeshRecord], scenario: Scenario | None) -> Figure:
    """The figure of :func:`plot_flight`: the flown paths over the scene, the closest approaches marked."""
    figure, axes, views, colors = _flight_figure(flight, meshes, scenario, PLOT_DPI, ("landing", "approach"))
    p = flight.positions
    names = flight.setup.names
    for i, (name, width) in enumerate(zip(names, path_widths(len(names)))):
        for ax, view in zip(axes, views):
            xy = view.project(p[:, i])
            ax.plot(xy[:, 0], xy[:, 1], "-", color=colors[name], linewidth=width, alpha=PATH_ALPHA,
                    solid_capstyle="round", zorder=2 + i / len(names), gid=f"path {name}")
            ax.plot(xy[-1:, 0], xy[-1:, 1], "s", color=colors[name], markersize=5, markeredgecolor="black",
                    markeredgewidth=0.5, zorder=3.5)
            if flight.setup.follow[i] is not None:
                goals = view.project(flight.goals[:, i])
                ax.plot(goals[:, 0], goals[:, 1], ":", color=TARGET_COLOR, linewidth=1, zorder=2)
    approaches = closest_approaches(p, APPROACH_MARKS)
    for approach in approaches:
        pair = f"{names[approach.first]}-{names[approach.second]} " if len(approaches) > 1 else ""
        ends = p[approach.tick, [approach.first, approach.second]]
        for ax, view in zip(axes, views):
            segment, mid = view.project(ends), view.project(approach.midpoint)
            ax.plot(segment[:, 0], segment[:, 1], "-", color="black", linewidth=0.8, zorder=4)
            ax.plot(*mid, "D", markerfacecolor="white", markeredgecolor="black", markersize=6, zorder=4.5,
                    gid="closest-approach")
            ax.annotate(f"{pair}{approach.distance_m:.2f} m", tuple(mid), textcoords="offset points",
                        xytext=(6, -12), fontsize=8, zorder=4.5,
                        bbox={"boxstyle": "round,pad=0.15", "facecolor": "white", "edgecolor": "0.5", "alpha": 0.8})
    for ax in axes:
        ax.autoscale_view()
    return figure


def plot_flight(flight: FlightLog, meshes: Sequence[MeshRecord], scenario: Scenario | None,
                path: str | Path) -> Path:
    """The flown paths over the buildings in every view (the paper's figure style); PNG."""
    path = Path(path)
    flight_figure(flight, meshes, scenario).savefig(path)
    return path


def _title(flight: FlightLog, scenario: Scenario | None) -> str:
    name = scenario.name if scenario is not None else flight.folder.name
    t_end = float(flight.t[-1]) if len(flight.t) else 0.0
    return f"{name}: {flight.setup.source} log, {t_end:.1f} s"


class FlightAnimation:
    """The frames of an animated flight: the scene drawn once, each frame redraws only the drones (blitting)."""

    def __init__(self, flight: FlightLog, meshes: Sequence[MeshRecord], scenario: Scenario | None,
                 dpi: int = ANIMATION_DPI):
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        self.flight = flight
        self.figure, axes, views, colors = _flight_figure(flight, meshes, scenario, dpi, ("now",))
        self.canvas = FigureCanvasAgg(self.figure)
        stride = max(1, round(flight.setup.rate_hz / ANIMATION_FPS))
        self.frames = np.arange(0, len(flight.t), stride)
        if len(self.frames) > ANIMATION_MAX_FRAMES:
            self.frames = np.linspace(0, len(flight.t) - 1, ANIMATION_MAX_FRAMES).round().astype(int)
        self.moving = []             # (drone index, view, trail, head)
        names = flight.setup.names
        for i, (name, width) in enumerate(zip(names, path_widths(len(names)))):
            for ax, view in zip(axes, views):
                trail, = ax.plot([], [], "-", color=colors[name], linewidth=width * 0.8, alpha=PATH_ALPHA,
                                 solid_capstyle="round", animated=True)
                head, = ax.plot([], [], "o", color=colors[name], markersize=7, markeredgecolor="black", animated=True)
                self.moving.append((i, view, trail, head))
        # in the figure's top left corner, above the views' titles: never on an axes or the arena's line
        self.clock = self.figure.text(0.01, 0.995, "", ha="left", va="top", fontsize=11, animated=True, gid="clock")
        self.canvas.draw()
        self.figure.set_layout_engine("none")          # the layout is settled: frames must not move the axes
        self.background = self.canvas.copy_from_bbox(self.figure.bbox)

    def render(self, k: int) -> np.ndarray:
        """(h, w, 3) uint8 RGB image of the flight at tick ``k``."""
        self.canvas.restore_region(self.background)
        p = self.flight.positions
        for i, view, trail, head in self.moving:
            trail.set_data(*view.project(p[:k + 1, i]).T)
            head.set_data(*view.project(p[k:k + 1, i]).T)
            self.figure.draw_artist(trail)
            self.figure.draw_artist(head)
        self.clock.set_text(f"t = {self.flight.t[k]:.1f} s")
        self.figure.draw_artist(self.clock)
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()


def animate_flight(flight: FlightLog, meshes: Sequence[MeshRecord], scenario: Scenario | None,
                   path: str | Path, on_frame: Callable[[int, int], None] | None = None) -> Path:
    """An animation of the flight: GIF (always) or MP4 (needs ffmpeg); raises ValueError otherwise.

    The scene is drawn once and each frame only redraws the drones (blitting),
    so a minute of flight takes seconds, not minutes.  ``on_frame`` is called
    with (frames done, frames in all) after each frame (a progress bar).
    """
    import shutil

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in ANIMATION_SUFFIXES:
        raise ValueError(f"{path}: the animation must be a .gif or an .mp4 file")
    ffmpeg = shutil.which("ffmpeg") if suffix == ".mp4" else None
    if suffix == ".mp4" and ffmpeg is None:
        raise ValueError(f"{path}: MP4 needs ffmpeg, which is not installed; write a .gif instead")
    if len(flight.t) == 0:
        raise ValueError(f"{flight.folder}: the log has no complete tick to animate")

    animation = FlightAnimation(flight, meshes, scenario)
    frames = animation.frames

    def render(k: int) -> np.ndarray:
        image = animation.render(k)
        if on_frame is not None:
            on_frame(int(np.searchsorted(frames, k)) + 1, len(frames))
        return image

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
