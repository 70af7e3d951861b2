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
    ONNX_FILE,
    REPORT_FILE,
    SAFETY_STOP_KEY,
)
from echodrive.deploy.policy import load_policy
from echodrive.deploy.safety_stop import DEFAULT_SAFETY_STOP_M, apply_safety_stop
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.layout import SENSOR_ANGLES_DEG
from echodrive.testing.cli import run_cli
from echodrive.testing.models import train_run
from echodrive.train import cheader, export, model_writers, parity
from echodrive.train.checkpoint import load_run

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
    assert props[SAFETY_STOP_KEY] == DEFAULT_SAFETY_STOP_M  # the run's default hyperparameter
    assert ONNX_FILE in stdout and "max |dQ|" in stdout
    assert "safety stop: STOP below 0.25 m ahead in the model (trained with 0.25 m)" in stdout


def test_onnx_round_trip_acts_like_torch(exported, runs):
    dest, _ = exported["mlp-sarsa"]
    net = load_run(runs["mlp-sarsa"]).q_network
    states = parity.parity_states("urban", 4000, seed=7).all
    with torch.no_grad():
        q_t = net(torch.from_numpy(states)).numpy()
    with load_policy(dest / ONNX_FILE) as policy:
        assert policy.kind == "onnx"
        np.testing.assert_allclose(policy.q_values_batch(states), q_t, rtol=0, atol=1e-3)
        top2 = np.sort(q_t, axis=1)[:, -2:]
        clear = top2[:, 1] - top2[:, 0] > 1e-3
        want = apply_safety_stop(states, q_t.argmax(axis=1), DEFAULT_SAFETY_STOP_M)
        assert np.array_equal(policy.act_batch(states)[clear], want[clear])
        stopped = want != q_t.argmax(axis=1)
        assert stopped.any()  # the rollout states include close calls the stop overrides
        assert all(policy.act(states[i]) == want[i] for i in np.flatnonzero(stopped & clear))


def test_onnx_report_has_passing_parity(exported):
    dest, _ = exported["mlp-sarsa"]
    report = _report(dest)
    p = report["parity"]
    assert report["passed"] and p["passed"] and p["states"] == PARITY
    assert p["rollout"]["states"] == p["uniform"]["states"] == PARITY // 2
    assert p["max_abs_dq"] <= p["max_abs_dq_limit"]
    assert p["greedy_mismatches_not_near_tie"] == 0 and p["single_sample_mismatches"] == 0
    assert p["action_mismatches_not_near_tie"] == 0 and p["safety_stop_matches"]
    assert p["safety_stop_m"] == p["loaded_safety_stop_m"] == DEFAULT_SAFETY_STOP_M
    assert p["exporter"] == "torch.onnx.export(dynamo=True)"
    assert report["files"][ONNX_FILE]["bytes"] == (dest / ONNX_FILE).stat().st_size


def test_onnx_parity_fails_when_a_weight_is_perturbed(exported, runs):
    dest, _ = exported["mlp-sarsa"]
    net = load_run(runs["mlp-sarsa"]).q_network
    states = parity.parity_states("urban", 2000, seed=3)
    with load_policy(dest / ONNX_FILE) as policy:
        assert parity.onnx_parity(policy, net, states, safety_stop_m=0.25)["passed"]
        assert not parity.onnx_parity(policy, net, states, safety_stop_m=0.0)["passed"]
        bad = copy.deepcopy(net)
        with torch.no_grad():
            bad.out.weight[0, 0] += 1e-3
        report = parity.onnx_parity(policy, bad, states, safety_stop_m=0.25)
    assert not report["passed"]
    assert report["max_abs_dq"] > report["max_abs_dq_limit"]


