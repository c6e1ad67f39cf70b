"""The figures: views that show openings, paths that all show, closest approaches, a legend that keys the markers.

Small synthetic scenes and logs, drawn with the Agg canvas; pixels are read back
where the claim is about what a reader sees.
"""

from datetime import datetime, timezone

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg

from pgflow_cli.geometry import scene_meshes
from pgflow_cli.logs import mesh_records, read_log, start_log
from pgflow_cli.loop import State, TickRecord
from pgflow_cli.missions import MissionConfig
from pgflow_cli.plots import (BUILDING_ALPHA, FlightAnimation, add_legend, draw_scene, flight_figure, path_widths,
                              scene_figure)
from pgflow_cli.scenario import Scenario
from pgflow_cli.views import SOUTH, TOP, closest_approaches, scene_views, view_along

RATE = 40.0
ARENA = {"bounds": [[-3, -3, 0], [3, 3, 3]]}


def scenario(buildings=(), drones=None, tmp_path="."):
    drones = drones or [{"name": "red", "start": [-2, 0, 1], "goals": [[2, 0, 1]]}]
    return Scenario.model_validate({"name": "plottest", "arena": ARENA, "buildings": list(buildings),
                                    "drones": drones, "base_dir": tmp_path,
                                    "guidance": {"panel_size": 0.25}})


def gate(yaw_deg=0.0, center=(0, 0, 0)):
    return {"name": "gate", "shape": "gate", "width": 1.4, "height": 1.6, "thickness": 0.3, "depth": 0.4,
            "center": list(center), "yaw_deg": yaw_deg}


def flight_log(tmp_path, scene, positions):
    """A log folder of the closed-form ``positions`` (T, N, 3), flown at 40 Hz, everyone flying."""
    meshes = mesh_records(scene_meshes(scene)) if scene.buildings else ()
    writer = start_log(tmp_path / "logs", scene, meshes=meshes, mission=MissionConfig(), seed=0,
                       source="sim", command_line="test", now=datetime(2026, 1, 1, tzinfo=timezone.utc))
    n = positions.shape[1]
    with writer:
        for k, p in enumerate(positions):
            writer.write_tick(TickRecord(k, k / RATE, p, np.zeros((n, 3)), np.zeros(n), np.zeros((n, 3)),
                                         p, np.zeros(n, dtype=int), np.full(n, State.FLYING, dtype=np.int8),
                                         0.0, 0.0, 0.0))
    return read_log(writer.folder), meshes


def pixels(figure):
    """(h, w, 3) uint8 of the figure as drawn (row 0 at the top)."""
    canvas = FigureCanvasAgg(figure)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].astype(int)


def pixel_at(image, ax, xy):
    x, y = ax.transData.transform(xy)
    return image[image.shape[0] - 1 - int(round(y)), int(round(x))]


# ----------------------------------------------------------------------- item 1: views that show openings

def test_no_opening_keeps_the_top_and_south_views():
    assert scene_views(scenario()) == [TOP, SOUTH]
    assert scene_views(None) == [TOP, SOUTH]
    assert SOUTH.title == "side view (from the south)" and SOUTH.labels == ("x east [m]", "z up [m]")


def test_a_gate_turned_90_degrees_is_seen_along_y_and_from_the_east():
    top, side, through = scene_views(scenario([gate(yaw_deg=90)]))
    assert top == TOP
    assert abs(through.direction[1]) == pytest.approx(1.0) and through.title.startswith("through gate")
    assert through.labels == ("x east [m]", "z up [m]")
    assert abs(side.direction[0]) == pytest.approx(1.0) and side.title == "side view (from the east)"
    # unturned, the passage runs along x: seen through from the east, across from the south
    _, side, through = scene_views(scenario([gate(yaw_deg=0)]))
    assert side == SOUTH and through.direction == pytest.approx((-1.0, 0.0, 0.0))
    assert through.title == "through gate (from the east)" and through.labels == ("y north [m]", "z up [m]")


def test_passages_along_x_and_y_share_the_side_views():
    tunnel = {"name": "tunnel", "shape": "tunnel", "size": [2, 1.6, 1.4], "opening": [1, 1], "center": [0, -2, 0],
              "yaw_deg": 90}
    views = scene_views(scenario([gate(), tunnel, {**gate(yaw_deg=180, center=(2, 2, 0)), "name": "back"}]))
    # the tunnel runs along y: the view from the south looks through it; the gates (yaw 0 and 180) share one view
    assert [view.title for view in views] == ["top view", "through tunnel (from the south)",
                                              "through gate, back (from the east)"]


