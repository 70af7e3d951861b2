"""Vehicles that behave like traffic: the Intelligent Driver Model along the lane routes.

One function per behaviour, as highway-env keeps its ``IDMVehicle`` apart
from the kinematics; the parameters are named as in Treiber, Hennecke and
Helbing, "Congested traffic states in empirical observations and
microscopic simulations", Phys. Rev. E 62, 2000 (a_max, b, T, s0, delta; v0
is each vehicle's desired speed):

- :func:`path_obstacle`: the nearest obstacle in a vehicle's path: the ego car,
  another vehicle or a walker whose disc comes within ``path_half_width_m`` of
  the route ahead (within ``idm_lookahead_m``), its gap and speed along the path.
- :func:`merge_stop`: at a merge (a roundabout entry, an arm's lane joining the
  ring) the joining vehicle does not pass the stop line ``merge_zone_radius_m``
  before the merge point while another vehicle is in the zone or approaches it
  on the lane it joins within ``merge_gap_s`` (or is stopped at its edge).
- ``deadlock.resolve_waits``: the deadlock rule between vehicles that wait for
  each other in a cycle; the chosen one ignores the vehicle it waited for,
  this step.
- Passing a standing car: once the ego car has stood still for
  ``pass_after_s``, vehicles check it against a path half-width of their own
  radius plus ``pass_clearance_m`` instead of ``path_half_width_m``, as
  traffic passes a parked car: a vehicle that stopped for a car waiting
  beside its lane (often waiting for that vehicle) drives on past it, and one
  behind a car standing in its lane still waits. The backstop still keeps it
  off the car.
- Backing off: a vehicle that has waited ``BACK_OFF_AFTER_S`` for a standing
  car (standing since ``pass_after_s``) closer than ``BACK_OFF_ROOM_M``
  bumper to bumper backs up along its route at ``BACK_OFF_MPS`` until it has
  that room, unless the backstop stops it (nothing behind is ever touched).
  A car that cut in just in front of a vehicle would otherwise be boxed in
  for good: its shield lets no move past a body 0.1-0.3 m off its front
  sensors, and the vehicle can neither pass nor brake any further.
- :func:`idm_acceleration`: the IDM's acceleration for a gap and approach rate.
- :func:`backstop`: a vehicle never moves into overlap with anything (the car,
  a vehicle, a walker): a move that would overlap, and close the distance,
  is not made and the vehicle stops.

Each vehicle's blocker is kept in ``vehicle_lead`` (``LEAD_*`` or a vehicle
index) and its time at a standstill in ``vehicle_wait``: the deadlock tests
read them. Units: metres, seconds.
"""

from __future__ import annotations

import numba
import numpy as np

from echodrive.sim.deadlock import STOPPED_MPS, resolve_waits
from echodrive.sim.geometry import INF
from echodrive.sim.lanegrid import route_offset
from echodrive.sim.params import (
    P_DT,
    P_EGO_R,
    P_IDM_A,
    P_IDM_DELTA,
    P_IDM_HALF_INV_SQRT_AB,
    P_IDM_S0,
    P_IDM_T,
    P_LOOKAHEAD,
    P_MERGE_GAP,
    P_PASS_AFTER,
    P_PASS_HW,
    P_PATH_HW,
    P_VEH_R,
    P_VEH_STEP_MAX,
    P_WALK_R,
    P_ZONE_R,
)
from echodrive.sim.traffic import route_pose, route_tangent

LEAD_NONE, LEAD_EGO, LEAD_WALKER = -1, -2, -3
BACKSTOP_MARGIN_M = 0.05  # [m] the backstop keeps discs this far apart
BACK_OFF_AFTER_S = 3.0  # [s] a vehicle waits this long for a standing car before backing off
BACK_OFF_ROOM_M = 1.0  # [m] bumper to bumper: it backs off until it has this much room
BACK_OFF_MPS = 0.5  # [m/s] how fast it backs up


