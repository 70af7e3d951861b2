"""The fairness and difficulty guards: in urban a car that stands still is never hit, while
trivial policies that drive still crash at least 90% of the time; urban-hostile stays hostile."""

import pytest

from echodrive.sim.baselines import make_policy
from echodrive.sim.outcomes import Collision
from echodrive.sim.rollout import run_episodes

SEEDS = range(2_000_000, 2_000_120)
STOP_SEEDS = range(2_000_000, 2_000_500)  # the fairness guard counts 500 episodes


def test_a_car_that_stands_still_is_never_hit_in_urban():
    out = run_episodes(make_policy("stop"), STOP_SEEDS, "urban")
    assert (out.collision == Collision.NONE).all()
    assert (out.steps == 1000).all()  # every episode ran to the step limit


@pytest.mark.parametrize("scenario", ["urban", "urban-hostile"])
@pytest.mark.parametrize("policy", ["random", "forward"])
def test_trivial_driving_policies_crash_at_least_90_percent(scenario, policy):
    assert run_episodes(make_policy(policy), SEEDS, scenario).crash_rate >= 0.9


@pytest.mark.parametrize("scenario", ["urban", "urban-hostile"])
def test_rule_baseline_outlasts_forward(scenario):
    rule = run_episodes(make_policy("rule"), SEEDS, scenario)
    fwd = run_episodes(make_policy("forward"), SEEDS, scenario)
    assert rule.steps.mean() > fwd.steps.mean()


def test_urban_hostile_still_runs_into_a_standing_car():
    """The stress test keeps the first release's traffic, which hits a parked car."""
    assert run_episodes(make_policy("stop"), SEEDS, "urban-hostile").crash_rate >= 0.5
