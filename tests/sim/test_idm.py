"""Traffic that yields: IDM braking, queues, walkers in the lane, merges, no overlap."""

import numpy as np
import pytest

from echodrive.layout import Action
from echodrive.sim import UrbanEnv, get_scenario
from echodrive.sim.idm import (
    BACK_OFF_AFTER_S,
    BACK_OFF_MPS,
    BACK_OFF_ROOM_M,
    BACKSTOP_MARGIN_M,
    LEAD_EGO,
    LEAD_WALKER,
)
from echodrive.sim.world import build_world

CFG = get_scenario("urban")
S0, R = CFG.idm_s0_m, CFG.red_radius_m
EPS = 1e-9  # [m] the backstop puts a vehicle exactly s0 behind, up to rounding
RING = 0  # the counter-clockwise outer ring lane; its first side runs north along x = 38.25


def _scene(num_red: int, num_orange: int = 0) -> UrbanEnv:
    env = UrbanEnv(get_scenario("urban", num_red=num_red, num_orange=num_orange), max_steps=10**6)
    env.reset(seed=0)
    return env


def _ego_on_ring(env: UrbanEnv, s_m: float) -> None:
    env.world.place_ego(0, 38.25, -38.25 + s_m, np.pi / 2)


def test_idm_vehicle_brakes_to_a_stop_at_least_s0_behind_a_stopped_car():
    env = _scene(num_red=1)
    _ego_on_ring(env, 50.0)
    env.world.place_vehicle(0, 0, RING, 25.0, CFG.red_speed_max_mps)
    w = env.world
    gaps, speeds = [], []
    for _ in range(400):  # 40 s standing still
        env.step(Action.STOP)
        gaps.append(w.ego[0, 1] - w.vehicle_xy[0, 0, 1] - CFG.ego_radius_m - R)  # bumper gap [m]
        speeds.append(w.vehicle_v[0, 0])
    gaps, speeds = np.array(gaps), np.array(speeds)
    assert gaps.min() >= S0 - EPS  # never closer than the standstill gap, so never touching
    assert gaps[-1] <= S0 + 0.3  # and it did drive up to it
    assert speeds[-1] == 0.0 and w.vehicle_lead[0, 0] == LEAD_EGO
    assert (np.diff(gaps) <= 1e-12).all()  # it approaches, never backs off
    assert (np.diff(speeds) <= 1e-12).all()  # from v0 it only slows down
    decel = -np.diff(speeds) / CFG.control_period_s
    assert decel.max() <= 2.0 * CFG.idm_b_mps2  # a stopped car 21 m ahead needs no emergency stop


def test_a_queue_forms_behind_a_stopped_car_each_vehicle_s0_behind_the_next():
    env = _scene(num_red=3)
    _ego_on_ring(env, 60.0)
    for j, s in enumerate((40.0, 30.0, 20.0)):
        env.world.place_vehicle(0, j, RING, s, 2.0)
    for _ in range(600):
        env.step(Action.STOP)
    w = env.world
    ys = [w.ego[0, 1], *w.vehicle_xy[0, :, 1]]
    gaps = -np.diff(ys) - np.array([CFG.ego_radius_m + R, 2 * R, 2 * R])
    assert (gaps >= S0 - EPS).all() and (gaps <= S0 + 0.5).all()
    assert (w.vehicle_v[0] == 0.0).all()
    assert list(w.vehicle_lead[0]) == [LEAD_EGO, 0, 1]


def test_a_vehicle_stops_for_a_walker_standing_in_its_lane():
    env = _scene(num_red=1, num_orange=1)
    _ego_on_ring(env, 200.0)  # far round the ring
    w = env.world
    w.walkers[0, 0, :4] = (38.25, 0.0, 0.0, 0.0)  # standing on the lane [m, m, rad, m/s]
    env.world.place_vehicle(0, 0, RING, 20.0, 2.5)  # at y = -18.25
    for _ in range(300):
        env.step(Action.STOP)
    gap = w.walkers[0, 0, 1] - w.vehicle_xy[0, 0, 1] - R - CFG.orange_radius_m
    assert S0 - EPS <= gap <= S0 + 0.3
    assert w.vehicle_v[0, 0] == 0.0 and w.vehicle_lead[0, 0] == LEAD_WALKER


def test_a_vehicle_passes_a_car_standing_in_the_other_lane():
    env = _scene(num_red=1)
    env.world.place_ego(0, 34.75, 0.0, -np.pi / 2)  # the clockwise inner lane, 3.5 m across
    env.world.place_vehicle(0, 0, RING, 25.0, 2.0)
    for _ in range(200):
        _o, _r, term, _t, _i = env.step(Action.STOP)
        assert not term
    assert env.world.vehicle_xy[0, 0, 1] > 10.0  # drove on past y = 0


