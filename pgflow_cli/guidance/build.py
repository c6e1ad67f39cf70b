"""The effects of setting guidance up: which solver, the buildings' response from the disk cache, BLAS threads.

:func:`solver_method` resolves ``guidance.solver: auto`` by the panel count;
:func:`cached_response` builds a :mod:`pgflow_cli.guidance.responses` object
or reads it back from :mod:`pgflow_cli.cache`, keyed by everything the build
reads (the numerics' source among it, :func:`code_digest`);
:class:`BlasThreads` caps the process-wide BLAS threads during a step. The
law (:mod:`pgflow_cli.guidance.law`) calls these; nothing here imports it.
"""

from __future__ import annotations

import contextlib
import functools
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
import scipy

from pgflow_cli import flow
from pgflow_cli.cache import cached, digest, source_digest
from pgflow_cli.flow.blocks import block_form_for
from pgflow_cli.flow.jit import compiled_kernels
from pgflow_cli.guidance.responses import CoupledResponse, ExactResponse, ScaleResponse

if TYPE_CHECKING:
    from pgflow_cli.flow.hierarchical import Progress
    from pgflow_cli.scenario.models import GuidanceConfig


#: The cold set-up of n panels (coupled or scale solve, flow.hierarchical) takes about FIXED + PER_N2 n^2
#: seconds and FIXED_BYTES + BYTES_PER_N2 n^2 bytes at its peak: fitted to ``pgflow bench --setup`` on the
#: shared 2-core host (one block: 2184 panels 0.6-0.7 s, 30 MiB; 5628: 1.1 s, 128 MiB; 20736: 10.1-11.4 s,
#: 1137 MiB; load 1.3-1.5): the assembly of every block and the largest couplings' range finders go as n^2;
#: the factors, a few percent of n^2 numbers, stay below the largest coupling (a quarter of n^2). Several
#: small buildings cost up to 2 s more (flow.blocks: ten boxes, 5340 panels, 2.3-2.5 s and 300 MiB).
SETUP_FIXED_S = 0.5
SETUP_S_PER_N2 = 2.4e-8
SETUP_FIXED_BYTES = 20 * 2**20
SETUP_BYTES_PER_N2 = 2.8

#: A^-T's blocks (flow.blocks) add BLOCKS_PER_N3 n^3 + BLOCKS_PER_N2 n^2 seconds (the tree's A^-T, then its
#: compression) and peak at BLOCKS_BYTES_PER_N2 n^2 bytes (A^-T in float32, twice, and the factors): fitted to
#: the ten boxes (5340 panels, 2.3-2.5 s in all and 300 MiB, against 1.1 s for the tree alone).
SETUP_BLOCKS_S_PER_N3 = 5e-12
SETUP_BLOCKS_S_PER_N2 = 1.5e-8
SETUP_BLOCKS_BYTES_PER_N2 = 11.0


def setup_estimate(panels: int, bodies: Sequence[int] = ()) -> tuple[float, float]:
    """(seconds, bytes): about what a cold guidance set-up of ``panels`` panels costs on a 2-core machine.

    bodies : each body's panels, where known: several small ones also build A^-T's blocks (flow.blocks).
    """
    n = float(panels)
    seconds, size = SETUP_FIXED_S + SETUP_S_PER_N2 * n**2, SETUP_FIXED_BYTES + SETUP_BYTES_PER_N2 * n**2
    if bodies and block_form_for(bodies):
        seconds += SETUP_BLOCKS_S_PER_N3 * n**3 + SETUP_BLOCKS_S_PER_N2 * n**2
        size = max(size, SETUP_FIXED_BYTES + SETUP_BLOCKS_BYTES_PER_N2 * n**2)
    return seconds, size


def solver_method(config: GuidanceConfig, panels: int) -> str:
    """The solver guidance.solver asks for, ``auto`` resolved by the panel count."""
    if config.solver != "auto":
        return config.solver
    if panels <= config.exact_panels:
        return "exact"
    return "scale" if panels > config.scale_panels else "coupled"


def numerics_folders() -> tuple[Path, Path]:
    """The package folders whose code builds a response: flow/ and guidance/ (every module in them counts).

    The build reads nothing else of ours: the geometry comes in as the
    triangles and the scenario as the config's values, both in the key.
    """
    return Path(flow.__file__).parent, Path(__file__).parent


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """A digest of the numerics' source (:func:`numerics_folders`): a cached response never outlives its code."""
    return source_digest(*numerics_folders())


def response_key(triangles: np.ndarray, config: GuidanceConfig, method: str, dtype: type) -> str:
    """The cache key of a response: everything the build reads.

    The triangles, the whole guidance config, the method and dtype, the
    numerics' source, scipy's version (its LAPACK factors the matrix) and
    whether numba assembles the matrix (its kernel and numpy's may differ in
    the last digits, and by a tier's rule for a pair at a tier's boundary).
    """
    assembler = "numba" if compiled_kernels() is not None else "numpy"
    return digest(triangles, config.model_dump_json(), method, np.dtype(dtype).str, scipy.__version__, code_digest(),
                  assembler)


def cached_response(triangles: np.ndarray, config: GuidanceConfig, method: str, dtype: type,
                    progress: Progress | None = None):
    """The buildings' response for ``method``, from the on-disk cache (pgflow_cli.cache) when built before.

    progress(stage, done, total) hears a coupled or scale build's stages (flow.hierarchical.Progress).
    """

    def build():
        if method == "exact":
            return ExactResponse(triangles, config, dtype)
        if method == "coupled":
            return CoupledResponse(triangles, config, progress=progress)
        return ScaleResponse(triangles, config, progress=progress)

    return cached("guidance", response_key(triangles, config, method, dtype), build)


class BlasThreads:
    """The BLAS thread cap of guidance.blas_threads: ``threads`` (None: leave BLAS alone).

    :meth:`limit` is re-entrant: inside an entered limit, a nested one
    neither caps nor restores again.
    """

    def __init__(self, threads: int | None):
        self.threads = threads
        self._controller = None
        self._pinned = False

    @contextlib.contextmanager
    def limit(self):
        """A context capping the BLAS threads at ``threads`` (a no-op for None or when already inside one)."""
        if self.threads is None or self._pinned:
            yield
            return
        if self._controller is None:
            from threadpoolctl import ThreadpoolController

            self._controller = ThreadpoolController()
        with self._controller.limit(limits=self.threads, user_api="blas"):
            self._pinned = True
            try:
                yield
            finally:
                self._pinned = False
