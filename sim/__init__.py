"""The paper's urban obstacle world: headless numpy/numba physics, pygame drawing apart.

Public API (see the modules for details):

- ``ScenarioConfig``, ``get_scenario(name)``: typed scenario settings;
  ``DEFAULT_SCENARIO`` (``"urban"``) is the paper's Figure 1.
- ``UrbanEnv``: a Gymnasium ``Env``; ``step(action)`` and ``step_twist(v, omega)``.
- ``UrbanVectorEnv``: the native numpy-vectorised batch with autoreset.
- ``ACTION_TWIST``: ``(7, 2)`` array of (speed [m/s], turn rate [rad/s]) per ``Motion``
  with a default duty: the four actions, then the manoeuvres (``echodrive.drive``).
- ``Collision``, ``Outcome``, ``outcome_of``, ``f1_score``: how episodes end
  and the paper's F1 (``outcomes.py``).

The environments load on first use (numba compiles the kernels then), so
importing this package, its scenarios or its outcomes stays cheap; that is
how the device emulator and the HIL report share ``outcomes.py`` without
the physics. ``import echodrive`` (and so this package) registers
``echodrive/Urban-v0`` with Gymnasium.
"""

from __future__ import annotations

import importlib
from typing import Any

from echodrive.sim.outcomes import Collision, Outcome, f1_score, outcome_of
from echodrive.sim.scenario import (
    CONTROL_PERIOD_S,
    DEFAULT_SCENARIO,
    EGO_SPEED_MPS,
    SCENARIOS,
    ScenarioConfig,
    get_scenario,
    scenario_hash,
)

TURN_RATE_RADPS = ScenarioConfig().turn_rate_radps  # [rad/s] of the default scenario

#: Names served by ``echodrive.sim.env``, imported when first asked for.
_ENV_NAMES = ("ACTION_TWIST", "UrbanEnv", "UrbanVectorEnv", "action_twist")

__all__ = [
    "ACTION_TWIST",
    "CONTROL_PERIOD_S",
    "DEFAULT_SCENARIO",
    "EGO_SPEED_MPS",
    "SCENARIOS",
    "TURN_RATE_RADPS",
    "Collision",
    "Outcome",
    "ScenarioConfig",
    "UrbanEnv",
    "UrbanVectorEnv",
    "action_twist",
    "f1_score",
    "get_scenario",
    "outcome_of",
    "scenario_hash",
]


def __getattr__(name: str) -> Any:
    if name in _ENV_NAMES:
        return getattr(importlib.import_module("echodrive.sim.env"), name)
    raise AttributeError(f"module 'echodrive.sim' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
