"""The safety stop: the rule itself, and the loaded ONNX and npz policies applying it."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic_models import EDGES, synthetic_metadata, write_synthetic_onnx, write_synthetic_table

from echodrive.deploy.discretize import state_index
from echodrive.deploy.model_format import NPZ_FILE, ONNX_FILE, SAFETY_STOP_KEY
from echodrive.deploy.policy import load_policy
from echodrive.deploy.safety_stop import (
    SAFETY_STOP_SENSORS,
    apply_safety_stop,
    check_safety_stop_m,
    too_close,
)
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.layout import NUM_SENSORS, SENSOR_ANGLES_DEG, Action

FAR_M = 3.0  # [m] a reading nothing is near


def _reading(angle_deg: float, range_m: float) -> np.ndarray:
    """Every sensor far, the one at ``angle_deg`` reading ``range_m``."""
    r = np.full(NUM_SENSORS, FAR_M, dtype=np.float32)
    r[SENSOR_ANGLES_DEG.index(angle_deg)] = range_m
    return r


def _apply(reading: np.ndarray, action: Action, stop_m: float) -> int:
    return int(apply_safety_stop(reading[None], np.array([int(action)]), stop_m)[0])


def test_sensors_are_the_five_within_60_degrees():
    assert SAFETY_STOP_SENSORS == (1, 2, 3, 4, 5)


@pytest.mark.parametrize("action", list(Action))
def test_close_reading_at_30_degrees_stops_whatever_the_greedy_action(action):
    reading = _reading(30.0, 0.2)
    assert _apply(reading, action, 0.25) == Action.STOP
    assert too_close(reading, 0.25)


@pytest.mark.parametrize("action", list(Action))
def test_reading_beyond_the_distance_leaves_the_action(action):
    reading = _reading(30.0, 0.3)
    assert _apply(reading, action, 0.25) == action
    assert not too_close(reading, 0.25)


@pytest.mark.parametrize("angle", [-75.0, 75.0])
def test_side_sensors_alone_never_stop(angle):
    reading = _reading(angle, 0.1)
    assert _apply(reading, Action.LEFT, 0.25) == Action.LEFT
    assert not too_close(reading, 0.25)


def test_zero_distance_is_off():
    reading = np.full(NUM_SENSORS, 0.02, dtype=np.float32)  # everything touching
    assert _apply(reading, Action.FORWARD, 0.0) == Action.FORWARD
    assert not too_close(reading, 0.0)


def test_batch_and_one_reading_rules_agree():
    rng = np.random.default_rng(3)
    ranges = rng.uniform(0.02, 0.6, (5000, NUM_SENSORS)).astype(np.float32)
    actions = rng.integers(0, len(Action), 5000)
    for stop_m in (0.0, 0.25, 0.3, 0.45):
        out = apply_safety_stop(ranges, actions, stop_m)
        assert out.dtype == actions.dtype
        one = [
            Action.STOP if too_close(r, stop_m) else a for r, a in zip(ranges, actions, strict=True)
        ]
        assert np.array_equal(out, one)


@pytest.mark.parametrize("bad", [-0.1, 4.0, float("nan"), float("inf"), True, "0.25"])
def test_invalid_distance_is_refused(bad):
    with pytest.raises(ConfigError, match="safety_stop_m"):
        check_safety_stop_m(bad)


# -- loaded policies ------------------------------------------------------------------


@pytest.fixture(scope="module")
def models(tmp_path_factory, weights, synthetic_q_table):
    """ONNX and npz files of one model with the safety stop at 0.25 m, and without the key."""
    root = tmp_path_factory.mktemp("safety-stop")
    with_key = synthetic_metadata(**{SAFETY_STOP_KEY: 0.25})
    without = {k: v for k, v in synthetic_metadata().items() if k != SAFETY_STOP_KEY}
    out = {}
    for name, meta in (("on", with_key), ("missing", without)):
        (root / name).mkdir()
        onnx = write_synthetic_onnx(root / name / ONNX_FILE, weights, metadata=meta)
        table = write_synthetic_table(root / name / NPZ_FILE, synthetic_q_table, meta)
        out[name] = (onnx, table)
    return out


def _states() -> np.ndarray:
    rng = np.random.default_rng(4)
    return rng.uniform(0.02, 1.0, (4000, NUM_SENSORS)).astype(np.float32)


@pytest.mark.parametrize("kind", [0, 1], ids=["onnx", "npz"])
def test_loaded_policy_applies_the_files_safety_stop(models, kind, synthetic_q_table):
    states = _states()
    with load_policy(models["on"][kind]) as on, load_policy(models["missing"][kind]) as off:
        assert on.safety_stop_m == 0.25 and off.safety_stop_m == 0.0
        raw = off.act_batch(states)  # no key: the model's own greedy actions
        if kind == 0:
            own = on.q_values_batch(states).argmax(axis=1)
        else:
            own = synthetic_q_table[state_index(states, EDGES)].argmax(axis=1)
        assert np.array_equal(raw, own)
        want = apply_safety_stop(states, raw, 0.25)
        assert (want != raw).any()
        assert np.array_equal(on.act_batch(states), want)
        assert all(on.act(s) == w for s, w in zip(states[:1000], want[:1000], strict=True))
        assert all(off.act(s) == r for s, r in zip(states[:1000], raw[:1000], strict=True))
        # q_values stay the model's own, stop or not
        np.testing.assert_array_equal(on.q_values(states[0]), off.q_values(states[0]))
        reading = _reading(30.0, 0.2)
        assert on.act(reading) == Action.STOP and on.act_batch(reading[None])[0] == Action.STOP


def test_bad_safety_stop_in_a_model_file_is_refused(tmp_path, synthetic_q_table):
    meta = synthetic_metadata(**{SAFETY_STOP_KEY: -1.0})
    path = write_synthetic_table(tmp_path / NPZ_FILE, synthetic_q_table, meta)
    with pytest.raises(ModelFormatError, match=SAFETY_STOP_KEY):
        load_policy(path)
