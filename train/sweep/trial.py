"""One trial: an ordinary training run in its own run folder, scored on held-out seeds.

The trial builds the run's ``config.json`` from the learner's typed
hyperparameters exactly as ``echodrive train`` does (same preset, same
fields), trains it with the same :func:`~echodrive.train.loop.train_run`,
and scores its greedy policy with the same
:func:`~echodrive.train.evaluate.evaluate_policy` as ``echodrive evaluate``,
whose JSON it keeps as ``evaluation.json`` in the run folder. So a trial with
the same config and seed as a plain ``echodrive train`` run writes the same
``metrics.csv``, and ``echodrive export`` and ``--resume`` work on it.

The run folder is what a restarted trial continues from: a finished run (and
its evaluation) is reported as it is, an unfinished one resumes from its
checkpoint. Nothing here needs Ray except :func:`echodrive_trial`, the
function Ray Tune calls.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from echodrive.atomic import write_json_atomic
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.train.sweep.spec import SweepSpec

EVALUATION_FILE = "evaluation.json"
TRIALS_DIR = "trials"
#: Environment of every trial process: one CPU each, so N trials fill N cores.
ONE_CPU_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclass(frozen=True)
class TrialPlan:
    """What every trial of a sweep shares (plain types: Ray ships it to the workers)."""

    trials_dir: str
    algo: str
    scenario: str
    preset: str
    iterations: int  # [episodes]
    max_steps: int  # [steps] per training episode
    checkpoint_every: int  # [episodes]
    eval_seeds: tuple[int, ...]
    free_drive: bool

    @classmethod
    def of(cls, spec: SweepSpec) -> TrialPlan:
        return cls(
            str(spec.out / TRIALS_DIR),
            spec.algo,
            spec.scenario,
            spec.preset,
            spec.iterations,
            spec.max_steps,
            spec.checkpoint_every,
            spec.eval_seeds,
            spec.free_drive,
        )


def run_config(plan: TrialPlan, seed: int, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The ``config.json`` of this trial's run: the preset with ``overrides``, validated."""
    from echodrive.sim import get_scenario, scenario_hash
    from echodrive.train.checkpoint import make_config
    from echodrive.train.config import hyperparameters_to_json
    from echodrive.train.learners import learner_spec
    from echodrive.train.sweep.space import sweepable_fields, with_overrides

    learner = learner_spec(plan.algo)
    hp = with_overrides(
        learner.default_hyperparameters(plan.preset),
        sweepable_fields(learner.hyperparameters),
        overrides,
    )
    hp.validate()
    return make_config(
        algo=plan.algo,
        scenario=plan.scenario,
        scenario_hash=scenario_hash(get_scenario(plan.scenario)),
        seed=int(seed),
        iterations=plan.iterations,
        max_steps=plan.max_steps,
        preset=plan.preset,
        hyperparameters=hyperparameters_to_json(hp),
    )


def _open_run(run_dir: Path, config: dict[str, Any]) -> dict[str, Any]:
    """Create the run folder, or check the one there holds this very run; its config."""
    from echodrive.train.checkpoint import CONFIG_FILE, read_config

    path = run_dir / CONFIG_FILE
    if not path.exists():
        # A killed trial may leave only a hidden temporary file (atomic.py) behind.
        if run_dir.exists() and any(not p.name.startswith(".") for p in run_dir.iterdir()):
            raise ConfigError(f"{run_dir}: not empty and not a run folder; move it away")
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, config)
        return config
    existing = read_config(run_dir)
    differ = sorted(
        k for k in set(existing) | set(config)
        if k != "echodrive_version" and existing.get(k) != config.get(k)
    )  # fmt: skip
    if differ:
        verb = "differs" if len(differ) == 1 else "differ"
        raise ConfigError(
            f"{path}: holds another run ({', '.join(differ)} {verb} from this trial's); "
            "move it away or sweep into a new --out"
        )
    return existing


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFormatError(f"{path}: unreadable JSON ({exc})") from None
    return data if isinstance(data, dict) else None


