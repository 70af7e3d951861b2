"""Run whole episodes of a batch policy, one per seed, on the native vector env.

Environment ``i`` is seeded with ``seeds[i]``, so each episode is exactly the
one ``UrbanEnv().reset(seed=seeds[i])`` would give under the same policy.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from echodrive.sim.env import UrbanVectorEnv
from echodrive.sim.scenario import ScenarioConfig

BatchPolicy = Callable[[np.ndarray, np.random.Generator], np.ndarray]


@dataclass(frozen=True)
class EpisodeOutcomes:
    """Per-seed results: collision code (0 none, 1 obstacle, 2 border), steps, distance [m]."""

    seeds: np.ndarray
    collision: np.ndarray
    steps: np.ndarray
    distance_m: np.ndarray

    @property
    def crash_rate(self) -> float:
        return float(np.mean(self.collision != 0)) if len(self.seeds) else 0.0


def run_episodes(
    policy: BatchPolicy,
    seeds: Sequence[int],
    scenario: str | ScenarioConfig = "urban",
    *,
    max_steps: int | None = None,
    rng_seed: int = 0,
) -> EpisodeOutcomes:
    """One episode per seed until it crashes or reaches ``max_steps``."""
    seeds = np.asarray(list(seeds), dtype=np.int64)
    n = len(seeds)
    env = UrbanVectorEnv(n, scenario, max_steps=max_steps, autoreset_mode="next_step")
    obs, _ = env.reset(seed=[int(s) for s in seeds])
    rng = np.random.default_rng(rng_seed)
    done = np.zeros(n, dtype=bool)
    collision = np.zeros(n, dtype=np.int8)
    steps = np.zeros(n, dtype=np.int64)
    dist = np.zeros(n)
    while not done.all():
        obs, _r, term, trunc, info = env.step(policy(obs, rng))
        fin = (term | trunc) & ~done
        collision[fin] = info["collision_code"][fin]
        steps[fin] = info["episode_step"][fin]
        dist[fin] = info["distance_m"][fin]
        done |= fin
    return EpisodeOutcomes(seeds, collision, steps, dist)
