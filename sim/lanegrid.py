"""A fine grid over the map that remembers, per cell, the nearest lane-route segment.

Built once per world with numpy (``nearest_segments``); the kernels look a
point's cell up (``lane_cell``) instead of searching the routes. Two tables
use it: the nearest route's tangent (``progress.py``) and, per route, its
segment nearest to each cell (``world.py``), from which :func:`route_offset`
finds where a point lies along a route (the vehicles' in-path test).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from echodrive.sim.geometry import INF

LANE_CELL_M = 0.5  # [m] side of one cell
_MARGIN_M = 1.0  # [m] the grid reaches this far past the map's border


def grid_cells(half_size_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(origin (2,) [m], shape (2,) cells, centres (ny * nx, 2) [m])``, row-major in y."""
    lo = -half_size_m - _MARGIN_M
    n = math.ceil((2 * half_size_m + 2 * _MARGIN_M) / LANE_CELL_M)
    centres = lo + (np.arange(n) + 0.5) * LANE_CELL_M
    cx, cy = np.meshgrid(centres, centres)  # row iy, column ix
    q = np.stack([cx.ravel(), cy.ravel()], axis=1)
    return np.array([lo, lo], dtype=np.float64), np.array([n, n], dtype=np.int64), q


def nearest_segments(
    q: np.ndarray, p0: np.ndarray, p1: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """For each point of ``q`` (N, 2): the index of the nearest segment p0 -> p1 and its distance."""
    e = p1 - p0
    seg_len2 = (e * e).sum(axis=1)
    which = np.zeros(len(q), dtype=np.int64)
    dist = np.zeros(len(q))
    ex, ey, x0, y0 = e[:, 0], e[:, 1], p0[:, 0], p0[:, 1]
    # Chunks of points keep the (points, segments) temporaries small.
    for c0 in range(0, len(q), 4096):
        dx = q[c0 : c0 + 4096, 0, None] - x0
        dy = q[c0 : c0 + 4096, 1, None] - y0
        t = np.clip((dx * ex + dy * ey) / seg_len2, 0.0, 1.0)
        dx -= t * ex
        dy -= t * ey
        d2 = dx * dx + dy * dy
        k = d2.argmin(axis=1)
        which[c0 : c0 + 4096] = k
        dist[c0 : c0 + 4096] = np.sqrt(d2[np.arange(len(k)), k])
    return which, dist


@numba.njit(_nrt=False, cache=True, inline="always")
def lane_cell(x, y, origin, shape):
    """Index of the grid cell holding (x, y), clamped to the grid."""
    cx = min(max(int((x - origin[0]) / LANE_CELL_M), 0), shape[0] - 1)
    cy = min(max(int((y - origin[1]) / LANE_CELL_M), 0), shape[1] - 1)
    return cy * shape[0] + cx


@numba.njit(_nrt=False, cache=True, inline="always")
def route_offset(px, py, route, rpts, rcum, rstart, lorigin, lshape, rcseg):
    """``(arc length [m], squared distance [m^2], tx, ty)`` of (px, py)'s nearest point on a
    route and the route's tangent there, or arc length -1 if the point is far from it.

    The lane grid names the segment nearest to the point's cell; the point is
    projected on it and on its two neighbours (a cell is wider than the
    roundabout's chords).
    """
    c = lane_cell(px, py, lorigin, lshape)
    k0 = rcseg[route, c]
    if k0 < 0:
        return -1.0, INF, 0.0, 0.0
    base = rstart[route]
    nseg = rstart[route + 1] - base - 1
    best_d2, best_s, tx, ty = INF, -1.0, 0.0, 0.0
    for dk in range(-1, 2):
        k = k0 + dk
        if k < 0:
            k += nseg
        elif k >= nseg:
            k -= nseg
        kk = base + k
        ax, ay = rpts[kk, 0], rpts[kk, 1]
        ex, ey = rpts[kk + 1, 0] - ax, rpts[kk + 1, 1] - ay
        seg = rcum[kk + 1] - rcum[kk]
        t = min(1.0, max(0.0, ((px - ax) * ex + (py - ay) * ey) / (seg * seg)))
        qx, qy = ax + t * ex - px, ay + t * ey - py
        d2 = qx * qx + qy * qy
        if d2 < best_d2:
            best_d2, best_s, tx, ty = d2, rcum[kk] - rcum[base] + t * seg, ex / seg, ey / seg
    return best_s, best_d2, tx, ty
