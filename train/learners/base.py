"""What every learner gives the shared training loop, and the batch it learns from.

A learner turns observations into features (a state index for the tables,
the raw ranges for the MLP), picks greedy actions from features, learns from
a batch of transitions, and owns its checkpoint: it writes the payload after
the run folder's common header, reads it back, and turns it into the greedy
policy that evaluation and export use. Exploration, episode bookkeeping and
checkpoint timing live in ``loop.py``, written once; the run folder's layout
lives in ``checkpoint.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from echodrive.layout import Action
from echodrive.train.learners import learner_spec

if TYPE_CHECKING:
    from echodrive.train.checkpoint import Checkpoint, TrainedModel
    from echodrive.train.learners import LearnerSpec


@dataclass(frozen=True)
class Transition:
    """One vector step of ``N`` parallel episodes: (s, a, r, s', a').

    ``next_features`` is the state the action led to (the final state for rows
    whose episode ended), ``next_actions`` the action the behaviour policy
    takes there: SARSA's ``a'``. ``terminated`` rows (crashes) do not
    bootstrap; truncated rows (step limit) do, since the limit is not a crash.
    """

    features: np.ndarray
    actions: np.ndarray  # (N,) int64
    rewards: np.ndarray  # (N,) float
    next_features: np.ndarray
    next_actions: np.ndarray  # (N,) int64
    terminated: np.ndarray  # (N,) bool


class Learner(Protocol):
    """The learner-specific part of training, and of reading a trained run."""

    spec: LearnerSpec  # its registry entry: algo, checkpoint file name, ...

    @classmethod
    def create(cls, spec: LearnerSpec, hp: Any, rng: np.random.Generator, seed: int) -> Learner:
        """A fresh learner for ``spec.algo``; ``rng`` and ``seed`` drive its own randomness."""
        ...

    def features(self, obs: np.ndarray) -> np.ndarray: ...

    def greedy(self, features: np.ndarray) -> np.ndarray: ...

    def update(self, t: Transition) -> float | None: ...

    def schedule(self, episodes_done: int, budget: int) -> None: ...

    def save(self, run_dir: Path, header: dict[str, Any]) -> Path:
        """Atomically write ``header`` and the learner's payload to its checkpoint file."""
        ...

    def load(self, ckpt: Checkpoint) -> None:
        """Restore everything ``save`` wrote (``--resume``)."""
        ...

    @classmethod
    def read_checkpoint(cls, path: Path) -> dict[str, Any]:
        """Header fields and payload of a checkpoint file; ModelFormatError names ``path``."""
        ...

    @classmethod
    def trained_model(cls, ckpt: Checkpoint, config: dict[str, Any]) -> TrainedModel:
        """The greedy model in ``ckpt``, checked against the run's ``config``."""
        ...

    @classmethod
    def greedy_policy(cls, model: TrainedModel) -> Callable[[np.ndarray], np.ndarray]:
        """Ranges ``(N, 7)`` [m] -> greedy actions ``(N,)`` after the model's safety stop, as
        the car would act."""
        ...


def run_safety_stop_m(config: dict[str, Any]) -> float:
    """The safety stop [m] a run was trained with: its hyperparameter, 0 if its config predates it."""
    hp = learner_spec(config["algo"]).hyperparameters_from_json(
        config["hyperparameters"], "config.json"
    )
    return hp.safety_stop_m


def epsilon_greedy(
    greedy_actions: np.ndarray, epsilon: float, rng: np.random.Generator
) -> np.ndarray:
    """Replace each greedy action by a uniformly random one with probability ``epsilon``."""
    actions = np.asarray(greedy_actions, dtype=np.int64).copy()
    if epsilon > 0.0:
        explore = rng.random(actions.shape[0]) < epsilon
        n = int(explore.sum())
        if n:
            actions[explore] = rng.integers(0, len(Action), size=n)
    return actions
