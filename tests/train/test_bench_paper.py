"""``echodrive bench paper`` on a tiny budget through the real CLI: every reading, every baseline."""

from __future__ import annotations

import json

import pytest

from echodrive.testing.cli import run_cli

ITERATIONS = 12


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> tuple[dict, str, object]:
    out = tmp_path_factory.mktemp("bench") / "paper"
    proc = run_cli(
        "bench", "paper", "--iterations", ITERATIONS, "--algos", "sarsa", "--out", out,
        "--seeds", "10000-10001", "--no-free-drive", "--json",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    assert json.loads((out / "bench.json").read_text()) == result
    return result, proc.stderr, out


def test_bench_scores_learners_and_baselines_in_every_reading(bench):
    result, _, _ = bench
    assert list(result["algorithms"]) == ["sarsa"]
    assert list(result["baselines"]) == ["stop", "random", "rule", "rule+recovery"]
    assert result["baselines"]["rule"]["eval"]["recovery"] is None
    assert result["baselines"]["rule+recovery"]["eval"]["recovery"] is not None
    assert result["algorithms"]["sarsa"]["eval"]["recovery"] is not None  # as on the car
    for entry in [*result["algorithms"].values(), *result["baselines"].values()]:
        # Table 1's TP + FP + FN (+ NP) is the iteration count in both per-episode readings.
        assert entry["tp"] + entry["fp"] + entry["fn"] == ITERATIONS
        p = entry["progress"]
        assert p["tp"] + p["fp"] + p["fn"] + p["np"] == ITERATIONS
        assert p["tp"] <= entry["tp"]
        # Per-frame: every env step is one iteration.
        f = entry["frame"]
        assert f["tp"] + f["fp"] + f["fn"] == f["frames"]
        assert entry["eval"]["seeds"] == [10000, 10001]


def test_what_each_reading_rewards_a_parked_car(bench):
    stop = bench[0]["baselines"]["stop"]
    assert stop["f1"] == 1.0  # every episode reaches the step limit uncrashed
    assert stop["frame"]["f1"] == 1.0  # no frame ever collides
    assert stop["progress"]["f1"] == 0.0  # it never drives: every episode is NP
    assert stop["progress"]["np"] == ITERATIONS
    assert stop["eval"]["progress"]["f1"] == 0.0


def test_bench_prints_both_tables_beside_the_paper(bench):
    result, stderr, _ = bench
    assert "Table 1" in stderr and "Table 3" in stderr
    assert "0.9690" in stderr  # the paper's SARSA F1 beside ours
    assert "sarsa_f1_progress_ge_0.969" in result["targets"]


def test_bench_refuses_bad_train_seeds_before_training(tmp_path):
    proc = run_cli("bench", "paper", "--train-seeds", "0,x", "--out", tmp_path / "p")
    assert proc.returncode == 2
    assert "--train-seeds" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "p").exists()


def test_reuse_evaluates_the_finished_runs_without_training_again(bench):
    result, _, out = bench
    before = (out / "sarsa" / "checkpoint.npz").stat().st_mtime_ns
    again = run_cli(
        "bench", "paper", "--iterations", ITERATIONS, "--algos", "sarsa", "--out", out,
        "--seeds", "10000-10001", "--no-free-drive", "--json", "--reuse",
    )  # fmt: skip
    assert again.returncode == 0, again.stderr[-3000:]
    again_result = json.loads(again.stdout)
    assert again_result["reused"] == [str(out / "sarsa")]
    assert not any(k.startswith("bench_wall") for k in again_result["targets"])  # not timed
    assert any(k.startswith("bench_wall") for k in result["targets"])
    reused = again_result["algorithms"]["sarsa"]
    first = result["algorithms"]["sarsa"]["eval"]
    assert {**reused["eval"], "wall_s": None} == {**first, "wall_s": None}
    assert (reused["tp"], reused["fp"], reused["fn"]) == (
        result["algorithms"]["sarsa"]["tp"], result["algorithms"]["sarsa"]["fp"],
        result["algorithms"]["sarsa"]["fn"],
    )  # fmt: skip
    assert (out / "sarsa" / "checkpoint.npz").stat().st_mtime_ns == before  # not trained again
    # A run of another budget is not the one asked for.
    other = run_cli("bench", "paper", "--iterations", 2 * ITERATIONS, "--algos", "sarsa",
                    "--out", out, "--no-free-drive", "--reuse")  # fmt: skip
    assert other.returncode == 2 and "summary.json" in other.stderr
    assert "Traceback" not in other.stderr
