"""The per-step fast path: many vehicles' onsets, densities and flows as float32 matrix products.

Two pieces, each exact to float32 round-off or to a stated bound:

* :class:`PointInfluence` -- the normal velocity at panel centroids of
  unit point sources (one per row), the right-hand sides' building block;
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

from .common import FOUR_PI, MIN_DISTANCE_SQ
from .elements import ground_images
from .jit import compiled_kernels, in_threads
from .kernel import FAR_FIELD_FACTOR, QUADRATURE_FACTOR, Panels, exact_kernel

SINGLE = np.float32

#: Float32 (point, source) elements per chunk: 128 kB per temporary, so a
#: chunk's half-dozen temporaries stay in a core's L2 cache.
_CHUNK_ELEMENTS = 1 << 15

#: Up to this many points (vehicles) per call, and sources per right-hand
#: side, the compiled right-hand sides and solve of flow.compiled do the
#: work; above it the matrix products (BLAS) are faster. (The compiled field
#: and unit influences serve any number of points.)
COMPILED_ROWS = 16

#: PanelField.velocity's compiled points are split between threads in parts of at least this many.
_POINTS_PER_THREAD = 8


def body_labels(triangles: np.ndarray) -> np.ndarray:
    """(n,) int: the connected component (body) of each triangle (n, 3, 3), by shared vertices."""
    n = len(triangles)
    _, vertex = np.unique(triangles.reshape(-1, 3), axis=0, return_inverse=True)
    vertex = vertex.reshape(-1)
    faces = np.repeat(np.arange(n), 3)
    incidence = scipy.sparse.coo_matrix((np.ones(3 * n), (faces, n + vertex)), shape=(n + vertex.max() + 1,) * 2)
    _, labels = scipy.sparse.csgraph.connected_components(incidence, directed=False)
    return labels[:n]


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
        """(m, n) float32: :meth:`__call__` for points (m, 3), plus their ground images' if ``mirror``.

        Compiled (float64 differences, split between threads) where numba is here, else numpy's float32.
        """
        compiled = compiled_kernels() if self.origin[2] == 0.0 else None   # it mirrors the shifted points
        if compiled is not None:
            shifted = np.ascontiguousarray(np.asarray(points, dtype=float).reshape(-1, 3) - self.origin)
            out = np.empty((len(shifted), self.count), dtype=SINGLE)

            def part(first: int, last: int) -> None:
                compiled.point_influence(shifted[first:last], mirror, *self.kernel_arrays, out[first:last])

            in_threads(len(shifted), part, _POINTS_PER_THREAD)
            return out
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
        compiled = compiled_kernels() if not far else None
        if compiled is not None:                       # faster than the products at any count (measured)
            x = np.ascontiguousarray(points, dtype=float)
            if x.ndim != 2 or x.shape[1] != 3 or np.shape(sigma) != (len(x), self.count):   # read unchecked
                raise ValueError(f"points (m, 3) and sigma (m, {self.count}) expected, got {x.shape} and "
                                 f"{np.shape(sigma)}")
            shifted, sigma = x - self.origin, np.ascontiguousarray(sigma, dtype=SINGLE)
            if len(x) < 2 * _POINTS_PER_THREAD:
                return compiled.gauss_velocity(x, shifted, sigma, *self.kernel_arrays)
            out = np.empty((len(x), 3))

            def part(first: int, last: int) -> None:
                out[first:last] = compiled.gauss_velocity(x[first:last], shifted[first:last], sigma[first:last],
                                                          *self.kernel_arrays)

            in_threads(len(x), part, _POINTS_PER_THREAD)
            return out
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
