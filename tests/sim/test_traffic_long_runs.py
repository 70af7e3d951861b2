"""Long runs of the yielding traffic: no deadlock, nothing overlaps, walkers keep walking.

A vehicle may stand a while (behind a queue, waiting at a merge for a slow
vehicle to pass), but never for more than ``MAX_WAIT_S`` unless the chain of
what it waits for ends at the car or a walker: the deadlock rule of
``sim/idm.py`` breaks every cycle. Measured: longest such wait 16 s with the
8 vehicles of ``urban`` and 33 s with 20 (500 s runs, STOP car).
"""

import numpy as np
import pytest

from echodrive.layout import Action
from echodrive.sim import UrbanVectorEnv, get_scenario
from echodrive.sim.idm import LEAD_EGO, LEAD_WALKER, STOPPED_MPS

MAX_WAIT_S = 60.0  # [s] longest a vehicle may stand without the car or a walker to blame


def _long_run(cfg, num_envs: int, steps: int, action: int, seed: int) -> dict:
    env = UrbanVectorEnv(num_envs, cfg, max_steps=steps + 1, autoreset_mode="same_step")
    env.reset(seed=seed)
    w, dt, nv = env.world, cfg.control_period_s, cfg.num_red
    rows = np.arange(num_envs)[:, None]
    unexplained = np.zeros((num_envs, nv))
    out = {"worst_wait_s": 0.0, "min_vv_m": np.inf, "min_vw_m": np.inf, "min_we_m": np.inf}
    on_road = crossings = 0
    was_on_road = _on_road(cfg, w.walkers[..., 0], w.walkers[..., 1])
    pair = ~np.eye(nv, dtype=bool)
    acts = np.full(num_envs, action, dtype=np.int64)
    for _ in range(steps):
        env.step(acts)
        root = w.vehicle_lead.copy()
        for _hop in range(nv):  # follow each chain of waits to its end (a cycle never ends)
            root = np.where(root >= 0, w.vehicle_lead[rows, np.maximum(root, 0)], root)
        blamed = (root == LEAD_EGO) | (root == LEAD_WALKER)
        standing = w.vehicle_v < STOPPED_MPS
        unexplained = np.where(standing & ~blamed, unexplained + dt, 0.0)
        out["worst_wait_s"] = max(out["worst_wait_s"], float(unexplained.max()))
        vxy, wxy, ego = w.vehicle_xy, w.walkers[..., :2], w.ego[:, None, :2]
        dvv = np.hypot(*(vxy[:, :, None] - vxy[:, None, :]).transpose(3, 0, 1, 2))
        out["min_vv_m"] = min(out["min_vv_m"], float(dvv[:, pair].min()))
        dvw = np.hypot(*(vxy[:, :, None] - wxy[:, None, :]).transpose(3, 0, 1, 2))
        out["min_vw_m"] = min(out["min_vw_m"], float(dvw.min()))
        out["min_we_m"] = min(
            out["min_we_m"], float(np.hypot(*(wxy - ego).transpose(2, 0, 1)).min())
        )
        now = _on_road(cfg, wxy[..., 0], wxy[..., 1])
        on_road += int(now.sum())
        crossings += int((now != was_on_road).sum())
        was_on_road = now
    out["walker_on_road_share"] = on_road / (steps * num_envs * cfg.num_orange)
    out["walker_road_edges_crossed"] = crossings
    return out


def _on_road(cfg, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    a, h = cfg.map_half_size_m, cfg.road_width_m / 2
    r = np.hypot(x, y)
    ring = np.maximum(abs(x), abs(y)) >= a - 2 * h
    arms = (abs(x) <= h) | (abs(y) <= h)
    return (ring | arms | (r <= cfg.roundabout_radius_m)) & (r > cfg.island_radius_m)


@pytest.fixture(scope="module")
def urban_standing_car():
    return _long_run(get_scenario("urban"), 64, 6000, Action.STOP, seed=7)  # 64 x 600 s


def test_no_vehicle_waits_forever_in_urban(urban_standing_car):
    assert urban_standing_car["worst_wait_s"] < MAX_WAIT_S


def test_no_deadlock_in_dense_traffic_at_the_roundabout():
    """20 vehicles (the roundabout and the ring merges see queues): still no deadlock."""
    cfg = get_scenario("urban", num_red=20)
    out = _long_run(cfg, 32, 6000, Action.STOP, seed=11)
    assert out["worst_wait_s"] < MAX_WAIT_S
    assert out["min_vv_m"] >= 2 * cfg.red_radius_m


def test_vehicles_never_overlap_each_other_or_walkers(urban_standing_car):
    cfg = get_scenario("urban")
    assert urban_standing_car["min_vv_m"] >= 2 * cfg.red_radius_m
    assert urban_standing_car["min_vw_m"] >= cfg.red_radius_m + cfg.orange_radius_m


def test_walkers_never_step_into_a_standing_car(urban_standing_car):
    cfg = get_scenario("urban")
    keep = cfg.orange_radius_m + cfg.ego_radius_m + cfg.walker_margin_m
    assert urban_standing_car["min_we_m"] >= keep - 1e-9


def test_walkers_still_cross_the_roads(urban_standing_car):
    assert urban_standing_car["walker_on_road_share"] > 0.3
    assert urban_standing_car["walker_road_edges_crossed"] > 1000


def test_walkers_never_step_into_a_moving_car():
    """A car driving at random may run into a walker (its own crash); a walker never walks
    into the car: every walker that touches it stood still or stepped away from it."""
    cfg = get_scenario("urban")
    env = UrbanVectorEnv(64, cfg, autoreset_mode="next_step")
    env.reset(seed=3)
    w = env.world
    rng = np.random.default_rng(0)
    lim = cfg.orange_radius_m + cfg.ego_radius_m
    touched = 0
    for _ in range(2000):
        before = w.walkers[..., :2].copy()
        fresh = w.needs_reset.copy()
        env.step(rng.integers(0, 4, 64))
        d = np.hypot(*(w.walkers[..., :2] - w.ego[:, None, :2]).transpose(2, 0, 1))
        hit = (d < lim) & ~fresh[:, None]
        touched += int(hit.sum())
        d_before = np.hypot(*(before - w.ego[:, None, :2]).transpose(2, 0, 1))
        assert (d[hit] >= d_before[hit] - 1e-12).all()
    assert touched > 0  # the random car did run into walkers, so the check ran
