"""simulator speed and the difficulty guard: crash rates of trivial and rule policies."""

from __future__ import annotations

import argparse
import json
import statistics
import time

from echodrive.sim.scenario import DEFAULT_SCENARIO

#: Scenarios ``bench sim`` reports by default: the fair world and its stress test.
BENCH_SCENARIOS: tuple[str, ...] = (DEFAULT_SCENARIO, "urban-hostile")
BASELINES: tuple[str, ...] = ("random", "forward", "rule", "stop")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print only the JSON object")
    p.add_argument("--num-envs", type=int, default=1024, help="batch size (default 1024)")
    p.add_argument(
        "--episodes", type=int, default=500, help="episodes per crash rate (default 500)"
    )
    p.add_argument("--repeats", type=int, default=5, help="timing repeats; the median is reported")
    p.add_argument(
        "--scenario",
        action="append",
        help="scenario to time and score; repeat for several (default: "
        + " and ".join(BENCH_SCENARIOS)
        + "; speed is timed in the first)",
    )


def _single_steps_per_s(scenario: str, steps: int) -> float:
    import numpy as np

    from echodrive.sim import UrbanEnv

    env = UrbanEnv(scenario)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 4, size=steps).tolist()
    env.step(0)
    t0 = time.perf_counter()
    for a in actions:
        _o, _r, term, trunc, _i = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def _batched_steps_per_s(scenario: str, n: int, steps: int) -> float:
    import numpy as np

    from echodrive.sim import UrbanVectorEnv

    env = UrbanVectorEnv(n, scenario, autoreset_mode="same_step")
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 4, size=(steps, n))
    env.step(actions[0])
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    return n * steps / (time.perf_counter() - t0)


def _baselines(cfg, episodes: int) -> dict:
    """Crash rates, crash kinds, median steps and progress of each baseline in ``cfg``."""
    import numpy as np

    from echodrive.sim.baselines import make_policy
    from echodrive.sim.outcomes import Collision
    from echodrive.sim.rollout import run_episodes

    out: dict = {}
    seeds = range(1_000_000, 1_000_000 + episodes)  # never used in training
    for name in BASELINES:
        r = run_episodes(make_policy(name), seeds, cfg)
        out[f"{name}_crash_rate"] = round(r.crash_rate, 4)
        out[f"{name}_obstacle_crashes"] = int((r.collision == Collision.OBSTACLE).sum())
        out[f"{name}_border_crashes"] = int((r.collision == Collision.BORDER).sum())
        out[f"{name}_median_steps"] = float(statistics.median(r.steps.tolist()))
        out[f"{name}_median_progress_m"] = round(float(np.median(r.progress_m)), 2)
    # Trivial driving crashes; in a fair world a parked car is never hit.
    out["difficulty_guard_ok"] = bool(
        out["random_crash_rate"] >= 0.9 and out["forward_crash_rate"] >= 0.9
    )
    if cfg.traffic_model == "idm":
        out["fairness_guard_ok"] = out["stop_crash_rate"] == 0.0
    return out


def run(args: argparse.Namespace) -> int:
    from echodrive.errors import ConfigError
    from echodrive.sim import get_scenario

    if args.num_envs < 1 or args.episodes < 1 or args.repeats < 1:
        raise ConfigError("--num-envs, --episodes and --repeats must be >= 1")
    cfgs = [get_scenario(name) for name in (args.scenario or BENCH_SCENARIOS)]
    timed = cfgs[0].name
    single = [_single_steps_per_s(timed, 20_000) for _ in range(args.repeats)]
    batched = [_batched_steps_per_s(timed, args.num_envs, 200) for _ in range(args.repeats)]
    result = {
        "timed_scenario": timed,
        "traffic_model": cfgs[0].traffic_model,
        "single_env_steps_per_s": round(statistics.median(single)),
        "batched_env_steps_per_s": round(statistics.median(batched)),
        "num_envs": args.num_envs,
        "timing_repeats": args.repeats,
        "episodes_per_rate": args.episodes,
        "max_steps": cfgs[0].max_steps,
        "scenarios": {cfg.name: _baselines(cfg, args.episodes) for cfg in cfgs},
    }
    if not args.json:
        for key, value in result.items():
            if key != "scenarios":
                print(f"{key:>28}: {value}")
        for name, figures in result["scenarios"].items():
            print(f"--- {name}")
            for key, value in figures.items():
                print(f"{key:>28}: {value}")
    print(json.dumps(result))
    return 0
