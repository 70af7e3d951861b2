"""The model files' format: names, the npz schema, the metadata, and every bad file refused.

Each bad file is refused by ``load_policy`` with a ModelFormatError that names
the file and the problem.
"""

from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
from synthetic_models import (
    synthetic_metadata,
    write_synthetic_onnx,
    write_synthetic_table,
)

from echodrive.deploy.model_format import (
    FAILED_REPORT_FILE,
    HEADER_FILE,
    NPZ_FILE,
    NPZ_KEYS,
    NPZ_OPTIONAL,
    NPZ_SCHEMA,
    ONNX_FILE,
    REPORT_FILE,
    SAFETY_STOP_KEY,
    SHIELD_KEY,
    ExportFormat,
    edges_to_mm,
    make_metadata,
    orders_from_fixed,
    shield_of,
)
from echodrive.deploy.policy import load_policy
from echodrive.deploy.shield import (
    CarMotion,
    shield_distances,
    stop_distances,
    unpack_orders,
    valid_orders,
)
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.layout import NUM_SENSORS, Action, sensor_layout

#: A geometric shield of a made-up car: every entry distinct from the default's.
SHIELD = shield_distances(
    CarMotion(radius_m=0.1, speed_mps=2.5, turn_rate_radps=1.5, period_s=0.1, beam_width_deg=15),
    0.04,
)


def test_file_names_of_a_model_folder():
    assert [f.file_name for f in ExportFormat] == [ONNX_FILE, NPZ_FILE, HEADER_FILE]
    assert [f.value for f in ExportFormat] == ["onnx", "npz", "header"]
    assert (ONNX_FILE, NPZ_FILE, HEADER_FILE) == ("policy.onnx", "qtable.npz", "qtable.h")
    assert (REPORT_FILE, FAILED_REPORT_FILE) == ("export_report.json", "export_report.failed.json")


def test_the_writer_stores_exactly_the_schema(synthetic_table):
    with np.load(synthetic_table, allow_pickle=False) as data:
        assert sorted(data.files) == sorted([*NPZ_KEYS, *NPZ_OPTIONAL])
        for name, member in {**NPZ_SCHEMA, **NPZ_OPTIONAL}.items():
            kind = "U" if member.dtype == "str" else np.dtype(member.dtype).kind
            assert data[name].dtype.kind == kind and data[name].ndim == member.ndim, name
        assert data["action_order"].dtype == np.uint8 and valid_orders(data["action_order"])


# --- the safety shield in the metadata ----------------------------------------------


def _meta(**kw) -> dict:
    return make_metadata(
        algorithm="sarsa", iterations=3, seed=1, scenario="urban", scenario_hash="0" * 64, **kw
    )


def test_metadata_carries_the_shield_table_exactly():
    assert SHIELD[Action.FORWARD].min() > 0 and not SHIELD[Action.STOP].any()
    meta = _meta(shield=SHIELD)
    assert SAFETY_STOP_KEY not in meta
    stored = meta[SHIELD_KEY]
    assert isinstance(stored, list) and len(stored) == 4 and all(len(r) == 7 for r in stored)
    assert all(isinstance(d, float) for row in stored for d in row)  # plain JSON numbers
    back = shield_of(json.loads(json.dumps(meta)), "m.onnx")
    assert back.dtype == np.float32 and np.array_equal(back, SHIELD)  # bit for bit
    zeros = _meta()[SHIELD_KEY]  # no table: no shield
    assert zeros == [[0.0] * NUM_SENSORS] * 4
    assert not shield_of(_meta(), "m.onnx").any()


def test_metadata_without_either_key_has_no_shield():
    meta = {k: v for k, v in _meta(shield=SHIELD).items() if k != SHIELD_KEY}
    table = shield_of(meta, "old.onnx")
    assert table.dtype == np.float32 and table.shape == (4, 7) and not table.any()


