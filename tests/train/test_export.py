"""``echodrive export`` end to end: tiny real runs through the CLI, then every check.

The session fixture trains one MLP-SARSA and one Q-learning run for 20
episodes and exports both through the real command (CleanRL-style smoke
test); parity uses 20,000 states here to keep CI short (the command's
default is 100,000).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from echodrive.deploy.discretize import state_index
from echodrive.deploy.model_format import (
    FAILED_REPORT_FILE,
    HEADER_FILE,
    NPZ_FILE,
    NPZ_KEYS,
    NPZ_OPTIONAL,
    ONNX_FILE,
    REPORT_FILE,
    SAFETY_STOP_KEY,
    SHIELD_KEY,
)
from echodrive.deploy.policy import load_policy
from echodrive.deploy.shield import (
    STOP_SENSORS,
    allowed_actions,
    first_allowed,
    pack_orders,
    shielded_greedy,
    stop_distances,
    unpack_orders,
)
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.firmware_bridge.fields import metres_to_mm
from echodrive.layout import NUM_SENSORS, SENSOR_ANGLES_DEG, Action
from echodrive.testing.cli import run_cli
from echodrive.testing.models import train_run
from echodrive.train import cheader, export, model_writers, parity
from echodrive.train.checkpoint import load_run
from echodrive.train.learners import learner_spec
from echodrive.train.learners.base import shield_for

PARITY = 20_000
CLI_TIMEOUT_S = 300  # [s] training + export on a loaded two-core machine


def _cli(*args: str | Path) -> subprocess.CompletedProcess:
    return run_cli(*args, timeout=CLI_TIMEOUT_S)


def _ok(done: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert done.returncode == 0, done.stderr[-3000:]
    return done


@pytest.fixture(scope="session")
def runs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("export")
    return {algo: train_run(root / f"run-{algo}", algo, 20) for algo in ("mlp-sarsa", "q-learning")}


@pytest.fixture(scope="session")
def exported(runs, tmp_path_factory) -> dict[str, tuple[Path, str]]:
    root = tmp_path_factory.mktemp("exported")
    out = {}
    for algo, run in runs.items():
        dest = root / algo
        done = _ok(_cli("export", run, "--out", dest, "--parity-states", PARITY))
        out[algo] = (dest, done.stdout)
    return out


def _report(dest: Path) -> dict:
    return json.loads((dest / REPORT_FILE).read_text())


def _default_shield(algo: str) -> np.ndarray:
    """The shield a default run of ``algo`` trains and exports with: the geometric table."""
    table = shield_for(learner_spec(algo).default_hyperparameters("default"), "urban")
    assert table.dtype == np.float32 and table.shape == (4, 7)
    assert table[Action.FORWARD].min() > 0 and not table[Action.STOP].any()
    return table


def _shield_line(table: np.ndarray) -> str:
    return (
        f"safety shield: moving needs {table[Action.FORWARD, 3]:.3f} m straight ahead, "
        f"{table[Action.FORWARD, 0]:.3f} m at -75 deg (table of 4 x 7 in the metadata); "
        "matches training: True"
    )


def _header_shield(text: str) -> np.ndarray:
    """The header's ``echodrive_shield_mm`` array."""
    start = text.index("echodrive_shield_mm[")
    body = text[text.index("{", start) + 1 : text.index("};", start)]
    values = [int(v) for v in body.replace("{", " ").replace("}", " ").replace(",", " ").split()]
    return np.array(values).reshape(4, NUM_SENSORS)


def test_default_parity_is_at_least_100k_states():
    assert parity.PARITY_STATES >= 100_000


