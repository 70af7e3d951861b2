"""The recovery manoeuvres as a state machine: trigger, spin, reverse, wait, hand back."""

from __future__ import annotations

import math

import numpy as np
import pytest

from echodrive.deploy.recovery import Phase, Recovery
from echodrive.deploy.recovery_config import RECOVERY_KEY, RecoveryConfig, recovery_of
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.layout import NUM_SENSORS, Action, Motion, reverses_a_wheel

CAR = RecoveryConfig(radius_m=1.0, period_s=0.1, spin_rate_radps=1.2, reverse_speed_mps=0.5)
ONLY_STOP = np.array([False, True, False, False])
ALL = np.ones(4, dtype=bool)
FAR = np.full(NUM_SENSORS, 4.0)


def run(rec: Recovery, ranges, allowed, action=Action.STOP, steps=1) -> list[int]:
    """``steps`` steps of one car with the same readings; the motions made."""
    out = []
    for _ in range(steps):
        m = rec.step(np.array([ranges], float), np.array([allowed]), np.array([int(action)]))
        out.append(int(m[0]))
    return out


def test_a_car_blocked_for_a_second_spins_toward_the_side_with_more_room():
    rec = Recovery(CAR)
    wall_right = np.array([0.2, 0.3, 0.6, 1.0, 2.0, 3.0, 3.5])
    assert run(rec, wall_right, ONLY_STOP, steps=9) == [Motion.STOP] * 9
    assert run(rec, wall_right, ONLY_STOP) == [Motion.SPIN_LEFT]
    assert rec.events[0].kind == "start" and rec.events[0].reason == "blocked"
    rec2 = Recovery(CAR)
    assert run(rec2, wall_right[::-1], ONLY_STOP, steps=10)[-1] == Motion.SPIN_RIGHT


def test_the_spin_hands_back_only_when_the_fan_ahead_is_clear_and_forward_allowed():
    rec = Recovery(CAR)
    near = np.full(NUM_SENSORS, 0.5)
    run(rec, near, ONLY_STOP, steps=10)
    assert rec.phase[0] == Phase.SPIN
    # FORWARD allowed but the fan ahead is not clear: keep spinning.
    assert run(rec, near, ALL, action=Action.FORWARD) == [Motion.SPIN_LEFT]
    # Clear beyond clear_m but FORWARD not allowed: keep spinning.
    assert run(rec, FAR, ONLY_STOP) == [Motion.SPIN_LEFT]
    # Both: the end is reported, and the policy's own action goes out after one
    # period at rest (LEFT turns the left wheel forward, the spin turned it back).
    assert run(rec, FAR, ALL, action=Action.LEFT) == [Motion.STOP]
    assert rec.phase[0] == Phase.OFF
    assert [(e.kind, e.reason) for e in rec.events] == [("end", "clear")]
    assert run(rec, FAR, ALL, action=Action.LEFT) == [Action.LEFT]


def test_a_motion_that_reverses_a_wheel_comes_after_one_period_at_rest():
    assert reverses_a_wheel(Motion.SPIN_LEFT, Motion.FORWARD)
    assert reverses_a_wheel(Motion.SPIN_LEFT, Motion.SPIN_RIGHT)
    assert reverses_a_wheel(Motion.REVERSE, Motion.SPIN_LEFT)
    assert not reverses_a_wheel(Motion.FORWARD, Motion.LEFT)
    assert not reverses_a_wheel(Motion.STOP, Motion.REVERSE)
    assert not reverses_a_wheel(Motion.SPIN_RIGHT, Motion.STOP)
    rec = Recovery(CAR)
    rec.last_motion[0] = Motion.REVERSE
    # The policy's FORWARD after a reverse: STOP first, then FORWARD, by either path.
    assert rec.step_one(FAR, ALL, int(Action.FORWARD)) == Motion.STOP
    assert rec.step_one(FAR, ALL, int(Action.FORWARD)) == Motion.FORWARD
    assert rec.idle[0] == 0  # the period at rest is not the policy standing
    # A settle period does not count toward the spin's turn.
    rec = Recovery(CAR)
    rec.last_motion[0] = Motion.SPIN_RIGHT
    near = np.full(NUM_SENSORS, 0.5)
    run(rec, near, ONLY_STOP, steps=9)
    assert run(rec, near, ONLY_STOP) == [Motion.SPIN_LEFT]
    assert rec.turned[0] > 0


def test_a_car_standing_with_moves_allowed_spins_after_idle_s():
    rec = Recovery(CAR.overridden(idle_s=2.0))
    vehicle_ahead = np.array([4.0, 4.0, 1.0, 0.6, 1.0, 4.0, 4.0])
    motions = run(rec, vehicle_ahead, ALL, action=Action.STOP, steps=20)
    assert motions[:19] == [Motion.STOP] * 19 and motions[19] == Motion.SPIN_LEFT
    assert rec.events[0].reason == "idle"


def test_a_car_that_stands_where_the_way_is_clear_turns_a_quarter_before_handing_back():
    rec = Recovery(CAR.overridden(idle_s=2.0))
    quarter = math.ceil((math.pi / 2) / (CAR.spin_rate_radps * CAR.period_s))
    motions = run(rec, FAR, ALL, action=Action.STOP, steps=20 + quarter)
    assert motions[19 : 19 + quarter] == [Motion.SPIN_LEFT] * quarter
    assert motions[19 + quarter] == Motion.STOP  # handed back: the policy's own choice
    assert rec.started[0] == 1 and rec.phase[0] == Phase.OFF