@numba.njit(_nrt=False, cache=True, inline="always")
def _ahead(px, py, reach, r, s, length, limit, rpts, rcum, rstart, lorigin, lshape, rcseg):
    """``(u, tx, ty)``: how far along route r ahead of arc length s a disc at (px, py) comes
    within ``reach`` of it, and the tangent there; u = inf if not within ``limit``."""
    sp, d2, tx, ty = route_offset(px, py, r, rpts, rcum, rstart, lorigin, lshape, rcseg)
    if sp < 0.0 or d2 >= reach * reach:
        return INF, 0.0, 0.0
    u = sp - s
    if u < 0.0:
        u += length
    if u <= 1e-9 or u > limit:  # beside or behind it, or beyond the lookahead
        return INF, 0.0, 0.0
    return u, tx, ty


@numba.njit(_nrt=False, cache=True, inline="always")
def _in_path(px, py, pr, hw, x, y, hx, hy, rem, r, s, length, P, rpts, rcum, rstart, lorigin,
             lshape, rcseg):  # fmt: skip
    """``(u, tx, ty)`` of a disc (px, py, pr) for the vehicle at (x, y), heading (hx, hy), at
    arc length s of route r with ``rem`` metres of its segment left; u = inf if not within
    ``hw`` [m] (the path half-width) of the route ahead."""
    reach = hw + pr
    limit = P[P_LOOKAHEAD] + P[P_VEH_R] + pr
    dx, dy = px - x, py - y
    far = limit + reach
    # Tested first: most discs are far, so this branch is predictable (it is the hot path).
    if dx * dx + dy * dy >= far * far:
        return INF, 0.0, 0.0
    along = dx * hx + dy * hy
    # Nothing behind the vehicle is in its path: no route turns by 180 degrees within a lookahead.
    if along < -reach:
        return INF, 0.0, 0.0
    if rem >= limit:  # every path point within the lookahead is on this straight segment
        lat = dx * hy - dy * hx
        if 1e-9 < along <= limit and lat * lat < reach * reach:
            return along, hx, hy
        return INF, 0.0, 0.0
    return _ahead(px, py, reach, r, s, length, limit, rpts, rcum, rstart, lorigin, lshape, rcseg)


