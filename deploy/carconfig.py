"""The per-car settings of the on-car runtime, read from a small TOML file.

Every field has a default, so a car that matches the simulator needs no file
at all. A file overrides only what differs on that car: motor trim and
inversion, the duty per action and manoeuvre, the recovery's settings, the
watchdog and reconnect timing, the sensor angles the model must have been
trained for. Unknown keys are errors, so a
typo never silently leaves a default in place. The schema is documented in
docs/runtime.md and shown in full in deploy/car.example.toml.
"""

from __future__ import annotations

import functools
import math
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path

from echodrive.deploy.recovery_config import RecoveryConfig
from echodrive.errors import ConfigError
from echodrive.layout import (
    DEFAULT_MOTION_DUTY_PERMILLE,
    NUM_SENSORS,
    SENSOR_ANGLES_DEG,
    Action,
    Motion,
    sensor_layout,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

MAX_DUTY_PERMILLE = 1000  # [permille] full duty, the wire format's int16 limit
#: The motions a car config gives duties for: every Motion but MANUAL.
DUTY_MOTIONS: tuple[Motion, ...] = tuple(Motion)[: len(DEFAULT_MOTION_DUTY_PERMILLE)]
TRIM_MIN = 0.5  # [-] smallest per-motor duty scale accepted
TRIM_MAX = 1.5  # [-] largest per-motor duty scale accepted
WEB_TOKEN_MIN_CHARS = 16  # the live page's token: long enough not to be guessed on a LAN


@dataclass(frozen=True)
class MotorConfig:
    """One motor: a duty scale to make the car drive straight, and its polarity.

    ``trim`` multiplies every duty sent to this motor (a motor that runs fast
    gets a trim below 1.0); ``inverted`` flips the sign for a motor wired or
    mounted backwards.
    """

    trim: float = 1.0  # [-] duty scale, TRIM_MIN..TRIM_MAX
    inverted: bool = False

    def apply(self, duty_permille: int) -> int:
        """The duty actually sent: trimmed, rounded, clipped, sign-flipped if inverted."""
        duty = round(duty_permille * self.trim)
        duty = max(-MAX_DUTY_PERMILLE, min(MAX_DUTY_PERMILLE, duty))
        return -duty if self.inverted else duty


@dataclass(frozen=True)
class RuntimeTiming:
    """Timing of the control loop's safety and recovery behaviour, and its telemetry limits."""

    #: No valid sensor frame for this long -> command STOP.
    watchdog_timeout_s: float = 0.2  # [s]
    #: First reconnect delay after the port vanishes; doubles per failed attempt.
    reconnect_backoff_initial_s: float = 0.05  # [s]
    #: Largest reconnect delay, so a returning port is found within ~1 s.
    reconnect_backoff_max_s: float = 0.5  # [s]
    #: Period of the one-line status log.
    status_period_s: float = 10.0  # [s]
    #: Telemetry is fsynced this often (0: after every record), bounding what a
    #: power cut can lose without putting an SD-card fsync in every cycle.
    telemetry_fsync_period_s: float = 1.0  # [s]
    #: The telemetry file is rotated when it reaches this size (FILE ->
    #: FILE.rotated-1 -> FILE.rotated-2 ..., names logrotate never makes), so a
    #: car that runs for weeks cannot fill its SD card.
    telemetry_max_mb: float = 50.0  # [MB] (10^6 bytes); 0: never rotate
    #: Rotated files kept besides the current one; older ones are deleted.
    telemetry_keep_files: int = 3  # [files]


@dataclass(frozen=True)
class CarConfig:
    """Everything the runtime needs to know about one car.

    ``duty_permille[m]`` is the (left, right) duty for ``Motion(m)`` before
    trim and inversion, for the four actions and the recovery manoeuvres; the
    defaults drive as the simulator's car does (``echodrive.drive``). Four
    pairs (the actions only) take the manoeuvres' defaults.

    ``recovery`` switches the recovery manoeuvres on or off
    (``deploy/recovery.py``); ``recovery_settings`` overrides some of the
    settings the model brings (:attr:`RecoveryConfig.TUNABLE`).
    """

    name: str = "car"
    sensor_angles_deg: tuple[float, ...] = SENSOR_ANGLES_DEG  # [deg]
    duty_permille: tuple[tuple[int, int], ...] = DEFAULT_MOTION_DUTY_PERMILLE  # [permille]
    left: MotorConfig = field(default_factory=MotorConfig)
    right: MotorConfig = field(default_factory=MotorConfig)
    timing: RuntimeTiming = field(default_factory=RuntimeTiming)
    recovery: bool = True
    recovery_settings: tuple[tuple[str, float], ...] = ()
    web_token: str | None = None  # the live page's token; None: a fresh one each start

    def __post_init__(self) -> None:
        if len(self.duty_permille) == len(Action):  # the actions only: manoeuvres' defaults
            pairs = (*self.duty_permille, *DEFAULT_MOTION_DUTY_PERMILLE[len(Action) :])
            object.__setattr__(self, "duty_permille", pairs)
        _check_config(self)

    @functools.cached_property
    def wire_duty_permille(self) -> tuple[tuple[int, int], ...]:
        """(left, right) duty [permille] to put on the wire, per Motion: trimmed and inverted."""
        return tuple((self.left.apply(lt), self.right.apply(rt)) for lt, rt in self.duty_permille)

    def recovery_config(self, brought: RecoveryConfig) -> RecoveryConfig:
        """The settings a model brought, with this car's overrides."""
        return brought.overridden(**dict(self.recovery_settings))

    def expected_layout(self) -> dict:
        """The sensor layout a model must have to drive this car (for ``load_policy``)."""
        layout = sensor_layout()
        layout["num_sensors"] = len(self.sensor_angles_deg)
        layout["sensor_angles_deg"] = list(self.sensor_angles_deg)
        return layout


def _check_config(cfg: CarConfig) -> None:
    """Raise ConfigError naming the first field that is out of its allowed range."""
    if len(cfg.sensor_angles_deg) != NUM_SENSORS:
        raise ConfigError(
            f"sensors.angles_deg: the wire protocol carries {NUM_SENSORS} sensors, "
            f"got {len(cfg.sensor_angles_deg)} angles"
        )
    for angle in cfg.sensor_angles_deg:
        if not -180.0 <= angle <= 180.0:
            raise ConfigError(f"sensors.angles_deg: {angle} is outside -180..180 deg")
    if len(cfg.duty_permille) != len(DUTY_MOTIONS):
        raise ConfigError(
            f"duty_permille: need one (left, right) pair for each of the {len(Action)} actions "
            f"and the {len(DUTY_MOTIONS) - len(Action)} manoeuvres"
        )
    for motion, pair in zip(DUTY_MOTIONS, cfg.duty_permille, strict=True):
        for duty in pair:
            if not -MAX_DUTY_PERMILLE <= duty <= MAX_DUTY_PERMILLE:
                raise ConfigError(
                    f"duty_permille.{motion.name.lower()}: {duty} is outside "
                    f"-{MAX_DUTY_PERMILLE}..{MAX_DUTY_PERMILLE} permille"
                )
    # The settings' own checks, on a stand-in car (the model brings the real one).
    RecoveryConfig(1.0, 0.1, 1.0, 1.0).overridden(**dict(cfg.recovery_settings))
    if cfg.duty_permille[Action.STOP] != (0, 0):
        raise ConfigError("duty_permille.stop: STOP must be [0, 0] so the watchdog really stops")
    for side, motor in (("left", cfg.left), ("right", cfg.right)):
        if not TRIM_MIN <= motor.trim <= TRIM_MAX:
            raise ConfigError(f"motors.{side}.trim: {motor.trim} is outside {TRIM_MIN}..{TRIM_MAX}")
    t = cfg.timing
    limits = {
        "watchdog_timeout_s": (0.02, 5.0),
        "reconnect_backoff_initial_s": (0.001, 1.0),
        "reconnect_backoff_max_s": (0.001, 1.0),
        "status_period_s": (0.1, 3600.0),
        "telemetry_fsync_period_s": (0.0, 60.0),
    }
    for name, (low, high) in limits.items():
        value = getattr(t, name)
        if not (math.isfinite(value) and low <= value <= high):
            raise ConfigError(f"runtime.{name}: {value} is outside {low}..{high} s")
    if not (
        math.isfinite(t.telemetry_max_mb)
        and (t.telemetry_max_mb == 0 or 0.01 <= t.telemetry_max_mb <= 100_000)
    ):
        raise ConfigError(
            f"runtime.telemetry_max_mb: {t.telemetry_max_mb} is outside 0.01..100000 MB (0: never rotate)"
        )
    if not 1 <= t.telemetry_keep_files <= 100:
        raise ConfigError(
            f"runtime.telemetry_keep_files: {t.telemetry_keep_files} is outside 1..100"
        )
    token = cfg.web_token
    if token is not None and not (
        len(token) >= WEB_TOKEN_MIN_CHARS
        and token.isascii()
        and token.isprintable()
        and " " not in token
    ):
        raise ConfigError(
            f"web.token: at least {WEB_TOKEN_MIN_CHARS} printable ASCII characters, no spaces"
        )
    if t.reconnect_backoff_max_s < t.reconnect_backoff_initial_s:
        raise ConfigError("runtime.reconnect_backoff_max_s must be >= reconnect_backoff_initial_s")


def load_car_config(path: str | Path | None) -> CarConfig:
    """Read a car config TOML file; ``None`` gives the defaults.

    Raises:
        ConfigError: the file is missing or unreadable, is not valid TOML, has an
            unknown key, or a value of the wrong type or out of range. The
            message names the file and the field.
    """
    if path is None:
        return CarConfig()
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: car config file not found") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read car config: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    try:
        return _from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def _from_dict(data: dict) -> CarConfig:
    """Build a CarConfig from parsed TOML, checking every key and type."""
    _no_unknown(
        data, "", {"car", "sensors", "motors", "duty_permille", "runtime", "recovery", "web"}
    )
    kwargs: dict = {}
    car = _table(data, "car")
    _no_unknown(car, "car", {"name"})
    if "name" in car:
        kwargs["name"] = _typed(car["name"], str, "car.name")
    sensors = _table(data, "sensors")
    _no_unknown(sensors, "sensors", {"angles_deg"})
    if "angles_deg" in sensors:
        angles = _typed(sensors["angles_deg"], list, "sensors.angles_deg")
        kwargs["sensor_angles_deg"] = tuple(
            _number(a, f"sensors.angles_deg[{i}]") for i, a in enumerate(angles)
        )
    motors = _table(data, "motors")
    _no_unknown(motors, "motors", {"left", "right"})
    for side in ("left", "right"):
        motor = _table(motors, side, f"motors.{side}")
        _no_unknown(motor, f"motors.{side}", {"trim", "inverted"})
        kwargs[side] = MotorConfig(
            trim=_number(motor.get("trim", 1.0), f"motors.{side}.trim"),
            inverted=_typed(motor.get("inverted", False), bool, f"motors.{side}.inverted"),
        )
    duty = _table(data, "duty_permille")
    names = {m.name.lower(): m for m in DUTY_MOTIONS}
    _no_unknown(duty, "duty_permille", set(names))
    pairs = list(DEFAULT_MOTION_DUTY_PERMILLE)
    for name, motion in names.items():
        if name in duty:
            pairs[motion] = _duty_pair(duty[name], f"duty_permille.{name}")
    kwargs["duty_permille"] = tuple(pairs)
    recovery = _table(data, "recovery")
    _no_unknown(recovery, "recovery", {"enabled", *RecoveryConfig.TUNABLE})
    kwargs["recovery"] = _typed(recovery.get("enabled", True), bool, "recovery.enabled")
    kwargs["recovery_settings"] = tuple(
        (k, _number(v, f"recovery.{k}")) for k, v in recovery.items() if k != "enabled"
    )
    web = _table(data, "web")
    _no_unknown(web, "web", {"token"})
    if "token" in web:
        kwargs["web_token"] = _typed(web["token"], str, "web.token")
    runtime = _table(data, "runtime")
    timing_names = {f.name for f in fields(RuntimeTiming)}
    _no_unknown(runtime, "runtime", timing_names)
    kwargs["timing"] = RuntimeTiming(
        **{
            k: _integer(v, f"runtime.{k}") if k in _INT_TIMING else _number(v, f"runtime.{k}")
            for k, v in runtime.items()
        }
    )
    return CarConfig(**kwargs)


#: The [runtime] keys that are counts, not measures.
_INT_TIMING = frozenset({"telemetry_keep_files"})


def _integer(value, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{where} must be an integer, got {value!r}")
    return value


def _no_unknown(table: dict, where: str, allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(
            f"unknown key {prefix}{unknown[0]} (allowed here: {', '.join(sorted(allowed))})"
        )


def _table(data: dict, key: str, where: str | None = None) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise ConfigError(f"{where or key} must be a table ([{where or key}])")
    return value


def _typed(value, kind: type, where: str):
    if not isinstance(value, kind):
        raise ConfigError(f"{where} must be a {kind.__name__}, got {value!r}")
    return value


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{where} must be finite, got {value!r}")
    return float(value)


def _duty_pair(value, where: str) -> tuple[int, int]:
    ok = isinstance(value, list) and len(value) == 2
    if not ok or any(isinstance(v, bool) or not isinstance(v, int) for v in value):
        raise ConfigError(f"{where} must be [left, right] integer permille, got {value!r}")
    return (value[0], value[1])
