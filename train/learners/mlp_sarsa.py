"""MLP-SARSA (paper, Section II-B, Algorithm 2 and Table 2).

A ``QNetwork`` (7 ranges -> 256 ReLU -> 4 Q-values) learns from minibatches
of 64 drawn from a replay buffer of the last 10,000 transitions, by the
on-policy SARSA target ``r + gamma * Q_target(s', a')`` where ``a'`` is the
action the behaviour policy actually took next (stored with the transition).
Bootstrapping from that action rather than ``max_a`` is what makes it SARSA
and not DQN; with ``n_step`` above 1 the stored ``r`` is the discounted sum
of that many rewards and ``s'``, ``a'`` those after them (``nstep.py``). The loss is the mean squared TD error (Section II-B); a target
network copied every ``target_update_every`` gradient steps keeps the
bootstrap from chasing itself.

The checkpoint is ``checkpoint.pt``: one dict of the run folder's header
fields, the network (``hidden``, ``model``), and the training state
(``target_model``, ``optimizer``, ``replay``, step counters), tensors and
plain types only, so ``torch.load(weights_only=True)`` reads it without
running any pickled code.
"""

from __future__ import annotations

import copy
import io
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F

from echodrive.atomic import atomic_write_bytes
from echodrive.deploy.shield import allowed_actions, shielded_greedy
from echodrive.errors import ModelFormatError
from echodrive.layout import NUM_SENSORS, Action
from echodrive.train.config import MlpHyperparameters
from echodrive.train.learners import LearnerSpec, learner_spec
from echodrive.train.learners.base import Transition, run_shield
from echodrive.train.learners.networks import QNetwork

if TYPE_CHECKING:
    from echodrive.train.checkpoint import Checkpoint, TrainedModel


class ReplayBuffer:
    """A ring buffer of SARSA transitions (s, a, r, s', a', terminated, bootstrap discount)
    as numpy arrays; ``discount`` is that of one-step transitions."""

    def __init__(self, capacity: int, discount: float) -> None:
        self.capacity = capacity
        self.discount = discount
        self.obs = np.zeros((capacity, NUM_SENSORS), dtype=np.float32)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.next_obs = np.zeros((capacity, NUM_SENSORS), dtype=np.float32)
        self.next_actions = np.zeros(capacity, dtype=np.int64)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.discounts = np.zeros(capacity, dtype=np.float32)
        self.size = 0
        self.pos = 0

    def _fields(self) -> tuple[str, ...]:
        return ("obs", "actions", "rewards", "next_obs", "next_actions", "terminated",
                "discounts")  # fmt: skip

    def add(self, t: Transition) -> None:
        """Append a batch, overwriting the oldest transitions once full."""
        n = len(t.actions)
        idx = (self.pos + np.arange(n)) % self.capacity
        self.obs[idx] = t.features
        self.actions[idx] = t.actions
        self.rewards[idx] = t.rewards
        self.next_obs[idx] = t.next_features
        self.next_actions[idx] = t.next_actions
        self.terminated[idx] = t.terminated
        self.discounts[idx] = self.discount if t.discounts is None else t.discounts
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)

    def sample(self, batch_size: int, rng: np.random.Generator) -> Transition:
        """A uniform minibatch (with replacement) of stored transitions."""
        idx = rng.integers(0, self.size, size=batch_size)
        return Transition(
            self.obs[idx],
            self.actions[idx],
            self.rewards[idx],
            self.next_obs[idx],
            self.next_actions[idx],
            self.terminated[idx] > 0.5,
            discounts=self.discounts[idx],
        )

    def state_dict(self) -> dict:
        """Tensors and ints only, so ``torch.load(weights_only=True)`` restores it."""
        out: dict = {
            k: torch.from_numpy(getattr(self, k)[: self.size].copy()) for k in self._fields()
        }
        out["pos"] = self.pos
        return out

    def load_state_dict(self, state: dict) -> None:
        """Restore a buffer saved by ``state_dict``."""
        n = int(state["obs"].shape[0])
        if n > self.capacity:
            raise ValueError(f"replay buffer holds {n} > capacity {self.capacity}")
        for k in self._fields():
            if k == "discounts" and k not in state:  # saved before n-step returns: one step
                self.discounts[:n] = self.discount
                continue
            getattr(self, k)[:n] = state[k].numpy()
        self.size = n
        self.pos = int(state["pos"]) % self.capacity


def _take(t: Transition, idx: np.ndarray) -> Transition:
    """The rows ``idx`` of a batch."""
    return Transition(
        t.features[idx], t.actions[idx], t.rewards[idx], t.next_features[idx],
        t.next_actions[idx], t.terminated[idx],
        discounts=None if t.discounts is None else t.discounts[idx],
    )  # fmt: skip


def _concat(a: Transition, b: Transition) -> Transition:
    """Two sampled batches (discounts set) as one."""
    fields = ("features", "actions", "rewards", "next_features", "next_actions", "terminated")
    joined = {k: np.concatenate([getattr(a, k), getattr(b, k)]) for k in fields}
    return Transition(**joined, discounts=np.concatenate([a.discounts, b.discounts]))


