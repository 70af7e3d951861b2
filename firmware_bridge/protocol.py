"""The serial wire protocol between the car computer and the microcontroller.

A frame on the wire is ``COBS(header | payload | crc) 0x00``:

* header: protocol version (uint8), message type (uint8, :class:`MsgType`) and
  an 8-bit sequence number that each sender counts per message type;
* payload: the message's fields, little-endian, fixed length per type;
* crc: CRC-16/GENIBUS (``crc.py``) of header and payload, high byte first.

``docs/protocol.md`` has the byte tables; ``test_vectors.json`` has frames as
hex with their fields. :func:`encode` refuses anything it cannot send exactly;
:class:`FrameDecoder` takes any bytes, never raises, returns only frames that
pass every check and counts why the others were dropped.

This module is on the car's runtime path: stdlib and echodrive only.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import operator
import struct
from collections.abc import Callable
from dataclasses import dataclass, field

from echodrive.errors import ProtocolError
from echodrive.firmware_bridge.cobs import cobs_decode, cobs_encode
from echodrive.firmware_bridge.crc import CRC_NAME, crc16
from echodrive.firmware_bridge.messages import (
    MAX_RANGE_MM,
    MIN_RANGE_MM,
    NO_ECHO_MM,
    PROTOCOL_VERSION,
    DeviceStatus,
    FaultFlags,
    Heartbeat,
    Message,
    MotorCommand,
    MsgType,
    SensorFrame,
    SensorStatus,
    WatchdogState,
)
from echodrive.layout import NUM_SENSORS, Action

__all__ = [
    "CRC_NAME",
    "DELIMITER",
    "MAX_FRAME_BYTES",
    "SENSOR_FRAME_BYTES",
    "DecoderStats",
    "FrameDecoder",
    "Reject",
    "decode_frame",
    "encode",
    "frame_bytes",
    "frame_from_body",
    "sensor_frame_bytes",
    "wire_time_s",
]

DELIMITER = b"\x00"
HEADER_BYTES = 3  # version, type, seq
CRC_BYTES = 2
#: Largest frame on the wire, COBS overhead and delimiter included [bytes].
#: Bounds the decoder's buffer; every v1 message fits with room to grow.
MAX_FRAME_BYTES = 64
#: Largest COBS-encoded frame without its delimiter [bytes].
MAX_ENCODED_BYTES = MAX_FRAME_BYTES - 1
#: Largest payload an encoder may send [bytes] (frames < 254 bytes cost one COBS byte).
MAX_PAYLOAD_BYTES = MAX_ENCODED_BYTES - 1 - HEADER_BYTES - CRC_BYTES

UART_BITS_PER_BYTE = 10  # 8N1: start bit, 8 data bits, stop bit


class Reject(enum.IntEnum):
    """Why the decoder dropped a frame; each has a counter in :class:`DecoderStats`."""

    FRAMING = 1  # not valid COBS, or shorter than header + CRC
    CRC = 2
    VERSION = 3
    UNKNOWN_TYPE = 4
    LENGTH = 5  # payload length wrong for the message type
    VALUE = 6  # CRC good but a field is outside its documented range
    OVERSIZE = 7


@dataclass(frozen=True)
class _Layout:
    """How one message type sits in a frame."""

    msg_type: MsgType
    cls: type
    payload: struct.Struct
    fields: tuple[tuple[str, int, int], ...]  # (field, min, max) encoder width checks
    to_args: Callable[[Message], tuple]
    from_args: Callable[[int, tuple], Message]
    problem: Callable[[Message], str | None]
    # Derived once: the decoder reads them per frame, and an IntEnum hashes slowly.
    code: int = field(init=False)
    decoded_bytes: int = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "code", int(self.msg_type))
        object.__setattr__(self, "decoded_bytes", HEADER_BYTES + self.payload.size + CRC_BYTES)


_RANGE_OK = frozenset(range(MIN_RANGE_MM, MAX_RANGE_MM + 1)) | {NO_ECHO_MM}
_STATUS_MASK = sum(int(flag) for flag in SensorStatus)  # every defined status bit
_NO_ECHO_BIT = int(SensorStatus.NO_ECHO)  # plain int: IntFlag arithmetic is slow
_STATUS_OK = frozenset(range(_STATUS_MASK + 1))
_HAS_NO_ECHO_BIT = frozenset(v for v in range(256) if v & _NO_ECHO_BIT)
_FAULT_MASK = sum(int(flag) for flag in FaultFlags)  # every defined fault bit
_ACTIONS = frozenset(int(a) for a in Action)
_WATCHDOG_STATES = frozenset(int(s) for s in WatchdogState)
_PERMILLE_MAX = 1000  # [permille] full duty
_U8, _U16, _U32 = 0xFF, 0xFFFF, 0xFFFF_FFFF


def _sensor_problem(m: SensorFrame) -> str | None:
    """What breaks the valid values of docs/protocol.md, or None; shared by encode and decode."""
    if not _RANGE_OK.issuperset(m.ranges_mm):
        i, v = next((i, v) for i, v in enumerate(m.ranges_mm) if v not in _RANGE_OK)
        return (
            f"ranges_mm[{i}]={v} is outside {MIN_RANGE_MM}..{MAX_RANGE_MM} mm "
            f"and not NO_ECHO_MM ({NO_ECHO_MM})"
        )
    if not _STATUS_OK.issuperset(m.status):
        i, v = next((i, v) for i, v in enumerate(m.status) if v not in _STATUS_OK)
        return f"status[{i}]=0x{v:02X} has bits outside SensorStatus (mask 0x{_STATUS_MASK:02X})"
    if not _HAS_NO_ECHO_BIT.isdisjoint(m.status):
        ranges = m.ranges_mm
        for i, s in enumerate(m.status):
            if s & _NO_ECHO_BIT and ranges[i] != NO_ECHO_MM:
                return f"status[{i}] says NO_ECHO but ranges_mm[{i}]={ranges[i]}, not {NO_ECHO_MM}"
    return None


def _motor_problem(m: MotorCommand) -> str | None:
    """Like :func:`_sensor_problem`, for MOTOR_COMMAND."""
    if m.action not in _ACTIONS:
        return f"action={m.action} is not an Action (0..{len(_ACTIONS) - 1})"
    for name in ("left_permille", "right_permille"):
        v = getattr(m, name)
        if not -_PERMILLE_MAX <= v <= _PERMILLE_MAX:
            return f"{name}={v} is outside -{_PERMILLE_MAX}..{_PERMILLE_MAX} permille"
    return None


def _status_problem(m: DeviceStatus) -> str | None:
    """Like :func:`_sensor_problem`, for DEVICE_STATUS."""
    if m.fault_flags & ~_FAULT_MASK:
        return (
            f"fault_flags=0x{m.fault_flags:04X} has bits outside FaultFlags "
            f"(mask 0x{_FAULT_MASK:04X})"
        )
    if m.watchdog not in _WATCHDOG_STATES:
        return f"watchdog={m.watchdog} is not a WatchdogState"
    return None


_N = NUM_SENSORS
_LAYOUTS: dict[int, _Layout] = {
    layout.code: layout
    for layout in (
        _Layout(
            MsgType.SENSOR_RANGES,
            SensorFrame,
            struct.Struct(f"<I{_N}H{_N}B"),
            (("ranges_mm", 0, _U16), ("status", 0, _U8), ("device_time_us", 0, _U32)),
            lambda m: (m.device_time_us, *m.ranges_mm, *m.status),
            lambda seq, a: SensorFrame(a[1 : 1 + _N], a[1 + _N :], a[0], seq),
            _sensor_problem,
        ),
        _Layout(
            MsgType.MOTOR_COMMAND,
            MotorCommand,
            struct.Struct("<BBhh"),
            (
                ("action", 0, _U8),
                ("left_permille", -0x8000, 0x7FFF),
                ("right_permille", -0x8000, 0x7FFF),
                ("answers_seq", 0, _U8),
            ),
            lambda m: (m.action, m.answers_seq, m.left_permille, m.right_permille),
            lambda seq, a: MotorCommand(a[0], a[2], a[3], a[1], seq),
            _motor_problem,
        ),
        _Layout(
            MsgType.HEARTBEAT,
            Heartbeat,
            struct.Struct("<I"),
            (("uptime_ms", 0, _U32),),
            lambda m: (m.uptime_ms,),
            lambda seq, a: Heartbeat(a[0], seq),
            lambda m: None,
        ),
        _Layout(
            MsgType.DEVICE_STATUS,
            DeviceStatus,
            struct.Struct("<HHHHIB"),
            (
                ("firmware_version", 0, _U16),
                ("fault_flags", 0, _U16),
                ("watchdog", 0, _U8),
                ("crc_errors", 0, _U16),
                ("framing_errors", 0, _U16),
                ("commands_received", 0, _U32),
            ),
            lambda m: (
                m.firmware_version,
                m.fault_flags,
                m.crc_errors,
                m.framing_errors,
                m.commands_received,
                m.watchdog,
            ),
            lambda seq, a: DeviceStatus(a[0], a[1], a[5], a[2], a[3], a[4], seq),
            _status_problem,
        ),
    )
}
_BY_CLASS = {layout.cls: layout for layout in _LAYOUTS.values()}
assert all(layout.payload.size <= MAX_PAYLOAD_BYTES for layout in _LAYOUTS.values())


def frame_bytes(msg_type: MsgType) -> int:
    """On-wire size of one frame of ``msg_type`` [bytes], COBS byte and delimiter included."""
    return _LAYOUTS[msg_type].decoded_bytes + 1 + len(DELIMITER)


def sensor_frame_bytes() -> int:
    """On-wire size of one SENSOR_RANGES frame [bytes] (32 in protocol v1)."""
    return frame_bytes(MsgType.SENSOR_RANGES)


SENSOR_FRAME_BYTES = sensor_frame_bytes()  # [bytes]


def wire_time_s(n_bytes: int, baud: int) -> float:
    """Time to send ``n_bytes`` over an 8N1 UART at ``baud`` [s]."""
    return n_bytes * UART_BITS_PER_BYTE / baud


def _as_int(where: str, value: object, lo: int, hi: int) -> int:
    """``value`` as a plain int in ``lo..hi``, or a ProtocolError naming ``where``."""
    if isinstance(value, float) and math.isnan(value):
        raise ProtocolError(f"{where} is NaN; it must be an integer in {lo}..{hi}")
    if isinstance(value, bool):
        raise ProtocolError(f"{where}={value!r} is a bool; it must be an integer in {lo}..{hi}")
    try:
        number = operator.index(value)
    except TypeError:
        raise ProtocolError(
            f"{where}={value!r} ({type(value).__name__}) is not an integer in {lo}..{hi}"
        ) from None
    if not lo <= number <= hi:
        raise ProtocolError(f"{where}={number} is outside {lo}..{hi}")
    return number


_INT_ONLY = {int}


def _is_plain(value: object, lo: int, hi: int) -> bool:
    """True for a plain (non-bool) int in ``lo..hi``: the encoder's fast path."""
    return type(value) is int and lo <= value <= hi


