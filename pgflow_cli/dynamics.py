"""The Tello's flight model under velocity commands, shared by the simulator and the virtual arena.

:class:`TelloDynamics` is a first-order velocity lag with speed and
acceleration limits, stepped exactly over a period.  :mod:`pgflow_cli.sim`
flies its simulated drones with it and :mod:`pgflow_cli.arena`'s fake Tellos
fly with it too, so both move the same way.  ENU metres, m/s, seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from pgflow_cli.scenario.models import SimConfig

# guards divisions by a zero vector norm
_TINY = 1e-300
# a vector (3,) whose largest |component| is at most this times a limit has a norm, as computed, within the limit
# (sqrt(3) from the largest component to the norm; 1e-12 covers the rounding of the norm and of the limit)
_NORM_WITHIN = (1.0 - 1e-12) / math.sqrt(3.0)


@dataclass(frozen=True)
class TelloDynamics:
    """A Tello following ENU velocity commands: first-order lag with speed and acceleration limits.

    The command is clipped to ``max_speed_mps``; the velocity relaxes to it as
    ``v' = (v_cmd - v) / tau_s``, integrated exactly over a step, unless that
    would change the velocity faster than ``max_accel_mps2``: then it changes
    at exactly that acceleration towards the same velocity (constant
    acceleration over the step, position integrated exactly for it too).
    """

    tau_s: float
    max_speed_mps: float
    max_accel_mps2: float

    @classmethod
    def from_sim_config(cls, config: SimConfig) -> "TelloDynamics":
        return cls(config.velocity_lag_s, config.max_speed_mps, config.max_accel_mps2)

    def step(self, position: np.ndarray, velocity: np.ndarray, command: np.ndarray,
             dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """position, velocity, command : (..., 3) ENU m, m/s, m/s; returns the new (position, velocity)."""
        position = np.asarray(position, dtype=float)
        velocity = np.asarray(velocity, dtype=float)
        command = np.asarray(command, dtype=float)
        # Within the speed limit the clip factor is exactly 1.0, and below the acceleration limit np.where picks
        # the lag step everywhere: both are skipped when the largest component shows it (_NORM_WITHIN), and
        # otherwise decided on the norms, with np.linalg.norm's own arithmetic (sqrt of add.reduce of squares).
        if not np.maximum.reduce(np.abs(command), axis=None, initial=0.0) <= self.max_speed_mps * _NORM_WITHIN:
            speed = np.sqrt(np.add.reduce(command * command, axis=-1, keepdims=True))
            command = command * np.minimum(1.0, self.max_speed_mps / np.maximum(speed, _TINY))
        decay = math.exp(-dt_s / self.tau_s)
        dv = (command - velocity) * (1.0 - decay)
        dv_max = self.max_accel_mps2 * dt_s
        lag_step = command * dt_s + (velocity - command) * (self.tau_s * (1.0 - decay))
        if np.maximum.reduce(np.abs(dv), axis=None, initial=0.0) <= dv_max * _NORM_WITHIN:
            return position + lag_step, velocity + dv
        dv_norm = np.sqrt(np.add.reduce(dv * dv, axis=-1, keepdims=True))
        limited = dv_norm > dv_max
        dv_limited = dv * (dv_max / np.maximum(dv_norm, _TINY))
        accel_step = (velocity + 0.5 * dv_limited) * dt_s
        new_position = position + np.where(limited, accel_step, lag_step)
        return new_position, velocity + np.where(limited, dv_limited, dv)
