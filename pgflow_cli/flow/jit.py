"""Whether a step runs flow.compiled's numba kernels or numpy: the PGFLOW_JIT switch and numba's presence.

:func:`compiled_kernels` reads the environment on every call (so tests and
users can switch the kernels off at any time); :func:`load_compiled`
imports and warms the kernels at most once per process. The fast paths of
flow.batched, and guidance, ask here before each call of a kernel.
"""

from __future__ import annotations

import functools
import logging
import os

log = logging.getLogger(__name__)


def compiled_kernels():
    """The module flow.compiled, its kernels ready, or None where the environment says PGFLOW_JIT=off or they
    cannot be compiled here (the first call of a process compiles or loads them)."""
    if os.environ.get("PGFLOW_JIT", "").strip().lower() in ("0", "off", "false", "no"):
        return None
    return load_compiled()


@functools.lru_cache(maxsize=1)
def load_compiled():
    """flow.compiled with every kernel compiled (or loaded from numba's cache) once per process, or None."""
    try:
        from . import compiled

        compiled.warm_up()
    except Exception as error:   # no numba, no writable place for its cache, or a kernel that does not compile here
        log.warning("compiled kernels unavailable, every step runs in numpy: %s: %s", type(error).__name__, error)
        return None
    return compiled
