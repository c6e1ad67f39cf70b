"""A speed bound on one rigid body's mocap samples: physically impossible jumps are not measurements.

Why it is built this way (issue 13, item 2):

* A sample is *consistent* with an earlier one at ``(p0, t0)`` when
  ``|p - p0| <= max_speed * (t - t0) + slack``: the body could have got there.
* The last accepted sample is the *anchor*.  While it is trusted (younger than
  ``trust_s``), a sample consistent with it is accepted at once: in a healthy
  120 Hz stream that is every sample, with no added latency.
* Anything else (a jump from a trusted anchor, or any sample once the anchor
  has aged past ``trust_s``: after a tracking loss, a stream gap, or at the
  very first sample) must be *confirmed*: it is accepted only as the
  ``confirm_samples``-th of a chain of consecutive samples each consistent with
  the one before.  A body that really moved (pushed, or re-acquired far away
  after a loss) streams such a chain, so it is never locked out: it is
  re-acquired ``confirm_samples`` frames later (25 ms at 120 Hz), whereas a
  pure "reject relative to the anchor" would refuse it forever.  A single
  forged or garbled sample is never accepted: from a trusted anchor it is a
  jump and the next good sample (consistent with the anchor) drops it; at
  re-acquisition it is one sample of a chain that needs more.
* Rejected samples leave the pose where it was, so its age grows: the flight
  holds that drone (``fly.mocap_hold_age_s``) and no other.
"""

from __future__ import annotations

import enum
import math

import numpy as np

#: Noise and receive-time jitter a sample may add beyond the speed bound, m (Motive's noise is under 1 mm;
#: frames bunched by a stalled reader arrive together while the body moved between them).
JUMP_SLACK_M = 0.05
#: Consecutive mutually consistent samples that re-establish a body after a jump or a loss.
CONFIRM_SAMPLES = 3
#: An anchor older than this is no longer trusted to vouch for a sample alone, s.
TRUST_S = 0.1


class Verdict(enum.Enum):
    ACCEPTED = "accepted"          # consistent with a trusted anchor
    REACQUIRED = "reacquired"      # a confirmed chain ends where the last anchor could not have reached
    JUMP = "jump"                  # inconsistent with a trusted anchor: dropped
    UNCONFIRMED = "unconfirmed"    # no trusted anchor yet: dropped until a chain confirms it


class JumpFilter:
    """Speed-bound gate of one rigid body (positions ENU m, times s on one monotonic clock)."""

    __slots__ = ("max_speed_m_s", "slack_m", "confirm_samples", "trust_s", "_anchor", "_anchor_t", "_chain",
                 "_chain_t", "_chain_length")

    def __init__(self, max_speed_m_s: float, *, slack_m: float = JUMP_SLACK_M,
                 confirm_samples: int = CONFIRM_SAMPLES, trust_s: float = TRUST_S):
        if not (math.isfinite(max_speed_m_s) and max_speed_m_s > 0):
            raise ValueError(f"max_speed_m_s must be a positive number, got {max_speed_m_s}")
        self.max_speed_m_s = float(max_speed_m_s)
        self.slack_m = float(slack_m)
        self.confirm_samples = int(confirm_samples)
        self.trust_s = float(trust_s)
        self._anchor: np.ndarray | None = None
        self._anchor_t = -math.inf
        self._chain: np.ndarray | None = None
        self._chain_t = -math.inf
        self._chain_length = 0

    def _reachable(self, position: np.ndarray, t: float, origin: np.ndarray, origin_t: float) -> bool:
        reach = self.max_speed_m_s * max(0.0, t - origin_t) + self.slack_m
        return float(np.linalg.norm(position - origin)) <= reach

    def check(self, position: np.ndarray, t: float) -> Verdict:
        """Judge the finite sample ``position`` (3,) received at ``t``; an accepted one becomes the anchor."""
        position = np.asarray(position, dtype=float)
        trusted = self._anchor is not None and t - self._anchor_t <= self.trust_s
        if trusted and self._reachable(position, t, self._anchor, self._anchor_t):
            self._anchor, self._anchor_t, self._chain_length = position, t, 0
            return Verdict.ACCEPTED
        if self._chain_length and self._reachable(position, t, self._chain, self._chain_t):
            self._chain_length += 1
        else:
            self._chain_length = 1
        self._chain, self._chain_t = position, t
        if self._chain_length >= self.confirm_samples:
            # news only where the old anchor could not have vouched for it (not after a mere pause in the stream)
            moved = self._anchor is not None and not self._reachable(position, t, self._anchor, self._anchor_t)
            self._anchor, self._anchor_t, self._chain_length = position, t, 0
            return Verdict.REACQUIRED if moved else Verdict.ACCEPTED
        return Verdict.JUMP if trusted else Verdict.UNCONFIRMED
