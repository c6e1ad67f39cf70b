"""The constant-density triangle source: exact velocity and its far field.

Fluid convention: a unit source density on a flat triangle T induces

    v(x) = 1/(4 pi) * integral over T of (x - y) / |x - y|^3 dA(y),

which in closed form is (vertices p1, p2, p3 counter-clockwise seen from the
normal n, b_k = x - p_k, r_k = |b_k|, edge k from p_k to p_k+1 of length d_k
with in-plane outward unit normal nu_k)

    v(x) = 1/(4 pi) * [ sum_k L_k nu_k + Omega(x) n ],
    L_k = ln((r_k + r_k+1 + d_k) / (r_k + r_k+1 - d_k)),

Omega being the solid angle of the triangle seen from x, positive on the n
side (Van Oosterom & Strackee's atan2 form).

Far from the panel the three log terms almost cancel (sum_k d_k nu_k = 0), so
summing them as written loses about log10(r / panel size) digits. Instead the
sum is rewritten exactly as

    sum_k d_k nu_k [ 2 / s_k - 2 / S + (2 / d_k) (atanh(u_k) - u_k) ],

with s_k = r_k + r_k+1, u_k = d_k / s_k, S = 2 sqrt(r_c^2 + rho^2) (r_c the
distance to the centroid, rho the panel radius; any S works because
sum_k d_k nu_k = 0), where 2/s_k - 2/S is formed from differences of
distances computed without cancellation and atanh(u) - u from its series
when u is small. The result keeps full relative precision from the panel
surface out to 1e6 panel sizes and beyond.

Away from a panel cheaper forms are accurate enough (<= 0.5 % per panel,
measured): beyond FAR_FIELD_FACTOR panel radii a point source at the
centroid, between QUADRATURE_FACTOR and FAR_FIELD_FACTOR three point sources
at Gauss points; :func:`panel_velocity`, :func:`induced_velocity` and
:func:`panel_normal_influence` (a panel method's influence matrix) use these
tiers unless asked for the exact kernel everywhere.

All functions are vectorised over points and panels; none loops in Python
over either (only over fixed-size chunks, to bound memory).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .common import FOUR_PI, distance_sq, inverse_cube

#: Beyond this many panel radii (centroid-to-farthest-vertex distances), a
#: panel is replaced by a point source of strength sigma * area at its
#: centroid. Measured (tests/test_flow_kernel.py): worst relative error per
#: panel 0.48 % at 10 radii, over all directions and random triangles down to
#: needles; the error falls as (radius / distance)^2 (2.5 % at 4 radii).
FAR_FIELD_FACTOR = 10.0

#: Between this many panel radii and FAR_FIELD_FACTOR, a panel acts as three
#: point sources of strength sigma * area / 3 at the points of the degree-2
#: Gauss rule (barycentric 2/3, 1/6, 1/6); closer, the exact kernel is used.
#: Measured (tests/test_flow_kernel.py): worst relative error per panel
#: 0.21 % at 3 radii, falling as (radius / distance)^3 (the rule integrates
#: the panel's moments up to the quadrupole exactly).
QUADRATURE_FACTOR = 3.0

_GAUSS_BARYCENTRIC = np.array([[4.0, 1.0, 1.0], [1.0, 4.0, 1.0], [1.0, 1.0, 4.0]]) / 6.0

#: Up to this u = d_k / (r_k + r_k+1), atanh(u) - u is summed from its series
#: (6 terms reach 1e-19 relative at u = 0.02); above it, from the logarithm,
#: whose absolute error there is below 1e-14 of the panel's velocity.
SERIES_U_MAX = 0.02
SERIES_TERMS = 6

#: (point, panel) pairs per chunk: bounds the kernel's ~60 temporaries to
#: 0.5 MB each (they stay in cache).
_CHUNK_PAIRS = 1 << 16

#: (point, panel) pairs per block of the point-source far field: 8 MB per
#: (rows, n) temporary, so big matrices are built block by block in cache.
_FAR_CHUNK_PAIRS = 1 << 20

#: A triangle with double area below this fraction of its longest edge squared is degenerate.
_DEGENERATE_RATIO = 1e-12

_NEXT = np.array([1, 2, 0])


@dataclass(frozen=True, eq=False)
class Panels:
    """Flat triangular panels and everything about them the kernel reuses.

    Build with :meth:`from_triangles`. Attributes (n panels):
        vertices : (n, 3, 3) float, vertices p1, p2, p3 per panel, m
        centroids : (n, 3) float, m
        normals : (n, 3) float, unit normals along (p2 - p1) x (p3 - p1)
        areas : (n,) float, m^2
        radii : (n,) float, largest centroid-to-vertex distance, m
        gauss_points : (n, 3, 3) float, the 3 points of the degree-2 Gauss rule, m
        gauss_layout : (3 points, 3, n) float, the same component-first
        layout : the same geometry component-first (last axis = panel), as the
            kernel consumes it: centroids (3, n), normals (3, n), areas (n,),
            radii^2 (n,), d_k nu_k (3 edges, 3, n), d_k (3, n),
            p_k - centroid (3 vertices, 3, n), radius^2 - |p_k - centroid|^2 (3, n)
    """

    vertices: np.ndarray
    centroids: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    radii: np.ndarray
    gauss_points: np.ndarray
    gauss_layout: np.ndarray
    layout: tuple

    @classmethod
    def from_triangles(cls, triangles: np.ndarray) -> "Panels":
        """Build from triangles (n, 3, 3) float; raises ValueError on a degenerate one."""
        tri = np.ascontiguousarray(triangles, dtype=float)
        if tri.ndim != 3 or tri.shape[1:] != (3, 3):
            raise ValueError(f"triangles must have shape (n, 3, 3), got {tri.shape}")
        centroids = tri.mean(axis=1)
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        double_area = np.linalg.norm(cross, axis=1)
        edges = tri[:, _NEXT] - tri
        edge_lengths = np.linalg.norm(edges, axis=2)
        # a triangle whose area is round-off relative to its edges has no normal
        degenerate = double_area <= _DEGENERATE_RATIO * np.max(edge_lengths, axis=1, initial=0.0) ** 2
        if np.any(degenerate):
            raise ValueError(f"{int(degenerate.sum())} degenerate (zero-area) triangles, "
                             f"first at index {int(np.argmax(degenerate))}")
        normals = cross / double_area[:, None]
        offsets = tri - centroids[:, None, :]
        offset_sq = np.einsum("nkd,nkd->nk", offsets, offsets)
        radii_sq = offset_sq.max(axis=1)
        areas = 0.5 * double_area
        edge_normals = np.cross(edges, normals[:, None, :])
        gauss = np.einsum("qk,nkd->nqd", _GAUSS_BARYCENTRIC, tri)
        layout = (np.ascontiguousarray(centroids.T), np.ascontiguousarray(normals.T), areas, radii_sq,
                  np.ascontiguousarray(edge_normals.transpose(1, 2, 0)),
                  np.ascontiguousarray(edge_lengths.T),
                  np.ascontiguousarray(offsets.transpose(1, 2, 0)),
                  np.ascontiguousarray((radii_sq[:, None] - offset_sq).T))
        return cls(vertices=tri, centroids=centroids, normals=normals, areas=areas,
                   radii=np.sqrt(radii_sq), gauss_points=gauss,
                   gauss_layout=np.ascontiguousarray(gauss.transpose(1, 2, 0)), layout=layout)

    def __len__(self) -> int:
        return len(self.areas)

    def take(self, index) -> "Panels":
        """The panels at ``index`` (an integer or boolean index array)."""
        return Panels.from_triangles(self.vertices[index])

    def mirrored(self) -> "Panels":
        """Mirror images about z = 0, vertex order reversed so normals stay outward."""
        tri = self.vertices[:, ::-1].copy()
        tri[..., 2] *= -1.0
        return Panels.from_triangles(tri)

    def concatenate(self, other: "Panels") -> "Panels":
        """These panels followed by ``other``'s."""
        return Panels.from_triangles(np.concatenate([self.vertices, other.vertices]))

    def layout_at(self, index) -> tuple:
        """The layout indexed on its panel axis (a panel index array, or (None, slice))."""
        return tuple(a[..., index] if not isinstance(index, tuple) else a[(Ellipsis, *index)]
                     for a in self.layout)


