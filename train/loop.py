"""The one training loop every learner shares: batched episodes, F1 bookkeeping, checkpoints.

One iteration is one finished episode (paper, Algorithm 1's outer loop), so
the loop runs ``num_envs`` episodes side by side on ``UrbanVectorEnv`` and
stops when ``iterations`` of them have finished, counting them in finishing
order (rows finishing in the same step in env order). Episodes still running
at a checkpoint are not counted; ``--resume`` starts fresh episodes, so a run
killed at any instant loses at most the episodes since its last checkpoint.

Training episodes use env seeds from ``TRAIN_SEED_BASE`` upwards, so
evaluation seeds below it (e.g. the default 10000-10019) are never trained on.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from echodrive.atomic import write_json_atomic
from echodrive.deploy.recovery import Recovery
from echodrive.deploy.shield import allowed_actions, shielded_explore
from echodrive.layout import Action
from echodrive.train.checkpoint import (
    CONFIG_FILE,
    METRICS_FILE,
    SUMMARY_FILE,
    checkpoint_header,
    load_checkpoint,
)
from echodrive.train.learners import learner_spec
from echodrive.train.learners.base import Learner, Transition, recovery_for, shield_for
from echodrive.train.learners.nstep import NStepReturns
from echodrive.train.metrics import Readings
from echodrive.train.metrics_csv import EpisodeRecord, append_metrics, truncate_metrics

TRAIN_SEED_BASE = 1_000_000
DEFAULT_CHECKPOINT_EVERY = 500  # [episodes]
WINDOW_NOTE = (
    "f1 is cumulative over all training episodes; the paper's Table 1 "
    "is not internally cumulative, so f1_window (last `window` episodes) is reported beside it"
)


def forward_step_m(scenario: str) -> float:
    """FORWARD's progress per step along a lane [m]: the progress reading's yardstick."""
    from echodrive.sim import get_scenario

    cfg = get_scenario(scenario)
    return cfg.ego_speed_mps * cfg.control_period_s


def train_reset_seed(seed: int, episodes_done: int) -> int:
    """Env seed of the first of ``num_envs`` episodes after ``episodes_done`` (>= 1,000,000)."""
    return TRAIN_SEED_BASE * (1 + seed) + episodes_done


class _Run:
    """Mutable bookkeeping of one training process (tracker, timers, pending rows)."""

    def __init__(self, readings: Readings, wall_s: float, env_steps: int) -> None:
        self.readings = readings
        self.wall_offset_s = wall_s
        self.started: float | None = None  # [s] monotonic start of the clock; None: stopped
        self.env_steps = env_steps
        self.pending: list[EpisodeRecord] = []
        self.loss_sum = 0.0
        self.loss_n = 0

    def start_clock(self) -> None:
        self.started = time.monotonic()

    def stop_clock(self) -> None:
        """Freeze ``wall_s()`` at its value now."""
        self.wall_offset_s, self.started = self.wall_s(), None

    def wall_s(self) -> float:
        running = 0.0 if self.started is None else time.monotonic() - self.started
        return self.wall_offset_s + running

    def state(self, rng: np.random.Generator) -> dict[str, Any]:
        return {
            "readings": self.readings.state_dict(),
            "rng": rng.bit_generator.state,
            "wall_s": self.wall_s(),
            "env_steps": self.env_steps,
        }


def _record_finished(
    run: _Run, rows: np.ndarray, info: dict, ep_return: np.ndarray, epsilon: float, budget: int
) -> int:
    """Count the episodes of ``rows`` that finished this step; returns how many were counted."""
    loss = run.loss_sum / run.loss_n if run.loss_n else None
    counted = 0
    r = run.readings
    for i in rows:
        if r.episodes >= budget:
            break
        steps, progress = int(info["step"][i]), float(info["episode_progress_m"][i])
        outcome, scored = r.record_episode(int(info["collision"][i]), steps, progress)
        tp, fp, fn = r.episode.counts
        run.pending.append(
            EpisodeRecord(
                episode=r.episodes,
                outcome=outcome,
                tp=tp,
                fp=fp,
                fn=fn,
                f1=r.episode.f1(),
                f1_window=r.episode.f1_window(),
                steps=steps,
                distance_m=float(info["distance_m"][i]),
                episode_return=float(ep_return[i]),
                epsilon=epsilon,
                loss=loss,
                progress_m=progress,
                progress_outcome=scored,
                np_count=r.progress.counts[3],
                f1_progress=r.progress.f1(),
                f1_progress_window=r.progress.f1_window(),
                frames=r.frame.frames,
                wall_s=run.wall_s(),
            )
        )
        counted += 1
    if counted and run.loss_n:
        run.loss_sum, run.loss_n = 0.0, 0
    return counted


def _save(run_dir: Path, config: dict, learner: Learner, run: _Run, rng) -> None:
    """Append pending metrics rows first, then atomically replace the checkpoint.

    That order keeps ``metrics.csv`` at least as long as the checkpoint says,
    so ``--resume`` only ever trims it.
    """
    append_metrics(run_dir / METRICS_FILE, run.pending)
    run.pending.clear()
    learner.save(run_dir, checkpoint_header(config, run.readings.episodes, run.state(rng)))


def summarize(config: dict, run: _Run, *, interrupted: bool) -> dict[str, Any]:
    """The ``summary.json`` object: Table 1's figures in every reading, totals and speed."""
    wall = run.wall_s()
    done = run.readings.episodes
    return {
        "algo": config["algo"],
        "scenario": config["scenario"],
        "scenario_hash": config["scenario_hash"],
        "seed": config["seed"],
        "iterations": config["iterations"],
        "iterations_done": done,
        "complete": done >= config["iterations"],
        "interrupted": interrupted,
        **run.readings.summary(),
        "env_steps": run.env_steps,
        "wall_s": wall,
        "episodes_per_s": done / wall if wall > 0 else 0.0,
        "env_steps_per_s": run.env_steps / wall if wall > 0 else 0.0,
        "note": WINDOW_NOTE,
    }


