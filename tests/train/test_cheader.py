"""The C header of a Q-table: it compiles warning-free and picks Python's action on every
state, its safety shield included."""

from __future__ import annotations

import re

import numpy as np
import pytest

from echodrive.deploy.discretize import DEFAULT_BIN_EDGES_M, num_states, state_index
from echodrive.deploy.model_format import (
    HEADER_FILE,
    NPZ_FILE,
    SAFETY_STOP_KEY,
    SHIELD_KEY,
    make_metadata,
)
from echodrive.deploy.policy import load_policy
from echodrive.deploy.shield import (
    CarMotion,
    allowed_actions,
    shield_distances,
    shielded_greedy,
    stop_distances,
)
from echodrive.firmware_bridge.fields import metres_to_mm
from echodrive.layout import NUM_SENSORS, RANGE_MAX_M, RANGE_MIN_M, Action
from echodrive.train import cheader
from echodrive.train.model_writers import make_qtable, qtable_npz_bytes

EDGES = np.array(DEFAULT_BIN_EDGES_M, dtype=np.float32)
#: A geometric shield of the urban car's motion at the default margin, and one with odd entries.
GEOMETRIC = shield_distances(
    CarMotion(radius_m=1.0, speed_mps=10 / 3.6, turn_rate_radps=1.2, period_s=0.1,
              beam_width_deg=15.0),
    0.05,
)  # fmt: skip
ODD = shield_distances(
    CarMotion(radius_m=0.1, speed_mps=2.5, turn_rate_radps=1.5, period_s=0.1, beam_width_deg=15),
    0.0371,
)
SHIELDS = {
    "none": None,
    "geometric": GEOMETRIC,
    "odd": ODD,
    "stop-0.25": stop_distances(0.25),
    "stop-0.123": stop_distances(0.123),
}


def _metadata(shield: np.ndarray | None) -> dict:
    return make_metadata(
        algorithm="sarsa", iterations=3, seed=1, scenario="urban", scenario_hash="0" * 64,
        shield=shield,
    )  # fmt: skip


METADATA = _metadata(None)


@pytest.fixture(scope="module")
def q_table() -> np.ndarray:
    rng = np.random.default_rng(1)
    q = rng.normal(scale=50.0, size=(num_states(EDGES), len(Action)))
    q[::7] = 0.0  # all tied: C must pick the lowest action id too
    return q


def _header_shield(text: str) -> np.ndarray:
    """The ``echodrive_shield_mm`` array as the header states it."""
    body = re.search(r"echodrive_shield_mm\[[^]]*\]\[[^]]*\] = \{(.*?)\};", text, re.S)
    assert body, "no echodrive_shield_mm array in the header"
    return np.array([int(v) for v in re.findall(r"\d+", body.group(1))]).reshape(4, NUM_SENSORS)


def _edge_readings(table_mm: np.ndarray) -> np.ndarray:
    """Readings [mm] with one sensor just below, at and above each of its shield entries,
    the others far (so that sensor alone decides)."""
    rows = []
    for i in range(NUM_SENSORS):
        for e in np.unique(table_mm[:, i]):
            for m in (int(e) - 1, int(e), int(e) + 1):
                if m >= 0:
                    row = np.full(NUM_SENSORS, 4000)
                    row[i] = m
                    rows.append(row)
    return np.array(rows)


@pytest.mark.parametrize("name", ["none", "geometric", "odd", "stop-0.25"])
def test_c_header_lookup_matches_python(tmp_path, q_table, name):
    compiler = cheader.find_c_compiler()
    if compiler is None:
        pytest.skip("no C compiler (cc, gcc or clang) on PATH")
    shield = SHIELDS[name]
    metadata = _metadata(shield)
    table = make_qtable(q_table, EDGES, metadata)
    npz = tmp_path / NPZ_FILE
    npz.write_bytes(qtable_npz_bytes(table))
    header = tmp_path / HEADER_FILE
    header.write_text(
        cheader.render_c_header(
            bin_edges_mm=table.bin_edges_mm,
            action_order=table.action_order,
            metadata=metadata,
            q_fixed=table.q_fixed,  # with Q-values: must compile warning-free too
            q_scale=table.q_scale,
        )
    )
    exe = cheader.compile_lookup(header, tmp_path, compiler)
    rng = np.random.default_rng(2)
    states = rng.uniform(RANGE_MIN_M, RANGE_MAX_M, (20_000, NUM_SENSORS)).astype(np.float32)
    close = rng.integers(0, 600, (20_000, NUM_SENSORS))  # [mm] where the shield bites
    sweep = np.repeat(np.arange(0, 4002)[:, None], NUM_SENSORS, axis=1)
    edges = _edge_readings(cheader.shield_mm(metadata))
    mm = np.concatenate([metres_to_mm(states), close, sweep, edges])
    at_m = cheader.mm_to_metres(mm)
    with load_policy(npz) as policy:
        want = policy.act_batch(at_m)
    assert np.array_equal(cheader.run_lookup(exe, mm), want)
    q = q_table[state_index(at_m, EDGES)]
    table_m = np.zeros((4, NUM_SENSORS), np.float32) if shield is None else shield
    allowed = allowed_actions(at_m, table_m)
    assert np.array_equal(want, shielded_greedy(q, allowed))
    if shield is None:
        assert np.array_equal(want, q.argmax(axis=1))
    else:
        assert (want != q.argmax(axis=1)).sum() > 1000  # the C lookup applies the shield
        if name != "stop-0.25":  # the geometric shield also picks another moving action
            assert ((want != q.argmax(axis=1)) & (want != Action.STOP)).any()