def _atanh_minus_identity(u: np.ndarray) -> np.ndarray:
    """atanh(u) - u for 0 <= u <= SERIES_U_MAX, from its series (no cancellation)."""
    u2 = u * u
    series = np.full_like(u, 1.0 / (2 * SERIES_TERMS + 1))
    for j in range(SERIES_TERMS - 1, 0, -1):
        series *= u2
        series += 1.0 / (2 * j + 1)
    return series * u2 * u


def exact_kernel(x, centroids, normals, areas, radii_sq, edge_normals, edge_lengths, offsets, slack):
    """Exact unit-density velocity, component-wise.

    x : (3, ...) point coordinates; the panel arrays are component-first too
    (centroids (3, ...), normals (3, ...), edge_normals (3 edges, 3, ...),
    offsets (3 vertices, 3, ...), edge_lengths and slack (3, ...), areas and
    radii_sq (...)), all broadcasting to one shape (...) of (point, panel)
    pairs. Returns (3, ...) velocity per unit density. Each line works on all
    three vertices (or edges) at once, so a few pairs cost few numpy calls.
    """
    b_c = [x[d] - centroids[d] for d in range(3)]
    b = [b_c[d] - offsets[:, d] for d in range(3)]                   # component d of x - p_k, (3 vertices, ...)
    r = np.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
    ref = np.sqrt(b_c[0] * b_c[0] + b_c[1] * b_c[1] + b_c[2] * b_c[2] + radii_sq)
    # ref - r_k = (ref^2 - r_k^2) / (ref + r_k), a numerator free of cancellation
    gap = (2.0 * (b_c[0] * offsets[:, 0] + b_c[1] * offsets[:, 1] + b_c[2] * offsets[:, 2]) + slack) / (ref + r)
    bn = [component[_NEXT] for component in b]                       # x - p_k+1: edge k runs from p_k to p_k+1
    r_next = r[_NEXT]
    s = r + r_next
    dot = b[0] * bn[0] + b[1] * bn[1] + b[2] * bn[2]
    rr = r * r_next
    with np.errstate(divide="ignore", invalid="ignore"):
        # t = r r' + b.b' = (s - d)(s + d) / 2, by whichever form has no cancellation
        c0 = b[1] * bn[2] - b[2] * bn[1]
        c1 = b[2] * bn[0] - b[0] * bn[2]
        c2 = b[0] * bn[1] - b[1] * bn[0]
        t = np.where(dot >= 0.0, rr + dot, (c0 * c0 + c1 * c1 + c2 * c2) / (rr - dot))
        u = edge_lengths / s
        excess = 0.5 * np.log1p(edge_lengths * (s + edge_lengths) / t) - u
        if u.size and u.min() <= SERIES_U_MAX:    # far from the edge (never for near pairs): the series
            excess = np.where(u <= SERIES_U_MAX, _atanh_minus_identity(np.minimum(u, SERIES_U_MAX)), excess)
        weight = (gap + gap[_NEXT]) / (s * ref) + 2.0 * excess / edge_lengths
    # Van Oosterom & Strackee: tan(Omega / 2) = b1.(b2 x b3) / denominator, b1.(b2 x b3) = 2 A h
    triple = 2.0 * areas * (b_c[0] * normals[0] + b_c[1] * normals[1] + b_c[2] * normals[2])
    triple += 0.0  # turns -0.0 into +0.0: a point on the panel gets the n-side limit
    denom = r[0] * r[1] * r[2] + dot[0] * r[2] + dot[1] * r[0] + dot[2] * r[1]
    omega = 2.0 * np.arctan2(triple, denom)
    return np.stack([((weight * edge_normals[:, d]).sum(axis=0) + omega * normals[d]) / FOUR_PI for d in range(3)])


