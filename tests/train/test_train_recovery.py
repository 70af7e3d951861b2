"""Training with the recovery manoeuvres above the behaviour policy, as the car drives."""

from __future__ import annotations

import dataclasses

import numpy as np

from echodrive.deploy.recovery import Recovery
from echodrive.layout import Action, Motion
from echodrive.train.config import EpsilonSchedule, TabularHyperparameters
from echodrive.train.learners import learner_spec
from echodrive.train.learners.base import Transition, recovery_for, shield_for


def test_the_recovery_drives_trapped_cars_and_only_the_policys_own_steps_are_learned():
    """A table that always stands: the recovery turns the cars every idle_s, and the
    learner is never handed a step the recovery drove (it would learn of STOP what a
    spin did)."""
    from echodrive.sim import UrbanVectorEnv
    from echodrive.train.loop import _Run, _Stepper, forward_step_m
    from echodrive.train.metrics import Readings

    hp = dataclasses.replace(
        TabularHyperparameters(),
        num_envs=4,
        epsilon=EpsilonSchedule(start=0.0, end=0.0, decay_episodes=0),
        n_step=1,
        recovery=True,
    )
    learner = learner_spec("sarsa").make(hp, np.random.default_rng(0), 0)
    learner.q_table[:, Action.STOP] = 1.0  # a table that always stands still
    learned: list[Transition] = []
    real_update = learner.update

    def record(t: Transition) -> float | None:
        learned.append(t)
        return real_update(t)

    learner.update = record
    config = dataclasses.replace(recovery_for("urban"), idle_s=1.0)
    recovery = Recovery(config, hp.num_envs)
    env = UrbanVectorEnv(
        hp.num_envs, "urban", max_steps=200, autoreset_mode="same_step", manoeuvres=True
    )
    driven = 0
    try:
        run = _Run(Readings(forward_step_m("urban")), 0, 0)
        stepper = _Stepper(
            env, learner, hp, shield_for(hp, "urban"), np.random.default_rng(0), run, 3,
            recovery,
        )  # fmt: skip
        for _ in range(150):
            driven += int(np.isin(stepper.motions, [int(m) for m in Motion][4:]).sum())
            stepper.step(budget=10**9)
    finally:
        env.close()
    assert recovery.started.sum() >= 4 and driven > 0
    rows = sum(len(t.actions) for t in learned)
    assert rows == 150 * hp.num_envs - driven  # every step but the recovery's, learned once
    assert all((t.actions < len(Action)).all() for t in learned)
