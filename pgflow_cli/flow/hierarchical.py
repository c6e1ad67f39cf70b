"""The coupled solve without a dense matrix: A^-1 as nested low-rank updates of its diagonal blocks (HODLR).

The panels are ordered along a binary tree: whole bodies are split between
the two halves of a node while a node holds more than one, then a body is
bisected along its longest extent, down to leaves of at most LEAF_PANELS
panels. At a node with halves 1 and 2 the matrix is

    A = [[A_1, A_12], [A_21, A_2]],   A_12 ~ P_1 Q_2^T,   A_21 ~ P_2 Q_1^T,

the couplings truncated where their singular values fall below TOLERANCE of
the matrix's scale (measured on a 5628-panel block, the top coupling keeps
about 80 of 2814 directions; between groups of buildings 1 m apart a few tens). With
D = diag(A_1, A_2), U = diag(P_1, P_2), V = [[0, Q_1], [Q_2, 0]] the
Woodbury identity gives

    A^-1 b = y - W S^-1 V^T y,   y = D^-1 b,   W = D^-1 U,   S = I + V^T W,

where D^-1 is the halves' own solves (the same identity one level down, a
dense inverse at a leaf). Nothing larger than one coupling block is ever
held, and every block of A is assembled once (flow.compiled.normal_influence
when numba is here, else kernel.panel_normal_influence). The set-up costs
O(n^2) for the assembly and about O(n r^2 log n) for the rest, not the dense
path's O(n^3); a solve costs O(n (leaf + r log n)) per right-hand side.

:class:`HierarchicalSolver` is flow.solver.PanelSolver's interface over it
(float64, panels in their given order); its :meth:`~HierarchicalSolver.inverse`
is the per-step float32 form, the same products flattened into one program
of flow.compiled.compressed_apply (the numpy path runs the same program).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .batched import COMPILED_ROWS, SINGLE, body_labels
from .common import FROM_LOW, FROM_RESULT, FROM_RHS, INTO_LOW, INTO_RESULT
from .jit import compiled_kernels, in_threads
from .kernel import FAR_FIELD_FACTOR, QUADRATURE_FACTOR, Panels, panel_normal_influence
from .solver import PanelGeometry

log = logging.getLogger(__name__)

#: Most panels in a leaf (its block of A is inverted densely).
LEAF_PANELS = 384

#: Couplings are truncated where their singular values fall below this fraction of A's scale (the largest
#: 2-norm of a leaf's block, about 0.5 to 1): the densities keep about this relative accuracy (cond(A) is
#: of order 2 to 10). Measured: coupled commands within 0.001 degree of the reference (tests/test_fastpaths,
#: the bound is 0.01), and a third fewer numbers per step than at 1e-5 (15 % of n^2 on the ten-box scene).
TOLERANCE = 1e-4

#: Randomized range finder: a first guess of a coupling's rank plus oversampling, doubled until it holds it.
_RANK_GUESS = 32
_OVERSAMPLING = 8
_POWER_ITERATIONS = 10

#: The assembly kernel's rows are split between threads in parts of at least this many.
_ROWS_PER_THREAD = 32

#: progress(stage, done, total): called as the set-up goes: "leaves" (each assembled and inverted), then
#: "couplings" (each node's two assembled, truncated and folded into the factorization).
Progress = Callable[[str, int, int], None]


def _split_bodies(index: np.ndarray, labels: np.ndarray, centroids: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Two groups of whole bodies of the panels ``index``, about equal in panels; None for one body (or bodies
    that cannot be told apart by their centres)."""
    bodies, inverse, counts = np.unique(labels[index], return_inverse=True, return_counts=True)
    if len(bodies) < 2:
        return None
    centres = np.zeros((len(bodies), 3))
    np.add.at(centres, inverse, centroids[index])
    centres /= counts[:, None]
    extent = centres.max(axis=0) - centres.min(axis=0)
    axis = int(np.argmax(extent))
    if extent[axis] <= 0.0:
        return None
    ordered = np.argsort(centres[:, axis], kind="stable")
    running = np.cumsum(counts[ordered])
    cut = int(np.clip(np.searchsorted(running, running[-1] / 2.0), 0, len(bodies) - 2)) + 1
    first = np.isin(inverse, ordered[:cut])
    return index[first], index[~first]


