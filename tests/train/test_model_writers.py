"""The exporter's table writer: fixed-point Q-values, the greedy table and the preference
orders, the npz held to its schema."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from echodrive.deploy.discretize import DEFAULT_BIN_EDGES_M, num_states
from echodrive.deploy.model_format import NPZ_KEYS, NPZ_OPTIONAL, Q_FIXED_MAX, make_metadata
from echodrive.deploy.shield import first_allowed, shielded_greedy, unpack_orders
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.layout import Action
from echodrive.train.model_writers import make_qtable, npz_members, qtable_npz_bytes, quantize_q

METADATA = make_metadata(
    algorithm="q-learning", iterations=1, seed=0, scenario="urban", scenario_hash="0" * 64
)


def test_quantize_q_is_within_half_a_step_and_symmetric():
    q = np.array([[-500.0, 5.0, 0.0, 1e-7], [250.0, -250.0, 3.3, 499.99]])
    fixed, scale = quantize_q(q)
    assert fixed.dtype == np.int16 and np.abs(fixed).max() <= Q_FIXED_MAX
    assert np.abs(fixed * scale - q).max() <= scale / 2 + 1e-9
    zero_fixed, zero_scale = quantize_q(np.zeros((2, 4)))
    assert zero_scale == 1.0 and not zero_fixed.any()


def test_greedy_table_comes_from_the_float_table_lowest_id_on_ties():
    rows = num_states(DEFAULT_BIN_EDGES_M)
    q = np.zeros((rows, len(Action)))
    q[1] = [1.0, 1.0 + 1e-12, 0.0, 0.0]  # closer than one fixed-point step
    q[2] = [0.0, 0.0, 5.0, 5.0]
    q[3] = [-1000.0, 0.0, 0.0, 0.0]
    table = make_qtable(q, DEFAULT_BIN_EDGES_M, METADATA)
    assert table.greedy_action[:4].tolist() == [0, 1, 2, 1]
    # The preference orders come from the float table too, lowest id first on ties.
    assert table.action_order.dtype == np.uint8 and table.action_order.shape == (rows,)
    assert unpack_orders(table.action_order[:4]).tolist() == [
        [0, 1, 2, 3],
        [1, 0, 2, 3],
        [2, 3, 0, 1],
        [1, 2, 3, 0],
    ]
    assert table.q_fixed[1, 0] == table.q_fixed[1, 1]  # tied in fixed point, ordered in float
    assert np.array_equal(table.action_order & 3, table.greedy_action)
    members = npz_members(table)
    assert tuple(members) == (*NPZ_KEYS, *NPZ_OPTIONAL) == (*NPZ_KEYS, "action_order")
    assert members["q_scale"].dtype == np.float32 and members["metadata"].dtype.kind == "U"
    assert members["action_order"].dtype == np.uint8


def test_first_allowed_action_of_each_order_is_the_shielded_greedy_one():
    """The stored orders carry the whole shielded policy: for any mask the shield can
    give (STOP always allowed), the first allowed action is the best allowed one."""
    rows = num_states(DEFAULT_BIN_EDGES_M)
    rng = np.random.default_rng(4)
    q = rng.normal(scale=30.0, size=(rows, len(Action)))
    q[::5] = 0.0  # all tied
    q[1::5, 2] = q[1::5, 0]  # FORWARD and LEFT tied
    table = make_qtable(q, DEFAULT_BIN_EDGES_M, METADATA)
    for _ in range(8):
        allowed = rng.random((rows, len(Action))) < 0.5
        allowed[:, Action.STOP] = True
        got = first_allowed(unpack_orders(table.action_order), allowed)
        assert np.array_equal(got, shielded_greedy(q, allowed))
    assert np.array_equal(unpack_orders(table.action_order)[:, 0], q.argmax(axis=1))


def test_bad_tables_are_refused_before_anything_is_written():
    with pytest.raises(ConfigError, match="does not fit"):
        make_qtable(np.zeros((10, 4)), DEFAULT_BIN_EDGES_M, METADATA)
    with pytest.raises(ConfigError, match="NaN"):
        quantize_q(np.array([[np.nan, 0.0, 0.0, 0.0]]))
    table = make_qtable(np.zeros((num_states(DEFAULT_BIN_EDGES_M), 4)), (0.5, 1.0, 2.0), METADATA)
    broken = dataclasses.replace(table, greedy_action=table.greedy_action + 4)
    with pytest.raises(ModelFormatError, match="action id >= 4"):
        qtable_npz_bytes(broken)


def _swap_first_two(packed: np.ndarray) -> np.ndarray:
    """Each order with its best and second action swapped: still a permutation."""
    p = packed.astype(np.int64)
    return ((p & 0xF0) | ((p & 3) << 2) | ((p >> 2) & 3)).astype(np.uint8)


@pytest.mark.parametrize(
    ("order", "message"),
    [
        (lambda o: o[:-1], "expected uint8"),  # one state short
        (lambda o: np.zeros_like(o), "one twice"),  # FORWARD four times: no permutation
        (_swap_first_two, "does not start with 'greedy_action'"),
    ],
)
def test_bad_action_orders_are_refused_before_anything_is_written(order, message):
    q = np.random.default_rng(5).normal(size=(num_states(DEFAULT_BIN_EDGES_M), 4))
    table = make_qtable(q, DEFAULT_BIN_EDGES_M, METADATA)
    broken = dataclasses.replace(table, action_order=order(table.action_order))
    with pytest.raises(ModelFormatError, match=rf"field 'action_order' .*{message}"):
        qtable_npz_bytes(broken)
