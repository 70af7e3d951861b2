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

from echodrive.layout import sensor_angles_rad
from echodrive.sim.idm import move_vehicles_idm
from echodrive.sim.outcomes import Collision
from echodrive.sim.params import (
    P_DT,
    P_EGO_R,
    P_IDM,
    P_LANE_ADOPT,
    P_MAX_STEPS,
    P_REW_CRASH,
    P_REW_STEP,
    P_SLOTS,
    P_VEH_R,
    P_WALK_R,
    scenario_params,
)
from echodrive.sim.progress import lane_progress, reset_lane
from echodrive.sim.rng import next_u64
from echodrive.sim.scenario import ScenarioConfig
from echodrive.sim.sensors import cull_borders, ray_offsets_rad, sense
from echodrive.sim.traffic import (
    move_vehicles_constant,
    move_walkers_random,
    move_walkers_yielding,
    place_vehicles,
    place_walkers,
    random_route_point,
    route_heading,
    route_pose,
)
from echodrive.sim.world import WorldGeometry, build_world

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

# Plain ints: numba folds module-level ints into the kernels as constants.
COLLISION_NONE, COLLISION_OBSTACLE, COLLISION_BORDER = (int(c) for c in Collision)
AUTORESET_NEXT_STEP, AUTORESET_SAME_STEP, AUTORESET_DISABLED = 0, 1, 2
_TWO_PI = 2.0 * math.pi


# The kernels index BatchWorld's tuples with literal integers (numba needs them
# constant). Geometry ``geo``: 0 segments, 1 circles, 2-5 the culling grid
# (origin, shape, cell_start, cell_items), 6-9 the routes (points, cum, start,
# length), 10-12 the nearest-lane table (origin, shape, tangent), 13-15 the
# merges (xy, minor, pass_s), 16 route_merges, 17 route_cell_segment. State ``st``: 0 ego, 1 steps, 2 dist, 3-7 the
# vehicles (route, idx, s, v, xy), 8 walkers, 9 rng, 10 cand, 11 near (sensing
# scratch), 12 progress, 13 lane, 14 vehicle_v0, 15 vehicle_lead, 16-17 gap and
# lead speed (IDM scratch), 18 vehicle_wait, 19 goes (IDM scratch), 20-22 the
# step's start (vehicle_prev, walker_prev, ego_prev), 23 crowded (IDM scratch), 24
# ego_still (how long the ego car has stood still [s]).


@numba.njit(_nrt=False, cache=True, inline="always")
def _remember_start(i, v, w, st):
    """Keep the step's start (ego pose and twist, obstacle positions) for the firing slots."""
    ego, eprev, vxy, vprev, walkers, wprev = st[0], st[22], st[7], st[20], st[8], st[21]
    eprev[i, 0], eprev[i, 1], eprev[i, 2], eprev[i, 3], eprev[i, 4] = (
        ego[i, 0],
        ego[i, 1],
        ego[i, 2],
        v,
        w,
    )
    for j in range(vxy.shape[1]):
        vprev[i, j, 0], vprev[i, j, 1] = vxy[i, j, 0], vxy[i, j, 1]
    for j in range(walkers.shape[1]):
        wprev[i, j, 0], wprev[i, j, 1] = walkers[i, j, 0], walkers[i, j, 1]


@numba.njit(_nrt=False, cache=True)
def _reset_env(i, reseed, P, geo, st):
    """Start a new episode in environment i: ego on a lane, traffic clear of it."""
    rpts, rcum, rstart, rlen = geo[6], geo[7], geo[8], geo[9]
    ego, rng = st[0], st[9]
    if reseed:
        rng[i] = next_u64(rng, i)
    r, s = random_route_point(rng, i, rlen)
    x, y, idx = route_pose(rpts, rcum, rstart, r, s, 0)
    h = route_heading(rpts, rstart, r, idx)
    ego[i, 0], ego[i, 1], ego[i, 2] = x, y, h
    st[1][i] = 0
    st[2][i] = 0.0
    st[12][i] = 0.0
    st[24][i] = 0.0
    reset_lane(i, x, y, geo[10], geo[11], geo[12], st[13])
    place_vehicles(i, x, y, P, rpts, rcum, rstart, rlen, st[3], st[4], st[5], st[6], st[14], st[7],
                   rng)  # fmt: skip
    place_walkers(i, x, y, P, st[8], st[7], rng)
    for j in range(st[15].shape[1]):
        st[15][i, j] = -1  # idm.LEAD_NONE
        st[18][i, j] = 0.0
    _remember_start(i, 0.0, 0.0, st)


