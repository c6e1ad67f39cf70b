"""Compiled twins (numba) of guidance's per-vehicle arithmetic outside the flow: the command law and the guard.

* :func:`stall`, :func:`command` -- the two halves of
  Guidance.commands_from_flow (guidance's _stall and _command);
* :func:`box_distance`, :func:`near_bodies` -- the surface guard's screen:
  distances to bounding boxes, and the box and hull-plane lower bounds;
* :func:`signed_distance` -- the guard's exact distance, the twin of
  geometry.ClearanceField.nearest.

flow.compiled holds these too (the module jit.compiled_kernels() gives has
every kernel) and warms them up; no kernel there calls one here, so numba's
cache, checked against each kernel's own file, never keeps a stale callee.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .common import FOUR_PI, JIT_OPTIONS, VERTICAL_SINE

_EPSILON = float(np.finfo(np.float64).eps)


@numba.njit(**JIT_OPTIONS)
def stall(x, goals, flow, target_strength, stall_ratio, cos_stall):
    """(distance (N,), attraction (N,), stall (N,), left (N, 3)): the first half of Guidance.commands_from_flow.

    distance to the goal, the goal sink's speed there, how far the flow has
    stalled (0 to 1: weak against the attraction, or pointing away from the
    goal) and the unit horizontal left of the goal direction (east where the
    goal is straight above or below).
    """
    n = len(x)
    distance, attraction, amount = np.empty(n), np.empty(n), np.zeros(n)
    left = np.zeros((n, 3))
    for k in range(n):
        t0, t1, t2 = goals[k, 0] - x[k, 0], goals[k, 1] - x[k, 1], goals[k, 2] - x[k, 2]
        d = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        distance[k] = d
        attraction[k] = target_strength * d / FOUR_PI
        scale = d if d > 0.0 else 1.0
        g0, g1, g2 = t0 / scale, t1 / scale, t2 / scale
        speed = math.sqrt(flow[k, 0] * flow[k, 0] + flow[k, 1] * flow[k, 1] + flow[k, 2] * flow[k, 2])
        if d > 0.0:
            weak = min(max(1.0 - speed / (stall_ratio * attraction[k]), 0.0), 1.0)
            backwards = 0.0
            if speed > 0.0:
                away = -(flow[k, 0] * g0 + flow[k, 1] * g1 + flow[k, 2] * g2) / speed
                backwards = min(max((away - cos_stall) / max(1.0 - cos_stall, _EPSILON), 0.0), 1.0)
            amount[k] = max(weak, backwards)
        norm = math.sqrt(g1 * g1 + g0 * g0)                      # |up x goal direction| = |(-g1, g0, 0)|
        if norm >= VERTICAL_SINE:
            left[k, 0], left[k, 1] = -g1 / norm, g0 / norm
        else:
            left[k, 0] = 1.0
    return distance, attraction, amount, left


@numba.njit(**JIT_OPTIONS)
def command(x, direction, distance, speed, braking_distance, ground_clearance):
    """(commands (N, 3), speed caps (N,)): the second half of Guidance.commands_from_flow.

    The direction (N, 3) at the speed cap speed * min(d / braking_distance, 1),
    none where it is zero; below ground_clearance the descent rate is held to
    speed * z / ground_clearance.
    """
    n = len(x)
    out = np.zeros((n, 3))
    caps = np.empty(n)
    for k in range(n):
        cap = speed * min(distance[k] / braking_distance, 1.0)
        caps[k] = cap
        norm = math.sqrt(direction[k, 0] * direction[k, 0] + direction[k, 1] * direction[k, 1]
                         + direction[k, 2] * direction[k, 2])
        scale = cap / norm if norm > 0.0 else 0.0
        for d in range(3):
            out[k, d] = direction[k, d] * scale
        floor = -speed * min(max(x[k, 2] / ground_clearance, 0.0), 1.0)
        out[k, 2] = max(out[k, 2], floor)
    return out, caps


@numba.njit(**JIT_OPTIONS)
def box_distance(points, boxes):
    """(m, b) distance from points (m, 3) to axis-aligned boxes (b, 2, 3) (low, high), 0 inside, m."""
    out = np.empty((len(points), len(boxes)))
    for i in range(len(points)):
        for b in range(len(boxes)):
            out[i, b] = _to_box(points[i], boxes[b])
    return out


@numba.njit(**JIT_OPTIONS)
def _to_box(point, box):
    """Distance from point (3,) to the box (2, 3) (low, high), 0 inside, m."""
    total = 0.0
    for d in range(3):
        gap = max(box[0, d] - point[d], point[d] - box[1, d], 0.0)
        total += gap * gap
    return math.sqrt(total)


@numba.njit(**JIT_OPTIONS)
def near_bodies(points, boxes, normals, offsets, starts, reach):
    """(m, B) bool: whether point i (of points (m, 3)) may be within reach of body b, as guidance's surface guard screens.

    Within reach of the body's box (boxes (B, 2, 3)) and of its hull planes
    (geometry.HullBounds: unit normals (3, P), offsets (P,), body b's planes
    from starts[b]), both lower bounds of the distance to the body.
    """
    m, count = len(points), len(boxes)
    out = np.zeros((m, count), dtype=np.bool_)
    for i in range(m):
        x0, x1, x2 = points[i, 0], points[i, 1], points[i, 2]
        for b in range(count):
            if _to_box(points[i], boxes[b]) >= reach:
                continue
            end = starts[b + 1] if b + 1 < count else len(offsets)
            height = -np.inf
            for p in range(starts[b], end):
                height = max(height, x0 * normals[0, p] + x1 * normals[1, p] + x2 * normals[2, p] - offsets[p])
            out[i, b] = height < reach
    return out


@numba.njit(**JIT_OPTIONS)
def signed_distance(points, origin, columns, corner_sq, corner_dot_edge, inv_edge_sq, edge_sq, inward_offset,
                    plane_offset, unit, edge_normal, vertex_normal):
    """(distance (m,), outward (m, 3)): geometry.ClearanceField.nearest for points (m, 3), from its kernel_arrays.

    The exact distance to the nearest of the field's n triangles (the foot
    of the perpendicular inside a face, else the nearest point of an edge),
    signed by the pseudo-normal of the nearest feature; outward is the unit
    gradient. The arrays are the field's, with the same names.
    """
    m, n = len(points), len(plane_offset)
    distance = np.empty(m)
    outward = np.zeros((m, 3))
    for i in range(m):
        p0, p1, p2 = points[i, 0] - origin[0], points[i, 1] - origin[1], points[i, 2] - origin[2]
        p_sq = p0 * p0 + p1 * p1 + p2 * p2
        best, best_j, best_k, best_t, best_inside, best_height = np.inf, 0, 0, 0.0, False, 0.0
        for j in range(n):
            nearest_edge, edge_k, edge_t, inside = np.inf, 0, 0.0, True
            for k in range(3):
                c = k * n + j
                to_corner_sq = (p0 * columns[0, c] + p1 * columns[1, c] + p2 * columns[2, c]) + corner_sq[c] + p_sq
                e = 3 * n + c
                along = (p0 * columns[0, e] + p1 * columns[1, e] + p2 * columns[2, e]) - corner_dot_edge[c]
                t = min(max(along * inv_edge_sq[c], 0.0), 1.0)
                to_edge_sq = to_corner_sq - (2.0 * along - t * edge_sq[c]) * t
                if to_edge_sq < nearest_edge:
                    nearest_edge, edge_k, edge_t = to_edge_sq, k, t
                w = 6 * n + c
                if (p0 * columns[0, w] + p1 * columns[1, w] + p2 * columns[2, w]) - inward_offset[c] < 0.0:
                    inside = False
            h = 9 * n + j
            height = (p0 * columns[0, h] + p1 * columns[1, h] + p2 * columns[2, h]) - plane_offset[j]
            dist_sq = height * height if inside else nearest_edge
            if dist_sq < best:
                best, best_j, best_k, best_t, best_inside, best_height = dist_sq, j, edge_k, edge_t, inside, height
        j, k, t = best_j, best_k, best_t
        if best_inside:
            normal = unit[j]
            o0, o1, o2 = best_height * unit[j, 0], best_height * unit[j, 1], best_height * unit[j, 2]
        else:
            if t <= 0.0:
                normal = vertex_normal[j, k]
            elif t >= 1.0:
                normal = vertex_normal[j, (k + 1) % 3]
            else:
                normal = edge_normal[j, k]
            c, e = k * n + j, 3 * n + k * n + j      # the foot: corner + t edge
            o0 = p0 - (-0.5 * columns[0, c] + t * columns[0, e])
            o1 = p1 - (-0.5 * columns[1, c] + t * columns[1, e])
            o2 = p2 - (-0.5 * columns[2, c] + t * columns[2, e])
        sign = -1.0 if o0 * normal[0] + o1 * normal[1] + o2 * normal[2] < 0.0 else 1.0
        distance[i] = sign * math.sqrt(max(best, 0.0))
        length = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
        if length > 0.0:
            outward[i, 0], outward[i, 1], outward[i, 2] = sign * o0 / length, sign * o1 / length, sign * o2 / length
        else:
            size = max(math.sqrt(normal[0] * normal[0] + normal[1] * normal[1] + normal[2] * normal[2]), 1e-300)
            for d in range(3):
                outward[i, d] = sign * normal[d] / size
    return distance, outward