def test_onnx_file_is_valid_and_carries_metadata(exported):
    dest, stdout = exported["mlp-sarsa"]
    model = onnx.load(dest / ONNX_FILE)
    onnx.checker.check_model(model, full_check=True)
    assert model.ir_version <= 10
    assert all(o.version <= 20 for o in model.opset_import if o.domain in ("", "ai.onnx"))
    (inp,), (out,) = model.graph.input, model.graph.output
    assert inp.name == "ranges" and out.name == "q_values"
    assert [d.dim_value for d in inp.type.tensor_type.shape.dim][1:] == [7]
    assert inp.type.tensor_type.shape.dim[0].dim_param  # dynamic batch
    props = {p.key: json.loads(p.value) for p in model.metadata_props}
    assert props["sensor_angles_deg"] == list(SENSOR_ANGLES_DEG)
    assert props["actions"] == ["FORWARD", "STOP", "LEFT", "RIGHT"]
    assert props["units"] == "m" and props["range_min_m"] == 0.02 and props["range_max_m"] == 4.0
    assert props["algorithm"] == "mlp-sarsa" and props["iterations"] == 20 and props["seed"] == 0
    assert props["scenario"] == "urban" and len(props["scenario_hash"]) == 64
    assert "echodrive_version" in props
    table = _default_shield("mlp-sarsa")  # the run's default hyperparameters
    assert props[SHIELD_KEY] == table.tolist() and SAFETY_STOP_KEY not in props
    assert np.array_equal(np.array(props[SHIELD_KEY], dtype=np.float32), table)  # bit for bit
    assert ONNX_FILE in stdout and "max |dQ|" in stdout
    assert _shield_line(table) in stdout


def test_onnx_round_trip_acts_like_torch(exported, runs):
    dest, _ = exported["mlp-sarsa"]
    art = load_run(runs["mlp-sarsa"])
    net, table = art.q_network, _default_shield("mlp-sarsa")
    assert np.array_equal(art.shield, table)
    states = parity.parity_states("urban", 4000, seed=7).all
    with torch.no_grad():
        q_t = net(torch.from_numpy(states)).numpy()
    allowed = allowed_actions(states, table)
    with load_policy(dest / ONNX_FILE) as policy:
        assert policy.kind == "onnx"
        assert np.array_equal(policy.shield, table)
        np.testing.assert_allclose(policy.q_values_batch(states), q_t, rtol=0, atol=1e-3)
        # rows whose two best allowed Q-values are clearly apart (or one action allowed)
        top2 = np.sort(np.where(allowed, q_t, -np.inf), axis=1)[:, -2:]
        clear = (top2[:, 1] - top2[:, 0] > 1e-3) | (allowed.sum(axis=1) == 1)
        want = shielded_greedy(q_t, allowed)
        assert np.array_equal(policy.act_batch(states)[clear], want[clear])
        # the trained side's own greedy policy is the same shielded argmax
        trained = learner_spec("mlp-sarsa").learner_class().greedy_policy(art.model)(states)
        assert np.array_equal(trained[clear], want[clear])
        shielded = want != q_t.argmax(axis=1)
        assert shielded.any()  # the rollout states include close calls the shield overrides
        assert all(policy.act(states[i]) == want[i] for i in np.flatnonzero(shielded & clear))
        assert all(policy.allowed(states[i]) == allowed[i].tolist() for i in range(500))


def test_onnx_report_has_passing_parity(exported):
    dest, _ = exported["mlp-sarsa"]
    report = _report(dest)
    p = report["parity"]
    assert report["passed"] and p["passed"] and p["states"] == PARITY
    assert p["rollout"]["states"] == p["uniform"]["states"] == PARITY // 2
    assert p["max_abs_dq"] <= p["max_abs_dq_limit"]
    assert p["greedy_mismatches_not_near_tie"] == 0 and p["single_sample_mismatches"] == 0
    assert p["action_mismatches_not_near_tie"] == 0 and p["shield_matches"] is True
    assert p["shield_m"] == p["loaded_shield_m"] == _default_shield("mlp-sarsa").tolist()
    assert p["exporter"] == "torch.onnx.export(dynamo=True)"
    assert report["files"][ONNX_FILE]["bytes"] == (dest / ONNX_FILE).stat().st_size


def test_onnx_parity_fails_when_a_weight_is_perturbed(exported, runs):
    dest, _ = exported["mlp-sarsa"]
    net = load_run(runs["mlp-sarsa"]).q_network
    states = parity.parity_states("urban", 2000, seed=3)
    table = _default_shield("mlp-sarsa")
    with load_policy(dest / ONNX_FILE) as policy:
        assert parity.onnx_parity(policy, net, states, shield=table)["passed"]
        # a shield other than the file's is a parity failure, even where no action differs
        for other in (None, stop_distances(0.25), table * np.float32(0.5)):
            report = parity.onnx_parity(policy, net, states, shield=other)
            assert not report["passed"] and report["shield_matches"] is False
            assert report["loaded_shield_m"] == table.tolist()
        bad = copy.deepcopy(net)
        with torch.no_grad():
            bad.out.weight[0, 0] += 1e-3
        report = parity.onnx_parity(policy, bad, states, shield=table)
    assert not report["passed"] and report["shield_matches"] is True
    assert report["max_abs_dq"] > report["max_abs_dq_limit"]


