"""``echodrive sweep``: seeds and hyperparameters on Ray Tune, on one machine or a cluster.

Only argparse and the stdlib load when the command is registered. The spec
is parsed and checked first (a bad ``--grid`` or ``--sample`` name or value
is a one-line error, exit 2, before Ray starts or anything is written); then
``DIR/sweep.json`` is written, Ray starts, the trials run and the results
go to ``DIR/results.csv``, ``DIR/results.json`` and ``DIR/plots/``. The exit
code is 0 when every trial finished, 1 when any failed or was interrupted.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``sweep`` subcommand."""
    p = subparsers.add_parser(
        "sweep",
        help="sweep seeds and hyperparameters on Ray Tune (one machine or a cluster)",
        description="Train one ordinary run folder per trial and score each on held-out "
        "seeds. Flags override the fields of a TOML spec; see docs/sweeps.md.",
    )
    p.add_argument("spec", nargs="?", type=Path, help="a TOML spec file (see --example)")
    p.add_argument("--example", action="store_true", help="print an example spec file and exit")
    p.add_argument("--algo", help="q-learning, sarsa or mlp-sarsa")
    p.add_argument("--scenario", help="scenario name (default urban)")
    p.add_argument("--preset", help="hyperparameters the trials start from (default, paper)")
    p.add_argument("--iterations", type=int, help="episodes per trial")
    p.add_argument("--max-steps", type=int, help="step limit of a training episode")
    p.add_argument("--seeds", help="training seeds, A-B or A,B,C (default 0)")
    p.add_argument(
        "--grid",
        nargs="+",
        action="extend",
        metavar="NAME=V1,V2",
        help="every value of a hyperparameter (bin edges as a/b/c)",
    )
    p.add_argument(
        "--sample",
        nargs="+",
        action="extend",
        metavar="NAME=KIND:A:B",
        help="draws: uniform, loguniform, randint, lograndint (inclusive) or choice:A:B:...",
    )
    p.add_argument("--num-samples", type=int, help="draws of the --sample distributions")
    p.add_argument("--sample-seed", type=int, help="seed of the draws (default 0)")
    p.add_argument("--eval-seeds", help="held-out evaluation seeds (default 10000-10019)")
    p.add_argument("--no-free-drive", action="store_true", help="skip the continuing drives")
    p.add_argument("--metric", help="score that ranks the trials (default f1)")
    p.add_argument("--checkpoint-every", type=int, help="episodes between a trial's checkpoints")
    p.add_argument("--out", type=Path, help="sweep folder DIR (trials/ holds the run folders)")
    p.add_argument("--max-concurrent", type=int, help="trials at once (default: one per CPU)")
    p.add_argument("--num-cpus", type=int, help="CPUs of the local Ray (default: all)")
    p.add_argument("--address", help="join a running Ray cluster (e.g. auto or HOST:6379)")
    p.add_argument("--retries", type=int, help="restarts of a crashed trial (default 0)")
    p.add_argument("--resume", action="store_true", help="continue the sweep in --out")
    p.add_argument("--json", action="store_true", help="print results.json to stdout")
    p.set_defaults(func=cmd_sweep)


#: argparse destination -> spec field, for flags that carry a value.
_FLAGS = ("algo", "scenario", "preset", "iterations", "max_steps", "seeds", "num_samples",
          "sample_seed", "eval_seeds", "metric", "checkpoint_every", "out", "max_concurrent",
          "num_cpus", "address", "retries")  # fmt: skip


def raw_from_args(args: argparse.Namespace) -> dict[str, tuple[Any, str]]:
    """The spec fields given as flags, each labelled by its flag."""
    from echodrive.errors import ConfigError

    raw: dict[str, tuple[Any, str]] = {}
    for key in _FLAGS:
        value = getattr(args, key)
        if value is not None:
            raw[key] = (value, f"--{key.replace('_', '-')}")
    if args.no_free_drive:
        raw["free_drive"] = (False, "--no-free-drive")
    for flag in ("grid", "sample"):
        items: dict[str, tuple[Any, str]] = {}
        for item in getattr(args, flag) or []:
            name, sep, value = item.partition("=")
            name = name.strip()
            if not sep or not name or not value:
                form = "NAME=V1,V2,..." if flag == "grid" else "NAME=KIND:A:B"
                raise ConfigError(f"--{flag} {item!r}: expected {form}")
            if name in items:
                raise ConfigError(f"--{flag} {name}: given twice")
            items[name] = (value.split(",") if flag == "grid" else value, f"--{flag} {item}")
        if items:
            raw[flag] = (items, f"--{flag}")
    return raw


