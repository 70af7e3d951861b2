"""Gymnasium environments over the compiled batch world.

- :class:`UrbanEnv`: one car, the Gymnasium ``Env`` contract to the letter.
- :class:`UrbanVectorEnv`: N cars stepped by one compiled call (no Python loop
  over environments), with Gymnasium's next-step autoreset or same-step
  autoreset (``info["final_obs"]`` then holds the finished episodes' last
  observations).

Both are registered as ``echodrive/Urban-v0`` (``gymnasium.make`` and
``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")``).
A seed ``s`` given to the vector env seeds environment ``i`` with ``s + i``,
and those environments follow exactly the trajectories of ``UrbanEnv``
reset with the same seeds, episode after episode.

Both return the same ``info`` keys, a value per car (``UrbanEnv``) or an
array with one entry per environment (``UrbanVectorEnv``):

- ``"collision"``: what the car touched, a :class:`~echodrive.sim.outcomes.Collision`
  (int8 codes in the vector env): ``NONE`` (0), ``OBSTACLE`` (1, a vehicle
  or a walker) or ``BORDER`` (2); ``Collision(code).kind`` is ``None``,
  ``"obstacle"`` or ``"border"``;
- ``"distance_m"``: distance driven in this episode [m] (the odometer);
- ``"progress_m"``: this step's progress [m]: the displacement's component
  along the tangent of the nearest lane route, negative against it
  (``sim/progress.py``); 0 on a reset;
- ``"episode_progress_m"``: the sum of ``progress_m`` over this episode [m];
- ``"step"``: steps taken in this episode.

After a step that ends an episode these describe the finished episode, also
under same-step autoreset, where ``"final_obs"`` (vector env only) holds the
finished episodes' last observations.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from echodrive.drive import DriveModel
from echodrive.errors import ConfigError, InvalidActionError
from echodrive.layout import MANOEUVRES, NO_ECHO_M, NUM_SENSORS, RANGE_MIN_M, Action
from echodrive.sim.outcomes import Collision
from echodrive.sim.physics import (
    AUTORESET_DISABLED,
    AUTORESET_NEXT_STEP,
    AUTORESET_SAME_STEP,
    BatchWorld,
)
from echodrive.sim.rng import seed_to_state
from echodrive.sim.scenario import DEFAULT_SCENARIO, ScenarioConfig, get_scenario

_COLLISIONS = tuple(Collision)  # code -> member, cheaper per step than Collision(code)
_AUTORESET_NAMES = {"next_step": AutoresetMode.NEXT_STEP, "same_step": AutoresetMode.SAME_STEP}
_PARALLEL_FROM = 16  # envs: below this the serial driver's lower call overhead wins


def action_twist(cfg: ScenarioConfig) -> np.ndarray:
    """(speed [m/s], turn rate [rad/s]) of every Motion with a default duty, rows in ``Motion``
    order: the four Actions, then the manoeuvres (turn on the spot, reverse).

    The rows come from the car's drive model (``echodrive.drive``) at the scenario's
    speed and turn rate, the model the device emulator drives by, so a motion
    commanded on the wire moves the simulated car exactly as an action does here.
    """
    drive = DriveModel.for_car(cfg.ego_speed_mps, cfg.turn_rate_radps)
    twist = np.array(drive.motion_twists(), dtype=np.float64)
    twist.setflags(write=False)
    return twist


ACTION_TWIST = action_twist(get_scenario(DEFAULT_SCENARIO))


def observation_space() -> spaces.Box:
    return spaces.Box(RANGE_MIN_M, NO_ECHO_M, shape=(NUM_SENSORS,), dtype=np.float32)


def _action_names(count: int) -> str:
    """``"0=FORWARD, 1=STOP, 2=LEFT or 3=RIGHT"`` (and the manoeuvres when ``count`` is 7)."""
    names = [f"{a.value}={a.name}" for a in (*Action, *MANOEUVRES)][:count]
    return ", ".join(names[:-1]) + " or " + names[-1]


def _check_action(action: Any, count: int) -> int:
    """The action as an int in ``0..count-1``, or InvalidActionError naming the value."""
    if isinstance(action, np.ndarray) and action.shape == ():
        action = action.item()
    if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)):
        raise InvalidActionError(
            f"invalid action {action!r} ({type(action).__name__}): expected an integer "
            + _action_names(count)
        )
    if not 0 <= int(action) < count:
        raise InvalidActionError(f"invalid action {action!r}: expected {_action_names(count)}")
    return int(action)


def action_count(manoeuvres: bool) -> int:
    """Size of the action space: the paper's four actions, or those and the three manoeuvres."""
    return len(Action) + (len(MANOEUVRES) if manoeuvres else 0)


