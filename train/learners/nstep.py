"""n-step returns: one-step transitions of parallel episodes turned into n-step ones.

A one-step SARSA target ``r + gamma Q(s', a')`` moves news of a crash or a
dead end back by one state per update; the n-step target

    r_t + gamma r_(t+1) + ... + gamma^(m-1) r_(t+m-1) + gamma^m Q(s_(t+m), a_(t+m))

moves it back by ``m`` (Sutton and Barto, Section 7.2). ``m`` is ``n``,
or less where the episode ended first: a crash (no bootstrap) or the step
limit (bootstrap from the last state). With the behaviour policy's own
``a_(t+m)`` it is n-step SARSA; Q-learning takes the max over the allowed
actions there, which, like every n-step return of an off-policy learner
without importance weights, counts the exploratory actions inside the
window as if the greedy policy had taken them.

:class:`NStepReturns` keeps the last ``n - 1`` steps of every row and
emits each step's transition once ``n`` steps have followed it, or when its
episode ends. Every emitted transition carries its own bootstrap discount
``gamma^m`` (``Transition.discounts``). Pending steps are not saved in
checkpoints: a resumed run starts fresh episodes, which they do not belong to.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from echodrive.train.learners.base import Transition


class NStepReturns:
    """Turns one-step transitions of ``num_envs`` lockstep episodes into ``n``-step ones."""

    def __init__(self, n: int, discount: float) -> None:
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        self.n, self.discount = n, discount
        self._ring: list[Transition] = []  # the last n one-step batches, oldest first
        self._keep: list[np.ndarray | None] = []  # their ``keep`` masks
        self._pending: np.ndarray | None = None  # (N,) steps of each row not yet emitted

    def push(
        self, t: Transition, ended: np.ndarray, keep: np.ndarray | None = None
    ) -> Transition | None:
        """Add one vector step (``ended``: rows whose episode ended with it); return the
        transitions that are now complete, or None if there are none.

        ``keep`` (bool per row, None: all) marks the rows whose action this step
        is the learner's to learn from; the others (the recovery manoeuvres drove)
        start no transition, though their rewards count in the windows of the
        steps before them.
        """
        if self.n == 1:
            if keep is not None and not keep.all():
                t = _rows(t, np.flatnonzero(keep))
            return _with_discounts(t, np.full(len(t.actions), self.discount))
        if self._pending is None or len(self._pending) != len(t.actions):
            self._ring, self._keep = [], []
            self._pending = np.zeros(len(t.actions), dtype=np.int64)
        self._ring = [*self._ring[-(self.n - 1) :], t]
        self._keep = [*self._keep[-(self.n - 1) :], keep]
        self._pending += 1
        ended = np.asarray(ended, dtype=bool)
        out: list[Transition] = []
        ret = np.zeros(len(t.actions), dtype=np.float64)
        for age, (first, kept) in enumerate(
            zip(reversed(self._ring), reversed(self._keep), strict=True)
        ):
            ret = first.rewards + self.discount * ret  # age 0: this step
            due = (self._pending > age) & (ended | (age == self.n - 1))
            rows = np.flatnonzero(due if kept is None else due & kept)
            if rows.size:
                out.append(_window(first, t, rows, ret[rows], self.discount ** (age + 1)))
        self._pending = np.where(ended, 0, np.minimum(self._pending, self.n - 1))
        if not out:
            return None
        fields = [f.name for f in dataclasses.fields(Transition)]
        return Transition(*(np.concatenate([getattr(o, k) for o in out]) for k in fields))


def _rows(t: Transition, rows: np.ndarray) -> Transition:
    """The transitions of ``rows`` only."""
    values = (getattr(t, f.name) for f in dataclasses.fields(Transition))
    return Transition(*(None if v is None else v[rows] for v in values))


def _with_discounts(t: Transition, discounts: np.ndarray) -> Transition:
    return Transition(
        t.features, t.actions, t.rewards, t.next_features, t.next_actions, t.terminated,
        _allowed(t), discounts,
    )  # fmt: skip


def _allowed(t: Transition) -> np.ndarray:
    """``t.next_allowed``, or all four actions where it is None."""
    if t.next_allowed is not None:
        return t.next_allowed
    return np.ones((len(t.actions), 4), dtype=bool)


def _window(first: Transition, last: Transition, rows: np.ndarray, ret: np.ndarray,
            discount: float) -> Transition:  # fmt: skip
    """Rows ``rows``: state and action of ``first``, return ``ret``, the rest of ``last``."""
    return Transition(
        first.features[rows], first.actions[rows], ret, last.next_features[rows],
        last.next_actions[rows], last.terminated[rows], _allowed(last)[rows],
        np.full(rows.size, discount),
    )  # fmt: skip