def resolve(args: argparse.Namespace):
    """The checked spec and Ray settings, and whether an existing sweep is resumed."""
    from echodrive.errors import ConfigError
    from echodrive.train.sweep.spec import (
        SPEC_FILE,
        build,
        check_unchanged,
        merge,
        raw_from_json,
        raw_from_toml,
    )

    given = raw_from_toml(args.spec) if args.spec is not None else {}
    given = merge(given, raw_from_args(args))
    if not args.resume:
        spec, settings = build(given)
        if spec.out.exists() and (not spec.out.is_dir() or any(spec.out.iterdir())):
            raise ConfigError(
                f"{spec.out}: already exists and is not empty; use --resume to continue "
                "the sweep there or choose a new --out"
            )
        return spec, settings, False
    if "out" not in given:
        raise ConfigError("--resume needs --out DIR, the sweep to continue")
    path = Path(given["out"][0]).resolve() / SPEC_FILE
    if not path.is_file():
        raise ConfigError(f"{path}: missing; there is no sweep to resume in {path.parent}")
    saved_raw = {**raw_from_json(path), "out": given["out"]}
    saved, _ = build(saved_raw)
    spec, settings = build(merge(saved_raw, given))
    check_unchanged(saved, spec, path)
    return spec, settings, True


def _require_ray() -> None:
    import importlib.util

    from echodrive.errors import EchodriveError

    if importlib.util.find_spec("ray") is None:
        raise EchodriveError("echodrive sweep needs Ray Tune: pip install 'echodrive[sweep]'")


def cmd_sweep(args: argparse.Namespace) -> int:
    """Check the spec, run every trial on Ray Tune, write and print the results."""
    from echodrive.train.sweep.spec import EXAMPLE_TOML

    if args.example:
        sys.stdout.write(EXAMPLE_TOML)
        return 0
    spec, settings, resumed = resolve(args)
    _require_ray()

    from echodrive.atomic import write_json_atomic
    from echodrive.train.sweep.results import (
        RESULTS_JSON,
        config_groups,
        format_table,
        trial_rows,
        write_plots,
        write_results,
    )
    from echodrive.train.sweep.spec import SPEC_FILE
    from echodrive.train.sweep.tuner import ray_session, run_trials

    with ray_session(settings) as ray_start_s:
        if not resumed:  # written once Ray is up, so a cluster that cannot be joined leaves nothing
            spec.out.mkdir(parents=True, exist_ok=True)
            write_json_atomic(spec.out / SPEC_FILE, spec.to_json())
        print(f"sweep: {spec.num_trials} trials -> {spec.out}", file=sys.stderr)
        started = time.monotonic()
        outcomes = run_trials(spec, settings)
        sweep_wall_s = time.monotonic() - started
    rows = trial_rows(spec, outcomes)
    groups = config_groups(spec, rows)
    plots = write_plots(spec, rows)
    extra = {
        "out": str(spec.out),
        "resumed": resumed,
        "ray_start_s": ray_start_s,
        "sweep_wall_s": sweep_wall_s,
        "plots": [str(p) for p in plots],
    }
    write_results(spec, rows, groups, extra)
    print(format_table(spec, rows, groups), file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print((spec.out / RESULTS_JSON).read_text(encoding="utf-8"), end="")
    unfinished = [r for r in rows if r["status"] != "ok"]
    if unfinished:
        print(
            f"sweep: {len(unfinished)} of {len(rows)} trials did not finish; "
            f"fix the cause and run again with --resume --out {spec.out}",
            file=sys.stderr,
        )
    return 1 if unfinished else 0