@numba.njit(_nrt=False, cache=True, inline="always")
def _collision(i, P, circles, ego, vehicle_xy, walkers, border_dist):
    """COLLISION_OBSTACLE if the ego disc touches any obstacle, else BORDER or NONE."""
    x, y, er = ego[i, 0], ego[i, 1], P[P_EGO_R]
    for j in range(vehicle_xy.shape[1]):
        lim = er + P[P_VEH_R]
        if (vehicle_xy[i, j, 0] - x) ** 2 + (vehicle_xy[i, j, 1] - y) ** 2 < lim * lim:
            return COLLISION_OBSTACLE
    for j in range(walkers.shape[1]):
        lim = er + P[P_WALK_R]
        if (walkers[i, j, 0] - x) ** 2 + (walkers[i, j, 1] - y) ** 2 < lim * lim:
            return COLLISION_OBSTACLE
    if border_dist < er:
        return COLLISION_BORDER
    for n in range(circles.shape[0]):
        lim = er + circles[n, 2]
        if (circles[n, 0] - x) ** 2 + (circles[n, 1] - y) ** 2 < lim * lim:
            return COLLISION_BORDER
    return COLLISION_NONE


@numba.njit(_nrt=False, cache=True, inline="always")
def _observe(i, P, angles, offsets, geo, st, obs):
    """Collision code of car i now, and its readings written to obs[i]."""
    segs, circles, gorigin, gshape, cstart, citems = geo[0], geo[1], geo[2], geo[3], geo[4], geo[5]
    ego, vehicle_xy, walkers, rng, cand, near = st[0], st[7], st[8], st[9], st[10], st[11]
    eprev = st[22]
    moved = abs(eprev[i, 3]) * P[P_DT] if P[P_SLOTS] > 0.0 else 0.0
    nc, border_dist = cull_borders(i, P, segs, gorigin, gshape, cstart, citems, ego, cand, moved)
    code = _collision(i, P, circles, ego, vehicle_xy, walkers, border_dist)
    sense(i, P, angles, offsets, segs, circles, ego, eprev, vehicle_xy, st[20], walkers, st[21], rng,
          cand, nc, near, obs)  # fmt: skip
    return code


@numba.njit(_nrt=False, cache=True)
def _reset_and_sense(i, reseed, P, angles, offsets, geo, st, obs):
    _reset_env(i, reseed, P, geo, st)
    _observe(i, P, angles, offsets, geo, st, obs)


@numba.njit(_nrt=False, cache=True, inline="always")
def _advance(i, v, w, P, angles, offsets, geo, st, obs, step_prog):
    """One control period of environment i; returns its collision code."""
    rpts, rcum, rstart, rlen = geo[6], geo[7], geo[8], geo[9]
    ego, dist, prog = st[0], st[2], st[12]
    dt = P[P_DT]
    _remember_start(i, v, w, st)
    h_mid = ego[i, 2] + 0.5 * w * dt  # midpoint heading: second-order exact for arcs
    x0, y0 = ego[i, 0], ego[i, 1]
    vx, vy = v * math.cos(h_mid), v * math.sin(h_mid)
    ego[i, 0] += vx * dt
    ego[i, 1] += vy * dt
    ego[i, 2] = (ego[i, 2] + w * dt + math.pi) % _TWO_PI - math.pi
    dist[i] += abs(v) * dt
    st[1][i] += 1
    step_prog[i] = lane_progress(i, x0, y0, ego[i, 0], ego[i, 1], P[P_LANE_ADOPT], geo[10],
                                 geo[11], geo[12], st[13])  # fmt: skip
    prog[i] += step_prog[i]
    st[24][i] = st[24][i] + dt if v == 0.0 and w == 0.0 else 0.0
    if P[P_IDM] > 0.0:
        move_vehicles_idm(i, P, geo, st, vx, vy)
        move_walkers_yielding(i, P, st[8], st[7], ego, st[9])
    else:
        move_vehicles_constant(i, P, rpts, rcum, rstart, rlen, st[3], st[4], st[5], st[6], st[7])
        move_walkers_random(i, P, st[8], st[9])
    return _observe(i, P, angles, offsets, geo, st, obs)


