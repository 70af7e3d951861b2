"""MLP-SARSA (paper, Section II-B, Algorithm 2 and Table 2).

A ``QNetwork`` (7 ranges -> 256 ReLU -> 4 Q-values) learns from minibatches
of 64 drawn from a replay buffer of the last 10,000 transitions, by the
on-policy SARSA target ``r + gamma * Q_target(s', a')`` where ``a'`` is the
action the behaviour policy actually took next (stored with the transition).
Bootstrapping from that action rather than ``max_a`` is what makes it SARSA
and not DQN. The loss is the mean squared TD error (Section II-B); a target
network copied every ``target_update_every`` gradient steps keeps the
bootstrap from chasing itself.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from echodrive.train.checkpoint import Checkpoint, build_q_network, save_mlp_checkpoint
from echodrive.train.config import MlpHyperparameters
from echodrive.train.learner import Transition
from echodrive.train.networks import QNetwork

from echodrive.errors import ModelFormatError
from echodrive.layout import NUM_SENSORS


class ReplayBuffer:
    """A ring buffer of SARSA transitions (s, a, r, s', a', terminated) as numpy arrays."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, NUM_SENSORS), dtype=np.float32)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.next_obs = np.zeros((capacity, NUM_SENSORS), dtype=np.float32)
        self.next_actions = np.zeros(capacity, dtype=np.int64)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.size = 0
        self.pos = 0

    def _fields(self) -> tuple[str, ...]:
        return ("obs", "actions", "rewards", "next_obs", "next_actions", "terminated")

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
            getattr(self, k)[:n] = state[k].numpy()
        self.size = n
        self.pos = int(state["pos"]) % self.capacity


class MlpSarsaLearner:
    """The MLP-SARSA learner: features are the raw ranges [m]; scaling is inside the net."""

    algo = "mlp-sarsa"

    def __init__(self, hp: MlpHyperparameters, rng: np.random.Generator, seed: int) -> None:
        self.hp = hp
        self.rng = rng
        torch.set_num_threads(hp.torch_threads)
        torch.manual_seed(seed)
        self.net = QNetwork(hidden=hp.hidden)
        self.target_net = copy.deepcopy(self.net).eval()
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=hp.learning_rate)
        self.buffer = ReplayBuffer(hp.buffer_size)
        self.vector_steps = 0
        self.gradient_steps = 0

    def features(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs, dtype=np.float32)

    def greedy(self, obs: np.ndarray) -> np.ndarray:
        """Greedy actions of the online network (ties to the lowest action id)."""
        with torch.inference_mode():
            return self.net(torch.from_numpy(obs)).argmax(dim=1).numpy()

    def td_targets(self, batch: Transition) -> torch.Tensor:
        """SARSA targets ``r + gamma * Q_target(s', a')`` (no bootstrap after a crash)."""
        with torch.no_grad():
            q_next = self.target_net(torch.from_numpy(batch.next_features))
            a_next = torch.from_numpy(batch.next_actions).unsqueeze(1)
            bootstrap = q_next.gather(1, a_next).squeeze(1)
            alive = torch.from_numpy(~batch.terminated).float()
            return torch.from_numpy(batch.rewards).float() + self.hp.discount * alive * bootstrap

    def gradient_step(self, batch: Transition) -> float:
        """One Adam step on the mean squared TD error of ``batch``; returns the loss."""
        target = self.td_targets(batch)
        q = self.net(torch.from_numpy(batch.features))
        q_taken = q.gather(1, torch.from_numpy(batch.actions).unsqueeze(1)).squeeze(1)
        loss = F.mse_loss(q_taken, target)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.gradient_steps += 1
        if self.gradient_steps % self.hp.target_update_every == 0:
            self.target_net.load_state_dict(self.net.state_dict())
        return loss.item()

    def update(self, t: Transition) -> float | None:
        """Store the batch; every ``train_every`` vector steps take one gradient step."""
        self.buffer.add(t)
        self.vector_steps += 1
        ready = self.buffer.size >= max(self.hp.learning_starts, self.hp.batch_size)
        if not ready or self.vector_steps % self.hp.train_every:
            return None
        return self.gradient_step(self.buffer.sample(self.hp.batch_size, self.rng))

    def save(self, run_dir: Path, config: dict, iterations_done: int, state: dict) -> Path:
        """Write ``checkpoint.pt`` (tensors and plain types only)."""
        payload = {
            "hidden": self.hp.hidden,
            "model": self.net.state_dict(),
            "target_model": self.target_net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "replay": self.buffer.state_dict(),
            "vector_steps": self.vector_steps,
            "gradient_steps": self.gradient_steps,
        }
        return save_mlp_checkpoint(
            run_dir, config=config, iterations_done=iterations_done, payload=payload, state=state
        )

    def load(self, ckpt: Checkpoint) -> None:
        """Restore network, target, optimiser and replay buffer (``--resume``)."""
        p = ckpt.payload
        self.net.load_state_dict(build_q_network(ckpt.path, p).state_dict())
        try:
            self.target_net.load_state_dict(p["target_model"])
            self.optimizer.load_state_dict(p["optimizer"])
            self.buffer.load_state_dict(p["replay"])
            self.vector_steps = int(p["vector_steps"])
            self.gradient_steps = int(p["gradient_steps"])
        except (KeyError, RuntimeError, ValueError, TypeError, AttributeError) as exc:
            raise ModelFormatError(f"{ckpt.path}: incomplete training state ({exc})") from None
        self.net.train()
