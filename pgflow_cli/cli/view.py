"""``--view``: the live Foxglove view of sim, fly and replay, as the commands open it and say where it is."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator, Sequence

from pgflow_cli.cli.errors import fail

#: Foxglove's default WebSocket port
VIEW_PORT = 8765
#: the help of the two options, shared by the three commands
VIEW_HELP = "stream the flight live to Foxglove on 127.0.0.1 (the viz extra)"
VIEW_PORT_HELP = "the live view's WebSocket port on 127.0.0.1 (0: any free port)"


def check_view(view: bool) -> None:
    """Refuse ``--view`` before any work when the viz extra is missing: one line, exit 2."""
    if view:
        from pgflow_cli.export import viz_missing

        if (missing := viz_missing()) is not None:
            fail(f"--view: the live view {missing}")


@contextmanager
def live_view(console, names: Sequence[str], radii, follow, buildings, grown, bounds, port: int,
              title: str) -> Iterator:
    """A started :class:`~pgflow_cli.export.live.LiveView` whose address is printed; a port it cannot bind exits 2."""
    from pgflow_cli.export.live import LiveView

    view = LiveView(names, radii, follow, buildings, grown, bounds, port=port, name=title)
    try:
        view.start()
    except (RuntimeError, OSError) as exc:
        view.close()
        fail(f"--view-port {port}: cannot serve the live view on 127.0.0.1: {exc}")
    console.print(f"live view: {view.url} (Foxglove: Open connection, Foxglove WebSocket)", highlight=False,
                  soft_wrap=True)
    try:
        yield view
    finally:
        view.close()
        if view.dropped:
            console.print(f"live view: {view.dropped} of {view.dropped + view.sent} ticks not sent "
                          f"(the viewer fell behind)", highlight=False)


def grown_meshes(scene) -> list:
    """The grown bodies of a loaded scene as trimeshes: the ones guidance was built with (cached), no second meshing."""
    from pgflow_cli.geometry import scene_meshes
    from pgflow_cli.scenario import standoff

    return [m.mesh for m in scene_meshes(scene.scenario, standoff(scene.scenario))] if scene.meshes else []