def _bisect(index: np.ndarray, centroids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The panels ``index`` halved along their longest extent (stable)."""
    p = centroids[index]
    axis = int(np.argmax(p.max(axis=0) - p.min(axis=0)))
    ordered = index[np.argsort(p[:, axis], kind="stable")]
    half = len(ordered) // 2
    return ordered[:half], ordered[half:]


@dataclass
class _Node:
    """Panels [start, stop) of the tree order; a leaf (no children) or two halves split at ``middle``."""

    start: int
    stop: int
    children: tuple["_Node", "_Node"] | None = None
    # filled by the build: a leaf's (A_leaf^-1)^T; a node's Q_1 (n_1, r_b), Q_2 (n_2, r_a) and S^-T W^T (r, n)
    leaf_inverse_t: np.ndarray | None = None
    q1: np.ndarray | None = None
    q2: np.ndarray | None = None
    update: np.ndarray | None = None
    ranks: tuple[int, int] | None = None          # a node's: of A_12 and of A_21

    @property
    def middle(self) -> int:
        return self.children[0].stop


def panel_tree(centroids: np.ndarray, labels: np.ndarray, leaf: int = LEAF_PANELS) -> tuple[np.ndarray, _Node]:
    """(order (n,), root): the tree's panel order and its root node (see the module docstring)."""
    order: list[np.ndarray] = []

    def grow(index: np.ndarray, start: int) -> _Node:
        if len(index) <= leaf:
            order.append(index)
            return _Node(start, start + len(index))
        halves = _split_bodies(index, labels, centroids) or _bisect(index, centroids)
        first = grow(halves[0], start)
        second = grow(halves[1], first.stop)
        return _Node(start, second.stop, (first, second))

    root = grow(np.arange(len(centroids)), 0)
    return np.concatenate(order), root


def _post_order(root: _Node) -> list[_Node]:
    out, pending = [], [(root, False)]
    while pending:
        node, expanded = pending.pop()
        if node.children is None or expanded:
            out.append(node)
        else:
            pending += [(node, True), (node.children[1], False), (node.children[0], False)]
    return out


def low_rank(block: np.ndarray, threshold: float, rng: np.random.Generator,
             rank_guess: int = _RANK_GUESS) -> tuple[np.ndarray, np.ndarray] | None:
    """(left (p, r), right (r, q)), left @ right about ``threshold`` (2-norm) from block; None where no rank
    below min(p, q) / 2 holds it (the block itself is then the cheaper form).

    A randomized range finder: a sample of rank_guess plus oversampling
    columns, grown (by as many again, the earlier products kept) until its
    smallest singular value is below the threshold. The singular values
    come from the small Gram matrix of the projected block (an eigenproblem
    of the sample's size, not an SVD of the block's width). No power
    iteration: the error is of the threshold's order, not below it
    (measured: 1.1 to 2.8 times it on a sphere's couplings), which the
    tests' 0.01-degree bound on the commands covers with a tenfold margin.
    """
    p, q = block.shape
    width = min(rank_guess + _OVERSAMPLING, p, q)
    sample = block @ rng.standard_normal((q, width))
    while True:
        basis, _ = np.linalg.qr(sample)
        projected = basis.T @ block                                   # (k, q): block ~ basis @ projected
        values, vectors = np.linalg.eigh(projected @ projected.T)     # ascending: squared singular values
        if width >= min(p, q) or values[0] <= threshold ** 2:
            break
        if width >= min(p, q) / 2 + _OVERSAMPLING:   # its rank is past half: not worth factoring
            return None
        extra = min(width, min(p, q) - width)
        sample = np.concatenate([sample, block @ rng.standard_normal((q, extra))], axis=1)
        width += extra
    keep = vectors[:, values > threshold ** 2]
    if keep.shape[1] >= min(p, q) / 2:             # not worth factoring
        return None
    return basis @ keep, keep.T @ projected


def _coupling(block: np.ndarray, threshold: float, rng: np.random.Generator,
              rank_guess: int) -> tuple[np.ndarray, np.ndarray]:
    """A node's coupling as two factors: :func:`low_rank`'s, or the block itself beside an identity."""
    factors = low_rank(block, threshold, rng, rank_guess)
    if factors is not None:
        return factors
    p, q = block.shape
    return (block, np.eye(q)) if q <= p else (np.eye(p), block)


def norm_estimate(m: np.ndarray) -> float:
    """The 2-norm of a square matrix by power iteration on m^T m from a fixed start."""
    v = np.ones(len(m)) / np.sqrt(len(m))
    norm = 0.0
    for _ in range(_POWER_ITERATIONS):
        w = m.T @ (m @ v)
        norm = float(np.sqrt(np.linalg.norm(w)))
        v = w / np.linalg.norm(w)
    return norm


class Assembler:
    """Blocks of A for ``panels`` (in the order given: build_tree gives them in tree order): each panel's
    influence plus, with ``ground``, its ground image's; far_factor as PanelSolver's (None: exact, numpy)."""

    def __init__(self, panels: Panels, ground: bool, far_factor: float | None):
        self.panels = panels
        self.sources = [panels, panels.mirrored()] if ground else [panels]
        self.far_factor = far_factor
        self.kernels = compiled_kernels() if far_factor is not None else None
        self._targets = (np.ascontiguousarray(panels.centroids.T), np.ascontiguousarray(panels.normals.T))

    def block(self, rows: tuple[int, int], columns: tuple[int, int], diagonal: bool = False) -> np.ndarray:
        """A[rows, columns] (float64): ranges [start, stop) of the tree order; ``diagonal``: a_ii = 1/2."""
        out = np.empty((rows[1] - rows[0], columns[1] - columns[0]))
        if self.kernels is not None:
            span_c = np.array(columns, dtype=np.int64)
            for copy, sources in enumerate(self.sources):
                def part(first: int, last: int, add: bool = copy > 0, sources: Panels = sources) -> None:
                    span_r = np.array([rows[0] + first, rows[0] + last], dtype=np.int64)
                    self.kernels.normal_influence(span_r, span_c, *self._targets, sources.gauss_layout,
                                                  self.far_factor ** 2, min(QUADRATURE_FACTOR, self.far_factor) ** 2,
                                                  add, out[first:last], *sources.layout)

                in_threads(len(out), part, _ROWS_PER_THREAD)
                if copy == 0 and diagonal:
                    out[np.diag_indices(len(out))] = 0.5
            return out
        targets = self.panels.take(np.arange(*rows))
        for copy, sources in enumerate(self.sources):
            part = panel_normal_influence(targets, sources.take(np.arange(*columns)), self.far_factor)
            if copy == 0:
                out[...] = part
                if diagonal:
                    out[np.diag_indices(len(out))] = 0.5
            else:
                out += part
        return out


def _solve(node: _Node, rhs: np.ndarray) -> np.ndarray:
    """(k, n_node) densities for right-hand sides rhs (k, n_node), rows: sigma = rhs @ A_node^-T (float64)."""
    if node.children is None:
        return rhs @ node.leaf_inverse_t
    first, second = node.children
    cut = first.stop - node.start
    out = np.empty_like(rhs)
    out[:, :cut] = _solve(first, rhs[:, :cut])
    out[:, cut:] = _solve(second, rhs[:, cut:])
    low = np.concatenate([out[:, cut:] @ node.q2, out[:, :cut] @ node.q1], axis=1)
    out -= low @ node.update
    return out


def build_tree(panels: Panels, labels: np.ndarray, *, ground: bool, far_factor: float | None = FAR_FIELD_FACTOR,
               tolerance: float = TOLERANCE, leaf: int = LEAF_PANELS,
               progress: Progress | None = None) -> tuple[np.ndarray, _Node]:
    """(order, root): the factorization of A for ``panels`` (given order; ``labels`` their bodies)."""
    order, root = panel_tree(panels.centroids, labels, leaf)
    assembler = Assembler(panels.take(order), ground, far_factor)
    nodes = _post_order(root)
    leaves = [node for node in nodes if node.children is None]
    rng = np.random.default_rng(0)                 # the randomized range finder, deterministic
    scale = 0.0
    for done, node in enumerate(leaves):
        block = assembler.block((node.start, node.stop), (node.start, node.stop), diagonal=True)
        scale = max(scale, norm_estimate(block))
        node.leaf_inverse_t = np.ascontiguousarray(np.linalg.inv(block).T)
        if progress:
            progress("leaves", done + 1, len(leaves))
    threshold = tolerance * scale
    inner = [node for node in nodes if node.children is not None]
    for done, node in enumerate(inner):
        first, second = node.children
        span_1, span_2 = (first.start, first.stop), (second.start, second.stop)
        # a node's couplings have about 1 to 2 times its halves' ranks (measured): a guess that rarely resamples
        guess = max([_RANK_GUESS] + [int(1.5 * max(c.ranks)) for c in node.children if c.children])
        p1, q2t = _coupling(assembler.block(span_1, span_2), threshold, rng, guess)   # A_12 ~ P_1 Q_2^T
        p2, q1t = _coupling(assembler.block(span_2, span_1), threshold, rng, guess)   # A_21 ~ P_2 Q_1^T
        w1t, w2t = _solve(first, p1.T), _solve(second, p2.T)                          # (A_1^-1 P_1)^T, ...
        ra, rb = len(p1.T), len(p2.T)
        s = np.eye(ra + rb)
        s[:ra, ra:] = q2t @ w2t.T
        s[ra:, :ra] = q1t @ w1t.T
        wt = np.zeros((ra + rb, node.stop - node.start))
        cut = first.stop - node.start
        wt[:ra, :cut] = w1t
        wt[ra:, cut:] = w2t
        node.q1, node.q2 = np.ascontiguousarray(q1t.T), np.ascontiguousarray(q2t.T)
        node.update = np.linalg.solve(s.T, wt)                                        # S^-T W^T
        node.ranks = (ra, rb)
        if progress:
            progress("couplings", done + 1, len(inner))
    return order, root


def compiled_apply(rhs: np.ndarray, size: int, kernel_arrays: tuple) -> np.ndarray | None:
    """A program's (kernel_arrays: program, data, rank) sigma for rhs (k, size) by flow.compiled.compressed_apply,
    for up to COMPILED_ROWS rows where numba is here; else None (the caller's numpy products).

    Raises ValueError for rhs of another shape (the kernel reads unchecked).
    """
    if np.ndim(rhs) != 2 or np.shape(rhs)[1] != size:
        raise ValueError(f"rhs must have shape (k, {size}), got {np.shape(rhs)}")
    compiled = compiled_kernels() if len(rhs) <= COMPILED_ROWS else None
    if compiled is None:
        return None
    return compiled.compressed_apply(np.ascontiguousarray(rhs, dtype=SINGLE), *kernel_arrays)


class HierarchicalInverse:
    """sigma = rhs @ A^-T for many right-hand sides (float32, tree order), flow.compiled's program and numpy's.

    Attributes: order (n,) the tree's panel order (apply's columns follow
    it), bounds the leaves' column offsets, size, stored (float32 numbers
    kept; n^2 for a dense inverse), rank (low-rank columns of the program),
    kernel_arrays (program, data, rank) for flow.compiled.compressed_apply.
    """

    def __init__(self, order: np.ndarray, root: _Node):
        self.order = order
        self.size = len(order)
        nodes = _post_order(root)
        self.bounds = np.array([0] + [node.stop for node in nodes if node.children is None])
        program, pieces, offset, column = [], [], 0, 0

        def add(source: int, source_column: int, target: int, target_column: int, matrix: np.ndarray) -> None:
            nonlocal offset
            program.append((source, source_column, matrix.shape[0], target, target_column, matrix.shape[1], offset))
            pieces.append(np.ascontiguousarray(matrix, dtype=SINGLE).reshape(-1))
            offset += matrix.size

        for node in nodes:
            if node.children is None:
                add(FROM_RHS, node.start, INTO_RESULT, node.start, node.leaf_inverse_t)
                continue
            first, second = node.children
            ra, rb = node.q2.shape[1], node.q1.shape[1]
            add(FROM_RESULT, second.start, INTO_LOW, column, node.q2)
            add(FROM_RESULT, first.start, INTO_LOW, column + ra, node.q1)
            add(FROM_LOW, column, INTO_RESULT, node.start, -node.update)
            column += ra + rb
        self.rank = column
        self.program = np.array(program, dtype=np.int64).reshape(-1, 7)
        self.data = np.concatenate(pieces) if pieces else np.zeros(0, dtype=SINGLE)
        self.stored = int(self.data.size)
        self.kernel_arrays = (self.program, self.data, self.rank)

    def apply(self, rhs: np.ndarray) -> np.ndarray:
        """rhs (k, n) float32 in tree order -> sigma (k, n) float32 in tree order."""
        compiled = compiled_apply(rhs, self.size, self.kernel_arrays)
        return compiled if compiled is not None else self._products(np.asarray(rhs, dtype=SINGLE))

    def _products(self, rhs: np.ndarray) -> np.ndarray:
        """The program in numpy for rhs (k, n) float32: a product into a slot no earlier one wrote (a leaf's
        rows, a node's low-rank columns: the program writes each once) is stored, into one written is added."""
        # transposed (panels x right-hand sides): every slice a product reads or writes is contiguous
        rhs_t = np.ascontiguousarray(rhs.T)
        low = np.empty((self.rank, len(rhs)), dtype=SINGLE)
        out = np.empty_like(rhs_t)
        buffers = {FROM_RHS: rhs_t, FROM_LOW: low, FROM_RESULT: out}
        for source, source_column, p, target, target_column, q, offset in self.program:
            block = self.data[offset:offset + p * q].reshape(p, q).T
            into = (low if target == INTO_LOW else out)[target_column:target_column + q]
            product = block @ buffers[source][source_column:source_column + p]
            if source == FROM_LOW:
                into += product                       # a node's update of what its halves solved
            else:
                into[...] = product                   # a leaf's solve, or a node's low-rank products: first writes
        return np.ascontiguousarray(out.T)


class HierarchicalSolver(PanelGeometry):
    """flow.solver.PanelSolver's densities without its dense matrix: the tree factorization (float64).

    triangles, ground, far_factor as PanelSolver's (far_factor None: the
    exact kernel everywhere, in numpy); progress as build_tree's.
    Attributes besides PanelGeometry's: bodies (n,) each panel's body (by
    shared vertices), order (the tree's panel order), ranks (each node's two).
    """

    def __init__(self, triangles: np.ndarray, *, ground: bool = False,
                 far_factor: float | None = FAR_FIELD_FACTOR, tolerance: float = TOLERANCE,
                 leaf: int = LEAF_PANELS, progress: Progress | None = None):
        super().__init__(triangles, ground=ground, far_factor=far_factor)
        self.bodies = body_labels(self.panels.vertices)
        self.order, self._root = build_tree(self.panels, self.bodies, ground=self.ground, far_factor=far_factor,
                                            tolerance=tolerance, leaf=leaf, progress=progress)
        nodes = _post_order(self._root)
        self.ranks = [node.ranks for node in nodes if node.children is not None]
        log.debug("hierarchical solve: %d panels, %d leaves, largest coupling rank %d", len(self),
                  len(nodes) - len(self.ranks), max((max(r) for r in self.ranks), default=0))

    def solve_rhs(self, rhs: np.ndarray) -> np.ndarray:
        """Densities for right-hand sides: rhs (n,) or (k, n) -> sigma (n,) or (k, n), m/s (float64)."""
        if self._root is None:
            raise RuntimeError("the float64 factorization was released")
        rhs = np.asarray(rhs, dtype=float)
        n = len(self)
        if rhs.shape[-1] != n or rhs.ndim not in (1, 2):
            raise ValueError(f"rhs must have shape ({n},) or (k, {n}), got {rhs.shape}")
        rows = np.atleast_2d(rhs)
        out = np.empty_like(rows)
        out[:, self.order] = _solve(self._root, rows[:, self.order])
        return out[0] if rhs.ndim == 1 else out

    def inverse_transpose(self, chunk: int = 512) -> np.ndarray:
        """(n, n) float32 A^-T in the panels' given order, from the tree's float32 form, ``chunk`` rows a solve.

        About 0.3 n^3 flops (the factors hold about 15 % of n^2 numbers), not the dense path's 8/3 n^3;
        float32 keeps about 1e-6 of it, far below the truncation.
        """
        program = self.inverse()
        n = len(self)
        rank = np.empty(n, dtype=np.intp)
        rank[self.order] = np.arange(n)                                  # panel -> its place in the tree
        out = np.empty((n, n), dtype=SINGLE)
        for start in range(0, n, chunk):
            rows = np.zeros((min(chunk, n - start), n), dtype=SINGLE)
            rows[np.arange(len(rows)), rank[start:start + len(rows)]] = 1.0
            out[start:start + len(rows), self.order] = program.apply(rows)
        return out

    def inverse(self, release: bool = False) -> HierarchicalInverse:
        """The per-step float32 form of the factorization (tree order); ``release``: then :meth:`release`."""
        if self._root is None:
            raise RuntimeError("the float64 factorization was released")
        inverse = HierarchicalInverse(self.order, self._root)
        if release:
            self.release()
        return inverse

    def release(self) -> None:
        """Drop the float64 factorization (half the memory, and of a cached response): :meth:`solve_rhs`,
        :meth:`inverse_transpose` and :meth:`inverse` then raise RuntimeError."""
        self._root = None