def _restore(run_dir: Path, config: dict, learner: Learner, rng: np.random.Generator) -> _Run:
    """Load the checkpoint into ``learner`` and ``rng``; trim metrics.csv to match it.

    Everything is validated before ``metrics.csv`` is touched, so a bad
    checkpoint leaves the run folder exactly as it was.
    """
    from echodrive.errors import ModelFormatError

    ckpt = load_checkpoint(run_dir, config)
    learner.load(ckpt)
    try:
        rng.bit_generator.state = ckpt.state["rng"]
        run = _Run(
            Readings.from_state_dict(ckpt.state["readings"]),
            float(ckpt.state["wall_s"]),
            int(ckpt.state["env_steps"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFormatError(f"{ckpt.path}: corrupt training state ({exc})") from None
    if run.readings.episodes != ckpt.iterations_done:
        raise ModelFormatError(f"{ckpt.path}: tracker and iterations_done disagree")
    truncate_metrics(run_dir / METRICS_FILE, run.readings.episodes)
    return run


class _Stepper:
    """Steps the vector env under the behaviour policy and feeds the learner.

    The behaviour policy is epsilon-greedy among the actions the safety shield
    (``shield``, ``deploy/shield.py``) allows, so the actions stored and
    learned from, ``a`` and SARSA's ``a'``, are ones the car could take.

    With ``recovery`` (``deploy/recovery.py``) the recovery manoeuvres drive
    above the behaviour policy, as on the car. A step they drove teaches the
    learner nothing of its own action (the car did something else); its
    reward still counts in the returns of the steps before it.
    """

    def __init__(
        self,
        env,
        learner: Learner,
        hp: Any,
        shield: np.ndarray,
        rng: np.random.Generator,
        run: _Run,
        reset_seed: int,
        recovery: Recovery | None = None,
    ) -> None:
        self.env, self.learner, self.hp, self.rng, self.run = env, learner, hp, rng, run
        self.shield = shield
        self.recovery = recovery
        obs, _ = env.reset(seed=reset_seed)
        self.feats = learner.features(obs)
        self.epsilon = hp.epsilon.value(run.readings.episodes)
        self.actions, allowed = self.behave(self.feats, obs)
        self.motions, self.own = self.drive(obs, allowed, self.actions)
        self.ep_return = np.zeros(hp.num_envs, dtype=np.float64)
        self.still = np.zeros(hp.num_envs, dtype=np.int64)  # consecutive STOP steps per env
        self.returns = NStepReturns(hp.n_step, hp.discount)

    def behave(self, feats: np.ndarray, ranges_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Epsilon-greedy actions in ``feats`` among those the shield allows on ``ranges_m``,
        and that ``(N, 4)`` mask."""
        allowed = allowed_actions(ranges_m, self.shield)
        greedy = self.learner.greedy(feats, allowed)
        return shielded_explore(greedy, allowed, self.epsilon, self.rng), allowed

    def drive(
        self, obs: np.ndarray, allowed: np.ndarray, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The motions the car makes of ``actions``, and which rows are the policy's own
        (None: all; without a recovery every action is made as chosen)."""
        if self.recovery is None:
            return actions, None
        motions = self.recovery.step(obs, allowed, actions)
        return motions, ~self.recovery.active

    def step(self, budget: int) -> int:
        """One vector step and one learner update; returns the episodes counted."""
        learner, run = self.learner, self.run
        obs, reward, terminated, truncated, info = self.env.step(self.motions)
        run.env_steps += self.hp.num_envs
        run.readings.record_step(info["collision"])
        done = terminated | truncated
        next_feats = learner.features(obs)
        # The readings each action led to (a finished episode's last ones): the
        # bootstrap state, not the reset one.
        boot_feats, boot_obs = next_feats, obs
        if done.any():
            boot_feats, boot_obs = next_feats.copy(), obs.copy()
            boot_obs[done] = info["final_obs"][done]
            boot_feats[done] = learner.features(boot_obs[done])
        next_actions, next_allowed = self.behave(boot_feats, boot_obs)
        self.still = np.where(self.actions == Action.STOP, self.still + 1, 0)
        blocked = (next_allowed.sum(axis=1) == 1) & ~terminated  # only STOP allowed there
        reward = self.hp.reward.shaped(reward, info["progress_m"], boot_obs, self.still, blocked)
        self.still[done] = 0
        self.ep_return += reward
        ready = self.returns.push(
            Transition(
                self.feats, self.actions, reward, boot_feats, next_actions, terminated, next_allowed
            ),
            done,
            self.own,
        )
        loss = None if ready is None else learner.update(ready)
        if loss is not None:
            run.loss_sum += loss
            run.loss_n += 1
        counted = 0
        if done.any():
            rows = np.flatnonzero(done)
            counted = _record_finished(run, rows, info, self.ep_return, self.epsilon, budget)
            self.ep_return[rows] = 0.0
            self.epsilon = self.hp.epsilon.value(run.readings.episodes)
            learner.schedule(run.readings.episodes, budget)
            # Fresh episodes start with an action chosen in their own first state.
            fresh, fresh_allowed = self.behave(next_feats[rows], obs[rows])
            next_actions[rows] = fresh
            next_allowed = next_allowed.copy()
            next_allowed[rows] = fresh_allowed
            if self.recovery is not None:
                self.recovery.reset(rows)
        self.motions, self.own = self.drive(obs, next_allowed, next_actions)
        self.feats, self.actions = next_feats, next_actions
        return counted


def train_run(
    run_dir: str | Path,
    config: dict[str, Any],
    *,
    resume: bool = False,
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY,
    progress: bool = True,
    should_stop: Callable[[], bool] = lambda: False,
) -> dict[str, Any]:
    """Train (or resume) the run in ``run_dir`` described by ``config``; returns the summary."""
    from tqdm import tqdm

    from echodrive.sim import UrbanVectorEnv

    run_dir = Path(run_dir)
    algo, seed, budget = config["algo"], int(config["seed"]), int(config["iterations"])
    spec = learner_spec(algo)
    hp = spec.hyperparameters_from_json(config["hyperparameters"], str(run_dir / CONFIG_FILE))
    rng = np.random.default_rng(seed)
    learner = spec.make(hp, rng, seed)
    if resume:
        run = _restore(run_dir, config, learner, rng)
    else:  # a new run, or one killed before its first checkpoint: no rows count yet
        truncate_metrics(run_dir / METRICS_FILE, 0)
        run = _Run(Readings(forward_step_m(config["scenario"])), 0.0, 0)
    if run.readings.episodes >= budget:  # resumed when complete: nothing to train, no time to add
        summary = summarize(config, run, interrupted=False)
        write_json_atomic(run_dir / SUMMARY_FILE, summary)
        return summary
    run.start_clock()
    env = UrbanVectorEnv(
        hp.num_envs,
        config["scenario"],
        max_steps=int(config["max_steps"]),
        autoreset_mode="same_step",
        manoeuvres=hp.recovery,
    )
    bar = tqdm(
        total=budget,
        initial=run.readings.episodes,
        unit="ep",
        desc=algo,
        file=sys.stderr,
        disable=not progress,
        mininterval=0.5,
        dynamic_ncols=True,
    )
    next_ckpt = (run.readings.episodes // checkpoint_every + 1) * checkpoint_every
    interrupted = False
    try:
        learner.schedule(run.readings.episodes, budget)
        shield = shield_for(hp, config["scenario"])
        recovery = Recovery(recovery_for(config["scenario"]), hp.num_envs) if hp.recovery else None
        stepper = _Stepper(
            env, learner, hp, shield, rng, run, train_reset_seed(seed, run.readings.episodes),
            recovery,
        )  # fmt: skip
        while run.readings.episodes < budget:
            if should_stop():
                interrupted = True
                break
            counted = stepper.step(budget)
            if not counted:
                continue
            bar.update(counted)
            bar.set_postfix(
                f1=f"{run.readings.episode.f1():.4f}",
                f1_progress=f"{run.readings.progress.f1():.4f}",
                refresh=False,
            )
            if next_ckpt <= run.readings.episodes < budget:
                _save(run_dir, config, learner, run, rng)
                next_ckpt = (run.readings.episodes // checkpoint_every + 1) * checkpoint_every
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
        env.close()
    run.stop_clock()  # the last checkpoint and summary.json report the same wall time
    _save(run_dir, config, learner, run, rng)
    summary = summarize(config, run, interrupted=interrupted)
    write_json_atomic(run_dir / SUMMARY_FILE, summary)
    return summary
