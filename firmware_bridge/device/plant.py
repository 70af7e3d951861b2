"""What the emulated device measures: the HC-SR04 sweep (the motors follow ``echodrive.drive``).

The sweep model turns the simulator's readings [m] into the ranges [mm] and
status bits firmware reports, and fires the sensors in an order that keeps
neighbours' pings apart. The drive model that turns two wheel duties into
the simulator's twist is the car's own, shared with the simulator.
"""

from __future__ import annotations

import numpy as np

from echodrive.drive import DriveModel
from echodrive.firmware_bridge.fields import NO_ECHO_BIT
from echodrive.firmware_bridge.messages import MIN_RANGE_MM, NO_ECHO_MM, SensorStatus
from echodrive.layout import DEFAULT_DUTY_PERMILLE, NO_ECHO_M, RANGE_MIN_M, Action
from echodrive.sim import CONTROL_PERIOD_S

__all__ = [
    "FIRING_GROUPS",
    "MIN_CROSSTALK_GAP_S",
    "SLOT_S",
    "sweep_from_obs",
    "warm_up_world",
]

#: HC-SR04 firing schedule (realtime): three slots per sweep; each slot fires
#: sensors at least 75 degrees apart together, and angular neighbours are
#: always in different slots, so their pings are at least one slot
#: (33.3 ms >= 29 ms) apart, also across sweeps. One sweep per control period.
FIRING_GROUPS: tuple[tuple[int, ...], ...] = ((0, 3, 6), (1, 4), (2, 5))
SLOT_S = CONTROL_PERIOD_S / len(FIRING_GROUPS)  # [s] 33.3 ms between firing slots
MIN_CROSSTALK_GAP_S = 0.029  # [s] HC-SR04: neighbours' pings at least this far apart
_MIN_READING_M = float(np.float32(RANGE_MIN_M))  # [m] the sim's float32 2 cm
_OK = int(SensorStatus.OK)
_NO_ECHO_TIMEOUT = int(SensorStatus.NO_ECHO | SensorStatus.TIMEOUT)


def sweep_from_obs(obs: np.ndarray) -> tuple[list[int], list[int], int]:
    """Simulator readings [m] -> (ranges [mm], status, readings clamped) as firmware reports them.

    The sim quantises to whole centimetres, so ``mm = 10 * cm`` exactly and
    the host's ``float32(mm / 1000)`` gives back the very same float32.
    4.0 m means no echo: NO_ECHO_MM with the NO_ECHO bit. A reading the
    HC-SR04 cannot produce (inside the 2 cm blind zone, or NaN) is clamped as
    firmware would (blind zone -> 20 mm; NaN -> no echo with TIMEOUT) and
    counted, since it means the world model misbehaved.
    """
    ranges: list[int] = []
    status: list[int] = []
    clamped = 0
    for x in obs.tolist():
        if x >= NO_ECHO_M:
            ranges.append(NO_ECHO_MM)
            status.append(NO_ECHO_BIT)
        elif x >= _MIN_READING_M:
            ranges.append(round(x * 100.0) * 10)
            status.append(_OK)
        elif x == x:  # below the blind zone
            clamped += 1
            ranges.append(MIN_RANGE_MM)
            status.append(_OK)
        else:  # NaN
            clamped += 1
            ranges.append(NO_ECHO_MM)
            status.append(_NO_ECHO_TIMEOUT)
    return ranges, status, clamped


def warm_up_world(scenario: str, seed: int, drive: DriveModel) -> None:
    """Run a throw-away world for two steps, so its numba kernels are compiled.

    numba compiles on first use; on a fresh install that takes seconds. A
    device does this before it announces its port, so a host that was told
    the port never waits on a compiler. A separate world keeps the device's
    own episodes untouched.
    """
    from echodrive.sim import UrbanEnv

    probe = UrbanEnv(scenario, max_steps=2)
    try:
        probe.reset(seed=seed)
        probe.step_twist(*drive.twist(*DEFAULT_DUTY_PERMILLE[Action.FORWARD]))
        probe.step_twist(*drive.twist(*DEFAULT_DUTY_PERMILLE[Action.LEFT]))
    finally:
        probe.close()
