"""Contacts: collisions and geofence breaches, for the loop (per tick) and the report (all ticks at once).

:func:`contacts` flags drone-drone and drone-building collisions, ground
contacts and arena breaches of positions (..., N, 3); :class:`ContactMonitor`
is the loop's safety monitor that records them as events when they begin,
skipping the ticks that surely have none.  All positions are ENU metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from pgflow_cli.geometry.clearance import inside_box
from pgflow_cli.loop import Event, SafetyResponse, State, TickView

if TYPE_CHECKING:
    from pgflow_cli.geometry import ClearanceFn

# State code as a plain int for the per-tick array compares (an IntEnum member lookup costs more than they do)
_LANDED = int(State.LANDED)


@dataclass(frozen=True)
class Contacts:
    """Contact flags for positions (..., N, 3): collisions and geofence breaches."""

    separation: np.ndarray   # (..., N, N) m, centre distance (inf on the diagonal)
    clearance: np.ndarray    # (..., N) m to the nearest building surface (inf without buildings)
    pair: np.ndarray         # (..., N, N) bool, closer than the sum of the radii
    building: np.ndarray     # (..., N) bool, closer than the radius to a building
    ground: np.ndarray       # (..., N) bool, below z = 0
    outside: np.ndarray      # (..., N) bool, outside the arena bounds


def _pairs(positions: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre distances (..., N, N) m (inf on the diagonal) of ``positions`` (..., N, 3), and the pairs closer
    than the sum of their ``radii`` (N,) m."""
    n = positions.shape[-2]
    offset = positions[..., :, None, :] - positions[..., None, :, :]
    # np.linalg.norm's own arithmetic (sqrt of add.reduce of squares) without its overhead
    separation = np.sqrt(np.add.reduce(offset * offset, axis=-1))
    diagonal = np.arange(n)
    separation[..., diagonal, diagonal] = np.inf
    return separation, separation < radii[:, None] + radii[None, :]


def contacts(positions: np.ndarray, radii: np.ndarray, bounds: np.ndarray,
             clearance: ClearanceFn | None, landed: np.ndarray | None = None) -> Contacts:
    """Collision and geofence flags of ``positions`` (..., N, 3) for drones of ``radii`` (N,) m.

    ``bounds`` (2, 3) is the arena box; ``clearance`` maps points (m, 3) to
    their distance (m,) to the nearest building (negative inside), or is None
    for a scene without buildings; ``landed`` (..., N) marks drones on the
    ground, which cannot hit it or leave the arena through its floor (their
    measured z may dip below 0 by the mocap noise).  The same function serves
    the loop (one tick) and the report (all ticks at once), so they always agree.
    """
    positions = np.asarray(positions, dtype=float)
    radii = np.asarray(radii, dtype=float)
    separation, pair = _pairs(positions, radii)
    if clearance is None:
        gap = np.full(positions.shape[:-1], np.inf)
        building = np.zeros(positions.shape[:-1], dtype=bool)   # nothing is closer than an infinite gap
    else:
        gap = np.asarray(clearance(positions.reshape(-1, 3)), dtype=float).reshape(positions.shape[:-1])
        building = gap < radii
    bounds = np.asarray(bounds, dtype=float)
    low = positions < bounds[0]
    ground = positions[..., 2] < 0.0
    if landed is not None:
        airborne = ~np.asarray(landed, dtype=bool)
        low[..., 2] &= airborne
        ground &= airborne
    outside = np.logical_or.reduce(low | (positions > bounds[1]), axis=-1)   # np.any, without its overhead
    return Contacts(separation, gap, pair, building, ground, outside)


