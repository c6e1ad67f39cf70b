"""The live view: a Foxglove WebSocket server on 127.0.0.1 streaming a flight while it runs (``--view``).

:class:`LiveView` is a flight recorder of :mod:`pgflow_cli.loop` (it takes
every tick and every event) that never makes the loop wait: ``write_tick``
and ``write_events`` only append to a bounded queue and wake a daemon
thread, which builds the messages of :mod:`pgflow_cli.export.publish`
(the same channels as an MCAP file) and hands them to the SDK's server,
whose own threads do the sending.  When the viewer falls behind, the
oldest ticks are dropped (counted in :attr:`LiveView.dropped`), never
the events.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import replace
from typing import Callable, Sequence

import foxglove
import numpy as np

from pgflow_cli.export.mcap import drone_rgba
from pgflow_cli.export.metrics import events_by_tick, flight_metrics
from pgflow_cli.export.publish import FlightPublisher
from pgflow_cli.loop import Event, TickRecord

log = logging.getLogger(__name__)

HOST = "127.0.0.1"        # the view is for this computer only: never another interface
DEFAULT_PORT = 8765       # Foxglove's default WebSocket port
QUEUE_TICKS = 400         # 10 s at 40 Hz: more than a viewer thread that keeps up ever holds


class _Subscriptions:
    """The server's listener: notes that a client subscribed (to anything, and to the scene)."""

    def __init__(self):
        self.any = threading.Event()
        self.scene = threading.Event()

    def on_subscribe(self, client, channel) -> None:
        self.any.set()
        if channel.topic == "/scene":
            self.scene.set()


