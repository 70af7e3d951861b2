"""The simulated world a device lives in, for the emulator and for the firmware on simavr alike.

One ``UrbanEnv``, the drive model that turns wheel duties into its twist,
and the run's episodes: episode ``i`` resets the world with seed
``seed + i`` (the rule of ``echodrive evaluate --seeds``), finished episodes
are labelled by :mod:`echodrive.sim.outcomes`, and the episode and step
budgets of the run end it. The world's kernels are compiled before the
device announces its port (:func:`~.plant.warm_up_world`).
"""

from __future__ import annotations

import threading

import numpy as np

from echodrive.drive import DriveModel
from echodrive.firmware_bridge.device.config import EmulatorConfig
from echodrive.firmware_bridge.device.plant import warm_up_world
from echodrive.firmware_bridge.device.report import EpisodeRecord
from echodrive.sim import UrbanEnv
from echodrive.sim.outcomes import outcome_of

__all__ = ["DeviceWorld"]


class DeviceWorld:
    """The world of one device run (see the module docstring).

    Args:
        config: The run's seed, scenario, episode length and budgets.
        render_mode: ``"human"`` to draw it with pygame, else None.
    """

    def __init__(self, config: EmulatorConfig, render_mode: str | None = None) -> None:
        self.config = config
        self.env = UrbanEnv(config.scenario, max_steps=config.max_steps, render_mode=render_mode)
        cfg = self.env.scenario
        self.drive = DriveModel.for_car(cfg.ego_speed_mps, cfg.turn_rate_radps)
        warm_up_world(config.scenario, config.seed, self.drive)
        self.steps = 0  # world steps in all episodes
        self._step_budget = config.steps
        self.finished = threading.Event()  # a budget is spent
        self._episodes: list[EpisodeRecord] = []
        self._lock = threading.Lock()  # summaries are read from other threads
        self.obs = np.zeros(0, dtype=np.float32)  # the readings [m] of the current state
        self.episode_seed = config.seed
        self._begin()

    @property
    def episodes(self) -> list[EpisodeRecord]:
        """The finished episodes so far (a copy)."""
        with self._lock:
            return list(self._episodes)

    def _begin(self) -> None:
        self.episode_seed = self.config.seed + len(self._episodes)
        self.obs, _ = self.env.reset(seed=self.episode_seed)

    def step(self, left_permille: float, right_permille: float) -> None:
        """One control period at these wheel duties; a finished episode starts the next."""
        obs, _, terminated, truncated, info = self.env.step_twist(
            *self.drive.twist(left_permille, right_permille)
        )
        self.obs = obs
        self.steps += 1
        cfg = self.config
        if terminated or truncated:
            record = EpisodeRecord(
                seed=self.episode_seed,
                outcome=outcome_of(info["collision"] if terminated else None),
                steps=info["step"],
                distance_m=info["distance_m"],
            )
            with self._lock:
                self._episodes.append(record)
            if cfg.episodes is not None and len(self._episodes) >= cfg.episodes:
                self.finished.set()
                return
            self._begin()
        if self.steps_spent:
            self.finished.set()

    @property
    def steps_spent(self) -> bool:
        """The step budget is spent (the device then waits for its host to leave)."""
        return self._step_budget is not None and self.steps >= self._step_budget

    def drop_step_budget(self) -> None:
        """Serve on past the step budget (the episode budget still holds)."""
        self._step_budget = None
        if self.config.episodes is None or len(self._episodes) < self.config.episodes:
            self.finished.clear()

    def close(self) -> None:
        self.env.close()
