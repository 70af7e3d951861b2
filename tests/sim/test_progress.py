"""Progress along the lanes on scripted drives: lane following, wrong way, circling, U-turns."""

import math

import numpy as np
import pytest

from echodrive.layout import Action
from echodrive.sim import UrbanEnv, UrbanVectorEnv, get_scenario
from echodrive.sim.baselines import make_policy
from echodrive.sim.rollout import Rollout, run_episodes
from echodrive.sim.world import lane_routes

ROUTES = lane_routes(get_scenario("empty-roads"))
LANE_FOLLOWING_MIN_RATIO = 0.98  # corners are cut (2.3 m turn circle): measured 0.990-0.995


def _env() -> UrbanEnv:
    env = UrbanEnv("empty-roads", max_steps=100_000)
    env.reset(seed=0)
    return env


class _Route:
    """A closed lane route as a polyline with arc length, for a pursuit controller."""

    def __init__(self, points: np.ndarray) -> None:
        self.pts = np.vstack([points, points[:1]])
        self.seg = np.diff(self.pts, axis=0)
        self.len = np.hypot(*self.seg.T)
        self.cum = np.concatenate([[0.0], np.cumsum(self.len)])

    def at(self, s: float) -> np.ndarray:
        s %= self.cum[-1]
        k = int(np.searchsorted(self.cum, s, side="right")) - 1
        return self.pts[k] + (s - self.cum[k]) / self.len[k] * self.seg[k]

    def arc_of(self, p: np.ndarray) -> float:
        t = np.clip(((p - self.pts[:-1]) * self.seg).sum(axis=1) / self.len**2, 0.0, 1.0)
        d = np.hypot(*(self.pts[:-1] + t[:, None] * self.seg - p).T)
        k = int(d.argmin())
        return float(self.cum[k] + t[k] * self.len[k])

    def start_pose(self) -> tuple[float, float, float]:
        """Middle of the longest segment, heading along it."""
        k = int(self.len.argmax())
        x, y = self.pts[k] + 0.5 * self.seg[k]
        return float(x), float(y), math.atan2(self.seg[k, 1], self.seg[k, 0])


def _follow(env: UrbanEnv, route: _Route, steps: int) -> dict:
    """Pure pursuit 2.5 m ahead on ``route`` at the ego's speed, turn rate within +-1.2 rad/s."""
    cfg = env.scenario
    info: dict = {}
    for _ in range(steps):
        x, y, h = env.world.ego[0]
        tx, ty = route.at(route.arc_of(np.array([x, y])) + 2.5)
        err = (math.atan2(ty - y, tx - x) - h + math.pi) % (2 * math.pi) - math.pi
        w = float(np.clip(err / cfg.control_period_s, -cfg.turn_rate_radps, cfg.turn_rate_radps))
        _o, _r, term, _t, info = env.step_twist(cfg.ego_speed_mps, w)
        assert not term, info
    return info


def _lap_steps(env: UrbanEnv, route: _Route) -> int:
    return int(route.cum[-1] / (env.scenario.ego_speed_mps * env.scenario.control_period_s))


@pytest.mark.parametrize("r", range(len(ROUTES)))
def test_following_a_lane_for_a_lap_makes_progress_equal_to_the_odometer(r):
    env, route = _env(), _Route(ROUTES[r])
    env.world.place_ego(0, *route.start_pose())
    info = _follow(env, route, _lap_steps(env, route))
    odo = info["distance_m"]
    assert odo > 0.99 * route.cum[-1]
    assert LANE_FOLLOWING_MIN_RATIO * odo <= info["episode_progress_m"] <= odo + 1e-9


@pytest.mark.parametrize("r", range(len(ROUTES)))
def test_driving_a_lane_the_wrong_way_makes_negative_progress(r):
    env, route = _env(), _Route(ROUTES[r][::-1])
    env.world.place_ego(0, *route.start_pose())
    info = _follow(env, route, _lap_steps(env, route))
    assert info["episode_progress_m"] <= -LANE_FOLLOWING_MIN_RATIO * info["distance_m"]


def test_straight_lane_progress_is_the_odometer_step_by_step():
    env, route = _env(), _Route(ROUTES[0])
    env.world.place_ego(0, *route.start_pose())
    for _ in range(50):
        _o, _r, _te, _tr, info = env.step(Action.FORWARD)
        assert info["progress_m"] == pytest.approx(env.scenario.ego_speed_mps * 0.1, abs=1e-12)
    assert info["episode_progress_m"] == pytest.approx(info["distance_m"], abs=1e-9)


@pytest.mark.parametrize(
    ("pose", "action"),
    [
        ((20.0, -38.8, 0.0), Action.LEFT),  # a 2.3 m circle on the bottom ring road's centre line
        ((20.0, -34.2, math.pi), Action.LEFT),
        ((20.0, -38.8, math.pi), Action.RIGHT),
        ((2.3, -20.0, math.pi / 2), Action.LEFT),  # across both lanes of the south arm
    ],
)
def test_circling_across_both_lanes_makes_about_no_progress(pose, action):
    env = _env()
    env.world.place_ego(0, *pose)
    for _ in range(2000):  # 19 laps, 556 m on the odometer
        _o, _r, term, _t, info = env.step(action)
        assert not term
    assert info["distance_m"] > 550.0
    assert abs(info["episode_progress_m"]) < 5.0  # measured 2.2 m: less than one lap's residue


