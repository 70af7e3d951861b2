"""Typed training settings: the epsilon schedule and each learner's hyperparameters.

The tabular defaults take the paper's Algorithm 1 learning rate 0.1 and a
discount of 0.95 (Algorithm 1: 0.9; ``--preset paper`` keeps it). Table 2
lists learning rate 0.9 and discount 0.1 for MLP-SARSA; those are almost
surely swapped (a discount of 0.1 looks barely one step ahead, and a
step size of 0.9 diverges with any gradient optimiser), so the ``paper``
preset (``MLP_PRESETS``) reproduces them literally and the default uses
values that learn. Which class and presets an algorithm uses is its entry in
the learner registry (``learners/__init__.py``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, TypeVar

from echodrive.deploy.discretize import validate_edges
from echodrive.deploy.recovery_config import RecoveryConfig
from echodrive.deploy.shield import DEFAULT_SHIELD_MARGIN_M, check_margin_m
from echodrive.errors import ConfigError
from echodrive.layout import RANGE_MAX_M
from echodrive.train.reward import (  # noqa: F401  (re-exported: the presets' parts)
    DRIVING_REWARD,
    FRONT_SENSORS,
    PAPER_REWARD,
    TABULAR_REWARD,
    RewardShaping,
)

PRESETS: tuple[str, ...] = ("default", "paper")
SAFETY_STOP_OFF = 0.0  # [m] ``safety_stop_m`` of a run without the older stop
#: The paper's training budget: 17,500 iterations, one episode each (Table 1).
PAPER_ITERATIONS = 17_500
#: Training-episode step limit; the paper's TP is "reached the limit uncrashed".
DEFAULT_MAX_STEPS = 1000  # [steps] of CONTROL_PERIOD_S = 0.1 s, i.e. 100 s
#: The longest n-step return a learner takes (``learners/nstep.py``) [steps].
MAX_N_STEP = 100


@dataclass(frozen=True)
class EpsilonSchedule:
    """Epsilon-greedy exploration, decaying linearly in completed episodes.

    ``epsilon(n) = start + (end - start) * min(1, n / decay_episodes)``: the
    F1 counts the behaviour policy's crashes, so exploration must fade early.
    """

    start: float = 0.2
    end: float = 0.0
    decay_episodes: int = 500  # [episodes]

    def value(self, episodes_done: int) -> float:
        """Epsilon after ``episodes_done`` completed training episodes."""
        if self.decay_episodes <= 0:
            return self.end
        frac = min(1.0, max(0, episodes_done) / self.decay_episodes)
        return self.start + (self.end - self.start) * frac

    def validate(self) -> None:
        for name in ("start", "end"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"epsilon {name} must be in [0, 1], got {v}")
        if self.decay_episodes < 0:
            raise ConfigError(f"epsilon decay_episodes must be >= 0, got {self.decay_episodes}")


#: Tabular bin edges [m] from the car's body: "danger" below 0.3 m (one 0.28 m
#: step of FORWARD from contact), "near" below 1.0 m, "mid" below 2.5 m, "far"
#: beyond. A car facing a wall must start its turn (2.3 m radius) about 2.5 m
#: before it, so the last edge sits there: with 1.6 m every wall farther than
#: that looked the same. Measured with ``TABULAR_REWARD`` (6,000 episodes,
#: seeds 0-2, 64 drives of at most 30,000 steps): km per collision or stall
#: 0.32 / 0.41 (SARSA / Q-learning) against 0.12 / 0.14 with (0.3, 0.8, 1.6);
#: (0.3, 1.2, 2.8) made 0.32 / 0.24, (0.4, 1.2, 2.6) 0.18 / 0.19.
TABULAR_BIN_EDGES_M: tuple[float, ...] = (0.3, 1.0, 2.5)
#: The paper gives no bin edges; ``--preset paper`` keeps the ones it has always had.
PAPER_BIN_EDGES_M: tuple[float, ...] = (0.3, 0.8, 1.6)
#: Tabular exploration: the zero-initialised table already explores by crash
#: penalties, and every exploratory crash costs F1, so epsilon starts small.
TABULAR_EPSILON = EpsilonSchedule(start=0.05, end=0.0, decay_episodes=300)


@dataclass(frozen=True)
class TabularHyperparameters:
    """Q-learning and SARSA on a discretised state (paper, Algorithm 1)."""

    learning_rate: float = 0.1  # paper, Algorithm 1
    #: Algorithm 1 has 0.9. Measured with the other defaults (6,000 episodes, seeds
    #: 0-2, km per collision or stall as for the bin edges): 0.95 made 0.59 / 0.46
    #: (SARSA / Q-learning) against 0.42 / 0.39, F1 with progress 0.72 / 0.69
    #: against 0.68 / 0.63; 0.97 made 0.55 / 0.53 and 0.99 0.47 / 0.48; learning
    #: rate 0.2 made 0.32 / 0.32.
    discount: float = 0.95
    epsilon: EpsilonSchedule = TABULAR_EPSILON
    num_envs: int = 128  # parallel episodes in the vector env
    #: Bin edges [m]; (len + 1) ** 7 states (4 bins -> 16,384 table rows).
    bin_edges_m: tuple[float, ...] = TABULAR_BIN_EDGES_M
    reward: RewardShaping = TABULAR_REWARD
    #: Steps of reward in each TD target before it bootstraps (``learners/nstep.py``);
    #: 1 is Algorithm 1's one-step update. Measured as for the bin edges: SARSA
    #: 0.32 -> 0.42 km per collision or stall with 3, Q-learning 0.41 -> 0.39.
    n_step: int = 3
    #: Initial Q of FORWARD, LEFT and RIGHT; STOP starts at 0 (see ``INITIAL_Q_MOVE``).
    initial_q_move: float = 0.0  # [reward units]
    #: The safety shield's margin (``deploy/shield.py``); None turns the geometric shield off.
    shield_margin_m: float | None = DEFAULT_SHIELD_MARGIN_M  # [m]
    #: Also block walkers hidden in the gaps between the cones (about 0.76 m kept
    #: clear ahead instead of 0.43 m): no walker is ever touched, but a policy
    #: trained without it stalls wherever the roads are narrow.
    shield_blind_gaps: bool = False
    #: The shield's margin for LEFT and RIGHT; None: ``shield_margin_m``. A smaller one
    #: lets a car the margin has stopped close to something turn away from it.
    shield_turn_margin_m: float | None = None  # [m]
    #: The older single-distance safety stop, kept so runs trained with it read back
    #: as they were; 0: off. Not used together with ``shield_margin_m``.
    safety_stop_m: float = SAFETY_STOP_OFF  # [m]
    #: Train with the recovery manoeuvres above the behaviour policy, as the car drives
    #: (``deploy/recovery.py``): a trapped car turns away instead of ending its episode stuck.
    recovery: bool = True
    #: The recovery's ``idle_s`` [s] in training and in the exported model (its other
    #: settings are the car's defaults, ``deploy/recovery.py``).
    recovery_idle_s: float = 6.0  # [s]

    def validate(self) -> None:
        _check_shield(self.shield_margin_m, self.safety_stop_m, self.shield_blind_gaps,
                      self.shield_turn_margin_m)  # fmt: skip
        _check_unit("learning_rate", self.learning_rate)
        _check_unit("discount", self.discount)
        _check_positive("num_envs", self.num_envs)
        _check_n_step(self.n_step)
        _check_recovery(self.recovery, self.recovery_idle_s)
        self.epsilon.validate()
        self.reward.validate()
        validate_edges(self.bin_edges_m)

    def run_config_fields(self) -> dict[str, Any]:
        """What a run's ``config.json`` repeats at top level: ``bin_edges`` [m]."""
        return {"bin_edges": [float(e) for e in self.bin_edges_m]}

    @staticmethod
    def check_run_config(config: dict[str, Any]) -> None:
        """ConfigError unless ``config["bin_edges"]`` are valid bin edges."""
        validate_edges(config.get("bin_edges"))


