"""The safety stop: STOP whenever something is close ahead, whatever the policy chose.

Part of every trained policy: the behaviour policy in training, each learner's
greedy policy in evaluation, and the loaded model on the car (its distance is
in the model file's metadata). Any sensor within ``SAFETY_STOP_MAX_ANGLE_DEG``
of the heading (-60, -30, 0, 30 and 60 degrees) reading below ``stop_m``
turns the action into STOP. Turning still moves the car a step, and walkers
never step into a standing car, so STOP is the safe action that close. The
+-75 degree sensors are left out: a car keeping its lane has the border
0.8 m off them, and what they see is beside the car, not in its path.

numpy and the layout only: on the car's path.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from echodrive.errors import ConfigError
from echodrive.layout import RANGE_MAX_M, SENSOR_ANGLES_DEG, Action

#: Sensors this far off the heading or less watch the car's path.
SAFETY_STOP_MAX_ANGLE_DEG = 60.0  # [deg]
#: Indices of those sensors (1..5: -60, -30, 0, 30, 60 degrees).
SAFETY_STOP_SENSORS: tuple[int, ...] = tuple(
    i for i, a in enumerate(SENSOR_ANGLES_DEG) if abs(a) <= SAFETY_STOP_MAX_ANGLE_DEG
)
#: The default distance: inside one 0.28 m step of FORWARD (or a turn) from contact.
DEFAULT_SAFETY_STOP_M = 0.25  # [m]
SAFETY_STOP_OFF = 0.0  # [m] the value that turns the safety stop off


def check_safety_stop_m(value: object) -> float:
    """``value`` as a float if it is a valid distance in ``[0, RANGE_MAX_M)`` [m], else ConfigError."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or not 0.0 <= value < RANGE_MAX_M:
        raise ConfigError(
            f"safety_stop_m must be a number of metres in [0, {RANGE_MAX_M:g}), got {value!r}"
        )
    return float(value)


def apply_safety_stop(ranges_m: np.ndarray, actions: np.ndarray, stop_m: float) -> np.ndarray:
    """``actions`` ``(N,)`` with STOP where a reading of ``ranges_m`` ``(N, 7)`` [m] is too close.

    Too close: any of ``SAFETY_STOP_SENSORS`` below ``stop_m`` [m], compared in
    float32 as the car's loaded policy reads ranges; ``stop_m`` of 0 leaves every
    action as it was. Returns a new array of the actions' dtype.
    """
    actions = np.asarray(actions)
    if stop_m <= SAFETY_STOP_OFF:
        return actions.copy()
    ahead = np.asarray(ranges_m, dtype=np.float32)[:, SAFETY_STOP_SENSORS]
    near = (ahead < np.float32(stop_m)).any(axis=1)
    return np.where(near, actions.dtype.type(Action.STOP), actions)


def too_close(reading_m: Sequence[float], stop_m: float) -> bool:
    """Whether one ``(7,)`` reading [m] triggers the safety stop (the car's per-cycle test).

    The same rule as :func:`apply_safety_stop` for float32 readings, without
    numpy's per-element cost.
    """
    if stop_m <= SAFETY_STOP_OFF:
        return False
    limit = float(np.float32(stop_m))  # the float32 comparison of apply_safety_stop
    return any(reading_m[i] < limit for i in SAFETY_STOP_SENSORS)
