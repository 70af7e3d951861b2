"""The safety shield: its geometry, its rules, and the loaded ONNX and npz policies applying it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from synthetic_models import EDGES, synthetic_metadata, write_synthetic_onnx, write_synthetic_table

from echodrive.deploy.discretize import state_index
from echodrive.deploy.model_format import NPZ_FILE, ONNX_FILE, SAFETY_STOP_KEY, SHIELD_KEY
from echodrive.deploy.policy import load_policy
from echodrive.deploy.shield import (
    STOP_SENSORS,
    CarMotion,
    allowed_actions,
    allowed_one,
    check_distances,
    check_margin_m,
    first_allowed,
    pack_orders,
    shield_distances,
    shielded_explore,
    shielded_greedy,
    stop_distances,
    unpack_orders,
    valid_orders,
)
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.layout import NUM_SENSORS, SENSOR_ANGLES_DEG, Action

FAR_M = 3.0  # [m] a reading nothing is near
CAR = CarMotion(radius_m=1.0, speed_mps=10 / 3.6, turn_rate_radps=1.2, period_s=0.1,
                beam_width_deg=15.0)  # fmt: skip
MARGIN_M = 0.05
TABLE = shield_distances(CAR, MARGIN_M)
MOVING = (Action.FORWARD, Action.LEFT, Action.RIGHT)


def _reading(angle_deg: float, range_m: float) -> np.ndarray:
    """Every sensor far, the one at ``angle_deg`` reading ``range_m``."""
    r = np.full(NUM_SENSORS, FAR_M, dtype=np.float32)
    r[SENSOR_ANGLES_DEG.index(angle_deg)] = range_m
    return r


def _centre_path(action: Action, n: int = 400) -> np.ndarray:
    """The car's centre over one period, sampled finer than the shield's own samples."""
    w = {Action.LEFT: CAR.turn_rate_radps, Action.RIGHT: -CAR.turn_rate_radps}.get(action, 0.0)
    t = np.linspace(0.0, CAR.period_s, n)
    v = CAR.speed_mps
    if w == 0.0:
        return np.stack([v * t, 0 * t], axis=1)
    return np.stack([v / w * np.sin(w * t), v / w * (1 - np.cos(w * t))], axis=1)


def _closest_approach(action: Action, sensor: int, reading_m: float) -> float:
    """Nearest the centre comes, over the period, to any point ``reading_m`` out along a ray
    of the sensor's cone (rays start at the sensor, on the rim)."""
    half = math.radians(CAR.beam_width_deg) / 2
    axis = math.radians(SENSOR_ANGLES_DEG[sensor])
    phi = axis + np.linspace(-half, half, 301)
    rim = CAR.radius_m * np.array([math.cos(axis), math.sin(axis)])
    pts = rim + reading_m * np.stack([np.cos(phi), np.sin(phi)], axis=1)
    path = _centre_path(action)
    return float(np.hypot(*(pts[:, None, :] - path[None, :, :]).transpose(2, 0, 1)).min())


def test_geometric_table_is_the_step_ahead_and_less_to_the_side():
    assert TABLE.dtype == np.float32 and TABLE.shape == (4, NUM_SENSORS)
    assert not TABLE[Action.STOP].any()
    step = CAR.speed_mps * CAR.period_s
    # Straight ahead a FORWARD step closes the gap by the step itself.
    assert TABLE[Action.FORWARD, 3] == pytest.approx(step + MARGIN_M, abs=2e-3)
    # Symmetric for FORWARD, mirrored between LEFT and RIGHT, falling off to the side.
    np.testing.assert_allclose(TABLE[Action.FORWARD], TABLE[Action.FORWARD][::-1], atol=1e-6)
    np.testing.assert_allclose(TABLE[Action.LEFT], TABLE[Action.RIGHT][::-1], atol=1e-6)
    f = TABLE[Action.FORWARD]
    assert f[0] < f[1] < f[2] < f[3]
    # Turning left moves the car's path toward the left sensors and off the right ones.
    assert TABLE[Action.LEFT, 6] > TABLE[Action.FORWARD, 6] > TABLE[Action.RIGHT, 6]