@numba.njit(_nrt=False, cache=True, inline="always")
def _step_env(i, mode, twist, P, angles, offsets, geo, st, needs_reset, obs, rew, term, trunc,
              code, final_obs, ep_dist, ep_steps, step_prog, ep_prog):  # fmt: skip
    steps, dist = st[1], st[2]
    if mode == AUTORESET_NEXT_STEP and needs_reset[i]:
        needs_reset[i] = False
        _reset_and_sense(i, True, P, angles, offsets, geo, st, obs)
        rew[i], term[i], trunc[i], code[i] = 0.0, False, False, COLLISION_NONE
        ep_dist[i], ep_steps[i], step_prog[i], ep_prog[i] = 0.0, 0, 0.0, 0.0
        return
    c = _advance(i, twist[i, 0], twist[i, 1], P, angles, offsets, geo, st, obs, step_prog)
    code[i] = c
    term[i] = c != COLLISION_NONE
    trunc[i] = (not term[i]) and steps[i] >= P[P_MAX_STEPS]
    rew[i] = P[P_REW_CRASH] if term[i] else P[P_REW_STEP]
    ep_dist[i], ep_steps[i], ep_prog[i] = dist[i], steps[i], st[12][i]
    if term[i] or trunc[i]:
        if mode == AUTORESET_NEXT_STEP:
            needs_reset[i] = True
        elif mode == AUTORESET_SAME_STEP:
            for k in range(obs.shape[1]):
                final_obs[i, k] = obs[i, k]
            _reset_and_sense(i, True, P, angles, offsets, geo, st, obs)


@numba.njit(_nrt=False, cache=True)
def _step_serial(mode, twist, P, angles, offsets, geo, st, needs_reset, obs, rew, term, trunc,
                 code, final_obs, ep_dist, ep_steps, step_prog, ep_prog):  # fmt: skip
    for i in range(twist.shape[0]):
        _step_env(i, mode, twist, P, angles, offsets, geo, st, needs_reset, obs, rew, term, trunc,
                  code, final_obs, ep_dist, ep_steps, step_prog, ep_prog)  # fmt: skip


@numba.njit(_nrt=False, cache=True, parallel=True)
def _step_parallel(mode, twist, P, angles, offsets, geo, st, needs_reset, obs, rew, term, trunc,
                   code, final_obs, ep_dist, ep_steps, step_prog, ep_prog):  # fmt: skip
    for i in prange(twist.shape[0]):
        _step_env(i, mode, twist, P, angles, offsets, geo, st, needs_reset, obs, rew, term, trunc,
                  code, final_obs, ep_dist, ep_steps, step_prog, ep_prog)  # fmt: skip


