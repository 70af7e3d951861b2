"""The deadlock rule: vehicles that wait for each other in a cycle would wait forever.

In a cycle of two, the vehicle that has the other on its left goes first
(priority to the right; the lower index if that does not decide); in a
longer cycle the lowest index goes. ``idm.move_vehicles_idm`` then has the
chosen vehicle ignore the one it waited for, for this step. A vehicle waits
only while it stands (slower than ``STOPPED_MPS``): a ring of vehicles that
follow each other at speed is no deadlock.
"""

from __future__ import annotations

import numba

from echodrive.sim.traffic import route_tangent

STOPPED_MPS = 0.05  # [m/s] slower than this counts as standing (vehicle_wait)


@numba.njit(_nrt=False, cache=True, inline="always")
def _is_left_of(i, j, k, rpts, rcum, rstart, vehicle_route, vehicle_idx, vehicle_xy):
    """Is vehicle k on vehicle j's left (counter-clockwise of its heading)?"""
    tx, ty = route_tangent(rpts, rcum, rstart, vehicle_route[i, j], vehicle_idx[i, j])
    dx, dy = vehicle_xy[i, k, 0] - vehicle_xy[i, j, 0], vehicle_xy[i, k, 1] - vehicle_xy[i, j, 1]
    return tx * dy - ty * dx > 0.0


@numba.njit(_nrt=False, cache=True, inline="always")
def resolve_waits(i, rpts, rcum, rstart, vehicle_route, vehicle_idx, vehicle_v, vehicle_xy, vehicle_lead,
                  goes):  # fmt: skip
    """Mark in ``goes[i]`` the vehicles that break a cycle of waits (module docstring).

    A vehicle waits for its lead when it stands (slower than ``STOPPED_MPS``);
    a ring of vehicles that follow each other at speed is no deadlock.
    """
    nv = vehicle_lead.shape[1]
    for j in range(nv):
        goes[i, j] = 0
    for j in range(nv):
        k = vehicle_lead[i, j]
        if k < 0 or vehicle_v[i, j] >= STOPPED_MPS:
            continue
        if vehicle_lead[i, k] == j and vehicle_v[i, k] < STOPPED_MPS:  # two wait for each other
            lj = _is_left_of(i, j, k, rpts, rcum, rstart, vehicle_route, vehicle_idx, vehicle_xy)
            lk = _is_left_of(i, k, j, rpts, rcum, rstart, vehicle_route, vehicle_idx, vehicle_xy)
            if lj != lk:
                goes[i, j] = 1 if lj else 0
            else:
                goes[i, j] = 1 if j < k else 0
            continue
        lowest, c = j, k
        for _n in range(nv):  # follow the chain of standing vehicles; back at j: a cycle
            if c < 0 or c == j or vehicle_v[i, c] >= STOPPED_MPS:
                break
            lowest = min(lowest, c)
            c = vehicle_lead[i, c]
        if c == j and lowest == j:
            goes[i, j] = 1