def _checked_items(where: str, value: object, lo: int, hi: int) -> tuple[int, ...]:
    """A per-sensor field as a tuple of NUM_SENSORS checked ints."""
    try:
        items = tuple(value)  # type: ignore[call-overload]
    except TypeError:
        raise ProtocolError(f"{where} must be a sequence of integers") from None
    if len(items) != NUM_SENSORS:
        raise ProtocolError(f"{where} has {len(items)} values; it needs {NUM_SENSORS}")
    return tuple(_as_int(f"{where}[{i}]", v, lo, hi) for i, v in enumerate(items))


def _normalised(message: Message, layout: _Layout) -> Message:
    """``message`` with every field checked to be a plain int of its wire width.

    Returns ``message`` itself when it already is (the common case), else a
    copy with numpy integers and the like turned into ints.
    """
    name = layout.msg_type.name
    values: dict[str, object] = {}
    for fname, lo, hi in (*layout.fields, ("seq", 0, _U8)):
        value = getattr(message, fname)
        if isinstance(value, tuple) and len(value) == NUM_SENSORS:
            if set(map(type, value)) == _INT_ONLY and lo <= min(value) and max(value) <= hi:
                continue
        elif _is_plain(value, lo, hi):
            continue
        if fname in ("ranges_mm", "status"):
            values[fname] = _checked_items(f"{name}.{fname}", value, lo, hi)
        else:
            values[fname] = _as_int(f"{name}.{fname}", value, lo, hi)
    return dataclasses.replace(message, **values) if values else message