def _beside_the_lane(x_m: float, pass_after_s: float) -> tuple[UrbanEnv, list[float]]:
    """A car standing at x = ``x_m`` in the ring road; a vehicle comes up its lane at 38.25.

    Returns the env after 40 s and the centre distances between them, step by step.
    """
    cfg = get_scenario("urban", num_red=1, num_orange=0, pass_after_s=pass_after_s)
    env = UrbanEnv(cfg, max_steps=10**6)
    env.reset(seed=0)
    env.world.place_ego(0, x_m, 0.0, -np.pi / 2)
    env.world.place_vehicle(0, 0, RING, 25.0, 2.0)
    w, dist = env.world, []
    for _ in range(400):
        _o, _r, term, _t, _i = env.step(Action.STOP)
        assert not term
        dist.append(float(np.hypot(*(w.vehicle_xy[0, 0] - w.ego[0, :2]))))
    return env, dist


def test_a_vehicle_passes_a_car_that_stands_beside_its_lane_once_it_has_stood_a_while():
    # 2.25 m from the lane's centre: within the path (1.5 m + the car's 1 m), so the vehicle
    # stops for it; the discs would clear by 0.25 m, more than pass_clearance_m, so once the
    # car has stood pass_after_s the vehicle drives on past it, never closer than the backstop.
    env, dist = _beside_the_lane(36.0, pass_after_s=CFG.pass_after_s)
    w = env.world
    assert w.vehicle_xy[0, 0, 1] > 10.0  # past y = 0
    assert min(dist) >= CFG.ego_radius_m + R + 0.05 - EPS
    assert w.ego_still[0] == pytest.approx(400 * CFG.control_period_s)
    # Without the rule it waits for the car for good.
    env, _ = _beside_the_lane(36.0, pass_after_s=1e6)
    assert env.world.vehicle_xy[0, 0, 1] < 0.0 and env.world.vehicle_v[0, 0] == 0.0
    assert env.world.vehicle_lead[0, 0] == LEAD_EGO


def test_a_vehicle_still_waits_for_a_car_standing_in_its_path():
    # 1.25 m from the lane's centre: a vehicle passing would touch it, so it waits.
    env, _ = _beside_the_lane(37.0, pass_after_s=CFG.pass_after_s)
    w = env.world
    assert w.vehicle_xy[0, 0, 1] < 0.0 and w.vehicle_v[0, 0] == 0.0
    assert w.vehicle_lead[0, 0] == LEAD_EGO


def test_a_vehicle_backs_off_from_a_car_that_stands_just_in_front_of_it():
    # The car cut in 0.3 m ahead of a standing vehicle: boxed in, it could never move again.
    env = _scene(num_red=1)
    w = env.world
    env.world.place_vehicle(0, 0, RING, 25.0, 0.0)  # at y = -13.25, heading north
    env.world.place_ego(0, 38.25, -13.25 + 2 * R + 0.3, -np.pi / 2)  # facing it
    gaps, ys = [], []
    for _ in range(200):
        _o, _r, term, _t, _i = env.step(Action.STOP)
        assert not term
        gaps.append(w.ego[0, 1] - w.vehicle_xy[0, 0, 1] - CFG.ego_radius_m - R)
        ys.append(w.vehicle_xy[0, 0, 1])
    gaps = np.array(gaps)
    assert (np.diff(ys) <= 1e-12).all()  # it only ever moves back
    # It waits BACK_OFF_AFTER_S, then backs up until it has BACK_OFF_ROOM_M, and no further.
    assert gaps[: int(BACK_OFF_AFTER_S / CFG.control_period_s) - 1].max() == pytest.approx(0.3)
    assert BACK_OFF_ROOM_M <= gaps[-1] <= BACK_OFF_ROOM_M + BACK_OFF_MPS * CFG.control_period_s
    assert w.vehicle_lead[0, 0] == LEAD_EGO


def test_a_vehicle_backing_off_never_touches_the_vehicle_behind_it():
    env = _scene(num_red=2)
    w = env.world
    env.world.place_vehicle(0, 0, RING, 25.0, 0.0)
    env.world.place_vehicle(0, 1, RING, 25.0 - 2 * R - 0.4, 0.0)  # 0.4 m behind it
    env.world.place_ego(0, 38.25, -13.25 + 2 * R + 0.3, -np.pi / 2)
    for _ in range(200):
        env.step(Action.STOP)
        between = w.vehicle_xy[0, 0, 1] - w.vehicle_xy[0, 1, 1]
        assert between >= 2 * R + BACKSTOP_MARGIN_M - EPS
    assert between <= 2 * R + BACKSTOP_MARGIN_M + BACK_OFF_MPS * CFG.control_period_s