@pytest.mark.parametrize("stop_m", [0.0, 0.25, 0.123, 0.3])
def test_legacy_safety_stop_key_reads_as_its_table(stop_m):
    meta = {k: v for k, v in _meta().items() if k != SHIELD_KEY}
    meta[SAFETY_STOP_KEY] = stop_m
    table = shield_of(meta, "old.npz")
    assert table.dtype == np.float32 and np.array_equal(table, stop_distances(stop_m))
    if stop_m:
        # the older rule: every moving action needs stop_m on the sensors within 60 deg
        assert table[:, [1, 2, 3, 4, 5]][[0, 2, 3]].min() == np.float32(stop_m)
        assert not table[:, [0, 6]].any() and not table[Action.STOP].any()


def test_the_shield_key_wins_over_the_legacy_key():
    meta = {**_meta(shield=SHIELD), SAFETY_STOP_KEY: 0.25}
    assert np.array_equal(shield_of(meta, "m.npz"), SHIELD)


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((4, 6), np.float32),
        np.full((4, 7), -0.1, np.float32),
        np.where(np.arange(4)[:, None] == Action.STOP, 0.1, SHIELD),  # STOP blocked
        np.full((4, 7), np.nan),
        np.full((4, 7), 4.0),  # beyond the sensor's range: never allowed
    ],
)
def test_bad_shield_is_refused_by_the_writer(bad):
    with pytest.raises(ConfigError, match="shield"):
        _meta(shield=bad)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        (SHIELD_KEY, [[0.1] * 7] * 4),  # STOP's row must be zeros
        (SHIELD_KEY, [[0.0] * 7] * 3),
        (SHIELD_KEY, "0.25"),
        (SHIELD_KEY, [[0.0] * 7, [0.0] * 7, [-0.2] * 7, [0.0] * 7]),
        (SAFETY_STOP_KEY, -1.0),
        (SAFETY_STOP_KEY, True),
        (SAFETY_STOP_KEY, "0.25"),
        (SAFETY_STOP_KEY, 4.0),
    ],
)
def test_bad_shield_in_a_model_file_is_refused_naming_the_field(
    tmp_path, weights, synthetic_q_table, key, value
):
    meta = {k: v for k, v in synthetic_metadata().items() if k != SHIELD_KEY}
    meta[key] = value
    onnx_file = write_synthetic_onnx(tmp_path / "bad.onnx", weights, metadata=meta)
    npz_file = write_synthetic_table(tmp_path / "bad.npz", synthetic_q_table, meta)
    for path in (onnx_file, npz_file):
        with pytest.raises(ModelFormatError, match=rf"{path.name}: metadata field '{key}'"):
            load_policy(path)


def test_model_files_carry_and_load_their_shield(tmp_path, weights, synthetic_q_table):
    meta = synthetic_metadata(shield=SHIELD)
    onnx_file = write_synthetic_onnx(tmp_path / "s.onnx", weights, metadata=meta)
    npz_file = write_synthetic_table(tmp_path / "s.npz", synthetic_q_table, meta)
    for path in (onnx_file, npz_file):
        with load_policy(path) as policy:
            assert policy.shield.dtype == np.float32 and np.array_equal(policy.shield, SHIELD)
            assert policy.metadata[SHIELD_KEY] == SHIELD.tolist()


def test_model_files_with_the_legacy_key_load_its_table(tmp_path, weights, synthetic_q_table):
    meta = {k: v for k, v in synthetic_metadata().items() if k != SHIELD_KEY}
    meta[SAFETY_STOP_KEY] = 0.25
    onnx_file = write_synthetic_onnx(tmp_path / "old.onnx", weights, metadata=meta)
    npz_file = write_synthetic_table(tmp_path / "old.npz", synthetic_q_table, meta)
    for path in (onnx_file, npz_file):
        with load_policy(path) as policy:
            assert np.array_equal(policy.shield, stop_distances(0.25))


