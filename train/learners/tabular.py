"""Tabular Q-learning and SARSA (paper, Section II-A and Algorithm 1).

The seven ranges are binned by ``bin_edges_m`` into one state index
(``echodrive.deploy.discretize``: 4 bins per sensor -> 4**7 = 16,384 states,
the table the car stores). Both learners share everything but the TD target:

- SARSA (on-policy):  ``r + gamma * Q(s', a')`` with ``a'`` the action the
  behaviour policy actually takes in ``s'``;
- Q-learning (off-policy): ``r + gamma * max_a Q(s', a)``.

With ``n_step`` above 1 (the default is 3), ``r`` is the discounted sum of
that many rewards and ``s'`` the state after them (``nstep.py``).

Updates are vectorised over the batch of parallel episodes. Several rows may
hit the same (state, action) in one step; applying ``alpha`` to each by
``np.add.at`` would overshoot (32 duplicates move the entry 3.2x the TD
error), so duplicates are merged: ``k`` updates towards their mean target
move the entry by ``1 - (1 - alpha)**k`` of the way, exactly what ``k``
sequential updates towards one target would do.

The checkpoint is ``checkpoint.npz``: the run folder's header fields as 0-d
arrays, ``q_table`` (float64) and ``bin_edges`` (float32 [m]); plain arrays
only, so it loads with ``allow_pickle=False``.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from echodrive.atomic import atomic_write_bytes
from echodrive.deploy.discretize import num_states, state_index, validate_edges
from echodrive.deploy.shield import allowed_actions, shielded_greedy
from echodrive.errors import ConfigError, ModelFormatError
from echodrive.layout import Action
from echodrive.train.config import TabularHyperparameters
from echodrive.train.learners import LearnerSpec, learner_spec
from echodrive.train.learners.base import Transition, run_shield

if TYPE_CHECKING:
    from echodrive.train.checkpoint import Checkpoint, TrainedModel

NUM_ACTIONS = len(Action)
#: 0-d string fields of the header, as ``np.savez`` stores them.
_STRING_FIELDS = ("format", "algo", "scenario", "scenario_hash", "state_json")


def td_targets(
    q_table: np.ndarray, t: Transition, discount: float, *, on_policy: bool
) -> np.ndarray:
    """TD targets of a batch: SARSA's ``Q(s', a')`` or Q-learning's ``max_a Q(s', a)`` over the
    actions the shield allows in s', discounted by ``t.discounts`` where set (n-step)."""
    q_next = q_table[t.next_features]
    if on_policy:
        bootstrap = q_next[np.arange(len(t.next_actions)), t.next_actions]
    elif t.next_allowed is None:
        bootstrap = q_next.max(axis=1)
    else:
        bootstrap = np.where(t.next_allowed, q_next, -np.inf).max(axis=1)  # STOP: always allowed
    gamma = discount if t.discounts is None else t.discounts
    return t.rewards + gamma * np.where(t.terminated, 0.0, bootstrap)


def check_q_table(path: Path, q_table: np.ndarray, bin_edges: np.ndarray) -> np.ndarray:
    """Validate a Q-table's shape against its bin edges; return it as float64."""
    if q_table.dtype.kind != "f" or q_table.shape != (num_states(bin_edges), len(Action)):
        raise ModelFormatError(
            f"{path}: q_table has shape {q_table.shape} dtype {q_table.dtype}, expected float "
            f"({num_states(bin_edges)}, {len(Action)}) for {len(bin_edges)} bin edges"
        )
    if not np.all(np.isfinite(q_table)):
        raise ModelFormatError(f"{path}: q_table contains NaN or infinite values")
    return q_table.astype(np.float64, copy=False)


class TabularLearner:
    """A Q-table over the discretised ranges, updated by SARSA or Q-learning."""

    #: The algorithms this class implements: the on-policy one is SARSA.
    ALGOS = ("q-learning", "sarsa")

    def __init__(self, algo: str, hp: TabularHyperparameters) -> None:
        if algo not in self.ALGOS:
            raise ValueError(f"TabularLearner does not implement {algo!r}")
        self.spec = learner_spec(algo)
        self.algo = algo
        self.hp = hp
        self.on_policy = algo == "sarsa"
        self.bin_edges = validate_edges(hp.bin_edges_m)
        self.q_table = np.zeros((num_states(self.bin_edges), NUM_ACTIONS), dtype=np.float64)
        # The prior: STOP at 0, the moving actions at ``initial_q_move``.
        moving = [a for a in Action if a != Action.STOP]
        self.q_table[:, moving] = hp.initial_q_move

    @classmethod
    def create(
        cls, spec: LearnerSpec, hp: TabularHyperparameters, rng: np.random.Generator, seed: int
    ) -> TabularLearner:
        """The tables start at zero and learn deterministically: no randomness of their own."""
        return cls(spec.algo, hp)

    def features(self, obs: np.ndarray) -> np.ndarray:
        """State index of each row of ranges ``(N, 7)`` [m]."""
        return state_index(obs, self.bin_edges)

    def greedy(self, states: np.ndarray, allowed: np.ndarray | None = None) -> np.ndarray:
        """Greedy actions among ``allowed``; ties go to the lowest action id, as on the car."""
        if allowed is None:
            return self.q_table[states].argmax(axis=1)
        return shielded_greedy(self.q_table[states], allowed)

    def update(self, t: Transition) -> float | None:
        """One merged TD step for the whole batch; tabular learners report no loss."""
        target = td_targets(self.q_table, t, self.hp.discount, on_policy=self.on_policy)
        key = t.features * NUM_ACTIONS + t.actions
        unique, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        flat = self.q_table.reshape(-1)
        td_error = target - flat[key]
        mean_td = np.bincount(inverse, weights=td_error) / counts
        flat[unique] += (1.0 - (1.0 - self.hp.learning_rate) ** counts) * mean_td
        return None

    def schedule(self, episodes_done: int, budget: int) -> None:
        """The learning rate stays the paper's constant 0.1."""

    def save(self, run_dir: Path, header: dict[str, Any]) -> Path:
        """Atomically write ``checkpoint.npz``."""
        path = Path(run_dir) / self.spec.checkpoint_file
        fields = {
            k: np.array(v, dtype=np.int64) if isinstance(v, int) else np.array(v)
            for k, v in header.items()
        }
        fields["q_table"] = np.asarray(self.q_table, dtype=np.float64)
        fields["bin_edges"] = np.asarray(self.bin_edges, dtype=np.float32)
        fields["state_json"] = fields.pop("state_json")  # the format's field order: it goes last
        buf = io.BytesIO()
        np.savez(buf, **fields)
        atomic_write_bytes(path, buf.getvalue())
        return path

    def load(self, ckpt: Checkpoint) -> None:
        """Restore the table from a checkpoint of this run (``--resume``)."""
        edges = np.asarray(ckpt.payload["bin_edges"], dtype=np.float32)
        if not np.array_equal(edges, self.bin_edges):
            raise ModelFormatError(f"{ckpt.path}: bin_edges differ from config.json")
        self.q_table = check_q_table(ckpt.path, ckpt.payload["q_table"], edges).copy()

    @classmethod
    def read_checkpoint(cls, path: Path) -> dict[str, Any]:
        """Header and payload of ``checkpoint.npz``, read without unpickling anything."""
        try:
            with np.load(path, allow_pickle=False) as data:
                raw = {k: data[k] for k in data.files}
        except Exception as exc:  # corrupt zip, truncated member, pickled object arrays...
            raise ModelFormatError(f"{path}: corrupt or unreadable checkpoint ({exc})") from None
        needed = (*_STRING_FIELDS, "iterations_done", "q_table", "bin_edges")
        missing = [k for k in needed if k not in raw]
        if missing:
            raise ModelFormatError(f"{path}: checkpoint lacks {', '.join(missing)}")
        out: dict[str, Any] = {k: raw[k] for k in ("q_table", "bin_edges")}
        for key in _STRING_FIELDS:
            if raw[key].dtype.kind != "U" or raw[key].ndim != 0:
                raise ModelFormatError(f"{path}: field {key!r} is not a string")
            out[key] = str(raw[key])
        out["iterations_done"] = int(raw["iterations_done"])
        return out

    @classmethod
    def trained_model(cls, ckpt: Checkpoint, config: dict[str, Any]) -> TrainedModel:
        """The table and its bin edges, which must be the ones ``config.json`` records."""
        from echodrive.train.checkpoint import TrainedModel

        bin_edges = np.asarray(ckpt.payload["bin_edges"], dtype=np.float32)
        try:
            validate_edges(bin_edges)
        except ConfigError as exc:
            raise ModelFormatError(f"{ckpt.path}: {exc}") from None
        if not np.array_equal(bin_edges, np.asarray(config["bin_edges"], dtype=np.float32)):
            raise ModelFormatError(f"{ckpt.path}: bin_edges differ from config.json")
        q_table = check_q_table(ckpt.path, ckpt.payload["q_table"], bin_edges)
        return TrainedModel(q_table=q_table, bin_edges=bin_edges, shield=run_shield(config))

    @classmethod
    def greedy_policy(cls, model: TrainedModel) -> Callable[[np.ndarray], np.ndarray]:
        """Look up each reading's state and take its best action among those the shield
        allows (ties to the lowest action id), as on the car."""
        table, edges, shield = model.q_table, model.bin_edges, model.shield

        def act(obs: np.ndarray) -> np.ndarray:
            q = table[state_index(obs, edges)]
            if shield is None:
                return q.argmax(axis=1)
            return shielded_greedy(q, allowed_actions(obs, shield))

        return act
