"""Seeded fault injection for the device emulator: the injector and its counters.

A :class:`FaultInjector` applies a
:class:`~echodrive.firmware_bridge.device.fault_spec.FaultSpec` with its own
random generator, seeded apart from the world's, so faults never change the
simulated world's trajectory. Every injected fault is counted in
:class:`FaultCounters` so tests can compare what the host detected with what
the emulator did.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from echodrive.firmware_bridge.device.fault_spec import FaultSpec
from echodrive.firmware_bridge.messages import NO_ECHO_MM, SensorStatus
from echodrive.layout import NUM_SENSORS

#: Added to the emulator seed to seed the fault generator, so the fault stream
#: is independent of the world's stream even for the same ``--seed``.
FAULT_STREAM_KEY = 0x0FA17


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
    missed_pings: int = 0  # pings made to miss (the device then holds or times out)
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

    def missed_pings(self) -> list[bool]:
        """Which of this sweep's pings miss (``miss=P``); none without that fault."""
        if self.spec.miss_p <= 0:
            return [False] * NUM_SENSORS
        missed = (self._rng.random(NUM_SENSORS) < self.spec.miss_p).tolist()
        self.counters.missed_pings += sum(missed)
        return missed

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