class ContactMonitor:
    """Records collisions and geofence breaches as events when they begin (no response).

    Event kinds: ``collision_drone`` (two drones closer than the sum of their
    radii), ``collision_building`` (closer than the radius to a building),
    ``collision_ground`` (below z = 0), ``geofence_breach`` (outside the arena).

    Flags come from :func:`contacts`, so the log's events agree with the
    report.  With ``clearance_bound`` (points (m, 3) -> a cheap lower bound
    (m,) of the clearance, m), ticks that surely have no contact skip it:

    * at a tick with no contact, each drone gets a *room*: how far it may
      move before it could come within its radius of a building (the bound,
      or the exact clearance where the bound is too low, less the radius), of
      another drone (half the spare separation, as both may move) or of the
      arena's walls and ceiling, and of z = 0 unless it is landed, less
      :data:`CLEARANCE_BOUND_SLACK_M` for rounding;
    * a later tick with the same states where every drone has moved less
      than its room since has no contact either (a distance changes no
      faster than the points move): nothing is computed.

    ``clearance`` must return the clearance, or a lower bound of it where it
    is at least the radius (as :class:`pgflow_cli.geometry.NearClearance` does).
    Without ``clearance_bound`` and with buildings, every tick runs
    :func:`contacts` in full.
    """

    def __init__(self, names: Sequence[str], radii: np.ndarray, bounds: np.ndarray,
                 clearance: ClearanceFn | None, clearance_bound: ClearanceFn | None = None):
        self.names = tuple(names)
        self.radii = np.asarray(radii, dtype=float)
        self.bounds = np.asarray(bounds, dtype=float)
        self.clearance = clearance
        self.clearance_bound = clearance_bound
        n = len(self.names)
        self._skips = clearance is None or clearance_bound is not None
        self._building_floor = self.radii + CLEARANCE_BOUND_SLACK_M               # (N,) m
        self._pair_floor = self.radii[:, None] + self.radii[None, :] + CLEARANCE_BOUND_SLACK_M   # (N, N) m
        # inside this box (2, 3) nothing is outside the arena or below the ground
        self._inner = self.bounds.copy()
        self._inner[0, 2] = max(self._inner[0, 2], 0.0)
        self._inner_low, self._inner_high = self._inner
        # (N,) m^2 the square of how far each drone may move from _room_at with no contact (0: no room, none yet)
        self._room_sq = np.zeros(n)
        self._room_at = np.zeros((n, 3))   # (N, 3) m
        self._room_states = b""            # the states (bytes) the rooms hold for: who is landed
        self._pair = np.zeros((n, n), dtype=bool)
        no_flags = np.zeros(n, dtype=bool)
        no_flags.flags.writeable = False
        self._no_flags = dict.fromkeys(_CONTACT_KINDS, no_flags)   # never changed: a new dict replaces it
        self._flags = self._no_flags
        self._no_action = np.zeros(n, dtype=np.int8)
        self._no_action.flags.writeable = False   # shared by every response
        self._no_contact = SafetyResponse(self._no_action, ())   # immutable: every tick without events returns it

    def _inside(self, positions: np.ndarray) -> bool:
        """True when all ``positions`` (N, 3) are inside the arena at or above z = 0 (NaN is not)."""
        return np.count_nonzero(inside_box(positions, self._inner)) == len(positions)

    def _keep_room(self, positions: np.ndarray, clearance_low: np.ndarray, separation: np.ndarray,
                   states: np.ndarray) -> None:
        """Rooms at ``positions`` (N, 3) from a lower bound of each drone's clearance (N,), the distances (N, N)
        and the ``states`` (N,), at a tick without contact."""
        pair_room = 0.5 * np.minimum.reduce(separation - self._pair_floor, axis=1, initial=np.inf)
        above_floor = positions - self._inner_low
        # a landed drone may sit on the floor, or below it by the mocap noise: contacts() does not flag that
        above_floor[states == _LANDED, 2] = np.inf
        walls = np.minimum.reduce(np.minimum(above_floor, self._inner_high - positions), axis=1)
        room = np.minimum(np.minimum(clearance_low - self._building_floor, pair_room), walls - CLEARANCE_BOUND_SLACK_M)
        # squared, to compare with squared distances: the slack in the room is far above the rounding of squares
        self._room_sq = np.square(np.maximum(room, 0.0))
        self._room_at = positions.copy()
        self._room_states = states.tobytes()

    def check(self, view: TickView) -> SafetyResponse:
        positions = np.asarray(view.positions, dtype=float)
        if self._skips:
            if view.states.tobytes() == self._room_states:
                moved = positions - self._room_at
                if np.count_nonzero(np.add.reduce(moved * moved, axis=1) < self._room_sq) == len(moved):
                    return self._no_contact   # the flags are all False, as at the room's tick
            self._room_sq[:] = 0.0
            separation, pair = _pairs(positions, self.radii)
            low = np.full(len(positions), np.inf) if self.clearance is None else self.clearance_bound(positions)
            clear = np.count_nonzero(low >= self._building_floor) == len(low)
            if clear and not np.count_nonzero(pair) and self._inside(positions):
                self._pair, self._flags = pair, self._no_flags   # what contacts() would give: no flag at all
                self._keep_room(positions, low, separation, view.states)
                return self._no_contact
            c = contacts(positions, self.radii, self.bounds, None if clear else self.clearance,
                         view.states == _LANDED)
            if not clear:
                low = np.fmax(low, c.clearance)   # fmax: where the bound is NaN (a lost pose) the clearance decides
        else:
            c = contacts(positions, self.radii, self.bounds, self.clearance, view.states == _LANDED)
        events: list[Event] = []
        # flags are counted before anything else: on most ticks none is set, and then nothing is new
        any_flag = np.count_nonzero(c.pair) > 0
        if any_flag:
            for i, j in zip(*np.nonzero(np.triu(c.pair & ~self._pair, 1))):
                events.append(Event(view.t, view.tick, "collision_drone", (self.names[i], self.names[j]),
                                    f"{c.separation[i, j]:.3f} m apart"))
        self._pair = c.pair
        flags_now = dict(zip(_CONTACT_KINDS, (c.building, c.ground, c.outside)))
        for kind, flags in flags_now.items():
            if np.count_nonzero(flags):
                any_flag = True
                for i in np.flatnonzero(flags & ~self._flags[kind]):
                    events.append(Event(view.t, view.tick, kind, (self.names[i],), _contact_detail(kind, i, c, view)))
        self._flags = flags_now
        if self._skips and not any_flag:
            self._keep_room(positions, low, c.separation, view.states)
        return SafetyResponse(self._no_action, tuple(events)) if events else self._no_contact


# the per-drone contact event kinds, in the order their events are recorded within a tick
_CONTACT_KINDS = ("collision_building", "collision_ground", "geofence_breach")
#: m: a clearance bound within this of a drone's radius does not rule out a contact (it absorbs rounding)
CLEARANCE_BOUND_SLACK_M = 1e-9


def _contact_detail(kind: str, i: int, c: Contacts, view: TickView) -> str:
    """The detail text of drone ``i``'s contact event of ``kind``."""
    if kind == "collision_building":
        return f"clearance {c.clearance[i]:.3f} m"
    if kind == "collision_ground":
        return f"z = {view.positions[i, 2]:.3f} m"
    return "at ({:.2f}, {:.2f}, {:.2f}) m".format(*view.positions[i])