@dataclass(frozen=True)
class MlpHyperparameters:
    """MLP-SARSA (paper, Section II-B and Table 2) with a replay buffer."""

    #: Adam step size (Table 2 says 0.9: see module doc); 3e-4 learned faster
    #: than 1e-3 over 3,000 episodes, and Huber loss learned slower than MSE.
    learning_rate: float = 3e-4
    #: Table 2 says 0.1 (see module doc). A car that must see a corner or a
    #: dead end coming needs a horizon of tens of steps: with the driving reward,
    #: 0.99 against 0.9 (seed 0, urban, held-out drives) made a median 0.83 km
    #: of collision-free progress against 0.35 km over 6,000 episodes and
    #: 0.71 km against 0.62 km over 17,500, at 0.35 against 0.47 collisions per
    #: km. (The tabular learners take 0.95: at 0.99, before the stall cost,
    #: SARSA learned to park.)
    discount: float = 0.99
    epsilon: EpsilonSchedule = EpsilonSchedule(start=0.1, end=0.0, decay_episodes=500)
    #: Parallel episodes; with one gradient step per vector step, 64 ran ~2.5x
    #: the env steps/s of 32 and learned about as well per episode.
    num_envs: int = 64
    hidden: int = 256  # Table 2
    batch_size: int = 64  # Table 2
    buffer_size: int = 10_000  # Table 2, transitions
    #: Crashes are kept apart in a buffer of their own, and this share of every
    #: minibatch is drawn from it (0: plain uniform replay, as Table 2).
    crash_fraction: float = 0.0
    crash_buffer_size: int = 10_000  # [transitions]
    learning_starts: int = 1_000  # [transitions] before the first gradient step
    train_every: int = 1  # [vector steps] between rounds of gradient steps
    gradient_steps: int = 1  # gradient steps per round
    target_update_every: int = 250  # [gradient steps] between target-network copies
    #: "mse" (Section II-B) or "huber" (quadratic within 1 Q-unit of 100, i.e.
    #: 100 reward units, linear beyond, so rare -500 surprises do not swamp a step).
    loss: str = "mse"
    #: Anneal the step size linearly to ``lr_floor`` of its start over the
    #: run's iterations, so late updates refine rather than overwrite: without
    #: it the trailing F1 swung between 0.27 and 0.45 over 17,500 episodes;
    #: with it a 6,000-episode run ended at 0.57 (1e-3 annealed: 0.52).
    lr_anneal: bool = True
    lr_floor: float = 0.05
    torch_threads: int = 1
    reward: RewardShaping = DRIVING_REWARD
    #: Steps of reward in each TD target before it bootstraps (``learners/nstep.py``);
    #: 1: the paper's one-step SARSA target.
    n_step: int = 1
    #: Initial Q of FORWARD, LEFT and RIGHT (the output biases); STOP starts at 0.
    initial_q_move: float = 0.0  # [reward units]
    #: Factor on the last layer's initial weights: small, so the biases' prior
    #: decides the first actions rather than the random weights.
    output_init_gain: float = 1.0
    #: The safety shield's margin (``deploy/shield.py``); None turns the geometric shield off.
    shield_margin_m: float | None = DEFAULT_SHIELD_MARGIN_M  # [m]
    #: Also block walkers hidden in the gaps between the cones (about 0.76 m kept
    #: clear ahead instead of 0.43 m): no walker is ever touched. Where it leaves the
    #: car no move, the recovery manoeuvres turn it away (docs/training.md has the
    #: figures with and without).
    shield_blind_gaps: bool = True
    #: The shield's margin for LEFT and RIGHT; None: ``shield_margin_m``. A smaller one
    #: lets a car the margin has stopped close to something turn away from it.
    shield_turn_margin_m: float | None = None  # [m]
    #: The older single-distance safety stop, kept so runs trained with it read back
    #: as they were; 0: off. Not used together with ``shield_margin_m``.
    safety_stop_m: float = SAFETY_STOP_OFF  # [m]
    #: Train with the recovery manoeuvres above the behaviour policy, as the car drives
    #: (``deploy/recovery.py``): a trapped car turns away instead of ending its episode stuck.
    recovery: bool = True
    #: The recovery's ``idle_s`` [s] in training and in the exported model (its other
    #: settings are the car's defaults, ``deploy/recovery.py``).
    recovery_idle_s: float = 20.0  # [s]

    def validate(self) -> None:
        _check_shield(self.shield_margin_m, self.safety_stop_m, self.shield_blind_gaps,
                      self.shield_turn_margin_m)  # fmt: skip
        if not 0.0 < self.learning_rate <= 10.0:
            raise ConfigError(f"learning_rate must be in (0, 10], got {self.learning_rate}")
        _check_unit("discount", self.discount)
        self.epsilon.validate()
        self.reward.validate()
        for name in ("num_envs", "hidden", "batch_size", "buffer_size", "train_every",
                     "gradient_steps", "crash_buffer_size"):  # fmt: skip
            _check_positive(name, getattr(self, name))
        for name in ("target_update_every", "torch_threads"):
            _check_positive(name, getattr(self, name))
        _check_n_step(self.n_step)
        _check_recovery(self.recovery, self.recovery_idle_s)
        if self.learning_starts < 0:
            raise ConfigError(f"learning_starts must be >= 0, got {self.learning_starts}")
        _check_unit("crash_fraction", self.crash_fraction)
        if self.loss not in ("mse", "huber"):
            raise ConfigError(f"loss must be 'mse' or 'huber', got {self.loss!r}")
        if self.batch_size > self.buffer_size:
            raise ConfigError("batch_size must not exceed buffer_size")

    def run_config_fields(self) -> dict[str, Any]:
        """Nothing beyond ``hyperparameters`` goes into ``config.json``."""
        return {}

    @staticmethod
    def check_run_config(config: dict[str, Any]) -> None:
        """``config.json`` holds nothing of MLP-SARSA's outside ``hyperparameters``."""


