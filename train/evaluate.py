"""Greedy evaluation on held-out seeds: the paper's F1, F1 with progress, collision-free progress.

For each seed ``s`` two drives are made, both exactly as
``UrbanEnv(scenario, max_steps=...).reset(seed=s)`` would (the vector env
seeds row ``i`` with ``seeds[i]``, and the sim guarantees equal trajectories):

1. an episode of at most ``EVAL_MAX_STEPS`` steps, scored like a training
   iteration: the paper's TP/FP/FN and the progress reading's TP/FP/FN/NP
   (``metrics.py``; the HIL device emulator replays the same seeds);
2. a continuing drive until the first collision, ``FREE_DRIVE_CAP_M`` (20 km)
   of progress, ``FREE_DRIVE_MAX_STEPS`` or a stall (less than
   ``FREE_DRIVE_STALL_M`` of progress over the last ``FREE_DRIVE_STALL_STEPS``:
   the car has parked for good, or circles). Its progress is the
   "collision-free progress" (median over seeds), its odometer is reported
   beside it, and collisions per km of progress are the drives' collisions
   over their summed progress: each drive ends at its first collision, so
   that is the collision rate per km of progress driven. Km per incident
   counts stalls as well: summed progress over collisions plus stalls.

Progress is the distance along the lanes in their direction
(``sim/progress.py``): about 0 for a car that parks or circles, negative
against the lane. Training uses seeds from 1,000,000 upwards
(``loop.TRAIN_SEED_BASE``), so the default seeds 10000-10019 were never
trained on. Both drives are ``sim.rollout.run_episodes``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from echodrive.deploy.recovery import RecoveringPolicy
from echodrive.deploy.recovery_config import RecoveryConfig
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.sim.baselines import BatchPolicy

EVAL_MAX_STEPS = 1000  # [steps] per scored episode, as in training
FREE_DRIVE_CAP_M = 20_000.0  # [m] of progress: collision-free drives stop here
#: 20 km takes 72,000 steps of FORWARD along a lane (10/3.6 m/s * 0.1 s per
#: step); the cap allows twice that, so a drive making at least half of
#: FORWARD's progress (the progress reading's bar) can reach 20 km.
FREE_DRIVE_MAX_STEPS = 144_000  # [steps], 4 h of simulated driving
#: A free drive with less than this progress over the last FREE_DRIVE_STALL_STEPS
#: (5 simulated minutes: far longer than any wait for traffic) ends as a stall.
FREE_DRIVE_STALL_M = 1.0  # [m]
FREE_DRIVE_STALL_STEPS = 3_000  # [steps]
DEFAULT_SEEDS = "10000-10019"
BASELINES: tuple[str, ...] = ("rule", "random", "forward", "stop")


@dataclass(frozen=True)
class GreedyPolicy:
    """A batched greedy policy and where it came from.

    ``shield`` and ``recovery`` are what the recovery manoeuvres above the
    policy need (``deploy/recovery.py``): the policy's shield table and the
    recovery's settings for its car; None where the policy has none.
    """

    name: str  # algo, baseline name or exported model kind
    source: str  # run folder, model file or "baseline"
    scenario: str | None  # the scenario it was trained in, if known
    scenario_hash: str | None
    act_batch: BatchPolicy  # ranges (N, 7) [m] -> actions (N,) int
    shield: np.ndarray | None = None  # float32 (4, 7) [m]
    recovery: RecoveryConfig | None = None
    #: Whether ``act_batch`` applies ``shield`` itself (trained policies) or not (baselines).
    shielded: bool = True

    def driver(self, recovery: bool) -> BatchPolicy:
        """What drives an evaluation: the policy, or a fresh recovery above it.

        Under the recovery a policy that does not apply its shield itself is
        held to it: a move the shield does not allow becomes STOP.
        """
        if not recovery:
            return self.act_batch
        if self.shield is None or self.recovery is None:
            raise ConfigError(
                f"{self.source}: {self.name} has no recovery settings; evaluate it with "
                "--recovery off"
            )
        act = self.act_batch if self.shielded else _held_to(self.act_batch, self.shield)
        return RecoveringPolicy(act, self.shield, self.recovery)


def _held_to(act_batch: BatchPolicy, shield: np.ndarray) -> BatchPolicy:
    """``act_batch`` with every move ``shield`` does not allow replaced by STOP."""
    from echodrive.deploy.shield import allowed_actions
    from echodrive.layout import Action

    def act(ranges_m: np.ndarray) -> np.ndarray:
        actions = np.asarray(act_batch(ranges_m), dtype=np.int64)
        ok = allowed_actions(ranges_m, shield)[np.arange(len(actions)), actions]
        return np.where(ok, actions, int(Action.STOP))

    return act


def parse_seeds(text: str) -> list[int]:
    """``"A-B"`` (inclusive), ``"A,B,C"`` or ``"A"`` -> list of non-negative seeds."""
    try:
        seeds: list[int] = []
        for part in text.split(","):
            lo, sep, hi = part.strip().partition("-")
            a = int(lo)
            b = int(hi) if sep else a
            if b < a:
                raise ValueError
            seeds.extend(range(a, b + 1))
    except ValueError:
        raise ConfigError(f"--seeds {text!r}: expected A-B, A,B,C or A (non-negative)") from None
    if not seeds or min(seeds) < 0:
        raise ConfigError(f"--seeds {text!r}: expected at least one non-negative seed")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds {text!r}: seeds repeat")
    return seeds


def policy_from_run(run_dir: str | Path) -> GreedyPolicy:
    """The greedy policy of a training run folder (its latest checkpoint)."""
    from echodrive.train.checkpoint import load_run
    from echodrive.train.learners.base import run_recovery

    art = load_run(run_dir)
    act = art.learner.learner_class().greedy_policy(art.model)
    return GreedyPolicy(
        art.algo, str(run_dir), art.scenario, art.scenario_hash, act,
        art.shield, run_recovery(art.config),
    )  # fmt: skip


def policy_from_model_file(path: str | Path) -> GreedyPolicy:
    """An exported ``.onnx`` or ``.npz`` model, through the car's own loader."""
    try:
        from echodrive.deploy.policy import load_policy
    except ModuleNotFoundError as exc:
        raise ModelFormatError(f"{path}: cannot load exported models here ({exc})") from None
    policy = load_policy(path)
    meta = getattr(policy, "metadata", {}) or {}
    scenario = meta.get("scenario") if isinstance(meta, dict) else None
    scenario_hash = meta.get("scenario_hash") if isinstance(meta, dict) else None
    kind = str(getattr(policy, "kind", Path(path).suffix.lstrip(".")))
    algo = meta.get("algorithm") if isinstance(meta, dict) else None
    name = f"{algo} ({kind})" if algo else kind
    return GreedyPolicy(
        name, str(path), scenario, scenario_hash, policy.act_batch, policy.shield, policy.recovery
    )