def test_table_export_round_trip(exported, runs):
    dest, stdout = exported["q-learning"]
    art = load_run(runs["q-learning"])
    table = _default_shield("q-learning")
    assert np.array_equal(art.shield, table)
    with np.load(dest / NPZ_FILE, allow_pickle=False) as data:
        assert set(data.files) == {*NPZ_KEYS, *NPZ_OPTIONAL}
        assert data["bin_edges_m"].dtype == np.float32 and data["q_fixed"].dtype == np.int16
        assert data["greedy_action"].dtype == np.uint8
        assert np.array_equal(data["greedy_action"], art.q_table.argmax(axis=1))
        assert data["action_order"].dtype == np.uint8
        assert np.array_equal(data["action_order"], pack_orders(art.q_table))  # the float table
        metadata = json.loads(str(data["metadata"]))
        assert metadata["algorithm"] == "q-learning"
        assert metadata[SHIELD_KEY] == table.tolist() and SAFETY_STOP_KEY not in metadata
    states = parity.parity_states("urban", 4000, seed=5).all
    with load_policy(dest / NPZ_FILE) as policy:
        assert np.array_equal(policy.shield, table)
        q = art.q_table[state_index(states, art.bin_edges)]
        want = shielded_greedy(q, allowed_actions(states, table))
        assert (want != q.argmax(axis=1)).any()
        assert np.array_equal(policy.act_batch(states), want)
        trained = learner_spec("q-learning").learner_class().greedy_policy(art.model)(states)
        assert np.array_equal(trained, want)  # what evaluation drove is what the car drives
        assert all(policy.act(states[i]) == want[i] for i in range(500))
    header = (dest / HEADER_FILE).read_text()
    assert "#define ECHODRIVE_QTABLE_NUM_STATES 16384u" in header
    assert "ECHODRIVE_SAFETY_STOP_MM" not in header
    assert np.array_equal(_header_shield(header), cheader.shield_mm(metadata))
    # the header's entries are the table's in whole millimetres, rounded like the bin edges
    at_m = cheader.mm_to_metres(_header_shield(header))
    below = cheader.mm_to_metres(np.maximum(_header_shield(header) - 1, 0))
    assert (at_m >= table).all() and ((below < table) | (table == 0)).all()
    assert "static inline uint8_t echodrive_qtable_action(const uint16_t range_mm[7])" in header
    assert HEADER_FILE in stdout and "C lookup mismatches" in stdout
    assert _shield_line(table) in stdout


def test_table_report_has_passing_parity_including_c(exported):
    p = _report(exported["q-learning"][0])["parity"]
    assert p["passed"] and p["states"] == PARITY
    assert p["npz_mismatches"] == 0 and p["npz_mm_mismatches"] == 0
    if cheader.find_c_compiler() is None:
        assert p["c_mismatches"] is None and "no C compiler" in p["c_skipped"]
    else:
        assert p["c_mismatches"] == 0 and p["c_states"] == PARITY + 4002