@numba.njit(_nrt=False, cache=True, inline="always")
def path_obstacle(i, j, skip, P, geo, vehicle_route, vehicle_idx, vehicle_s, vehicle_v, vehicle_xy,
                  walkers, ego, evx, evy, ego_hw):  # fmt: skip
    """``(gap [m], lead code, lead speed along the path [m/s], crowded)`` for vehicle j.

    The gap is bumper to bumper along the route to the nearest obstacle in
    path; ``skip`` names a vehicle to ignore; ``ego_hw`` is the path
    half-width the ego car is checked against. ``crowded`` says whether
    anything is close enough that this step's moves could make it touch
    (else the backstop has nothing to check).
    """
    rpts, rcum, rstart, rlen, lorigin, lshape, rcseg = (
        geo[6], geo[7], geo[8], geo[9], geo[10], geo[11], geo[17]
    )  # fmt: skip
    x, y = vehicle_xy[i, j, 0], vehicle_xy[i, j, 1]
    r, s, idx = vehicle_route[i, j], vehicle_s[i, j], vehicle_idx[i, j]
    length = rlen[r]
    hx, hy = route_tangent(rpts, rcum, rstart, r, idx)
    rem = rcum[rstart[r] + idx + 1] - s  # [m] left on the current segment
    rj = P[P_VEH_R]
    close = rj + BACKSTOP_MARGIN_M + P[P_VEH_STEP_MAX]  # [m] plus the other's radius
    far = P[P_LOOKAHEAD] + P[P_VEH_R] + P[P_PATH_HW]  # [m] plus twice the other's radius
    # First, without branches, which discs are near enough to matter (bit k: vehicle or
    # walker k); most are not, and the branchy in-path test runs on the few that are.
    pr = P[P_EGO_R]
    ex, ey = ego[i, 0], ego[i, 1]
    d2 = (ex - x) ** 2 + (ey - y) ** 2
    crowded = d2 < (close + pr) ** 2
    ego_near = d2 < (far + 2.0 * pr) ** 2
    pr = P[P_VEH_R]
    vmask = np.int64(0)
    for k in range(vehicle_xy.shape[1]):
        d2 = (vehicle_xy[i, k, 0] - x) ** 2 + (vehicle_xy[i, k, 1] - y) ** 2
        near = (k != j) & (d2 < (far + 2.0 * pr) ** 2)
        crowded |= (k != j) & (d2 < (close + pr) ** 2)
        vmask |= np.int64(near) << k
    pr = P[P_WALK_R]
    wmask = np.int64(0)
    for w in range(walkers.shape[1]):
        d2 = (walkers[i, w, 0] - x) ** 2 + (walkers[i, w, 1] - y) ** 2
        crowded |= d2 < (close + pr) ** 2
        wmask |= np.int64(d2 < (far + 2.0 * pr) ** 2) << w
    best, lead, vlead = INF, LEAD_NONE, 0.0
    if ego_near:
        pr = P[P_EGO_R]
        u, tx, ty = _in_path(ex, ey, pr, ego_hw, x, y, hx, hy, rem, r, s, length, P, rpts, rcum,
                             rstart, lorigin, lshape, rcseg)  # fmt: skip
        if u - rj - pr < best:
            best, lead, vlead = u - rj - pr, LEAD_EGO, evx * tx + evy * ty
    pr = P[P_VEH_R]
    for k in range(vehicle_xy.shape[1]):
        if (vmask >> k) == 0:
            break
        if not (vmask >> k) & 1 or k == skip:
            continue
        u, tx, ty = _in_path(vehicle_xy[i, k, 0], vehicle_xy[i, k, 1], pr, P[P_PATH_HW], x, y, hx,
                             hy, rem, r, s, length, P, rpts, rcum, rstart, lorigin, lshape,
                             rcseg)  # fmt: skip
        if u - rj - pr < best:
            kx, ky = route_tangent(rpts, rcum, rstart, vehicle_route[i, k], vehicle_idx[i, k])
            best, lead = u - rj - pr, k
            vlead = vehicle_v[i, k] * (kx * tx + ky * ty)
    pr = P[P_WALK_R]
    for w in range(walkers.shape[1]):
        if (wmask >> w) == 0:
            break
        if not (wmask >> w) & 1:
            continue
        u, tx, ty = _in_path(walkers[i, w, 0], walkers[i, w, 1], pr, P[P_PATH_HW], x, y, hx, hy,
                             rem, r, s, length, P, rpts, rcum, rstart, lorigin, lshape,
                             rcseg)  # fmt: skip
        if u - rj - pr < best:
            best, lead = u - rj - pr, LEAD_WALKER
            vlead = walkers[i, w, 3] * (walkers[i, w, 4] * tx + walkers[i, w, 5] * ty)
    return best, lead, vlead, crowded


@numba.njit(_nrt=False, cache=True, inline="always")
def _signed_to(ps, s, length):
    """Arc distance from s forward to ps on a closed route (both in [0, length)), in
    (-length/2, length/2]."""
    d = ps - s
    if d < 0.0:
        d += length
    return d - length if d > 0.5 * length else d


