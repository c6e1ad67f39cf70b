"""A^-T in blocks of nearby panels: dense diagonal blocks, low-rank blocks between them (float32, per step).

For a scene of several small buildings this is the cheaper per-step form of
the coupled solve: the blocks of A^-1 between two buildings have ranks of a
few (3 to 7 at 1e-5 between buildings 3 m apart), while the tree's
factorization (flow.hierarchical) couples whole groups of buildings at once.
Measured on the ten-box bench scene (5340 panels, 100 drones): 11 % of n^2
numbers and 5.2 ms a step's solve, against the tree's 15 % and 10 ms. It is
built from the dense A^-T, which the tree gives in about 0.3 n^3 flops; for
one large body the tree's own form is kept (compressing its blocks would
cost more than the step saves).

* :func:`panel_blocks` -- index arrays of the panels by body, large bodies
  bisected, small ones pooled;
* :class:`CompressedInverse` -- the blocks, each off-diagonal one by
  hierarchical.low_rank, and their products as one program of
  flow.compiled.compressed_apply (the numpy path runs the same products).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .batched import SINGLE, body_labels
from .common import FROM_LOW, FROM_RHS, INTO_LOW, INTO_RESULT
from .hierarchical import TOLERANCE, compiled_apply, low_rank, norm_estimate

#: Most panels per block: bodies larger than this are bisected (their halves' coupling is of higher rank).
BLOCK_PANELS = 384

#: Bodies smaller than BLOCK_PANELS / this are pooled into shared blocks.
_SMALL_BODY_FRACTION = 8

#: The block form suits scenes of several bodies of at most BLOCK_BODY_PANELS panels each, and at most
#: BLOCK_FORM_PANELS in all (its dense A^-T is 8 n^2 bytes while it is built: 288 MB at 6000).
BLOCK_BODY_PANELS = 2 * BLOCK_PANELS
BLOCK_FORM_PANELS = 6000


def block_form_suits(bodies: np.ndarray) -> bool:
    """Whether panels of these bodies (n,) (a label per panel) are solved per step in the block form."""
    return block_form_for(np.bincount(bodies).tolist())


def block_form_for(sizes: Sequence[int]) -> bool:
    """Whether bodies of these panel counts are solved per step in the block form (before meshing: estimates)."""
    return len(sizes) >= 2 and max(sizes) <= BLOCK_BODY_PANELS and sum(sizes) <= BLOCK_FORM_PANELS


def bisect(points: np.ndarray, index: np.ndarray, leaf: int) -> list[np.ndarray]:
    """Recursive coordinate bisection of points[index] (along the longest extent) into parts of <= leaf."""
    parts, pending = [], [index]
    while pending:
        part = pending.pop()
        if len(part) <= leaf:
            parts.append(part)
            continue
        p = points[part]
        axis = int(np.argmax(p.max(axis=0) - p.min(axis=0)))
        ordered = part[np.argsort(p[:, axis], kind="stable")]
        half = len(ordered) // 2
        pending += [ordered[half:], ordered[:half]]
    return parts


def panel_blocks(triangles: np.ndarray, leaf: int = BLOCK_PANELS) -> list[np.ndarray]:
    """Index arrays of the panels (n, 3, 3) by body, bodies larger than ``leaf`` bisected.

    Bodies of fewer than leaf / 8 panels (or a triangle soup without shared
    vertices) are pooled and bisected together, so no block is tiny.
    """
    labels = body_labels(triangles)
    centroids = triangles.mean(axis=1)
    sizes = np.bincount(labels)
    small = np.isin(labels, np.nonzero(sizes < leaf // _SMALL_BODY_FRACTION)[0])
    blocks = bisect(centroids, np.nonzero(small)[0], leaf) if small.any() else []
    for body in np.nonzero(sizes >= leaf // _SMALL_BODY_FRACTION)[0]:
        blocks += bisect(centroids, np.nonzero(labels == body)[0], leaf)
    return blocks


class CompressedInverse:
    """sigma = rhs @ A^-T for many right-hand sides, from A^-T in compressed blocks (float32).

    inverse_t : (n, n) float, A^-T (e.g. hierarchical.HierarchicalSolver.inverse_transpose)
    blocks : index arrays partitioning range(n) (e.g. :func:`panel_blocks`)
    tolerance : truncation of the off-diagonal blocks, relative to the largest diagonal block's 2-norm

    Works in block order: ``order`` (n,) lists the panels block by block,
    :meth:`apply` takes and returns arrays whose columns follow it.
    Attributes: order, bounds (blocks + 1,) column offsets, stored (float32
    numbers kept; n^2 for the dense inverse).
    """

    def __init__(self, inverse_t: np.ndarray, blocks: list[np.ndarray], tolerance: float = TOLERANCE):
        self.order = np.concatenate(blocks)
        self.bounds = np.concatenate([[0], np.cumsum([len(b) for b in blocks])])
        self.size = len(self.order)
        m = np.asarray(inverse_t)[np.ix_(self.order, self.order)]
        # the scale: the largest diagonal block's 2-norm (a lower bound of A^-1's, which they dominate; a power
        # iteration on all of A^-T would read its n^2 numbers twenty times)
        threshold = tolerance * max(norm_estimate(m[b0:b1, b0:b1].astype(float))
                                    for b0, b1 in zip(self.bounds[:-1], self.bounds[1:]))
        rng = np.random.default_rng(0)                # the randomized range finder, deterministic
        count = len(blocks)
        dense: dict[int, list[tuple[int, np.ndarray]]] = {i: [] for i in range(count)}
        left: list[list[np.ndarray]] = [[] for _ in range(count)]
        right: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(count)]
        self.stored = 0
        for j in range(count):
            rows = slice(self.bounds[j], self.bounds[j + 1])
            for i in range(count):
                block = m[rows, self.bounds[i]:self.bounds[i + 1]].astype(float)      # the range finder's
                factors = None if i == j else low_rank(block, threshold, rng)
                if factors is None:
                    dense[i].append((j, np.ascontiguousarray(block, dtype=SINGLE)))
                    self.stored += block.size
                else:
                    left[j].append(factors[0])
                    right[i].append((j, len(left[j]) - 1, factors[1]))
                    self.stored += factors[0].size + factors[1].size
        # per source block j one product rhs_j @ [L_j1 L_j2 ...] into the columns of one array T
        self._left, offsets, column = [], {}, 0
        for j in range(count):
            if left[j]:
                stacked = np.ascontiguousarray(np.concatenate(left[j], axis=1), dtype=SINGLE)
                self._left.append((j, column, stacked))
                for slot, factor in enumerate(left[j]):
                    offsets[j, slot] = column
                    column += factor.shape[1]
        self.rank = column
        # per target block i: its dense blocks, and the T columns and stacked R factors of its low-rank ones
        self._targets = []
        for i in range(count):
            columns = [np.arange(offsets[j, slot], offsets[j, slot] + r.shape[0]) for j, slot, r in right[i]]
            stacked = (np.ascontiguousarray(np.concatenate([r for _, _, r in right[i]]), dtype=SINGLE)
                       if right[i] else None)
            self._targets.append((dense[i], np.concatenate(columns) if columns else None, stacked))
        #: for flow.compiled: the products of :meth:`apply` as one program, its data and the rank
        self.kernel_arrays = (*self._flattened(), self.rank)

    def _flattened(self) -> tuple[np.ndarray, np.ndarray]:
        """The products of :meth:`apply` as one program for flow.compiled.compressed_apply, in its order."""
        program, pieces, offset = [], [], 0
        b = self.bounds

        def add(source: int, source_column: int, target: int, target_column: int, matrix: np.ndarray) -> None:
            nonlocal offset
            program.append((source, source_column, matrix.shape[0], target, target_column, matrix.shape[1], offset))
            pieces.append(matrix.reshape(-1))
            offset += matrix.size

        for j, column, stacked in self._left:
            add(FROM_RHS, b[j], INTO_LOW, column, stacked)
        for i, (dense, columns, stacked) in enumerate(self._targets):
            if stacked is not None:
                # runs of consecutive low-rank columns, each with its rows of the stacked right factors
                starts = np.concatenate([[0], np.nonzero(np.diff(columns) != 1)[0] + 1, [len(columns)]])
                for first, last in zip(starts[:-1], starts[1:]):
                    add(FROM_LOW, int(columns[first]), INTO_RESULT, b[i], stacked[first:last])
            for j, block in dense:
                add(FROM_RHS, b[j], INTO_RESULT, b[i], block)
        data = np.concatenate(pieces) if pieces else np.zeros(0, dtype=SINGLE)
        return np.array(program, dtype=np.int64).reshape(-1, 7), np.ascontiguousarray(data, dtype=SINGLE)

    def apply(self, rhs: np.ndarray) -> np.ndarray:
        """rhs (k, n) float32 in block order -> sigma (k, n) float32 in block order."""
        compiled = compiled_apply(rhs, self.size, self.kernel_arrays)
        if compiled is not None:
            return compiled
        b = self.bounds
        low = np.empty((len(rhs), self.rank), dtype=SINGLE)
        for j, column, stacked in self._left:
            np.matmul(rhs[:, b[j]:b[j + 1]], stacked, out=low[:, column:column + stacked.shape[1]])
        out = np.empty((len(rhs), self.size), dtype=SINGLE)
        for i, (dense, columns, stacked) in enumerate(self._targets):
            target = out[:, b[i]:b[i + 1]]
            if stacked is not None:
                np.matmul(low[:, columns], stacked, out=target)
            else:
                target[...] = 0.0
            for j, block in dense:
                target += rhs[:, b[j]:b[j + 1]] @ block
        return out