@pytest.mark.parametrize("action", MOVING)
@pytest.mark.parametrize("sensor", range(NUM_SENSORS))
def test_table_entry_is_where_the_cone_comes_within_the_margin(action, sensor):
    """At the entry no point of the cone's arc gets nearer than radius + margin during the
    period; a centimetre short of it, one gets within the margin (and the table is tight)."""
    entry = float(TABLE[action, sensor])
    keep = CAR.radius_m + MARGIN_M
    assert _closest_approach(action, sensor, entry) >= keep - 1e-4
    if entry > 0.01:
        assert _closest_approach(action, sensor, entry - 0.01) < keep


def _walker_scene(bearing_rad: float, gap_m: float):
    """A car driving north on the outer ring's straight east side, one standing walker
    ``gap_m`` off its body at ``bearing_rad`` from its heading; no vehicles."""
    from echodrive.sim import UrbanEnv, get_scenario

    cfg = get_scenario("urban", num_red=0, num_orange=1)
    env = UrbanEnv(cfg, max_steps=100)
    env.reset(seed=0)
    w = env.world
    w.place_ego(0, 38.25, 0.0, math.pi / 2)
    dist = cfg.ego_radius_m + cfg.orange_radius_m + gap_m
    heading = math.pi / 2 + bearing_rad
    w.walkers[0, 0, 0] = 38.25 + dist * math.cos(heading)
    w.walkers[0, 0, 1] = dist * math.sin(heading)
    w.walkers[0, 0, 3] = 0.0  # standing still
    assert w.collision_now(0) == 0
    return env, w.obs[0].copy()


def _in_a_cone(bearing_rad: float) -> bool:
    half = CAR.beam_width_deg / 2
    return any(abs(math.degrees(bearing_rad) - a) <= half for a in SENSOR_ANGLES_DEG)


def _walker_trials(table: np.ndarray, trials: int) -> tuple[int, int, list[float]]:
    """(allowed moves, blocked placements, bearings of the walkers an allowed move hit)."""
    rng = np.random.default_rng(5)
    allowed_moves, blocked, hits = 0, 0, []
    for _ in range(trials):
        bearing, gap = rng.uniform(-1.6, 1.6), rng.uniform(0.0, 0.5)
        _, reading = _walker_scene(bearing, gap)
        allowed = allowed_actions(reading[None], table)[0]
        blocked += int(not allowed[list(MOVING)].all())
        for action in MOVING:
            if allowed[action]:
                allowed_moves += 1
                env, _ = _walker_scene(bearing, gap)
                if env.step(action)[2]:
                    hits.append(bearing)
    return allowed_moves, blocked, hits


def _scenario_car(**kw) -> CarMotion:
    from echodrive.sim import get_scenario

    cfg = get_scenario("urban")
    return CarMotion(cfg.ego_radius_m, cfg.ego_speed_mps, cfg.turn_rate_radps,
                     cfg.control_period_s, cfg.beam_width_deg, cfg.rays_per_sensor, **kw)  # fmt: skip


def test_with_the_blind_gaps_checked_no_walker_is_ever_touched_in_the_simulator():
    """Walkers placed at random just off the car's front half: wherever the strict table
    allows a moving action on the simulator's own readings, one step of it does not
    collide; and placements are blocked, so the test reaches the shield."""
    from echodrive.sim import get_scenario

    strict = shield_distances(_scenario_car(obstacle_radius_m=get_scenario("urban").orange_radius_m),
                              MARGIN_M)  # fmt: skip
    allowed_moves, blocked, hits = _walker_trials(strict, 150)
    assert hits == [] and allowed_moves > 60 and blocked > 20
    assert strict[Action.FORWARD, 3] > TABLE[Action.FORWARD, 3] + 0.2  # the price: room ahead


def test_the_cone_table_only_misses_walkers_hidden_between_the_cones():
    """The default table keeps clear of all the cones see: every walker an allowed move hits
    stands in a gap between cones, and moves are allowed far more often than strictly."""
    allowed_moves, blocked, hits = _walker_trials(shield_distances(_scenario_car(), MARGIN_M), 150)
    assert allowed_moves > 100 and blocked > 20
    assert not any(_in_a_cone(b) for b in hits), [math.degrees(b) for b in hits]