def test_table_parity_fails_when_npz_or_header_is_perturbed(runs, tmp_path):
    art = load_run(runs["q-learning"])
    shield = art.shield
    states = parity.parity_states("urban", 2000, seed=4)
    metadata = export.run_metadata(art)
    good = model_writers.make_qtable(art.q_table, art.bin_edges, metadata)
    # Every action id in every order moved on by one: still orders, each greedy action wrong.
    orders = (unpack_orders(good.action_order) + 1) % 4
    packed = sum(orders[:, k] << (2 * k) for k in range(4)).astype(np.uint8)
    table = dataclasses.replace(good, greedy_action=orders[:, 0].astype(np.uint8),
                                action_order=packed)  # fmt: skip
    (tmp_path / "bad.npz").write_bytes(model_writers.qtable_npz_bytes(table))
    compiler = cheader.find_c_compiler()
    exe = None
    if compiler is not None:
        header = tmp_path / "bad.h"
        header.write_text(
            cheader.render_c_header(
                bin_edges_mm=table.bin_edges_mm,
                action_order=table.action_order,
                metadata=metadata,
            )
        )
        exe = cheader.compile_lookup(header, tmp_path, compiler)
    with load_policy(tmp_path / "bad.npz") as policy:
        report = parity.table_parity(
            art.q_table, art.bin_edges, policy, states, exe, "no compiler", shield=shield
        )
    assert not report["passed"] and report["shield_matches"] is True

    def wrong(s: np.ndarray) -> np.ndarray:
        """Where the perturbed orders' first allowed action differs from the trained one."""
        allowed = allowed_actions(s, shield)
        rows = state_index(s, art.bin_edges)
        return first_allowed(orders[rows], allowed) != shielded_greedy(art.q_table[rows], allowed)

    # Wherever the shield leaves only STOP both sides stop; where it allows all, all differ.
    s = states.all
    only_stop = allowed_actions(s, shield).sum(axis=1) == 1
    assert not wrong(s)[only_stop].any() and wrong(s)[allowed_actions(s, shield).all(1)].all()
    assert report["npz_mismatches"] == int(wrong(s).sum()) > 0
    sweep = np.repeat(np.arange(0, parity.MM_SWEEP_MAX + 1)[:, None], NUM_SENSORS, axis=1)
    at_mm = cheader.mm_to_metres(np.concatenate([metres_to_mm(s), sweep]))
    assert report["npz_mm_mismatches"] == int(wrong(at_mm).sum()) > 0
    if exe is not None:  # the C lookup applies the header's shield too
        assert report["c_mismatches"] == report["npz_mm_mismatches"]
        assert report["c_states"] == len(at_mm)


def test_table_parity_fails_when_the_files_shield_is_not_the_runs(runs, exported):
    art = load_run(runs["q-learning"])
    states = parity.parity_states("urban", 2000, seed=4)
    with load_policy(exported["q-learning"][0] / NPZ_FILE) as policy:
        ok = parity.table_parity(
            art.q_table, art.bin_edges, policy, states, None, shield=art.shield
        )
        assert ok["passed"] and ok["shield_matches"] is True
        for other in (None, stop_distances(0.25)):
            report = parity.table_parity(
                art.q_table, art.bin_edges, policy, states, None, shield=other
            )
            assert not report["passed"] and report["shield_matches"] is False
            assert report["loaded_shield_m"] == art.shield.tolist()
            assert report["shield_m"] == (stop_distances(0.0) if other is None else other).tolist()


def test_failed_parity_installs_nothing_and_keeps_the_previous_export(
    runs, exported, tmp_path, monkeypatch
):
    real = model_writers.onnx_model_bytes

    def perturbed(net, metadata):
        bad = copy.deepcopy(net)
        with torch.no_grad():
            bad.hidden.bias += 0.5
        return real(bad, metadata)

    dest = tmp_path / "out"
    shutil.copytree(exported["mlp-sarsa"][0], dest)  # a good export was there before
    good = {p.name: p.read_bytes() for p in dest.iterdir()}
    monkeypatch.setattr(model_writers, "onnx_model_bytes", perturbed)
    with pytest.raises(ModelFormatError, match="failed its parity check"):
        export.export_run(runs["mlp-sarsa"], dest, parity_count=2000)
    assert sorted(p.name for p in dest.iterdir()) == sorted([*good, FAILED_REPORT_FILE])
    assert all((dest / name).read_bytes() == data for name, data in good.items())
    failed = json.loads((dest / FAILED_REPORT_FILE).read_text())
    assert failed["passed"] is False and not failed["parity"]["passed"]
    fresh = tmp_path / "fresh"
    with pytest.raises(ModelFormatError, match="failed its parity check"):
        export.export_run(runs["mlp-sarsa"], fresh, parity_count=2000)
    assert [p.name for p in fresh.iterdir()] == [FAILED_REPORT_FILE]


def test_table_export_warns_when_most_rows_were_never_trained(runs, tmp_path):
    """20 episodes leave almost the whole table at its initial values: the user is told."""
    done = _ok(_cli("export", runs["q-learning"], "--out", tmp_path / "q", "--json",
                    "--parity-states", PARITY))  # fmt: skip
    report = json.loads(done.stdout)  # the warning goes to stderr, the JSON stays clean
    tied, rows = report["parity"]["rows_all_tied"], report["parity"]["table_rows"]
    assert tied / rows > 0.5
    assert f"warning: {tied:,} of {rows:,} table rows" in done.stderr
    assert "never trained" in done.stderr