@numba.njit(_nrt=False, cache=True, inline="always")
def merge_stop(i, j, skip, P, rlen, rmerges, mpass, vehicle_route, vehicle_s, vehicle_v):
    """``(gap [m], blocking vehicle)`` of the stop line vehicle j must hold at, or (inf, -1).

    The gap is to a standing obstacle s0 beyond the line, so the IDM stops the
    vehicle's centre on it. Only a vehicle joining at a merge yields there, and
    only before its stop line: once past it, it is committed and drives on.
    """
    r, s = vehicle_route[i, j], vehicle_s[i, j]
    zone, look = P[P_ZONE_R], P[P_LOOKAHEAD]
    near = (
        P[P_IDM_S0] + 2.0 * P[P_VEH_R]
    )  # [m] a vehicle this close to the zone blocks, at any speed
    for n in range(rmerges.shape[1]):
        m = rmerges[r, n]
        if m < 0:
            break
        to_line = mpass[r, m] - s
        if to_line < 0.0:
            to_line += rlen[r]
        to_line -= zone
        if to_line <= 0.0 or to_line > look:
            continue
        for k in range(vehicle_s.shape[1]):
            if k in (j, skip):
                continue
            q = vehicle_route[i, k]
            ps = mpass[q, m]
            if ps < 0.0:
                continue
            d = _signed_to(ps, vehicle_s[i, k], rlen[q])
            inside = -2.0 * P[P_VEH_R] < d < zone  # until it is a car length past the merge
            coming = q != r and zone <= d < zone + max(vehicle_v[i, k] * P[P_MERGE_GAP], near)
            if inside or coming:
                return to_line + P[P_IDM_S0], k  # the line is a standstill gap s0 ahead
    return INF, LEAD_NONE


@numba.njit(_nrt=False, cache=True, inline="always")
def idm_acceleration(P, v, v0, gap, vlead):
    """The IDM's acceleration [m/s^2] at speed v, desired v0, to an obstacle ``gap`` ahead."""
    a_max = P[P_IDM_A]
    if v0 <= 1e-9:
        return -INF
    x = v / v0
    if P[P_IDM_DELTA] == 4.0:
        xx = x * x
        free = 1.0 - xx * xx
    else:
        free = 1.0 - x ** P[P_IDM_DELTA]
    # Nothing ahead is gap = inf: the interaction term is then exactly 0 (no branch taken
    # half of the time in the hot loop).
    dv = v - vlead
    s_star = P[P_IDM_S0] + max(0.0, v * P[P_IDM_T] + v * dv * P[P_IDM_HALF_INV_SQRT_AB])
    q = s_star / max(gap, 1e-3)
    return a_max * (free - q * q)


@numba.njit(_nrt=False, cache=True, inline="always")
def backstop(i, j, nx, ny, P, vehicle_xy, walkers, ego):
    """The code of what vehicle j would overlap at (nx, ny) while closing in on it, or LEAD_NONE."""
    x, y, rj = vehicle_xy[i, j, 0], vehicle_xy[i, j, 1], P[P_VEH_R]
    lim = rj + P[P_EGO_R] + BACKSTOP_MARGIN_M
    d2 = (ego[i, 0] - nx) ** 2 + (ego[i, 1] - ny) ** 2
    if d2 < lim * lim and d2 < (ego[i, 0] - x) ** 2 + (ego[i, 1] - y) ** 2:
        return LEAD_EGO
    lim = 2.0 * rj + BACKSTOP_MARGIN_M
    for k in range(vehicle_xy.shape[1]):
        if k == j:
            continue
        d2 = (vehicle_xy[i, k, 0] - nx) ** 2 + (vehicle_xy[i, k, 1] - ny) ** 2
        if d2 < lim * lim and d2 < (vehicle_xy[i, k, 0] - x) ** 2 + (vehicle_xy[i, k, 1] - y) ** 2:
            return k
    lim = rj + P[P_WALK_R] + BACKSTOP_MARGIN_M
    for w in range(walkers.shape[1]):
        d2 = (walkers[i, w, 0] - nx) ** 2 + (walkers[i, w, 1] - ny) ** 2
        if d2 < lim * lim and d2 < (walkers[i, w, 0] - x) ** 2 + (walkers[i, w, 1] - y) ** 2:
            return LEAD_WALKER
    return LEAD_NONE


