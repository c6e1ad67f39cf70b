"""No progress: the ``stalled`` events of a flight (issue 12's liveness), for sim and fly alike.

:class:`StallWatch` is a :class:`~pgflow_cli.loop.SafetyMonitor` that acts on
no drone: it only records when a flying drone has stopped getting closer to
its goal, so a deadlock shows in the log, the report and the live view
instead of as a flight that merely runs out of time.  It is wired once, in
:func:`pgflow_cli.run.scenario_loop`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from pgflow_cli.loop import LOOP_TIME_SLACK, Event, SafetyResponse, State, TickView

#: a drone this much closer to its goal than it has been since its last progress is making progress, m
STALL_PROGRESS_M = 0.01


class StallWatch:
    """No progress: a flying drone whose distance to its current goal has not shrunk for ``stall_s`` (events only).

    Progress is getting :data:`STALL_PROGRESS_M` closer than the closest the
    drone has been to this goal since it last made progress, so hovering
    jitter is not progress. The event ``stalled`` is recorded once per stall
    (the drone, its distance to the goal); it is armed again by progress, a
    new goal or any state but flying (holding, hovering, landing, following).
    """

    def __init__(self, names: Sequence[str], stall_s: float):
        self.names = tuple(names)
        self.stall_s = float(stall_s)
        n = len(self.names)
        self._closest = np.full(n, np.inf)             # m, to the current goal, since the last progress
        self._since = np.zeros(n)                      # s, loop time of the last progress
        self._goals = np.full((n, 3), np.nan)
        self._reported = np.zeros(n, dtype=bool)
        self._no_action = np.zeros(n, dtype=np.int8)
        self._no_action.flags.writeable = False

    def check(self, view: TickView) -> SafetyResponse:
        distance = np.linalg.norm(view.positions - view.goals, axis=1)
        flying = np.asarray(view.states) == State.FLYING
        fresh = ~flying | np.any(view.goals != self._goals, axis=1) | (distance < self._closest - STALL_PROGRESS_M)
        self._closest[fresh], self._since[fresh], self._reported[fresh] = distance[fresh], view.t, False
        self._goals = np.array(view.goals, dtype=float)
        stalled = flying & ~self._reported & (view.t - self._since >= self.stall_s - LOOP_TIME_SLACK)
        if not np.count_nonzero(stalled):
            return SafetyResponse(self._no_action)
        self._reported |= stalled
        events = tuple(Event(view.t, view.tick, "stalled", (self.names[i],),
                             f"{distance[i]:.2f} m from its goal, no closer by {STALL_PROGRESS_M:g} m for "
                             f"{self.stall_s:g} s") for i in np.flatnonzero(stalled))
        return SafetyResponse(self._no_action, events)