#: Preset name -> hyperparameters. The tabular learners use Algorithm 1's learning
#: rate and discount under both presets; ``paper`` drops the reward shaping, the safety shield,
#: the n-step returns and the recovery manoeuvres, and keeps the bin edges it has always had.
TABULAR_PRESETS: dict[str, TabularHyperparameters] = {
    "default": TabularHyperparameters(),
    "paper": TabularHyperparameters(
        discount=0.9,
        reward=PAPER_REWARD,
        shield_margin_m=None,
        n_step=1,
        bin_edges_m=PAPER_BIN_EDGES_M,
        recovery=False,
    ),
}
MLP_PRESETS: dict[str, MlpHyperparameters] = {
    "default": MlpHyperparameters(),
    # Table 2, literally, and the paper's reward
    "paper": MlpHyperparameters(
        learning_rate=0.9,
        discount=0.1,
        reward=PAPER_REWARD,
        shield_margin_m=None,
        shield_blind_gaps=False,
        recovery=False,
    ),
}


Hyperparameters = TabularHyperparameters | MlpHyperparameters


def _check_shield(
    margin_m: float | None, stop_m: float, blind_gaps: bool, turn_margin_m: float | None
) -> None:
    if not isinstance(blind_gaps, bool):
        raise ConfigError(f"shield_blind_gaps must be true or false, got {blind_gaps!r}")
    if margin_m is not None:
        check_margin_m(margin_m)
    if turn_margin_m is not None:
        if margin_m is None:
            raise ConfigError("shield_turn_margin_m needs shield_margin_m: it is its turns' part")
        check_margin_m(turn_margin_m, "shield_turn_margin_m")
    ok = isinstance(stop_m, (int, float)) and not isinstance(stop_m, bool)
    if not ok or not math.isfinite(stop_m) or not 0.0 <= stop_m < RANGE_MAX_M:
        raise ConfigError(
            f"safety_stop_m must be a number of metres in [0, {RANGE_MAX_M:g}), got {stop_m!r}"
        )
    if margin_m is not None and stop_m > SAFETY_STOP_OFF:
        raise ConfigError("shield_margin_m and safety_stop_m are two safety rules: set one")