def encode(message: Message) -> bytes:
    """One complete wire frame for ``message``, trailing 0x00 delimiter included.

    Raises:
        ProtocolError: a field is not an integer, is NaN, is out of range for
            its wire type or its documented meaning, or has the wrong count.
    """
    layout = _BY_CLASS.get(type(message))
    if layout is None:
        raise ProtocolError(f"cannot encode {type(message).__name__}: not a protocol message")
    clean = _normalised(message, layout)
    problem = layout.problem(clean)
    if problem is not None:
        raise ProtocolError(f"cannot encode {layout.msg_type.name}: {problem}")
    body = bytes((PROTOCOL_VERSION, layout.msg_type, clean.seq)) + layout.payload.pack(
        *layout.to_args(clean)
    )
    return frame_from_body(body)


def frame_from_body(body: bytes) -> bytes:
    """Wrap header and payload bytes into a wire frame: CRC, COBS and delimiter.

    Nothing in ``body`` is checked, so tests and the fuzzer can build frames
    with a good CRC around a bad version, type, length or value.
    """
    return cobs_encode(body + crc16(body).to_bytes(CRC_BYTES, "big")) + DELIMITER


def _parse(encoded: bytes) -> Message | tuple[Reject, str]:
    """Decode one delimiter-free frame, or say why it is rejected."""
    if len(encoded) > MAX_ENCODED_BYTES:
        return Reject.OVERSIZE, f"{len(encoded)} bytes exceed {MAX_ENCODED_BYTES}"
    frame = cobs_decode(encoded)
    if frame is None:
        return Reject.FRAMING, "not valid COBS"
    if len(frame) < HEADER_BYTES + CRC_BYTES:
        return Reject.FRAMING, f"{len(frame)} bytes is shorter than header and CRC"
    if crc16(frame[:-CRC_BYTES]) != (frame[-2] << 8 | frame[-1]):
        return Reject.CRC, "CRC mismatch"
    if frame[0] != PROTOCOL_VERSION:
        return Reject.VERSION, f"version {frame[0]}, expected {PROTOCOL_VERSION}"
    layout = _LAYOUTS.get(frame[1])
    if layout is None:
        return Reject.UNKNOWN_TYPE, f"unknown message type 0x{frame[1]:02X}"
    if len(frame) != layout.decoded_bytes:
        return Reject.LENGTH, (
            f"{layout.msg_type.name} payload is {len(frame) - HEADER_BYTES - CRC_BYTES} "
            f"bytes, expected {layout.payload.size}"
        )
    message = layout.from_args(frame[2], layout.payload.unpack_from(frame, HEADER_BYTES))
    problem = layout.problem(message)
    if problem is not None:
        return Reject.VALUE, f"{layout.msg_type.name}: {problem}"
    return message


