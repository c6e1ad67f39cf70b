"""Compiled kernels (numba) for a step of a few vehicles: the numpy path's arithmetic without its per-call cost.

A guidance step of three drones among a thousand panels is a few hundred
small numpy calls of 1 to 2 us each, so the interpreter, not the
arithmetic, sets its cost. Each kernel here does the work of one numpy
function (its twin, which tests/test_compiled.py holds it to) in one call:

* :func:`right_hand_sides` -- batched.PointInfluence.right_hand_sides, in
  float64 from direct differences, stored as float32 (:func:`point_influence`
  its unit rows alone, for many points);
* :func:`compressed_apply` -- hierarchical.HierarchicalInverse.apply, its
  nested updates flattened into one program of products (float32, as the
  numpy path);
* :func:`normal_influence` -- kernel.panel_normal_influence for a block of
  the set-up's matrix (float64; jit.in_threads splits its rows): the same three tiers;
* :func:`gauss_velocity` -- batched.PanelField.velocity: three Gauss points
  per panel from float32 differences (at least QUADRATURE_FACTOR radii
  long), the pairs closer than that by :func:`exact_velocity` (float64,
  kernel.exact_kernel for one pair);
* :func:`vehicle_onsets` -- guidance's vehicles' sources on each other
  (guidance.Onsets for a few vehicles);
* :func:`coupled_flow` -- guidance's whole coupled flow from these, in one call.

It also holds the kernels of flow.compiled_guidance (the command law's two
halves, the surface guard's screen and exact distance), so that the module
jit.compiled_kernels() gives has every kernel. Whatever a kernel here calls
is in this file: numba's cache of a kernel is checked against its own
file's source only.

The right-hand sides, the solve and the coupled flow are used for at most
batched.COMPILED_ROWS vehicles per call: for more, the numpy path's matrix
products (BLAS) are faster. The Gauss-point field and the unit influences
serve any number, their rows split between threads (jit.in_threads).
jit.compiled_kernels() gives this module, or None where the environment
says PGFLOW_JIT=off or numba is missing: every step then runs in numpy.

Numba compiles the kernels on first use and keeps the machine code in its
cache (``__pycache__`` beside this file, or NUMBA_CACHE_DIR): a fresh install
pays the compilation (about 6 s) once, later processes load it (about 0.2 s,
:func:`warm_up`). This module imports numba, so it is imported only when a
step first needs it.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .common import (COINCIDENT_SQ, FOUR_PI, FROM_LOW, FROM_RESULT, FROM_RHS, INTO_LOW, INTO_RESULT, JIT_OPTIONS,
                     MIN_DISTANCE_SQ)
from .compiled_guidance import box_distance, command, near_bodies, signed_distance, stall
from .kernel import SERIES_TERMS, SERIES_U_MAX, Panels

#: Sums over thousands of sources may be reassociated (vectorised): the
#: order then depends on the CPU's vector width, not on the inputs, so a step
#: stays deterministic on a machine, to round-off across machines.
_SUMS = {**JIT_OPTIONS, "fastmath": {"reassoc"}}


@numba.njit(**JIT_OPTIONS)
def exact_velocity(x, j, centroids, normals, areas, radii_sq, edge_normals, edge_lengths, offsets, slack, work):
    """(3,) exact unit-density velocity of panel j at the point x (3,): kernel.exact_kernel for one pair.

    The panel arrays are Panels.layout (component-first, panel axis last);
    work : (9, 3) float scratch, whose row 8 is returned (no allocation per pair).
    """
    bc, r, gap, dot, weight, out = work[0], work[1], work[2], work[3], work[4], work[8]
    b = work[5:8]                                     # b[k] = x - p_k
    for d in range(3):
        bc[d] = x[d] - centroids[d, j]
    for k in range(3):
        for d in range(3):
            b[k, d] = bc[d] - offsets[k, d, j]
        r[k] = math.sqrt(b[k, 0] * b[k, 0] + b[k, 1] * b[k, 1] + b[k, 2] * b[k, 2])
    ref = math.sqrt(bc[0] * bc[0] + bc[1] * bc[1] + bc[2] * bc[2] + radii_sq[j])
    for k in range(3):
        # ref - r_k = (ref^2 - r_k^2) / (ref + r_k), a numerator free of cancellation
        gap[k] = ((2.0 * (bc[0] * offsets[k, 0, j] + bc[1] * offsets[k, 1, j] + bc[2] * offsets[k, 2, j])
                   + slack[k, j]) / (ref + r[k]))
    for k in range(3):
        n = (k + 1) % 3                               # edge k runs from p_k to p_k+1
        s = r[k] + r[n]
        dot[k] = b[k, 0] * b[n, 0] + b[k, 1] * b[n, 1] + b[k, 2] * b[n, 2]
        rr = r[k] * r[n]
        if dot[k] >= 0.0:                             # t = r r' + b.b', by the form without cancellation
            t = rr + dot[k]
        else:
            c0 = b[k, 1] * b[n, 2] - b[k, 2] * b[n, 1]
            c1 = b[k, 2] * b[n, 0] - b[k, 0] * b[n, 2]
            c2 = b[k, 0] * b[n, 1] - b[k, 1] * b[n, 0]
            t = (c0 * c0 + c1 * c1 + c2 * c2) / (rr - dot[k])
        length = edge_lengths[k, j]
        u = length / s
        if u <= SERIES_U_MAX:                         # far from the edge: atanh(u) - u from its series
            u2 = u * u
            series = 1.0 / (2 * SERIES_TERMS + 1)
            for term in range(SERIES_TERMS - 1, 0, -1):
                series *= u2
                series += 1.0 / (2 * term + 1)
            excess = series * u2 * u
        else:
            excess = 0.5 * math.log1p(length * (s + length) / t) - u
        weight[k] = (gap[k] + gap[n]) / (s * ref) + 2.0 * excess / length
    # Van Oosterom & Strackee: tan(Omega / 2) = b1.(b2 x b3) / denominator, b1.(b2 x b3) = 2 A h
    triple = 2.0 * areas[j] * (bc[0] * normals[0, j] + bc[1] * normals[1, j] + bc[2] * normals[2, j])
    triple += 0.0                                     # -0.0 -> +0.0: a point on the panel gets the n-side limit
    denom = r[0] * r[1] * r[2] + dot[0] * r[2] + dot[1] * r[0] + dot[2] * r[1]
    omega = 2.0 * math.atan2(triple, denom)
    for d in range(3):
        out[d] = ((weight[0] * edge_normals[0, d, j] + weight[1] * edge_normals[1, d, j]
                   + weight[2] * edge_normals[2, d, j]) + omega * normals[d, j]) / FOUR_PI
    return out


@numba.njit(**_SUMS)
def gauss_velocity(x, shifted, sigma, gauss, weight, near_sq, centroids, normals, areas, radii_sq, edge_normals,
                   edge_lengths, offsets, slack):
    """(m, 3) velocity at points of panels with per-point densities: PanelField.velocity for a few points.

    x : (m, 3) float points, m; shifted : the same less PanelField's origin
    sigma : (m, n) float32 densities, one row per point
    gauss : (3 Gauss points, 3, s) float32, shifted, of the s = copies * n sources
    weight : (n,) float32, area / (3 * 4 pi); near_sq : (s,) float32, m^2
    then the sources' Panels.layout (world coordinates, float).
    A (point, source) pair whose first Gauss point is closer than near_sq
    gets the exact kernel (float64), the others three point sources, from
    float32 differences (at least QUADRATURE_FACTOR panel radii long, so
    they keep 1e-6 of their length; the sum is float32 too).
    """
    m, n = sigma.shape
    count = gauss.shape[2]
    out = np.zeros((m, 3))
    floor = np.float32(MIN_DISTANCE_SQ)
    near = np.empty(count, dtype=np.bool_)
    work = np.empty((9, 3))
    for i in range(m):
        x0, x1, x2 = np.float32(shifted[i, 0]), np.float32(shifted[i, 1]), np.float32(shifted[i, 2])
        for s in range(count):
            d0, d1, d2 = x0 - gauss[0, 0, s], x1 - gauss[0, 1, s], x2 - gauss[0, 2, s]
            near[s] = d0 * d0 + d1 * d1 + d2 * d2 < near_sq[s]
        v0 = v1 = v2 = np.float32(0.0)
        for first in range(0, count, n):                # the panels, then their images
            for p in range(n):
                s = first + p
                strength = np.float32(0.0) if near[s] else sigma[i, p] * weight[p]
                for q in range(3):
                    d0, d1, d2 = x0 - gauss[q, 0, s], x1 - gauss[q, 1, s], x2 - gauss[q, 2, s]
                    dist_sq = d0 * d0 + d1 * d1 + d2 * d2
                    dist_sq = dist_sq if dist_sq > floor else floor
                    f = strength / (dist_sq * math.sqrt(dist_sq))
                    v0 += f * d0
                    v1 += f * d1
                    v2 += f * d2
        e0 = e1 = e2 = 0.0
        for s in range(count):
            if near[s]:
                u = exact_velocity(x[i], s, centroids, normals, areas, radii_sq, edge_normals, edge_lengths,
                                   offsets, slack, work)
                density = np.float64(sigma[i, s % n])
                e0 += density * u[0]
                e1 += density * u[1]
                e2 += density * u[2]
        out[i, 0], out[i, 1], out[i, 2] = np.float64(v0) + e0, np.float64(v1) + e1, np.float64(v2) + e2
    return out


@numba.njit(**JIT_OPTIONS)
def normal_influence(rows, columns, targets, target_normals, gauss, far_sq, exact_sq, add, out,
                     centroids, normals, areas, radii_sq, edge_normals, edge_lengths, offsets, slack):
    """out (rows, columns) = (or += if ``add``) n_i . v_j(c_i): kernel.panel_normal_influence for one block.

    rows, columns : (2,) int64 ranges [start, stop) of the targets (centroids
    targets (3, m), unit normals target_normals (3, m)) and of the sources
    (their Panels.layout, and gauss (3 Gauss points, 3, s) float); a pair
    farther than far_sq panel radii squared is a point source, one within
    exact_sq the exact kernel, between them three Gauss-point sources (the
    tiers as numpy's, but a pair exactly on a tier's boundary, which regular
    meshes have, may take the other rule: numpy's distances come from a
    matrix product, these from direct differences). Each
    row is first filled as point sources in one branch-free (vectorised)
    pass, then its close pairs redone. Serial and free of the GIL: callers
    split the rows between threads (jit.in_threads; numba's own threads
    would not survive a fork, which the tests' fuzzer does).
    """
    start, stop = rows[0], rows[1]
    first, last = columns[0], columns[1]
    scale = areas / FOUR_PI
    work = np.empty((9, 3))
    x = np.empty(3)
    row = np.empty(last - first)
    near = np.empty(last - first, dtype=np.bool_)
    for a in range(stop - start):
        i = start + a
        for d in range(3):
            x[d] = targets[d, i]
        n0, n1, n2 = target_normals[0, i], target_normals[1, i], target_normals[2, i]
        x0, x1, x2 = x[0], x[1], x[2]                    # scalars: the loads leave the vectorised loop
        for b in range(last - first):
            j = first + b
            d0, d1, d2 = x0 - centroids[0, j], x1 - centroids[1, j], x2 - centroids[2, j]
            dist_sq = d0 * d0 + d1 * d1 + d2 * d2
            row[b] = (n0 * d0 + n1 * d1 + n2 * d2) * scale[j] / (dist_sq * math.sqrt(dist_sq))
            near[b] = dist_sq <= far_sq * radii_sq[j]
        for b in range(last - first):
            if not near[b]:
                continue
            j = first + b
            d0, d1, d2 = x0 - centroids[0, j], x1 - centroids[1, j], x2 - centroids[2, j]
            dist_sq = d0 * d0 + d1 * d1 + d2 * d2
            if dist_sq <= exact_sq * radii_sq[j]:
                u = exact_velocity(x, j, centroids, normals, areas, radii_sq, edge_normals, edge_lengths, offsets,
                                   slack, work)
                row[b] = n0 * u[0] + n1 * u[1] + n2 * u[2]
            else:
                value = 0.0
                for q in range(3):
                    e0, e1, e2 = x[0] - gauss[q, 0, j], x[1] - gauss[q, 1, j], x[2] - gauss[q, 2, j]
                    g_sq = e0 * e0 + e1 * e1 + e2 * e2
                    if g_sq > 0.0:
                        value += (n0 * e0 + n1 * e1 + n2 * e2) / (g_sq * math.sqrt(g_sq))
                row[b] = value * scale[j] / 3.0
        if add:
            for b in range(last - first):
                out[a, b] += row[b]
        else:
            for b in range(last - first):
                out[a, b] = row[b]


@numba.njit(**JIT_OPTIONS)
def right_hand_sides(goals, strengths, sources, vehicles, mirror_goals, ground, centroids, normals):
    """(N, n) float32 right-hand sides: -q_k I(g_k) - sum_j vehicles[k, j] I(s_j), images as asked.

    goals (N, 3), sources (M, 3): float, shifted as the centroids (3, n)
    (the shift's z = 0, so ground images are mirrors in z); strengths (N,)
    the goal sinks' q; vehicles (N, M) the sources' strengths per vehicle
    (M = 0: none, whatever sources holds); normals (3, n). I(s)_i = n_i . (c_i - s) / (4 pi |c_i - s|^3),
    plus the same for the image (s_x, s_y, -s_z): for the goals if
    ``mirror_goals``, for the sources if ``ground``.
    """
    count, n, m = len(goals), centroids.shape[1], vehicles.shape[1]
    unit = np.empty((m, n))
    for j in range(m):
        _influence_row(sources[j], ground, centroids, normals, unit[j])
    row = np.empty(n)
    out = np.empty((count, n), dtype=np.float32)
    for k in range(count):
        _influence_row(goals[k], mirror_goals, centroids, normals, row)
        q = strengths[k]
        for i in range(n):
            row[i] *= -q
        for j in range(m):
            strength = vehicles[k, j]
            if strength != 0.0:
                source_row = unit[j]
                for i in range(n):
                    row[i] -= strength * source_row[i]
        for i in range(n):
            out[k, i] = row[i]
    return out


@numba.njit(**JIT_OPTIONS)
def point_influence(points, mirror, centroids, normals, out):
    """out (m, n) float32 = I(points[k]) (+ I(image) if ``mirror``): batched.PointInfluence.with_images.

    points (m, 3) float, shifted as the centroids (3, n); normals (3, n). In
    float64 from direct differences, stored as float32.
    """
    row = np.empty(centroids.shape[1])
    for k in range(len(points)):
        _influence_row(points[k], mirror, centroids, normals, row)
        for i in range(len(row)):
            out[k, i] = row[i]


@numba.njit(**JIT_OPTIONS)
def _influence_row(point, mirror, centroids, normals, out):
    """out (n,) = I(point) (+ I(image) if ``mirror``): a unit point source's normal velocity at the centroids."""
    p0, p1, p2 = point[0], point[1], point[2]
    cx, cy, cz = centroids[0], centroids[1], centroids[2]
    nx, ny, nz = normals[0], normals[1], normals[2]
    for i in range(len(out)):
        d0, d1, d2 = cx[i] - p0, cy[i] - p1, cz[i] - p2
        dist_sq = d0 * d0 + d1 * d1 + d2 * d2
        dist_sq = dist_sq if dist_sq > MIN_DISTANCE_SQ else MIN_DISTANCE_SQ
        out[i] = (nx[i] * d0 + ny[i] * d1 + nz[i] * d2) / (FOUR_PI * dist_sq * math.sqrt(dist_sq))
    if mirror:
        for i in range(len(out)):
            d0, d1, d2 = cx[i] - p0, cy[i] - p1, cz[i] + p2
            dist_sq = d0 * d0 + d1 * d1 + d2 * d2
            dist_sq = dist_sq if dist_sq > MIN_DISTANCE_SQ else MIN_DISTANCE_SQ
            out[i] += (nx[i] * d0 + ny[i] * d1 + nz[i] * d2) / (FOUR_PI * dist_sq * math.sqrt(dist_sq))


@numba.njit(**JIT_OPTIONS)
def compressed_apply(rhs, program, data, rank):
    """(k, n) float32 rhs @ A^-T by hierarchical.HierarchicalInverse's program.

    program : (P, 7) int64 rows (source, source column, p, target, target
    column, q, data offset): add source[:, column:column + p] @ the block
    (p, q) stored row-major at data[offset:] into the target's q columns;
    the source is rhs, the low-rank products (k, rank) or the result as it
    stands, the target those products or the result (common.FROM_*,
    INTO_*). Every target starts at zero; rows run in order.
    """
    k, n = rhs.shape
    low = np.zeros((k, rank), dtype=np.float32)
    out = np.zeros((k, n), dtype=np.float32)
    for t in range(len(program)):
        source_kind, source_column, p, target_kind, target_column, q, offset = program[t]
        if source_kind == FROM_LOW:
            _accumulate(low, source_column, p, out, target_column, q, data, offset)
        elif source_kind == FROM_RESULT:
            _accumulate(out, source_column, p, low, target_column, q, data, offset)
        elif target_kind == INTO_LOW:
            _accumulate(rhs, source_column, p, low, target_column, q, data, offset)
        else:
            _accumulate(rhs, source_column, p, out, target_column, q, data, offset)
    return out


@numba.njit(**JIT_OPTIONS, fastmath={"contract"})
def _accumulate(source, source_column, p, target, target_column, q, data, offset):
    """target[:, target_column:+q] += source[:, source_column:+p] @ the block (p, q) at data[offset:].

    Four block rows at a time, read once for all k rows (which keep them in
    L1): the target rows are loaded and stored a quarter as often; products
    and sums fused (FMA).
    """
    k = source.shape[0]
    a = 0
    while a + 3 < p:
        base = offset + a * q
        d0, d1 = data[base:base + q], data[base + q:base + 2 * q]
        d2, d3 = data[base + 2 * q:base + 3 * q], data[base + 3 * q:base + 4 * q]
        for r in range(k):
            c0, c1 = source[r, source_column + a], source[r, source_column + a + 1]
            c2, c3 = source[r, source_column + a + 2], source[r, source_column + a + 3]
            target_row = target[r, target_column:target_column + q]
            for b in range(q):
                target_row[b] += (c0 * d0[b] + c1 * d1[b]) + (c2 * d2[b] + c3 * d3[b])
        a += 4
    while a < p:
        d0 = data[offset + a * q:offset + (a + 1) * q]
        for r in range(k):
            c0 = source[r, source_column + a]
            target_row = target[r, target_column:target_column + q]
            for b in range(q):
                target_row[b] += c0 * d0[b]
        a += 1




@numba.njit(**JIT_OPTIONS)
def coupled_flow(x, goals, radii, target_strength, vehicle_strength, ground, mirror_goals, freestream,
                 origin, centroids, normals, program, data, rank, freestream_sigma, gauss, weight, near_sq,
                 panel_centroids, panel_normals, areas, radii_sq, edge_normals, edge_lengths, offsets, slack):
    """(N, 3) total flow at each of a few vehicles x (N, 3) going to goals (N, 3): guidance's coupled step in one call.

    The free stream (3,), each goal's sink -target_strength d^3 (and its
    image if ``mirror_goals``), the other vehicles' sources (Eq. 8, radii
    (N,), with images if ``ground``) and the buildings' response: the
    right-hand sides at the centroids (3, n) with normals (3, n), shifted by
    origin (3,), solved by the compressed program, plus freestream_sigma
    (n,), and evaluated by :func:`gauss_velocity` on its arrays.
    """
    count = len(x)
    strengths = np.empty(count)
    for k in range(count):
        t0, t1, t2 = x[k, 0] - goals[k, 0], x[k, 1] - goals[k, 1], x[k, 2] - goals[k, 2]
        d = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        strengths[k] = -target_strength * (d * d * d)
    vehicles, vehicle_flow = vehicle_onsets(x, radii, vehicle_strength, ground)
    shifted = x - origin
    rhs = right_hand_sides(goals - origin, strengths, shifted, vehicles, mirror_goals, ground, centroids, normals)
    sigma = compressed_apply(rhs, program, data, rank)
    for k in range(count):
        for i in range(sigma.shape[1]):
            sigma[k, i] += freestream_sigma[i]
    response = gauss_velocity(x, shifted, sigma, gauss, weight, near_sq, panel_centroids, panel_normals, areas,
                              radii_sq, edge_normals, edge_lengths, offsets, slack)
    out = np.empty((count, 3))
    for k in range(count):
        for d in range(3):
            out[k, d] = freestream[d] + target_strength * (goals[k, d] - x[k, d]) / FOUR_PI
        if mirror_goals:
            d0, d1, d2 = x[k, 0] - goals[k, 0], x[k, 1] - goals[k, 1], x[k, 2] + goals[k, 2]
            dist_sq = d0 * d0 + d1 * d1 + d2 * d2
            if dist_sq > COINCIDENT_SQ:
                f = strengths[k] / (FOUR_PI * dist_sq * math.sqrt(dist_sq))
                out[k, 0] += f * d0
                out[k, 1] += f * d1
                out[k, 2] += f * d2
        for d in range(3):
            out[k, d] += vehicle_flow[k, d]
            out[k, d] += response[k, d]
    return out


@numba.njit(**JIT_OPTIONS)
def vehicle_onsets(x, radii, vehicle_strength, ground):
    """(strengths (n, n), flow (n, 3)): guidance.Onsets._interact_direct for vehicles x (n, 3), radii (n,).

    strengths[k, j] = vehicle_strength / max(d_kj, r_k + r_j)^3 (0 on the
    diagonal); flow[k] is the velocity of those sources (and their ground
    images if ``ground``) at x_k, none from within 1 micrometre.
    """
    n = len(x)
    strengths = np.zeros((n, n))
    flow = np.zeros((n, 3))
    for k in range(n):
        v0 = v1 = v2 = 0.0
        for j in range(n):
            if j == k:
                continue
            d0, d1, d2 = x[k, 0] - x[j, 0], x[k, 1] - x[j, 1], x[k, 2] - x[j, 2]
            separation_sq = d0 * d0 + d1 * d1 + d2 * d2
            contact = radii[k] + radii[j]
            cube = max(separation_sq, contact * contact)
            cube *= math.sqrt(cube)
            strength = vehicle_strength / cube
            strengths[k, j] = strength
            if separation_sq > COINCIDENT_SQ:
                f = strength / (separation_sq * math.sqrt(separation_sq))
                v0, v1, v2 = v0 + f * d0, v1 + f * d1, v2 + f * d2
            if ground:
                d2 = x[k, 2] + x[j, 2]                          # to the image (x_j, y_j, -z_j)
                dist_sq = d0 * d0 + d1 * d1 + d2 * d2
                if dist_sq > COINCIDENT_SQ:
                    f = strength / (dist_sq * math.sqrt(dist_sq))
                    v0, v1, v2 = v0 + f * d0, v1 + f * d1, v2 + f * d2
        flow[k, 0], flow[k, 1], flow[k, 2] = v0 / FOUR_PI, v1 / FOUR_PI, v2 / FOUR_PI
    return strengths, flow


def warm_up() -> None:
    """Compile every kernel, or load it from numba's cache, on a tiny problem (jit.load_compiled does,
    once per process): the set-up, not a first step, pays."""
    panels = Panels.from_triangles(np.array([[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]]]))
    x = np.array([[0.2, 0.2, 1.1]])
    one32 = np.ones(1, dtype=np.float32)
    influence = (np.ascontiguousarray(panels.centroids.T), np.ascontiguousarray(panels.normals.T))
    program = (np.array([[FROM_RHS, 0, 1, INTO_RESULT, 0, 1, 0]], dtype=np.int64), one32, 0)
    field = (np.ascontiguousarray(panels.gauss_points.transpose(1, 2, 0), dtype=np.float32), one32, one32,
             *panels.layout)
    coupled_flow(x, x + 1.0, np.ones(1), 1.0, 1.0, True, True, np.zeros(3), np.zeros(3), *influence, *program,
                 one32, *field)
    gauss_velocity(x, x, np.ones((1, 1), dtype=np.float32), *field)
    right_hand_sides(x, np.ones(1), x, np.ones((1, 1)), True, True, *influence)
    point_influence(x, True, *influence, np.empty((1, 1), dtype=np.float32))
    compressed_apply(np.ones((1, 1), dtype=np.float32), *program)
    block = np.empty((1, 1))
    span = np.array([0, 1], dtype=np.int64)
    normal_influence(span, span, influence[0], influence[1], panels.gauss_layout, 100.0, 9.0, False, block,
                     *panels.layout)
    vehicle_onsets(x, np.ones(1), 1.0, True)
    distance, _, _, _ = stall(x, x + 1.0, x, 1.0, 1.0, 0.5)
    command(x, x, distance, 1.0, 1.0, 1.0)
    box_distance(x, np.zeros((1, 2, 3)))
    near_bodies(x, np.zeros((1, 2, 3)), np.ones((3, 1)), np.zeros(1), np.zeros(1, dtype=np.int64), 1.0)
    three = np.ones(3)
    signed_distance(x, np.zeros(3), np.ones((3, 10)), three, three, three, three, three, np.zeros(1), np.ones((1, 3)),
                    np.ones((1, 3, 3)), np.ones((1, 3, 3)))
