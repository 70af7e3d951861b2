"""The one episode driver: a batch policy driving ``UrbanVectorEnv``, step by step.

Every rollout of a fixed policy goes through :class:`Rollout`: evaluation
on held-out seeds, the benchmarks' baselines, the difficulty guard and the
exporter's parity states. Three ways to use it:

- :func:`run_episodes`: one episode per seed, results per seed. Environment
  ``i`` is seeded with ``seeds[i]``, so each episode is exactly the one
  ``UrbanEnv().reset(seed=seeds[i])`` would give under the same policy.
- :meth:`Rollout.episodes`: an endless stream of finished episodes in
  finishing order (rows finishing in the same step in env order), as
  training counts them.
- :meth:`Rollout.step` and :attr:`Rollout.obs`: the raw vector steps, e.g.
  to collect the observations a policy meets.

Episodes autoreset on the step that ends them (Gymnasium's same-step mode),
so a step's ``info`` always describes the episodes that just ended.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from echodrive.sim.baselines import BatchPolicy
from echodrive.sim.env import UrbanVectorEnv
from echodrive.sim.outcomes import Collision, Outcome, count_outcomes, f1_score, outcome_of
from echodrive.sim.scenario import DEFAULT_SCENARIO, ScenarioConfig

__all__ = ["BatchPolicy", "EpisodeOutcomes", "FinishedEpisode", "Rollout", "run_episodes"]


@dataclass(frozen=True)
class VectorStep:
    """What one ``UrbanVectorEnv.step`` returned (see ``sim/env.py`` for ``info``)."""

    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    info: dict[str, Any]

    @property
    def done(self) -> np.ndarray:
        """Rows whose episode ended this step."""
        return self.terminated | self.truncated


@dataclass(frozen=True)
class FinishedEpisode:
    """One finished episode of a :class:`Rollout`."""

    env: int  # row of the batch it ran in
    collision: Collision
    steps: int
    distance_m: float  # [m] odometer
    progress_m: float  # [m] along the lanes' direction (``sim/progress.py``)

    @property
    def outcome(self) -> Outcome:
        return outcome_of(self.collision)


class Rollout:
    """``num_envs`` environments of ``scenario`` driven by ``policy``, autoresetting.

    ``seed`` is what ``UrbanVectorEnv.reset`` takes: an int ``s`` seeds
    environment ``i`` with ``s + i``, a list gives every environment its own.
    A policy with state of its own (the recovery above a policy,
    ``deploy.recovery.RecoveringPolicy``) says so: ``manoeuvres = True`` if its
    actions include the manoeuvres, and ``reset(rows)`` is called with the
    rows whose episode ended. Close it (or use it as a context manager) when done.
    """

    def __init__(
        self,
        policy: BatchPolicy,
        num_envs: int,
        scenario: str | ScenarioConfig = DEFAULT_SCENARIO,
        *,
        seed: int | Sequence[int] | None,
        max_steps: int | None = None,
    ) -> None:
        self.policy = policy
        self.env = UrbanVectorEnv(
            num_envs,
            scenario,
            max_steps=max_steps,
            autoreset_mode="same_step",
            manoeuvres=getattr(policy, "manoeuvres", False),
        )
        self._reset_rows = getattr(policy, "reset", None)
        reset_seed = seed if seed is None or isinstance(seed, (int, np.integer)) else list(seed)
        self.obs, _ = self.env.reset(seed=reset_seed)

    def step(self) -> VectorStep:
        """Act on the current observations and advance every environment once."""
        actions = np.asarray(self.policy(self.obs), dtype=np.int64)
        obs, reward, terminated, truncated, info = self.env.step(actions)
        self.last_obs, self.last_actions, self.obs = self.obs, actions, obs
        step = VectorStep(obs, reward, terminated, truncated, info)
        if self._reset_rows is not None:
            done = step.done
            if done.any():
                self._reset_rows(np.flatnonzero(done))
        return step

    def episodes(self) -> Iterator[FinishedEpisode]:
        """Finished episodes, forever, in finishing order (same step: env order)."""
        while True:
            step = self.step()
            info = step.info
            for i in np.flatnonzero(step.done):
                yield FinishedEpisode(
                    int(i),
                    Collision(int(info["collision"][i])),
                    int(info["step"][i]),
                    float(info["distance_m"][i]),
                    float(info["episode_progress_m"][i]),
                )

    def close(self) -> None:
        self.env.close()

    def __enter__(self) -> Rollout:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class EpisodeOutcomes:
    """Per-seed results of :func:`run_episodes`."""

    seeds: np.ndarray
    collision: np.ndarray  # int8 Collision codes: 0 none, 1 obstacle, 2 border
    steps: np.ndarray
    distance_m: np.ndarray  # [m] odometer
    progress_m: np.ndarray  # [m] along the lanes' direction (``sim/progress.py``)
    stalled: np.ndarray  # bool: ended by ``stall_steps`` without ``stall_m`` of progress
    #: Why each episode ended, as an observer labelled it (None without one).
    ended_as: list[str] | None = None

    @property
    def crash_rate(self) -> float:
        return float(np.mean(self.collision != Collision.NONE)) if len(self.seeds) else 0.0

    @property
    def outcomes(self) -> list[Outcome]:
        return [outcome_of(c) for c in self.collision]

    def counts(self) -> tuple[int, int, int]:
        """``(tp, fp, fn)`` over the seeds."""
        return count_outcomes(self.outcomes)

    def f1(self) -> float:
        return f1_score(*self.counts())


def run_episodes(
    policy: BatchPolicy,
    seeds: Sequence[int],
    scenario: str | ScenarioConfig = DEFAULT_SCENARIO,
    *,
    max_steps: int | None = None,
    stop_at_m: float | None = None,
    stop_at_progress_m: float | None = None,
    stall_steps: int | None = None,
    stall_m: float = 1.0,
    observer: Any = None,
) -> EpisodeOutcomes:
    """One episode per seed until it crashes, reaches ``max_steps``, drives ``stop_at_m``
    [m] on the odometer, makes ``stop_at_progress_m`` [m] of progress or stalls: makes
    less than ``stall_m`` [m] of progress over the last ``stall_steps`` steps.

    An episode stopped at a cap or a stall records the collision of that step
    (usually none), its steps, its distance and its progress.

    An ``observer`` (``train.census.DriveCensus``) sees every step
    (``observe(readings, actions, odometers)``) and labels each episode as it
    ends (``label(world, row, collision, stalled, progress_capped, step_capped)``).
    """
    seeds = np.asarray(list(seeds), dtype=np.int64)
    n = len(seeds)
    collision = np.zeros(n, dtype=np.int8)
    steps = np.zeros(n, dtype=np.int64)
    dist = np.zeros(n)
    progress = np.zeros(n)
    stalled = np.zeros(n, dtype=bool)
    running = np.ones(n, dtype=bool)
    # Every running row has made t steps since its reset; progress_ago[t % stall_steps] holds
    # each row's progress stall_steps steps before step t.
    progress_ago = np.zeros((stall_steps or 0, n))
    labels: list[str] = [""] * n
    t = 0
    with Rollout(policy, n, scenario, seed=seeds.tolist(), max_steps=max_steps) as rollout:
        while running.any():
            step = rollout.step()
            t += 1
            if observer is not None:
                observer.observe(rollout.last_obs, rollout.last_actions, step.info["distance_m"])
            ended = step.done
            capped = np.zeros(n, dtype=bool)
            if stop_at_m is not None:
                ended = ended | (step.info["distance_m"] >= stop_at_m)
            if stop_at_progress_m is not None:
                capped = step.info["episode_progress_m"] >= stop_at_progress_m
                ended = ended | capped
            if stall_steps:
                now = step.info["episode_progress_m"]
                slot = progress_ago[t % stall_steps]
                stall = ~ended & (t >= stall_steps) & (now - slot < stall_m)
                stalled |= stall & running
                ended = ended | stall
                slot[:] = now
            rows = ended & running
            collision[rows] = step.info["collision"][rows]
            steps[rows] = step.info["step"][rows]
            dist[rows] = step.info["distance_m"][rows]
            progress[rows] = step.info["episode_progress_m"][rows]
            if observer is not None:
                for i in np.flatnonzero(rows).tolist():
                    labels[i] = observer.label(rollout.env.world, i, int(collision[i]),
                                               bool(stalled[i]), bool(capped[i]),
                                               bool(step.truncated[i]))  # fmt: skip
            running &= ~rows
    return EpisodeOutcomes(
        seeds, collision, steps, dist, progress, stalled, labels if observer is not None else None
    )
