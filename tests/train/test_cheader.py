"""The C header of a Q-table: it compiles warning-free and picks Python's action on every state."""

from __future__ import annotations

import numpy as np
import pytest

from echodrive.deploy.discretize import DEFAULT_BIN_EDGES_M, num_states, state_index
from echodrive.deploy.model_format import HEADER_FILE, NPZ_FILE, SAFETY_STOP_KEY, make_metadata
from echodrive.deploy.policy import load_policy
from echodrive.deploy.safety_stop import apply_safety_stop
from echodrive.firmware_bridge.fields import metres_to_mm
from echodrive.layout import NUM_SENSORS, RANGE_MAX_M, RANGE_MIN_M, Action
from echodrive.train import cheader
from echodrive.train.model_writers import make_qtable, qtable_npz_bytes

EDGES = np.array(DEFAULT_BIN_EDGES_M, dtype=np.float32)
METADATA = make_metadata(
    algorithm="sarsa", iterations=3, seed=1, scenario="urban", scenario_hash="0" * 64
)


@pytest.fixture(scope="module")
def q_table() -> np.ndarray:
    rng = np.random.default_rng(1)
    q = rng.normal(scale=50.0, size=(num_states(EDGES), len(Action)))
    q[::7] = 0.0  # all tied: C must pick the lowest action id too
    return q


def test_c_header_lookup_matches_python(tmp_path, q_table):
    compiler = cheader.find_c_compiler()
    if compiler is None:
        pytest.skip("no C compiler (cc, gcc or clang) on PATH")
    table = make_qtable(q_table, EDGES, METADATA)
    npz = tmp_path / NPZ_FILE
    npz.write_bytes(qtable_npz_bytes(table))
    header = tmp_path / HEADER_FILE
    header.write_text(
        cheader.render_c_header(
            bin_edges_mm=table.bin_edges_mm,
            greedy_action=table.greedy_action,
            metadata=METADATA,
            q_fixed=table.q_fixed,  # with Q-values: must compile warning-free too
            q_scale=table.q_scale,
        )
    )
    exe = cheader.compile_lookup(header, tmp_path, compiler)
    rng = np.random.default_rng(2)
    states = rng.uniform(RANGE_MIN_M, RANGE_MAX_M, (20_000, NUM_SENSORS)).astype(np.float32)
    sweep = np.repeat(np.arange(0, 4002)[:, None], NUM_SENSORS, axis=1)
    mm = np.concatenate([metres_to_mm(states), sweep])
    with load_policy(npz) as policy:
        want = policy.act_batch(cheader.mm_to_metres(mm))
    assert np.array_equal(cheader.run_lookup(exe, mm), want)
    assert np.array_equal(want, q_table[state_index(cheader.mm_to_metres(mm), EDGES)].argmax(1))


def test_header_states_its_sizes_and_provenance(q_table):
    table = make_qtable(q_table, EDGES, METADATA)
    text = cheader.render_c_header(
        bin_edges_mm=table.bin_edges_mm, greedy_action=table.greedy_action, metadata=METADATA
    )
    assert f"#define ECHODRIVE_QTABLE_NUM_STATES {num_states(EDGES)}u" in text
    assert "algorithm=sarsa" in text and "echodrive_qtable_q[" not in text


@pytest.mark.parametrize("stop_m", [0.0, 0.25, 0.3, 0.123])
def test_header_states_the_safety_stop_in_exact_millimetres(q_table, stop_m):
    metadata = {**METADATA, SAFETY_STOP_KEY: stop_m}
    table = make_qtable(q_table, EDGES, metadata)
    text = cheader.render_c_header(
        bin_edges_mm=table.bin_edges_mm, greedy_action=table.greedy_action, metadata=metadata
    )
    stop_mm = cheader.safety_stop_mm(metadata)
    assert f"#define ECHODRIVE_SAFETY_STOP_MM {stop_mm}\n" in text
    assert "must send STOP (1)" in text and "{1, 2, 3, 4, 5}" in text
    # range_mm < ECHODRIVE_SAFETY_STOP_MM exactly where Python's rule stops on those millimetres
    mm = np.repeat(np.arange(0, 1001)[:, None], NUM_SENSORS, axis=1)
    stops = apply_safety_stop(cheader.mm_to_metres(mm), np.zeros(len(mm), np.int64), stop_m)
    assert np.array_equal(stops == Action.STOP, mm[:, 3] < stop_mm)