def test_table_export_round_trip(exported, runs):
    dest, stdout = exported["q-learning"]
    art = load_run(runs["q-learning"])
    with np.load(dest / NPZ_FILE, allow_pickle=False) as data:
        assert set(data.files) == set(NPZ_KEYS)
        assert data["bin_edges_m"].dtype == np.float32 and data["q_fixed"].dtype == np.int16
        assert data["greedy_action"].dtype == np.uint8
        assert np.array_equal(data["greedy_action"], art.q_table.argmax(axis=1))
        metadata = json.loads(str(data["metadata"]))
        assert metadata["algorithm"] == "q-learning"
        assert metadata[SAFETY_STOP_KEY] == DEFAULT_SAFETY_STOP_M
    states = parity.parity_states("urban", 4000, seed=5).all
    with load_policy(dest / NPZ_FILE) as policy:
        greedy = art.q_table[state_index(states, art.bin_edges)].argmax(axis=1)
        want = apply_safety_stop(states, greedy, DEFAULT_SAFETY_STOP_M)
        assert (want != greedy).any()
        assert np.array_equal(policy.act_batch(states), want)
        assert all(policy.act(states[i]) == want[i] for i in range(500))
    header = (dest / HEADER_FILE).read_text()
    assert "#define ECHODRIVE_QTABLE_NUM_STATES 16384u" in header
    assert "#define ECHODRIVE_SAFETY_STOP_MM 250\n" in header
    assert "static inline uint8_t echodrive_qtable_action(const uint16_t range_mm[7])" in header
    assert HEADER_FILE in stdout and "C lookup mismatches" in stdout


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
    states = parity.parity_states("urban", 2000, seed=4)
    metadata = export.run_metadata(art)
    good = model_writers.make_qtable(art.q_table, art.bin_edges, metadata)
    table = dataclasses.replace(good, greedy_action=(good.greedy_action + 1) % 4)  # all wrong
    (tmp_path / "bad.npz").write_bytes(model_writers.qtable_npz_bytes(table))
    compiler = cheader.find_c_compiler()
    exe = None
    if compiler is not None:
        header = tmp_path / "bad.h"
        header.write_text(
            cheader.render_c_header(
                bin_edges_mm=table.bin_edges_mm,
                greedy_action=table.greedy_action,
                metadata=metadata,
            )
        )
        exe = cheader.compile_lookup(header, tmp_path, compiler)
    with load_policy(tmp_path / "bad.npz") as policy:
        report = parity.table_parity(
            art.q_table, art.bin_edges, policy, states, exe, "no compiler", safety_stop_m=0.25
        )
    assert not report["passed"]
    # Wherever the safety stop fires both sides say STOP; everywhere else the npz is wrong.
    s = states.all
    stops = apply_safety_stop(s, np.zeros(len(s), np.int64), 0.25) == 1
    assert report["npz_mismatches"] == int((~stops).sum()) > 0
    if exe is not None:
        assert report["c_mismatches"] == report["c_states"]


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


# --- bad input through the real CLI: exit 2, one line, nothing written ----------------


def _fails_cleanly(done: subprocess.CompletedProcess, message: str, out: Path) -> None:
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    assert done.stderr.startswith("echodrive: error: ") and message in done.stderr
    assert not out.exists()


def test_header_request_for_mlp_run(runs, tmp_path):
    out = tmp_path / "o"
    done = _cli("export", runs["mlp-sarsa"], "--out", out, "--format", "header")
    _fails_cleanly(done, "a C header needs a tabular run", out)


def test_onnx_request_for_table_run(runs, tmp_path):
    out = tmp_path / "o"
    done = _cli("export", runs["q-learning"], "--out", out, "--format", "onnx")
    _fails_cleanly(done, "not onnx", out)


def test_missing_run_folder(tmp_path):
    out = tmp_path / "o"
    _fails_cleanly(_cli("export", tmp_path / "nope", "--out", out), "no such run folder", out)


def test_truncated_checkpoint(runs, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(runs["mlp-sarsa"], run)
    ckpt = run / "checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[:200])
    out = tmp_path / "o"
    _fails_cleanly(_cli("export", run, "--out", out), "checkpoint.pt", out)


def test_out_is_a_file(runs, tmp_path):
    out = tmp_path / "file"
    out.write_text("keep me")
    done = _cli("export", runs["q-learning"], "--out", out)
    assert done.returncode == 2 and f"--out {out}: {out} is a file, not a folder" in done.stderr
    assert out.read_text() == "keep me"


@pytest.mark.parametrize("kind", ["file-in-the-way", "unwritable-parent"])
def test_unwritable_out_exits_2_naming_the_path(runs, tmp_path, kind):
    notes = tmp_path / "notes.txt"
    notes.write_text("keep me")
    if kind == "file-in-the-way":
        out, reason = notes / "m", f"{notes} is a file, not a folder"
    else:
        out, reason = Path("/proc/echodrive-model"), "cannot create /proc/echodrive-model"
    done = _cli("export", runs["q-learning"], "--out", out)
    assert done.returncode == 2, done.stderr
    message = done.stderr.strip()
    assert "\n" not in message and "Traceback" not in message
    assert message.startswith(f"echodrive: error: --out {out}: ") and reason in message
    assert notes.read_text() == "keep me"


def test_run_whose_config_predates_the_safety_stop_exports_it_off(runs, tmp_path):
    run = tmp_path / "old-run"
    shutil.copytree(runs["q-learning"], run)
    config = json.loads((run / "config.json").read_text())
    del config["hyperparameters"]["safety_stop_m"]
    (run / "config.json").write_text(json.dumps(config))
    assert load_run(run).safety_stop_m == 0.0
    report = export.export_run(run, tmp_path / "out", parity_count=2000)
    assert report["passed"] and report["metadata"][SAFETY_STOP_KEY] == 0.0
    art = load_run(run)
    states = parity.parity_states("urban", 2000, seed=5).all
    with load_policy(tmp_path / "out" / NPZ_FILE) as policy:
        greedy = art.q_table[state_index(states, art.bin_edges)].argmax(axis=1)
        assert policy.safety_stop_m == 0.0
        assert np.array_equal(policy.act_batch(states), greedy)
    assert "#define ECHODRIVE_SAFETY_STOP_MM 0\n" in (tmp_path / "out" / HEADER_FILE).read_text()