def policy_from_baseline(name: str, seed: int = 0) -> GreedyPolicy:
    """One of the sim's scripted baselines (``rule``, ``random``, ``forward``, ``stop``).

    Each can drive with the recovery above it, behind the learners' default
    shield (``GreedyPolicy.driver``), which the recovery's trigger reads.
    """
    from echodrive.sim import DEFAULT_SCENARIO
    from echodrive.sim.baselines import make_policy
    from echodrive.train.learners.base import default_shield, recovery_for

    shield = default_shield(DEFAULT_SCENARIO)
    return GreedyPolicy(
        name, "baseline", None, None, make_policy(name, seed), shield,
        recovery_for(DEFAULT_SCENARIO), shielded=False,
    )  # fmt: skip


def resolve_policy(target: str | None, baseline: str | None) -> GreedyPolicy:
    """A run folder, an exported model file, or a baseline name."""
    if baseline is not None:
        if target is not None:
            raise ConfigError("give either a run folder/model file or --policy, not both")
        return policy_from_baseline(baseline)
    if target is None:
        raise ConfigError("give a run folder or model file, or --policy rule|random|forward|stop")
    path = Path(target)
    if path.is_dir():
        return policy_from_run(path)
    if path.suffix in (".onnx", ".npz") and path.is_file():
        return policy_from_model_file(path)
    if not path.exists():
        raise ModelFormatError(f"{path}: no such run folder or model file")
    raise ModelFormatError(f"{path}: not a run folder, .onnx or .npz model")


def _km(x: float) -> float:
    return float(x) / 1000.0