def test_stop_table_is_the_older_rule():
    assert STOP_SENSORS == (1, 2, 3, 4, 5)
    table = stop_distances(0.25)
    for action in MOVING:
        for i in range(NUM_SENSORS):
            assert table[action, i] == (np.float32(0.25) if i in STOP_SENSORS else 0.0)
    assert not table[Action.STOP].any()
    assert not stop_distances(0.0).any()
    # A close reading at 30 degrees leaves STOP alone; the +-75 degree sensors never block.
    assert allowed_actions(_reading(30.0, 0.2)[None], table)[0].tolist() == [0, 1, 0, 0]
    assert allowed_actions(_reading(-75.0, 0.05)[None], table)[0].all()


def test_geometric_shield_lets_a_car_turn_where_the_stop_would_hold_it():
    """A border 0.16 m off the -60 degree sensor: the 0.25 m stop allows only STOP; the
    geometric table allows turning left, away from it, and neither forward nor right."""
    reading = _reading(-60.0, 0.16)[None]
    assert allowed_actions(reading, stop_distances(0.25))[0].tolist() == [0, 1, 0, 0]
    assert allowed_actions(reading, TABLE)[0].tolist() == [0, 1, 1, 0]


@pytest.mark.parametrize("action", MOVING)
def test_each_entry_is_the_boundary_in_float32(action):
    for i in range(NUM_SENSORS):
        d = np.float32(TABLE[action, i])
        far = np.full((2, NUM_SENSORS), FAR_M, np.float32)
        far[0, i] = d
        far[1, i] = np.nextafter(d, np.float32(0.0))
        ok = allowed_actions(far, TABLE)[:, action]
        assert ok[0] and (not ok[1] or d == 0.0)


def test_batch_and_one_reading_rules_agree():
    rng = np.random.default_rng(3)
    ranges = rng.uniform(0.0, 0.6, (5000, NUM_SENSORS)).astype(np.float32)
    rows = TABLE.tolist()
    batch = allowed_actions(ranges, TABLE)
    one = [allowed_one(r.tolist(), rows) for r in ranges]
    assert np.array_equal(batch, np.array(one))
    assert batch[:, Action.STOP].all()
    assert not batch.all()  # the sample does reach into the shield


def test_shielded_greedy_takes_the_best_allowed_with_lowest_id_on_ties():
    q = np.array([[5.0, 1.0, 4.0, 4.0], [5.0, 1.0, 4.0, 4.0], [0.0, 0.0, 0.0, 0.0]])
    allowed = np.array([[1, 1, 1, 1], [0, 1, 1, 1], [0, 1, 1, 1]], bool)
    assert shielded_greedy(q, allowed).tolist() == [Action.FORWARD, Action.LEFT, Action.STOP]


def test_preference_orders_round_trip_and_pick_what_the_argmax_picks():
    rng = np.random.default_rng(8)
    q = rng.normal(size=(3000, 4))
    q[:50] = 0.0  # all tied
    q[50:100, 2] = q[50:100, 0]  # two tied
    packed = pack_orders(q)
    assert packed.dtype == np.uint8 and valid_orders(packed)
    orders = unpack_orders(packed)
    assert np.array_equal(orders[:, 0], q.argmax(axis=1))
    assert orders[0].tolist() == [0, 1, 2, 3]
    for _ in range(5):
        allowed = rng.random((3000, 4)) < 0.5
        allowed[:, Action.STOP] = True
        assert np.array_equal(first_allowed(orders, allowed), shielded_greedy(q, allowed))
    assert not valid_orders(np.array([0b00000000], np.uint8))  # FORWARD four times