def test_table_format_subset(runs, tmp_path):
    dest = tmp_path / "npz-only"
    export.export_run(runs["q-learning"], dest, formats=("npz",), parity_count=2000)
    assert sorted(p.name for p in dest.iterdir()) == [REPORT_FILE, NPZ_FILE]


def test_header_with_q_values_compiles_and_passes(runs, tmp_path):
    dest = tmp_path / "with-q"
    report = export.export_run(runs["q-learning"], dest, parity_count=2000, header_q_values=True)
    assert report["passed"]
    text = (dest / HEADER_FILE).read_text()
    assert "static const int16_t echodrive_qtable_q[" in text and "ECHODRIVE_QTABLE_Q_SCALE" in text


def test_header_q_values_for_mlp_run_is_refused(runs, tmp_path):
    with pytest.raises(ConfigError, match="need a header export"):
        export.export_run(runs["mlp-sarsa"], tmp_path / "o", header_q_values=True)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("stop_m", "drop"),
    [
        (0.25, ("shield_margin_m",)),  # trained with the older stop, before the shield
        (None, ("shield_margin_m", "safety_stop_m")),  # trained before either
    ],
)
def test_run_whose_config_predates_the_shield_exports_what_it_trained_with(
    runs, tmp_path, stop_m, drop
):
    run = tmp_path / "old-run"
    shutil.copytree(runs["q-learning"], run)
    config = json.loads((run / "config.json").read_text())
    for key in drop:
        del config["hyperparameters"][key]
    if stop_m is not None:
        config["hyperparameters"]["safety_stop_m"] = stop_m
    (run / "config.json").write_text(json.dumps(config))
    want_shield = stop_distances(stop_m or 0.0)
    assert np.array_equal(load_run(run).shield, want_shield)
    report = export.export_run(run, tmp_path / "out", parity_count=2000)
    assert report["passed"] and report["metadata"][SHIELD_KEY] == want_shield.tolist()
    art = load_run(run)
    states = parity.parity_states("urban", 2000, seed=5).all
    with load_policy(tmp_path / "out" / NPZ_FILE) as policy:
        greedy = art.q_table[state_index(states, art.bin_edges)].argmax(axis=1)
        assert np.array_equal(policy.shield, want_shield)
        # greedy, or STOP wherever a sensor within 60 degrees reads below the stop
        assert STOP_SENSORS == (1, 2, 3, 4, 5)
        fires = (states[:, list(STOP_SENSORS)] < (stop_m or 0.0)).any(axis=1)
        assert fires.any() == (stop_m is not None)
        assert np.array_equal(policy.act_batch(states), np.where(fires, int(Action.STOP), greedy))
    header = (tmp_path / "out" / HEADER_FILE).read_text()
    assert np.array_equal(_header_shield(header), cheader.shield_mm(report["metadata"]))
    stop_mm = 250 if stop_m is not None else 0
    assert (_header_shield(header)[[0, 2, 3]][:, list(STOP_SENSORS)] == stop_mm).all()
    assert not _header_shield(header)[:, [0, 6]].any()


def test_paper_preset_run_exports_no_shield(tmp_path):
    run = train_run(tmp_path / "paper-run", "q-learning", 5, "--preset", "paper")
    assert not load_run(run).shield.any()
    dest = tmp_path / "out"
    done = _ok(_cli("export", run, "--out", dest, "--parity-states", 4000))
    assert "safety shield: off; matches training: True" in done.stdout
    report = _report(dest)
    assert report["passed"] and report["metadata"][SHIELD_KEY] == [[0.0] * 7] * 4
    art = load_run(run)
    states = parity.parity_states("urban", 2000, seed=5).all
    with load_policy(dest / NPZ_FILE) as policy:
        assert not policy.shield.any()
        greedy = art.q_table[state_index(states, art.bin_edges)].argmax(axis=1)
        assert np.array_equal(policy.act_batch(states), greedy)
    assert not _header_shield((dest / HEADER_FILE).read_text()).any()
