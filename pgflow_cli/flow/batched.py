"""The per-step fast path: many vehicles' onsets, densities and flows as float32 matrix products.

Three pieces, each exact to float32 round-off or to a stated bound:

* :class:`PointInfluence` -- the normal velocity at panel centroids of
  unit point sources (one per row), the right-hand sides' building block;
* :class:`CompressedInverse` -- A^-T (sigma = rhs @ A^-T) in blocks of
  nearby panels: the diagonal blocks dense, the off-diagonal ones (panels of
  different bodies or far parts of one) by their truncated SVD, whose ranks
  are a few percent of the block sizes (measured: 3 to 7 at 1e-5 between
  buildings 3 m apart; 16 % of A^-T kept for ten buildings), so one step's
  solve costs a fraction of the dense product;
* :class:`PanelField` -- the velocity of every panel (and its ground image)
  at many points, each point with its own densities: every panel as three
  point sources at its degree-2 Gauss points, a matrix product over all
  pairs (0.21 % per panel at 3 panel radii, falling as (radius / distance)^4),
  the exact kernel for the pairs closer than that (:class:`NearPairs`); or,
  far from every panel, each panel as one point source at its centroid.

Coordinates are shifted to an origin inside the scene before rounding to
float32, so that distances keep their relative precision. All loops are over
fixed-size chunks of points or over blocks of panels, never over single
panels or points.
"""

from __future__ import annotations


import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from .common import FOUR_PI, FROM_LOW, FROM_RHS, INTO_LOW, INTO_RESULT, MIN_DISTANCE_SQ
from .elements import ground_images
from .jit import compiled_kernels
from .kernel import FAR_FIELD_FACTOR, QUADRATURE_FACTOR, Panels, exact_kernel

SINGLE = np.float32

#: Float32 (point, source) elements per chunk: 128 kB per temporary, so a
#: chunk's half-dozen temporaries stay in a core's L2 cache.
_CHUNK_ELEMENTS = 1 << 15

#: Off-diagonal blocks are truncated where their singular values fall below
#: this fraction of the largest singular value of A^-1 (cond(A) is of order
#: 2 to 10, so the densities keep about this relative accuracy: a direction
#: error of order 1e-5 rad, far inside the coupled path's 0.01 degree).
#: Measured on paper_s3_city (1154 panels): 36 % of A^-T kept, against 51 %
#: at 1e-6, and the per-step product is bound by reading those numbers.
COMPRESSION_TOLERANCE = 1e-5

#: Most panels per block of the compressed inverse: bodies larger than this
#: are bisected (their halves' coupling is of higher rank, but still low).
BLOCK_PANELS = 384

#: Bodies smaller than BLOCK_PANELS / this are pooled into shared blocks.
_SMALL_BODY_FRACTION = 8

#: Randomized range finder for an off-diagonal block: a first guess of its
#: rank plus oversampling; blocks whose rank reaches it are sampled twice as much.
_RANK_GUESS = 24
_OVERSAMPLING = 8


#: Up to this many points (vehicles) per call, and sources per right-hand
#: side, the compiled kernels of flow.compiled do the work; above it the
#: matrix products (BLAS) below are faster.
COMPILED_ROWS = 16


def body_labels(triangles: np.ndarray) -> np.ndarray:
    """(n,) int: the connected component (body) of each triangle (n, 3, 3), by shared vertices."""
    n = len(triangles)
    _, vertex = np.unique(triangles.reshape(-1, 3), axis=0, return_inverse=True)
    vertex = vertex.reshape(-1)
    faces = np.repeat(np.arange(n), 3)
    incidence = scipy.sparse.coo_matrix((np.ones(3 * n), (faces, n + vertex)), shape=(n + vertex.max() + 1,) * 2)
    _, labels = scipy.sparse.csgraph.connected_components(incidence, directed=False)
    return labels[:n]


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


