"""The torch-free policy loader: round trips, the bin rule in metres and mm, bad files.

ONNX models here are built by hand with ``onnx.helper`` (the same five nodes
the exporter emits) so these tests need neither torch nor a training run;
tests/train/test_export.py covers real exports.
"""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from echodrive.deploy import cheader
from echodrive.deploy.discretize import num_states, state_index
from echodrive.deploy.policy import (
    NPZ_KEYS,
    Q_FIXED_MAX,
    edges_to_mm,
    load_policy,
    make_metadata,
    quantize_q,
    table_arrays,
    table_npz_bytes,
)
from echodrive.errors import ModelFormatError
from echodrive.layout import NUM_SENSORS, RANGE_MAX_M, RANGE_MIN_M, Action, sensor_layout

EDGES = np.array([0.5, 1.0, 2.0], dtype=np.float32)


def _metadata() -> dict:
    return make_metadata(
        algorithm="sarsa", iterations=3, seed=1, scenario="urban", scenario_hash="0" * 64
    )


def _mlp(rng: np.random.Generator, hidden: int = 32):
    """Random weights of the exporter's graph: ((r - 2) * 0.5) @ W1 + b1 -> ReLU -> @ W2 + b2."""
    w1 = rng.normal(size=(hidden, NUM_SENSORS)).astype(np.float32)
    b1 = rng.normal(size=hidden).astype(np.float32)
    w2 = rng.normal(size=(len(Action), hidden)).astype(np.float32)
    b2 = rng.normal(size=len(Action)).astype(np.float32)
    return w1, b1, w2, b2


def _reference_q(weights, ranges: np.ndarray) -> np.ndarray:
    w1, b1, w2, b2 = (w.astype(np.float64) for w in weights)
    x = (np.asarray(ranges, dtype=np.float64) - 2.0) * 0.5
    return np.maximum(x @ w1.T + b1, 0.0) @ w2.T + b2