@numba.njit(_nrt=False, cache=True)
def _reset_many(index, reseed, P, angles, offsets, geo, st, obs):
    for n in range(index.shape[0]):
        _reset_and_sense(index[n], reseed, P, angles, offsets, geo, st, obs)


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
                     g.route_points, g.route_cum, g.route_start, g.route_length, g.lane_origin,
                     g.lane_shape, g.lane_tangent, g.merge_xy, g.merge_minor, g.merge_pass_s,
                     g.route_merges, g.route_cell_segment)  # fmt: skip
        self.params = scenario_params(cfg)
        ang = sensor_angles_rad()
        off = ray_offsets_rad(cfg.beam_width_deg, cfg.rays_per_sensor)
        self.angles = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        self.offsets = np.stack([np.cos(off), np.sin(off)], axis=1)
        nv, nw = cfg.num_red, cfg.num_orange
        self.ego = np.zeros((n, 3))
        self.steps = np.zeros(n, dtype=np.int64)
        self.dist = np.zeros(n)  # [m] odometer of the current episode
        self.progress = np.zeros(n)  # [m] progress of the current episode (sim/progress.py)
        self.lane = np.zeros((n, 4))  # the lane each car is assigned to (progress.LANE_*)
        self.vehicle_route = np.zeros((n, nv), dtype=np.int64)  # which lane route
        self.vehicle_idx = np.zeros((n, nv), dtype=np.int64)  # segment on the route
        self.vehicle_s = np.zeros((n, nv))  # [m] arc length along the route
        self.vehicle_v = np.zeros((n, nv))  # [m/s]
        self.vehicle_v0 = np.zeros((n, nv))  # [m/s] desired speed (IDM's v0)
        self.vehicle_xy = np.zeros((n, nv, 2))  # [m]
        self.vehicle_lead = np.zeros((n, nv), dtype=np.int64)  # what it waits for (idm.LEAD_*)
        self.vehicle_wait = np.zeros((n, nv))  # [s] how long it has been standing
        # x, y [m], heading [rad], speed [m/s], cos and sin of the heading
        self.walkers = np.zeros((n, nw, 6))
        self.rng = np.zeros(n, dtype=np.uint64)
        # Where the step started: ego (x, y, heading, v, omega) and the obstacles' centres.
        self.ego_prev = np.zeros((n, 5))
        self._vehicle_prev = np.zeros((n, nv, 2))
        self._walker_prev = np.zeros((n, nw, 2))
        # Per-env scratch for the sensing and IDM kernels (no allocation in the hot loop).
        widest_cell = int(np.diff(g.cell_start).max(initial=0))
        self._cand = np.zeros((n, max(widest_cell, 1)), dtype=np.int64)
        self._near = np.zeros((n, max(nv + nw, 1), 3))
        self._gap = np.zeros((n, nv))
        self._vlead = np.zeros((n, nv))
        self._goes = np.zeros((n, nv), dtype=np.int64)
        self._crowd = np.zeros((n, nv), dtype=np.bool_)
        self.ego_still = np.zeros(n)  # [s] the ego car has stood still (idm: passing it)
        self._st = (self.ego, self.steps, self.dist, self.vehicle_route, self.vehicle_idx,
                    self.vehicle_s, self.vehicle_v, self.vehicle_xy, self.walkers, self.rng,
                    self._cand, self._near, self.progress, self.lane, self.vehicle_v0,
                    self.vehicle_lead, self._gap, self._vlead, self.vehicle_wait, self._goes,
                    self._vehicle_prev, self._walker_prev, self.ego_prev, self._crowd,
                    self.ego_still)  # fmt: skip
        self.needs_reset = np.zeros(n, dtype=np.bool_)
        self.obs = np.zeros((n, len(self.angles)), dtype=np.float32)
        self.final_obs = np.zeros_like(self.obs)
        self.reward = np.zeros(n, dtype=np.float32)
        self.terminated = np.zeros(n, dtype=np.bool_)
        self.truncated = np.zeros(n, dtype=np.bool_)
        self.collision = np.zeros(n, dtype=np.int8)
        self.ep_dist = np.zeros(n)
        self.ep_steps = np.zeros(n, dtype=np.int64)
        self.step_progress = np.zeros(n)  # [m] progress of the last step
        self.ep_progress = np.zeros(n)  # [m] progress of the episode the last step belonged to
        self._twist = np.zeros((n, 2))
        self._step = _step_parallel if parallel else _step_serial

    def reset(self, index: np.ndarray, states: np.ndarray | None) -> None:
        """Start new episodes in envs ``index``: from ``states`` (seeded) or their own streams."""
        index = np.asarray(index, dtype=np.int64)
        if states is not None:
            self.rng[index] = states
        self.needs_reset[index] = False
        self.step_progress[index] = 0.0
        _reset_many(index, states is None, self.params, self.angles, self.offsets, self._geo,
                    self._st, self.obs)  # fmt: skip

    def place_ego(self, i: int, x_m: float, y_m: float, heading_rad: float) -> None:
        """Put car ``i`` at a pose (scripted drives, tests): its lane becomes the nearest.

        The episode's counters and the traffic stay as they are; the readings refresh.
        """
        g = self.geometry
        self.ego[i] = (x_m, y_m, heading_rad)
        self.ego_prev[i] = (x_m, y_m, heading_rad, 0.0, 0.0)
        reset_lane(
            i, float(x_m), float(y_m), g.lane_origin, g.lane_shape, g.lane_tangent, self.lane
        )
        self.collision_now(i)

    def place_vehicle(self, i: int, j: int, route: int, s_m: float, speed_mps: float) -> None:
        """Put vehicle ``j`` of env ``i`` at arc length ``s_m`` of ``route``, driving at
        ``speed_mps``, which also becomes its desired speed (scripted scenes, tests)."""
        g = self.geometry
        base, end = g.route_start[route], g.route_start[route + 1]
        s_m = float(s_m) % float(g.route_length[route])
        idx = int(np.searchsorted(g.route_cum[base:end], s_m, side="right")) - 1
        x, y, idx = route_pose(g.route_points, g.route_cum, g.route_start, route, s_m, idx)
        self.vehicle_route[i, j], self.vehicle_s[i, j], self.vehicle_idx[i, j] = route, s_m, idx
        self.vehicle_xy[i, j] = (x, y)
        self._vehicle_prev[i, j] = (x, y)
        self.vehicle_v[i, j] = self.vehicle_v0[i, j] = speed_mps
        self.vehicle_wait[i, j] = 0.0
        self.collision_now(i)

    def collision_now(self, i: int) -> int:
        """Collision code of env ``i`` in its current state (refreshes its readings)."""
        return int(
            _observe(i, self.params, self.angles, self.offsets, self._geo, self._st, self.obs)
        )

    def step(self, twist: np.ndarray) -> None:
        """Advance every env by one control period with (speed, turn rate) rows of ``twist``."""
        self._step(self.mode, twist, self.params, self.angles, self.offsets, self._geo, self._st,
                   self.needs_reset, self.obs, self.reward, self.terminated, self.truncated,
                   self.collision, self.final_obs, self.ep_dist, self.ep_steps, self.step_progress,
                   self.ep_progress)  # fmt: skip
