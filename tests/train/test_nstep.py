"""n-step returns: windows, discounts and episode ends on scripted rewards."""

from __future__ import annotations

import numpy as np
import pytest

from echodrive.train.learners.base import Transition
from echodrive.train.learners.nstep import NStepReturns
from echodrive.train.learners.tabular import td_targets

GAMMA = 0.5


def _step(t: int, rewards, terminated=(False, False)) -> Transition:
    """Step ``t`` of two rows: state ``10 t + row``, next state ``10 (t + 1) + row``."""
    rows = np.arange(2)
    return Transition(
        10 * t + rows,
        np.full(2, t % 4),
        np.asarray(rewards, dtype=np.float64),
        10 * (t + 1) + rows,
        np.full(2, (t + 1) % 4),
        np.asarray(terminated, dtype=bool),
    )


def _rows(t: Transition | None) -> dict[int, tuple]:
    """Emitted transitions by start state: (return, next state, next action, terminated, gamma)."""
    if t is None:
        return {}
    return {
        int(s): (float(r), int(s2), int(a2), bool(term), float(g))
        for s, r, s2, a2, term, g in zip(
            t.features,
            t.rewards,
            t.next_features,
            t.next_actions,
            t.terminated,
            t.discounts,
            strict=True,
        )
    }


def test_one_step_passes_every_transition_through_with_the_discount():
    acc = NStepReturns(1, GAMMA)
    out = acc.push(_step(0, [1.0, 2.0]), np.zeros(2, bool))
    assert _rows(out) == {0: (1.0, 10, 1, False, GAMMA), 1: (2.0, 11, 1, False, GAMMA)}


def test_three_step_windows_sum_discounted_rewards_and_bootstrap_three_ahead():
    acc = NStepReturns(3, GAMMA)
    never = np.zeros(2, bool)
    assert acc.push(_step(0, [1.0, 10.0]), never) is None
    assert acc.push(_step(1, [2.0, 20.0]), never) is None
    out = _rows(acc.push(_step(2, [4.0, 40.0]), never))
    # Start state 0 (t=0, row 0): 1 + 0.5 * 2 + 0.25 * 4 = 3, bootstraps from s_3 = 30, a_3.
    assert out == {0: (3.0, 30, 3, False, GAMMA**3), 1: (30.0, 31, 3, False, GAMMA**3)}
    out = _rows(acc.push(_step(3, [8.0, 80.0]), never))
    assert out == {10: (2.0 + 2.0 + 2.0, 40, 0, False, GAMMA**3),
                   11: (20.0 + 20.0 + 20.0, 41, 0, False, GAMMA**3)}  # fmt: skip


def test_an_ended_episode_flushes_its_row_with_shorter_windows_and_restarts():
    acc = NStepReturns(3, GAMMA)
    assert acc.push(_step(0, [1.0, 10.0]), np.zeros(2, bool)) is None
    # Row 0 crashes at step 1: both of its pending steps end there, without a bootstrap.
    out = _rows(acc.push(_step(1, [-8.0, 20.0], (True, False)), np.array([True, False])))
    assert out == {0: (1.0 - 4.0, 20, 2, True, GAMMA**2), 10: (-8.0, 20, 2, True, GAMMA)}
    # Row 0's new episode starts at step 2: its first window must not reach back into the
    # crashed one. Row 1 reaches the step limit at step 2 (truncated: it bootstraps).
    out = _rows(acc.push(_step(2, [4.0, 40.0]), np.array([False, True])))
    assert out == {1: (10.0 + 10.0 + 10.0, 31, 3, False, GAMMA**3),
                   11: (20.0 + 20.0, 31, 3, False, GAMMA**2),
                   21: (40.0, 31, 3, False, GAMMA)}  # fmt: skip
    acc.push(_step(3, [8.0, 80.0]), np.zeros(2, bool))
    out = _rows(acc.push(_step(4, [16.0, 160.0]), np.zeros(2, bool)))
    # Row 0's new episode has three steps now; row 1's (from step 3) only two.
    assert out == {20: (4.0 + 4.0 + 4.0, 50, 1, False, GAMMA**3)}


def test_tabular_targets_bootstrap_with_each_rows_own_discount():
    q = np.zeros((60, 4))
    q[30, 3] = 100.0
    q[20, 2] = 100.0
    t = Transition(np.array([0, 1]), np.array([0, 0]), np.array([3.0, 3.0]),
                   np.array([30, 20]), np.array([3, 2]), np.array([False, True]),
                   discounts=np.array([GAMMA**3, GAMMA**2]))  # fmt: skip
    np.testing.assert_allclose(td_targets(q, t, 0.9, on_policy=True), [3.0 + 12.5, 3.0])


@pytest.mark.parametrize("n", [0, -1])
def test_n_below_one_is_refused(n):
    with pytest.raises(ValueError, match="n must be >= 1"):
        NStepReturns(n, GAMMA)


@pytest.mark.parametrize("n", [1, 3])
def test_steps_the_recovery_drove_start_no_transition_but_their_rewards_count(n):
    """Row 0's steps 1 and 2 were driven by the recovery: no window starts there, and the
    windows of the steps before them still sum their rewards."""
    acc = NStepReturns(n, GAMMA)
    never = np.zeros(2, bool)
    keeps = [np.array([True, True]), np.array([False, True]), np.array([False, True])]
    out = {}
    for t in range(7):
        keep = keeps[t] if t < len(keeps) else None
        out.update(_rows(acc.push(_step(t, [1.0, 2.0]), never, keep)))
    starts = sorted(out)
    assert 10 not in starts and 20 not in starts  # row 0 at steps 1 and 2
    assert 11 in starts and 21 in starts  # row 1 kept them
    assert 0 in starts and 30 in starts
    want = sum(GAMMA**k for k in range(n))
    assert out[0][0] == pytest.approx(want)  # steps 0..n-1 of row 0, recovery steps included