def train_folder(run_dir: Path, plan: TrialPlan, config: dict[str, Any]) -> tuple[dict, int]:
    """Train the run to its budget (new, resumed or already done); (summary, episodes at start)."""
    from echodrive.train.checkpoint import SUMMARY_FILE, checkpoint_file, load_checkpoint
    from echodrive.train.loop import train_run

    config = _open_run(run_dir, config)
    has_checkpoint = (run_dir / checkpoint_file(plan.algo)).exists()
    started_at = load_checkpoint(run_dir, config).iterations_done if has_checkpoint else 0
    summary = _read_json(run_dir / SUMMARY_FILE)
    if has_checkpoint and summary and summary.get("complete") and started_at >= plan.iterations:
        return summary, started_at
    summary = train_run(
        run_dir,
        config,
        resume=has_checkpoint,
        checkpoint_every=plan.checkpoint_every,
        progress=False,
    )
    if not summary.get("complete"):
        raise ModelFormatError(
            f"{run_dir}: training stopped at {summary['iterations_done']} episodes"
        )
    return summary, started_at


def evaluate_folder(run_dir: Path, plan: TrialPlan) -> dict[str, Any]:
    """``echodrive evaluate RUN --seeds ... --json`` of the trained run, kept in the folder."""
    from echodrive.train.evaluate import evaluate_policy, policy_from_run

    path = run_dir / EVALUATION_FILE
    kept = _read_json(path)
    if (
        kept is not None
        and kept.get("seeds") == list(plan.eval_seeds)
        and kept.get("scenario") == plan.scenario
        and ("free_drive" in kept) == plan.free_drive
    ):
        return kept
    policy = policy_from_run(run_dir)
    result = evaluate_policy(
        policy, list(plan.eval_seeds), policy.scenario or plan.scenario, free_drive=plan.free_drive
    )
    write_json_atomic(path, result)
    return result


def scores(evaluation: Mapping[str, Any]) -> dict[str, Any]:
    """The sweep's scores (``spec.SCORES``) and counts from an evaluation's JSON."""
    free = evaluation.get("free_drive") or {}
    return {
        "f1": evaluation["f1"],
        "f1_progress": (evaluation.get("progress") or {}).get("f1"),
        "collisions_per_km": free.get("collisions_per_progress_km"),
        "collision_free_km_median": free.get("progress_km_median"),
        "tp": evaluation["tp"],
        "fp": evaluation["fp"],
        "fn": evaluation["fn"],
        "km_driven": evaluation["km_driven"],
    }


def run_trial_folder(
    run_dir: Path, plan: TrialPlan, seed: int, overrides: Mapping[str, Any]
) -> dict[str, Any]:
    """Train and score one trial in ``run_dir``; the metrics it reports."""
    wall0, cpu0 = time.monotonic(), time.process_time()
    summary, started_at = train_folder(run_dir, plan, run_config(plan, seed, overrides))
    evaluation = evaluate_folder(run_dir, plan)
    return {
        # This process's CPU time against the trial's wall time: below 1 means
        # the trial waited for a core (other trials or other work on the machine).
        "trial_wall_s": time.monotonic() - wall0,
        "trial_cpu_s": time.process_time() - cpu0,
        **scores(evaluation),
        "train_f1": summary.get("f1"),
        "train_f1_window": summary.get("f1_window"),
        "iterations_done": summary["iterations_done"],
        "started_at_episode": started_at,
        "train_wall_s": summary.get("wall_s"),
        "eval_wall_s": evaluation.get("wall_s"),
        "run_dir": str(run_dir),
        "host": socket.gethostname(),
    }


def _one_cpu() -> None:
    """Hold this process to one thread in numba and torch (a trial is one CPU)."""
    os.environ.update(ONE_CPU_ENV)  # read by numba and torch when they are imported
    for lib in ("numba", "torch"):
        module = sys.modules.get(lib)
        if module is not None:  # imported before the trial started: set it directly
            module.set_num_threads(1)


def echodrive_trial(config: dict[str, Any], plan: TrialPlan) -> None:
    """The function Ray Tune runs per trial: ``config`` is the seed and the swept values."""
    from ray import tune

    _one_cpu()
    name = tune.get_context().get_trial_name()
    seed = int(config["seed"])
    overrides = {k: v for k, v in config.items() if k != "seed"}
    metrics = run_trial_folder(Path(plan.trials_dir) / name, plan, seed, overrides)
    for lib in ("numba", "torch"):
        module = sys.modules.get(lib)
        metrics[f"{lib}_threads"] = module.get_num_threads() if module is not None else None
    tune.report(metrics)
