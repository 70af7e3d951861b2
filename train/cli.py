"""``echodrive train`` and ``echodrive evaluate``.

Only argparse, the stdlib and the defaults (plain constants beside numpy) are
imported at module level; the learners, torch and the simulator load inside
the command functions.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path
from typing import Any

from echodrive.sim.scenario import DEFAULT_SCENARIO
from echodrive.train.config import DEFAULT_MAX_STEPS, PRESETS
from echodrive.train.evaluate import DEFAULT_SEEDS
from echodrive.train.learners import ALGOS
from echodrive.train.loop import DEFAULT_CHECKPOINT_EVERY


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``train`` and ``evaluate`` subcommands."""
    p = subparsers.add_parser(
        "train",
        help="train Q-learning, SARSA or MLP-SARSA",
        description="Train a policy in the simulated urban world and write a run folder "
        "to --out: config.json, metrics.csv, checkpoints and summary.json. Q-learning and "
        "SARSA learn a Q-table over binned sensor readings, MLP-SARSA a small neural "
        "network (the paper's method). One iteration is one episode. Ctrl-C saves a "
        "checkpoint and --resume continues it; `echodrive export RUN` turns the run into "
        "the car's model file.",
    )
    p.add_argument("--algo", choices=ALGOS, help="the learner (required for a new run)")
    p.add_argument("--iterations", type=int, help="episodes to train (paper: 17500)")
    p.add_argument("--seed", type=int, help="training seed (default 0)")
    p.add_argument("--out", required=True, type=Path, help="run folder to create (or resume)")
    p.add_argument("--preset", choices=PRESETS, help="hyperparameter preset")
    p.add_argument("--scenario", help=f"scenario name (default {DEFAULT_SCENARIO})")
    p.add_argument(
        "--max-steps", type=int, help=f"episode step limit (default {DEFAULT_MAX_STEPS})"
    )
    p.add_argument("--num-envs", type=int, help="parallel episodes (default per algorithm)")
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=DEFAULT_CHECKPOINT_EVERY,
        help="episodes between checkpoints",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_train)

    e = subparsers.add_parser(
        "evaluate",
        help="greedy evaluation on held-out seeds",
        description="Drive a policy greedily on held-out seeds that training never saw: "
        "a run folder, an exported policy.onnx or qtable.npz, or a baseline (--policy). "
        "Prints F1 with its TP/FP/FN counts and the distance driven; --json prints "
        "every figure.",
    )
    e.add_argument("target", nargs="?", help="run folder, or an exported .onnx/.npz model")
    e.add_argument("--policy", help="evaluate a baseline instead: rule, random, forward or stop")
    e.add_argument(
        "--seeds", type=_seeds_arg, default=DEFAULT_SEEDS, help="seeds A-B (inclusive) or A,B,C"
    )
    e.add_argument("--scenario", help=f"scenario (default: the run's, else {DEFAULT_SCENARIO})")
    e.add_argument("--no-free-drive", action="store_true", help="skip the 20 km drives")
    add_recovery_argument(e)
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.set_defaults(func=cmd_evaluate)


def _seeds_arg(text: str) -> str:
    """``--seeds`` as given, refused at parse time if a range runs backwards (``5-1``)."""
    for part in text.split(","):
        lo, sep, hi = (x.strip() for x in part.partition("-"))
        if sep and lo.isdigit() and hi.isdigit() and int(hi) < int(lo):
            raise argparse.ArgumentTypeError(
                f"the range {lo}-{hi} is backwards (first seed above the last): write {hi}-{lo}"
            )
    return text


def _new_config(args: argparse.Namespace) -> dict[str, Any]:
    """Validate the arguments of a new run and build its config (nothing is written)."""
    import dataclasses

    from echodrive.errors import ConfigError
    from echodrive.sim import get_scenario, scenario_hash
    from echodrive.train.checkpoint import make_config
    from echodrive.train.config import hyperparameters_to_json
    from echodrive.train.learners import learner_spec

    if args.algo is None:
        raise ConfigError(f"--algo is required for a new run ({', '.join(ALGOS)})")
    spec = learner_spec(args.algo)
    if args.iterations is None or args.iterations <= 0:
        raise ConfigError(f"--iterations must be a positive integer, got {args.iterations}")
    seed = 0 if args.seed is None else args.seed
    if seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed}")
    max_steps = DEFAULT_MAX_STEPS if args.max_steps is None else args.max_steps
    if max_steps <= 0:
        raise ConfigError(f"--max-steps must be positive, got {max_steps}")
    scenario = args.scenario or DEFAULT_SCENARIO
    scen_hash = scenario_hash(get_scenario(scenario))
    hp = spec.default_hyperparameters(args.preset or "default")
    if args.num_envs is not None:
        hp = dataclasses.replace(hp, num_envs=args.num_envs)
    hp.validate()
    return make_config(
        algo=args.algo,
        scenario=scenario,
        scenario_hash=scen_hash,
        seed=seed,
        iterations=args.iterations,
        max_steps=max_steps,
        preset=args.preset or "default",
        hyperparameters=hyperparameters_to_json(hp),
    )


