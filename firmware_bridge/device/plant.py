"""What the emulated device drives and measures: the motors' drive model and the HC-SR04 sweep.

The drive model turns two wheel duties into the simulator's twist; the sweep
model turns the simulator's readings [m] into the ranges [mm] and status bits
firmware reports, and fires the sensors in an order that keeps neighbours'
pings apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from echodrive.errors import ConfigError
from echodrive.firmware_bridge.fields import NO_ECHO_BIT
from echodrive.firmware_bridge.messages import MIN_RANGE_MM, NO_ECHO_MM, SensorStatus
from echodrive.layout import DEFAULT_DUTY_PERMILLE, NO_ECHO_M, RANGE_MIN_M, Action
from echodrive.sim import CONTROL_PERIOD_S

__all__ = [
    "FIRING_GROUPS",
    "MIN_CROSSTALK_GAP_S",
    "SLOT_S",
    "DriveModel",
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


@dataclass(frozen=True)
class DriveModel:
    """Differential drive: wheel speed proportional to duty, no slip, no motor lag.

    ``v = (l + r) / sum_ref * v_ref`` and ``omega = (r - l) / diff_ref * omega_ref``,
    with the references taken from the FORWARD and LEFT rows of
    :data:`~echodrive.layout.DEFAULT_DUTY_PERMILLE` and the simulator's twist
    table, so those duties give the table's (speed, turn rate) bit for bit
    (the ratios are exactly +-1 or 0) and other duties a continuous twist.
    Physically: full duty drives a wheel at ``2 * v_ref * 1000 / sum_ref``
    m/s and the wheel track is ``v_wheel_max * diff_ref / 1000 / omega_ref``.
    """

    sum_ref_permille: int
    v_ref_mps: float  # [m/s]
    diff_ref_permille: int
    omega_ref_radps: float  # [rad/s]

    @classmethod
    def calibrated(cls, twist: np.ndarray) -> DriveModel:
        """Fit to the simulator's ``(4, 2)`` twist table; ConfigError if the table is not a
        differential drive the default duties can reproduce exactly."""
        fl, fr = DEFAULT_DUTY_PERMILLE[Action.FORWARD]
        ll, lr = DEFAULT_DUTY_PERMILLE[Action.LEFT]
        model = cls(fl + fr, float(twist[Action.FORWARD, 0]), lr - ll, float(twist[Action.LEFT, 1]))
        for action in Action:
            got = model.twist(*DEFAULT_DUTY_PERMILLE[action])
            want = (float(twist[action, 0]), float(twist[action, 1]))
            if got != want:
                raise ConfigError(
                    f"drive model: duty {DEFAULT_DUTY_PERMILLE[action]} gives {got} for "
                    f"{action.name}, the simulator wants {want}"
                )
        return model

    def twist(self, left_permille: int, right_permille: int) -> tuple[float, float]:
        """(speed [m/s], turn rate [rad/s], counter-clockwise positive) for two wheel duties."""
        v = (left_permille + right_permille) / self.sum_ref_permille * self.v_ref_mps
        omega = (right_permille - left_permille) / self.diff_ref_permille * self.omega_ref_radps
        return v, omega

    @property
    def wheel_speed_max_mps(self) -> float:
        return 2.0 * self.v_ref_mps * 1000.0 / self.sum_ref_permille

    @property
    def track_m(self) -> float:
        return self.wheel_speed_max_mps * self.diff_ref_permille / 1000.0 / self.omega_ref_radps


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