def _numpy_views(net: QNetwork) -> tuple[np.ndarray, ...]:
    """numpy views sharing memory with ``net``'s tensors (in-place updates show through)."""
    tensors = (
        net.hidden.weight,
        net.hidden.bias,
        net.out.weight,
        net.out.bias,
        net.input_offset,
        net.input_scale,
        net.output_scale,
    )
    return tuple(t.detach().numpy() for t in tensors)


def _numpy_q(views: tuple[np.ndarray, ...], obs: np.ndarray) -> np.ndarray:
    """``QNetwork.forward`` in numpy: same arithmetic, without torch's per-call overhead."""
    w1, b1, w2, b2, offset, scale, out_scale = views
    hidden = np.maximum(((obs - offset) * scale) @ w1.T + b1, 0.0)
    return (hidden @ w2.T + b2) * out_scale


def build_q_network(path: Path, payload: dict[str, Any]) -> QNetwork:
    """The QNetwork stored in a checkpoint payload, in eval mode on the CPU."""
    hidden = payload.get("hidden")
    if not isinstance(hidden, int) or hidden <= 0:
        raise ModelFormatError(f"{path}: bad or missing 'hidden' size {hidden!r}")
    net = QNetwork(hidden=hidden)
    try:
        net.load_state_dict(payload["model"], strict=True)
    except (RuntimeError, TypeError, KeyError, AttributeError) as exc:
        raise ModelFormatError(f"{path}: model weights do not fit QNetwork ({exc})") from None
    return net.eval()


def _initialise_output(net: QNetwork, hp: MlpHyperparameters) -> None:
    """Shrink the last layer's initial weights by ``output_init_gain`` and start its
    biases at the prior: STOP at 0, the moving actions at ``initial_q_move``."""
    with torch.no_grad():
        net.out.weight.mul_(hp.output_init_gain)
        net.out.bias.mul_(hp.output_init_gain)
        prior = torch.full((len(Action),), hp.initial_q_move / float(net.output_scale))
        prior[Action.STOP] = 0.0
        net.out.bias.add_(prior)