def _resume_config(args: argparse.Namespace) -> tuple[dict[str, Any], bool]:
    """Read the run's config, check the arguments agree; returns (config, changed)."""
    from echodrive.errors import ConfigError, ModelFormatError
    from echodrive.sim import get_scenario, scenario_hash
    from echodrive.train.checkpoint import (
        CONFIG_FILE,
        checkpoint_file,
        load_checkpoint,
        read_config,
    )

    config = read_config(args.out)
    path = args.out / CONFIG_FILE
    for flag, key in (
        ("algo", "algo"),
        ("seed", "seed"),
        ("scenario", "scenario"),
        ("preset", "preset"),
        ("max_steps", "max_steps"),
    ):
        given = getattr(args, flag)
        if given is not None and given != config.get(key):
            raise ConfigError(
                f"--{flag.replace('_', '-')} {given!r} differs from {path}: "
                f"{key} = {config.get(key)!r}"
            )
    if args.num_envs is not None and args.num_envs != config["hyperparameters"]["num_envs"]:
        raise ConfigError(f"--num-envs differs from {path}")
    current = scenario_hash(get_scenario(config["scenario"]))
    if current != config["scenario_hash"]:
        raise ModelFormatError(
            f"{path}: scenario {config['scenario']!r} has changed since this run was started "
            f"(hash {config['scenario_hash'][:12]} vs now {current[:12]}); start a new run"
        )
    done = 0
    if (args.out / checkpoint_file(config["algo"])).exists():
        done = load_checkpoint(args.out, config).iterations_done
    # else: killed before its first checkpoint; train_run starts it afresh.
    changed = False
    if args.iterations is not None and args.iterations != config["iterations"]:
        if args.iterations < done:
            raise ConfigError(
                f"--iterations {args.iterations} is below the {done} already done in {args.out}"
            )
        config = {**config, "iterations": args.iterations}
        changed = True
    return config, changed


def cmd_train(args: argparse.Namespace) -> int:
    """Train a new run, or ``--resume`` one; Ctrl-C saves a checkpoint and exits 0."""
    from echodrive.atomic import write_json_atomic
    from echodrive.errors import ConfigError
    from echodrive.paths import output_dir
    from echodrive.train.checkpoint import CONFIG_FILE, checkpoint_file
    from echodrive.train.loop import train_run

    if args.checkpoint_every <= 0:
        raise ConfigError(f"--checkpoint-every must be positive, got {args.checkpoint_every}")
    out: Path = args.out
    if args.resume:
        config, changed = _resume_config(args)
    else:
        if out.is_dir() and any(out.iterdir()):
            raise ConfigError(
                f"{out}: already exists and is not empty; use --resume to "
                "continue it or choose a new --out"
            )
        config, changed = _new_config(args), True
    output_dir(out, "--out")  # created, or checked writable, before any training
    if changed:
        write_json_atomic(out / CONFIG_FILE, config)

    stop = {"flag": False}

    def on_sigint(signum: int, frame: Any) -> None:
        stop["flag"] = True

    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        summary = train_run(
            out,
            config,
            resume=args.resume and (out / checkpoint_file(config["algo"])).exists(),
            checkpoint_every=args.checkpoint_every,
            progress=not args.no_progress,
            should_stop=lambda: stop["flag"],
        )
    finally:
        signal.signal(signal.SIGINT, previous)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        state = "interrupted, resume with --resume" if summary["interrupted"] else "done"
        print(
            f"{summary['algo']}: {summary['iterations_done']}/{summary['iterations']} iterations "
            f"({state}), F1 {summary['f1']:.4f} (last {summary['window']}: "
            f"{summary['f1_window']:.4f}), TP {summary['tp']} FP {summary['fp']} "
            f"FN {summary['fn']}, {summary['wall_s']:.1f} s -> {out}"
        )
    return 0


def add_recovery_argument(parser: argparse.ArgumentParser) -> None:
    """``--recovery on|off``: whether the recovery manoeuvres drive above the policy."""
    parser.add_argument(
        "--recovery",
        choices=("on", "off"),
        default="on",
        help="the recovery manoeuvres above the policy, as on the car: turn on the spot or "
        "back up when stuck (default on; off drives with the policy and its shield alone)",
    )


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Evaluate a run, an exported model or a baseline on held-out seeds."""
    from echodrive.train.evaluate import evaluate_policy, parse_seeds, resolve_policy

    seeds = parse_seeds(args.seeds)
    policy = resolve_policy(args.target, args.policy)
    scenario = args.scenario or policy.scenario or DEFAULT_SCENARIO
    result = evaluate_policy(
        policy, seeds, scenario, free_drive=not args.no_free_drive, recovery=args.recovery == "on"
    )
    if policy.scenario_hash and policy.scenario_hash != result["scenario_hash"]:
        print(
            f"echodrive: warning: {policy.source} was trained on a different version of "
            f"scenario {scenario!r}",
            file=sys.stderr,
        )
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    line = (
        f"{result['policy']} on {len(seeds)} seeds ({args.seeds}): F1 {result['f1']:.4f} "
        f"(TP {result['tp']} FP {result['fp']} FN {result['fn']}), F1 with progress "
        f"{result['progress']['f1']:.4f} (NP {result['progress']['np']}), "
        f"{result['progress_km']:.2f} km of progress in {result['km_driven']:.2f} km driven"
    )
    free = result.get("free_drive")
    if free is not None:
        line += (
            f"; continuing drives: median collision-free progress "
            f"{free['progress_km_median']:.2f} km (odometer {free['odometer_km_median']:.2f} km)"
        )
        if free["collisions_per_progress_km"] is not None:
            line += f", {free['collisions_per_progress_km']:.3f} collisions per km of progress"
        line += f", {free['stalls']} stalls"
        if free["progress_km_per_incident"] is not None:
            line += f", {free['progress_km_per_incident']:.2f} km per collision or stall"
        line += "; ended as " + ", ".join(f"{k} {v}" for k, v in free["ended_as"].items())
        if free["recovery"] is not None:
            rec = free["recovery"]
            line += (
                f"; recovery: {rec['started']} started, {rec['spins']} spins, "
                f"{rec['reverses']} reverses, {rec['waits']} waits"
            )
    print(line)
    return 0