def test_exploration_only_picks_allowed_actions_at_the_given_rate():
    rng = np.random.default_rng(2)
    n = 20_000
    greedy = np.zeros(n, np.int64)
    allowed = np.ones((n, 4), bool)
    allowed[: n // 2, [Action.FORWARD, Action.RIGHT]] = False  # STOP and LEFT only
    assert (shielded_explore(greedy, allowed, 0.0, rng) == 0).all()
    acts = shielded_explore(greedy, allowed, 0.4, rng)
    assert allowed[np.arange(n), acts[:n]].sum() >= n // 2  # the free half keeps any action
    held = acts[: n // 2][acts[: n // 2] != 0]
    assert set(held.tolist()) <= {Action.STOP, Action.LEFT}
    assert abs((acts[n // 2 :] != 0).mean() - 0.4 * 3 / 4) < 0.02


@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan"), float("inf"), True, "0.05"])
def test_invalid_margin_is_refused(bad):
    with pytest.raises(ConfigError, match="shield_margin_m"):
        check_margin_m(bad)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((4, 6)), "4 x 7"),
        ([[0.1] * 7] * 4, "allow STOP"),
        (np.full((4, 7), -0.1), r"metres in \[0, 4\)"),
        ("far", "table of metres"),
    ],
)
def test_invalid_table_is_refused_naming_the_source(bad, match):
    with pytest.raises(ConfigError, match=match):
        check_distances(bad, "somewhere.json")


# -- loaded policies ------------------------------------------------------------------


@pytest.fixture(scope="module")
def models(tmp_path_factory, weights, synthetic_q_table):
    """ONNX and npz files of one model with the geometric table, the legacy key, and none."""
    root = tmp_path_factory.mktemp("shield")
    geometric = synthetic_metadata(shield=TABLE)
    legacy = {k: v for k, v in synthetic_metadata().items() if k != SHIELD_KEY}
    legacy[SAFETY_STOP_KEY] = 0.25
    without = {k: v for k, v in synthetic_metadata().items() if k != SHIELD_KEY}
    out = {}
    for name, meta in (("geometric", geometric), ("legacy", legacy), ("missing", without)):
        (root / name).mkdir()
        onnx = write_synthetic_onnx(root / name / ONNX_FILE, weights, metadata=meta)
        table = write_synthetic_table(root / name / NPZ_FILE, synthetic_q_table, meta)
        out[name] = (onnx, table)
    return out


def _states() -> np.ndarray:
    rng = np.random.default_rng(4)
    return rng.uniform(0.02, 1.0, (4000, NUM_SENSORS)).astype(np.float32)


@pytest.mark.parametrize("kind", [0, 1], ids=["onnx", "npz"])
@pytest.mark.parametrize("name, table", [("geometric", TABLE), ("legacy", stop_distances(0.25))])
def test_loaded_policy_applies_the_files_shield(models, kind, name, table, synthetic_q_table):
    states = _states()
    with load_policy(models[name][kind]) as on, load_policy(models["missing"][kind]) as off:
        np.testing.assert_array_equal(on.shield, table)
        assert not off.shield.any()
        raw = off.act_batch(states)  # no key: the model's own greedy actions
        if kind == 0:
            q = on.q_values_batch(states)
        else:
            q = synthetic_q_table[state_index(states, EDGES)]
        assert np.array_equal(raw, q.argmax(axis=1))
        want = shielded_greedy(q, allowed_actions(states, table))
        assert (want != raw).any()
        assert np.array_equal(on.act_batch(states), want)
        assert all(on.act(s) == w for s, w in zip(states[:1000], want[:1000], strict=True))
        assert all(off.act(s) == r for s, r in zip(states[:1000], raw[:1000], strict=True))
        # q_values stay the model's own, shield or not
        np.testing.assert_array_equal(on.q_values(states[0]), off.q_values(states[0]))
        assert on.allowed(_reading(0.0, 0.1)) == [False, True, False, False]


def test_bad_shield_in_a_model_file_is_refused(tmp_path, synthetic_q_table):
    bad = TABLE.copy()
    bad[Action.STOP, 0] = 0.1
    meta = {**synthetic_metadata(), SHIELD_KEY: bad.tolist()}
    path = write_synthetic_table(tmp_path / NPZ_FILE, synthetic_q_table, meta)
    with pytest.raises(ModelFormatError, match=SHIELD_KEY):
        load_policy(path)
    meta = {k: v for k, v in synthetic_metadata().items() if k != SHIELD_KEY}
    meta[SAFETY_STOP_KEY] = -1.0
    path = write_synthetic_table(tmp_path / "legacy.npz", synthetic_q_table, meta)
    with pytest.raises(ModelFormatError, match=SAFETY_STOP_KEY):
        load_policy(path)
