"""Sweep: Ray Tune's speed-up over running the same trials one after another.

``echodrive bench sweep --json`` runs ``--trials`` identical small trials
(one config, one seed, ``num_samples`` copies) twice through the sweep's own
code path on one local Ray: one after another (``max_concurrent=1``), then
one per CPU; ``--rounds R`` alternates the two R times and keeps each one's
fastest. It prints one JSON object with both wall times and their ratio
(goal: at least ``GOAL_SPEEDUP`` on two cores); apart from them, Ray's
start-up and shut-down times and one warm-up trial run first (numba fills
its compile cache); beside them, the trials' own training and evaluation
times and the load average before and after (other work on the machine
drags the ratio down).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

GOAL_SPEEDUP = 1.8  # on two cores


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--algo", default="q-learning", help="learner of the trials")
    parser.add_argument("--iterations", type=int, default=6000, help="episodes per trial")
    parser.add_argument("--trials", type=int, default=4, help="identical trials per run")
    parser.add_argument(
        "--rounds", type=int, default=1, help="alternate both runs this often; the fastest counts"
    )
    parser.add_argument("--eval-seeds", default="10000-10003", help="held-out seeds per trial")
    parser.add_argument("--free-drive", action="store_true", help="add the continuing drives")
    parser.add_argument("--num-cpus", type=int, help="CPUs of the local Ray (default: all)")
    parser.add_argument("--out", type=Path, help="keep the trials' run folders here")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _timed_run(spec, settings) -> tuple[float, list[Any]]:
    from echodrive.errors import EchodriveError
    from echodrive.train.sweep.tuner import run_trials

    spec.out.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    outcomes = run_trials(spec, settings)
    wall = time.monotonic() - started
    failed = [o for o in outcomes if o.status != "ok"]
    if failed:
        raise EchodriveError(f"bench trial {failed[0].name} did not finish: {failed[0].error}")
    return wall, outcomes


def _cpu(outcomes: list[Any]) -> float:
    return sum(o.metrics["trial_cpu_s"] for o in outcomes)


def run(args: argparse.Namespace) -> int:
    import ray

    from echodrive.errors import ConfigError
    from echodrive.train.sweep.spec import build
    from echodrive.train.sweep.tuner import ray_session

    if args.trials < 2:
        raise ConfigError(f"--trials must be at least 2, got {args.trials}")
    if args.rounds < 1:
        raise ConfigError(f"--rounds must be at least 1, got {args.rounds}")
    root = args.out.resolve() if args.out else Path(tempfile.mkdtemp(prefix="echodrive-bench-"))
    raw = {
        "algo": (args.algo, "--algo"),
        "iterations": (args.iterations, "--iterations"),
        "num_samples": (args.trials, "--trials"),
        "eval_seeds": (args.eval_seeds, "--eval-seeds"),
        "free_drive": (args.free_drive, "--free-drive"),
        "out": (str(root / "sequential"), "--out"),
    }
    if args.num_cpus is not None:
        raw["num_cpus"] = (args.num_cpus, "--num-cpus")
    base, settings = build(raw)
    cpus = settings.num_cpus or os.cpu_count() or 1
    load_before = os.getloadavg()
    runs: dict[str, tuple[float, list[Any]]] = {}  # each mode's fastest round
    walls: dict[str, list[float]] = {"sequential": [], "parallel": []}
    try:
        with ray_session(settings) as ray_start_s:
            # One trial first, untimed in the ratio: numba compiles the kernels into
            # its disk cache (after any change to sim/), which later trials only load.
            warmup = dataclasses.replace(base, out=root / "warmup", num_samples=1)
            warmup_s = _timed_run(warmup, dataclasses.replace(settings, max_concurrent=1))[0]
            # Alternating rounds meet the same outside load; the fastest of each is
            # the one least slowed by other work on the machine.
            for r in range(args.rounds):
                for mode, limit in (("sequential", 1), ("parallel", None)):
                    spec = dataclasses.replace(base, out=root / f"{mode}-{r}")
                    run = _timed_run(spec, dataclasses.replace(settings, max_concurrent=limit))
                    walls[mode].append(run[0])
                    if mode not in runs or run[0] < runs[mode][0]:
                        runs[mode] = run
            stopping = time.monotonic()
        ray_shutdown_s = time.monotonic() - stopping
    finally:
        if args.out is None:
            shutil.rmtree(root, ignore_errors=True)
    seq_s, par_s = runs["sequential"][0], runs["parallel"][0]
    scores = {json.dumps([o.metrics.get(k) for k in ("f1", "tp", "fp", "fn", "km_driven")])
              for _, outcomes in runs.values() for o in outcomes}  # fmt: skip
    result = {
        "bench": "sweep",
        "algo": args.algo,
        "iterations": args.iterations,
        "trials": args.trials,
        "rounds": args.rounds,
        "eval_seeds": args.eval_seeds,
        "free_drive": args.free_drive,
        "cpus": cpus,
        "ray_version": ray.__version__,
        "ray_start_s": ray_start_s,
        "ray_shutdown_s": ray_shutdown_s,
        "warmup_trial_s": warmup_s,
        "sequential_wall_s": seq_s,
        "parallel_wall_s": par_s,
        "speedup": seq_s / par_s,
        "round_wall_s": walls,
        "goal_speedup": GOAL_SPEEDUP,
        "goal_met": seq_s / par_s >= GOAL_SPEEDUP,
        "trial_times_s": {
            mode: {
                "train": [o.metrics["train_wall_s"] for o in outcomes],
                "evaluate": [o.metrics["eval_wall_s"] for o in outcomes],
                "trial_wall": [o.metrics["trial_wall_s"] for o in outcomes],
                "trial_cpu": [o.metrics["trial_cpu_s"] for o in outcomes],
            }
            for mode, (_, outcomes) in runs.items()
        },
        # The trials' CPU time over wall time x the cores they could use (one at a
        # time: 1 core; in parallel: every core): 1.0 is a core each, never waiting.
        "cpu_share": {
            "sequential": _cpu(runs["sequential"][1]) / seq_s,
            "parallel": _cpu(runs["parallel"][1]) / (par_s * min(cpus, args.trials)),
        },
        "identical_trials": len(scores) == 1,
        "loadavg_before": list(load_before),
        "loadavg_after": list(os.getloadavg()),
        "run_folders": str(root) if args.out else None,
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(
            f"{args.trials} trials of {args.algo} x {args.iterations} episodes: one after another "
            f"{seq_s:.1f} s, {cpus} at a time {par_s:.1f} s, speed-up {seq_s / par_s:.2f}x "
            f"(goal {GOAL_SPEEDUP}x); Ray start-up {ray_start_s:.1f} s apart",
            file=sys.stdout,
        )
    return 0