@pytest.mark.parametrize(
    "edges", [(0.5, 1.0, 2.0), (0.3, 0.7, 1.1), (0.1234567, 0.9999, 3.14159), (0.02, 3.99, 4.0)]
)
def test_mm_edges_give_the_metre_rule_for_every_millimetre(edges):
    """C's integer rule on m mm == state_index on float32(m / 1000) m, for all uint16 m."""
    e = np.asarray(edges, dtype=np.float32)
    e_mm = edges_to_mm(e)
    mm = np.arange(0, 65536)
    c_bins = (mm[:, None] >= e_mm[None, :].astype(np.int64)).sum(axis=1)
    py_bins = np.searchsorted(e, (mm / 1000.0).astype(np.float32), side="right")
    assert np.array_equal(c_bins, py_bins)


# --- bad input: every case names the file and the problem -------------------------


def test_missing_file(tmp_path):
    with pytest.raises(ModelFormatError, match=r"nope\.onnx: cannot read"):
        load_policy(tmp_path / "nope.onnx")


def test_truncated_and_garbage_onnx(tmp_path, synthetic_onnx):
    data = synthetic_onnx.read_bytes()
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(data[: len(data) // 2])
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x08\x07garbage that is no protobuf" * 10)
    for path in (cut, junk):
        with pytest.raises(ModelFormatError, match=rf"{path.name}: not a loadable ONNX model"):
            load_policy(path)


def test_onnx_with_wrong_input_shape(tmp_path, weights):
    path = write_synthetic_onnx(
        tmp_path / "five.onnx", weights, metadata=synthetic_metadata(), width=5
    )
    with pytest.raises(ModelFormatError, match=r"five\.onnx: input 'ranges' .*\[batch, 7\]"):
        load_policy(path)


def test_onnx_without_metadata(tmp_path, weights):
    path = write_synthetic_onnx(tmp_path / "bare.onnx", weights, metadata=None)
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
def test_layout_mismatch_names_file_and_field(tmp_path, weights, synthetic_q_table, field, value):
    meta = {**synthetic_metadata(), field: value}
    onnx_file = write_synthetic_onnx(tmp_path / "other.onnx", weights, metadata=meta)
    npz_file = tmp_path / "other.npz"
    write_synthetic_table(npz_file, synthetic_q_table, meta)
    for path in (onnx_file, npz_file):
        with pytest.raises(ModelFormatError, match=rf"{path.name}: metadata field '{field}'"):
            load_policy(path)


def test_expected_layout_is_the_cars(synthetic_onnx):
    car = {**sensor_layout(), "num_sensors": 6}
    with pytest.raises(ModelFormatError, match="'num_sensors' is 7, but this car's layout has 6"):
        load_policy(synthetic_onnx, expected_layout=car)


def _rewrite_npz(src: Path, dst: Path, **members) -> Path:
    with np.load(src) as data:
        arrays = {k: data[k] for k in data.files}
    arrays.update(members)
    np.savez(dst, **arrays)
    return dst


def data_of(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def _without_action_order(src: Path, dst: Path) -> Path:
    with np.load(src) as data:
        np.savez(dst, **{k: data[k] for k in data.files if k != "action_order"})
    return dst


def test_npz_without_action_order_still_loads(tmp_path, synthetic_table, synthetic_q_table):
    """An older file: orders derived from its own greedy action, then falling q_fixed."""
    old = _without_action_order(synthetic_table, tmp_path / "old.npz")
    with np.load(old) as data:
        assert "action_order" not in data.files
        q_fixed, greedy = data["q_fixed"], data["greedy_action"]
    with load_policy(old) as policy:
        orders = policy.action_order
        assert orders.dtype == np.int64 and orders.shape == (len(greedy), len(Action))
        assert np.array_equal(orders[:, 0], greedy)  # the file's greedy action leads ...
        assert (np.sort(orders, axis=1) == np.arange(4)).all()
        rest = np.take_along_axis(q_fixed.astype(np.int64), orders[:, 1:], axis=1)
        assert (np.diff(rest, axis=1) <= 0).all()  # ... the others by falling q_fixed,
        ties = np.diff(rest, axis=1) == 0
        assert (np.diff(orders[:, 1:], axis=1)[ties] > 0).all()  # the lowest id first on ties
        assert np.array_equal(orders, unpack_orders(orders_from_fixed(data_of(old))))
    assert np.array_equal(greedy, synthetic_q_table.argmax(axis=1))


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda o, g: o.astype(np.uint16), "is uint16"),
        (lambda o, g: o.astype(np.int8), "is int8"),
        (lambda o, g: o[:-1], r"expected uint8 \(16384,\)"),
        (lambda o, g: o.reshape(-1, 4), r"expected uint8 \(16384,\)"),
        (lambda o, g: _with(o, 5, g[5] * 0b01010101), "one twice"),  # g, g, g, g
        (lambda o, g: _with(o, 9, _swap(o[9])), "does not start with 'greedy_action'"),
    ],
)
def test_npz_with_bad_action_order(tmp_path, synthetic_table, make, message):
    members = data_of(synthetic_table)
    value = make(members["action_order"], members["greedy_action"])
    path = _rewrite_npz(synthetic_table, tmp_path / "bad.npz", action_order=value)
    with pytest.raises(ModelFormatError, match=rf"bad\.npz: field 'action_order' .*{message}"):
        load_policy(path)