class MlpSarsaLearner:
    """The MLP-SARSA learner: features are the raw ranges [m]; scaling is inside the net."""

    algo = "mlp-sarsa"

    def __init__(self, hp: MlpHyperparameters, rng: np.random.Generator, seed: int) -> None:
        self.spec = learner_spec(self.algo)
        self.hp = hp
        self.rng = rng
        torch.set_num_threads(hp.torch_threads)
        torch.manual_seed(seed)
        self.net = QNetwork(hidden=hp.hidden)
        _initialise_output(self.net, hp)
        self.target_net = copy.deepcopy(self.net).eval()
        # The fused CPU kernel is 2-3x faster than the default for these small tensors.
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=hp.learning_rate, fused=True)
        self.buffer = ReplayBuffer(hp.buffer_size, hp.discount)
        #: Crash transitions apart: rare, and the only ones that teach what -500 is.
        self.crashes = ReplayBuffer(hp.crash_buffer_size, hp.discount)
        self._views = _numpy_views(self.net)
        self._target_views = _numpy_views(self.target_net)
        self.vector_steps = 0
        self.gradient_steps = 0

    @classmethod
    def create(
        cls, spec: LearnerSpec, hp: MlpHyperparameters, rng: np.random.Generator, seed: int
    ) -> MlpSarsaLearner:
        """``seed`` seeds torch's initialisation; ``rng`` draws the replay minibatches."""
        return cls(hp, rng, seed)

    def features(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs, dtype=np.float32)

    def greedy(self, obs: np.ndarray, allowed: np.ndarray | None = None) -> np.ndarray:
        """Greedy actions of the online network among ``allowed`` (ties to the lowest id).

        Acting runs on every vector step, so it uses numpy views of the live
        parameters (Adam updates them in place) instead of a torch call,
        whose fixed overhead was most of the per-step cost at these sizes.
        """
        q = _numpy_q(self._views, obs)
        return q.argmax(axis=1) if allowed is None else shielded_greedy(q, allowed)

    def td_targets(self, batch: Transition) -> torch.Tensor:
        """SARSA targets ``r + gamma * Q_target(s', a')`` (no bootstrap after a crash), with
        ``batch.discounts`` for ``gamma`` where set (n-step returns)."""
        q_next = _numpy_q(self._target_views, batch.next_features)
        bootstrap = q_next[np.arange(len(batch.next_actions)), batch.next_actions]
        gamma = self.hp.discount if batch.discounts is None else batch.discounts
        target = batch.rewards + gamma * np.where(batch.terminated, 0.0, bootstrap)
        return torch.from_numpy(target.astype(np.float32))

    def gradient_step(self, batch: Transition) -> float:
        """One Adam step on the mean squared TD error of ``batch``; returns the loss."""
        target = self.td_targets(batch)
        q = self.net(torch.from_numpy(batch.features))
        q_taken = q.gather(1, torch.from_numpy(batch.actions).unsqueeze(1)).squeeze(1)
        if self.hp.loss == "huber":  # in units of output_scale, where the net works at O(1)
            scale = self.net.output_scale
            loss = F.smooth_l1_loss(q_taken / scale, target / scale) * scale * scale
        else:
            loss = F.mse_loss(q_taken, target)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.gradient_steps += 1
        if self.gradient_steps % self.hp.target_update_every == 0:
            self.target_net.load_state_dict(self.net.state_dict())
        return loss.item()

    def update(self, t: Transition) -> float | None:
        """Store the batch; every ``train_every`` vector steps take ``gradient_steps`` steps."""
        self.buffer.add(t)
        if self.hp.crash_fraction > 0.0 and t.terminated.any():
            self.crashes.add(_take(t, np.flatnonzero(t.terminated)))
        self.vector_steps += 1
        ready = self.buffer.size >= max(self.hp.learning_starts, self.hp.batch_size)
        if not ready or self.vector_steps % self.hp.train_every:
            return None
        total = 0.0
        for _ in range(self.hp.gradient_steps):
            total += self.gradient_step(self.sample())
        return total / self.hp.gradient_steps

    def sample(self) -> Transition:
        """A minibatch: ``crash_fraction`` of it from the crash buffer (once it holds any)."""
        n_crash = round(self.hp.crash_fraction * self.hp.batch_size) if self.crashes.size else 0
        batch = self.buffer.sample(self.hp.batch_size - n_crash, self.rng)
        if n_crash:
            batch = _concat(batch, self.crashes.sample(n_crash, self.rng))
        return batch

    def schedule(self, episodes_done: int, budget: int) -> None:
        """Set Adam's step size for the run's progress (``lr_anneal``)."""
        if not self.hp.lr_anneal:
            return
        frac = 1.0 - (1.0 - self.hp.lr_floor) * min(1.0, episodes_done / max(1, budget))
        for group in self.optimizer.param_groups:
            group["lr"] = self.hp.learning_rate * frac

    def save(self, run_dir: Path, header: dict[str, Any]) -> Path:
        """Atomically write ``checkpoint.pt`` (tensors and plain types only)."""
        path = Path(run_dir) / self.spec.checkpoint_file
        obj = {
            **header,
            "hidden": self.hp.hidden,
            "model": self.net.state_dict(),
            "target_model": self.target_net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "replay": self.buffer.state_dict(),
            "crash_replay": self.crashes.state_dict(),
            "vector_steps": self.vector_steps,
            "gradient_steps": self.gradient_steps,
        }
        buf = io.BytesIO()
        torch.save(obj, buf)
        atomic_write_bytes(path, buf.getvalue())
        return path

    def load(self, ckpt: Checkpoint) -> None:
        """Restore network, target, optimiser and replay buffer (``--resume``)."""
        p = ckpt.payload
        self.net.load_state_dict(build_q_network(ckpt.path, p).state_dict())
        try:
            self.target_net.load_state_dict(p["target_model"])
            self.optimizer.load_state_dict(p["optimizer"])
            self.buffer.load_state_dict(p["replay"])
            self.crashes.load_state_dict(p["crash_replay"])
            self.vector_steps = int(p["vector_steps"])
            self.gradient_steps = int(p["gradient_steps"])
        except (KeyError, RuntimeError, ValueError, TypeError, AttributeError) as exc:
            raise ModelFormatError(f"{ckpt.path}: incomplete training state ({exc})") from None
        self.net.train()

    @classmethod
    def read_checkpoint(cls, path: Path) -> dict[str, Any]:
        """The dict in ``checkpoint.pt``, loaded with ``weights_only=True``."""
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # UnpicklingError for foreign objects, zip errors if truncated
            raise ModelFormatError(f"{path}: corrupt or unsafe checkpoint ({exc})") from None
        if not isinstance(obj, dict):
            raise ModelFormatError(f"{path}: checkpoint is not a dict")
        missing = [
            k for k in ("format", "algo", "scenario", "scenario_hash", "model") if k not in obj
        ]
        if missing or "iterations_done" not in obj or "state_json" not in obj:
            raise ModelFormatError(f"{path}: checkpoint lacks {', '.join(missing) or 'state'}")
        return obj

    @classmethod
    def trained_model(cls, ckpt: Checkpoint, config: dict[str, Any]) -> TrainedModel:
        """The online network, in eval mode on the CPU."""
        from echodrive.train.checkpoint import TrainedModel

        return TrainedModel(
            q_network=build_q_network(ckpt.path, ckpt.payload),
            shield=run_shield(config),
        )

    @classmethod
    def greedy_policy(cls, model: TrainedModel) -> Callable[[np.ndarray], np.ndarray]:
        """The network's best action among those the shield allows (ties to the lowest id).

        Inference runs on one thread: for a batch of a few dozen rows a second
        thread only waits on the first (38 against 76 us a call for 20 rows, and
        far worse in a worker beside other processes).
        """
        net, shield = model.q_network, model.shield
        torch.set_num_threads(1)

        def act(obs: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                q = net(torch.from_numpy(np.asarray(obs, np.float32))).numpy()
            if shield is None:
                return q.argmax(axis=1)
            return shielded_greedy(q, allowed_actions(obs, shield))

        return act