def test_header_states_its_sizes_and_provenance(q_table):
    table = make_qtable(q_table, EDGES, METADATA)
    text = cheader.render_c_header(
        bin_edges_mm=table.bin_edges_mm, action_order=table.action_order, metadata=METADATA
    )
    assert f"#define ECHODRIVE_QTABLE_NUM_STATES {num_states(EDGES)}u" in text
    assert "algorithm=sarsa" in text and "echodrive_qtable_q[" not in text
    assert "static const uint8_t echodrive_qtable_order[ECHODRIVE_QTABLE_NUM_STATES]" in text
    assert "echodrive_qtable_greedy" not in text and "ECHODRIVE_SAFETY_STOP_MM" not in text
    assert "static inline uint8_t echodrive_shield_allows(uint8_t a, const uint16_t" in text
    assert "static inline uint8_t echodrive_qtable_action(const uint16_t range_mm[7])" in text
    assert not _header_shield(text).any()  # no shield: all zeros, every action allowed


def test_header_states_the_files_preference_orders(q_table):
    table = make_qtable(q_table, EDGES, METADATA)
    text = cheader.render_c_header(
        bin_edges_mm=table.bin_edges_mm, action_order=table.action_order, metadata=METADATA
    )
    body = re.search(r"echodrive_qtable_order\[[^]]*\] = \{(.*?)\};", text, re.S)
    assert body
    stated = np.array([int(v) for v in re.findall(r"\d+", body.group(1))])
    assert np.array_equal(stated, table.action_order)


@pytest.mark.parametrize("name", list(SHIELDS))
def test_header_states_the_shield_in_exact_millimetres(q_table, name):
    shield = SHIELDS[name]
    metadata = _metadata(shield)
    table_m = np.zeros((4, NUM_SENSORS), np.float32) if shield is None else shield
    table = make_qtable(q_table, EDGES, metadata)
    text = cheader.render_c_header(
        bin_edges_mm=table.bin_edges_mm, action_order=table.action_order, metadata=metadata
    )
    shield_mm = cheader.shield_mm(metadata)
    assert shield_mm.dtype == np.uint16 and shield_mm.shape == (4, NUM_SENSORS)
    assert np.array_equal(_header_shield(text), shield_mm)
    assert not shield_mm[Action.STOP].any()  # STOP is always allowed
    # range_mm >= entry exactly when float32(range_mm / 1000) >= the metre entry
    for a in range(4):
        for i in range(NUM_SENSORS):
            e = int(shield_mm[a, i])
            mm = np.arange(max(0, e - 60), e + 61)
            metres_ok = cheader.mm_to_metres(mm) >= table_m[a, i]
            assert np.array_equal(mm >= e, metres_ok), (a, i, e)


def test_header_of_a_legacy_safety_stop_states_its_table():
    legacy = {k: v for k, v in METADATA.items() if k != SHIELD_KEY}
    legacy[SAFETY_STOP_KEY] = 0.25
    shield_mm = cheader.shield_mm(legacy)
    assert np.array_equal(shield_mm, cheader.shield_mm(_metadata(stop_distances(0.25))))
    assert shield_mm[[0, 2, 3]][:, [1, 2, 3, 4, 5]].tolist() == [[250] * 5] * 3
    assert not shield_mm[:, [0, 6]].any() and not shield_mm[Action.STOP].any()


def test_header_refuses_orders_that_are_no_orders(q_table):
    table = make_qtable(q_table, EDGES, METADATA)
    for bad in (table.action_order[:-1], np.zeros_like(table.action_order)):
        with pytest.raises(ValueError, match="action_order"):
            cheader.render_c_header(
                bin_edges_mm=table.bin_edges_mm, action_order=bad, metadata=METADATA
            )
