"""The recovery manoeuvres in the simulator: scripted traps are escaped, nothing seen is hit.

The driver is a plain one (FORWARD where the shield allows it, else STOP),
so what gets the car out is the recovery alone.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from echodrive.deploy.recovery import Phase, RecoveringPolicy
from echodrive.deploy.shield import allowed_actions
from echodrive.layout import Action
from echodrive.train.learners.base import default_shield, recovery_for

SHIELD = default_shield("urban")
OUTER_WALL_X = 40.0  # [m] the east side of the outer ring (sim/world.py)


def forward_where_allowed(ranges_m: np.ndarray) -> np.ndarray:
    ok = allowed_actions(ranges_m, SHIELD)[:, Action.FORWARD]
    return np.where(ok, int(Action.FORWARD), int(Action.STOP))


def drive(env, steps: int, recovery: bool):
    """Drive ``env`` (already placed) ``steps`` steps; (driver, ego poses, collided)."""
    driver = (
        RecoveringPolicy(forward_where_allowed, SHIELD, recovery_for("urban"))
        if recovery
        else forward_where_allowed
    )
    obs = env.world.obs[0].copy()
    poses = [env.world.ego[0].copy()]
    for _ in range(steps):
        obs, _r, term, trunc, info = env.step(int(driver(obs[None])[0]))
        poses.append(env.world.ego[0].copy())
        if term or trunc:
            return driver, np.array(poses), bool(info["collision"])
    return driver, np.array(poses), False


def scene(x: float, y: float, heading: float, *, vehicles: int = 0, scenario="empty-roads"):
    from echodrive.sim import UrbanEnv, get_scenario

    cfg = get_scenario(scenario, num_red=vehicles, num_orange=0, max_steps=2000)
    env = UrbanEnv(cfg, manoeuvres=True)
    env.reset(seed=0)
    env.world.place_ego(0, x, y, heading)
    assert env.world.collision_now(0) == 0
    return env


def test_the_wall_side_trap_is_escaped():
    """Alongside the outer wall, 0.15 m off it and angled 10 degrees toward it: no move of
    the four keeps the shield's margin. Without the recovery the car stands there; with
    it the car turns away and drives on."""
    x = OUTER_WALL_X - 1.0 - 0.15
    heading = math.pi / 2 - math.radians(10)
    env = scene(x, 0.0, heading)
    assert allowed_actions(env.world.obs[:1], SHIELD)[0].tolist() == [False, True, False, False]
    _, stuck, crashed = drive(env, 300, recovery=False)
    assert not crashed and np.hypot(*(stuck[-1, :2] - stuck[0, :2])) == 0.0
    env = scene(x, 0.0, heading)
    driver, poses, crashed = drive(env, 100, recovery=True)
    assert not crashed
    assert _farthest_m(poses) > 8.0  # across the road
    assert driver.recovery.started[0] >= 1


def test_a_car_facing_into_a_corner_gets_out():
    """In the outer ring's north-east corner, facing the corner 1.3 m off both walls."""
    env = scene(OUTER_WALL_X - 2.3, OUTER_WALL_X - 2.3, math.pi / 4)
    driver, poses, crashed = drive(env, 400, recovery=True)
    assert not crashed
    assert _farthest_m(poses) > 20.0
    assert driver.recovery.spins[0] >= 1


def test_a_standoff_with_a_standing_vehicle_is_resolved():
    """A vehicle stands in the car's lane ahead and will never move (desired speed 0): the
    car drives up to it, is stopped by the shield, turns away and leaves."""
    from echodrive.sim import UrbanEnv, get_scenario

    cfg = get_scenario("urban", num_red=1, num_orange=0, max_steps=2000)
    env = UrbanEnv(cfg, manoeuvres=True)
    env.reset(seed=0)
    w = env.world
    g = w.geometry
    # The route that runs north along the east side: put the ego on it, the vehicle ahead.
    route, s_ego = _route_point_near(g, 36.5, -5.0)
    w.place_vehicle(0, 0, route, s_ego + 8.0, 0.0)
    start = _route_xy(g, route, s_ego)
    heading = _route_heading(g, route, s_ego)
    w.place_ego(0, *start, heading)
    vehicle = w.vehicle_xy[0, 0].copy()
    driver, poses, crashed = drive(env, 600, recovery=True)
    assert not crashed
    gaps = np.hypot(*(poses[:, :2] - vehicle).T) - cfg.ego_radius_m - cfg.red_radius_m
    assert gaps.min() < 1.0  # it did drive up to the vehicle
    assert gaps[-1] > 5.0  # and is well away from it now
    assert driver.recovery.started[0] >= 1


@pytest.mark.parametrize("seed", range(6))
def test_no_manoeuvre_moves_into_anything(seed):
    """Cars dropped at random poses close to the walls of an empty world: over every step
    the recovery drove, the car never touched anything."""
    from echodrive.sim import UrbanEnv

    rng = np.random.default_rng(seed)
    env = UrbanEnv("empty-roads", manoeuvres=True, max_steps=3000)
    env.reset(seed=seed)
    for _ in range(5):
        while True:  # a pose 0.05-0.5 m off the outer wall, at any angle to it
            x = OUTER_WALL_X - 1.0 - rng.uniform(0.05, 0.5)
            y, heading = rng.uniform(-30, 30), rng.uniform(-math.pi, math.pi)
            env.world.place_ego(0, x, y, heading)
            if env.world.collision_now(0) == 0:
                break
        driver = RecoveringPolicy(forward_where_allowed, SHIELD, recovery_for("urban"))
        obs = env.world.obs[0].copy()
        for _ in range(400):
            motion = int(driver(obs[None])[0])
            obs, _r, term, _trunc, info = env.step(motion)
            if term:
                assert driver.last_phase[0] == Phase.OFF, (
                    f"{info['collision'].kind} during {Phase(driver.last_phase[0]).name}"
                )
                break


def _farthest_m(poses: np.ndarray) -> float:
    """How far from its start the car got [m]."""
    return float(np.hypot(*(poses[:, :2] - poses[0, :2]).T).max())


def _route_point_near(g, x: float, y: float) -> tuple[int, float]:
    """(route, arc length [m]) of the route point nearest (x, y)."""
    pts = g.route_points
    k = int(np.argmin(np.hypot(pts[:, 0] - x, pts[:, 1] - y)))
    route = int(np.searchsorted(g.route_start, k, side="right")) - 1
    return route, float(g.route_cum[k])


def _route_xy(g, route: int, s: float) -> tuple[float, float]:
    from echodrive.sim.traffic import route_pose

    x, y, _ = route_pose(g.route_points, g.route_cum, g.route_start, route, s, 0)
    return float(x), float(y)


def _route_heading(g, route: int, s: float) -> float:
    ahead = _route_xy(g, route, s + 0.5)
    here = _route_xy(g, route, s)
    return math.atan2(ahead[1] - here[1], ahead[0] - here[0])