def test_a_torus_is_seen_along_its_axis_and_a_vertical_one_from_the_top():
    def ring(axis, yaw_deg=0.0):
        return {"name": "ring", "shape": "torus", "major_radius": 0.6, "minor_radius": 0.15,
                "center": [0, 0, 1.5], "axis": axis, "yaw_deg": yaw_deg}

    through = scene_views(scenario([ring([1, 0, 0], yaw_deg=30)]))[2]
    expected = (np.cos(np.radians(30)), np.sin(np.radians(30)), 0.0)
    assert abs(np.dot(through.direction, expected)) == pytest.approx(1.0)
    assert scene_views(scenario([ring([0, 0, 1])])) == [TOP, SOUTH]     # the top view already looks through it
    with pytest.raises(ValueError, match="vertical"):
        view_along((0, 0, 1))


def test_views_face_the_viewer():
    for view in scene_views(scenario([gate(yaw_deg=30)])):
        assert np.cross(view.right, view.up) == pytest.approx(-np.asarray(view.direction))


def test_the_opening_of_a_gate_is_a_hole_in_the_view_through_it(tmp_path):
    scene = scenario([gate()], tmp_path=tmp_path)
    views = scene_views(scene)
    figure, axes = scene_figure(views)
    draw_scene(axes, views, scene_meshes(scene), scene)
    image = pixels(figure)
    through, side = axes[2], axes[1]
    white = np.array([255, 255, 255])
    post = pixel_at(image, through, (0.85, 0.8))       # y = 0.85: inside a 0.3 m post
    hole = pixel_at(image, through, (0.25, 0.8))       # y = 0.25: inside the 1.4 m wide opening
    assert np.all(hole == white) and np.all(post < 250)
    # the solid is one even translucent layer: where two walls overlap (a post and the far post's inner face)
    # it looks as where one does (the lintel), and it is see-through
    assert np.all(pixel_at(image, side, (0.05, 0.8)) == pixel_at(image, side, (0.05, 1.75)))
    assert all(patch.get_alpha() == BUILDING_ALPHA < 0.5 for ax in axes for patch in ax.patches
               if patch.get_linestyle() == "-")
    # the opening is outlined in every view, in the top view too where the lintel covers it
    assert all(len([line for line in ax.lines if line.get_color() == "teal"]) == 6 for ax in axes)


# ----------------------------------------------------------------------- item 2: coinciding paths, closest pass

def crossing(ticks=161):
    """red along x at 1 m height, blue along y at 1.5 m, both 1 m/s: at t = 2 s both are over the origin."""
    t = np.arange(ticks) / RATE
    red = np.stack([-2 + t, np.zeros_like(t), np.ones_like(t)], axis=1)
    blue = np.stack([np.zeros_like(t), -2 + t, np.full_like(t, 1.5)], axis=1)
    return np.stack([red, blue], axis=1)


def two_drones():
    return [{"name": "red", "start": [-2, 0, 1], "goals": [[2, 0, 1]]},
            {"name": "blue", "start": [0, -2, 1.5], "goals": [[0, 2, 1.5]]}]


def test_closest_approach_is_the_analytic_closest_point(tmp_path):
    positions = crossing()
    [approach] = closest_approaches(positions, limit=3)
    assert (approach.first, approach.second, approach.tick) == (0, 1, 80)
    assert approach.distance_m == pytest.approx(0.5, abs=1e-12)
    assert approach.midpoint == pytest.approx([0.0, 0.0, 1.25], abs=1e-12)
    flight, meshes = flight_log(tmp_path, scenario(drones=two_drones(), tmp_path=tmp_path), positions)
    figure = flight_figure(flight, meshes, scenario(drones=two_drones(), tmp_path=tmp_path))
    top, side = figure.axes[:2]
    for ax, expected in ((top, (0.0, 0.0)), (side, (0.0, 1.25))):
        [marker] = [line for line in ax.lines if line.get_gid() == "closest-approach"]
        assert np.ravel(marker.get_xydata()) == pytest.approx(expected, abs=1e-9)
        assert "0.50 m" in [text.get_text() for text in ax.texts]


