"""What a command shows while it works: set-up stages, animation frames, and the live view of a flight.

On a terminal these are rich spinners, bars and a live table on stderr; where
stderr is not a terminal (a pipe, a file, the tests) the set-up and the frames
show nothing, and a flight degrades to one plain line per event, so a log of
``pgflow fly 2>&1`` still says when the drones took off, reached their goals
and landed.  Stdout keeps only the plan and the report.
"""

from __future__ import annotations

import contextlib
from typing import Callable, Iterator, Sequence

#: The stage that can take half a minute the first time, and why.
GUIDANCE_STAGE = "building the guidance (the first run also compiles numba, ~30 s)"


def guidance_stage(scene) -> str:
    """The guidance stage's text for a checked scene: the panels it solves and the set-up's estimated cost."""
    from pgflow_cli.guidance.build import setup_estimate

    panels = scene.guidance_panels
    if not panels:
        return GUIDANCE_STAGE
    seconds, size = setup_estimate(panels, scene.guidance_bodies)
    return (f"building the guidance: {panels:,} panels, about {seconds:.0f} s and {size / 2**20:.0f} MiB "
            f"(the first run also compiles numba, ~30 s)")


@contextlib.contextmanager
def guidance_progress(console, scene) -> Iterator[Callable[[str, int, int], None] | None]:
    """The guidance stage on ``console`` (a terminal only): its estimate, then the set-up's stages with counts.

    Yields the ``progress`` callback for Guidance.from_scenario (None where
    ``console`` is not a terminal: nothing is shown).
    """
    if not console.is_terminal:
        yield None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    text = guidance_stage(scene)
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console, transient=True) as bar:
        task = bar.add_task(text, total=None)

        def update(stage: str, done: int, total: int) -> None:
            bar.update(task, description=f"{text}; {stage}", completed=done, total=total)

        yield update


#: Event kinds a plain view does not print one by one (a busy machine overruns many ticks; the summary counts them).
QUIET_KINDS = frozenset({"overrun"})


@contextlib.contextmanager
def stage(console, text: str) -> Iterator[None]:
    """A spinner saying ``text`` on ``console`` while the block runs (only on a terminal)."""
    if not console.is_terminal:
        yield
        return
    with console.status(text, spinner="dots"):
        yield


def frame_bar(console):
    """The bar of ``replay --animate``'s frames on ``console``, shown only on a terminal."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("animating {task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("frames"), TimeRemainingColumn(), console=console, transient=True,
                    disable=not console.is_terminal)


def event_line(event) -> str:
    """One event as a line: ``[  3.25 s] red: goal reached: goal 1/2``."""
    label = {"takeoff": "take-off", "takeoff_failed": "take-off failed"}.get(event.kind, event.kind.replace("_", " "))
    who = ", ".join(event.drones) or "loop"
    return f"[{event.t:7.2f} s] {who}: {label}" + (f": {event.detail}" if event.detail else "")


class FlightView:
    """The live view of ``pgflow fly`` on ``console`` (stderr): a rich Live table, or plain event lines.

    Give :meth:`event` and :meth:`status` to :func:`pgflow_cli.fly.run_fly` as its ``on_event`` and
    ``on_status``; use the view as a context around the flight.
    """

    def __init__(self, console, title: str, names: Sequence[str], goals_total: Sequence[int], duration_s: float):
        self.console = console
        self.title, self.names, self.goals_total = title, tuple(names), tuple(goals_total)
        self.duration_s = float(duration_s)
        self.overruns = 0
        self.live = None
        if console.is_terminal:
            from rich.live import Live

            self.live = Live(console=console, auto_refresh=False, transient=True)

    def __enter__(self) -> "FlightView":
        if self.live is not None:
            self.live.start()
        return self

    def __exit__(self, *exc) -> None:
        if self.live is not None:
            self.live.stop()

    def event(self, event) -> None:
        """Print ``event`` (above the live table on a terminal) as it happens."""
        if event.kind in QUIET_KINDS:
            self.overruns += 1
            return
        if self.live is not None:
            self.live.console.print(event_line(event), highlight=False, markup=False)
        else:
            self.console.print(event_line(event), highlight=False, markup=False, soft_wrap=True)

    def status(self, status) -> None:
        """Redraw the table from a :class:`pgflow_cli.fly.FlyStatus` (a terminal only; a few times a second)."""
        if self.live is not None:
            self.live.update(self.table(status), refresh=True)

    def table(self, status):
        """The live table: per drone its state, goals, distance to goal and mocap age and rate."""
        import math

        from rich.table import Table

        from pgflow_cli.loop import STATE_NAMES

        table = Table(title=f"fly {self.title}: {status.t:5.1f} / {self.duration_s:g} s, {self.overruns} overruns",
                      title_justify="left")
        for column, justify in (("drone", "left"), ("state", "left"), ("goals", "right"), ("to goal m", "right"),
                                ("mocap age ms", "right"), ("mocap Hz", "right")):
            table.add_column(column, justify=justify)
        for i, name in enumerate(self.names):
            age_ms = status.mocap_age_s[i] * 1e3
            goals = f"{status.goal_index[i]}/{self.goals_total[i]}" if self.goals_total[i] else "-"
            age = f"{age_ms:.0f}" if math.isfinite(age_ms) else "lost"
            table.add_row(name, STATE_NAMES[int(status.states[i])], goals, f"{status.to_goal_m[i]:.2f}", age,
                          f"{status.mocap_rate_hz[i]:.0f}")
        return table
