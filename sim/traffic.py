"""The traffic the ego car must avoid: vehicles on the lane routes and walkers anywhere.

Placement at reset and the two walker behaviours live here; the vehicles'
Intelligent Driver Model lives in ``idm.py``. ``traffic_model`` picks:

- ``"idm"`` (``urban``): vehicles follow the IDM along the closed lane routes
  of ``world.lane_routes`` at their desired speed v0 (drawn uniformly from
  the scenario's range at reset), keep their distance to whatever is in their
  path and yield at merges (``idm.py``). Walkers (orange: animals and
  pedestrians) walk straight at a constant speed each, take a new random
  heading on average once per ``orange_turn_interval_s`` and bounce off the
  map's edge; they cross roads and blocks, but a step that would bring them
  within ``walker_margin_m`` of the car, a vehicle or another walker is not
  taken: they stop and turn to a new random heading (:func:`move_walkers_yielding`).
- ``"constant"`` (``urban-hostile``, the first release's traffic): vehicles
  keep their speed v0 through the car and each other (:func:`move_vehicles_constant`),
  walkers walk into anything (:func:`move_walkers_random`).

Every function works on environment ``i`` of the batch arrays of
``physics.BatchWorld`` and draws only from that environment's stream
(``rng.py``). Units: metres, seconds, radians.
"""

from __future__ import annotations

import math

import numba

from echodrive.sim.params import (
    P_CLEAR,
    P_DT,
    P_EGO_R,
    P_HALF,
    P_IDM,
    P_IDM_S0,
    P_VEH_R,
    P_VEH_VMAX,
    P_VEH_VMIN,
    P_WALK_MARGIN,
    P_WALK_R,
    P_WALK_TURN_P,
    P_WALK_VMAX,
    P_WALK_VMIN,
)
from echodrive.sim.rng import uniform

_TWO_PI = 2.0 * math.pi


@numba.njit(_nrt=False, cache=True, inline="always")
def route_pose(rpts, rcum, rstart, route, s, idx):
    """Position and segment index at arc length s on a route, searching from idx."""
    base = rstart[route]
    last = rstart[route + 1] - 2  # index of the last segment's start point
    if idx > last or rcum[base + idx] > s:
        idx = 0
    while idx < last and rcum[base + idx + 1] <= s:
        idx += 1
    k = base + idx
    seg = rcum[k + 1] - rcum[k]
    f = (s - rcum[k]) / seg
    x = rpts[k, 0] + f * (rpts[k + 1, 0] - rpts[k, 0])
    y = rpts[k, 1] + f * (rpts[k + 1, 1] - rpts[k, 1])
    return x, y, idx


@numba.njit(_nrt=False, cache=True, inline="always")
def route_tangent(rpts, rcum, rstart, route, idx):
    """Unit tangent of segment ``idx`` of a route."""
    k = rstart[route] + idx
    n = rcum[k + 1] - rcum[k]
    return (rpts[k + 1, 0] - rpts[k, 0]) / n, (rpts[k + 1, 1] - rpts[k, 1]) / n


@numba.njit(_nrt=False, cache=True)
def route_heading(rpts, rstart, route, idx):
    """Heading [rad] of segment ``idx`` of a route."""
    k = rstart[route] + idx
    return math.atan2(rpts[k + 1, 1] - rpts[k, 1], rpts[k + 1, 0] - rpts[k, 0])


@numba.njit(_nrt=False, cache=True)
def random_route_point(rng, i, rlen):
    """A route and an arc length on it, uniform over the total lane length."""
    u = uniform(rng, i) * rlen.sum()
    for r in range(rlen.shape[0]):
        if u < rlen[r] or r == rlen.shape[0] - 1:
            return r, min(u, rlen[r] * (1.0 - 1e-12))
        u -= rlen[r]
    return 0, 0.0