def test_the_standing_time_restarts_when_the_car_moves():
    env = _scene(num_red=0)
    for _ in range(30):
        env.step(Action.STOP)
    assert env.world.ego_still[0] == pytest.approx(30 * CFG.control_period_s)
    env.step(Action.LEFT)
    assert env.world.ego_still[0] == 0.0
    env.step(Action.STOP)
    assert env.world.ego_still[0] == pytest.approx(CFG.control_period_s)
    env.reset(seed=1)
    assert env.world.ego_still[0] == 0.0


def test_joining_vehicle_waits_at_the_roundabout_entry_while_traffic_passes():
    """South entry: the joining route yields to a vehicle circulating towards the merge."""
    g = build_world(CFG)
    m = 0  # the south arm's lane joining the roundabout at (1.75, -7.29)
    minor = int(g.merge_minor[m])
    main = int(
        next(q for q in range(len(g.route_length)) if q != minor and g.merge_pass_s[q, m] >= 0)
    )
    env = _scene(num_red=2)
    _ego_on_ring(env, 50.0)
    w = env.world
    w.place_vehicle(0, 0, main, g.merge_pass_s[main, m] - 7.0, 2.0)  # circulating, 7 m upstream
    stop_line = g.merge_pass_s[minor, m] - CFG.merge_zone_radius_m
    w.place_vehicle(0, 1, minor, stop_line - 3.0, 2.0)  # joining, 3 m before its stop line
    waited, entered_after = False, None
    for t in range(300):
        env.step(Action.STOP)
        d = np.hypot(*(w.vehicle_xy[0, 0] - w.vehicle_xy[0, 1]))
        assert d >= 2 * R  # never touching
        past_line = w.vehicle_s[0, 1] > stop_line + 1e-9
        main_to_merge = g.merge_pass_s[main, m] - w.vehicle_s[0, 0]
        if not past_line and w.vehicle_v[0, 1] == 0.0:
            waited = True
            assert w.vehicle_lead[0, 1] == 0  # held by the circulating vehicle
        if past_line and entered_after is None:
            entered_after = t
            assert main_to_merge < -2 * R  # only once the circulating vehicle is through
    assert waited and entered_after is not None


def test_stop_lines_leave_the_joined_lane_free():
    """A vehicle waiting at a stop line is outside every path on the lane it joins (else the
    vehicles it waits for would wait for it)."""
    from echodrive.sim.world import lane_routes

    g = build_world(CFG)
    routes = lane_routes(CFG)
    for m in range(len(g.merge_minor)):
        minor = int(g.merge_minor[m])
        route = np.vstack([routes[minor], routes[minor][:1]])
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(route, axis=0).T))])
        s = g.merge_pass_s[minor, m] - CFG.merge_zone_radius_m
        k = int(np.searchsorted(cum, s, side="right")) - 1
        p = route[k] + (s - cum[k]) / (cum[k + 1] - cum[k]) * (route[k + 1] - route[k])
        for q in range(len(routes)):
            if q == minor or g.merge_pass_s[q, m] < 0:
                continue
            pts = np.vstack([routes[q], routes[q][:1]])
            a, e = pts[:-1], np.diff(pts, axis=0)
            t = np.clip(((p - a) * e).sum(axis=1) / (e * e).sum(axis=1), 0.0, 1.0)
            dist = np.hypot(*(a + t[:, None] * e - p).T).min()
            assert dist >= CFG.path_half_width_m + R, (m, q, dist)


@pytest.mark.parametrize(
    "field", ["idm_s0_m", "idm_T_s", "idm_delta", "merge_gap_s", "pass_after_s", "pass_clearance_m"]
)
def test_idm_fields_are_range_checked(field):
    from echodrive.errors import ConfigError

    with pytest.raises(ConfigError, match=field):
        get_scenario("urban", **{field: -1.0})


def test_a_lookahead_shorter_than_the_stopping_gap_is_refused():
    from echodrive.errors import ConfigError

    with pytest.raises(ConfigError, match="idm_lookahead_m"):
        get_scenario("urban", idm_lookahead_m=5.0)


def test_unknown_traffic_model_is_refused():
    from echodrive.errors import ConfigError

    with pytest.raises(ConfigError, match="traffic_model"):
        get_scenario("urban", traffic_model="polite")
