"""The torch-free policy loader: round trips, the bin rule in metres, clipping, lifecycle.

ONNX models here are built by hand (tests/deploy/synthetic_models.py) so these
tests need neither torch nor a training run; tests/train/test_export.py covers
real exports and tests/deploy/test_model_format.py the files' checks.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from synthetic_models import (
    EDGES,
    reference_q,
    synthetic_metadata,
    write_synthetic_onnx,
    write_synthetic_table,
)

from echodrive.deploy.discretize import state_index
from echodrive.deploy.model_format import SAFETY_STOP_KEY, SHIELD_KEY, ModelKind
from echodrive.deploy.policy import load_policy
from echodrive.deploy.shield import (
    STOP_SENSORS,
    CarMotion,
    allowed_actions,
    pack_orders,
    shield_distances,
    shielded_greedy,
    stop_distances,
    unpack_orders,
)
from echodrive.layout import NUM_SENSORS, RANGE_MAX_M, RANGE_MIN_M, Action
from echodrive.testing.imports import heavy_modules_after


def test_onnx_round_trip_matches_reference_math(synthetic_onnx, weights, uniform_states):
    states = uniform_states(3000)
    with load_policy(synthetic_onnx) as policy:
        assert policy.kind is ModelKind.ONNX
        assert policy.metadata["algorithm"] == "sarsa"
        want = reference_q(weights, states)
        np.testing.assert_allclose(policy.q_values_batch(states), want, rtol=1e-5, atol=1e-4)
        batch = policy.act_batch(states)
        assert batch.dtype == np.int64 and batch.shape == (3000,)
        gap = np.sort(want, axis=1)[:, -1] - np.sort(want, axis=1)[:, -2]
        clear = gap > 1e-3
        assert np.array_equal(batch[clear], want.argmax(axis=1)[clear])
        for i in range(500):  # the IOBinding fast path sees each new reading
            action = policy.act(states[i])
            assert isinstance(action, Action) and action == batch[i]
            np.testing.assert_array_equal(
                policy.q_values(states[i]), policy.q_values_batch(states[i : i + 1])[0]
            )


def test_table_round_trip_greedy_from_float_table(
    synthetic_table, synthetic_q_table, uniform_states
):
    states = uniform_states(5000)
    with load_policy(synthetic_table) as policy:
        assert policy.kind is ModelKind.TABLE
        want = synthetic_q_table[state_index(states, EDGES)].argmax(axis=1)
        assert np.array_equal(policy.act_batch(states), want)
        assert [policy.act(s) for s in states[:1000]] == list(want[:1000])
        q = policy.q_values(states[0])
        assert q.dtype == np.float32 and q.shape == (len(Action),)
        err = np.abs(policy.q_values_batch(states) - synthetic_q_table[state_index(states, EDGES)])
        assert err.max() <= policy.q_scale * 0.5 + 1e-4  # half a fixed-point step (+ float32)
        assert policy.act(np.zeros(NUM_SENSORS) + 0.3) == Action(int(synthetic_q_table[0].argmax()))


def test_all_tied_row_picks_lowest_action_id(synthetic_table):
    with load_policy(synthetic_table) as policy:
        assert policy.greedy_action[0] == Action.FORWARD  # row 0 was zeroed: all four tie


def test_act_on_table_equals_state_index_at_every_edge(synthetic_table):
    """The pure-Python act() path bins exactly as discretize.state_index, also at edges."""
    with load_policy(synthetic_table) as policy:
        near = [np.nextafter(e, np.float32(-1)) for e in EDGES] + list(EDGES)
        near += [np.nextafter(e, np.float32(9)) for e in EDGES] + [RANGE_MIN_M, RANGE_MAX_M]
        rng = np.random.default_rng(3)
        states = rng.choice(np.array(near, dtype=np.float32), size=(2000, NUM_SENSORS))
        assert all(policy.state_of(s) == state_index(s, EDGES) for s in states)


def test_out_of_range_is_clipped_and_nan_rejected(synthetic_onnx, synthetic_table):
    for path in (synthetic_onnx, synthetic_table):
        with load_policy(path) as policy:
            wild = np.array([-1.0, 0.0, 9.0, 4.5, 1.0, 2.0, np.inf], dtype=np.float32)
            clipped = np.clip(wild, RANGE_MIN_M, RANGE_MAX_M)
            assert policy.act(wild) == policy.act(clipped)
            np.testing.assert_array_equal(policy.q_values(wild), policy.q_values(clipped))
            assert policy.act_batch(wild[None])[0] == policy.act(clipped)
            bad = clipped.copy()
            bad[3] = np.nan
            with pytest.raises(ValueError, match="NaN"):
                policy.act(bad)
            with pytest.raises(ValueError, match="NaN"):
                policy.act_batch(bad[None])
            with pytest.raises(ValueError):
                policy.act(clipped[:5])


def test_close_is_idempotent_and_blocks_use(synthetic_onnx):
    policy = load_policy(synthetic_onnx)
    policy.close()
    policy.close()
    assert policy.closed
    with pytest.raises(RuntimeError, match="closed"):
        policy.act(np.ones(NUM_SENSORS))


def test_loading_and_acting_imports_nothing_heavy(synthetic_onnx, synthetic_table):
    """Not even onnx: acting on the car uses onnxruntime and numpy only."""
    code = (
        "import numpy as np\n"
        "from echodrive.deploy.policy import load_policy\n"
        f"for path in ({str(synthetic_onnx)!r}, {str(synthetic_table)!r}):\n"
        "    with load_policy(path) as p:\n"
        "        p.act(np.ones(7)); p.act_batch(np.ones((3, 7))); p.q_values(np.ones(7))\n"
    )
    assert heavy_modules_after(code) == []


# --- the safety shield ----------------------------------------------------------------

#: A geometric shield (deploy/shield.py) of the urban car's motion at the default margin.
SHIELD = shield_distances(
    CarMotion(radius_m=1.0, speed_mps=10 / 3.6, turn_rate_radps=1.2, period_s=0.1,
              beam_width_deg=15.0),
    0.05,
)  # fmt: skip


def _near_states(n: int, seed: int = 6) -> np.ndarray:
    """Readings where the shield bites: half close in (<= 0.6 m), half anywhere."""
    rng = np.random.default_rng(seed)
    close = rng.uniform(RANGE_MIN_M, 0.6, (n // 2, NUM_SENSORS))
    anywhere = rng.uniform(RANGE_MIN_M, RANGE_MAX_M, (n - n // 2, NUM_SENSORS))
    return np.concatenate([close, anywhere]).astype(np.float32)


def _stop_fires(states: np.ndarray, stop_m: float) -> np.ndarray:
    """The older safety stop, written out: a sensor within 60 degrees reads below stop_m."""
    assert STOP_SENSORS == (1, 2, 3, 4, 5)
    return (np.clip(states, RANGE_MIN_M, RANGE_MAX_M)[:, [1, 2, 3, 4, 5]] < stop_m).any(axis=1)


@pytest.mark.parametrize("kind", ["onnx", "table"])
def test_loaded_policy_applies_the_files_shield(tmp_path, kind, weights, synthetic_q_table):
    meta = synthetic_metadata(shield=SHIELD)
    if kind == "onnx":
        path = write_synthetic_onnx(tmp_path / "s.onnx", weights, metadata=meta)
    else:
        path = write_synthetic_table(tmp_path / "s.npz", synthetic_q_table, meta)
    states = _near_states(4000)
    allowed = allowed_actions(states, SHIELD)
    assert allowed[:, Action.STOP].all() and not allowed.all(axis=1).all()
    if kind == "onnx":
        q = reference_q(weights, states)
        # rows whose two best allowed Q-values are clearly apart (float32 vs float64 math)
        masked = np.sort(np.where(allowed, q, -np.inf), axis=1)
        clear = (masked[:, -1] - masked[:, -2] > 1e-3) | (allowed.sum(axis=1) == 1)
    else:
        q = synthetic_q_table[state_index(states, EDGES)]
        clear = np.ones(len(states), dtype=bool)
    want = shielded_greedy(q, allowed)
    with load_policy(path) as policy:
        assert np.array_equal(policy.shield, SHIELD)
        batch = policy.act_batch(states)
        assert np.array_equal(batch[clear], want[clear])
        assert allowed[np.arange(len(states)), batch].all()  # never a blocked action
        shielded = want != q.argmax(axis=1)
        assert (shielded & clear).sum() > 100  # the shield changes many actions here
        assert (want[shielded] != Action.STOP).any()  # ... not only to STOP
        for i in range(1500):  # the one-reading path agrees with the batch
            assert policy.act(states[i]) == batch[i]
            assert policy.allowed(states[i]) == allowed[i].tolist()


@pytest.mark.parametrize("kind", ["onnx", "table"])
def test_shield_reads_clipped_ranges(tmp_path, kind, weights, synthetic_q_table):
    """Like the Q-values, the shield sees the reading clipped into the sensor's range:
    an entry at or under range_min_m never blocks, one above it blocks a 0 m reading."""
    low = np.zeros((4, NUM_SENSORS), np.float32)
    low[[Action.FORWARD, Action.LEFT, Action.RIGHT]] = np.float32(RANGE_MIN_M)
    for table, blocks in ((low, False), (SHIELD, True)):
        meta = synthetic_metadata(shield=table)
        if kind == "onnx":
            path = write_synthetic_onnx(tmp_path / "c.onnx", weights, metadata=meta)
            q = reference_q(weights, np.full((1, NUM_SENSORS), RANGE_MIN_M))[0]
        else:
            path = write_synthetic_table(tmp_path / "c.npz", synthetic_q_table, meta)
            q = synthetic_q_table[0]
        wild = np.array([-1.0, 0.0, 0.0, -5.0, 0.0, 0.0, 0.01], dtype=np.float32)
        with load_policy(path) as policy:
            assert policy.allowed(wild) == [not blocks, True, not blocks, not blocks]
            want = Action.STOP if blocks else Action(int(q.argmax()))
            assert policy.act(wild) == want == policy.act_batch(wild[None])[0]


def test_table_policy_exposes_the_files_preference_orders(synthetic_table, synthetic_q_table):
    with load_policy(synthetic_table) as policy:
        orders = policy.action_order
        assert orders.dtype == np.int64 and orders.shape == synthetic_q_table.shape
        assert np.array_equal(orders, unpack_orders(pack_orders(synthetic_q_table)))
        assert np.array_equal(orders[:, 0], policy.greedy_action)
        assert orders[0].tolist() == [0, 1, 2, 3]  # an all-tied row: lowest id first


def _without_action_order(src: Path, dst: Path) -> Path:
    with np.load(src) as data:
        np.savez(dst, **{k: data[k] for k in data.files if k != "action_order"})
    return dst


def _legacy_metadata(stop_m: float | None) -> dict:
    """Metadata as an older exporter wrote it: no table, perhaps one safety-stop distance."""
    meta = {k: v for k, v in synthetic_metadata().items() if k != SHIELD_KEY}
    return meta if stop_m is None else {**meta, SAFETY_STOP_KEY: stop_m}


@pytest.mark.parametrize("stop_m", [None, 0.0, 0.25, 0.4])
def test_older_npz_acts_exactly_as_before(tmp_path, synthetic_q_table, stop_m):
    """No action_order, no shield table: greedy, or STOP where its safety stop fires."""
    new = write_synthetic_table(tmp_path / "new.npz", synthetic_q_table, _legacy_metadata(stop_m))
    old = _without_action_order(new, tmp_path / "old.npz")
    states = _near_states(6000, seed=8)
    greedy = synthetic_q_table[state_index(states, EDGES)].argmax(axis=1)
    fires = _stop_fires(states, stop_m or 0.0)
    assert fires.any() == bool(stop_m) and (~fires).any()
    want = np.where(fires, int(Action.STOP), greedy)
    with load_policy(old) as policy:
        assert np.array_equal(policy.shield, stop_distances(stop_m or 0.0))
        assert np.array_equal(policy.act_batch(states), want)
        assert [policy.act(s) for s in states[:2000]] == list(want[:2000])
    with load_policy(new) as policy:  # the same file with its orders: the same actions
        assert np.array_equal(policy.act_batch(states), want)


def test_older_onnx_with_a_safety_stop_acts_exactly_as_before(tmp_path, weights):
    path = write_synthetic_onnx(tmp_path / "old.onnx", weights, metadata=_legacy_metadata(0.25))
    states = _near_states(4000, seed=9)
    q = reference_q(weights, states)
    top2 = np.sort(q, axis=1)[:, -2:]
    clear = top2[:, 1] - top2[:, 0] > 1e-3
    fires = _stop_fires(states, 0.25)
    assert fires.any() and (~fires).any()
    want = np.where(fires, int(Action.STOP), q.argmax(axis=1))
    with load_policy(path) as policy:
        assert np.array_equal(policy.shield, stop_distances(0.25))
        batch = policy.act_batch(states)
        assert np.array_equal(batch[fires], want[fires])  # STOP, whatever the Q-values
        assert np.array_equal(batch[clear], want[clear])
        assert all(policy.act(states[i]) == batch[i] for i in range(1500))
