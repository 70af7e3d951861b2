"""Why each continuing drive ended: a census of its stalls and collisions.

Evaluation's free drives end at a collision, a stall (5 minutes without 1 m
of progress), the progress cap or the step cap. The census watches every
step of a drive (:meth:`DriveCensus.observe`) and labels a drive as it ends
(:meth:`DriveCensus.label`), so the next limit is visible in every run:

- a collision by its kind (``obstacle`` / ``border``), with the manoeuvre it
  happened in if the recovery was driving (``border_reverse``, ...);
- a stall by what filled the last :data:`WINDOW_STEPS` steps, the first that
  holds for most of them: ``standoff`` (a vehicle stands within
  :data:`NEAR_M` of the car's body and has stood for at least
  :data:`STANDOFF_S`), ``wall`` (the shield allowed only STOP),
  ``recovering`` (the recovery kept driving), ``chosen_stop`` (the policy
  chose STOP with moves allowed), ``circling`` (the car moved but made no
  progress), else ``other``.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from echodrive.deploy.shield import allowed_actions
from echodrive.layout import Action
from echodrive.sim.outcomes import Collision

__all__ = ["NEAR_M", "STANDOFF_S", "WINDOW_STEPS", "DriveCensus"]

#: Steps before a stall that say what it was (30 s).
WINDOW_STEPS = 300
#: A vehicle this near the car's body [m] (gap between the discs) can hold it up.
NEAR_M = 1.5
#: A vehicle standing at least this long [s] beside a stalled car is a standoff.
STANDOFF_S = 60.0
#: Odometer [m] over the window above which a car without progress is circling.
CIRCLING_M = 10.0
_SHARE = 0.5  # the share of the window a cause must fill
_MANOEUVRE_NAMES = {1: "spin", 2: "reverse", 3: "wait"}  # recovery.Phase values


class DriveCensus:
    """Step-by-step record of ``num_envs`` drives and the label of each as it ends.

    Args:
        driver: what drives: a batch policy, or a ``RecoveringPolicy`` (its
            recovery's phases are read).
        shield: the policy's shield table, to tell where only STOP was allowed.
        num_envs: drives side by side.
    """

    def __init__(self, driver: Any, shield: np.ndarray | None, num_envs: int) -> None:
        self.driver = driver
        self.shield = shield
        n = num_envs
        self._ring = np.zeros((4, WINDOW_STEPS, n), dtype=bool)  # wall, recovering, stop, -
        self._odo = np.zeros((WINDOW_STEPS, n))
        self._t = 0
        self._phase = np.zeros(n, dtype=np.int8)  # recovery Phase of the last step's motions
        self.labels: Counter[str] = Counter()

    def observe(self, obs_before: np.ndarray, motions: np.ndarray, odometer_m: np.ndarray) -> None:
        """One step: the readings it was decided on, the motions made, the odometers after it."""
        slot = self._t % WINDOW_STEPS
        self._t += 1
        phase = getattr(self.driver, "last_phase", None)
        self._phase = np.zeros(len(motions), np.int8) if phase is None else phase
        recovering = self._phase != 0
        if self.shield is not None:
            only_stop = allowed_actions(obs_before, self.shield).sum(axis=1) <= 1
        else:
            only_stop = np.zeros(len(motions), bool)
        chosen_stop = (np.asarray(motions) == Action.STOP) & ~only_stop & ~recovering
        self._ring[0, slot] = only_stop
        self._ring[1, slot] = recovering
        self._ring[2, slot] = chosen_stop
        self._odo[slot] = odometer_m

    def label(self, world: Any, row: int, collision: int, stalled: bool, progress_capped: bool,
              step_capped: bool) -> str:  # fmt: skip
        """The label of drive ``row`` ending now (see the module docstring); counted."""
        label = self._label(world, row, collision, stalled, progress_capped, step_capped)
        self.labels[label] += 1
        return label

    def _label(self, world, row, collision, stalled, progress_capped, step_capped) -> str:
        if collision:
            kind = Collision(collision).kind
            phase = int(self._phase[row])
            return f"{kind}_{_MANOEUVRE_NAMES[phase]}" if phase else kind
        if not stalled:
            return "20km" if progress_capped else "step_cap" if step_capped else "other"
        filled = min(self._t, WINDOW_STEPS)
        share = self._ring[:, :filled, row].mean(axis=1) if filled else np.zeros(4)
        if self._standoff(world, row):
            return "standoff"
        if share[0] >= _SHARE:
            return "wall"
        if share[1] >= _SHARE:
            return "recovering"
        if share[2] >= _SHARE:
            return "chosen_stop"
        if filled and np.ptp(self._odo[:filled, row]) > CIRCLING_M:
            return "circling"
        return "other"

    @staticmethod
    def _standoff(world: Any, row: int) -> bool:
        """A vehicle near the car's body has stood at least STANDOFF_S."""
        cfg = world.cfg
        if not cfg.num_red:
            return False
        gap = np.hypot(*(world.vehicle_xy[row] - world.ego[row, :2]).T)
        gap -= cfg.ego_radius_m + cfg.red_radius_m
        return bool(((gap < NEAR_M) & (world.vehicle_wait[row] >= STANDOFF_S)).any())