@numba.njit(_nrt=False, cache=True, inline="always")
def _clear_of_vehicles(i, n, x, y, dist, vehicle_xy):
    """Is (x, y) at least ``dist`` from the first n vehicles?"""
    for k in range(n):
        if (vehicle_xy[i, k, 0] - x) ** 2 + (vehicle_xy[i, k, 1] - y) ** 2 < dist * dist:
            return False
    return True


@numba.njit(_nrt=False, cache=True, inline="always")
def place_vehicles(i, x, y, P, rpts, rcum, rstart, rlen, vehicle_route, vehicle_idx, vehicle_s,
                   vehicle_v, vehicle_v0, vehicle_xy, rng):  # fmt: skip
    """Put every vehicle on a random lane point at least ``spawn_clearance_m`` from (x, y).

    With IDM traffic vehicles also start a standstill gap s0 apart and at
    their desired speed. After 64 tries a vehicle keeps its last draw, so a
    crowded map still resets.
    """
    clear2 = P[P_CLEAR] * P[P_CLEAR]
    idm = P[P_IDM] > 0.0
    apart = 2.0 * P[P_VEH_R] + P[P_IDM_S0]  # [m] centre distance between two IDM vehicles
    for j in range(vehicle_s.shape[1]):
        for _try in range(64):
            r, s = random_route_point(rng, i, rlen)
            rx, ry, idx = route_pose(rpts, rcum, rstart, r, s, 0)
            if (rx - x) ** 2 + (ry - y) ** 2 >= clear2 and (
                not idm or _clear_of_vehicles(i, j, rx, ry, apart, vehicle_xy)
            ):
                break
        vehicle_route[i, j], vehicle_s[i, j], vehicle_idx[i, j] = r, s, idx
        vehicle_xy[i, j, 0], vehicle_xy[i, j, 1] = rx, ry
        vehicle_v[i, j] = P[P_VEH_VMIN] + (P[P_VEH_VMAX] - P[P_VEH_VMIN]) * uniform(rng, i)
        vehicle_v0[i, j] = vehicle_v[i, j]


@numba.njit(_nrt=False, cache=True, inline="always")
def place_walkers(i, x, y, P, walkers, vehicle_xy, rng):
    """Scatter the walkers over the map, clear of (x, y) as ``place_vehicles`` does.

    With IDM traffic they also start clear of the vehicles.
    """
    clear2 = P[P_CLEAR] * P[P_CLEAR]
    lim = P[P_HALF] - P[P_WALK_R]
    idm = P[P_IDM] > 0.0
    apart = P[P_VEH_R] + P[P_WALK_R] + P[P_WALK_MARGIN]
    nv = vehicle_xy.shape[1]
    for j in range(walkers.shape[1]):
        for _try in range(64):
            ox = (2.0 * uniform(rng, i) - 1.0) * lim
            oy = (2.0 * uniform(rng, i) - 1.0) * lim
            if (ox - x) ** 2 + (oy - y) ** 2 >= clear2 and (
                not idm or _clear_of_vehicles(i, nv, ox, oy, apart, vehicle_xy)
            ):
                break
        walkers[i, j, 0], walkers[i, j, 1] = ox, oy
        _head(i, j, _TWO_PI * uniform(rng, i), walkers)
        walkers[i, j, 3] = P[P_WALK_VMIN] + (P[P_WALK_VMAX] - P[P_WALK_VMIN]) * uniform(rng, i)


@numba.njit(_nrt=False, cache=True, inline="always")
def move_vehicles_constant(i, P, rpts, rcum, rstart, rlen, vehicle_route, vehicle_idx, vehicle_s,
                           vehicle_v, vehicle_xy):  # fmt: skip
    """Advance every vehicle along its route at its own speed, yielding to nothing."""
    dt = P[P_DT]
    for j in range(vehicle_s.shape[1]):
        r = vehicle_route[i, j]
        s = vehicle_s[i, j] + vehicle_v[i, j] * dt
        if s >= rlen[r]:
            s -= rlen[r]
            vehicle_idx[i, j] = 0
        vehicle_s[i, j] = s
        rx, ry, idx = route_pose(rpts, rcum, rstart, r, s, vehicle_idx[i, j])
        vehicle_xy[i, j, 0], vehicle_xy[i, j, 1], vehicle_idx[i, j] = rx, ry, idx