def evaluate_policy(
    policy: GreedyPolicy,
    seeds: list[int],
    scenario: str,
    *,
    free_drive: bool = True,
    recovery: bool = True,
) -> dict[str, Any]:
    """Score ``policy`` on ``seeds`` (see the module docstring); a JSON-ready dict.

    With ``recovery`` the recovery manoeuvres drive above the policy when it
    is stuck, in both drives, as they do on the car.
    """
    from echodrive.sim import get_scenario, scenario_hash
    from echodrive.sim.rollout import run_episodes
    from echodrive.train.metrics import f1_of, progress_outcome

    start = time.monotonic()
    cfg = get_scenario(scenario)
    forward_step_m = cfg.ego_speed_mps * cfg.control_period_s
    driver = policy.driver(recovery)
    scored = run_episodes(driver, seeds, scenario, max_steps=EVAL_MAX_STEPS)
    tp, fp, fn = scored.counts()
    with_progress = [
        progress_outcome(c, n, p, forward_step_m)
        for c, n, p in zip(scored.collision, scored.steps, scored.progress_m, strict=True)
    ]
    pcounts = [sum(1 for o in with_progress if o == k) for k in range(4)]
    result: dict[str, Any] = {
        "policy": policy.name,
        "source": policy.source,
        "scenario": scenario,
        "scenario_hash": scenario_hash(cfg),
        "trained_scenario_hash": policy.scenario_hash,
        "seeds": [int(s) for s in seeds],
        "max_steps": EVAL_MAX_STEPS,
        "recovery": _recovery_counts(driver) if recovery else None,
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "f1": scored.f1(),
        "progress": {"tp": pcounts[0], "np": pcounts[3], "f1": f1_of(pcounts)},
        "km_driven": _km(scored.distance_m.sum()),
        "progress_km": _km(scored.progress_m.sum()),
        "episodes": [
            {
                "seed": int(s),
                "outcome": o.name,
                "progress_outcome": po.name,
                "steps": int(n),
                "distance_m": float(d),
                "progress_m": float(p),
            }
            for s, o, po, n, d, p in zip(
                seeds,
                scored.outcomes,
                with_progress,
                scored.steps,
                scored.distance_m,
                scored.progress_m,
                strict=True,
            )
        ],
    }
    if free_drive:
        result["free_drive"] = free_drive_summary(policy, seeds, scenario, recovery=recovery)
    result["wall_s"] = time.monotonic() - start
    return result


def _recovery_counts(driver: Any) -> dict[str, int]:
    """The recovery's totals of a drive (nothing started if it never had to)."""
    rec = getattr(driver, "recovery", None)
    if rec is None:
        return {"started": 0, "spins": 0, "reverses": 0, "waits": 0, "steps_active": 0}
    return rec.counts()


def free_drive_summary(
    policy: GreedyPolicy, seeds: list[int], scenario: str, *, recovery: bool = True
) -> dict[str, Any]:
    """Continuing drives to the first collision, 20 km of progress, a stall or the step cap;
    with the census of why each ended (``census.py``)."""
    from echodrive.sim.rollout import run_episodes
    from echodrive.train.census import DriveCensus

    driver = policy.driver(recovery)
    census = DriveCensus(driver, policy.shield, len(seeds))
    drive = run_episodes(
        driver,
        seeds,
        scenario,
        max_steps=FREE_DRIVE_MAX_STEPS,
        stop_at_progress_m=FREE_DRIVE_CAP_M,
        stall_steps=FREE_DRIVE_STALL_STEPS,
        stall_m=FREE_DRIVE_STALL_M,
        observer=census,
    )
    collisions = int(np.count_nonzero(drive.collision))
    stalls = int(np.count_nonzero(drive.stalled))
    progress_km = _km(drive.progress_m.sum())
    odometer_km = _km(drive.distance_m.sum())
    ended = drive.ended_as
    incidents = collisions + stalls
    return {
        "progress_km_median": _km(np.median(drive.progress_m)),
        "odometer_km_median": _km(np.median(drive.distance_m)),
        "collisions": collisions,
        "progress_km": progress_km,
        "odometer_km": odometer_km,
        # None when the drives made no forward progress at all (a parked car).
        "collisions_per_progress_km": collisions / progress_km if progress_km > 0 else None,
        "collisions_per_odometer_km": collisions / odometer_km if odometer_km > 0 else None,
        "stalls": stalls,
        # None when no drive ended in a collision or a stall.
        "progress_km_per_incident": progress_km / incidents if incidents else None,
        "ended_as": dict(sorted(census.labels.items())),
        "recovery": _recovery_counts(driver) if recovery else None,
        "stall_steps": FREE_DRIVE_STALL_STEPS,
        "stall_m": FREE_DRIVE_STALL_M,
        "cap_progress_km": FREE_DRIVE_CAP_M / 1000.0,
        "max_steps": FREE_DRIVE_MAX_STEPS,
        "drives": [
            {"seed": int(s), "progress_m": float(p), "distance_m": float(d), "steps": int(n)}
            | {"ended": e}
            for s, p, d, n, e in zip(
                seeds, drive.progress_m, drive.distance_m, drive.steps, ended, strict=True
            )
        ],
    }
