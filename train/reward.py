"""The learners' reward: the paper's, and the terms the default presets add to it."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from echodrive.errors import ConfigError
from echodrive.layout import SENSOR_ANGLES_DEG

#: Indices of the sensors within +-30 degrees of the heading (-30, 0, +30).
FRONT_SENSORS: tuple[int, ...] = tuple(i for i, a in enumerate(SENSOR_ANGLES_DEG) if abs(a) <= 30.0)


@dataclass(frozen=True)
class RewardShaping:
    """Terms the learners add to the scenario's reward; beyond the paper.

    The paper rewards +5 per step alive and -500 per crash (Section III-A,
    the scenario's ``reward_step`` and ``reward_crash``). In a world whose
    traffic yields, that pays a parked car as well as a driving one, so the
    default (``DRIVING_REWARD``) adds a term for progress along the lanes
    (``info["progress_m"]``, negative against a lane's direction) and a cost
    per step. ``--preset paper`` adds nothing.
    """

    progress_per_m: float = 0.0  # [reward / m] of progress along the lane this step
    step: float = 0.0  # [reward / step] added to every step (negative: a cost of time)
    #: A cost for coming close ahead: ``near_per_m * (near_m - r)`` for the
    #: nearest reading ``r`` [m] of the sensors within +-30 degrees of the heading
    #: (``FRONT_SENSORS``) below ``near_m`` after the step, so near misses teach
    #: what only crashes would otherwise. The side sensors are left out: a car
    #: keeping its lane has the border 0.8 m off its -75 degree sensor.
    near_m: float = 0.0  # [m]
    near_per_m: float = 0.0  # [reward / m]
    #: A cost for standing still too long: ``stall_cost`` is added each time the
    #: car completes ``stall_steps`` consecutive STOP steps (chosen, or the only
    #: action the safety shield allows), so a car that waits briefly for a gap
    #: pays nothing, and one parked where it can never move again pays it every
    #: ``stall_steps``. 0 steps: off.
    stall_steps: int = 0  # [steps]
    stall_cost: float = 0.0  # [reward]
    #: A cost for every step that ends where the safety shield allows only STOP.
    #: Every moving action needs about as much room ahead (the turns circle
    #: 2.3 m wide), so a car the shield has stopped facing a wall can never move
    #: again: without this the learners meet the wall and stay, since that costs
    #: less than a crash. A car waiting for traffic pays it too, and learns to
    #: wait farther back.
    blocked: float = 0.0  # [reward / step]

    @property
    def uses_ranges(self) -> bool:
        return self.near_m > 0.0 and self.near_per_m != 0.0

    @property
    def uses_stalls(self) -> bool:
        return self.stall_steps > 0 and self.stall_cost != 0.0

    def shaped(
        self,
        reward: np.ndarray,
        progress_m: np.ndarray,
        ranges_m: np.ndarray | None,
        still_steps: np.ndarray | None = None,
        blocked: np.ndarray | None = None,
    ) -> np.ndarray:
        """The learner's reward for one vector step.

        ``ranges_m`` are the readings the step led to; ``still_steps`` how many
        consecutive STOP steps each car has made, this one included;
        ``blocked`` which cars the step left where the shield allows only STOP.
        """
        out = reward
        if self.progress_per_m != 0.0 or self.step != 0.0:
            out = out + self.step + self.progress_per_m * np.asarray(progress_m)
        if self.uses_ranges and ranges_m is not None:
            nearest = np.asarray(ranges_m)[:, FRONT_SENSORS].min(axis=1)
            out = out - self.near_per_m * np.maximum(0.0, self.near_m - nearest)
        if self.uses_stalls and still_steps is not None:
            due = (still_steps > 0) & (still_steps % self.stall_steps == 0)
            out = out + np.where(due, self.stall_cost, 0.0)
        if self.blocked != 0.0 and blocked is not None:
            out = out + np.where(blocked, self.blocked, 0.0)
        return out

    def validate(self) -> None:
        for name in ("progress_per_m", "step", "near_m", "near_per_m", "stall_cost", "blocked"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and abs(v) <= 1e4):
                raise ConfigError(
                    f"reward {name} must be a finite number in [-1e4, 1e4], got {v!r}"
                )
        if self.near_m < 0.0:
            raise ConfigError(f"reward near_m must be >= 0, got {self.near_m}")
        if not isinstance(self.stall_steps, int) or isinstance(self.stall_steps, bool):
            raise ConfigError(f"reward stall_steps must be an integer, got {self.stall_steps!r}")
        if self.stall_steps < 0:
            raise ConfigError(f"reward stall_steps must be >= 0, got {self.stall_steps}")


#: No shaping: the paper's reward exactly.
PAPER_REWARD = RewardShaping()
#: The default shaping: 36 per metre of progress (+10 for a step of FORWARD
#: along a lane) and -5 per step, which cancels the paper's +5 for staying
#: alive, so parking earns nothing and a crash still costs 500; and -100 for
#: every 3 s (30 steps) standing still, so a car that has parked for good pays
#: for it while one that waits a moment for traffic pays little. Without a
#: progress term a car that parks is paid as well as one that drives, and the
#: learners park or circle. The stall cost, measured in urban over 6,000
#: episodes (64 drives of 6,000 steps): MLP-SARSA 0.90 -> 1.34 km per collision
#: or stall (seed 0; seed 1 1.34 -> 1.76), SARSA 0.04 -> 0.12, F1 with progress
#: 0.13 -> 0.42.
DRIVING_REWARD = RewardShaping(progress_per_m=36.0, step=-5.0, stall_steps=30, stall_cost=-100.0)
#: The tabular reward: ``DRIVING_REWARD`` and -20 for every step that ends where
#: the shield allows only STOP, so that driving up to a wall (after which the
#: car can never move) costs -400 over the horizon of the tables' discount of
#: 0.95 (-20 / (1 - 0.95)) on top of the stall cost. Measured (discount 0.9, 6,000 episodes,
#: seeds 0-2, with ``config.TABULAR_BIN_EDGES_M``): F1 with progress 0.61-0.71
#: (SARSA) and 0.63-0.66 (Q-learning) against 0.42-0.45 and 0.41-0.44 with
#: neither; -10 and -40 did no better.
TABULAR_REWARD = dataclasses.replace(DRIVING_REWARD, blocked=-20.0)