def decode_frame(frame: bytes) -> Message:
    """Decode exactly one frame (trailing delimiter optional), raising on any fault.

    For tools and tests; streams go through :class:`FrameDecoder`.
    """
    data = bytes(frame)
    if data.endswith(DELIMITER):
        data = data[: -len(DELIMITER)]
    result = _parse(data)
    if isinstance(result, tuple):
        head = data[:16].hex() + ("..." if len(data) > 16 else "")
        raise ProtocolError(f"bad frame {head}: {result[1]} ({result[0].name.lower()})")
    return result


@dataclass(frozen=True)
class DecoderStats:
    """What a :class:`FrameDecoder` has seen since it was made or last reset.

    Every dropped frame is counted once, under the first check it failed, in
    the order of the fields below; ``bytes_discarded`` adds up their encoded
    bytes (delimiters not counted). ``seq_gaps`` is the number of sequence
    numbers missing between consecutive accepted frames of the same type,
    summed over types (``seq_gaps_by_type`` splits it); a gap of 256 or more
    frames is invisible modulo 256. ``seq_repeats`` counts accepted frames
    whose number equals the previous one of their type.
    """

    frames_ok: int = 0
    framing_errors: int = 0
    crc_errors: int = 0
    bad_versions: int = 0
    unknown_types: int = 0
    bad_lengths: int = 0
    bad_values: int = 0
    oversize_frames: int = 0
    seq_gaps: int = 0
    seq_repeats: int = 0
    bytes_discarded: int = 0
    seq_gaps_by_type: dict[MsgType, int] = field(default_factory=dict)

    @property
    def frames_dropped(self) -> int:
        """Frames rejected for any reason."""
        return (
            self.framing_errors
            + self.crc_errors
            + self.bad_versions
            + self.unknown_types
            + self.bad_lengths
            + self.bad_values
            + self.oversize_frames
        )

    def to_dict(self) -> dict[str, object]:
        """JSON-ready counters, message types by name."""
        out: dict[str, object] = {
            name: getattr(self, name)
            for name in self.__dataclass_fields__
            if name != "seq_gaps_by_type"
        }
        out["seq_gaps_by_type"] = {t.name: n for t, n in self.seq_gaps_by_type.items()}
        return out


