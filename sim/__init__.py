"""The paper's urban obstacle world: headless numpy/numba physics, pygame drawing apart.

Public API (see the modules for details):

- ``ScenarioConfig``, ``get_scenario(name)``: typed scenario settings; ``"urban"``
  is the default (paper, Figure 1).
- ``UrbanEnv``: a Gymnasium ``Env``; ``step(action)`` and ``step_twist(v, omega)``.
- ``UrbanVectorEnv``: the native numpy-vectorised batch with autoreset.
- ``ACTION_TWIST``: ``(4, 2)`` array of (speed [m/s], turn rate [rad/s]) per action.

Importing this package registers ``echodrive/Urban-v0`` with Gymnasium.
"""
