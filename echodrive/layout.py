"""The sensor layout and action set every part of echodrive agrees on.

These are the paper's fixed choices (Section III-A/B): seven ultrasonic
sensors at -75, -60, -30, 0, 30, 60, 75 degrees and four actions. They live in
the tiny top-level package so that the simulator, the exporter, the on-car
runtime and the device emulator share one definition without the runtime
importing the simulator.

Angles are measured from the car's heading, counter-clockwise positive, so
negative angles look to the right. Sensor index 0 is the rightmost (-75 deg).
"""

from __future__ import annotations

import enum

import numpy as np

NUM_SENSORS = 7
SENSOR_ANGLES_DEG: tuple[float, ...] = (-75.0, -60.0, -30.0, 0.0, 30.0, 60.0, 75.0)  # [deg]
RANGE_MIN_M = 0.02  # [m] HC-SR04 blind zone: closer objects read as this
RANGE_MAX_M = 4.00  # [m] HC-SR04 rated range
#: Reading reported when a ping gets no echo (nothing within range): the
#: maximum range, so "nothing seen" and "far away" look alike to a policy.
NO_ECHO_M = RANGE_MAX_M  # [m]
RANGE_UNITS = "m"


class Action(enum.IntEnum):
    """The paper's four actions (Section II): the car moves at constant speed or stops."""

    FORWARD = 0
    STOP = 1
    LEFT = 2
    RIGHT = 3


ACTION_NAMES: tuple[str, ...] = tuple(a.name for a in Action)


class Motion(enum.IntEnum):
    """Every motion a MOTOR_COMMAND can ask for: the wire's action codes.

    The first four are the policy's :class:`Action` values. The car's motors
    are driven differentially with signed duties, so it can also turn on the
    spot and back up: the recovery manoeuvres (``echodrive.deploy.recovery``)
    use those when the policy is stuck. MANUAL carries duties a person chose
    (the car's live page); it has no default duty.
    """

    FORWARD = 0
    STOP = 1
    LEFT = 2
    RIGHT = 3
    SPIN_LEFT = 4  # turn on the spot, counter-clockwise
    SPIN_RIGHT = 5  # turn on the spot, clockwise
    REVERSE = 6  # straight back, slowly: no sensor looks behind the car
    MANUAL = 7  # duties from a person, any signs


MANOEUVRES: tuple[Motion, ...] = (Motion.SPIN_LEFT, Motion.SPIN_RIGHT, Motion.REVERSE)


def motion_name(code: int) -> str:
    """The name of a Motion code, ``UNKNOWN_<code>`` for one no Motion has (a foreign log)."""
    try:
        return Motion(code).name
    except ValueError:
        return f"UNKNOWN_{code}"


def sensor_layout() -> dict:
    """The layout as a JSON-ready dict, embedded in every exported model."""
    return {
        "num_sensors": NUM_SENSORS,
        "sensor_angles_deg": list(SENSOR_ANGLES_DEG),
        "range_min_m": RANGE_MIN_M,
        "range_max_m": RANGE_MAX_M,
        "no_echo_m": NO_ECHO_M,
        "units": RANGE_UNITS,
        "actions": list(ACTION_NAMES),
    }


def sensor_angles_rad() -> np.ndarray:
    """Sensor angles relative to the heading, in radians, float64 ``(7,)``."""
    return np.deg2rad(np.asarray(SENSOR_ANGLES_DEG, dtype=np.float64))


#: Default motor duty [permille] per action, (left, right), indexed by Action.
#: FORWARD drives both wheels at half duty; LEFT/RIGHT slow the inner wheel so
#: the car turns at the simulator's turn rate while keeping its speed. The
#: device emulator's drive model is calibrated so these reproduce the
#: simulator's (speed, turn rate) for each action exactly.
DEFAULT_DUTY_PERMILLE: tuple[tuple[int, int], ...] = (
    (500, 500),  # FORWARD
    (0, 0),  # STOP
    (300, 700),  # LEFT
    (700, 300),  # RIGHT
)

#: Default duty [permille] of every Motion with one, (left, right), indexed by
#: Motion: the four actions', then the manoeuvres'. SPIN_LEFT and SPIN_RIGHT
#: turn on the spot at the simulator's turn rate; REVERSE backs up at 0.5 m/s
#: (the drive model: ``echodrive.drive``).
DEFAULT_MOTION_DUTY_PERMILLE: tuple[tuple[int, int], ...] = (
    *DEFAULT_DUTY_PERMILLE,
    (-200, 200),  # SPIN_LEFT
    (200, -200),  # SPIN_RIGHT
    (-90, -90),  # REVERSE
)


def wheel_signs(motion: int) -> tuple[int, int]:
    """The signs (-1, 0, 1) of the (left, right) duties of a Motion with a default duty."""
    left, right = DEFAULT_MOTION_DUTY_PERMILLE[motion]
    return (left > 0) - (left < 0), (right > 0) - (right < 0)


def reverses_a_wheel(before: int, after: int) -> bool:
    """Whether going from Motion ``before`` to ``after`` turns a wheel from one direction
    straight to the other (which the firmware slows with a dead time at zero duty)."""
    return any(a * b < 0 for a, b in zip(wheel_signs(before), wheel_signs(after), strict=True))