def _row_chunks(m: int, n: int, pairs: int = _CHUNK_PAIRS):
    """Slices of at most ``pairs // n`` rows (at least one) covering range(m)."""
    rows = max(1, pairs // max(n, 1))
    for start in range(0, m, rows):
        yield slice(start, min(start + rows, m))


def _pair_chunks(count: int):
    for start in range(0, count, _CHUNK_PAIRS):
        yield slice(start, min(start + _CHUNK_PAIRS, count))


def _as_points(points: np.ndarray) -> np.ndarray:
    x = np.asarray(points, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"points must have shape (m, 3), got {x.shape}")
    return x


def panel_velocity_exact(points: np.ndarray, panels: Panels) -> np.ndarray:
    """Exact unit-density velocity of every panel at every point.

    points : (m, 3) float, m. Returns (m, n, 3) float, m/s per unit density.
    A point on a panel gets that panel's n-side limit; on an edge or a vertex
    the velocity is infinite (inf or nan).
    """
    x = _as_points(points)
    out = np.empty((len(x), len(panels), 3))
    arrays = panels.layout_at((None, slice(None)))
    for rows in _row_chunks(len(x), len(panels)):
        out[rows] = np.moveaxis(exact_kernel(x[rows].T[:, :, None], *arrays), 0, -1)
    return out


def source_triangle_velocity(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Exact velocity of a unit constant source density on each triangle.

    points : (m, 3) float, m
    triangles : (n, 3, 3) float, vertices counter-clockwise seen from the
        outside (the normal side), m
    Returns (m, n, 3) float: the velocity at each point due to each triangle
    in the fluid convention (flow away from the sheet), m/s per unit density.
    """
    return panel_velocity_exact(points, Panels.from_triangles(triangles))


def _point_velocity(x: np.ndarray, centres: np.ndarray, strengths: np.ndarray) -> np.ndarray:
    """Point sources' velocity, pairwise; x and centres (..., 3), strengths (...)."""
    delta = x - centres
    dist = np.sqrt(np.einsum("...d,...d->...", delta, delta))
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(dist > 0.0, strengths / (FOUR_PI * dist ** 3), 0.0)
    return scale[..., None] * delta


def _close_pairs(x: np.ndarray, panels: Panels, i: np.ndarray, j: np.ndarray,
                 exact: np.ndarray) -> np.ndarray:
    """(p, 3) unit-density velocity of panel j[q] at x[i[q]]: exact where ``exact``, else 3-point Gauss."""
    out = np.empty((len(i), 3))
    e = np.nonzero(exact)[0]
    g = np.nonzero(~exact)[0]
    for chunk in _pair_chunks(len(e)):
        q = e[chunk]
        out[q] = exact_kernel(x[i[q]].T, *panels.layout_at(j[q])).T
    gauss = panels.gauss_layout
    for chunk in _pair_chunks(len(g)):
        q = g[chunk]
        xq, jq = x[i[q]].T, j[q]
        weight = panels.areas[jq] * (1.0 / (3.0 * FOUR_PI))
        total = np.zeros((3, len(q)))
        for point in gauss:                                                     # the 3 Gauss points
            delta = xq - point[:, jq]
            scale = inverse_cube(delta[0] * delta[0] + delta[1] * delta[1] + delta[2] * delta[2])
            scale *= weight
            total += scale * delta
        out[q] = total.T
    return out


def _tiers(dist_sq: np.ndarray, radii: np.ndarray, far_factor: float):
    """Masks of a (m, n) block: far (point source), and of the close pairs (i, j) those to do exactly."""
    far = dist_sq > (far_factor * radii) ** 2
    i, j = np.nonzero(~far)
    exact = dist_sq[i, j] <= (min(QUADRATURE_FACTOR, far_factor) * radii[j]) ** 2
    return far, i, j, exact


def panel_velocity(points: np.ndarray, panels: Panels, *,
                   far_factor: float | None = FAR_FIELD_FACTOR) -> np.ndarray:
    """Unit-density velocity of every panel at every point, far panels simplified.

    points : (m, 3) float, m. Returns (m, n, 3) float, m/s per unit density.
    A (point, panel) pair farther than ``far_factor`` panel radii from the
    centroid uses a point source of strength area at the centroid; between
    QUADRATURE_FACTOR and far_factor radii, three point sources at the
    degree-2 Gauss points; closer, the exact kernel. Relative error <= 0.5 %
    per panel at the default factors; ``far_factor=None`` is exact everywhere.
    """
    x = _as_points(points)
    if far_factor is None:
        return panel_velocity_exact(x, panels)
    out = _point_velocity(x[:, None, :], panels.centroids[None], panels.areas[None])
    _, i, j, exact = _tiers(distance_sq(x, panels.centroids), panels.radii, far_factor)
    out[i, j] = _close_pairs(x, panels, i, j, exact)
    return out


def induced_velocity(points: np.ndarray, panels: Panels, sigma: np.ndarray, *,
                     far_factor: float | None = FAR_FIELD_FACTOR) -> np.ndarray:
    """Velocity induced at points by panels carrying source densities sigma.

    points : (m, 3) float, m
    sigma : (n,) float, one density per panel shared by all points, or
        (m, n) float, one density vector per point (each vehicle its own), m/s
    far_factor : as in :func:`panel_velocity`; None: the exact kernel everywhere.
    Returns (m, 3) float, m/s. Never holds more than a block of (m, n, 3).
    """
    x = _as_points(points)
    sigma = np.asarray(sigma, dtype=float)
    n = len(panels)
    if sigma.shape not in ((n,), (len(x), n)):
        raise ValueError(f"sigma must have shape ({n},) or ({len(x)}, {n}), got {sigma.shape}")
    per_point = sigma.ndim == 2
    out = np.empty((len(x), 3))
    if far_factor is None:
        arrays = panels.layout_at((None, slice(None)))
        for rows in _row_chunks(len(x), n):
            unit = exact_kernel(x[rows].T[:, :, None], *arrays)        # (3, rows, n)
            out[rows] = np.einsum("dmn,mn->md", unit, np.broadcast_to(sigma[rows] if per_point else sigma,
                                                                       unit.shape[1:]))
        return out
    for rows in _row_chunks(len(x), n, _FAR_CHUNK_PAIRS):
        out[rows] = _hybrid_velocity(x[rows], panels, sigma[rows] if per_point else sigma, far_factor)
    return out


def _hybrid_velocity(x: np.ndarray, panels: Panels, sigma: np.ndarray, far_factor: float) -> np.ndarray:
    """induced_velocity for one block of points: far pairs by a matrix product, close pairs one by one."""
    dist_sq = distance_sq(x, panels.centroids)
    far, i, j, exact = _tiers(dist_sq, panels.radii, far_factor)
    weight = inverse_cube(dist_sq)
    weight *= sigma * (panels.areas / FOUR_PI)
    weight[~far] = 0.0
    out = x * weight.sum(axis=1)[:, None] - weight @ panels.centroids
    if len(i):
        close = _close_pairs(x, panels, i, j, exact)
        close *= (sigma[i, j] if sigma.ndim == 2 else sigma[j])[:, None]
        for d in range(3):
            out[:, d] += np.bincount(i, weights=close[:, d], minlength=len(x))
    return out


def panel_normal_influence(panels: Panels, sources: Panels, far_factor: float | None) -> np.ndarray:
    """(n, s) normal velocity at panels' centroids due to unit density on each source panel.

    The influence matrix of a panel method: entry (i, j) is n_i . v_j(c_i)
    (a panel's own entry included as the kernel gives it); far_factor as in
    :func:`panel_velocity`, None for the exact kernel everywhere.
    """
    x, nrm = panels.centroids, panels.normals
    if far_factor is None:
        out = np.empty((len(panels), len(sources)))
        arrays = sources.layout_at((None, slice(None)))
        for rows in _row_chunks(len(x), len(sources)):
            v = exact_kernel(x[rows].T[:, :, None], *arrays)           # (3, rows, s)
            out[rows] = np.einsum("dms,md->ms", v, nrm[rows])
        return out
    out = np.empty((len(panels), len(sources)))
    for rows in _row_chunks(len(x), len(sources), _FAR_CHUNK_PAIRS):
        xr, nr = x[rows], nrm[rows]
        dist_sq = distance_sq(xr, sources.centroids)
        block = inverse_cube(dist_sq)
        block *= np.einsum("nd,nd->n", xr, nr)[:, None] - nr @ sources.centroids.T  # (c_i - c_j) . n_i
        block *= sources.areas / FOUR_PI
        _, i, j, exact = _tiers(dist_sq, sources.radii, far_factor)
        block[i, j] = np.einsum("pd,pd->p", _close_pairs(xr, sources, i, j, exact), nr[i])
        out[rows] = block
    return out
