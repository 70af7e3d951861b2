"""Seeded fault injection for the device emulator: the spec grammar, injectors, counters.

A fault spec is a comma-separated list of ``key=value`` items (grammar in
docs/emulator.md), for example ``drop=0.01,flip=0.001,stall=2:0.5``. It parses
into a frozen :class:`FaultSpec`; a :class:`FaultInjector` applies it with its
own random generator, seeded apart from the world's, so faults never change
the simulated world's trajectory. Every injected fault is counted in
:class:`FaultCounters` so tests can compare what the host detected with what
the emulator did.
"""

from __future__ import annotations

import enum
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from echodrive.errors import ConfigError
from echodrive.firmware_bridge.messages import NO_ECHO_MM, SensorStatus
from echodrive.layout import NUM_SENSORS

#: Added to the emulator seed to seed the fault generator, so the fault stream
#: is independent of the world's stream even for the same ``--seed``.
FAULT_STREAM_KEY = 0x0FA17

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
        return self.noecho_p > 0 or self.stuck_sensor is not None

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
    if key in ("drop", "flip", "noecho", "rxdrop", "rxflip"):
        attr = {"drop": "drop_p", "flip": "flip_p", "noecho": "noecho_p"}.get(key)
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
    "noecho", "stuck", "rxdrop", "rxflip", "seed",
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


# ---------------------------------------------------------------- counters


@dataclass
class FaultCounters:
    """What the injector did, by kind (the emulator's summary reports these)."""

    frames_corrupted: int = 0  # frames with at least one byte dropped or bit flipped
    bytes_dropped: int = 0
    bits_flipped: int = 0
    bursts: int = 0
    burst_bytes: int = 0
    frames_undeliverable: int = 0  # frames a correct host decoder cannot recover
    frames_delayed: int = 0
    delay_s_total: float = 0.0  # [s]
    noecho_readings: int = 0  # valid readings replaced by no-echo
    stuck_readings: int = 0  # readings of the stuck sensor served frozen
    stuck_readings_differing: int = 0  # ... of which differed from the true reading
    rx_chunks_corrupted: int = 0
    rx_bytes_dropped: int = 0
    rx_bits_flipped: int = 0
    stall_events: list[dict] = field(default_factory=list)  # {"at_s", "duration_s", "frame"}
    disconnect_events: list[dict] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------- injection