def test_coinciding_paths_all_show(tmp_path):
    t = np.arange(121) / RATE
    line = np.stack([-2 + t, np.zeros_like(t), np.ones_like(t)], axis=1)
    drones = [{"name": "red", "start": [-2, 0, 1], "goals": [[1, 0, 1]]},
              {"name": "blue", "start": [-2, 0, 1], "goals": [[1, 0, 1]]}]
    scene = scenario(drones=drones, tmp_path=tmp_path)
    flight, meshes = flight_log(tmp_path, scene, np.stack([line, line], axis=1))
    figure = flight_figure(flight, meshes, scene)
    top = figure.axes[0]
    red, blue = (next(l for l in top.lines if l.get_gid() == f"path {name}") for name in ("red", "blue"))
    assert red.get_linewidth() > blue.get_linewidth() and red.get_zorder() < blue.get_zorder()
    image = pixels(figure)
    x0, y0 = top.transData.transform((-1.5, 0.0))
    x1, _ = top.transData.transform((0.5, 0.0))
    row = image.shape[0] - 1 - int(round(y0))
    band = image[row - 6:row + 7, int(x0):int(x1)].reshape(-1, 3)   # around the shared path, off the markers
    reds = np.sum((band[:, 0] > 200) & (band[:, 1] < 90) & (band[:, 2] < 90))
    blues = np.sum((band[:, 2] > 200) & (band[:, 0] < 90) & (band[:, 1] < 90))
    assert reds > 100 and blues > 100        # the first drone shows on both sides of the second


def test_path_widths_fall_in_draw_order():
    assert path_widths(1) == pytest.approx([2.4])
    widths = path_widths(4)
    assert np.all(np.diff(widths) < 0) and widths[-1] >= 1.0


# ----------------------------------------------------------------------- item 3: legend, goal labels, clock

def legend_texts(figure):
    return [text.get_text() for legend in figure.legends for text in legend.get_texts()]


def test_the_legend_keys_every_marker(tmp_path):
    scene = scenario([gate(center=(0, 1.5, 0))], drones=two_drones(), tmp_path=tmp_path)
    flight, meshes = flight_log(tmp_path, scene, crossing(41))
    texts = legend_texts(flight_figure(flight, meshes, scene))
    for key in ("red", "blue", "start", "goal (numbered in order)", "landing / end of log",
                "closest approach (centres, m)", "opening", "arena bounds"):
        assert key in texts
    views = scene_views(scene)
    figure, axes = scene_figure(views)
    add_legend(figure, draw_scene(axes, views, meshes, scene), scene, buildings=True)       # check --plot
    assert "start" in legend_texts(figure) and "landing / end of log" not in legend_texts(figure)
    texts = legend_texts(FlightAnimation(flight, meshes, scene).figure)
    assert "drone now (with its trail)" in texts and "closest approach (centres, m)" not in texts


def test_goal_labels_at_one_point_merge_per_drone_and_stack_across_drones(tmp_path):
    drones = [{"name": "red", "start": [-2, 0, 1], "goals": [[2, 0, 1], [0, 2, 1], [2, 0, 1]]},
              {"name": "blue", "start": [0, -2, 1], "goals": [[2, 0, 1]]}]
    scene = scenario(drones=drones, tmp_path=tmp_path)
    views = scene_views(scene)
    figure, axes = scene_figure(views)
    draw_scene(axes, views, (), scene)
    top = axes[0]
    at_goal = [text for text in top.texts if text.get_gid() == "goal-label" and tuple(text.xy) == (2.0, 0.0)]
    assert sorted((text.get_text(), text.get_color()) for text in at_goal) == [("1", "blue"), ("1, 3", "red")]
    renderer = FigureCanvasAgg(figure).get_renderer()
    first, second = (text.get_window_extent(renderer) for text in at_goal)
    assert not first.overlaps(second)


def test_the_clock_of_the_animation_sits_off_the_views(tmp_path):
    scene = scenario(drones=two_drones(), tmp_path=tmp_path)
    flight, meshes = flight_log(tmp_path, scene, crossing(41))
    animation = FlightAnimation(flight, meshes, scene)
    frame = animation.render(20)
    assert frame.ndim == 3 and animation.clock.get_text() == "t = 0.5 s"
    renderer = animation.canvas.get_renderer()
    clock = animation.clock.get_window_extent(renderer)
    for ax in animation.figure.axes:
        assert not clock.overlaps(ax.bbox)                # not on the arena line, nor anywhere in a view
    low, high = animation.figure.axes[0].transAxes.inverted().transform(clock.get_points())
    assert low[1] > 1.0 or high[0] < 0.0                  # in the top view's axes coords: above or left of it


def test_a_log_without_ticks_still_plots(tmp_path):
    scene = scenario(drones=two_drones(), tmp_path=tmp_path)
    flight, meshes = flight_log(tmp_path, scene, np.zeros((0, 2, 3)))
    figure = flight_figure(flight, meshes, scene)
    assert not [line for ax in figure.axes for line in ax.lines if line.get_gid() == "closest-approach"]
    pixels(figure)
