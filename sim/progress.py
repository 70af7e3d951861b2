"""Progress: the distance driven along the road network in the lanes' direction.

Per step, the ego's displacement is projected on the tangent of its lane
route (``world.lane_routes``, traversed in point order): positive along the
lane's direction, negative against it. Summed over an episode it equals the
odometer for a car following its lane, is negative for a car driving the
wrong way and about 0 for one that parks, circles or wiggles in place.

The lane is the nearest route, with one hysteresis: a two-way road's lanes run
opposite ways, and a car circling across the centre line would otherwise
drive "with the lane" on both halves of its circle (64% of its odometer for
the 2.3 m turn circle). So a car that crosses into the opposite lane stays
assigned to the lane it came from (its driving there counts against that
lane) until it has made ``adopt_m`` net metres in the new lane's own
direction; then it adopts the new lane. ``adopt_m`` (``params.py``) is the
road width less the car's diameter plus 1 m, more than the widest circle
that fits between a road's borders, so circling never adopts; a U-turn costs
those metres once, then the new direction counts.

The nearest route's tangent is looked up, not searched: :func:`lane_tangent_table`
precomputes it once per world on the grid of ``lanegrid.py`` (the
tangent of the route segment nearest to each cell's centre), and the kernel
reads the cell under the midpoint of the step's displacement. Where routes
overlap (a through route shares the ring's lane) they run the same way. The
car has crossed into an opposite lane when the looked-up tangent turns by
more than 120 degrees from one step to the next (lanes meeting at junctions
turn by 90 degrees at most; the roundabout's chords by 5).
"""

from __future__ import annotations

import numba
import numpy as np

from echodrive.sim.lanegrid import grid_cells, lane_cell, nearest_segments


def lane_tangent_table(
    half_size_m: float, route_points: np.ndarray, route_start: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(origin (2,) [m], shape (2,) cells, tangents (ny * nx, 2))`` of the nearest route.

    ``route_points`` are the closed polylines of ``WorldGeometry`` (each
    route's first point repeated at its end), ``route_start`` their offsets.
    """
    a, b = [], []
    for r in range(len(route_start) - 1):
        pts = route_points[route_start[r] : route_start[r + 1]]
        a.append(pts[:-1])
        b.append(pts[1:])
    p0, p1 = np.vstack(a), np.vstack(b)
    e = p1 - p0
    tangent = e / np.hypot(e[:, 0], e[:, 1])[:, None]
    origin, shape, q = grid_cells(half_size_m)
    which, _dist = nearest_segments(q, p0, p1)
    return origin, shape, np.ascontiguousarray(tangent[which])


#: Columns of the per-car lane state: the last looked-up tangent (x, y), the
#: sign of the assignment (+1: the nearest lane; -1: the lane opposite it) and
#: the net metres made in the nearest lane's direction while assigned against it.
LANE_TX, LANE_TY, LANE_SIGN, LANE_PENDING = range(4)
_OPPOSITE_DOT = -0.5  # cos(120 deg): a tangent turning further crossed into an opposite lane


@numba.njit(_nrt=False, cache=True, inline="always")
def reset_lane(i, x, y, lorigin, lshape, ltangent, lane):
    """Assign car i at (x, y) to its nearest lane (a new episode)."""
    c = lane_cell(x, y, lorigin, lshape)
    lane[i, LANE_TX], lane[i, LANE_TY] = ltangent[c, 0], ltangent[c, 1]
    lane[i, LANE_SIGN], lane[i, LANE_PENDING] = 1.0, 0.0


@numba.njit(_nrt=False, cache=True, inline="always")
def lane_progress(i, x0, y0, x1, y1, adopt_m, lorigin, lshape, ltangent, lane):
    """Progress [m] of car i's move from (x0, y0) to (x1, y1); updates its lane state."""
    c = lane_cell(0.5 * (x0 + x1), 0.5 * (y0 + y1), lorigin, lshape)
    tx, ty = ltangent[c, 0], ltangent[c, 1]
    if tx * lane[i, LANE_TX] + ty * lane[i, LANE_TY] < _OPPOSITE_DOT:
        lane[i, LANE_SIGN] = -lane[i, LANE_SIGN]  # stay with the lane it came from
        lane[i, LANE_PENDING] = 0.0
    lane[i, LANE_TX], lane[i, LANE_TY] = tx, ty
    p = (x1 - x0) * tx + (y1 - y0) * ty  # along the nearest lane
    if lane[i, LANE_SIGN] > 0.0:
        return p
    lane[i, LANE_PENDING] = max(lane[i, LANE_PENDING] + p, 0.0)
    if lane[i, LANE_PENDING] >= adopt_m:
        lane[i, LANE_SIGN], lane[i, LANE_PENDING] = 1.0, 0.0
    return -p