def _onnx_file(path: Path, weights, *, metadata: dict | None, width: int = NUM_SENSORS) -> Path:
    w1, b1, w2, b2 = weights
    inits = [
        numpy_helper.from_array(np.full(width, 2.0, np.float32), "offset"),
        numpy_helper.from_array(np.full(width, 0.5, np.float32), "scale"),
        numpy_helper.from_array(w1[:, :width].copy(), "w1"),
        numpy_helper.from_array(b1, "b1"),
        numpy_helper.from_array(w2, "w2"),
        numpy_helper.from_array(b2, "b2"),
    ]
    nodes = [
        helper.make_node("Sub", ["ranges", "offset"], ["c"]),
        helper.make_node("Mul", ["c", "scale"], ["x"]),
        helper.make_node("Gemm", ["x", "w1", "b1"], ["h"], transB=1),
        helper.make_node("Relu", ["h"], ["hr"]),
        helper.make_node("Gemm", ["hr", "w2", "b2"], ["q_values"], transB=1),
    ]
    graph = helper.make_graph(
        nodes,
        "policy",
        [helper.make_tensor_value_info("ranges", TensorProto.FLOAT, ["batch", width])],
        [helper.make_tensor_value_info("q_values", TensorProto.FLOAT, ["batch", len(Action)])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 10
    for key, value in (metadata or {}).items():
        model.metadata_props.add(key=key, value=json.dumps(value))
    onnx.checker.check_model(model, full_check=True)
    path.write_bytes(model.SerializeToString())
    return path


@pytest.fixture
def weights():
    return _mlp(np.random.default_rng(0))


@pytest.fixture
def onnx_path(tmp_path, weights) -> Path:
    return _onnx_file(tmp_path / "policy.onnx", weights, metadata=_metadata())


@pytest.fixture
def q_table() -> np.ndarray:
    rng = np.random.default_rng(1)
    q = rng.normal(scale=50.0, size=(num_states(EDGES), len(Action)))
    q[::7] = 0.0  # unvisited rows: all tied, so the lowest action id must win
    return q


@pytest.fixture
def npz_path(tmp_path, q_table) -> Path:
    path = tmp_path / "qtable.npz"
    path.write_bytes(table_npz_bytes(table_arrays(q_table, EDGES, _metadata())))
    return path


def _states(n: int, seed: int = 2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(RANGE_MIN_M, RANGE_MAX_M, (n, NUM_SENSORS)).astype(np.float32)


def test_onnx_round_trip_matches_reference_math(onnx_path, weights):
    states = _states(3000)
    with load_policy(onnx_path) as policy:
        assert policy.kind == "onnx"
        assert policy.metadata["algorithm"] == "sarsa"
        want = _reference_q(weights, states)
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


def test_table_round_trip_greedy_from_float_table(npz_path, q_table):
    states = _states(5000)
    with load_policy(npz_path) as policy:
        assert policy.kind == "table"
        want = q_table[state_index(states, EDGES)].argmax(axis=1)
        assert np.array_equal(policy.act_batch(states), want)
        assert [policy.act(s) for s in states[:1000]] == list(want[:1000])
        q = policy.q_values(states[0])
        assert q.dtype == np.float32 and q.shape == (len(Action),)
        err = np.abs(policy.q_values_batch(states) - q_table[state_index(states, EDGES)])
        assert err.max() <= policy.q_scale * 0.5 + 1e-4  # half a fixed-point step (+ float32)
        assert policy.act(np.zeros(NUM_SENSORS) + 0.3) == Action(int(q_table[0].argmax()))


def test_all_tied_row_picks_lowest_action_id(npz_path):
    with load_policy(npz_path) as policy:
        assert policy.greedy_action[0] == Action.FORWARD  # row 0 was zeroed: all four tie


def test_act_on_table_equals_state_index_at_every_edge(npz_path):
    """The pure-Python act() path bins exactly as discretize.state_index, also at edges."""
    with load_policy(npz_path) as policy:
        near = [np.nextafter(e, np.float32(-1)) for e in EDGES] + list(EDGES)
        near += [np.nextafter(e, np.float32(9)) for e in EDGES] + [RANGE_MIN_M, RANGE_MAX_M]
        rng = np.random.default_rng(3)
        states = rng.choice(np.array(near, dtype=np.float32), size=(2000, NUM_SENSORS))
        assert all(policy.state_of(s) == state_index(s, EDGES) for s in states)


def test_out_of_range_is_clipped_and_nan_rejected(onnx_path, npz_path):
    for path in (onnx_path, npz_path):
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


def test_close_is_idempotent_and_blocks_use(onnx_path):
    policy = load_policy(onnx_path)
    policy.close()
    policy.close()
    assert policy.closed
    with pytest.raises(RuntimeError, match="closed"):
        policy.act(np.ones(NUM_SENSORS))


def test_quantize_q_is_within_half_a_step_and_symmetric():
    q = np.array([[-500.0, 5.0, 0.0, 1e-7], [250.0, -250.0, 3.3, 499.99]])
    fixed, scale = quantize_q(q)
    assert fixed.dtype == np.int16 and np.abs(fixed).max() <= Q_FIXED_MAX
    assert np.abs(fixed * scale - q).max() <= scale / 2 + 1e-9
    zero_fixed, zero_scale = quantize_q(np.zeros((2, 4)))
    assert zero_scale == 1.0 and not zero_fixed.any()


@pytest.mark.parametrize(
    "edges", [(0.5, 1.0, 2.0), (0.3, 0.7, 1.1), (0.1234567, 0.9999, 3.14159), (0.02, 3.99, 4.0)]
)
def test_mm_edges_give_the_metre_rule_for_every_millimetre(edges):
    """C's integer rule on m mm == state_index on float32(m / 1000) m, for all uint16 m."""
    e = np.asarray(edges, dtype=np.float32)
    e_mm = edges_to_mm(e)
    mm = np.arange(0, 65536)
    c_bins = (mm[:, None] >= e_mm[None, :].astype(np.int64)).sum(axis=1)
    py_bins = np.searchsorted(e, cheader.mm_to_metres(mm), side="right")
    assert np.array_equal(c_bins, py_bins)


def test_c_header_lookup_matches_python(tmp_path, q_table, npz_path):
    compiler = cheader.find_c_compiler()
    if compiler is None:
        pytest.skip("no C compiler (cc, gcc or clang) on PATH")
    arrays = table_arrays(q_table, EDGES, _metadata())
    header = tmp_path / "qtable.h"
    header.write_text(
        cheader.render_c_header(
            bin_edges_mm=arrays["bin_edges_mm"],
            greedy_action=arrays["greedy_action"],
            metadata=_metadata(),
            q_fixed=arrays["q_fixed"],  # with Q-values: must compile warning-free too
            q_scale=float(arrays["q_scale"]),
        )
    )
    exe = cheader.compile_lookup(header, tmp_path, compiler)
    sweep = np.repeat(np.arange(0, 4002)[:, None], NUM_SENSORS, axis=1)
    mm = np.concatenate([cheader.metres_to_mm(_states(20_000)), sweep])
    with load_policy(npz_path) as policy:
        want = policy.act_batch(cheader.mm_to_metres(mm))
    assert np.array_equal(cheader.run_lookup(exe, mm), want)
    assert np.array_equal(want, q_table[state_index(cheader.mm_to_metres(mm), EDGES)].argmax(1))


def test_loading_and_acting_never_imports_torch(onnx_path, npz_path):
    code = (
        "import sys, numpy as np\n"
        "from echodrive.deploy.policy import load_policy\n"
        f"for path in ({str(onnx_path)!r}, {str(npz_path)!r}):\n"
        "    with load_policy(path) as p:\n"
        "        p.act(np.ones(7)); p.act_batch(np.ones((3, 7))); p.q_values(np.ones(7))\n"
        "heavy = [m for m in ('torch', 'onnx', 'pygame', 'gymnasium', 'numba') if m in sys.modules]\n"
        "print(heavy)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


# --- bad input: every case names the file and the problem -------------------------


def test_missing_file(tmp_path):
    with pytest.raises(ModelFormatError, match=r"nope\.onnx: cannot read"):
        load_policy(tmp_path / "nope.onnx")


def test_truncated_and_garbage_onnx(tmp_path, onnx_path):
    data = onnx_path.read_bytes()
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(data[: len(data) // 2])
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x08\x07garbage that is no protobuf" * 10)
    for path in (cut, junk):
        with pytest.raises(ModelFormatError, match=rf"{path.name}: not a loadable ONNX model"):
            load_policy(path)


def test_onnx_with_wrong_input_shape(tmp_path, weights):
    path = _onnx_file(tmp_path / "five.onnx", weights, metadata=_metadata(), width=5)
    with pytest.raises(ModelFormatError, match=r"five\.onnx: input 'ranges' .*\[batch, 7\]"):
        load_policy(path)


def test_onnx_without_metadata(tmp_path, weights):
    path = _onnx_file(tmp_path / "bare.onnx", weights, metadata=None)
    with pytest.raises(ModelFormatError, match=r"bare\.onnx: no echodrive metadata"):
        load_policy(path)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("num_sensors", 5),
        ("sensor_angles_deg", [-90.0, -60.0, -30.0, 0.0, 30.0, 60.0, 90.0]),
        ("units", "cm"),
        ("range_max_m", 2.0),
    ],
)
def test_layout_mismatch_names_file_and_field(tmp_path, weights, q_table, field, value):
    meta = {**_metadata(), field: value}
    onnx_file = _onnx_file(tmp_path / "other.onnx", weights, metadata=meta)
    npz_file = tmp_path / "other.npz"
    npz_file.write_bytes(table_npz_bytes(table_arrays(q_table, EDGES, meta)))
    for path in (onnx_file, npz_file):
        with pytest.raises(ModelFormatError, match=rf"{path.name}: metadata field '{field}'"):
            load_policy(path)


def test_expected_layout_is_the_cars(onnx_path):
    car = {**sensor_layout(), "num_sensors": 6}
    with pytest.raises(ModelFormatError, match="'num_sensors' is 7, but this car's layout has 6"):
        load_policy(onnx_path, expected_layout=car)


def _rewrite_npz(src: Path, dst: Path, **members) -> Path:
    with np.load(src) as data:
        arrays = {k: data[k] for k in data.files}
    arrays.update(members)
    np.savez(dst, **arrays)
    return dst


def test_npz_with_object_array(tmp_path, npz_path):
    path = _rewrite_npz(
        npz_path, tmp_path / "obj.npz", greedy_action=np.array([{"a": 1}], dtype=object)
    )
    with pytest.raises(ModelFormatError, match=r"obj\.npz: corrupt or unsafe npz"):
        load_policy(path)


def test_npz_with_a_pickle_inside(tmp_path, npz_path):
    path = tmp_path / "pickled.npz"
    with zipfile.ZipFile(npz_path) as src, zipfile.ZipFile(path, "w") as dst:
        for name in src.namelist():
            data = src.read(name)
            if name == "greedy_action.npy":
                data = pickle.dumps(np.zeros(4, dtype=np.uint8))
            dst.writestr(name, data)
    with pytest.raises(ModelFormatError, match=r"pickled\.npz: member 'greedy_action' is not"):
        load_policy(path)


def test_truncated_npz(tmp_path, npz_path):
    path = tmp_path / "cut.npz"
    path.write_bytes(npz_path.read_bytes()[:5000])
    with pytest.raises(ModelFormatError, match=r"cut\.npz: corrupt or unsafe npz"):
        load_policy(path)


@pytest.mark.parametrize(
    ("member", "value", "message"),
    [
        ("greedy_action", np.zeros(10, np.uint8), "do not fit"),
        ("greedy_action", np.full(4**7, 4, np.uint8), "action id >= 4"),
        ("q_fixed", np.zeros((4**7, 4), np.float32), "'q_fixed' is float32"),
        ("bin_edges_mm", np.array([500, 1000, 2001], np.uint16), "'bin_edges_mm' does not match"),
        ("bin_edges_m", np.array([1.0, 0.5, 2.0], np.float32), "'bin_edges_m'"),
        ("q_scale", np.array(0.0, np.float32), "'q_scale' must be finite"),
        ("metadata", np.array("{not json"), "metadata is not JSON"),
    ],
)
def test_npz_with_bad_member(tmp_path, npz_path, member, value, message):
    path = _rewrite_npz(npz_path, tmp_path / "bad.npz", **{member: value})
    with pytest.raises(ModelFormatError, match=rf"bad\.npz: .*{message}"):
        load_policy(path)


def test_npz_missing_member(tmp_path, npz_path):
    path = tmp_path / "short.npz"
    with np.load(npz_path) as data:
        np.savez(path, **{k: data[k] for k in data.files if k != "q_scale"})
    with pytest.raises(ModelFormatError, match=r"short\.npz: npz lacks q_scale"):
        load_policy(path)
    assert set(NPZ_KEYS) == {
        "metadata",
        "bin_edges_m",
        "bin_edges_mm",
        "q_fixed",
        "q_scale",
        "greedy_action",
    }


def test_npz_name_without_zip_content(tmp_path):
    path = tmp_path / "fake.npz"
    path.write_bytes(b"definitely not a zip")
    with pytest.raises(ModelFormatError, match=r"fake\.npz: not an npz file"):
        load_policy(path)