#: Power iterations for the 2-norm of A^-1 (a few suffice: only its order of magnitude sets the truncation).
_POWER_ITERATIONS = 10


def _norm_estimate(m: np.ndarray) -> float:
    """The 2-norm of a square matrix by power iteration on m^T m from a fixed start."""
    v = np.ones(len(m)) / np.sqrt(len(m))
    norm = 0.0
    for _ in range(_POWER_ITERATIONS):
        w = m.T @ (m @ v)
        norm = float(np.sqrt(np.linalg.norm(w)))
        v = w / np.linalg.norm(w)
    return norm


def _low_rank(block: np.ndarray, threshold: float, rng: np.random.Generator):
    """(left (p, r), right (r, q)) with left @ right within ``threshold`` (2-norm) of block, or None if dense is cheaper.

    A randomized range finder whose sample doubles until it holds the block's
    rank, given up (dense) once that rank could not beat storing the block: no
    full SVD (measured in one process on one 5628-panel body: 10-12 s to
    compress its A^-T this way, 20-39 s with a full SVD where the first guess
    fell short; the same 12.7 % of A^-T kept).
    """
    p, q = block.shape
    dense_rank = p * q / (p + q)
    guess = min(_RANK_GUESS + _OVERSAMPLING, p, q)
    while True:
        basis, _ = np.linalg.qr(block @ rng.standard_normal((q, guess)))
        u, s, vt = np.linalg.svd(basis.T @ block, full_matrices=False)
        if guess >= min(p, q) or s[-1] <= threshold:
            break
        if guess >= dense_rank:
            return None
        guess = min(2 * guess, p, q)
    rank = int(np.count_nonzero(s > threshold))
    if rank * (p + q) >= p * q:
        return None
    return basis @ (u[:, :rank] * s[:rank]), vt[:rank]


class CompressedInverse:
    """sigma = rhs @ A^-T for many right-hand sides, from A^-T in compressed blocks (float32).

    inverse_t : (n, n) float, A^-T
    blocks : index arrays partitioning range(n) (e.g. :func:`panel_blocks`)
    tolerance : relative truncation of the off-diagonal blocks

    Works in block order: ``order`` (n,) lists the panels block by block,
    :meth:`apply` takes and returns arrays whose columns follow it.
    Attributes: order, bounds (blocks + 1,) column offsets, stored (float32
    numbers kept; n^2 for the dense inverse).
    """

    def __init__(self, inverse_t: np.ndarray, blocks: list[np.ndarray], tolerance: float = COMPRESSION_TOLERANCE):
        self.order = np.concatenate(blocks)
        self.bounds = np.concatenate([[0], np.cumsum([len(b) for b in blocks])])
        self.size = len(self.order)
        m = np.asarray(inverse_t)[np.ix_(self.order, self.order)]
        threshold = tolerance * _norm_estimate(m)
        rng = np.random.default_rng(0)                # the randomized range finder, deterministic
        count = len(blocks)
        dense: dict[int, list[tuple[int, np.ndarray]]] = {i: [] for i in range(count)}
        left: list[list[np.ndarray]] = [[] for _ in range(count)]
        right: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(count)]
        self.stored = 0
        for j in range(count):
            rows = slice(self.bounds[j], self.bounds[j + 1])
            for i in range(count):
                block = m[rows, self.bounds[i]:self.bounds[i + 1]]
                factors = None if i == j else _low_rank(block, threshold, rng)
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
        compiled = compiled_kernels() if len(rhs) <= COMPILED_ROWS else None
        if compiled is not None:
            if np.ndim(rhs) != 2 or np.shape(rhs)[1] != self.size:      # the kernel reads unchecked
                raise ValueError(f"rhs must have shape (k, {self.size}), got {np.shape(rhs)}")
            return compiled.compressed_apply(np.ascontiguousarray(rhs, dtype=SINGLE), *self.kernel_arrays)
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