class LiveView:
    """Stream a flight of the drones ``names`` to Foxglove on ``127.0.0.1:port`` (0: a free port).

    ``radii`` (N,) m, ``follow`` the target each drone follows (or None),
    ``buildings`` and ``grown`` meshes (``vertices``, ``faces``), ``bounds``
    (2, 3) the arena.  Use as a context manager (or :meth:`start` /
    :meth:`close`); :attr:`port` is the bound port once started.
    """

    def __init__(self, names: Sequence[str], radii: Sequence[float], follow: Sequence[str | None],
                 buildings: Sequence, grown: Sequence, bounds: np.ndarray, *, port: int = DEFAULT_PORT,
                 name: str = "pgflow"):
        self.names = tuple(names)
        self.radii, self.follow = np.asarray(radii, dtype=float), tuple(follow)
        self.buildings, self.grown = tuple(buildings), tuple(grown)
        self.bounds = np.asarray(bounds, dtype=float)
        self.requested_port, self.name = int(port), name
        self.port: int | None = None
        self.dropped = 0            # ticks the viewer thread never got to
        self.sent = 0               # ticks published
        self._ticks: deque[TickRecord] = deque(maxlen=QUEUE_TICKS)
        self._events: deque[Event] = deque()
        self._wake = threading.Event()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._server = None
        self.subscriptions = _Subscriptions()

    @classmethod
    def from_scenario(cls, scenario, buildings: Sequence, grown: Sequence, *, port: int = DEFAULT_PORT) -> "LiveView":
        """The view of a scenario's flight; ``buildings`` and ``grown`` are trimeshes (or MeshRecords)."""
        return cls([d.name for d in scenario.drones], [d.radius for d in scenario.drones],
                   [d.follow for d in scenario.drones], buildings, grown, scenario.arena.bounds, port=port,
                   name=f"pgflow {scenario.name}")

    # --------------------------------------------------------------- lifecycle

    def start(self) -> "LiveView":
        """Start the server (raises ``OSError``-like errors from the SDK when the port is taken) and the thread."""
        # kept for the view's life: a context that is collected takes its channels off the server
        self._context = context = foxglove.Context()
        self._publisher = FlightPublisher(context, self.names, self.radii, drone_rgba(self.names), self.follow)
        self._clearance = _clearance([_trimesh(m) for m in self.buildings]) if self.buildings else None
        self._server = foxglove.start_server(name=self.name, host=HOST, port=self.requested_port, context=context,
                                             server_listener=self.subscriptions)
        self.port = self._server.port
        self._publisher.scene(self.buildings, self.grown, self.bounds)
        self._thread = threading.Thread(target=self._run, name="pgflow-live-view", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Publish what is queued, stop the thread and the server."""
        self._stop = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._server is not None:
            self._server.stop()
            self._server = None

    def __enter__(self) -> "LiveView":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def pending(self) -> tuple[int, int]:
        """(ticks, events) queued and not yet published."""
        return len(self._ticks), len(self._events)

    @property
    def url(self) -> str:
        return f"ws://{HOST}:{self.port}"

    # ------------------------------------------------- the recorder (loop thread)

    def write_tick(self, record: TickRecord) -> None:
        """Queue a tick; never blocks (a full queue drops its oldest tick)."""
        if len(self._ticks) == QUEUE_TICKS:
            self.dropped += 1
        # the pose source's arrays are copied (a source may reuse them); the loop makes the others anew each tick
        self._ticks.append(replace(record, positions=record.positions.copy(), velocities=record.velocities.copy(),
                                   ages=np.array(record.ages, dtype=float)))
        self._wake.set()

    def write_events(self, events: Sequence[Event]) -> None:
        if events:
            self._events.extend(events)
            self._wake.set()

    # ------------------------------------------------------ the viewer thread

    def _run(self) -> None:
        try:
            while True:
                self._wake.wait()
                self._wake.clear()
                self._drain()
                if self._stop:
                    self._drain()
                    return
        except Exception:
            log.exception("the live view failed; the flight goes on without it")

    def _drain(self) -> None:
        publisher = self._publisher
        while self._events or self._ticks:
            if self.subscriptions.scene.is_set():
                self.subscriptions.scene.clear()
                publisher.resend_scene(self._ticks[0].t if self._ticks else 0.0)
            while self._events:
                publisher.events([self._events.popleft()])
            if not self._ticks:
                break
            record = self._ticks.popleft()
            metrics = flight_metrics(record.positions[None], record.velocities[None], record.commands[None],
                                     record.goals[None], np.asarray(record.ages, dtype=float)[None], self._clearance)
            publisher.tick(record.t, record.positions, record.commands, record.goals, record.states,
                           record.goal_index, [metrics.row(0, i) for i in range(len(self.names))])
            self.sent += 1
            time.sleep(0)   # hands the GIL over at once to a loop thread waiting for it, not after 5 ms


def _clearance(meshes: Sequence) -> Callable[[np.ndarray], np.ndarray]:
    """Exact clearance (m,) of points (m, 3) to ``meshes``: the compiled kernel where there is one (a few drones
    a tick cost it about 40 us, numpy 1 ms), else :class:`~pgflow_cli.geometry.ClearanceField` itself."""
    from pgflow_cli.flow.jit import compiled_kernels
    from pgflow_cli.geometry import ClearanceField

    field = ClearanceField(meshes)
    kernels = compiled_kernels()
    if kernels is None or field.kernel_arrays is None:
        return field
    arrays = field.kernel_arrays
    return lambda points: kernels.signed_distance(np.ascontiguousarray(points, dtype=float), *arrays)[0]


def _trimesh(mesh):
    """A trimesh of a mesh given as a trimesh or as anything with ``vertices`` and ``faces`` (a log's MeshRecord)."""
    import trimesh

    return mesh if isinstance(mesh, trimesh.Trimesh) else trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)


def play(view: LiveView, flight, events: Sequence[Event], *, speed: float = 1.0) -> None:
    """Stream a logged flight (:class:`~pgflow_cli.logs.FlightLog`) through ``view`` at ``speed`` times real time."""
    from pgflow_cli.loop import WallClock

    clock = WallClock()
    before, after = events_by_tick(events, flight.tick.tolist())
    start = clock.now()
    for k, t in enumerate(flight.t):
        clock.sleep_until(start + (float(t) - float(flight.t[0])) / speed)
        view.write_events(before[k])
        view.write_tick(TickRecord(int(flight.tick[k]), float(t), flight.positions[k], flight.velocities[k], flight.ages[k],
                                   flight.commands[k], flight.goals[k], flight.goal_index[k], flight.states[k],
                                   0.0, 0.0, 0.0))
    view.write_events(after)


def wait_for_client(view: LiveView, timeout_s: float | None = None) -> bool:
    """Wait until a viewer subscribes to a channel of ``view`` (or ``timeout_s`` passes); True if one did."""
    return view.subscriptions.any.wait(timeout_s)
