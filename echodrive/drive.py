"""The car's drive model: two signed wheel duties -> (speed, turn rate).

One model serves every place the ego car moves: the simulator's action table
(``echodrive.sim.env.action_twist``), the vector env, and the device
emulator, which turns each MOTOR_COMMAND's duties into the world's twist. So
every motion the wire can command exists in all three, turning on the spot
and reversing included, and they agree step for step.

Stdlib and the layout only: the car's runtime may import it.
"""

from __future__ import annotations

from dataclasses import dataclass

from echodrive.layout import DEFAULT_DUTY_PERMILLE, DEFAULT_MOTION_DUTY_PERMILLE, Action

__all__ = ["DriveModel"]


@dataclass(frozen=True)
class DriveModel:
    """Differential drive: wheel speed proportional to duty, no slip, no motor lag.

    ``v = (l + r) / sum_ref * v_ref`` and ``omega = (r - l) / diff_ref * omega_ref``,
    with the references taken from the FORWARD and LEFT rows of
    :data:`~echodrive.layout.DEFAULT_DUTY_PERMILLE`, so FORWARD's duties give
    exactly ``(v_ref, 0)`` and LEFT's exactly ``(v_ref, omega_ref)`` (the
    ratios are exactly +-1 or 0), and any other pair a continuous twist:
    negative speeds back up, opposite duties turn on the spot. Physically:
    full duty drives a wheel at ``2 * v_ref * 1000 / sum_ref`` m/s and the
    wheel track is ``v_wheel_max * diff_ref / 1000 / omega_ref``.
    """

    sum_ref_permille: int
    v_ref_mps: float  # [m/s] speed of FORWARD, LEFT and RIGHT
    diff_ref_permille: int
    omega_ref_radps: float  # [rad/s] turn rate of LEFT (counter-clockwise)

    @classmethod
    def for_car(cls, speed_mps: float, turn_rate_radps: float) -> DriveModel:
        """The model whose default duties drive at ``speed_mps`` and turn at ``turn_rate_radps``."""
        fl, fr = DEFAULT_DUTY_PERMILLE[Action.FORWARD]
        ll, lr = DEFAULT_DUTY_PERMILLE[Action.LEFT]
        return cls(fl + fr, float(speed_mps), lr - ll, float(turn_rate_radps))

    def twist(self, left_permille: float, right_permille: float) -> tuple[float, float]:
        """(speed [m/s], turn rate [rad/s], counter-clockwise positive) for two wheel duties."""
        v = (left_permille + right_permille) / self.sum_ref_permille * self.v_ref_mps
        omega = (right_permille - left_permille) / self.diff_ref_permille * self.omega_ref_radps
        return v, omega

    def motion_twists(self) -> tuple[tuple[float, float], ...]:
        """The twist of every Motion with a default duty, indexed by Motion (MANUAL has none)."""
        return tuple(self.twist(*duty) for duty in DEFAULT_MOTION_DUTY_PERMILLE)

    @property
    def wheel_speed_max_mps(self) -> float:
        return 2.0 * self.v_ref_mps * 1000.0 / self.sum_ref_permille

    @property
    def track_m(self) -> float:
        return self.wheel_speed_max_mps * self.diff_ref_permille / 1000.0 / self.omega_ref_radps
