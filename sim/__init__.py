"""The paper's urban obstacle world: headless numpy/numba physics, pygame drawing apart.

Public API (see the modules for details):

- ``ScenarioConfig``, ``get_scenario(name)``: typed scenario settings; ``"urban"``
  is the default (paper, Figure 1).
- ``UrbanEnv``: a Gymnasium ``Env``; ``step(action)`` and ``step_twist(v, omega)``.
- ``UrbanVectorEnv``: the native numpy-vectorised batch with autoreset.
- ``ACTION_TWIST``: ``(4, 2)`` array of (speed [m/s], turn rate [rad/s]) per action.

Importing this package registers ``echodrive/Urban-v0`` with Gymnasium.
"""

from echodrive.sim.env import ACTION_TWIST, COLLISION_NAMES, UrbanEnv, UrbanVectorEnv, action_twist
from echodrive.sim.scenario import (
    CONTROL_PERIOD_S,
    EGO_SPEED_MPS,
    SCENARIOS,
    ScenarioConfig,
    get_scenario,
    scenario_hash,
)

TURN_RATE_RADPS = ScenarioConfig().turn_rate_radps  # [rad/s] of the default scenario

__all__ = [
    "ACTION_TWIST",
    "COLLISION_NAMES",
    "CONTROL_PERIOD_S",
    "EGO_SPEED_MPS",
    "SCENARIOS",
    "TURN_RATE_RADPS",
    "ScenarioConfig",
    "UrbanEnv",
    "UrbanVectorEnv",
    "action_twist",
    "get_scenario",
    "scenario_hash",
]


def _register() -> None:
    import gymnasium

    if "echodrive/Urban-v0" not in gymnasium.registry:
        gymnasium.register(
            id="echodrive/Urban-v0",
            entry_point="echodrive.sim.env:UrbanEnv",
            vector_entry_point="echodrive.sim.env:UrbanVectorEnv",
        )


_register()