_REJECT_COUNTER = {
    Reject.FRAMING: "framing_errors",
    Reject.CRC: "crc_errors",
    Reject.VERSION: "bad_versions",
    Reject.UNKNOWN_TYPE: "unknown_types",
    Reject.LENGTH: "bad_lengths",
    Reject.VALUE: "bad_values",
    Reject.OVERSIZE: "oversize_frames",
}


class FrameDecoder:
    """Incremental decoder: feed any bytes, get whole validated messages back.

    It never raises on input. Frames are cut at every 0x00; each piece is
    checked (size, COBS, length, CRC, version, type, payload length, field
    ranges) and either returned as a message or dropped and counted in
    :attr:`stats`. Empty pieces (0x00 runs) are idle filler and are ignored,
    so a sender may put a 0x00 before its first frame to flush garbage. A
    piece longer than ``MAX_ENCODED_BYTES`` is discarded without being
    buffered, so memory stays bounded whatever the peer sends. After garbage
    the decoder is in step again at the next delimiter: at most the one frame
    that the garbage ran into is lost.
    """

    def __init__(self) -> None:
        self._pending = b""
        self._discarding = False  # inside an oversize piece, waiting for 0x00
        self._last_seq: dict[int, int] = {}
        self.last_reject: str | None = None
        """Why the most recent frame was dropped, for logs; None if none was."""
        self.reset_stats()

    def reset_stats(self) -> None:
        """Zero every counter; the buffered partial frame and sequence history stay."""
        self._counts = dict.fromkeys(_REJECT_COUNTER.values(), 0)
        self._frames_ok = 0
        self._seq_repeats = 0
        self._bytes_discarded = 0
        self._gaps: dict[int, int] = {}

    def reset(self) -> None:
        """Forget the partial frame and sequence history (e.g. after reopening the port)."""
        self._pending = b""
        self._discarding = False
        self._last_seq.clear()

    @property
    def stats(self) -> DecoderStats:
        """A snapshot of the counters."""
        gaps = {MsgType(t): n for t, n in sorted(self._gaps.items())}
        return DecoderStats(
            frames_ok=self._frames_ok,
            seq_gaps=sum(gaps.values()),
            seq_repeats=self._seq_repeats,
            bytes_discarded=self._bytes_discarded,
            seq_gaps_by_type=gaps,
            **self._counts,
        )

    @property
    def buffered_bytes(self) -> int:
        """Bytes of a partial frame waiting for its delimiter."""
        return len(self._pending)

    def feed(self, data: bytes) -> list[Message]:
        """Take the next bytes from the link; return the messages they complete."""
        if not data:
            return []
        parts = (self._pending + bytes(data)).split(DELIMITER)
        tail = parts.pop()
        if self._discarding:
            if not parts:
                self._bytes_discarded += len(tail)
                return []
            self._bytes_discarded += len(parts[0])
            parts[0] = b""
            self._discarding = False
        out: list[Message] = []
        for part in parts:
            if part:
                message = self._accept(part)
                if message is not None:
                    out.append(message)
        if len(tail) > MAX_ENCODED_BYTES:
            self._reject(
                Reject.OVERSIZE, f"over {MAX_ENCODED_BYTES} bytes without a delimiter", tail
            )
            self._discarding = True
            tail = b""
        self._pending = tail
        return out

    def _accept(self, part: bytes) -> Message | None:
        result = _parse(part)
        if type(result) is tuple:
            self._reject(*result, part)
            return None
        msg_type = _BY_CLASS[type(result)].code
        last = self._last_seq.get(msg_type)
        if last is not None:
            gap = (result.seq - last - 1) & 0xFF
            if gap == 0xFF:
                self._seq_repeats += 1
            elif gap:
                self._gaps[msg_type] = self._gaps.get(msg_type, 0) + gap
        self._last_seq[msg_type] = result.seq
        self._frames_ok += 1
        return result

    def _reject(self, reason: Reject, detail: str, part: bytes) -> None:
        self._counts[_REJECT_COUNTER[reason]] += 1
        self._bytes_discarded += len(part)
        self.last_reject = f"{reason.name.lower()}: {detail}"
