"""The safety shield in training: stored transitions, Q-learning's max, greedy policies,
hyperparameters and old configs; and the loop's stall counter."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from echodrive.deploy.discretize import DEFAULT_BIN_EDGES_M, num_states, state_index
from echodrive.deploy.shield import (
    DEFAULT_SHIELD_MARGIN_M,
    allowed_actions,
    shielded_greedy,
    stop_distances,
)
from echodrive.errors import ConfigError
from echodrive.layout import RANGE_MIN_M, Action
from echodrive.train.config import (
    EpsilonSchedule,
    MlpHyperparameters,
    RewardShaping,
    TabularHyperparameters,
    hyperparameters_to_json,
)
from echodrive.train.learners import ALGOS, learner_spec
from echodrive.train.learners.base import Transition, shield_for
from echodrive.train.learners.mlp_sarsa import MlpSarsaLearner
from echodrive.train.learners.tabular import TabularLearner, td_targets


def test_training_counts_consecutive_stop_steps_per_env():
    """The loop's stall counter: +1 per STOP step, 0 after a move or an episode's end."""
    from echodrive.sim import UrbanVectorEnv
    from echodrive.train.loop import _Run, _Stepper, forward_step_m
    from echodrive.train.metrics import Readings

    hp = dataclasses.replace(
        TabularHyperparameters(),
        num_envs=4,
        epsilon=EpsilonSchedule(start=0.0, end=0.0, decay_episodes=0),
        reward=RewardShaping(stall_steps=3, stall_cost=-7.0),
        n_step=1,  # one transition per step: the rewards as the loop shaped them
    )
    learner = learner_spec("sarsa").make(hp, np.random.default_rng(0), 0)
    learner.q_table[:, Action.STOP] = 1.0  # a table that always stands still
    rewards: list[np.ndarray] = []
    real_update = learner.update

    def record(t: Transition) -> float | None:
        rewards.append(t.rewards.copy())
        return real_update(t)

    learner.update = record
    env = UrbanVectorEnv(hp.num_envs, "urban", max_steps=5, autoreset_mode="same_step")
    try:
        run = _Run(Readings(forward_step_m("urban")), 0, 0)
        stepper = _Stepper(
            env, learner, hp, shield_for(hp, "urban"), np.random.default_rng(0), run, 3
        )
        for _ in range(10):
            stepper.step(budget=10**9)
    finally:
        env.close()
    # Episodes of 5 standing steps: the cost falls on the 3rd step of each (the counter
    # restarts with every episode), never on the others.
    costs = np.array([r[0] for r in rewards]) < 0.0  # +5 for staying alive, -7 when due
    assert costs.tolist() == [False, False, True, False, False] * 2


def test_configs_from_before_the_shield_read_back_as_they_trained():
    """No ``shield_margin_m`` in a config: the older stop alone (its distance, or off)."""
    for algo in ALGOS:
        spec = learner_spec(algo)
        data = hyperparameters_to_json(spec.default_hyperparameters())
        assert data["shield_margin_m"] == DEFAULT_SHIELD_MARGIN_M and data["safety_stop_m"] == 0
        del data["shield_margin_m"], data["shield_blind_gaps"], data["shield_turn_margin_m"]
        data["safety_stop_m"] = 0.25
        hp = spec.hyperparameters_from_json(data, "config.json")
        assert hp.shield_margin_m is None
        np.testing.assert_array_equal(shield_for(hp, "urban"), stop_distances(0.25))
        del data["safety_stop_m"]
        hp = spec.hyperparameters_from_json(data, "config.json")
        assert not shield_for(hp, "urban").any()


def test_shield_defaults_on_is_off_in_the_paper_preset_and_is_validated():
    for algo in ALGOS:
        spec = learner_spec(algo)
        hp = dataclasses.replace(spec.default_hyperparameters("default"), shield_blind_gaps=False)
        table = shield_for(hp, "urban")
        step = 10 / 3.6 * 0.1  # [m] one FORWARD step in urban
        assert table[Action.FORWARD, 3] == pytest.approx(step + DEFAULT_SHIELD_MARGIN_M, abs=0.01)
        assert not table[Action.STOP].any()
        strict = shield_for(dataclasses.replace(hp, shield_blind_gaps=True), "urban")
        assert (strict >= table).all() and (strict > table).any()
        assert strict[Action.FORWARD, 3] == pytest.approx(0.76, abs=0.01)
        assert not shield_for(spec.default_hyperparameters("paper"), "urban").any()
        for field, bad, match in (
            ("shield_margin_m", -0.01, "shield_margin_m"),
            ("shield_margin_m", 2.0, "shield_margin_m"),
            ("safety_stop_m", 4.0, "safety_stop_m"),
            ("safety_stop_m", 0.25, "two safety rules"),
            ("shield_blind_gaps", "yes", "shield_blind_gaps"),
            ("shield_turn_margin_m", -0.01, "shield_turn_margin_m"),
            ("recovery", 1, "recovery must be"),
            ("recovery_idle_s", 0.0, "recovery_idle_s"),
        ):
            with pytest.raises(ConfigError, match=match):
                dataclasses.replace(hp, **{field: bad}).validate()
        with pytest.raises(ConfigError, match="shield_turn_margin_m needs shield_margin_m"):
            dataclasses.replace(hp, shield_margin_m=None, shield_turn_margin_m=0.05).validate()


def test_a_smaller_turn_margin_lowers_only_the_turns_rows():
    for algo in ALGOS:
        hp = dataclasses.replace(
            learner_spec(algo).default_hyperparameters("default"), shield_blind_gaps=False
        )
        table = shield_for(hp, "urban")
        tight = shield_for(dataclasses.replace(hp, shield_turn_margin_m=0.05), "urban")
        same = shield_for(dataclasses.replace(hp, shield_turn_margin_m=hp.shield_margin_m), "urban")
        np.testing.assert_array_equal(same, table)
        np.testing.assert_array_equal(tight[[Action.FORWARD, Action.STOP]],
                                      table[[Action.FORWARD, Action.STOP]])  # fmt: skip
        turns = [Action.LEFT, Action.RIGHT]
        assert (tight[turns] < table[turns]).all()
        # The turns' rows of the table at that margin: about 0.1 m less straight ahead (cone samples).
        assert tight[Action.LEFT, 3] == pytest.approx(table[Action.LEFT, 3] - 0.10, abs=2e-3)


def _random_behaviour(reward: RewardShaping, rng_seed: int):
    """300 vector steps of 16 uniformly exploring MLP-SARSA cars in urban (no gradient
    steps: only what the loop stores matters); returns the shield and every transition
    the learner was given."""
    from echodrive.sim import UrbanVectorEnv
    from echodrive.train.loop import _Run, _Stepper, forward_step_m
    from echodrive.train.metrics import Readings

    hp = dataclasses.replace(
        MlpHyperparameters(),
        num_envs=16,
        epsilon=EpsilonSchedule(start=1.0, end=1.0, decay_episodes=0),
        learning_starts=10**9,
        reward=reward,
    )
    shield = shield_for(hp, "urban")
    rng = np.random.default_rng(rng_seed)
    learner = learner_spec("mlp-sarsa").make(hp, rng, 0)
    seen: list[Transition] = []
    real_update = learner.update

    def record(t: Transition) -> float | None:
        seen.append(Transition(*(np.array(v, copy=True) for v in vars(t).values())))
        return real_update(t)

    learner.update = record
    env = UrbanVectorEnv(hp.num_envs, "urban", max_steps=40, autoreset_mode="same_step")
    try:
        run = _Run(Readings(forward_step_m("urban")), 0, 0)
        stepper = _Stepper(env, learner, hp, shield, rng, run, 7)
        for _ in range(300):
            stepper.step(budget=10**9)
    finally:
        env.close()
    return shield, seen


def test_training_transitions_obey_the_shield():
    """Random behaviour in urban: every stored a and a' is one the shield allows, and where it
    allows only STOP, STOP is what was stored."""
    shield, seen = _random_behaviour(RewardShaping(), rng_seed=0)
    feats = np.concatenate([t.features for t in seen])  # MLP-SARSA's features are the ranges
    actions = np.concatenate([t.actions for t in seen])
    next_feats = np.concatenate([t.next_features for t in seen])
    next_actions = np.concatenate([t.next_actions for t in seen])
    next_allowed = np.concatenate([t.next_allowed for t in seen])
    allowed = allowed_actions(feats, shield)
    assert allowed[np.arange(len(actions)), actions].all()
    only_stop = ~allowed[:, [Action.FORWARD, Action.LEFT, Action.RIGHT]].any(axis=1)
    partly = ~allowed.all(axis=1) & ~only_stop
    assert only_stop.sum() > 20 and partly.sum() >= 5  # both sides of the rule were exercised
    assert np.all(actions[only_stop] == Action.STOP)
    assert (actions[partly] != Action.STOP).any()  # a partly blocked car may still move
    np.testing.assert_array_equal(next_allowed, allowed_actions(next_feats, shield))
    assert next_allowed[np.arange(len(next_actions)), next_actions].all()


def test_training_charges_the_blocked_cost_where_the_shield_allows_only_stop():
    """``reward.blocked`` falls on exactly the steps that end where only STOP is allowed."""
    shield, seen = _random_behaviour(RewardShaping(blocked=-50.0), rng_seed=3)
    rewards = np.concatenate([t.rewards for t in seen])
    crashed = np.concatenate([t.terminated for t in seen])
    next_feats = np.concatenate([t.next_features for t in seen])
    only_stop = allowed_actions(next_feats, shield).sum(axis=1) == 1
    blocked = only_stop & ~crashed
    assert blocked.sum() > 20 and (~blocked & ~crashed).sum() > 20
    np.testing.assert_array_equal(rewards[~crashed], np.where(blocked[~crashed], -45.0, 5.0))
    assert (rewards[crashed] < -400.0).all()  # a crash is not charged twice


def test_q_learning_maxes_over_the_allowed_actions_only():
    q = np.zeros((3, len(Action)))
    q[1] = [100.0, 1.0, 7.0, 3.0]  # FORWARD best, but blocked in s'
    t = Transition(np.array([0]), np.array([0]), np.array([0.0]), np.array([1]),
                   np.array([Action.STOP]), np.array([False]),
                   np.array([[False, True, True, False]]))  # fmt: skip
    assert td_targets(q, t, 0.5, on_policy=False)[0] == pytest.approx(3.5)
    t_all = dataclasses.replace(t, next_allowed=None)
    assert td_targets(q, t_all, 0.5, on_policy=False)[0] == pytest.approx(50.0)


def test_greedy_policies_apply_the_runs_shield():
    from echodrive.train.checkpoint import TrainedModel

    rng = np.random.default_rng(5)
    ranges = rng.uniform(RANGE_MIN_M, 1.0, (2000, 7)).astype(np.float32)
    edges = np.asarray(DEFAULT_BIN_EDGES_M, dtype=np.float32)
    q = np.zeros((num_states(edges), len(Action)))
    q[:, Action.LEFT] = 1.0  # always LEFT, unless the shield blocks it
    q[:, Action.FORWARD] = 0.5  # then FORWARD, if allowed
    shield = shield_for(learner_spec("sarsa").default_hyperparameters(), "urban")
    net = MlpSarsaLearner(MlpHyperparameters(hidden=8), rng, 0).net
    for model, cls in (
        (dict(q_table=q, bin_edges=edges), TabularLearner),
        (dict(q_network=net), MlpSarsaLearner),
    ):
        raw = cls.greedy_policy(TrainedModel(**model))(ranges)
        act = cls.greedy_policy(TrainedModel(**model, shield=shield))(ranges)
        if cls is TabularLearner:
            qs = q[state_index(ranges, edges)]
        else:
            with torch.inference_mode():
                qs = net(torch.from_numpy(ranges)).numpy()
        np.testing.assert_array_equal(act, shielded_greedy(qs, allowed_actions(ranges, shield)))
        assert (act != raw).any() and (act != Action.STOP).any()
