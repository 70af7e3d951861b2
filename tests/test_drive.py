"""The car's drive model: the sim's actions, its manoeuvres and the emulator all move alike."""

from __future__ import annotations

import numpy as np
import pytest

from echodrive.drive import DriveModel
from echodrive.firmware_bridge.device.config import EmulatorConfig
from echodrive.firmware_bridge.device.world import DeviceWorld
from echodrive.layout import DEFAULT_MOTION_DUTY_PERMILLE, Action, Motion
from echodrive.sim import ACTION_TWIST, EGO_SPEED_MPS, TURN_RATE_RADPS, UrbanEnv

MODEL = DriveModel.for_car(EGO_SPEED_MPS, TURN_RATE_RADPS)


def test_the_paper_actions_keep_their_twist_bit_for_bit():
    v, w = EGO_SPEED_MPS, TURN_RATE_RADPS
    paper = {Action.FORWARD: (v, 0.0), Action.STOP: (0.0, 0.0), Action.LEFT: (v, w),
             Action.RIGHT: (v, -w)}  # fmt: skip
    for action, want in paper.items():
        got = MODEL.twist(*DEFAULT_MOTION_DUTY_PERMILLE[action])
        assert np.array(got).tobytes() == np.array(want).tobytes(), action.name
        assert ACTION_TWIST[action].tobytes() == np.array(want).tobytes(), action.name


def test_the_manoeuvres_turn_on_the_spot_and_back_up_slowly():
    assert MODEL.twist(*DEFAULT_MOTION_DUTY_PERMILLE[Motion.SPIN_LEFT]) == (0.0, TURN_RATE_RADPS)
    assert MODEL.twist(*DEFAULT_MOTION_DUTY_PERMILLE[Motion.SPIN_RIGHT]) == (0.0, -TURN_RATE_RADPS)
    v, w = MODEL.twist(*DEFAULT_MOTION_DUTY_PERMILLE[Motion.REVERSE])
    assert (v, w) == (pytest.approx(-0.5), 0.0)
    assert ACTION_TWIST.shape == (len(DEFAULT_MOTION_DUTY_PERMILLE), 2)


def test_other_duties_give_a_continuous_differential_twist():
    assert MODEL.twist(400, 600) == pytest.approx((EGO_SPEED_MPS, TURN_RATE_RADPS / 2))
    assert MODEL.twist(1000, 1000) == pytest.approx((2 * EGO_SPEED_MPS, 0.0))
    assert MODEL.twist(-500, -500) == pytest.approx((-EGO_SPEED_MPS, 0.0))
    assert MODEL.wheel_speed_max_mps == pytest.approx(2 * EGO_SPEED_MPS)


def test_a_spin_leaves_the_car_where_it_was_and_a_reverse_backs_it_up():
    env = UrbanEnv("empty-roads", manoeuvres=True)
    env.reset(seed=0)
    x0, y0, h0 = env.world.ego[0]
    env.step(Motion.SPIN_LEFT)
    x1, y1, h1 = env.world.ego[0]
    assert (x1, y1) == (x0, y0)
    assert (h1 - h0) % (2 * np.pi) == pytest.approx(TURN_RATE_RADPS * 0.1)
    env.step(Motion.REVERSE)
    x2, y2, h2 = env.world.ego[0]
    assert h2 == h1
    back = np.array([x2 - x1, y2 - y1])
    assert np.hypot(*back) == pytest.approx(0.05)
    assert back @ np.array([np.cos(h1), np.sin(h1)]) < 0  # behind the heading


def test_the_four_action_env_refuses_a_manoeuvre():
    from echodrive.errors import InvalidActionError

    env = UrbanEnv()
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match="3=RIGHT"):
        env.step(Motion.SPIN_LEFT)


@pytest.mark.parametrize("scenario", ["urban", "urban-hcsr04"])
def test_the_emulator_world_moves_by_duty_exactly_as_the_sim_moves_by_motion(scenario):
    """Every motion code with a default duty, commanded on the wire as duties, moves the
    emulator's world bit for bit as the sim moves by that motion."""
    world = DeviceWorld(EmulatorConfig(scenario=scenario, seed=11))
    sim = UrbanEnv(scenario, manoeuvres=True)
    obs, _ = sim.reset(seed=11)
    assert obs.tobytes() == world.obs.tobytes()
    rng = np.random.default_rng(3)
    motions = rng.choice([int(m) for m in Motion if m != Motion.MANUAL], size=150)
    for step, motion in enumerate(motions):
        obs, _r, term, trunc, _info = sim.step(int(motion))
        world.step(*DEFAULT_MOTION_DUTY_PERMILLE[motion])
        if term or trunc:
            break
        assert world.obs.tobytes() == obs.tobytes(), f"step {step}, {Motion(motion).name}"
        assert world.env.world.ego.tobytes() == sim.world.ego.tobytes()
    world.close()
