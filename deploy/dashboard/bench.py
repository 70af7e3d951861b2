"""``echodrive bench dashboard``: what an open live page costs the control loop.

The whole-loop benchmark (:mod:`echodrive.deploy.loopbench`: ``echodrive
run`` against ``echodrive emulate`` in lockstep over a pty) runs without the
page and with it served and one page watching, alternately, ``--repeats``
times each. Printed as JSON: each run's cycle latency p50/p99 and peak RSS,
the medians, the ratio of the p99s (the goal: within 10 %), the peak RSS with
the page (the goal: at most 150 MB) and the states per second the page got
(the goal: at least 10).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

from echodrive.errors import EchodriveError

P99_GOAL_RATIO = 1.10  # cycle latency p99 with a page / without
RSS_GOAL_MB = 150.0  # [MB] runtime peak RSS with a page
UPDATES_GOAL_HZ = 10.0  # [Hz] states a page receives


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, help="policy.onnx to drive with (default: build one)")
    parser.add_argument("--steps", type=int, default=5000, help="commands per run (default 5000)")
    parser.add_argument("--repeats", type=int, default=2, help="runs of each kind (default 2)")
    parser.add_argument("--json", action="store_true", help="compact JSON on one line")


KEYS = ("cycle_latency_us_p50", "cycle_latency_us_p99", "rss_mb", "hil_steps_per_s")


def run(args: argparse.Namespace) -> int:
    from echodrive.cli import install_hint, missing_for_extra
    from echodrive.deploy.bench import build_model
    from echodrive.deploy.dashboard.server import websockets_modules
    from echodrive.deploy.loopbench import run_loop_bench
    from echodrive.deploy.model_format import ModelKind

    websockets_modules()
    if args.steps < 100 or args.repeats < 1:
        raise EchodriveError("--steps must be >= 100 and --repeats >= 1")
    with tempfile.TemporaryDirectory(prefix="echodrive-bench-dashboard-") as tmp:
        model = args.model
        if model is None:
            if missing_for_extra("train"):
                raise EchodriveError(
                    f"give --model policy.onnx; building one needs {install_hint('train')}"
                )
            model = build_model(ModelKind.ONNX, Path(tmp))
        runs: dict[str, list[dict]] = {"without_page": [], "with_page": []}
        for _ in range(args.repeats):  # alternately, so a change in the machine's load hits both
            for kind in runs:
                figures = run_loop_bench(str(model), steps=args.steps, page=kind == "with_page")
                keep = (*KEYS, "page_updates_per_s") if kind == "with_page" else KEYS
                runs[kind].append({k: figures[k] for k in keep})
    median = {
        kind: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for kind, rs in runs.items()
    }
    ratio = (
        median["with_page"]["cycle_latency_us_p99"] / median["without_page"]["cycle_latency_us_p99"]
    )
    result = {
        "bench": "dashboard",
        "model": str(args.model) if args.model else "policy.onnx (built)",
        "steps": args.steps,
        "runs": runs,
        "median": median,
        "p99_ratio_with_page": round(ratio, 3),
        "p99_goal_ratio": P99_GOAL_RATIO,
        "rss_mb_with_page": max(r["rss_mb"] for r in runs["with_page"]),
        "rss_goal_mb": RSS_GOAL_MB,
        "page_updates_per_s": median["with_page"]["page_updates_per_s"],
        "page_updates_goal_hz": UPDATES_GOAL_HZ,
    }
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0