@numba.njit(_nrt=False, cache=True, inline="always")
def _head(i, j, heading, walkers):
    """Set walker j's heading [rad] and keep its cosine and sine (columns 4, 5)."""
    walkers[i, j, 2] = heading
    walkers[i, j, 4], walkers[i, j, 5] = math.cos(heading), math.sin(heading)


@numba.njit(_nrt=False, cache=True, inline="always")
def _walk(i, j, P, walkers, rng):
    """Walker j's next position: maybe a new heading, a straight step, a bounce off the edge."""
    dt = P[P_DT]
    lim = P[P_HALF] - P[P_WALK_R]
    if uniform(rng, i) < P[P_WALK_TURN_P]:
        _head(i, j, _TWO_PI * uniform(rng, i), walkers)
    ox = walkers[i, j, 0] + walkers[i, j, 3] * walkers[i, j, 4] * dt
    oy = walkers[i, j, 1] + walkers[i, j, 3] * walkers[i, j, 5] * dt
    if abs(ox) > lim:  # bounce off the map's edge
        ox = math.copysign(2.0 * lim - abs(ox), ox)
        _head(i, j, math.pi - walkers[i, j, 2], walkers)
    if abs(oy) > lim:
        oy = math.copysign(2.0 * lim - abs(oy), oy)
        _head(i, j, -walkers[i, j, 2], walkers)
    return ox, oy


@numba.njit(_nrt=False, cache=True, inline="always")
def move_walkers_random(i, P, walkers, rng):
    """One control period of every walker, walking into anything."""
    for j in range(walkers.shape[1]):
        ox, oy = _walk(i, j, P, walkers, rng)
        walkers[i, j, 0], walkers[i, j, 1] = ox, oy


@numba.njit(_nrt=False, cache=True, inline="always")
def _closing_in(x, y, nx, ny, ox, oy, lim):
    """Does a move (x, y) -> (nx, ny) end within lim of (ox, oy), closer than it began?"""
    d2 = (ox - nx) ** 2 + (oy - ny) ** 2
    return d2 < lim * lim and d2 < (ox - x) ** 2 + (oy - y) ** 2


@numba.njit(_nrt=False, cache=True, inline="always")
def _walker_blocked(i, j, nx, ny, P, walkers, vehicle_xy, ego):
    x, y, wr, margin = walkers[i, j, 0], walkers[i, j, 1], P[P_WALK_R], P[P_WALK_MARGIN]
    if _closing_in(x, y, nx, ny, ego[i, 0], ego[i, 1], wr + P[P_EGO_R] + margin):
        return True
    lim = wr + P[P_VEH_R] + margin
    for k in range(vehicle_xy.shape[1]):
        if _closing_in(x, y, nx, ny, vehicle_xy[i, k, 0], vehicle_xy[i, k, 1], lim):
            return True
    lim = 2.0 * wr + margin
    for k in range(walkers.shape[1]):
        if k != j and _closing_in(x, y, nx, ny, walkers[i, k, 0], walkers[i, k, 1], lim):
            return True
    return False


@numba.njit(_nrt=False, cache=True, inline="always")
def move_walkers_yielding(i, P, walkers, vehicle_xy, ego, rng):
    """One control period of every walker; a step into anything becomes a stop and a turn."""
    for j in range(walkers.shape[1]):
        ox, oy = _walk(i, j, P, walkers, rng)
        if _walker_blocked(i, j, ox, oy, P, walkers, vehicle_xy, ego):
            _head(i, j, _TWO_PI * uniform(rng, i), walkers)
        else:
            walkers[i, j, 0], walkers[i, j, 1] = ox, oy
