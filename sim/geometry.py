"""Ray casting against segments and circles, compiled with numba.

Each function returns the distance ``t >= 0`` along a ray with unit direction
``(dx, dy)`` to the first point it touches, or ``inf`` if it misses. A ray
that starts inside a circle or on a segment returns 0: the sensor is touching
the object. Tangent rays hit. A ray collinear with a segment hits the segment's
nearest point ahead of the origin.
"""

from __future__ import annotations

import math

import numba

INF = math.inf
_EPS = 1e-12


@numba.njit(cache=True, inline="always")
def ray_segment(ox, oy, dx, dy, x1, y1, x2, y2):
    """Distance along the ray (o, d) to the segment (x1, y1)-(x2, y2), or inf."""
    ex, ey = x2 - x1, y2 - y1
    px, py = x1 - ox, y1 - oy
    denom = dx * ey - dy * ex
    if abs(denom) > _EPS * (abs(ex) + abs(ey)):
        # t = tn / denom along the ray, u = un / denom along the segment; reject
        # misses by sign before paying for the division.
        tn = px * ey - py * ex
        un = px * dy - py * dx
        if denom < 0.0:
            tn, un, denom = -tn, -un, -denom
        if tn < 0.0 or un < -1e-12 * denom or un > (1.0 + 1e-12) * denom:
            return INF
        return tn / denom
    # Parallel: only a collinear segment can be hit.
    if abs(px * dy - py * dx) > 1e-9:
        return INF
    t1 = px * dx + py * dy
    t2 = (x2 - ox) * dx + (y2 - oy) * dy
    if t1 > t2:
        t1, t2 = t2, t1
    if t2 < 0.0:
        return INF
    return max(t1, 0.0)


@numba.njit(cache=True, inline="always")
def ray_circle(ox, oy, dx, dy, cx, cy, r):
    """Distance along the ray (o, d) to the circle (c, r), 0 if o is inside, or inf."""
    mx, my = ox - cx, oy - cy
    c = mx * mx + my * my - r * r
    if c <= 0.0:
        return 0.0
    b = mx * dx + my * dy
    if b > 0.0:
        return INF
    disc = b * b - c
    if disc < 0.0:
        return INF
    return -b - math.sqrt(disc)


@numba.njit(cache=True, inline="always")
def point_segment_distance(px, py, x1, y1, x2, y2):
    """Euclidean distance from a point to a segment."""
    ex, ey = x2 - x1, y2 - y1
    ll = ex * ex + ey * ey
    t = 0.0
    if ll > 0.0:
        t = ((px - x1) * ex + (py - y1) * ey) / ll
        t = min(1.0, max(0.0, t))
    qx, qy = x1 + t * ex - px, y1 + t * ey - py
    return math.sqrt(qx * qx + qy * qy)
