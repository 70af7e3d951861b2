"""TD targets on hand-made transitions: SARSA bootstraps from a', Q-learning from max."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from echodrive.deploy.discretize import DEFAULT_BIN_EDGES_M, num_states, state_index
from echodrive.errors import ConfigError
from echodrive.layout import NO_ECHO_M, RANGE_MIN_M, Action
from echodrive.train.config import (
    EpsilonSchedule,
    MlpHyperparameters,
    RewardShaping,
    TabularHyperparameters,
    hyperparameters_to_json,
)
from echodrive.train.learners import ALGOS, LEARNERS, TABULAR_ALGOS, learner_spec
from echodrive.train.learners.base import Transition
from echodrive.train.learners.mlp_sarsa import MlpSarsaLearner, ReplayBuffer
from echodrive.train.learners.tabular import TabularLearner, td_targets


def _one(s: int, a: int, r: float, s2: int, a2: int, term: bool) -> Transition:
    return Transition(
        np.array([s]),
        np.array([a]),
        np.array([r]),
        np.array([s2]),
        np.array([a2]),
        np.array([term]),
    )


@pytest.fixture
def table() -> np.ndarray:
    q = np.zeros((3, 4))
    q[1] = [10.0, 2.0, -4.0, 7.0]  # s' = 1: max is FORWARD (10), a' = RIGHT is 7
    return q


def test_sarsa_target_uses_the_next_action_taken(table):
    t = _one(0, Action.LEFT, 5.0, 1, Action.RIGHT, False)
    assert td_targets(table, t, 0.9, on_policy=True)[0] == pytest.approx(5.0 + 0.9 * 7.0)


def test_q_learning_target_uses_the_max_over_next_actions(table):
    t = _one(0, Action.LEFT, 5.0, 1, Action.RIGHT, False)
    assert td_targets(table, t, 0.9, on_policy=False)[0] == pytest.approx(5.0 + 0.9 * 10.0)


def test_no_bootstrap_after_a_crash(table):
    t = _one(0, Action.FORWARD, -500.0, 1, Action.RIGHT, True)
    for on_policy in (True, False):
        assert td_targets(table, t, 0.9, on_policy=on_policy)[0] == -500.0


def test_tabular_update_moves_by_the_learning_rate():
    hp = TabularHyperparameters(discount=0.9)
    learner = TabularLearner("sarsa", hp)
    learner.q_table[7] = [0.0, 0.0, 0.0, 20.0]
    learner.update(_one(3, Action.STOP, 5.0, 7, Action.RIGHT, False))
    assert learner.q_table[3, Action.STOP] == pytest.approx(0.1 * (5.0 + 0.9 * 20.0))
    q = TabularLearner("q-learning", hp)
    q.q_table[7] = [30.0, 0.0, 0.0, 20.0]
    q.update(_one(3, Action.STOP, 5.0, 7, Action.RIGHT, False))
    assert q.q_table[3, Action.STOP] == pytest.approx(0.1 * (5.0 + 0.9 * 30.0))


def test_duplicate_state_actions_in_a_batch_equal_sequential_updates():
    learner = TabularLearner("sarsa", TabularHyperparameters())
    n = 32  # every row hits (s=3, STOP) with the same terminal target
    t = Transition(
        np.full(n, 3),
        np.full(n, 1),
        np.full(n, -500.0),
        np.full(n, 7),
        np.zeros(n, int),
        np.ones(n, bool),
    )
    learner.update(t)
    expected = 0.0
    for _ in range(n):
        expected += 0.1 * (-500.0 - expected)
    assert learner.q_table[3, 1] == pytest.approx(expected)
    assert learner.q_table[3, 1] >= -500.0  # np.add.at would have gone to -1600


def test_greedy_ties_go_to_the_lowest_action_id():
    learner = TabularLearner("q-learning", TabularHyperparameters())
    learner.q_table[5] = [1.0, 3.0, 3.0, 3.0]
    assert learner.greedy(np.array([5, 0])).tolist() == [Action.STOP, Action.FORWARD]


def test_discretisation_edges_and_state_count():
    edges = np.asarray(DEFAULT_BIN_EDGES_M, dtype=np.float32)
    assert num_states(edges) == 4**7 == 16_384
    assert num_states(TabularHyperparameters().bin_edges_m) == 16_384
    learner = TabularLearner("sarsa", TabularHyperparameters(bin_edges_m=DEFAULT_BIN_EDGES_M))
    assert learner.q_table.shape == (16_384, 4)
    # A reading exactly on an edge falls in the upper bin; sensor 0 is the lowest digit.
    ranges = np.full((5, 7), RANGE_MIN_M, dtype=np.float32)
    ranges[1, 0] = 0.5
    ranges[2, 0] = np.nextafter(np.float32(0.5), np.float32(0))
    ranges[3, 6] = NO_ECHO_M
    ranges[4] = NO_ECHO_M
    assert learner.features(ranges).tolist() == [0, 1, 0, 3 * 4**6, 4**7 - 1]
    custom = TabularLearner("sarsa", TabularHyperparameters(bin_edges_m=(0.3, 0.8)))
    assert custom.q_table.shape == (3**7, 4)
    assert custom.features(ranges[4:]).tolist() == state_index(ranges[4:], [0.3, 0.8]).tolist()


def test_epsilon_schedule_decays_linearly_then_holds():
    sched = EpsilonSchedule(start=0.5, end=0.1, decay_episodes=100)
    assert sched.value(0) == 0.5
    assert sched.value(50) == pytest.approx(0.3)
    assert sched.value(100) == pytest.approx(0.1)
    assert sched.value(10_000) == pytest.approx(0.1)


def test_paper_preset_is_table2_literally():
    hp = learner_spec("mlp-sarsa").default_hyperparameters("paper")
    assert (hp.learning_rate, hp.discount, hp.hidden, hp.batch_size, hp.buffer_size) == (
        0.9,
        0.1,
        256,
        64,
        10_000,
    )
    tab = learner_spec("sarsa").default_hyperparameters("paper")
    assert (tab.learning_rate, tab.discount) == (0.1, 0.9)


def test_registry_lists_the_papers_three_learners():
    assert ALGOS == ("q-learning", "sarsa", "mlp-sarsa")
    assert TABULAR_ALGOS == ("q-learning", "sarsa")
    assert learner_spec("sarsa").learner_class() is TabularLearner
    assert learner_spec("mlp-sarsa").learner_class() is MlpSarsaLearner
    for spec in LEARNERS.values():
        assert spec.export_formats == (("npz", "header") if spec.tabular else ("onnx",))
        assert isinstance(spec.default_hyperparameters(), spec.hyperparameters)


def test_registry_refuses_unknown_algorithms_and_presets():
    with pytest.raises(ConfigError, match="unknown algorithm 'dqn'; choose one of q-learning"):
        learner_spec("dqn")
    with pytest.raises(ConfigError, match="unknown preset 'fast'"):
        learner_spec("sarsa").default_hyperparameters("fast")


def test_registry_builds_each_learner_with_its_hyperparameters():
    rng = np.random.default_rng(0)
    for spec in LEARNERS.values():
        learner = spec.make(spec.default_hyperparameters(), rng, seed=0)
        assert learner.spec is spec
        assert learner.greedy(learner.features(np.full((2, 7), 4.0, np.float32))).shape == (2,)


def _mlp(**kw) -> MlpSarsaLearner:
    return MlpSarsaLearner(MlpHyperparameters(**kw), np.random.default_rng(0), seed=0)


def test_mlp_sarsa_target_uses_a_prime_not_the_max():
    learner = _mlp()
    s2 = np.random.default_rng(1).uniform(0.1, 4.0, size=(8, 7)).astype(np.float32)
    with torch.no_grad():
        q_next = learner.target_net(torch.from_numpy(s2)).numpy()
    a2 = q_next.argmin(axis=1)  # deliberately not the greedy action
    batch = Transition(
        s2, np.zeros(8, np.int64), np.full(8, 5.0, np.float32), s2, a2, np.zeros(8, bool)
    )
    target = learner.td_targets(batch).numpy()
    gamma = learner.hp.discount
    np.testing.assert_allclose(target, 5.0 + gamma * q_next[np.arange(8), a2], rtol=1e-5)
    assert not np.allclose(target, 5.0 + gamma * q_next.max(axis=1))
    crashed = Transition(s2, batch.actions, batch.rewards, s2, a2, np.ones(8, bool))
    np.testing.assert_allclose(learner.td_targets(crashed).numpy(), 5.0)


def test_mlp_gradient_steps_reduce_the_loss_on_a_fixed_batch():
    learner = _mlp(learning_starts=0, learning_rate=1e-3)
    rng = np.random.default_rng(2)
    s = rng.uniform(0.1, 4.0, size=(64, 7)).astype(np.float32)
    batch = Transition(
        s,
        rng.integers(0, 4, 64),
        np.where(s[:, 3] < 1.0, -500.0, 5.0).astype(np.float32),
        s,
        rng.integers(0, 4, 64),
        s[:, 3] < 1.0,
    )
    first = learner.gradient_step(batch)
    for _ in range(200):
        last = learner.gradient_step(batch)
    assert last < 0.2 * first


def test_numpy_acting_follows_the_live_torch_network():
    learner = _mlp(learning_starts=0)
    rng = np.random.default_rng(3)
    s = rng.uniform(0.02, 4.0, size=(64, 7)).astype(np.float32)
    batch = Transition(
        s,
        rng.integers(0, 4, 64),
        np.full(64, -500.0, np.float32),
        s,
        rng.integers(0, 4, 64),
        np.ones(64, bool),
    )
    for _ in range(3):
        learner.gradient_step(batch)
        with torch.no_grad():
            expected = learner.net(torch.from_numpy(s)).argmax(1).numpy()
        np.testing.assert_array_equal(learner.greedy(s), expected)


def test_replay_buffer_wraps_and_round_trips():
    buf = ReplayBuffer(5, 0.9)
    for k in range(3):
        obs = np.full((2, 7), k, np.float32)
        buf.add(
            Transition(obs, np.array([k, k]), np.zeros(2), obs, np.zeros(2, int), np.zeros(2, bool))
        )
    assert buf.size == 5 and buf.pos == 1
    assert sorted(buf.actions.tolist()) == [0, 1, 1, 2, 2]
    other = ReplayBuffer(5, 0.9)
    other.load_state_dict(buf.state_dict())
    assert other.pos == 1 and np.array_equal(other.obs, buf.obs)
    assert np.allclose(other.discounts, 0.9)  # one-step transitions: the learner's discount
    older = {k: v for k, v in buf.state_dict().items() if k != "discounts"}
    other = ReplayBuffer(5, 0.5)
    other.load_state_dict(older)  # saved before n-step returns: one-step discounts
    assert np.allclose(other.discounts, 0.5)


def test_paper_preset_adds_nothing_beyond_the_paper():
    for algo in ALGOS:
        hp = learner_spec(algo).default_hyperparameters("paper")
        assert hp.reward == RewardShaping()
        assert hp.initial_q_move == 0.0
    mlp = learner_spec("mlp-sarsa").default_hyperparameters("paper")
    assert (mlp.crash_fraction, mlp.gradient_steps, mlp.output_init_gain) == (0.0, 1, 1.0)


def test_reward_shaping_adds_progress_a_step_term_and_a_near_cost():
    shaping = RewardShaping(progress_per_m=36.0, step=-5.0, near_m=1.0, near_per_m=100.0)
    reward = np.array([5.0, 5.0, -500.0])
    progress = np.array([0.25, -0.1, 0.0])
    ranges = np.full((3, 7), 4.0)
    ranges[1, 0] = 0.2  # the -75 degree sensor is not a front sensor: no cost
    ranges[2, 3] = 0.4  # dead ahead, 0.6 m inside near_m
    out = shaping.shaped(reward, progress, ranges)
    np.testing.assert_allclose(out, [5 - 5 + 9.0, 5 - 5 - 3.6, -500 - 5 - 60.0])
    assert RewardShaping().shaped(reward, progress, ranges) is reward  # the paper's reward


def test_stall_cost_is_due_once_every_stall_steps_of_standing():
    shaping = RewardShaping(stall_steps=100, stall_cost=-500.0)
    reward = np.zeros(5)
    still = np.array([0, 1, 99, 100, 200])
    out = shaping.shaped(reward, np.zeros(5), None, still)
    np.testing.assert_array_equal(out, [0.0, 0.0, 0.0, -500.0, -500.0])
    assert RewardShaping(stall_steps=100).uses_stalls is False  # no cost: off
    for bad in (-1, 1.5, True):
        with pytest.raises(ConfigError, match="stall_steps"):
            RewardShaping(stall_steps=bad, stall_cost=-1.0).validate()


def test_hyperparameters_round_trip_through_json_with_their_shaping():
    for algo in ALGOS:
        spec = learner_spec(algo)
        hp = spec.default_hyperparameters()
        assert spec.hyperparameters_from_json(hyperparameters_to_json(hp), "config.json") == hp
    with pytest.raises(ConfigError, match=r"config\.json: .*reward step"):
        spec.hyperparameters_from_json({"reward": {"step": float("nan")}}, "config.json")


def test_tabular_prior_starts_the_moving_actions_below_stop():
    learner = TabularLearner("sarsa", TabularHyperparameters(initial_q_move=-1.0))
    assert (learner.q_table[:, Action.STOP] == 0.0).all()
    assert (learner.q_table[:, [Action.FORWARD, Action.LEFT, Action.RIGHT]] == -1.0).all()
    assert (learner.greedy(np.arange(10)) == Action.STOP).all()


def test_mlp_prior_makes_the_untrained_network_stop():
    learner = _mlp(initial_q_move=-10.0, output_init_gain=0.01)
    s = np.random.default_rng(4).uniform(0.02, 4.0, size=(256, 7)).astype(np.float32)
    assert (learner.greedy(s) == Action.STOP).all()


def test_crashes_are_kept_apart_and_drawn_at_their_share_of_each_minibatch():
    learner = _mlp(crash_fraction=0.25, batch_size=8, learning_starts=0, crash_buffer_size=4)
    rng = np.random.default_rng(5)
    obs = rng.uniform(0.1, 4.0, size=(6, 7)).astype(np.float32)
    crashed = np.array([False, True, False, False, True, False])
    learner.update(Transition(obs, np.zeros(6, np.int64), np.where(crashed, -500.0, 5.0),
                              obs, np.zeros(6, np.int64), crashed))  # fmt: skip
    assert learner.crashes.size == 2 and learner.buffer.size == 6
    batch = learner.sample()
    assert len(batch.actions) == 8
    assert batch.terminated[-2:].all()  # 0.25 * 8 = 2 rows from the crash buffer


def test_default_preset_shapes_for_driving_and_paper_preset_does_not():
    from echodrive.train.config import DRIVING_REWARD, PAPER_REWARD, TABULAR_REWARD

    for algo in ALGOS:
        spec = learner_spec(algo)
        driving = TABULAR_REWARD if spec.tabular else DRIVING_REWARD
        assert spec.default_hyperparameters("default").reward == driving
        assert spec.default_hyperparameters("paper").reward == PAPER_REWARD
    assert dataclasses.replace(TABULAR_REWARD, blocked=0.0) == DRIVING_REWARD
    # FORWARD along a lane (0.278 m a step) earns more than standing still, which earns nothing.
    shaped = DRIVING_REWARD.shaped(np.array([5.0, 5.0]), np.array([10 / 36, 0.0]), None)
    assert shaped[0] == pytest.approx(10.0) and shaped[1] == 0.0


def test_a_config_without_reward_reads_back_with_the_papers_reward():
    from echodrive.train.config import PAPER_REWARD

    for algo in ALGOS:
        spec = learner_spec(algo)
        data = hyperparameters_to_json(spec.default_hyperparameters())
        del data["reward"]
        assert spec.hyperparameters_from_json(data, "config.json").reward == PAPER_REWARD
