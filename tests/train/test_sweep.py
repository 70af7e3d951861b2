"""``echodrive sweep`` through the real CLI on a local two-CPU Ray, with tiny budgets.

One 4-trial sweep (2 learning rates x 2 seeds) is shared by the first tests;
the failing trial and the kill-and-resume tests run sweeps of their own. A
plain ``echodrive train`` and ``echodrive evaluate`` run first, in one
process each: they are what the first trial must equal, and they fill
numba's compile cache, so the sweep's workers load the simulator's kernels
instead of each compiling them at once on the same two cores.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from echodrive.testing.cli import cli_env, run_cli
from echodrive.testing.models import train_run
from echodrive.train.checkpoint import load_run

pytest.importorskip("ray.tune")
#: Limits against a hang, not speed goals: each sweep child has its own limit and is
#: ended with its Ray on any failure; the first test also waits for the module's
#: fixtures (numba may compile the simulator there, minutes on two busy cores).
pytestmark = pytest.mark.timeout(2400)
SWEEP_TIMEOUT_S = 1200

ITERATIONS = 20
EVAL_SEEDS = "10000-10003"
LOCAL_RAY = ("--num-cpus", "2")
TRIAL_FILES = {"config.json", "metrics.csv", "summary.json", "checkpoint.npz", "evaluation.json"}


def _descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc; the sweep's Ray and its workers)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(entry))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _is_ray_agent(pid: int) -> bool:
    try:
        return b"Agent" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


def _kill_sweep(proc: subprocess.Popen, timeout_s: float = 60) -> None:
    """SIGKILL the sweep's process; wait until its trial workers are gone.

    Ray's workers exit when their node goes away with the driver; Ray's
    dashboard and runtime-env agents outlive it, so they are ended here (they
    are this test's own processes).
    """
    tree = _descendants(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not any(_alive(p) and not _is_ray_agent(p) for p in tree):
            break
        time.sleep(0.2)
    for p in tree:
        if _alive(p):
            os.kill(p, signal.SIGKILL)


def _run_sweep(
    *args: str | Path, timeout_s: float = SWEEP_TIMEOUT_S
) -> subprocess.CompletedProcess:
    """``echodrive sweep ARGS`` as a child; on a timeout (ours or pytest's) its Ray goes too."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "echodrive", "sweep", *map(str, args)],
        env=cli_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=timeout_s)
    except BaseException:
        _kill_sweep(proc)
        proc.communicate()
        raise
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


def _sweep(out: Path, *args: str) -> subprocess.CompletedProcess:
    return _run_sweep(
        "--algo", "q-learning", "--eval-seeds", EVAL_SEEDS, "--out", out, *LOCAL_RAY, "--json",
        *args,
    )  # fmt: skip


def _rows(path: Path, drop: tuple[str, ...] = ()) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """``echodrive train`` (seed 0, the preset) and its ``echodrive evaluate --json``."""
    run = train_run(tmp_path_factory.mktemp("plain") / "run", "q-learning", ITERATIONS, seed=0)
    proc = run_cli("evaluate", run, "--seeds", EVAL_SEEDS, "--json")
    assert proc.returncode == 0, proc.stderr[-4000:]
    return run, json.loads(proc.stdout)


@pytest.fixture(scope="module")
def sweep4(tmp_path_factory, plain):
    root = tmp_path_factory.mktemp("sweep4")
    proc = _sweep(
        root / "sweep", "--iterations", str(ITERATIONS), "--seeds", "0,1",
        "--grid", "learning_rate=0.1,0.5",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    return root / "sweep", proc


def test_four_trials_make_four_run_folders_and_the_results(sweep4):
    out, proc = sweep4
    names = sorted(p.name for p in (out / "trials").iterdir())
    assert names == [
        "0000_learning_rate=0.1_seed=0",
        "0001_learning_rate=0.5_seed=0",
        "0002_learning_rate=0.1_seed=1",
        "0003_learning_rate=0.5_seed=1",
    ]
    for name in names:
        folder = out / "trials" / name
        assert {p.name for p in folder.iterdir()} >= TRIAL_FILES
        config = json.loads((folder / "config.json").read_text())
        assert config["seed"] == int(name[-1])
        assert config["hyperparameters"]["learning_rate"] == float(name.split("=")[1][:3])
        assert load_run(folder).iterations_done == ITERATIONS

    results = json.loads(proc.stdout)
    assert results == json.loads((out / "results.json").read_text())
    rows = results["trials"]
    assert [r["trial"] for r in rows] == names
    assert all(r["status"] == "ok" and r["error"] is None for r in rows)
    assert all(r["numba_threads"] == 1 for r in rows)  # one CPU per trial
    for r in rows:
        evaluation = json.loads((Path(r["run_dir"]) / "evaluation.json").read_text())
        assert r["f1"] == evaluation["f1"] and r["tp"] + r["fp"] + r["fn"] == 4
        assert r["f1_progress"] is not None and r["collision_free_km_median"] is not None
    assert [r["trial"] for r in _rows(out / "results.csv")] == names
    assert {"learning_rate", "f1", "collisions_per_km", "collision_free_km_median"} <= set(
        _rows(out / "results.csv")[0]
    )

    configs = {c["values"]["learning_rate"]: c for c in results["configs"]}
    assert set(configs) == {0.1, 0.5}
    for lr, group in configs.items():
        f1s = [r["f1"] for r in rows if r["learning_rate"] == lr]
        assert group["seeds"] == [0, 1] and group["failed"] == 0
        assert group["scores"]["f1"]["mean"] == pytest.approx(sum(f1s) / 2)
        assert group["scores"]["f1"]["min"] == min(f1s)

    best = results["best_trial"]
    assert best["f1"] == max(r["f1"] for r in rows)
    assert f"best trial: {best['trial']} " in proc.stderr and best["run_dir"] in proc.stderr
    assert "sweep: 4/4 done, 0 running, 0 failed" in proc.stderr
    png = out / "plots" / "learning_rate.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_trial_writes_the_metrics_of_plain_echodrive_train(sweep4, plain):
    out, _ = sweep4
    trial = out / "trials" / "0000_learning_rate=0.1_seed=0"  # the default learning rate
    run, evaluation = plain
    assert json.loads((trial / "config.json").read_text()) == json.loads(
        (run / "config.json").read_text()
    )
    wall = ("wall_s",)
    assert _rows(trial / "metrics.csv", wall) == _rows(run / "metrics.csv", wall)
    kept = json.loads((trial / "evaluation.json").read_text())
    differ = {k for k in set(kept) | set(evaluation) if kept.get(k) != evaluation.get(k)}
    assert differ == {"source", "wall_s"}  # the run folder's path and the time taken


def test_a_trial_scores_as_echodrive_evaluate_and_exports(sweep4, tmp_path):
    out, _ = sweep4
    trial = out / "trials" / "0001_learning_rate=0.5_seed=0"
    proc = run_cli("evaluate", trial, "--seeds", EVAL_SEEDS, "--json")
    assert proc.returncode == 0, proc.stderr
    kept = json.loads((trial / "evaluation.json").read_text())
    fresh = json.loads(proc.stdout)
    assert {k: v for k, v in kept.items() if k != "wall_s"} == {
        k: v for k, v in fresh.items() if k != "wall_s"
    }
    export = run_cli("export", trial, "--out", tmp_path / "model")
    assert export.returncode == 0, export.stderr
    assert (tmp_path / "model" / "qtable.npz").is_file()


def _overcommits_always() -> bool:
    try:
        return Path("/proc/sys/vm/overcommit_memory").read_text().strip() == "1"
    except OSError:
        return False


@pytest.mark.skipif(
    _overcommits_always(), reason="vm.overcommit_memory=1 would grant the 820 GiB table"
)
def test_a_failing_trial_is_reported_and_the_others_finish(tmp_path):
    # 30 edges make 31**7 table rows (820 GiB): valid, but no machine allocates it.
    edges = "/".join(f"{0.1 * i:.1f}" for i in range(1, 31))
    out = tmp_path / "sweep"
    proc = _sweep(out, "--iterations", "10", "--grid", f"bin_edges_m=0.3/0.8/1.6,{edges}")
    assert proc.returncode == 1, proc.stderr[-4000:]
    ok, failed = json.loads(proc.stdout)["trials"]
    assert ok["status"] == "ok" and ok["iterations_done"] == 10
    assert failed["status"] == "failed" and "Unable to allocate" in failed["error"]
    assert failed["error"].split(":")[0].endswith("MemoryError")
    assert "sweep: 1/2 done, 0 running, 1 failed" in proc.stderr
    assert f"failed: {failed['trial']}: {failed['error']}" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_killed_sweep_resumes_keeping_finished_trials(tmp_path):
    # Sampled values: a resumed sweep must draw the same trials to find their folders.
    out, iterations = tmp_path / "sweep", 2000
    args = ["--iterations", str(iterations), "--checkpoint-every", "200", "--max-concurrent", "1",
            "--sample", "learning_rate=uniform:0.05:0.5", "--num-samples", "2", "--no-free-drive"]  # fmt: skip
    cmd = [sys.executable, "-m", "echodrive", "sweep", "--algo", "q-learning", "--eval-seeds",
           EVAL_SEEDS, "--out", str(out), *LOCAL_RAY, *args]  # fmt: skip
    proc = subprocess.Popen(
        cmd, env=cli_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )

    def mid_run() -> tuple[Path, Path] | None:
        folders = sorted((out / "trials").glob("*")) if (out / "trials").is_dir() else []
        if len(folders) != 2 or not (folders[0] / "evaluation.json").exists():
            return None
        return (folders[0], folders[1]) if (folders[1] / "checkpoint.npz").exists() else None

    try:
        deadline = time.monotonic() + 300
        while (found := mid_run()) is None:
            assert proc.poll() is None, proc.communicate()[1][-4000:]
            assert time.monotonic() < deadline, "the sweep reached no mid-run state"
            time.sleep(0.05)
    finally:
        _kill_sweep(proc)
    proc.stderr.close()
    first, second = found

    kept = {p.name: p.read_bytes() for p in first.iterdir()}
    done_at_kill = load_run(second).iterations_done
    assert 0 < done_at_kill < iterations and not (second / "summary.json").exists()
    prefix = _rows(second / "metrics.csv")[:done_at_kill]

    proc = _run_sweep("--resume", "--out", out, *LOCAL_RAY, "--json")
    assert proc.returncode == 0, proc.stderr[-4000:]
    rows = {r["trial"]: r for r in json.loads(proc.stdout)["trials"]}
    assert sorted(rows) == [first.name, second.name]  # the same draws, the same folders
    assert {p.name: p.read_bytes() for p in first.iterdir()} == kept  # not retrained
    assert rows[first.name]["started_at_episode"] == iterations
    assert rows[second.name]["started_at_episode"] == done_at_kill  # from its checkpoint
    resumed = _rows(second / "metrics.csv")
    assert len(resumed) == iterations and resumed[:done_at_kill] == prefix
    assert all(r["status"] == "ok" for r in rows.values())


def test_an_unreachable_cluster_is_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "sweep"
    proc = run_cli(
        "sweep", "--algo", "sarsa", "--iterations", "5", "--out", out, "--address", "127.0.0.1:9"
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr[-4000:]
    assert "--address 127.0.0.1:9: no Ray cluster answers there" in proc.stderr
    assert not out.exists()