@numba.njit(_nrt=False, cache=True, inline="always")
def move_vehicles_idm(i, P, geo, st, evx, evy):
    """One control period of every vehicle of env i: IDM, merges, the deadlock rule, backstop.

    ``geo`` and ``st`` are ``physics.BatchWorld``'s geometry and state tuples;
    (evx, evy) is the ego's velocity this step [m/s].
    """
    rpts, rcum, rstart, rlen, mpass, rmerges = geo[6], geo[7], geo[8], geo[9], geo[15], geo[16]
    ego, vroute, vidx, vs, vv, vxy, walkers = st[0], st[3], st[4], st[5], st[6], st[7], st[8]
    v0, lead, gap, vlead, wait, goes, crowd = st[14], st[15], st[16], st[17], st[18], st[19], st[23]
    dt = P[P_DT]
    # A car standing still since pass_after_s is passed where there is room, and backed off
    # from where there is none (module docstring).
    standing = st[24][i] >= P[P_PASS_AFTER] - 1e-9
    ego_hw = P[P_PASS_HW] if standing else P[P_PATH_HW]
    back_reach = P[P_VEH_R] + P[P_EGO_R] + BACK_OFF_ROOM_M  # [m] centre to centre
    nv = vs.shape[1]
    for j in range(nv):  # everyone decides on the same snapshot
        g, c, vl, cr = path_obstacle(i, j, -99, P, geo, vroute, vidx, vs, vv, vxy, walkers, ego,
                                     evx, evy, ego_hw)  # fmt: skip
        zg, zc = merge_stop(i, j, -99, P, rlen, rmerges, mpass, vroute, vs, vv)
        if zg < g:
            g, c, vl = zg, zc, 0.0
        gap[i, j], lead[i, j], vlead[i, j], crowd[i, j] = g, c, vl, cr
    resolve_waits(i, rpts, rcum, rstart, vroute, vidx, vv, vxy, lead, goes)
    for j in range(nv):
        if goes[i, j]:
            k = lead[i, j]
            g, c, vl, cr = path_obstacle(i, j, k, P, geo, vroute, vidx, vs, vv, vxy, walkers, ego,
                                         evx, evy, ego_hw)  # fmt: skip
            zg, zc = merge_stop(i, j, k, P, rlen, rmerges, mpass, vroute, vs, vv)
            if zg < g:
                g, c, vl = zg, zc, 0.0
            gap[i, j], lead[i, j], vlead[i, j] = g, c, vl
    for j in range(nv):
        v = vv[i, j]
        a = idm_acceleration(P, v, v0[i, j], gap[i, j], vlead[i, j])
        v_new = v + a * dt
        if v_new <= 0.0:  # stops within the period
            # a < 0 here unless v = 0 (then a may be 0: nothing to brake)
            ds = -v * v / (2.0 * a) if -INF < a < 0.0 else 0.0
            v_new = 0.0
        else:
            ds = (v + v_new) * 0.5 * dt
        # Never closer than s0 to what is ahead, given how far that moves this step: the
        # discrete IDM would otherwise creep a few cm past the standstill gap.
        room = max(gap[i, j] + max(vlead[i, j], 0.0) * dt - P[P_IDM_S0], 0.0)
        if ds > room:
            ds = room
            v_new = min(v_new, ds / dt)
        if ds <= 0.0 and standing and lead[i, j] == LEAD_EGO and wait[i, j] >= BACK_OFF_AFTER_S:
            dx, dy = ego[i, 0] - vxy[i, j, 0], ego[i, 1] - vxy[i, j, 1]
            if dx * dx + dy * dy < back_reach * back_reach:
                ds = -BACK_OFF_MPS * dt
        r = vroute[i, j]
        s = vs[i, j] + ds
        idx = vidx[i, j]
        if s >= rlen[r]:
            s -= rlen[r]
            idx = 0
        elif s < 0.0:
            s += rlen[r]
        nx, ny, nidx = route_pose(rpts, rcum, rstart, r, s, idx)
        hit = LEAD_NONE
        if ds != 0.0 and crowd[i, j]:
            hit = backstop(i, j, nx, ny, P, vxy, walkers, ego)
        if hit != LEAD_NONE:
            v_new = 0.0
            lead[i, j] = hit
        else:
            vs[i, j], vidx[i, j] = s, nidx
            vxy[i, j, 0], vxy[i, j, 1] = nx, ny
        vv[i, j] = v_new
        wait[i, j] = wait[i, j] + dt if v_new < STOPPED_MPS else 0.0