def _resolve(scenario: str | ScenarioConfig, max_steps: int | None) -> ScenarioConfig:
    return (
        get_scenario(scenario) if max_steps is None else get_scenario(scenario, max_steps=max_steps)
    )


class UrbanEnv(gym.Env):
    """The paper's urban scene with one ego car and seven HC-SR04 readings as observation.

    The actions are the paper's four (``Action``); with ``manoeuvres=True`` also
    the recovery manoeuvres ``Motion.SPIN_LEFT``, ``SPIN_RIGHT`` and ``REVERSE``
    (4..6), which the real car makes with signed wheel duties.
    """

    metadata: ClassVar[dict] = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: str | ScenarioConfig = DEFAULT_SCENARIO,
        *,
        max_steps: int | None = None,
        render_mode: str | None = None,
        manoeuvres: bool = False,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(
                f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}"
            )
        self.scenario = _resolve(scenario, max_steps)
        self.render_mode = render_mode
        self.world = BatchWorld(self.scenario, 1, mode=AUTORESET_DISABLED, parallel=False)
        self.observation_space = observation_space()
        self.action_space = spaces.Discrete(action_count(manoeuvres))
        self.twist = action_twist(self.scenario)
        self._seeded = False
        self._last_collision = Collision.NONE
        self._renderer = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            states = np.array([seed_to_state(seed)])
        elif not self._seeded:
            states = np.array([seed_to_state(int(self.np_random.integers(2**63)))])
        else:
            states = None  # continue this environment's own random stream
        self._seeded = True
        self.world.reset(np.zeros(1, dtype=np.int64), states)
        self._last_collision = Collision.NONE
        if self.render_mode == "human":
            self.render()
        return self.world.obs[0].copy(), self._info()

    def step(self, action):
        a = _check_action(action, self.action_space.n)
        return self._step(self.twist[a, 0], self.twist[a, 1])

    def step_twist(self, v_mps: float, omega_radps: float):
        """Step with a continuous (speed [m/s], turn rate [rad/s]): the motor model's entry."""
        if not (np.isfinite(v_mps) and np.isfinite(omega_radps)):
            raise InvalidActionError(
                f"twist must be finite, got v={v_mps!r}, omega={omega_radps!r}"
            )
        return self._step(float(v_mps), float(omega_radps))

    def _step(self, v: float, w: float):
        if not self._seeded:
            raise gym.error.ResetNeeded("call reset() before step()")
        self.world._twist[0, 0], self.world._twist[0, 1] = v, w
        self.world.step(self.world._twist)
        w_ = self.world
        self._last_collision = _COLLISIONS[w_.collision[0]]
        if self.render_mode == "human":
            self.render()
        return (
            w_.obs[0].copy(),
            float(w_.reward[0]),
            bool(w_.terminated[0]),
            bool(w_.truncated[0]),
            self._info(),
        )

    def _info(self) -> dict:
        return {
            "collision": self._last_collision,
            "distance_m": float(self.world.dist[0]),
            "progress_m": float(self.world.step_progress[0]),
            "episode_progress_m": float(self.world.progress[0]),
            "step": int(self.world.steps[0]),
        }

    def render(self):
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or 'human'"
            )
            return None
        if self._renderer is None:
            from echodrive.sim.render import Renderer  # pygame only when drawing

            self._renderer = Renderer(
                self.world.geometry, self.scenario, human=self.render_mode == "human"
            )
        frame = self._renderer.draw(self.world, 0, self.world.obs[0], self._last_collision.kind)
        return frame if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class UrbanVectorEnv(gym.vector.VectorEnv):
    """N urban worlds stepped together by one compiled call, with autoreset.

    ``manoeuvres=True`` widens the actions to the recovery manoeuvres, as for
    :class:`UrbanEnv`.
    """

    def __init__(
        self,
        num_envs: int,
        scenario: str | ScenarioConfig = DEFAULT_SCENARIO,
        *,
        max_steps: int | None = None,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        manoeuvres: bool = False,
    ) -> None:
        if (
            isinstance(num_envs, bool)
            or not isinstance(num_envs, (int, np.integer))
            or num_envs < 1
        ):
            raise ConfigError(f"num_envs must be a positive integer, got {num_envs!r}")
        mode = _AUTORESET_NAMES.get(autoreset_mode, autoreset_mode)
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ConfigError(f"autoreset_mode {autoreset_mode!r}: use 'next_step' or 'same_step'")
        self.metadata = {"autoreset_mode": mode, "render_modes": []}
        self.render_mode = render_mode
        self.num_envs = int(num_envs)
        self.scenario = _resolve(scenario, max_steps)
        kernel_mode = (
            AUTORESET_NEXT_STEP if mode == AutoresetMode.NEXT_STEP else AUTORESET_SAME_STEP
        )
        self.world = BatchWorld(
            self.scenario, self.num_envs, mode=kernel_mode, parallel=self.num_envs >= _PARALLEL_FROM
        )
        self.single_observation_space = observation_space()
        self.single_action_space = spaces.Discrete(action_count(manoeuvres))
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.twist = action_twist(self.scenario)
        self._seeded = False

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        n = self.num_envs
        if seed is None:
            if self._seeded:
                states = None
            else:
                entropy = np.random.SeedSequence().generate_state(n, dtype=np.uint64)
                states = np.array([seed_to_state(int(e)) for e in entropy])
        else:
            seeds = (
                [seed + i for i in range(n)] if isinstance(seed, (int, np.integer)) else list(seed)
            )
            if len(seeds) != n:
                raise ConfigError(f"reset got {len(seeds)} seeds for {n} environments")
            states = np.array([seed_to_state(int(s)) for s in seeds])
            self._np_random, _ = gym.utils.seeding.np_random(seeds[0])
        self._seeded = True
        self.world.reset(np.arange(n), states)
        info = {
            "collision": np.zeros(n, dtype=np.int8),
            "distance_m": np.zeros(n),
            "progress_m": np.zeros(n),
            "episode_progress_m": np.zeros(n),
            "step": np.zeros(n, dtype=np.int64),
        }
        return self.world.obs.copy(), info

    def step(self, actions):
        a = np.asarray(actions)
        if a.shape != (self.num_envs,) or a.dtype.kind not in "iu":
            raise InvalidActionError(
                f"actions must be an integer array of shape ({self.num_envs},), "
                f"got {a.dtype} array of shape {a.shape}: {actions!r}"
            )
        count = self.single_action_space.n
        if a.size and (a.min() < 0 or a.max() >= count):
            bad = a[(a < 0) | (a >= count)][0]
            raise InvalidActionError(f"invalid action {bad!r}: expected {_action_names(count)}")
        if not self._seeded:
            raise gym.error.ResetNeeded("call reset() before step()")
        w = self.world
        w.step(self.twist[a])
        info = {
            "collision": w.collision.copy(),
            "distance_m": w.ep_dist.copy(),
            "progress_m": w.step_progress.copy(),
            "episode_progress_m": w.ep_progress.copy(),
            "step": w.ep_steps.copy(),
        }
        if self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP:
            info["final_obs"] = w.final_obs.copy()
        return w.obs.copy(), w.reward.copy(), w.terminated.copy(), w.truncated.copy(), info
