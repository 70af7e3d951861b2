"""The recovery manoeuvres' settings, and where an exported model keeps them.

:class:`RecoveryConfig` holds the trigger, manoeuvre and hand-back settings
of ``deploy/recovery.py`` and the car they move. It travels in an exported
model's metadata under :data:`RECOVERY_KEY`, and the car's config may
override its :attr:`RecoveryConfig.TUNABLE` fields. Standard library only.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from echodrive.errors import ConfigError, ModelFormatError
from echodrive.layout import RANGE_MAX_M

__all__ = ["RECOVERY_KEY", "RecoveryConfig", "recovery_of"]

#: Metadata key of the recovery's settings in an exported model (``deploy/model_format.py``).
RECOVERY_KEY = "recovery"


@dataclass(frozen=True)
class RecoveryConfig:
    """The recovery's trigger, manoeuvres and hand-back, and the car they move.

    The car's fields (``radius_m``, ``period_s``, ``spin_rate_radps``,
    ``reverse_speed_mps``, ``beam_width_deg``) come from the model it drives
    with: the simulator's car in training, the exported model's metadata on
    the car. The rest can be overridden in the car's config.
    """

    radius_m: float  # [m] the car as a disc; the sensors sit on its rim
    period_s: float  # [s] one control period: one sweep of the sensors
    spin_rate_radps: float  # [rad/s] of SPIN_LEFT and SPIN_RIGHT
    reverse_speed_mps: float  # [m/s] of REVERSE (magnitude)
    beam_width_deg: float = 15.0  # [deg] full cone of one sensor
    blocked_s: float = 1.0  # [s] of only STOP allowed before the car spins
    idle_s: float = 20.0  # [s] standing with moves allowed before the car spins
    idle_turn_rad: float = math.pi / 2  # [rad] an idle car turns at least this far
    clear_m: float = 0.8  # [m] the five front sensors must read beyond this to hand back
    spin_max_s: float | None = None  # [s] longest spin; None: one full turn
    reverse_m: float = 0.5  # [m] longest reverse
    margin_m: float = 0.15  # [m] a reverse keeps this from everything the spin saw
    wait_s: float = 2.0  # [s] standing still before the next spin when nothing helped

    #: Fields the car's config may override (the rest describe the car itself).
    TUNABLE = (
        "blocked_s", "idle_s", "idle_turn_rad", "clear_m", "spin_max_s", "reverse_m", "margin_m",
        "wait_s",
    )  # fmt: skip

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name == "spin_max_s":
                continue
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not ok or not math.isfinite(value) or value < 0:
                raise ConfigError(f"recovery.{f.name} must be a number >= 0, got {value!r}")
        for name in ("radius_m", "period_s", "spin_rate_radps", "reverse_speed_mps"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"recovery.{name} must be > 0, got {getattr(self, name)!r}")
        if self.clear_m >= RANGE_MAX_M:
            raise ConfigError(f"recovery.clear_m must be below {RANGE_MAX_M} m")

    def steps(self, seconds: float) -> int:
        """``seconds`` as whole control periods (at least 1)."""
        return max(1, round(seconds / self.period_s))

    @property
    def spin_steps(self) -> int:
        full = 2.0 * math.pi / self.spin_rate_radps
        return self.steps(full if self.spin_max_s is None else self.spin_max_s)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: object, source: str) -> RecoveryConfig:
        """The config in ``data`` (``to_json``'s dict); ConfigError naming ``source``."""
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: recovery must be an object of its settings")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"{source}: unknown recovery setting(s) {', '.join(unknown)}")
        try:
            return cls(**data)
        except TypeError as exc:
            raise ConfigError(f"{source}: recovery: {exc}") from None
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    def overridden(self, **changes: Any) -> RecoveryConfig:
        """A copy with some :attr:`TUNABLE` settings changed (the car's config)."""
        bad = sorted(set(changes) - set(self.TUNABLE))
        if bad:
            raise ConfigError(f"recovery: {', '.join(bad)} cannot be set; use {self.TUNABLE}")
        return replace(self, **changes)


def recovery_of(metadata: dict[str, Any], path: object) -> RecoveryConfig | None:
    """The recovery settings a model file brings (None: exported without them)."""
    if RECOVERY_KEY not in metadata:
        return None
    try:
        return RecoveryConfig.from_json(metadata[RECOVERY_KEY], f"metadata field {RECOVERY_KEY!r}")
    except ConfigError as exc:
        raise ModelFormatError(f"{path}: {exc}") from None