def test_a_full_turn_without_a_way_backs_up_where_the_look_around_saw_room():
    cfg = CAR
    rec = Recovery(cfg)
    tight = np.full(NUM_SENSORS, 0.7)  # never clear; room to back up 0.5 m and keep 0.15 m
    motions = run(rec, tight, ONLY_STOP, steps=9 + cfg.spin_steps + 14)
    spin = motions[9 : 9 + cfg.spin_steps]
    assert set(spin) == {Motion.SPIN_LEFT}
    # Each change of wheel direction comes after one period at rest.
    reverse = motions[9 + cfg.spin_steps :]
    n_back = round(cfg.reverse_m / cfg.reverse_speed_mps / cfg.period_s)
    assert reverse[: n_back + 1] == [Motion.STOP] + [Motion.REVERSE] * n_back
    assert reverse[n_back + 1 :] == [Motion.STOP, Motion.SPIN_LEFT, Motion.SPIN_LEFT]
    assert rec.reverses[0] == 1


def test_a_reverse_is_never_made_toward_anything_the_spin_saw_too_near():
    rec = Recovery(CAR)
    boxed = np.full(NUM_SENSORS, 0.5)  # 0.5 m all round: backing 0.5 m would touch
    motions = run(rec, boxed, ONLY_STOP, steps=10 + CAR.spin_steps + 3)
    assert Motion.REVERSE not in motions
    assert motions[-1] == Motion.STOP and rec.phase[0] == Phase.WAIT
    assert rec.waits[0] == 1


def test_something_seen_behind_during_the_spin_blocks_the_reverse():
    """One reading, made when the front sensor pointed where the car's back now is, vetoes."""
    cfg = CAR.overridden(spin_max_s=math.pi / CAR.spin_rate_radps)  # a half turn
    rec = Recovery(cfg)
    open_m = np.full(NUM_SENSORS, 2.0)
    run(rec, np.full(NUM_SENSORS, 0.5), ONLY_STOP, steps=10)  # starts the spin
    run(rec, open_m, ONLY_STOP, steps=cfg.spin_steps - 1)
    # The readings so far cover the half circle ahead of the start heading only: the way
    # back (the start heading, after a half turn) was never seen beyond the first step's
    # 0.5 m, so no reverse.
    assert Motion.REVERSE not in run(rec, open_m, ONLY_STOP, steps=3)


def test_reset_forgets_a_manoeuvre_and_the_counts_toward_one():
    rec = Recovery(CAR, num_cars=2)
    both = np.stack([FAR * 0.1, FAR * 0.1])
    for _ in range(10):
        rec.step(both, np.stack([ONLY_STOP, ONLY_STOP]), np.array([1, 1]))
    assert rec.active.all()
    rec.reset(np.array([1]))
    assert rec.phase.tolist() == [Phase.SPIN, Phase.OFF]
    assert [(e.car, e.kind, e.reason) for e in rec.events[-1:]] == [(1, "end", "reset")]
    for _ in range(9):
        m = rec.step(both, np.stack([ONLY_STOP, ONLY_STOP]), np.array([1, 1]))
    assert m[1] == Motion.STOP  # counting from zero again
    m = rec.step(both, np.stack([ONLY_STOP, ONLY_STOP]), np.array([1, 1]))
    assert m[1] == Motion.SPIN_LEFT and rec.started.tolist() == [1, 2]


def test_step_one_is_step_for_one_car():
    a, b = Recovery(CAR), Recovery(CAR)
    rng = np.random.default_rng(0)
    for _ in range(300):  # scenes held for a while, so that recoveries start and end
        ranges = rng.choice([0.3, 0.7, 1.0, 4.0], size=NUM_SENSORS)
        moves = rng.random(3) < 0.4
        allowed = [bool(moves[0]), True, bool(moves[1]), bool(moves[2])]
        action = int(rng.choice([a for a in range(4) if allowed[a]]))
        for _ in range(int(rng.integers(1, 40))):
            want = int(a.step(ranges[None], np.array([allowed]), np.array([action]))[0])
            assert b.step_one(ranges.tolist(), allowed, action) == want
            assert [vars(e) for e in a.events] == [vars(e) for e in b.events]
    assert a.counts() == b.counts()
    assert a.started[0] >= 3 and a.reverses[0] > 0 and a.waits[0] > 0, a.counts()


def test_settings_are_checked_and_travel_in_model_metadata():
    with pytest.raises(ConfigError, match=r"recovery\.clear_m"):
        CAR.overridden(clear_m=-1.0)
    with pytest.raises(ConfigError, match="cannot be set"):
        CAR.overridden(radius_m=2.0)
    meta = {RECOVERY_KEY: CAR.to_json()}
    assert recovery_of(meta, "m.onnx") == CAR
    assert recovery_of({}, "m.onnx") is None
    with pytest.raises(ModelFormatError, match=r"m\.onnx.*unknown recovery setting"):
        recovery_of({RECOVERY_KEY: {**CAR.to_json(), "turbo": 1}}, "m.onnx")
    with pytest.raises(ModelFormatError, match=r"m\.onnx"):
        recovery_of({RECOVERY_KEY: {**CAR.to_json(), "period_s": "fast"}}, "m.onnx")
