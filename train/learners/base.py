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

from echodrive.deploy.recovery_config import RecoveryConfig
from echodrive.deploy.shield import (
    DEFAULT_SHIELD_MARGIN_M,
    CarMotion,
    shield_distances,
    stop_distances,
)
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
    ``next_allowed`` are the actions the safety shield allows in the next
    state (Q-learning's max runs over them); None: all four.
    """

    features: np.ndarray
    actions: np.ndarray  # (N,) int64
    rewards: np.ndarray  # (N,) float
    next_features: np.ndarray
    next_actions: np.ndarray  # (N,) int64
    terminated: np.ndarray  # (N,) bool
    next_allowed: np.ndarray | None = None  # (N, 4) bool
    #: Each row's bootstrap discount: ``gamma ** m`` for an m-step return
    #: (``nstep.py``); None: the learner's discount, a one-step transition.
    discounts: np.ndarray | None = None  # (N,) float


class Learner(Protocol):
    """The learner-specific part of training, and of reading a trained run."""

    spec: LearnerSpec  # its registry entry: algo, checkpoint file name, ...

    @classmethod
    def create(cls, spec: LearnerSpec, hp: Any, rng: np.random.Generator, seed: int) -> Learner:
        """A fresh learner for ``spec.algo``; ``rng`` and ``seed`` drive its own randomness."""
        ...

    def features(self, obs: np.ndarray) -> np.ndarray: ...

    def greedy(self, features: np.ndarray, allowed: np.ndarray | None = None) -> np.ndarray:
        """Actions ``(N,)`` of highest Q among ``allowed`` ``(N, 4)`` (None: all), ties to the
        lowest id."""
        ...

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
        """Ranges ``(N, 7)`` [m] -> the model's greedy actions ``(N,)`` among those its safety
        shield allows, as the car would act."""
        ...


def shield_for(hp: Any, scenario: str) -> np.ndarray:
    """The safety shield ``(4, 7)`` [m] of hyperparameters ``hp`` on ``scenario``'s car.

    The geometric table of the car's body, speed, turn rate, control period
    and sensor cones when ``hp.shield_margin_m`` is set (with the blind gaps
    checked for the scenario's walkers if ``hp.shield_blind_gaps``, and the
    turns' rows at ``hp.shield_turn_margin_m`` if that is set), else the
    older single-distance stop (``hp.safety_stop_m``; 0: no shield, all zeros).
    """
    if hp.shield_margin_m is None:
        return stop_distances(hp.safety_stop_m)
    motion = car_motion(scenario, blind_gaps=hp.shield_blind_gaps)
    table = shield_distances(motion, hp.shield_margin_m)
    if hp.shield_turn_margin_m is not None:
        turns = shield_distances(motion, hp.shield_turn_margin_m)
        table[[Action.LEFT, Action.RIGHT]] = turns[[Action.LEFT, Action.RIGHT]]
    return table


def car_motion(scenario: str, *, blind_gaps: bool = False) -> CarMotion:
    """What the shield knows of ``scenario``'s car (``deploy/shield.py``)."""
    from echodrive.sim import get_scenario

    cfg = get_scenario(scenario)
    return CarMotion(
        radius_m=cfg.ego_radius_m,
        speed_mps=cfg.ego_speed_mps,
        turn_rate_radps=cfg.turn_rate_radps,
        period_s=cfg.control_period_s,
        beam_width_deg=cfg.beam_width_deg,
        rays_per_sensor=cfg.rays_per_sensor,
        obstacle_radius_m=cfg.orange_radius_m if blind_gaps else None,
    )


def default_shield(scenario: str) -> np.ndarray:
    """The learners' default shield on ``scenario``'s car: the geometric table at the
    default margin (what a scripted baseline drives behind when the recovery is on)."""
    return shield_distances(car_motion(scenario), DEFAULT_SHIELD_MARGIN_M)


def recovery_for(scenario: str, hp: Any = None) -> RecoveryConfig:
    """The recovery's settings for ``scenario``'s car (``deploy/recovery.py``): the
    defaults, with hyperparameters ``hp``'s ``recovery_idle_s`` if given.

    The car's disc, control period and cones are the scenario's; the spin's
    turn rate and the reverse's speed are its drive model's (``echodrive.drive``).
    """
    from echodrive.drive import DriveModel
    from echodrive.layout import DEFAULT_MOTION_DUTY_PERMILLE, Motion
    from echodrive.sim import get_scenario

    cfg = get_scenario(scenario)
    drive = DriveModel.for_car(cfg.ego_speed_mps, cfg.turn_rate_radps)
    _, spin = drive.twist(*DEFAULT_MOTION_DUTY_PERMILLE[Motion.SPIN_LEFT])
    back, _ = drive.twist(*DEFAULT_MOTION_DUTY_PERMILLE[Motion.REVERSE])
    config = RecoveryConfig(
        radius_m=cfg.ego_radius_m,
        period_s=cfg.control_period_s,
        spin_rate_radps=abs(spin),
        reverse_speed_mps=abs(back),
        beam_width_deg=cfg.beam_width_deg,
    )
    return config if hp is None else config.overridden(idle_s=hp.recovery_idle_s)


def run_recovery(config: dict[str, Any]) -> RecoveryConfig:
    """The recovery's settings of a run (from its ``config.json``), as it trained with them
    or would have: what its exported model carries."""
    hp = learner_spec(config["algo"]).hyperparameters_from_json(
        config["hyperparameters"], "config.json"
    )
    return recovery_for(config["scenario"], hp)


def run_shield(config: dict[str, Any]) -> np.ndarray:
    """The safety shield ``(4, 7)`` [m] a run was trained with (from its ``config.json``)."""
    hp = learner_spec(config["algo"]).hyperparameters_from_json(
        config["hyperparameters"], "config.json"
    )
    return shield_for(hp, config["scenario"])
