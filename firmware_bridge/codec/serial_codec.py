"""The serial wire protocol between the car computer and the microcontroller.

A frame on the wire is ``COBS(header | payload | crc) 0x00``:

* header: protocol version (uint8), message type (uint8, :class:`MsgType`) and
  an 8-bit sequence number that each sender counts per message type;
* payload: the message's fields, little-endian, fixed length per type;
* crc: CRC-16/GENIBUS (``crc.py``) of header and payload, high byte first.

``docs/protocol.md`` has the byte tables; ``test_vectors.json`` has frames as
hex with their fields. :func:`encode` refuses anything it cannot send exactly;
:func:`check_frame` says why a received frame is refused, and the stream
decoder (:class:`~.serial_decoder.FrameDecoder`) is built on it. The value
rules come from :mod:`echodrive.firmware_bridge.fields`, shared with CAN.

This module is on the car's runtime path: stdlib and echodrive only.
"""

from __future__ import annotations

import dataclasses
import enum
import struct
from collections.abc import Callable
from dataclasses import dataclass, field

from echodrive.errors import ProtocolError
from echodrive.firmware_bridge.codec.cobs import cobs_decode, cobs_encode
from echodrive.firmware_bridge.codec.crc import CRC_NAME, crc16
from echodrive.firmware_bridge.fields import (
    U8_MAX,
    U16_MAX,
    U32_MAX,
    is_wire_int,
    motion_problem,
    motor_problem,
    sensor_problem,
    status_problem,
    wire_int,
    wire_ints,
)
from echodrive.firmware_bridge.messages import (
    PROTOCOL_VERSION,
    DeviceStatus,
    Heartbeat,
    Message,
    MotorCommand,
    MsgType,
    SensorFrame,
)
from echodrive.layout import NUM_SENSORS

