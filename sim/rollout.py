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
    Close it (or use it as a context manager) when done.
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
            num_envs, scenario, max_steps=max_steps, autoreset_mode="same_step"
        )
        reset_seed = seed if seed is None or isinstance(seed, (int, np.integer)) else list(seed)
        self.obs, _ = self.env.reset(seed=reset_seed)

    def step(self) -> VectorStep:
        """Act on the current observations and advance every environment once."""
        actions = np.asarray(self.policy(self.obs), dtype=np.int64)
        obs, reward, terminated, truncated, info = self.env.step(actions)
        self.obs = obs
        return VectorStep(obs, reward, terminated, truncated, info)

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
) -> EpisodeOutcomes:
    """One episode per seed until it crashes, reaches ``max_steps``, drives ``stop_at_m``
    [m] on the odometer, makes ``stop_at_progress_m`` [m] of progress or stalls: makes
    less than ``stall_m`` [m] of progress over the last ``stall_steps`` steps.

    An episode stopped at a cap or a stall records the collision of that step
    (usually none), its steps, its distance and its progress.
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
    t = 0
    with Rollout(policy, n, scenario, seed=seeds.tolist(), max_steps=max_steps) as rollout:
        while running.any():
            step = rollout.step()
            t += 1
            ended = step.done
            if stop_at_m is not None:
                ended = ended | (step.info["distance_m"] >= stop_at_m)
            if stop_at_progress_m is not None:
                ended = ended | (step.info["episode_progress_m"] >= stop_at_progress_m)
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
            running &= ~rows
    return EpisodeOutcomes(seeds, collision, steps, dist, progress, stalled)
