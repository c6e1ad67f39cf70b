"""What a log folder holds, as data: its columns and limits, and the records read back (set-up, flight, meshes)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from pgflow_cli.loop import STATE_NAMES
from pgflow_cli.missions import MissionConfig

if TYPE_CHECKING:
    import trimesh

SCHEMA_VERSION = 1
FRAME = "ENU metres, z up"
LOG_COLUMNS = ("tick", "t", "drone", "x", "y", "z", "vx", "vy", "vz", "cmd_vx", "cmd_vy", "cmd_vz",
               "goal_x", "goal_y", "goal_z", "state", "goal_index", "mocap_age")
EVENT_COLUMNS = ("t", "tick", "kind", "drones", "detail")
TICK_COLUMNS = ("tick", "t", "loop_ms", "guidance_ms", "late_ms")
STATE_CODES = {name: code for code, name in enumerate(STATE_NAMES)}


# What a log folder's files may weigh, checked before they are read: a 2-minute flight of 5 drones writes
# ~1 MiB of log.csv, ~0.1 MiB of meshes.npz and ~4 KiB of meta.json.
MAX_LOG_BYTES = 1 << 30       # log.csv, events.csv: a 40 Hz hour of 50 drones
MAX_META_BYTES = 1 << 20
MAX_MESHES_BYTES = 256 << 20  # meshes.npz, and its arrays unpacked


class LogError(Exception):
    """A log folder cannot be read at all (missing file, not a pgflow log)."""


@dataclass(frozen=True)
class MeshRecord:
    """One building as flown: a name and its triangle mesh (world ENU metres)."""

    name: str
    vertices: np.ndarray  # (v, 3) float
    faces: np.ndarray     # (f, 3) int

    @cached_property
    def mesh(self) -> "trimesh.Trimesh":
        """The mesh as a trimesh, as drawn and measured (not re-processed)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.name.split(" + "))


def mesh_records(meshes: Sequence) -> tuple[MeshRecord, ...]:
    """Records of :class:`pgflow_cli.geometry.BuildingMesh` es, to store with :func:`start_log`."""
    return tuple(MeshRecord(" + ".join(m.names), np.asarray(m.mesh.vertices), np.asarray(m.mesh.faces))
                 for m in meshes)


@dataclass(frozen=True)
class FlightSetup:
    """What the report needs to know about a flight, from ``meta.json``."""

    names: tuple[str, ...]
    radii: np.ndarray                         # (N,) m
    goals: tuple[tuple[tuple[float, float, float], ...], ...]
    follow: tuple[str | None, ...]
    starts: np.ndarray                        # (N, 3) m
    bounds: np.ndarray                        # (2, 3) m
    rate_hz: float
    mission: MissionConfig
    seed: int | None
    source: str                               # "sim" or "fly"


@dataclass(frozen=True)
class FlightLog:
    """A log read back: T complete ticks of N drones (arrays indexed [tick, drone])."""

    folder: Path
    setup: FlightSetup
    tick: np.ndarray        # (T,) int
    t: np.ndarray           # (T,) s
    positions: np.ndarray   # (T, N, 3) m
    velocities: np.ndarray  # (T, N, 3) m/s
    commands: np.ndarray    # (T, N, 3) m/s
    goals: np.ndarray       # (T, N, 3) m
    states: np.ndarray      # (T, N) State codes
    goal_index: np.ndarray  # (T, N) goals reached so far
    ages: np.ndarray        # (T, N) s
    warnings: tuple[str, ...]
