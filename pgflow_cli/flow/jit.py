"""Whether a step runs flow.compiled's numba kernels or numpy: the PGFLOW_JIT switch and numba's presence.

:func:`compiled_kernels` reads the environment on every call (so tests and
users can switch the kernels off at any time); :func:`load_compiled`
imports and warms the kernels at most once per process. The fast paths of
flow.batched, and guidance, ask here before each call of a kernel.
:func:`in_threads` splits a kernel's rows between threads: the kernels
release the GIL, and plain worker threads, forgotten by a forked child (which
starts its own), survive a fork (numba's OpenMP threads would not).
"""

from __future__ import annotations

import functools
import logging
import os
import threading
from concurrent.futures import ThreadPoolExecutor, wait
from typing import Callable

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


#: Most threads :func:`in_threads` uses (the cores this process may run on, at most this many).
MAX_THREADS = 4


@functools.lru_cache(maxsize=1)
def thread_count() -> int:
    """The threads :func:`in_threads` splits work between: the usable cores, 1 to MAX_THREADS."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, min(MAX_THREADS, cores))


_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()
_here = threading.local()              # .worker: this thread is one of the pool's


def _mark_worker() -> None:
    _here.worker = True


def _workers() -> ThreadPoolExecutor:
    """The process's worker threads for :func:`in_threads` (thread_count() - 1 of them, started on first use)."""
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=thread_count() - 1, thread_name_prefix="pgflow-kernel",
                                       initializer=_mark_worker)
        return _pool


def _forget_workers() -> None:
    """In a forked child: the parent's worker threads do not exist there; the first use starts new ones."""
    global _pool, _pool_lock
    _pool, _pool_lock = None, threading.Lock()


os.register_at_fork(after_in_child=_forget_workers)


def in_threads(count: int, work: Callable[[int, int], None], minimum: int) -> None:
    """work(start, stop) over rows [0, count), split into one part per thread (this one and the workers').

    ``work`` must release the GIL (a nogil kernel) and write only its own
    rows. Fewer than ``minimum`` rows a part: fewer parts (one call below it).
    An exception in a part is raised here, after every part has ended. Called
    from a worker itself, or once the interpreter is shutting down (no new
    work is taken then), every part runs in the calling thread.
    """
    parts = max(1, min(thread_count(), count // max(minimum, 1)))
    if parts == 1 or getattr(_here, "worker", False):   # a worker waiting on workers could wait for ever
        work(0, count)
        return
    bounds = [count * k // parts for k in range(parts + 1)]
    futures, here = [], [(0, 1)]
    for k in range(1, parts):
        try:
            futures.append(_workers().submit(work, bounds[k], bounds[k + 1]))
        except RuntimeError:                             # shutting down: this thread does the rest
            here.append((k, k + 1))
    try:
        for first, last in here:
            work(bounds[first], bounds[last])
    finally:
        wait(futures)
    for future in futures:
        future.result()                                  # a part's exception, raised here
