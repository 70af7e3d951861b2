"""The fault spec of the device emulator: its grammar, parsed into a frozen :class:`FaultSpec`.

A fault spec is a comma-separated list of ``key=value`` items (grammar in
docs/emulator.md), for example ``drop=0.01,flip=0.001,stall=2:0.5``.
:class:`~echodrive.firmware_bridge.device.faults.FaultInjector` applies it.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from echodrive.errors import ConfigError
from echodrive.layout import NUM_SENSORS

MAX_BURST_BYTES = 1024  # [bytes] longest garbage burst
MAX_DELAY_MS = 10_000.0  # [ms] longest injected latency
MAX_EVENT_S = 3600.0  # [s] longest stall or disconnect


class TriggerUnit(enum.IntEnum):
    """What a fault trigger counts: wall-clock seconds or sensor frames sent."""

    SECONDS = 0
    FRAMES = 1


@dataclass(frozen=True)
class Trigger:
    """When a timed fault starts: after ``value`` seconds of serving, or at sensor frame ``value``.

    Frame triggers (written ``120f``) are deterministic in lockstep; second
    triggers (``2.5`` or ``2.5s``) are measured on ``time.monotonic`` from the
    moment the emulator starts serving.
    """

    value: float
    unit: TriggerUnit = TriggerUnit.SECONDS

    def reached(self, elapsed_s: float, frames_sent: int) -> bool:
        if self.unit is TriggerUnit.FRAMES:
            return frames_sent >= self.value
        return elapsed_s >= self.value

    def __str__(self) -> str:
        return f"{int(self.value)}f" if self.unit is TriggerUnit.FRAMES else f"{self.value:g}s"


@dataclass(frozen=True)
class TimedFault:
    """A fault that starts at ``at`` and lasts ``duration_s`` of wall-clock time."""

    at: Trigger
    duration_s: float  # [s]


@dataclass(frozen=True)
class FaultSpec:
    """Every fault the emulator can inject; the default injects nothing.

    Byte faults (drop, flip, burst, delay) act on the device->host direction;
    ``rx_drop_p`` and ``rx_flip_p`` act on host->device bytes before the
    device's decoder sees them.
    """

    drop_p: float = 0.0  # per byte sent
    flip_p: float = 0.0  # per bit sent
    burst_p: float = 0.0  # per frame: a garbage burst is sent before it
    burst_len: int = 0  # [bytes] garbage bytes per burst
    delay_ms: float = 0.0  # [ms] latency added to every device->host frame
    delay_jitter_ms: float = 0.0  # [ms] uniform jitter +- around delay_ms
    stall: TimedFault | None = None  # the device freezes (no reads, no writes)
    disconnect: TimedFault | None = None  # the port disappears and returns
    noecho_p: float = 0.0  # per reading: the ping reports no echo
    miss_p: float = (
        0.0  # per reading: the ping misses (no echo pulse); the device holds or times out
    )
    stuck_sensor: int | None = None  # sensor index whose reading freezes
    stuck_at: Trigger = Trigger(0.0, TriggerUnit.FRAMES)
    rx_drop_p: float = 0.0  # per byte received
    rx_flip_p: float = 0.0  # per bit received
    seed: int | None = None  # fault generator seed; default: the emulator's seed

    @property
    def tx_bytes_faulty(self) -> bool:
        return self.drop_p > 0 or self.flip_p > 0 or self.burst_p > 0

    @property
    def rx_bytes_faulty(self) -> bool:
        return self.rx_drop_p > 0 or self.rx_flip_p > 0

    @property
    def sensors_faulty(self) -> bool:
        return self.noecho_p > 0 or self.miss_p > 0 or self.stuck_sensor is not None

    def to_string(self) -> str:
        """The spec in the grammar :func:`parse_fault_spec` reads (round trip)."""
        items: list[str] = []
        for key, attr in (("drop", "drop_p"), ("flip", "flip_p")):
            if getattr(self, attr):
                items.append(f"{key}={getattr(self, attr):g}")
        if self.burst_p:
            items.append(f"burst={self.burst_p:g}:{self.burst_len}")
        if self.delay_ms or self.delay_jitter_ms:
            items.append(f"delay={self.delay_ms:g}:{self.delay_jitter_ms:g}")
        if self.stall:
            items.append(f"stall={self.stall.at}:{self.stall.duration_s:g}")
        if self.disconnect:
            items.append(f"disconnect_at={self.disconnect.at}:{self.disconnect.duration_s:g}")
        if self.noecho_p:
            items.append(f"noecho={self.noecho_p:g}")
        if self.miss_p:
            items.append(f"miss={self.miss_p:g}")
        if self.stuck_sensor is not None:
            items.append(f"stuck={self.stuck_sensor}:{self.stuck_at}")
        for key, attr in (("rxdrop", "rx_drop_p"), ("rxflip", "rx_flip_p")):
            if getattr(self, attr):
                items.append(f"{key}={getattr(self, attr):g}")
        if self.seed is not None:
            items.append(f"seed={self.seed}")
        return ",".join(items)


# ---------------------------------------------------------------- parsing


def _range_error(key: str, what: str, kind: str, lo: float, hi: float, text: str) -> ConfigError:
    message = f"{what} must be {kind} in [{lo:g}, {hi:g}], got {text!r}"
    return ConfigError(f"fault spec: {key}: {message}")


def _number(key: str, text: str, lo: float, hi: float, what: str) -> float:
    """Parse one float field, or raise ConfigError naming the field and its range."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (lo <= value <= hi):  # also rejects nan
        raise _range_error(key, what, "a number", lo, hi, text)
    return value


