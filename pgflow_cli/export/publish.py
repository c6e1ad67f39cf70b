"""The Foxglove channels of a flight, and the one publisher that fills them for a file and for a live view.

Every message is stamped with flight time: log time ``t * 1e9`` ns and the
same timestamp inside the message, so Foxglove's clock reads the CSV's ``t``.
All geometry is in the ``world`` frame, ENU metres (x east, y north, z up).

===============================  ==================  =====================================================
topic                            schema              what
===============================  ==================  =====================================================
``/scene``                       SceneUpdate         buildings (``buildings``), the grown bodies guidance
                                                     steers around (``grown``), the arena bounds (``arena``)
``/tf``                          FrameTransforms     world -> each drone's frame (named after the drone)
``/drones/NAME/pose``            PoseInFrame         the pose the loop used
``/drones/NAME/markers``         SceneUpdate         the drone (sphere of its radius), its command (arrow,
                                                     1 m per m/s), its goal, a ``NAME: state`` label
``/drones/NAME/path``            SceneUpdate         the path flown so far (every 0.1 s, sent every 0.25 s)
``/drones/NAME/metrics``         JSON                ``t``, ``state``, ``goal_index`` and :data:`METRIC_NAMES`
``/targets/NAME/pose``           PoseInFrame         a followed target (as its first follower's goal)
``/targets/NAME/markers``        SceneUpdate         the target as a sphere and a label
``/events``                      Log                 every event of events.csv (collisions error, alarms warning)
===============================  ==================  =====================================================
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from foxglove import Context
from foxglove.channel import Channel
from foxglove.channels import FrameTransformsChannel, LogChannel, PoseInFrameChannel, SceneUpdateChannel
from foxglove.messages import (ArrowPrimitive, Color, FrameTransform, FrameTransforms, LinePrimitive,
                               LinePrimitiveLineType, Log, LogLevel, Point3, Pose, PoseInFrame, Quaternion,
                               SceneEntity, SceneUpdate, SpherePrimitive, TextPrimitive, Timestamp,
                               TriangleListPrimitive, Vector3)

from pgflow_cli.export.metrics import METRIC_NAMES, arena_edges, arrow_rotation
from pgflow_cli.loop import STATE_NAMES, Event

FRAME = "world"
PATH_POINT_S = 0.1     # the path keeps a point this often (flight time)...
PATH_SEND_S = 0.25     # ...and is sent this often, so a long flight's path costs O(T^2 / 250) points, not O(T^2)
BUILDING_RGBA = (0.55, 0.55, 0.6, 0.85)
GROWN_RGBA = (0.9, 0.6, 0.2, 0.18)
ARENA_RGBA = (0.3, 0.3, 0.3, 1.0)
TARGET_RGBA = (0.85, 0.65, 0.13, 1.0)   # goldenrod, as in the figures
TARGET_RADIUS_M = 0.08
GOAL_RADIUS_M = 0.05
#: event kinds logged as errors (a prefix) and as warnings (a suffix or the whole kind); the rest are info
ERROR_KINDS = ("collision", "geofence_breach", "geofence_land", "mocap_lost", "aborted", "emergency",
               "guidance_invalid", "takeoff_failed")
WARNING_KINDS = ("_alarm", "_hold", "mocap_stale", "overrun", "stalled", "land_all", "landing_unguided")

#: the JSON Schema of a drone's metrics channel (numbers may be null: JSON has no infinity)
METRICS_SCHEMA = {
    "title": "pgflow.DroneMetrics", "type": "object",
    "properties": {"t": {"type": "number"}, "state": {"type": "string"}, "goal_index": {"type": "integer"},
                   **{name: {"type": ["number", "null"]} for name in METRIC_NAMES}},
}


def level_of(kind: str) -> LogLevel:
    """The Foxglove log level of an event kind."""
    if kind.startswith(ERROR_KINDS):
        return LogLevel.Error
    if kind.endswith(WARNING_KINDS):
        return LogLevel.Warning
    return LogLevel.Info


def stamp(t: float) -> int:
    """Flight time s -> log time ns."""
    return int(round(float(t) * 1e9))


def _time(t: float) -> Timestamp:
    ns = stamp(t)
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _color(rgba: Sequence[float]) -> Color:
    r, g, b, a = (float(v) for v in rgba)
    return Color(r=r, g=g, b=b, a=a)


def _point(p) -> Point3:
    return Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _pose(p, q=(0.0, 0.0, 0.0, 1.0)) -> Pose:
    return Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def _triangles(meshes: Sequence, rgba: Sequence[float]) -> list[TriangleListPrimitive]:
    """One triangle list per mesh (anything with ``vertices`` (v, 3) and ``faces`` (f, 3)), 3 points a triangle."""
    color = _color(rgba)
    out = []
    for mesh in meshes:
        corners = np.asarray(mesh.vertices, dtype=float)[np.asarray(mesh.faces, dtype=np.int64).ravel()]
        out.append(TriangleListPrimitive(pose=_pose((0, 0, 0)), points=[_point(p) for p in corners], color=color))
    return out


class FlightPublisher:
    """Publishes one flight of drones ``names`` into a Foxglove ``context`` (an MCAP file or a WebSocket server).

    ``radii`` (N,) m; ``colors`` an RGBA per drone; ``follow`` the target each
    drone follows (or None): a followed target is drawn where its first
    follower's goal is.  Call :meth:`scene` once, then :meth:`tick` for
    every tick in order and :meth:`events` as they happen.
    """

    def __init__(self, context: Context, names: Sequence[str], radii: Sequence[float],
                 colors: Mapping[str, Sequence[float]], follow: Sequence[str | None]):
        self.names = tuple(names)
        self.radii = np.asarray(radii, dtype=float)
        self.colors = {name: _color(colors[name]) for name in self.names}
        self.targets: dict[str, int] = {}
        for i, target in enumerate(follow):
            if target is not None:
                self.targets.setdefault(target, i)
        self.scene_channel = SceneUpdateChannel("/scene", context=context)
        self.tf = FrameTransformsChannel("/tf", context=context)
        self.event_channel = LogChannel("/events", context=context)
        self.poses = [PoseInFrameChannel(f"/drones/{n}/pose", context=context) for n in self.names]
        self.markers = [SceneUpdateChannel(f"/drones/{n}/markers", context=context) for n in self.names]
        self.paths = [SceneUpdateChannel(f"/drones/{n}/path", context=context) for n in self.names]
        self.metrics = [Channel(f"/drones/{n}/metrics", schema=METRICS_SCHEMA, context=context) for n in self.names]
        self.target_poses = {name: PoseInFrameChannel(f"/targets/{name}/pose", context=context)
                             for name in self.targets}
        self.target_markers = {name: SceneUpdateChannel(f"/targets/{name}/markers", context=context)
                               for name in self.targets}
        self._path: list[list[np.ndarray]] = [[] for _ in self.names]
        self._next_point_s = 0.0
        self._next_send_s = 0.0
        self._scene: SceneUpdate | None = None

    # ---------------------------------------------------------------- the scene

    def scene(self, buildings: Sequence, grown: Sequence, bounds: np.ndarray) -> None:
        """The static scene at t = 0: ``buildings`` and ``grown`` meshes (``vertices``, ``faces``), the arena box."""
        entities = [SceneEntity(timestamp=_time(0.0), frame_id=FRAME, id="buildings",
                                triangles=_triangles(buildings, BUILDING_RGBA)),
                    SceneEntity(timestamp=_time(0.0), frame_id=FRAME, id="grown",
                                triangles=_triangles(grown, GROWN_RGBA)),
                    SceneEntity(timestamp=_time(0.0), frame_id=FRAME, id="arena", lines=[LinePrimitive(
                        type=LinePrimitiveLineType.LineList, pose=_pose((0, 0, 0)), thickness=2.0,
                        scale_invariant=True, points=[_point(p) for p in arena_edges(bounds)],
                        color=_color(ARENA_RGBA))])]
        self._scene = SceneUpdate(entities=entities)
        self.scene_channel.log(self._scene, log_time=0)

    def resend_scene(self, t: float) -> None:
        """The scene again at flight time ``t`` (a live viewer that connected late has not seen it)."""
        if self._scene is not None:
            self.scene_channel.log(self._scene, log_time=stamp(t))

    # ----------------------------------------------------------------- ticks

    def tick(self, t: float, positions: np.ndarray, commands: np.ndarray, goals: np.ndarray, states: np.ndarray,
             goal_index: np.ndarray, metrics: Sequence[Mapping[str, float | None]]) -> None:
        """One tick at flight time ``t``: (N, 3) arrays, (N,) State codes and goals reached, a metrics dict per drone."""
        when, ns = _time(t), stamp(t)
        transforms = []
        for i, name in enumerate(self.names):
            p = positions[i]
            state = STATE_NAMES[int(states[i])]
            transforms.append(FrameTransform(timestamp=when, parent_frame_id=FRAME, child_frame_id=name,
                                             translation=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                             rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)))
            self.poses[i].log(PoseInFrame(timestamp=when, frame_id=FRAME, pose=_pose(p)), log_time=ns)
            self.markers[i].log(SceneUpdate(entities=[self._drone_entity(i, when, p, commands[i], goals[i], state)]),
                                log_time=ns)
            self.metrics[i].log({"t": float(t), "state": state, "goal_index": int(goal_index[i]), **metrics[i]},
                                log_time=ns)
        self.tf.log(FrameTransforms(transforms=transforms), log_time=ns)
        for target, i in self.targets.items():
            g = goals[i]
            self.target_poses[target].log(PoseInFrame(timestamp=when, frame_id=FRAME, pose=_pose(g)), log_time=ns)
            self.target_markers[target].log(SceneUpdate(entities=[SceneEntity(
                timestamp=when, frame_id=FRAME, id=target,
                spheres=[SpherePrimitive(pose=_pose(g), size=Vector3(x=2 * TARGET_RADIUS_M, y=2 * TARGET_RADIUS_M,
                                                                     z=2 * TARGET_RADIUS_M),
                                         color=_color(TARGET_RGBA))],
                texts=[TextPrimitive(pose=_pose(g + (0.0, 0.0, 2 * TARGET_RADIUS_M)), billboard=True, font_size=14.0,
                                     scale_invariant=True, color=_color(TARGET_RGBA), text=target)])]), log_time=ns)
        self._grow_paths(t, positions, when, ns)

    def _drone_entity(self, i: int, when: Timestamp, p: np.ndarray, command: np.ndarray, goal: np.ndarray,
                      state: str) -> SceneEntity:
        color, r = self.colors[self.names[i]], float(self.radii[i])
        speed = float(np.linalg.norm(command))
        arrows = [] if speed == 0.0 else [ArrowPrimitive(
            pose=_pose(p, arrow_rotation(command)), shaft_length=0.8 * speed, shaft_diameter=0.02,
            head_length=0.2 * speed, head_diameter=0.06, color=color)]
        return SceneEntity(
            timestamp=when, frame_id=FRAME, id=self.names[i], arrows=arrows,
            spheres=[SpherePrimitive(pose=_pose(p), size=Vector3(x=2 * r, y=2 * r, z=2 * r), color=color),
                     SpherePrimitive(pose=_pose(goal), size=Vector3(x=2 * GOAL_RADIUS_M, y=2 * GOAL_RADIUS_M,
                                                                    z=2 * GOAL_RADIUS_M), color=color)],
            texts=[TextPrimitive(pose=_pose(p + (0.0, 0.0, r + 0.1)), billboard=True, font_size=14.0,
                                 scale_invariant=True, color=color, text=f"{self.names[i]}: {state}")])

    def _grow_paths(self, t: float, positions: np.ndarray, when: Timestamp, ns: int) -> None:
        if t + 1e-9 >= self._next_point_s:
            self._next_point_s = t + PATH_POINT_S
            for i in range(len(self.names)):
                self._path[i].append(np.array(positions[i], dtype=float))
        if t + 1e-9 >= self._next_send_s:
            self._next_send_s = t + PATH_SEND_S
            self.send_paths(t, positions)

    def send_paths(self, t: float, positions: np.ndarray) -> None:
        """Every drone's path so far, ending at its position at ``t`` (also the last call of a flight)."""
        when, ns = _time(t), stamp(t)
        for i, name in enumerate(self.names):
            points = [*self._path[i], positions[i]]
            self.paths[i].log(SceneUpdate(entities=[SceneEntity(
                timestamp=when, frame_id=FRAME, id=f"{name}-path", lines=[LinePrimitive(
                    type=LinePrimitiveLineType.LineStrip, pose=_pose((0, 0, 0)), thickness=2.0, scale_invariant=True,
                    points=[_point(q) for q in points], color=self.colors[name])])]), log_time=ns)

    # ---------------------------------------------------------------- events

    def events(self, events: Sequence[Event]) -> None:
        for e in events:
            who = ",".join(e.drones)
            text = f"{e.kind}" + (f" [{who}]" if who else "") + (f": {e.detail}" if e.detail else "")
            self.event_channel.log(Log(timestamp=_time(e.t), level=level_of(e.kind), message=text, name=e.kind,
                                       file="events.csv", line=0), log_time=stamp(e.t))