__all__ = [
    "CRC_NAME",
    "DELIMITER",
    "MAX_ENCODED_BYTES",
    "MAX_FRAME_BYTES",
    "SENSOR_FRAME_BYTES",
    "Reject",
    "check_frame",
    "decode_frame",
    "encode",
    "frame_bytes",
    "frame_from_body",
    "sensor_frame_bytes",
    "type_code",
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


class Reject(enum.IntEnum):
    """Why a frame is refused; each has a counter in :class:`~.serial_decoder.DecoderStats`."""

    FRAMING = 1  # not valid COBS, or shorter than header + CRC
    CRC = 2
    VERSION = 3
    UNKNOWN_TYPE = 4
    LENGTH = 5  # payload length wrong for the message type
    VALUE = 6  # CRC good but a field is outside its documented range
    OVERSIZE = 7
    MOTION = 8  # a MOTOR_COMMAND whose action code is not a Motion (checked before VALUE)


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


def _sensor_problem(m: SensorFrame) -> str | None:
    return sensor_problem(m.ranges_mm, m.status)


def _motor_problem(m: MotorCommand) -> str | None:
    return motor_problem(m.action, m.left_permille, m.right_permille)


def _status_problem(m: DeviceStatus) -> str | None:
    return status_problem(m.fault_flags, m.watchdog, m.reset_cause, m.max_held_sweeps)


_N = NUM_SENSORS
_LAYOUTS: dict[int, _Layout] = {
    layout.code: layout
    for layout in (
        _Layout(
            MsgType.SENSOR_RANGES,
            SensorFrame,
            struct.Struct(f"<I{_N}H{_N}B"),
            (("ranges_mm", 0, U16_MAX), ("status", 0, U8_MAX), ("device_time_us", 0, U32_MAX)),
            lambda m: (m.device_time_us, *m.ranges_mm, *m.status),
            lambda seq, a: SensorFrame(a[1 : 1 + _N], a[1 + _N :], a[0], seq),
            _sensor_problem,
        ),
        _Layout(
            MsgType.MOTOR_COMMAND,
            MotorCommand,
            struct.Struct("<BBhh"),
            (
                ("action", 0, U8_MAX),
                ("left_permille", -0x8000, 0x7FFF),
                ("right_permille", -0x8000, 0x7FFF),
                ("answers_seq", 0, U8_MAX),
            ),
            lambda m: (m.action, m.answers_seq, m.left_permille, m.right_permille),
            lambda seq, a: MotorCommand(a[0], a[2], a[3], a[1], seq),
            _motor_problem,
        ),
        _Layout(
            MsgType.HEARTBEAT,
            Heartbeat,
            struct.Struct("<I"),
            (("uptime_ms", 0, U32_MAX),),
            lambda m: (m.uptime_ms,),
            lambda seq, a: Heartbeat(a[0], seq),
            lambda m: None,
        ),
        _Layout(
            MsgType.DEVICE_STATUS,
            DeviceStatus,
            struct.Struct("<HHHHIBBBB"),
            (
                ("firmware_version", 0, U16_MAX),
                ("fault_flags", 0, U16_MAX),
                ("watchdog", 0, U8_MAX),
                ("crc_errors", 0, U16_MAX),
                ("framing_errors", 0, U16_MAX),
                ("commands_received", 0, U32_MAX),
                ("reset_cause", 0, U8_MAX),
                ("max_held_sweeps", 0, U8_MAX),
                ("unknown_motions", 0, U8_MAX),
            ),
            lambda m: (
                m.firmware_version,
                m.fault_flags,
                m.crc_errors,
                m.framing_errors,
                m.commands_received,
                m.watchdog,
                m.reset_cause,
                m.max_held_sweeps,
                m.unknown_motions,
            ),
            lambda seq, a: DeviceStatus(a[0], a[1], a[5], a[2], a[3], a[4], *a[6:9], seq=seq),
            _status_problem,
        ),
    )
}
_BY_CLASS = {layout.cls: layout for layout in _LAYOUTS.values()}
_MOTOR_COMMAND = int(MsgType.MOTOR_COMMAND)
assert all(layout.payload.size <= MAX_PAYLOAD_BYTES for layout in _LAYOUTS.values())


def frame_bytes(msg_type: MsgType) -> int:
    """On-wire size of one frame of ``msg_type`` [bytes], COBS byte and delimiter included."""
    return _LAYOUTS[msg_type].decoded_bytes + 1 + len(DELIMITER)


def sensor_frame_bytes() -> int:
    """On-wire size of one SENSOR_RANGES frame [bytes] (32 in protocol v1)."""
    return frame_bytes(MsgType.SENSOR_RANGES)


SENSOR_FRAME_BYTES = sensor_frame_bytes()  # [bytes]


_INT_ONLY = {int}


def _normalised(message: Message, layout: _Layout) -> Message:
    """``message`` with every field checked to be a plain int of its wire width.

    Returns ``message`` itself when it already is (the common case), else a
    copy with numpy integers and the like turned into ints.
    """
    name = layout.msg_type.name
    values: dict[str, object] = {}
    for fname, lo, hi in (*layout.fields, ("seq", 0, U8_MAX)):
        value = getattr(message, fname)
        if isinstance(value, tuple) and len(value) == NUM_SENSORS:
            if set(map(type, value)) == _INT_ONLY and lo <= min(value) and max(value) <= hi:
                continue
        elif is_wire_int(value, lo, hi):
            continue
        if fname in ("ranges_mm", "status"):
            values[fname] = wire_ints(f"{name}.{fname}", value, lo, hi)
        else:
            values[fname] = wire_int(f"{name}.{fname}", value, lo, hi)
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


def check_frame(encoded: bytes) -> Message | tuple[Reject, str]:
    """Decode one delimiter-free frame, or say why it is rejected (never raises)."""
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
    if layout.code == _MOTOR_COMMAND:
        problem = motion_problem(message.action)
        if problem is not None:
            return Reject.MOTION, f"MOTOR_COMMAND: {problem}"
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
    result = check_frame(data)
    if isinstance(result, tuple):
        head = data[:16].hex() + ("..." if len(data) > 16 else "")
        raise ProtocolError(f"bad frame {head}: {result[1]} ({result[0].name.lower()})")
    return result


def type_code(message: Message) -> int:
    """The message type byte of ``message``'s frames (a plain int, for per-type tables)."""
    return _BY_CLASS[type(message)].code
