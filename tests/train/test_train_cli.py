"""``echodrive train`` and ``evaluate`` through the real CLI (CleanRL-style tiny budgets)."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from echodrive.testing.cli import cli_env, run_cli
from echodrive.train.checkpoint import load_run
from echodrive.train.learners import learner_spec


def _episodes(run: Path) -> list[int]:
    with open(run / "metrics.csv", newline="") as f:
        return [int(r["episode"]) for r in csv.DictReader(f)]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.mark.parametrize("algo", ["q-learning", "sarsa", "mlp-sarsa"])
def test_tiny_run_of_each_algorithm(tiny_runs, tiny_iterations, algo):
    run = tiny_runs[algo]
    names = {p.name for p in run.iterdir()}
    assert {"config.json", "metrics.csv", "summary.json"} <= names
    assert ("checkpoint.pt" if algo == "mlp-sarsa" else "checkpoint.npz") in names
    assert learner_spec(algo).checkpoint_file in names
    assert not [n for n in names if n.endswith(".tmp")]
    assert _episodes(run) == list(range(1, tiny_iterations + 1))
    summary = json.loads((run / "summary.json").read_text())
    assert summary["iterations_done"] == tiny_iterations and summary["complete"]
    assert summary["tp"] + summary["fp"] + summary["fn"] == tiny_iterations
    progress = summary["progress"]
    assert progress["tp"] + progress["fp"] + progress["fn"] + progress["np"] == tiny_iterations
    assert (progress["fp"], progress["fn"]) == (summary["fp"], summary["fn"])
    assert summary["frame"]["frames"] == summary["env_steps"]
    assert load_run(run).iterations_done == tiny_iterations


def test_evaluate_a_run_as_json(tiny_runs):
    proc = run_cli(
        "evaluate", str(tiny_runs["sarsa"]), "--seeds", "10000-10002", "--no-free-drive", "--json"
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["seeds"] == [10000, 10001, 10002]
    assert result["tp"] + result["fp"] + result["fn"] == 3
    assert [e["seed"] for e in result["episodes"]] == [10000, 10001, 10002]


@pytest.mark.parametrize(("algo", "model"), [("mlp-sarsa", "policy.onnx"), ("sarsa", "qtable.npz")])
def test_evaluating_the_exported_model_equals_evaluating_the_run(tiny_runs, tmp_path, algo, model):
    export = run_cli("export", str(tiny_runs[algo]), "--out", str(tmp_path / "x"))
    assert export.returncode == 0, export.stderr
    results = []
    for target in (tiny_runs[algo], tmp_path / "x" / model):
        proc = run_cli(
            "evaluate", str(target), "--seeds", "10000-10003", "--no-free-drive", "--json"
        )
        assert proc.returncode == 0, proc.stderr
        results.append(json.loads(proc.stdout))
    assert results[0]["episodes"] == results[1]["episodes"]
    # The exported model is named by the algorithm its metadata records.
    assert results[1]["policy"].startswith(f"{algo} (")


def test_evaluate_baseline_with_free_drive_matches_single_env_episodes():
    import numpy as np

    from echodrive.sim import UrbanEnv
    from echodrive.sim.baselines import POLICIES

    proc = run_cli(
        "evaluate", "--policy", "forward", "--seeds", "10000-10003", "--recovery", "off", "--json"
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    rng = np.random.default_rng(0)
    for ep in result["episodes"]:
        env = UrbanEnv("urban", max_steps=1000)
        obs, _ = env.reset(seed=ep["seed"])
        steps, term, trunc = 0, False, False
        while not (term or trunc):
            a = int(POLICIES["forward"](obs[None], rng)[0])
            obs, _, term, trunc, info = env.step(a)
            steps += 1
        assert (steps, info["distance_m"]) == (ep["steps"], pytest.approx(ep["distance_m"]))
        assert info["episode_progress_m"] == pytest.approx(ep["progress_m"])
    free = result["free_drive"]
    assert free["progress_km_median"] < 1.0  # always-forward crashes soon
    assert {d["ended"] for d in free["drives"]} <= {"obstacle", "border"}
    assert free["collisions"] == 4
    assert free["collisions_per_progress_km"] == pytest.approx(4 / free["progress_km"])
    assert free["stalls"] == 0
    assert free["progress_km_per_incident"] == pytest.approx(free["progress_km"] / 4)


def test_a_parked_car_s_free_drives_end_as_stalls():
    from echodrive.train.evaluate import FREE_DRIVE_STALL_STEPS

    args = ("--policy", "stop", "--seeds", "10000-10002", "--recovery", "off")
    proc = run_cli("evaluate", *args, "--json")
    assert proc.returncode == 0, proc.stderr
    free = json.loads(proc.stdout)["free_drive"]
    # The census names why: it stood where the shield allowed moves.
    assert [d["ended"] for d in free["drives"]] == ["chosen_stop"] * 3
    assert free["ended_as"] == {"chosen_stop": 3}
    assert [d["steps"] for d in free["drives"]] == [FREE_DRIVE_STALL_STEPS] * 3
    assert free["stalls"] == 3 and free["collisions"] == 0
    assert free["progress_km_per_incident"] == 0.0
    assert (
        "3 stalls, 0.00 km per collision or stall; ended as chosen_stop 3"
        in run_cli("evaluate", *args).stdout
    )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--algo", "dqn", "--iterations", "5"], "invalid choice: 'dqn'"),
        (["--algo", "sarsa", "--iterations", "0"], "--iterations must be a positive"),
        (["--algo", "sarsa", "--iterations", "-3"], "--iterations must be a positive"),
    ],
)
def test_bad_training_arguments_exit_2_without_traceback(tmp_path, args, message):
    proc = run_cli("train", *args, "--out", str(tmp_path / "run"), "--no-progress")
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "run").exists()


def test_existing_run_folder_is_not_overwritten(tiny_runs):
    before = _snapshot(tiny_runs["sarsa"])
    proc = run_cli(
        "train",
        "--algo",
        "sarsa",
        "--iterations",
        "5",
        "--out",
        str(tiny_runs["sarsa"]),
        "--no-progress",
    )
    assert proc.returncode == 2 and "--resume" in proc.stderr
    assert _snapshot(tiny_runs["sarsa"]) == before


def test_resume_of_foreign_or_corrupt_folders_exits_2_and_touches_nothing(tiny_runs, tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("hello")
    proc = run_cli("train", "--resume", "--out", str(foreign), "--no-progress")
    assert proc.returncode == 2 and "config.json" in proc.stderr
    assert "Traceback" not in proc.stderr

    import shutil

    run = tmp_path / "corrupt"
    shutil.copytree(tiny_runs["mlp-sarsa"], run)
    (run / "checkpoint.pt").write_bytes(b"\x00garbage")
    before = _snapshot(run)
    proc = run_cli("train", "--resume", "--iterations", "40", "--out", str(run), "--no-progress")
    assert proc.returncode == 2 and "checkpoint.pt" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert _snapshot(run) == before

    proc = run_cli("train", "--resume", "--algo", "sarsa", "--out", str(tiny_runs["q-learning"]))
    assert proc.returncode == 2 and "differs" in proc.stderr


def _bad_out(kind: str, tmp_path: Path) -> tuple[Path, str]:
    """An --out that cannot be written and the reason the error must give."""
    notes = tmp_path / "notes.txt"
    notes.write_text("keep me\n")
    if kind == "file-in-the-way":
        return notes / "run", f"{notes} is a file, not a folder"
    if kind == "a-file":
        return notes, f"{notes} is a file, not a folder"
    return Path("/proc/echodrive-run"), "cannot create /proc/echodrive-run"


@pytest.mark.parametrize("kind", ["file-in-the-way", "a-file", "unwritable-parent"])
def test_unwritable_out_exits_2_naming_the_path(tmp_path, kind):
    out, reason = _bad_out(kind, tmp_path)
    proc = run_cli("train", "--algo", "sarsa", "--iterations", "5", "--out", out, "--no-progress")
    assert proc.returncode == 2, proc.stderr
    message = proc.stderr.strip()
    assert "\n" not in message and "Traceback" not in message
    assert message.startswith(f"echodrive: error: --out {out}: ") and reason in message
    assert (tmp_path / "notes.txt").read_text() == "keep me\n"


def test_resume_of_a_complete_run_adds_no_wall_time(tiny_runs, tiny_iterations, tmp_path):
    import shutil

    run = tmp_path / "complete"
    shutil.copytree(tiny_runs["q-learning"], run)
    before = json.loads((run / "summary.json").read_text())
    metrics = (run / "metrics.csv").read_bytes()
    assert before["complete"]
    for _ in range(2):
        proc = run_cli("train", "--resume", "--out", str(run), "--no-progress", "--json")
        assert proc.returncode == 0, proc.stderr
        assert json.loads(proc.stdout)["wall_s"] == before["wall_s"]
    assert json.loads((run / "summary.json").read_text()) == before
    assert (run / "metrics.csv").read_bytes() == metrics
    assert before["iterations_done"] == tiny_iterations


def _rows_without_wall_time(run: Path) -> list[dict[str, str]]:
    with open(run / "metrics.csv", newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


@pytest.mark.parametrize("algo", ["sarsa", "mlp-sarsa"])
def test_same_config_and_seed_give_the_same_metrics_csv(tiny_runs, tiny_iterations, tmp_path, algo):
    from echodrive.testing.models import train_run

    again = train_run(tmp_path / "again", algo, tiny_iterations)
    assert _rows_without_wall_time(again) == _rows_without_wall_time(tiny_runs[algo])
    other = train_run(tmp_path / "other", algo, tiny_iterations, seed=1)
    assert _rows_without_wall_time(other) != _rows_without_wall_time(tiny_runs[algo])


def test_resume_extends_a_run_with_a_continuing_metrics_csv(tiny_runs, tmp_path):
    import shutil

    run = tmp_path / "extend"
    shutil.copytree(tiny_runs["q-learning"], run)
    proc = run_cli("train", "--resume", "--iterations", "45", "--out", str(run), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert _episodes(run) == list(range(1, 46))
    summary = json.loads((run / "summary.json").read_text())
    assert summary["iterations_done"] == 45
    assert summary["tp"] + summary["fp"] + summary["fn"] == 45
    assert json.loads((run / "config.json").read_text())["iterations"] == 45


def test_resume_before_the_first_checkpoint_starts_afresh(tiny_runs, tiny_iterations, tmp_path):
    import shutil

    run = tmp_path / "early"
    run.mkdir()
    shutil.copy(tiny_runs["q-learning"] / "config.json", run / "config.json")
    (run / "metrics.csv").write_text((tiny_runs["q-learning"] / "metrics.csv").read_text()[:200])
    proc = run_cli("train", "--resume", "--out", str(run), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert _episodes(run) == list(range(1, tiny_iterations + 1))


@contextlib.contextmanager
def _training(out: Path) -> Iterator[subprocess.Popen]:
    """A long SARSA run checkpointing every 20 episodes; killed on the way out if still alive."""
    args = shlex.split(
        "train --algo sarsa --iterations 1000000 --checkpoint-every 20 --no-progress"
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "echodrive", *args, "--out", str(out)],
        env=cli_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


def _wait_for_checkpoint(proc: subprocess.Popen, out: Path, episodes: int, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        try:
            if load_run(out).iterations_done >= episodes:
                return
        except Exception:  # not written yet
            pass
        time.sleep(0.1)
    raise AssertionError(f"no checkpoint with {episodes} episodes within {timeout_s} s")


def test_sigkill_then_resume_loses_at_most_one_checkpoint_interval(tmp_path):
    out = tmp_path / "killed"
    with _training(out) as proc:
        _wait_for_checkpoint(proc, out, 40, 90)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    saved = load_run(out).iterations_done
    assert saved >= 40
    assert _episodes(out)[:saved] == list(range(1, saved + 1))
    target = saved + 30
    res = run_cli(
        "train",
        "--resume",
        "--iterations",
        str(target),
        "--out",
        str(out),
        "--no-progress",
        "--checkpoint-every",
        "20",
    )
    assert res.returncode == 0, res.stderr
    assert _episodes(out) == list(range(1, target + 1))
    assert json.loads((out / "summary.json").read_text())["iterations_done"] == target


def test_ctrl_c_saves_and_exits_0(tmp_path):
    out = tmp_path / "interrupted"
    with _training(out) as proc:
        _wait_for_checkpoint(proc, out, 20, 90)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    assert "interrupted" in stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and not summary["complete"]
    assert load_run(out).iterations_done == summary["iterations_done"]
    assert _episodes(out) == list(range(1, summary["iterations_done"] + 1))
    assert os.listdir(out) and not [n for n in os.listdir(out) if n.endswith(".tmp")]