def _integer(key: str, text: str, lo: int, hi: int, what: str) -> int:
    """Parse one integer field, or raise ConfigError naming the field and its range."""
    try:
        value = int(text)
    except ValueError:
        raise _range_error(key, what, "an integer", lo, hi, text) from None
    if not (lo <= value <= hi):
        raise _range_error(key, what, "an integer", lo, hi, text)
    return value


def _probability(key: str, text: str) -> float:
    return _number(key, text, 0.0, 1.0, "probability")


def _parts(key: str, value: str, least: int, most: int, form: str) -> list[str]:
    parts = value.split(":")
    if not (least <= len(parts) <= most) or any(p == "" for p in parts):
        raise ConfigError(f"fault spec: {key}: expected {key}={form}, got {key}={value!r}")
    return parts


def _trigger(key: str, text: str) -> Trigger:
    """``12.5`` / ``12.5s`` seconds since serving started, or ``300f`` sensor frames."""
    if text.endswith("f"):
        frames = _integer(key, text[:-1], 0, 2**31, "frame trigger")
        return Trigger(float(frames), TriggerUnit.FRAMES)
    number = text[:-1] if text.endswith("s") else text
    return Trigger(_number(key, number, 0.0, MAX_EVENT_S, "start time [s]"), TriggerUnit.SECONDS)


def _timed(key: str, value: str) -> TimedFault:
    at, duration = _parts(key, value, 2, 2, "AT:DURATION_S")
    seconds = duration[:-1] if duration.endswith("s") else duration
    dur = _number(key, seconds, 0.0, MAX_EVENT_S, "duration [s]")
    if dur <= 0:
        raise ConfigError(f"fault spec: {key}: duration [s] must be > 0, got {duration!r}")
    return TimedFault(_trigger(key, at), dur)


def _parse_item(key: str, value: str, fields: dict) -> None:
    if key in ("drop", "flip", "noecho", "miss", "rxdrop", "rxflip"):
        attr = {"drop": "drop_p", "flip": "flip_p", "noecho": "noecho_p", "miss": "miss_p"}.get(key)
        attr = attr or {"rxdrop": "rx_drop_p", "rxflip": "rx_flip_p"}[key]
        fields[attr] = _probability(key, value)
    elif key == "burst":
        p, length = _parts(key, value, 2, 2, "P:LEN")
        fields["burst_p"] = _probability(key, p)
        fields["burst_len"] = _integer(key, length, 1, MAX_BURST_BYTES, "burst length [bytes]")
    elif key == "delay":
        parts = _parts(key, value, 1, 2, "MS[:JITTER_MS]")
        delay = _number(key, parts[0], 0.0, MAX_DELAY_MS, "delay [ms]")
        jitter = _number(key, parts[1], 0.0, delay, "jitter [ms]") if len(parts) == 2 else 0.0
        fields["delay_ms"], fields["delay_jitter_ms"] = delay, jitter
    elif key in ("stall", "disconnect_at"):
        fields["stall" if key == "stall" else "disconnect"] = _timed(key, value)
    elif key == "stuck":
        parts = _parts(key, value, 1, 2, "SENSOR[:AT]")
        fields["stuck_sensor"] = _integer(key, parts[0], 0, NUM_SENSORS - 1, "sensor index")
        if len(parts) == 2:
            fields["stuck_at"] = _trigger(key, parts[1])
    elif key == "seed":
        fields["seed"] = _integer(key, value, 0, 2**63 - 1, "seed")
    else:
        raise ConfigError(f"fault spec: unknown fault {key!r}; allowed: {', '.join(FAULT_KEYS)}")


FAULT_KEYS = (
    "drop", "flip", "burst", "delay", "stall", "disconnect_at",
    "noecho", "miss", "stuck", "rxdrop", "rxflip", "seed",
)  # fmt: skip


def parse_fault_spec(text: str | None) -> FaultSpec:
    """Parse ``--faults`` text into a :class:`FaultSpec`; ConfigError on anything malformed.

    An empty string or ``none`` means no faults. Each key may appear once.
    """
    text = (text or "").strip()
    if text in ("", "none"):
        return FaultSpec()
    fields: dict = {}
    seen: set[str] = set()
    for item in text.split(","):
        key, sep, value = item.strip().partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key or not value:
            raise ConfigError(f"fault spec: expected comma-separated KEY=VALUE items, got {item!r}")
        if key in seen:
            raise ConfigError(f"fault spec: {key} given more than once")
        seen.add(key)
        _parse_item(key, value, fields)
    return FaultSpec(**fields)
