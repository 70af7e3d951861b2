"""Batched world state and the compiled step: ego kinematics, traffic, collisions, sensing.

One function advances one environment (``_step_env``); two drivers run it over
a batch, serially (single environment: lowest call overhead) or with
``numba.prange`` over environments (the native vector env). Every environment
owns a splitmix64 random stream, so a batch of N environments produces exactly
the trajectories of N single environments with the same seeds.

Units: metres, seconds, radians; headings counter-clockwise from +x.
"""

from __future__ import annotations

import math
import os

import numba
import numpy as np
from numba import prange

from echodrive.layout import RANGE_MAX_M, sensor_angles_rad
from echodrive.sim.geometry import INF, point_segment_distance, ray_circle, ray_segment
from echodrive.sim.scenario import ScenarioConfig
from echodrive.sim.sensors import quantize, ray_offsets_rad
from echodrive.sim.world import GRID_CELL_M, WorldGeometry, build_world

# OpenMP's spinning barriers collapse when the two cores are shared (training
# threads, an emulator process): 8x slower measured here. The workqueue layer
# degrades gracefully. Respect a user's explicit choice.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"

# Every kernel is compiled with ``_nrt=False``: they allocate nothing, and
# without the runtime numba stops reference-counting each array passed down
# the call chain (two atomic operations per array per call). That alone cost
# about 1 us of a 2 us env-step, measured here; a kernel that ever needs to
# allocate fails to compile loudly ("NRT required but not enabled").

COLLISION_NONE, COLLISION_OBSTACLE, COLLISION_BORDER = 0, 1, 2
AUTORESET_NEXT_STEP, AUTORESET_SAME_STEP, AUTORESET_DISABLED = 0, 1, 2

# Indices into the float64 parameter vector the kernels read.
(P_EGO_R, P_DT, P_CLEAR, P_RED_VMIN, P_RED_VMAX, P_RED_R, P_ORG_VMIN, P_ORG_VMAX, P_ORG_R,
 P_ORG_TURN_P, P_HALF, P_NOISE, P_SOUND, P_MAX_STEPS, P_REW_STEP, P_REW_CRASH, P_RANGE,
 P_CELL) = range(18)  # fmt: skip

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TWO_PI = 2.0 * math.pi


def seed_to_state(seed: int) -> np.uint64:
    """Map a non-negative integer seed to a well-mixed splitmix64 state."""
    z = (int(seed) * 0x9E3779B97F4A7C15 + 0x632BE59BD9B4E019) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return np.uint64(z ^ (z >> 31))