def test_spinning_on_the_spot_makes_about_no_progress():
    env = _env()
    env.world.place_ego(0, 20.0, -38.25, 0.0)
    for _ in range(2000):
        _o, _r, term, _t, info = env.step_twist(2.78, 5.0)  # a 0.56 m circle
        assert not term
    assert abs(info["episode_progress_m"]) < 1.5


def test_standing_still_makes_no_progress():
    env = _env()
    for _ in range(100):
        _o, _r, _te, _tr, info = env.step(Action.STOP)
        assert info["progress_m"] == 0.0
    assert info["episode_progress_m"] == 0.0 and info["distance_m"] == 0.0


def test_after_a_u_turn_the_other_lane_counts_once_adopted():
    """Eastbound on the bottom ring road, a U-turn left into the westbound lane, drive on."""
    env = _env()
    env.world.place_ego(0, 15.0, -38.8, 0.0)  # the U-turn's circle is centred on the centre line
    for _ in range(20):
        env.step(Action.FORWARD)
    for _ in range(26):  # half a turn in 2.6 s: now westbound at y = -34.2
        assert not env.step_twist(env.scenario.ego_speed_mps, math.pi / 2.6)[2]
    gains = []
    for _ in range(45):
        _o, _r, term, _t, info = env.step(Action.FORWARD)
        assert not term
        gains.append(info["progress_m"])
    adopt_m = 7.0 - 2.0 + 1.0  # road width - car diameter + 1 m (params.py)
    step_m = env.scenario.ego_speed_mps * 0.1
    flip = next(k for k, g in enumerate(gains) if g > 0)
    assert flip <= math.ceil(adopt_m / step_m)  # the U-turn's second half already counts
    assert all(g == pytest.approx(-step_m) for g in gains[:flip])  # against the lane it came from
    assert all(g == pytest.approx(step_m) for g in gains[flip:])  # then along the new lane


def test_reset_info_reports_zero_progress_in_both_envs():
    env = _env()
    env.step(Action.FORWARD)
    info = env.reset(seed=1)[1]
    assert info["progress_m"] == 0.0 and info["episode_progress_m"] == 0.0
    _obs, vinfo = UrbanVectorEnv(3).reset(seed=0)
    for key in ("progress_m", "episode_progress_m"):
        assert vinfo[key].dtype == np.float64 and not vinfo[key].any()


def test_vector_info_progress_is_float64_per_env_and_sums_to_the_episode():
    env = UrbanVectorEnv(4, "empty-roads", autoreset_mode="same_step")
    env.reset(seed=3)
    total = np.zeros(4)
    for _ in range(30):
        _o, _r, term, trunc, info = env.step(np.zeros(4, dtype=np.int64))
        assert info["progress_m"].dtype == np.float64 and info["progress_m"].shape == (4,)
        total += info["progress_m"]
        assert not (term | trunc).any()
    np.testing.assert_allclose(info["episode_progress_m"], total, atol=1e-9)


def test_rollout_records_each_episodes_progress():
    seeds = list(range(40, 52))
    out = run_episodes(make_policy("forward"), seeds)
    assert out.progress_m.shape == (len(seeds),) and (out.progress_m <= out.distance_m + 1e-9).all()
    for k, seed in enumerate(seeds):  # the same as a single env driven to the end
        env = UrbanEnv()
        env.reset(seed=seed)
        while True:
            _o, _r, te, tr, info = env.step(Action.FORWARD)
            if te or tr:
                break
        assert out.progress_m[k] == info["episode_progress_m"]
    with Rollout(make_policy("forward"), 4, seed=40) as rollout:
        first = next(rollout.episodes())
    assert first.progress_m == out.progress_m[first.env]


def test_run_episodes_ends_a_drive_that_stalls():
    # Parked: less than 1 m of progress over 50 steps ends the drive.
    out = run_episodes(make_policy("stop"), [1, 2], "empty-roads", stall_steps=50, stall_m=1.0)
    assert out.stalled.all() and (out.steps == 50).all() and (out.collision == 0).all()
    # Driving along the lane makes 0.28 m a step: it never stalls, and stops at its cap.
    fwd = run_episodes(make_policy("forward"), [5], "empty-roads", stop_at_progress_m=20.0,
                       stall_steps=50, stall_m=1.0)  # fmt: skip
    assert not fwd.stalled[0] and (fwd.progress_m[0] >= 20.0 or fwd.collision[0] != 0)
    # The window slides: 60 steps of FORWARD (0.278 m each), then STOP. At step t > 60 the
    # last 50 steps hold 110 - t steps of FORWARD, under 1 m from t = 107 on.
    n = {"t": 0}

    def drive_then_park(obs):
        n["t"] += 1
        return np.full(len(obs), Action.FORWARD if n["t"] <= 60 else Action.STOP)

    late = run_episodes(drive_then_park, [5], "empty-roads", stall_steps=50, stall_m=1.0)
    assert late.stalled[0] and late.collision[0] == 0
    assert late.steps[0] == 107


def test_run_episodes_stops_at_a_progress_cap():
    out = run_episodes(make_policy("stop"), [1], "empty-roads", stop_at_progress_m=0.0)
    assert out.steps[0] == 1  # zero progress reaches a cap of 0 m on the first step
    fwd = run_episodes(make_policy("forward"), [5], "empty-roads", stop_at_progress_m=3.0)
    assert 3.0 <= fwd.progress_m[0] < 3.0 + 0.28 or fwd.collision[0] != 0