def _with(packed: np.ndarray, i: int, byte: int) -> np.ndarray:
    out = packed.copy()
    out[i] = byte
    return out


def _swap(byte: np.uint8) -> int:
    """An order with its best and second action swapped: still a permutation."""
    b = int(byte)
    out = (b & 0xF0) | ((b & 3) << 2) | ((b >> 2) & 3)
    assert valid_orders(np.array([out], np.uint8)) and out & 3 != b & 3
    return out


def test_npz_with_object_array(tmp_path, synthetic_table):
    path = _rewrite_npz(
        synthetic_table, tmp_path / "obj.npz", greedy_action=np.array([{"a": 1}], dtype=object)
    )
    with pytest.raises(ModelFormatError, match=r"obj\.npz: corrupt or unsafe npz"):
        load_policy(path)


def test_npz_with_a_pickle_inside(tmp_path, synthetic_table):
    path = tmp_path / "pickled.npz"
    with zipfile.ZipFile(synthetic_table) as src, zipfile.ZipFile(path, "w") as dst:
        for name in src.namelist():
            data = src.read(name)
            if name == "greedy_action.npy":
                data = pickle.dumps(np.zeros(4, dtype=np.uint8))
            dst.writestr(name, data)
    with pytest.raises(ModelFormatError, match=r"pickled\.npz: member 'greedy_action' is not"):
        load_policy(path)


def test_truncated_npz(tmp_path, synthetic_table):
    path = tmp_path / "cut.npz"
    path.write_bytes(synthetic_table.read_bytes()[:5000])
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
def test_npz_with_bad_member(tmp_path, synthetic_table, member, value, message):
    path = _rewrite_npz(synthetic_table, tmp_path / "bad.npz", **{member: value})
    with pytest.raises(ModelFormatError, match=rf"bad\.npz: .*{message}"):
        load_policy(path)


def test_npz_missing_member(tmp_path, synthetic_table):
    path = tmp_path / "short.npz"
    with np.load(synthetic_table) as data:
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
    assert set(NPZ_OPTIONAL) == {"action_order"}  # optional: older files lack it


def test_npz_name_without_zip_content(tmp_path):
    path = tmp_path / "fake.npz"
    path.write_bytes(b"definitely not a zip")
    with pytest.raises(ModelFormatError, match=r"fake\.npz: not an npz file"):
        load_policy(path)
