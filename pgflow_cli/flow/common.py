"""What several flow modules share: constants, the compiled solve's codes, point-source distance helpers.

Imports nothing of ours, so every flow module (the compiled kernels
included, for which these floats are compile-time constants) may use it
without a cycle.
"""

from __future__ import annotations

import numpy as np

#: The 4 pi of every source's 1 / (4 pi r^2) (bit for bit 4.0 * math.pi).
FOUR_PI = 4.0 * np.pi

#: Squared distances are floored at this (m^2): a point on a point source
#: (never a vehicle, which is never on a panel) gets a finite, zero-offset term.
MIN_DISTANCE_SQ = 1e-12

#: The compiled solve's program (flow.hierarchical's for compiled.compressed_apply): a product reads the
#: right-hand sides, the low-rank products or the result so far, and adds into the low-rank products or the result.
FROM_RHS, FROM_LOW, FROM_RESULT = 0, 1, 2
INTO_LOW, INTO_RESULT = 0, 1

#: Point elements closer than this to a point (squared, m^2: 1 micrometre) count as at it: it gets nothing
#: from them. Guidance and its compiled twins share it.
COINCIDENT_SQ = 1e-12
#: A goal within this sine (0.06 degrees) of straight above or below has no "left": the tie-break then
#: pushes east. Guidance and its compiled twins share it.
VERTICAL_SINE = 1e-3

#: numba.njit's options for every compiled kernel: machine code cached on disk; no exceptions on division by
#: zero (inf, as numpy), so the loops vectorise.
JIT_OPTIONS = {"cache": True, "nogil": True, "error_model": "numpy"}


def distance_sq(x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(m, n) squared distances by one matrix product (no (m, n, 3) temporary)."""
    dist_sq = (np.einsum("md,md->m", x, x)[:, None] + np.einsum("nd,nd->n", centres, centres)[None, :]
               - 2.0 * (x @ centres.T))
    return np.maximum(dist_sq, 0.0)


def inverse_cube(dist_sq: np.ndarray) -> np.ndarray:
    """1 / dist^3 from squared distances, 0 where the distance is 0."""
    safe = np.where(dist_sq > 0.0, dist_sq, np.inf)
    out = np.sqrt(safe)
    out *= safe
    return np.reciprocal(out, out=out)