def _chunks(count: int, width: int):
    rows = max(1, _CHUNK_ELEMENTS // max(width, 1))
    for start in range(0, count, rows):
        yield slice(start, min(start + rows, count))


def _lifted(points: np.ndarray) -> np.ndarray:
    """(m, 5) float32 rows (x, y, z, |x|^2, 1): with :func:`_distance_columns`, squared distances in one product."""
    return np.column_stack([points, np.einsum("md,md->m", points, points), np.ones(len(points))]).astype(SINGLE)


def _distance_columns(points: np.ndarray) -> np.ndarray:
    """(5, p) float32 columns (-2 y, 1, |y|^2): _lifted(x) @ this = |x - y|^2 for every pair."""
    return np.ascontiguousarray(np.column_stack([-2.0 * points, np.ones(len(points)),
                                                 np.einsum("pd,pd->p", points, points)]).T, dtype=SINGLE)


class PointInfluence:
    """Normal velocity at panel centroids of unit point sources: the right-hand sides' building block.

    centroids, normals : (n, 3) float (m; unit), origin : (3,) the float32 shift.
    Calling with sources (m, 3) m returns (m, n) float32: entry (k, i) is
    n_i . (c_i - s_k) / (4 pi |c_i - s_k|^3).
    """

    def __init__(self, centroids: np.ndarray, normals: np.ndarray, origin: np.ndarray):
        c = centroids - origin
        self.origin = origin
        self._distance = _distance_columns(c)                                        # (5, n)
        # (s, |s|^2, 1) @ this = (c - s) . n / (4 pi)
        self._offset = np.ascontiguousarray(np.column_stack([-normals, np.zeros(len(c)),
                                                             np.einsum("nd,nd->n", c, normals)]).T / FOUR_PI,
                                            dtype=SINGLE)
        #: for flow.compiled: the shifted centroids (3, n) and the normals (3, n), float64
        self.kernel_arrays = (np.ascontiguousarray(c.T, dtype=float), np.ascontiguousarray(normals.T, dtype=float))
        self.count = len(c)

    def __call__(self, sources: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        s = _lifted(np.asarray(sources, dtype=float) - self.origin)
        out = np.empty((len(s), self.count), dtype=SINGLE) if out is None else out
        for rows in _chunks(len(s), self.count):
            dist_sq = s[rows] @ self._distance
            np.maximum(dist_sq, SINGLE(MIN_DISTANCE_SQ), out=dist_sq)
            cube = np.sqrt(dist_sq)
            cube *= dist_sq
            np.divide(s[rows] @ self._offset, cube, out=out[rows])
        return out

    def with_images(self, points: np.ndarray, mirror: bool) -> np.ndarray:
        """(m, n) float32: :meth:`__call__` for points (m, 3), plus their ground images' if ``mirror``."""
        if not mirror:
            return self(points)
        both = self(np.concatenate([points, ground_images(points)]))
        return np.add(both[:len(points)], both[len(points):], out=both[:len(points)])

    def right_hand_sides(self, goals: np.ndarray, strengths: np.ndarray, sources: np.ndarray,
                         vehicles: np.ndarray | None, *, mirror_goals: bool, ground: bool) -> np.ndarray:
        """(N, n) float32: -q_k I(g_k) - sum_j vehicles[k, j] I(s_j), each vehicle's onset's normal flow.

        goals (N, 3), strengths (N,) the goal sinks' q, sources (M, 3) m;
        vehicles (N, M) the sources' strengths for each vehicle, or None;
        the goals' ground images added if ``mirror_goals``, the sources' if ``ground``.
        """
        compiled = compiled_kernels() if max(len(goals), len(sources)) <= COMPILED_ROWS else None
        if compiled is not None:
            if vehicles is None:                   # no vehicle sources: none are read
                sources, vehicles = np.zeros((0, 3)), np.zeros((len(goals), 0))
            if np.shape(vehicles) != (len(goals), len(sources)) or np.shape(strengths) != (len(goals),):
                raise ValueError(f"strengths ({len(goals)},) and vehicles ({len(goals)}, {len(sources)}) expected, "
                                 f"got {np.shape(strengths)} and {np.shape(vehicles)}")   # the kernel reads unchecked
            return compiled.right_hand_sides(np.asarray(goals, dtype=float) - self.origin,
                                             np.asarray(strengths, dtype=float),
                                             np.asarray(sources, dtype=float) - self.origin,
                                             np.ascontiguousarray(vehicles, dtype=float), mirror_goals, ground,
                                             *self.kernel_arrays)
        rhs = self.with_images(goals, mirror_goals)
        rhs *= (-np.asarray(strengths)).astype(SINGLE)[:, None]
        if vehicles is not None:
            rhs -= vehicles.astype(SINGLE, copy=False) @ self.with_images(sources, ground)
        return rhs


class _PointSet:
    """Point sources standing in for panels: positions (p, 3) shifted, float32; each panel's weight per point."""

    def __init__(self, points: np.ndarray, per_panel: int, weight: np.ndarray):
        self.points = np.ascontiguousarray(points, dtype=SINGLE)
        self.distance = _distance_columns(points)
        self.per_panel = per_panel
        self.weight = weight.astype(SINGLE)


class PanelField:
    """Velocity of unit-density panels (and their ground images) at many points, each with its own densities.

    panels : the panels solved for (n); ground : add each panel's mirror
    image about z = 0 carrying the same density; origin : (3,) float32 shift.
    Every panel acts as three point sources of a third of its area at its
    degree-2 Gauss points, in one matrix product over all pairs; pairs closer
    than QUADRATURE_FACTOR radii (measured from its first Gauss point) get
    the exact kernel instead. With ``far=True`` each panel is one point
    source at its centroid: for points beyond ``far_distance`` of every
    panel's centroid (``far_factor`` panel radii; at FAR_FIELD_FACTOR
    <= 0.5 % per panel, growing as (radius / distance)^2 closer).
    """

    def __init__(self, panels: Panels, ground: bool, origin: np.ndarray, far_factor: float = FAR_FIELD_FACTOR):
        sources = panels.concatenate(panels.mirrored()) if ground else panels
        self.count = len(panels)
        self.sources = sources
        self.origin = origin
        copies = 2 if ground else 1
        # columns ordered Gauss point q, then source (panels, then images)
        gauss = (sources.gauss_points - origin).transpose(1, 0, 2).reshape(-1, 3)
        self._gauss = _PointSet(gauss, 3 * copies, panels.areas / (3.0 * FOUR_PI))
        self._centroids = _PointSet(sources.centroids - origin, copies, panels.areas / FOUR_PI)
        self._near_sq = ((QUADRATURE_FACTOR * sources.radii) ** 2).astype(SINGLE)
        self.far_distance = far_factor * float(sources.radii.max())
        #: for flow.compiled.gauss_velocity: the Gauss points (3 points, 3, sources) shifted, float32,
        #: their weights, the near distances and the sources' layout
        self.kernel_arrays = (np.ascontiguousarray((sources.gauss_points - origin).transpose(1, 2, 0), dtype=SINGLE),
                              self._gauss.weight, self._near_sq, *sources.layout)

    def velocity(self, points: np.ndarray, sigma: np.ndarray, *, far: bool = False) -> np.ndarray:
        """points (m, 3) m, sigma (m, n) densities (float32, one row per point) -> (m, 3) float, m/s."""
        compiled = compiled_kernels() if len(points) <= COMPILED_ROWS and not far else None
        if compiled is not None:
            x = np.ascontiguousarray(points, dtype=float)
            if x.ndim != 2 or x.shape[1] != 3 or np.shape(sigma) != (len(x), self.count):   # read unchecked
                raise ValueError(f"points (m, 3) and sigma (m, {self.count}) expected, got {x.shape} and "
                                 f"{np.shape(sigma)}")
            return compiled.gauss_velocity(x, x - self.origin, np.ascontiguousarray(sigma, dtype=SINGLE),
                                           *self.kernel_arrays)
        out, near = self.velocity_apart(points, sigma, far=far)
        if len(near.rows):
            out += near.correction(len(out))
        return out

    def velocity_apart(self, points: np.ndarray, sigma: np.ndarray, *, far: bool = False) -> tuple[np.ndarray, "NearPairs"]:
        """:meth:`velocity` without the near pairs (their Gauss points left out), and those pairs (to add exactly
        in bulk)."""
        x = np.asarray(points, dtype=float)
        shifted = x - self.origin
        lifted = _lifted(shifted)
        sigma = np.asarray(sigma, dtype=SINGLE)
        out = np.empty((len(x), 3))
        near_rows, near_sources = [], []
        s = len(self.sources)
        sources = self._centroids if far else self._gauss
        for rows in _chunks(len(x), len(sources.points)):
            dist_sq = lifted[rows] @ sources.distance
            if not far:
                i, j = np.nonzero(dist_sq[:, :s] < self._near_sq)
                near_rows.append(i + rows.start)
                near_sources.append(j)
            np.maximum(dist_sq, SINGLE(MIN_DISTANCE_SQ), out=dist_sq)
            weight = np.sqrt(dist_sq)
            weight *= dist_sq
            per_panel = weight.reshape(len(dist_sq), sources.per_panel, self.count)
            np.divide((sigma[rows] * sources.weight)[:, None, :], per_panel, out=per_panel)   # sigma a / r^3
            if not far and len(i):
                # near pairs get the exact kernel alone: their float32 distances are the least precise
                weight[i[:, None], j[:, None] + s * np.arange(3)] = 0.0
            out[rows] = shifted[rows] * weight.sum(axis=1, dtype=float)[:, None] - weight @ sources.points
        if near_rows:
            i, j = np.concatenate(near_rows), np.concatenate(near_sources)
        else:
            i = j = np.zeros(0, dtype=np.intp)
        return out, NearPairs(self.sources, x[i], i, j, sigma[i, j % self.count].astype(float))


class NearPairs:
    """(point, source panel) pairs closer than QUADRATURE_FACTOR radii, with their densities.

    sources : the Panels indexed by ``panel``; points (p, 3) m; rows (p,)
    the output row of each pair; sigma (p,) its density. :meth:`join` pools
    pairs of several fields (each with its own sources) for one bulk correction.
    """

    def __init__(self, sources: Panels, points: np.ndarray, rows: np.ndarray, panel: np.ndarray, sigma: np.ndarray):
        self.sources, self.points, self.rows, self.panel, self.sigma = sources, points, rows, panel, sigma

    @staticmethod
    def join(parts: list[tuple["NearPairs", np.ndarray, int]], sources: Panels) -> "NearPairs":
        """Pairs of several fields as one: parts of (pairs, output rows of its points, offset of its
        sources within ``sources``)."""
        parts = [(p, rows, offset) for p, rows, offset in parts if len(p.rows)]
        if not parts:
            empty = np.zeros(0, dtype=np.intp)
            return NearPairs(sources, np.zeros((0, 3)), empty, empty, np.zeros(0))
        return NearPairs(sources, np.concatenate([p.points for p, _, _ in parts]),
                         np.concatenate([rows[p.rows] for p, rows, _ in parts]),
                         np.concatenate([p.panel + offset for p, _, offset in parts]),
                         np.concatenate([p.sigma for p, _, _ in parts]))

    def correction(self, count: int) -> np.ndarray:
        """(count, 3): the exact velocity of every pair times its density, summed per row."""
        change = exact_kernel(self.points.T, *self.sources.layout_at(self.panel)).T * self.sigma[:, None]  # (p, 3)
        out = np.zeros((count, 3))
        for d in range(3):
            out[:, d] = np.bincount(self.rows, weights=change[:, d], minlength=count)
        return out