@numba.njit(_nrt=False, cache=True, inline="always")
def _next_u64(rng, i):
    s = rng[i] + _GOLDEN
    rng[i] = s
    z = (s ^ (s >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@numba.njit(_nrt=False, cache=True, inline="always")
def _uniform(rng, i):
    return np.float64(_next_u64(rng, i) >> _S11) * (1.0 / 9007199254740992.0)


@numba.njit(_nrt=False, cache=True, inline="always")
def _route_pose(rpts, rcum, rstart, route, s, idx):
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


@numba.njit(_nrt=False, cache=True)
def _route_heading(rpts, rstart, route, idx):
    k = rstart[route] + idx
    return math.atan2(rpts[k + 1, 1] - rpts[k, 1], rpts[k + 1, 0] - rpts[k, 0])


@numba.njit(_nrt=False, cache=True)
def _random_route_point(rng, i, rlen):
    """A route and an arc length on it, uniform over the total lane length."""
    u = _uniform(rng, i) * rlen.sum()
    for r in range(rlen.shape[0]):
        if u < rlen[r] or r == rlen.shape[0] - 1:
            return r, min(u, rlen[r] * (1.0 - 1e-12))
        u -= rlen[r]
    return 0, 0.0


@numba.njit(_nrt=False, cache=True)
def _reset_env(i, reseed, P, rpts, rcum, rstart, rlen, ego, steps, dist, red_route, red_idx,
               red_s, red_v, red_xy, org, rng):  # fmt: skip
    """Start a new episode in environment i: ego on a lane, traffic clear of it."""
    if reseed:
        rng[i] = _next_u64(rng, i)
    r, s = _random_route_point(rng, i, rlen)
    x, y, idx = _route_pose(rpts, rcum, rstart, r, s, 0)
    h = _route_heading(rpts, rstart, r, idx)
    ego[i, 0], ego[i, 1], ego[i, 2] = x, y, h
    steps[i] = 0
    dist[i] = 0.0
    clear2 = P[P_CLEAR] * P[P_CLEAR]
    for j in range(red_s.shape[1]):
        for _try in range(64):
            r, s = _random_route_point(rng, i, rlen)
            rx, ry, idx = _route_pose(rpts, rcum, rstart, r, s, 0)
            if (rx - x) ** 2 + (ry - y) ** 2 >= clear2:
                break
        red_route[i, j], red_s[i, j], red_idx[i, j] = r, s, idx
        red_xy[i, j, 0], red_xy[i, j, 1] = rx, ry
        red_v[i, j] = P[P_RED_VMIN] + (P[P_RED_VMAX] - P[P_RED_VMIN]) * _uniform(rng, i)
    lim = P[P_HALF] - P[P_ORG_R]
    for j in range(org.shape[1]):
        for _try in range(64):
            ox = (2.0 * _uniform(rng, i) - 1.0) * lim
            oy = (2.0 * _uniform(rng, i) - 1.0) * lim
            if (ox - x) ** 2 + (oy - y) ** 2 >= clear2:
                break
        org[i, j, 0], org[i, j, 1] = ox, oy
        org[i, j, 2] = _TWO_PI * _uniform(rng, i)
        org[i, j, 3] = P[P_ORG_VMIN] + (P[P_ORG_VMAX] - P[P_ORG_VMIN]) * _uniform(rng, i)


@numba.njit(_nrt=False, cache=True, inline="always")
def _cell(x, y, gorigin, gshape, cell):
    cx = min(max(int((x - gorigin[0]) / cell), 0), gshape[0] - 1)
    cy = min(max(int((y - gorigin[1]) / cell), 0), gshape[1] - 1)
    return cy * gshape[0] + cx


@numba.njit(_nrt=False, cache=True, inline="always")
def _cull(i, P, segs, gorigin, gshape, cstart, citems, ego, cand):
    """List in cand[i] the border segments within sensing reach of car i.

    Returns their count and the distance to the nearest border segment.
    """
    x, y = ego[i, 0], ego[i, 1]
    reach = P[P_RANGE] + P[P_EGO_R] + 0.05  # [m] sensors sit on the body; rays end at max range
    c = _cell(x, y, gorigin, gshape, P[P_CELL])
    nc, dmin = 0, INF
    for n in range(cstart[c], cstart[c + 1]):
        sg = citems[n]
        d = point_segment_distance(x, y, segs[sg, 0], segs[sg, 1], segs[sg, 2], segs[sg, 3])
        dmin = min(dmin, d)
        if d < reach:
            cand[i, nc] = sg
            nc += 1
    return nc, dmin


@numba.njit(_nrt=False, cache=True, inline="always")
def _collision(i, P, circles, ego, red_xy, org, border_dist):
    """COLLISION_OBSTACLE if the ego disc touches any obstacle, else BORDER or NONE."""
    x, y, er = ego[i, 0], ego[i, 1], P[P_EGO_R]
    for j in range(red_xy.shape[1]):
        lim = er + P[P_RED_R]
        if (red_xy[i, j, 0] - x) ** 2 + (red_xy[i, j, 1] - y) ** 2 < lim * lim:
            return COLLISION_OBSTACLE
    for j in range(org.shape[1]):
        lim = er + P[P_ORG_R]
        if (org[i, j, 0] - x) ** 2 + (org[i, j, 1] - y) ** 2 < lim * lim:
            return COLLISION_OBSTACLE
    if border_dist < er:
        return COLLISION_BORDER
    for n in range(circles.shape[0]):
        lim = er + circles[n, 2]
        if (circles[n, 0] - x) ** 2 + (circles[n, 1] - y) ** 2 < lim * lim:
            return COLLISION_BORDER
    return COLLISION_NONE


@numba.njit(_nrt=False, cache=True, inline="always")
def _sense(i, P, angles, offsets, segs, circles, ego, red_xy, org, rng, cand, nc, near, out):
    """Write the seven quantised HC-SR04 readings of environment i into out[i].

    ``angles`` and ``offsets`` hold (cos, sin) of the sensor axes relative to
    the heading and of the ray offsets inside a beam; ``cand[i, :nc]`` are the
    border segments in reach (from ``_cull``); ``near[i]`` is scratch space.
    """
    x, y, h = ego[i, 0], ego[i, 1], ego[i, 2]
    er = P[P_EGO_R]
    reach = P[P_RANGE] + er + 0.05  # [m]
    # Obstacles that any ray could reach this step.
    m = 0
    for j in range(red_xy.shape[1]):
        lim = reach + P[P_RED_R]
        if (red_xy[i, j, 0] - x) ** 2 + (red_xy[i, j, 1] - y) ** 2 < lim * lim:
            near[i, m, 0], near[i, m, 1], near[i, m, 2] = (
                red_xy[i, j, 0],
                red_xy[i, j, 1],
                P[P_RED_R],
            )
            m += 1
    for j in range(org.shape[1]):
        lim = reach + P[P_ORG_R]
        if (org[i, j, 0] - x) ** 2 + (org[i, j, 1] - y) ** 2 < lim * lim:
            near[i, m, 0], near[i, m, 1], near[i, m, 2] = org[i, j, 0], org[i, j, 1], P[P_ORG_R]
            m += 1
    ch, sh = math.cos(h), math.sin(h)
    nq = offsets.shape[0]
    for k in range(angles.shape[0]):
        ux = ch * angles[k, 0] - sh * angles[k, 1]  # sensor axis, rotated into the world
        uy = sh * angles[k, 0] + ch * angles[k, 1]
        sx, sy = x + er * ux, y + er * uy
        # The beam's outer rays bound a wedge; whatever lies wholly outside one of its
        # three half-planes (left of the left ray, right of the right ray, behind the
        # sensor) cannot be hit by any ray, so it is skipped before the ray tests.
        lx = ux * offsets[nq - 1, 0] - uy * offsets[nq - 1, 1]
        ly = uy * offsets[nq - 1, 0] + ux * offsets[nq - 1, 1]
        rx = ux * offsets[0, 0] - uy * offsets[0, 1]
        ry = uy * offsets[0, 0] + ux * offsets[0, 1]
        best = INF
        for n in range(nc):
            sg = cand[i, n]
            ax, ay = segs[sg, 0] - sx, segs[sg, 1] - sy
            bx, by = segs[sg, 2] - sx, segs[sg, 3] - sy
            if lx * ay - ly * ax > 0.0 and lx * by - ly * bx > 0.0:
                continue
            if rx * ay - ry * ax < 0.0 and rx * by - ry * bx < 0.0:
                continue
            if ux * ax + uy * ay < 0.0 and ux * bx + uy * by < 0.0:
                continue
            for q in range(nq):
                dx = ux * offsets[q, 0] - uy * offsets[q, 1]
                dy = uy * offsets[q, 0] + ux * offsets[q, 1]
                t = ray_segment(sx, sy, dx, dy, segs[sg, 0], segs[sg, 1], segs[sg, 2], segs[sg, 3])
                best = min(best, t)
        for n in range(circles.shape[0] + m):
            if n < circles.shape[0]:
                cx, cy, cr = circles[n, 0], circles[n, 1], circles[n, 2]
            else:
                cx, cy, cr = (
                    near[i, n - circles.shape[0], 0],
                    near[i, n - circles.shape[0], 1],
                    near[i, n - circles.shape[0], 2],
                )
            px, py = cx - sx, cy - sy
            if lx * py - ly * px > cr or rx * py - ry * px < -cr or ux * px + uy * py < -cr:
                continue
            for q in range(nq):
                dx = ux * offsets[q, 0] - uy * offsets[q, 1]
                dy = uy * offsets[q, 0] + ux * offsets[q, 1]
                best = min(best, ray_circle(sx, sy, dx, dy, cx, cy, cr))
        if P[P_NOISE] > 0.0 and best < INF:
            u1 = max(_uniform(rng, i), 1e-300)
            u2 = _uniform(rng, i)
            best += P[P_NOISE] * math.sqrt(-2.0 * math.log(u1)) * math.cos(_TWO_PI * u2)
        out[i, k] = quantize(best, P[P_SOUND])


@numba.njit(_nrt=False, cache=True, inline="always")
def _observe(i, P, angles, offsets, geo, st, obs):
    """Collision code of car i now, and its readings written to obs[i]."""
    segs, circles, gorigin, gshape, cstart, citems = geo[0], geo[1], geo[2], geo[3], geo[4], geo[5]
    ego, red_xy, org, rng, cand, near = st[0], st[7], st[8], st[9], st[10], st[11]
    nc, border_dist = _cull(i, P, segs, gorigin, gshape, cstart, citems, ego, cand)
    code = _collision(i, P, circles, ego, red_xy, org, border_dist)
    _sense(i, P, angles, offsets, segs, circles, ego, red_xy, org, rng, cand, nc, near, obs)
    return code


@numba.njit(_nrt=False, cache=True, inline="always")
def _move_traffic(
    i, P, rpts, rcum, rstart, rlen, red_route, red_idx, red_s, red_v, red_xy, org, rng
):
    dt = P[P_DT]
    for j in range(red_s.shape[1]):
        r = red_route[i, j]
        s = red_s[i, j] + red_v[i, j] * dt
        if s >= rlen[r]:
            s -= rlen[r]
            red_idx[i, j] = 0
        red_s[i, j] = s
        rx, ry, idx = _route_pose(rpts, rcum, rstart, r, s, red_idx[i, j])
        red_xy[i, j, 0], red_xy[i, j, 1], red_idx[i, j] = rx, ry, idx
    lim = P[P_HALF] - P[P_ORG_R]
    for j in range(org.shape[1]):
        if _uniform(rng, i) < P[P_ORG_TURN_P]:
            org[i, j, 2] = _TWO_PI * _uniform(rng, i)
        ox = org[i, j, 0] + org[i, j, 3] * math.cos(org[i, j, 2]) * dt
        oy = org[i, j, 1] + org[i, j, 3] * math.sin(org[i, j, 2]) * dt
        if abs(ox) > lim:  # bounce off the map's edge
            ox = math.copysign(2.0 * lim - abs(ox), ox)
            org[i, j, 2] = math.pi - org[i, j, 2]
        if abs(oy) > lim:
            oy = math.copysign(2.0 * lim - abs(oy), oy)
            org[i, j, 2] = -org[i, j, 2]
        org[i, j, 0], org[i, j, 1] = ox, oy


@numba.njit(_nrt=False, cache=True)
def _reset_and_sense(i, reseed, P, angles, offsets, geo, st, obs):
    rpts, rcum, rstart, rlen = geo[6], geo[7], geo[8], geo[9]
    ego, steps, dist, red_route, red_idx, red_s, red_v, red_xy, org, rng = st[:10]
    _reset_env(i, reseed, P, rpts, rcum, rstart, rlen, ego, steps, dist, red_route, red_idx,
               red_s, red_v, red_xy, org, rng)  # fmt: skip
    _observe(i, P, angles, offsets, geo, st, obs)


@numba.njit(_nrt=False, cache=True, inline="always")
def _advance(i, v, w, P, angles, offsets, geo, st, obs):
    """One control period of environment i; returns its collision code."""
    rpts, rcum, rstart, rlen = geo[6], geo[7], geo[8], geo[9]
    ego, steps, dist, red_route, red_idx, red_s, red_v, red_xy, org, rng = st[:10]
    dt = P[P_DT]
    h_mid = ego[i, 2] + 0.5 * w * dt  # midpoint heading: second-order exact for arcs
    ego[i, 0] += v * dt * math.cos(h_mid)
    ego[i, 1] += v * dt * math.sin(h_mid)
    ego[i, 2] = (ego[i, 2] + w * dt + math.pi) % _TWO_PI - math.pi
    dist[i] += abs(v) * dt
    steps[i] += 1
    _move_traffic(
        i, P, rpts, rcum, rstart, rlen, red_route, red_idx, red_s, red_v, red_xy, org, rng
    )
    return _observe(i, P, angles, offsets, geo, st, obs)


@numba.njit(_nrt=False, cache=True, inline="always")
def _step_env(i, mode, twist, P, angles, offsets, geo, st, needs_reset, obs, rew, term, trunc,
              code, final_obs, ep_dist, ep_steps):  # fmt: skip
    steps, dist = st[1], st[2]
    if mode == AUTORESET_NEXT_STEP and needs_reset[i]:
        needs_reset[i] = False
        _reset_and_sense(i, True, P, angles, offsets, geo, st, obs)
        rew[i], term[i], trunc[i], code[i] = 0.0, False, False, COLLISION_NONE
        ep_dist[i], ep_steps[i] = 0.0, 0
        return
    c = _advance(i, twist[i, 0], twist[i, 1], P, angles, offsets, geo, st, obs)
    code[i] = c
    term[i] = c != COLLISION_NONE
    trunc[i] = (not term[i]) and steps[i] >= P[P_MAX_STEPS]
    rew[i] = P[P_REW_CRASH] if term[i] else P[P_REW_STEP]
    ep_dist[i], ep_steps[i] = dist[i], steps[i]
    if term[i] or trunc[i]:
        if mode == AUTORESET_NEXT_STEP:
            needs_reset[i] = True
        elif mode == AUTORESET_SAME_STEP:
            for k in range(obs.shape[1]):
                final_obs[i, k] = obs[i, k]
            _reset_and_sense(i, True, P, angles, offsets, geo, st, obs)


@numba.njit(_nrt=False, cache=True)
def _step_serial(mode, twist, P, angles, offsets, geo, st, needs_reset, obs, rew, term, trunc,
                 code, final_obs, ep_dist, ep_steps):  # fmt: skip
    for i in range(twist.shape[0]):
        _step_env(i, mode, twist, P, angles, offsets, geo, st, needs_reset, obs, rew, term, trunc,
                  code, final_obs, ep_dist, ep_steps)  # fmt: skip


@numba.njit(_nrt=False, cache=True, parallel=True)
def _step_parallel(mode, twist, P, angles, offsets, geo, st, needs_reset, obs, rew, term, trunc,
                   code, final_obs, ep_dist, ep_steps):  # fmt: skip
    for i in prange(twist.shape[0]):
        _step_env(i, mode, twist, P, angles, offsets, geo, st, needs_reset, obs, rew, term, trunc,
                  code, final_obs, ep_dist, ep_steps)  # fmt: skip


@numba.njit(_nrt=False, cache=True)
def _reset_many(index, reseed, P, angles, offsets, geo, st, obs):
    for n in range(index.shape[0]):
        _reset_and_sense(index[n], reseed, P, angles, offsets, geo, st, obs)


def scenario_params(cfg: ScenarioConfig) -> np.ndarray:
    """The float64 parameter vector the kernels read (indices P_*)."""
    p = np.zeros(18)
    p[P_EGO_R], p[P_DT], p[P_CLEAR] = cfg.ego_radius_m, cfg.control_period_s, cfg.spawn_clearance_m
    p[P_RED_VMIN], p[P_RED_VMAX], p[P_RED_R] = (
        cfg.red_speed_min_mps,
        cfg.red_speed_max_mps,
        cfg.red_radius_m,
    )
    p[P_ORG_VMIN], p[P_ORG_VMAX] = cfg.orange_speed_min_mps, cfg.orange_speed_max_mps
    p[P_ORG_R] = cfg.orange_radius_m
    p[P_ORG_TURN_P] = min(1.0, cfg.control_period_s / cfg.orange_turn_interval_s)
    p[P_HALF], p[P_NOISE], p[P_SOUND] = (
        cfg.map_half_size_m,
        cfg.range_noise_std_m,
        cfg.speed_of_sound_mps,
    )
    p[P_MAX_STEPS], p[P_REW_STEP], p[P_REW_CRASH] = cfg.max_steps, cfg.reward_step, cfg.reward_crash
    p[P_RANGE], p[P_CELL] = RANGE_MAX_M, GRID_CELL_M
    return p


class BatchWorld:
    """The state of N environments of one scenario, stepped by the compiled kernels.

    This is the engine under both Gymnasium classes; it knows nothing of spaces
    or wrappers. ``parallel`` picks the prange driver (worth it from a few
    dozen environments up).
    """

    def __init__(self, cfg: ScenarioConfig, num_envs: int, *, mode: int, parallel: bool) -> None:
        self.cfg = cfg
        self.num_envs = n = int(num_envs)
        self.mode = mode
        self.geometry: WorldGeometry = build_world(cfg)
        g = self.geometry
        self._geo = (g.segments, g.circles, g.grid_origin, g.grid_shape, g.cell_start, g.cell_items,
                     g.route_points, g.route_cum, g.route_start, g.route_length)  # fmt: skip
        self.params = scenario_params(cfg)
        ang = sensor_angles_rad()
        off = ray_offsets_rad(cfg.beam_width_deg, cfg.rays_per_sensor)
        self.angles = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        self.offsets = np.stack([np.cos(off), np.sin(off)], axis=1)
        r, o = cfg.num_red, cfg.num_orange
        self.ego = np.zeros((n, 3))
        self.steps = np.zeros(n, dtype=np.int64)
        self.dist = np.zeros(n)
        self.red_route = np.zeros((n, r), dtype=np.int64)
        self.red_idx = np.zeros((n, r), dtype=np.int64)
        self.red_s = np.zeros((n, r))
        self.red_v = np.zeros((n, r))
        self.red_xy = np.zeros((n, r, 2))
        self.org = np.zeros((n, o, 4))
        self.rng = np.zeros(n, dtype=np.uint64)
        # Per-env scratch for the sensing kernel (no allocation in the hot loop).
        widest_cell = int(np.diff(g.cell_start).max(initial=0))
        self._cand = np.zeros((n, max(widest_cell, 1)), dtype=np.int64)
        self._near = np.zeros((n, max(r + o, 1), 3))
        self._st = (self.ego, self.steps, self.dist, self.red_route, self.red_idx, self.red_s,
                    self.red_v, self.red_xy, self.org, self.rng, self._cand, self._near)  # fmt: skip
        self.needs_reset = np.zeros(n, dtype=np.bool_)
        self.obs = np.zeros((n, len(self.angles)), dtype=np.float32)
        self.final_obs = np.zeros_like(self.obs)
        self.reward = np.zeros(n, dtype=np.float32)
        self.terminated = np.zeros(n, dtype=np.bool_)
        self.truncated = np.zeros(n, dtype=np.bool_)
        self.collision = np.zeros(n, dtype=np.int8)
        self.ep_dist = np.zeros(n)
        self.ep_steps = np.zeros(n, dtype=np.int64)
        self._twist = np.zeros((n, 2))
        self._step = _step_parallel if parallel else _step_serial

    def reset(self, index: np.ndarray, states: np.ndarray | None) -> None:
        """Start new episodes in envs ``index``: from ``states`` (seeded) or their own streams."""
        index = np.asarray(index, dtype=np.int64)
        if states is not None:
            self.rng[index] = states
        self.needs_reset[index] = False
        _reset_many(index, states is None, self.params, self.angles, self.offsets, self._geo,
                    self._st, self.obs)  # fmt: skip

    def collision_now(self, i: int) -> int:
        """Collision code of env ``i`` in its current state (refreshes its readings)."""
        return int(
            _observe(i, self.params, self.angles, self.offsets, self._geo, self._st, self.obs)
        )

    def step(self, twist: np.ndarray) -> None:
        """Advance every env by one control period with (speed, turn rate) rows of ``twist``."""
        self._step(self.mode, twist, self.params, self.angles, self.offsets, self._geo, self._st,
                   self.needs_reset, self.obs, self.reward, self.terminated, self.truncated,
                   self.collision, self.final_obs, self.ep_dist, self.ep_steps)  # fmt: skip
