"""Train all three learners with the paper's budget and compare with its Tables 1 and 3.

``echodrive bench paper --json --out runs/paper`` trains Q-learning, SARSA and
MLP-SARSA for 17,500 iterations each (through ``echodrive train``, one process
per learner), scores the ``stop``, ``random`` and ``rule`` baselines over as
many training-seed episodes in the same three readings (``metrics.py``),
evaluates every greedy policy on held-out seeds, writes PNG plots and prints
one JSON object. ``--train-seeds 0,1,2`` trains every learner once per seed
and adds the mean and spread of the headline figures. Tables go to stderr
with ``--json`` so stdout stays one JSON object. ``--reuse`` evaluates the
runs a stopped bench already finished under ``--out`` instead of training
them again.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from echodrive.sim.scenario import DEFAULT_SCENARIO
from echodrive.train.bench_report import RECOVERY_ROW
from echodrive.train.config import PAPER_ITERATIONS
from echodrive.train.evaluate import DEFAULT_SEEDS
from echodrive.train.learners import ALGOS, learner_spec

#: Episodes each baseline runs side by side while it is scored like a learner.
BASELINE_ENVS = 128
#: The baselines scored like learners, in table order.
BENCH_BASELINES: tuple[str, ...] = ("stop", "random", "rule")
#: The scripted baseline that drives with the recovery manoeuvres, as the learners do: the
#: hand-written policy a learned one must beat (``bench_report.TARGET_RECOVERY_FACTOR``).
RECOVERY_BASELINE = "rule"
#: Its row in the bench's baselines.
RECOVERY_BASELINE_ROW = RECOVERY_ROW
#: The world with a real HC-SR04's imperfections, where the learners are evaluated too.
SENSOR_SCENARIO = "urban-hcsr04"
#: Worker processes that score the baselines and evaluate each policy as soon as
#: its training ends, beside the trainings still running.
EVAL_WORKERS = 2
#: ``os.nice`` increment of those workers: the trainings, whose last one decides
#: the wall time, keep the CPU when both are busy.
EVAL_NICE = 10


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("runs/paper"), help="folder for runs")
    parser.add_argument(
        "--iterations", type=int, default=PAPER_ITERATIONS, help="episodes per learner"
    )
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument(
        "--train-seeds",
        help="comma-separated training seeds (e.g. 0,1,2): one run per learner and seed, "
        "with the mean and spread of the headline figures",
    )
    parser.add_argument("--seeds", default=DEFAULT_SEEDS, help="held-out evaluation seeds")
    parser.add_argument("--jobs", type=int, default=2, help="trainings run at once")
    parser.add_argument("--algos", default=",".join(ALGOS), help="comma-separated subset")
    parser.add_argument("--no-free-drive", action="store_true", help="skip the continuing drives")
    parser.add_argument(
        "--recovery",
        choices=("on", "off"),
        default="on",
        help="evaluate the learners with the recovery manoeuvres above them, as on the car "
        f"(default on; the {RECOVERY_BASELINE} baseline is evaluated both ways)",
    )
    parser.add_argument(
        "--sensor-scenario",
        default=SENSOR_SCENARIO,
        help=f"also evaluate every learner here (default {SENSOR_SCENARIO}; 'none' skips it)",
    )
    parser.add_argument(
        "--reuse",
        action="store_true",
        help="evaluate the runs already finished under --out instead of training them again "
        "(a bench that was stopped goes on where it was)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _train_seeds(args: argparse.Namespace) -> list[int]:
    from echodrive.errors import ConfigError

    if args.train_seeds is None:
        return [args.seed]
    try:
        seeds = [int(s) for s in args.train_seeds.split(",") if s.strip()]
    except ValueError:
        raise ConfigError(f"--train-seeds {args.train_seeds!r}: expected e.g. 0,1,2") from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise ConfigError(f"--train-seeds {args.train_seeds!r}: distinct non-negative seeds")
    return seeds


def run_name(algo: str, seed: int, seeds: list[int]) -> str:
    """The run folder of ``algo`` trained with ``seed``: ``algo``, or ``algo-seedN`` for several."""
    return algo if len(seeds) == 1 else f"{algo}-seed{seed}"


def _train_all(
    args: argparse.Namespace,
    jobs: list[tuple[str, int, Path]],
    on_trained: Callable[[Path], None] = lambda folder: None,
) -> dict[Path, dict]:
    """Run ``echodrive train`` per (algo, seed, folder), ``--jobs`` at a time; summaries by folder.

    ``on_trained(folder)`` is called as each training ends.
    """
    # The network learner (the slowest) first, so it is never left running alone at the end.
    pending = sorted(jobs, key=lambda j: learner_spec(j[0]).tabular)
    running: dict[Path, tuple[subprocess.Popen, float]] = {}
    summaries: dict[Path, dict[str, Any]] = {}
    try:
        while pending or running:
            while pending and len(running) < max(1, args.jobs):
                algo, seed, folder = pending.pop(0)
                cmd = [
                    sys.executable, "-m", "echodrive", "train", "--algo", algo,
                    "--iterations", str(args.iterations), "--seed", str(seed),
                    "--out", str(folder), "--no-progress", "--json",
                ]  # fmt: skip
                proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
                running[folder] = (proc, time.monotonic())
            for folder, (proc, started) in list(running.items()):
                if proc.poll() is None:
                    continue
                out = proc.stdout.read() if proc.stdout else ""
                del running[folder]
                if proc.returncode != 0:
                    from echodrive.errors import EchodriveError

                    raise EchodriveError(f"training {folder} failed (exit {proc.returncode})")
                summaries[folder] = {
                    **json.loads(out),
                    "process_wall_s": time.monotonic() - started,
                }
                on_trained(folder)
            time.sleep(0.2)
    finally:
        for proc, _ in running.values():
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    return summaries


def _finished_run(folder: Path, algo: str, seed: int, iterations: int) -> dict[str, Any]:
    """The summary of a run ``--reuse`` evaluates as it is; ConfigError unless it is the
    finished training of ``algo`` with ``seed`` for ``iterations`` episodes."""
    from echodrive.errors import ConfigError

    path = folder / "summary.json"
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not a finished run to reuse ({exc})") from None
    want = {"algo": algo, "seed": seed, "iterations": iterations, "complete": True}
    got = {k: summary.get(k) if isinstance(summary, dict) else None for k in want}
    if got != want:
        raise ConfigError(f"{path}: is {got}, the bench needs {want}; choose a new --out")
    return {**summary, "process_wall_s": summary.get("wall_s", 0.0), "reused": True}


def score_baseline(
    name: str, iterations: int, seed: int, scenario: str, recovery: bool = False
) -> dict[str, Any]:
    """Baseline ``name`` over ``iterations`` training-seed episodes, in every reading of a run;
    with ``recovery``, behind the default shield with the recovery manoeuvres above it."""
    from echodrive.sim.rollout import Rollout
    from echodrive.train.config import DEFAULT_MAX_STEPS
    from echodrive.train.evaluate import policy_from_baseline
    from echodrive.train.loop import forward_step_m, train_reset_seed
    from echodrive.train.metrics import Readings

    start = time.monotonic()
    readings = Readings(forward_step_m(scenario))
    policy = policy_from_baseline(name, seed).driver(recovery)
    reset_seed = train_reset_seed(seed, 0)
    with Rollout(
        policy, BASELINE_ENVS, scenario, seed=reset_seed, max_steps=DEFAULT_MAX_STEPS
    ) as rollout:
        while readings.episodes < iterations:
            step = rollout.step()
            info = step.info
            readings.record_step(info["collision"])
            for i in step.done.nonzero()[0]:
                if readings.episodes >= iterations:
                    break
                readings.record_episode(
                    int(info["collision"][i]),
                    int(info["step"][i]),
                    float(info["episode_progress_m"][i]),
                )
    return {
        **readings.summary(),
        "iterations": iterations,
        "num_envs": BASELINE_ENVS,
        "process_wall_s": time.monotonic() - start,
    }


def _entry(summary: dict[str, Any], evaluation: dict[str, Any], eval_s: float) -> dict[str, Any]:
    keys = (
        "seed", "f1_at", "tp_fp_fn_at", "tp", "fp", "fn", "f1", "f1_window", "iterations",
        "progress", "frame", "env_steps",
    )  # fmt: skip
    entry = {k: summary[k] for k in keys if k in summary}
    entry["train_wall_s"] = summary.get("process_wall_s", 0.0)
    entry["train_env_steps_per_s"] = summary.get("env_steps_per_s")
    entry["eval"] = evaluation
    entry["eval_wall_s"] = eval_s
    entry["wall_s"] = entry["train_wall_s"] + eval_s
    return entry


def _evaluate(
    target: str, baseline: bool, seeds: list[int], free_drive: bool, scenario: str, recovery: bool
) -> tuple[dict[str, Any], float]:
    """Evaluate the run folder ``target`` (or the baseline named so) in a worker process."""
    from echodrive.train.evaluate import evaluate_policy, policy_from_baseline, policy_from_run

    t0 = time.monotonic()
    policy = policy_from_baseline(target) if baseline else policy_from_run(target)
    ev = evaluate_policy(policy, seeds, scenario, free_drive=free_drive, recovery=recovery)
    return ev, time.monotonic() - t0


def _lower_priority() -> None:
    """Worker initialiser: run at ``EVAL_NICE`` (best effort; some sandboxes refuse it)."""
    with contextlib.suppress(OSError):
        os.nice(EVAL_NICE)


def run(args: argparse.Namespace) -> int:
    """Train, score the baselines, evaluate, plot and report (see the module docstring)."""
    import concurrent.futures
    import multiprocessing

    from echodrive.atomic import write_json_atomic
    from echodrive.errors import ConfigError
    from echodrive.sim import get_scenario, scenario_hash
    from echodrive.train.bench_report import closing_note, spread, tables, targets
    from echodrive.train.evaluate import parse_seeds
    from echodrive.train.loop import WINDOW_NOTE
    from echodrive.train.plots import write_plots

    start = time.monotonic()
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    if not algos or any(a not in ALGOS for a in algos):
        raise ConfigError(f"--algos {args.algos!r}: choose from {', '.join(ALGOS)}")
    if args.iterations <= 0:
        raise ConfigError(f"--iterations must be positive, got {args.iterations}")
    if args.sensor_scenario != "none":
        get_scenario(args.sensor_scenario)  # ConfigError naming the known scenarios
    seeds = parse_seeds(args.seeds)
    train_seeds = _train_seeds(args)
    jobs = [(a, s, args.out / run_name(a, s, train_seeds)) for s in train_seeds for a in algos]
    taken = [str(folder) for _, _, folder in jobs if folder.exists()]
    if taken and not args.reuse:
        raise ConfigError(f"{', '.join(taken)}: already exist; choose a new --out or --reuse")
    finished = {
        folder: _finished_run(folder, algo, seed, args.iterations)
        for algo, seed, folder in jobs
        if args.reuse and folder.exists()
    }
    args.out.mkdir(parents=True, exist_ok=True)

    free = not args.no_free_drive
    sensor = None if args.sensor_scenario == "none" else args.sensor_scenario
    scenarios = [DEFAULT_SCENARIO] + ([sensor] if sensor is not None else [])
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(
        EVAL_WORKERS, mp_context=ctx, initializer=_lower_priority
    ) as pool:
        scored = {
            name: pool.submit(
                score_baseline, name, args.iterations, train_seeds[0], DEFAULT_SCENARIO
            )
            for name in BENCH_BASELINES
        }
        scored[RECOVERY_BASELINE_ROW] = pool.submit(
            score_baseline, RECOVERY_BASELINE, args.iterations, train_seeds[0],
            DEFAULT_SCENARIO, True,
        )  # fmt: skip
        base_evals = {
            name: pool.submit(_evaluate, name, True, seeds, free, DEFAULT_SCENARIO, False)
            for name in BENCH_BASELINES
        }
        base_evals[RECOVERY_BASELINE_ROW] = pool.submit(
            _evaluate, RECOVERY_BASELINE, True, seeds, free, DEFAULT_SCENARIO, True
        )
        evals: dict[tuple[Path, str], concurrent.futures.Future] = {}
        recovery = args.recovery == "on"

        def on_trained(folder: Path) -> None:
            for scen in scenarios:
                evals[folder, scen] = pool.submit(
                    _evaluate, str(folder), False, seeds, free, scen, recovery
                )

        for folder in finished:
            on_trained(folder)
        pending = [job for job in jobs if job[2] not in finished]
        summaries = {**finished, **_train_all(args, pending, on_trained)}
        per_seed: dict[str, list[dict[str, Any]]] = {a: [] for a in algos}
        for algo, _seed, folder in jobs:
            ev, eval_s = evals[folder, DEFAULT_SCENARIO].result()
            entry = _entry(summaries[folder], ev, eval_s)
            if sensor is not None:
                entry["eval_sensor"], sensor_s = evals[folder, sensor].result()
                entry["eval_wall_s"] += sensor_s
                entry["wall_s"] += sensor_s
            per_seed[algo].append(entry)
        baselines = {}
        for name in BENCH_BASELINES:
            ev, eval_s = base_evals[name].result()
            baselines[name] = _entry(scored[name].result(), ev, eval_s)
        ev, eval_s = base_evals[RECOVERY_BASELINE_ROW].result()
        baselines[RECOVERY_BASELINE_ROW] = _entry(
            scored[RECOVERY_BASELINE_ROW].result(), ev, eval_s
        )
    result: dict[str, Any] = {
        "algorithms": {a: runs[0] for a, runs in per_seed.items()},
        "baselines": baselines,
    }
    if len(train_seeds) > 1:
        result["train_seeds"] = train_seeds
        result["per_seed"] = per_seed
        result["spread"] = {a: spread(runs) for a, runs in per_seed.items()}
    first = [folder for _, s, folder in jobs if s == train_seeds[0]]
    result["plots"] = [str(p) for p in write_plots(args.out, first)]
    result["scenario"] = DEFAULT_SCENARIO
    result["scenario_hash"] = scenario_hash(get_scenario(DEFAULT_SCENARIO))
    result["sensor_scenario"] = sensor
    result["iterations"] = args.iterations
    result["seeds"] = seeds
    result["recovery"] = args.recovery
    result["reused"] = sorted(str(folder) for folder in finished)
    result["note"] = WINDOW_NOTE
    result["wall_s"] = time.monotonic() - start
    result["load_average"] = [round(x, 2) for x in os.getloadavg()]
    result["targets"] = targets(result, per_seed)
    result["closing_note"] = closing_note(result)
    text = tables(result) + "\n\n" + result["closing_note"]
    print(text, file=sys.stderr if args.json else sys.stdout)
    write_json_atomic(args.out / "bench.json", result)
    if args.json:
        print(json.dumps(result, indent=2))
    return 0