class FaultInjector:
    """Applies a :class:`FaultSpec` with its own seeded generator and counts every fault.

    Args:
        spec: The faults to inject.
        seed: The emulator's seed; the fault stream is seeded from
            ``[spec.seed or seed, FAULT_STREAM_KEY]`` so it never shares state
            with the world's generator.
    """

    def __init__(self, spec: FaultSpec, seed: int) -> None:
        self.spec = spec
        base = spec.seed if spec.seed is not None else seed
        self._rng = np.random.default_rng([int(base), FAULT_STREAM_KEY])
        self.counters = FaultCounters()
        self._stuck_value: tuple[int, int] | None = None
        #: True when the last byte put on the wire was a frame delimiter (0x00),
        #: so the next intact frame will be decoded on its own.
        self._wire_at_delimiter = True

    # -- bytes, device -> host ------------------------------------------------

    def _damage(self, data: bytes, drop_p: float, flip_p: float) -> tuple[bytes, int, int]:
        """Flip bits (per-bit ``flip_p``) then drop bytes (per-byte ``drop_p``)."""
        flips = int(self._rng.binomial(len(data) * 8, flip_p)) if flip_p > 0 else 0
        drops = int(self._rng.binomial(len(data), drop_p)) if drop_p > 0 else 0
        if flips == 0 and drops == 0:
            return data, 0, 0
        buf = bytearray(data)
        if flips:
            for bit in self._rng.choice(len(data) * 8, size=flips, replace=False):
                buf[bit >> 3] ^= 1 << (bit & 7)
        if drops:
            keep = np.ones(len(buf), dtype=bool)
            keep[self._rng.choice(len(buf), size=drops, replace=False)] = False
            buf = bytearray(np.frombuffer(bytes(buf), dtype=np.uint8)[keep].tobytes())
        return bytes(buf), drops, flips

    def corrupt_frame(self, frame: bytes) -> bytes:
        """Return the bytes to put on the wire for one encoded serial frame (with its 0x00).

        A burst of random garbage may go first; then bits are flipped and
        bytes dropped. Tracks whether the host can still decode the frame:
        only if it is intact and the wire was at a delimiter before it.
        """
        spec = self.spec
        c = self.counters
        prefix = b""
        if spec.burst_p > 0 and self._rng.random() < spec.burst_p:
            prefix = self._rng.integers(0, 256, size=spec.burst_len, dtype=np.uint8).tobytes()
            c.bursts += 1
            c.burst_bytes += len(prefix)
        body, drops, flips = self._damage(frame, spec.drop_p, spec.flip_p)
        if drops or flips:
            c.frames_corrupted += 1
            c.bytes_dropped += drops
            c.bits_flipped += flips
        at_delimiter = prefix[-1:] == b"\x00" if prefix else self._wire_at_delimiter
        if not (at_delimiter and body == frame):
            c.frames_undeliverable += 1
        wire = prefix + body
        if wire:
            self._wire_at_delimiter = wire[-1] == 0
        return wire

    def note_clean_frame(self, frame: bytes) -> None:
        """Record a frame sent without byte faults (keeps delimiter tracking right)."""
        if frame:
            self._wire_at_delimiter = frame[-1] == 0

    def wire_reset(self) -> None:
        """A fresh port: the host's decoder starts empty, as if at a delimiter."""
        self._wire_at_delimiter = True

    def wire_truncated(self) -> None:
        """A frame's tail was lost (host not reading): the next frame merges with it."""
        self._wire_at_delimiter = False

    def corrupt_payload(self, payload: bytes) -> tuple[bytes, bool, bool]:
        """Damage one CAN payload: ``(payload, dropped, corrupted)``.

        On CAN a frame is all or nothing, so a "dropped byte" loses the whole
        frame: it is dropped with probability ``1 - (1 - drop_p) ** len``.
        The caller counts undeliverable messages (a message spans frames).
        """
        spec = self.spec
        c = self.counters
        body, drops, flips = self._damage(payload, spec.drop_p, spec.flip_p)
        if drops or flips:
            c.frames_corrupted += 1
            c.bytes_dropped += drops
            c.bits_flipped += flips
        if drops:
            return payload, True, True
        return body, False, bool(flips)

    def burst_payloads(self) -> list[bytes]:
        """Garbage CAN payloads (8 random bytes each) to send before a frame, maybe none."""
        spec = self.spec
        if not (spec.burst_p > 0 and self._rng.random() < spec.burst_p):
            return []
        self.counters.bursts += 1
        self.counters.burst_bytes += 8 * spec.burst_len
        raw = self._rng.integers(0, 256, size=(spec.burst_len, 8), dtype=np.uint8)
        return [row.tobytes() for row in raw]

    def tx_delay_s(self) -> float:
        """Latency to add to the next device->host frame [s] (0 without a delay fault)."""
        spec = self.spec
        if spec.delay_ms <= 0 and spec.delay_jitter_ms <= 0:
            return 0.0
        jitter_ms = spec.delay_jitter_ms
        jitter = self._rng.uniform(-jitter_ms, jitter_ms) if jitter_ms > 0 else 0.0
        delay_s = max(0.0, spec.delay_ms + jitter) / 1000.0
        self.counters.frames_delayed += 1
        self.counters.delay_s_total += delay_s
        return delay_s

    # -- bytes, host -> device ------------------------------------------------

    def corrupt_rx(self, data: bytes) -> bytes:
        """Damage bytes the device just read from the host (rxdrop/rxflip)."""
        body, drops, flips = self._damage(data, self.spec.rx_drop_p, self.spec.rx_flip_p)
        if drops or flips:
            c = self.counters
            c.rx_chunks_corrupted += 1
            c.rx_bytes_dropped += drops
            c.rx_bits_flipped += flips
        return body

    # -- sensors ----------------------------------------------------------------

    def corrupt_readings(
        self, ranges_mm: list[int], status: list[int], elapsed_s: float, frames_sent: int
    ) -> None:
        """Apply the stuck fault, then noecho, to one sweep in place.

        The stuck sensor freezes at the true reading it had when the fault
        started; noecho then hits any sensor, the stuck one included.
        """
        spec = self.spec
        c = self.counters
        i = spec.stuck_sensor
        if i is not None and spec.stuck_at.reached(elapsed_s, frames_sent):
            if self._stuck_value is None:
                self._stuck_value = (ranges_mm[i], status[i])
            c.stuck_readings += 1
            if (ranges_mm[i], status[i]) != self._stuck_value:
                c.stuck_readings_differing += 1
            ranges_mm[i], status[i] = self._stuck_value
        if spec.noecho_p > 0:
            hits = self._rng.random(NUM_SENSORS) < spec.noecho_p
            for k in np.flatnonzero(hits):
                if ranges_mm[k] != NO_ECHO_MM:
                    c.noecho_readings += 1
                ranges_mm[k] = NO_ECHO_MM
                status[k] = int(SensorStatus.NO_ECHO)

    # -- timed events -------------------------------------------------------------

    def record_event(self, kind: str, at_s: float, duration_s: float, frame: int) -> None:
        """Log a stall or disconnect that the emulator has just carried out."""
        events = self.counters.stall_events if kind == "stall" else self.counters.disconnect_events
        events.append({"at_s": round(at_s, 6), "duration_s": round(duration_s, 6), "frame": frame})