def _check_unit(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise ConfigError(f"{name} must be in [0, 1], got {value}")


def _check_recovery(on: bool, idle_s: float) -> None:
    if not isinstance(on, bool):
        raise ConfigError(f"recovery must be true or false, got {on!r}")
    ok = isinstance(idle_s, (int, float)) and not isinstance(idle_s, bool)
    if not ok or not math.isfinite(idle_s) or not 0.0 < idle_s <= 600.0:
        raise ConfigError(f"recovery_idle_s must be seconds in (0, 600], got {idle_s!r}")


def _check_n_step(value: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= MAX_N_STEP:
        raise ConfigError(f"n_step must be an integer in [1, {MAX_N_STEP}], got {value!r}")


def _check_positive(name: str, value: int) -> None:
    if not isinstance(value, int) or value <= 0:
        raise ConfigError(f"{name} must be a positive integer, got {value!r}")


def hyperparameters_to_json(hp: Hyperparameters) -> dict[str, Any]:
    """A JSON-ready dict of ``hp`` (tuples become lists)."""
    out = dataclasses.asdict(hp)
    if "bin_edges_m" in out:
        out["bin_edges_m"] = [float(e) for e in out["bin_edges_m"]]
    return out


H = TypeVar("H", TabularHyperparameters, MlpHyperparameters)


def hyperparameters_from_json(cls: type[H], data: Any, source: str, algo: str) -> H:
    """Rebuild ``algo``'s hyperparameters ``cls`` from JSON, or raise ConfigError naming ``source``."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: 'hyperparameters' must be an object")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{source}: unknown hyperparameters for {algo}: {', '.join(unknown)}")
    kwargs = dict(data)
    try:
        if "epsilon" in kwargs:
            kwargs["epsilon"] = EpsilonSchedule(**kwargs["epsilon"])
        # A config.json written before reward shaping existed trained on the paper's reward.
        kwargs["reward"] = RewardShaping(**kwargs["reward"]) if "reward" in kwargs else PAPER_REWARD
        # ... one written before the safety stop existed trained without it, and one
        # written before the geometric shield existed trained with its stop alone.
        kwargs.setdefault("safety_stop_m", SAFETY_STOP_OFF)
        kwargs.setdefault("shield_margin_m", None)
        kwargs.setdefault("shield_blind_gaps", False)
        kwargs.setdefault("shield_turn_margin_m", None)
        kwargs.setdefault("n_step", 1)  # ... and one written before n-step returns, on one step
        # ... and one written before the recovery manoeuvres, without them.
        kwargs.setdefault("recovery", False)
        kwargs.setdefault("recovery_idle_s", RecoveryConfig.idle_s)
        if "bin_edges_m" in kwargs:
            kwargs["bin_edges_m"] = tuple(float(e) for e in kwargs["bin_edges_m"])
        hp = cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{source}: bad hyperparameters: {exc}") from None
    try:
        hp.validate()
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return hp
