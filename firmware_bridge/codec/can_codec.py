"""The echodrive messages as CAN 2.0A frames, laid out by ``echodrive.dbc``.

Every bit position comes from the DBC file through cantools; this module only
adds what a DBC cannot say: the end-to-end protection (AUTOSAR E2E profile 1
style) and the reassembly of messages that need several frames.

- Byte 0 of every frame is a CRC-8/SAE-J1850 over the identifier (as two
  little-endian bytes, the E2E "data ID") and data bytes 1..7, so a corrupted
  or misrouted frame is caught.
- Bits 8..11 are an alive counter per identifier (0..15, +1 per transmission).
  A repeated counter is a stale or duplicated frame and is dropped; a jump of
  up to :data:`MAX_DELTA_COUNTER` means frames were lost in between and is
  counted; a larger jump is a sequence error, dropped, and the receiver
  resynchronises on it.
- Byte 2 is the message's 8-bit ``seq``. SENSOR_RANGES (5 frames) and
  DEVICE_STATUS (3 frames) are reassembled only from consecutive parts that
  share one ``seq``, so a sweep is delivered whole or not at all.

See docs/protocol-can.md for the frame tables, IDs and cycle times.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import can

from echodrive.errors import ConfigError, ProtocolError
from echodrive.firmware_bridge.codec.counters import DecoderCounters
from echodrive.firmware_bridge.codec.crc import crc8_j1850
from echodrive.firmware_bridge.fields import (
    SequenceTracker,
    is_wire_int,
    motion_problem,
    sensor_problem,
    wire_int,
)
from echodrive.firmware_bridge.messages import (
    DeviceStatus,
    Heartbeat,
    Message,
    MotorCommand,
    MsgType,
    SensorFrame,
)
from echodrive.layout import NUM_SENSORS

DBC_PATH = Path(__file__).with_name("echodrive.dbc")
FRAME_BYTES = 8  # every echodrive CAN frame has DLC 8

ALIVE_MODULO = 16  # the alive counter is 4 bits wide
#: Largest alive counter step still accepted (frames were lost in between);
#: a larger step is treated as a sequence error, as E2E profile 1 does.
MAX_DELTA_COUNTER = 3

_HEADER_SIGNALS = ("crc", "alive_counter")
#: Tuple-valued message fields and the DBC signal name of each element.
_TUPLE_SIGNALS = {"ranges_mm": "range{}_mm", "status": "status{}"}


class Node(enum.Enum):
    """A node of the DBC (``BU_``): who sends which message."""

    HOST = "HOST"
    DEVICE = "DEVICE"

    @property
    def peer(self) -> Node:
        return Node.DEVICE if self is Node.HOST else Node.HOST


def frame_crc(arbitration_id: int, data: bytes | bytearray) -> int:
    """E2E CRC of one frame: over the 11-bit ID (2 bytes, little endian) and bytes 1..7."""
    return crc8_j1850(arbitration_id.to_bytes(2, "little") + bytes(data[1:FRAME_BYTES]))


@dataclass(frozen=True)
class _Spec:
    """One message type as the DBC lays it out: its parts, in send order."""

    msg_type: MsgType
    cls: type
    part_names: tuple[str, ...]  # DBC message names
    sender: Node


_SPECS = (
    _Spec(MsgType.MOTOR_COMMAND, MotorCommand, ("MotorCommand",), Node.HOST),
    _Spec(
        MsgType.SENSOR_RANGES,
        SensorFrame,
        tuple(f"SensorRanges{i}" for i in range(1, 6)),
        Node.DEVICE,
    ),
    _Spec(MsgType.HEARTBEAT, Heartbeat, ("HeartbeatHost",), Node.HOST),
    _Spec(MsgType.HEARTBEAT, Heartbeat, ("HeartbeatDevice",), Node.DEVICE),
    _Spec(
        MsgType.DEVICE_STATUS,
        DeviceStatus,
        tuple(f"DeviceStatus{i}" for i in range(1, 4)),
        Node.DEVICE,
    ),
)


@functools.lru_cache(maxsize=1)
def load_database() -> Any:
    """The parsed DBC (a ``cantools.database.can.Database``), loaded once."""
    try:
        import cantools
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ConfigError(
            "CAN links need cantools to read echodrive.dbc: pip install cantools (a base dependency of echodrive)"
        ) from exc
    return cantools.database.load_file(str(DBC_PATH), strict=True)


def _parts(spec: _Spec) -> list[Any]:
    db = load_database()
    return [db.get_message_by_name(name) for name in spec.part_names]


def frame_ids(sender: Node) -> tuple[int, ...]:
    """Arbitration IDs of every frame ``sender`` transmits (for bus filters)."""
    return tuple(part.frame_id for spec in _SPECS if spec.sender is sender for part in _parts(spec))


def frames_per_message(msg_type: MsgType) -> int:
    """How many CAN frames one message of ``msg_type`` takes."""
    return len(next(s for s in _SPECS if s.msg_type is msg_type).part_names)


def _signal_label(spec: _Spec, signal: str) -> str:
    """The message field a DBC signal carries, e.g. ``range3_mm`` -> ``ranges_mm[3]``."""
    for field_name, template in _TUPLE_SIGNALS.items():
        prefix, suffix = template.split("{}")
        middle = signal[len(prefix) : len(signal) - len(suffix)]
        if signal.startswith(prefix) and signal.endswith(suffix) and middle.isdigit():
            return f"{spec.cls.__name__}.{field_name}[{middle}]"
    return f"{spec.cls.__name__}.{signal}"


def _message_signals(message: Message) -> dict[str, int]:
    """Flatten a message into DBC signal values."""
    values: dict[str, int] = {}
    for field in fields(message):
        value = getattr(message, field.name)
        template = _TUPLE_SIGNALS.get(field.name)
        if template is None:
            values[field.name] = value
        else:
            for index, item in enumerate(value):
                values[template.format(index)] = item
    return values


def _build_message(spec: _Spec, values: dict[str, int]) -> Message:
    """The inverse of :func:`_message_signals`."""
    kwargs: dict[str, Any] = {}
    for field in fields(spec.cls):
        template = _TUPLE_SIGNALS.get(field.name)
        if template is None:
            kwargs[field.name] = values[field.name]
        else:
            kwargs[field.name] = tuple(values[template.format(i)] for i in range(NUM_SENSORS))
    return spec.cls(**kwargs)


def _check_value(spec: _Spec, signal: Any, value: object) -> int:
    """Return ``value`` as an int within the DBC range of ``signal`` or raise ProtocolError."""
    if is_wire_int(value, signal.minimum, signal.maximum):
        return value  # the common case, kept cheap
    label = _signal_label(spec, signal.name)
    return wire_int(label, value, int(signal.minimum), int(signal.maximum))


def _sensor_problem(values: dict[str, int]) -> str | None:
    """What a DBC range cannot say (the sensor-value rules of :mod:`~echodrive.firmware_bridge.fields`)."""
    ranges = [values[f"range{i}_mm"] for i in range(NUM_SENSORS)]
    status = [values[f"status{i}"] for i in range(NUM_SENSORS)]
    problem = sensor_problem(ranges, status)
    return None if problem is None else f"SensorFrame.{problem}"


class CanEncoder:
    """Turns messages into CAN frames for one sending node; owns its alive counters."""

    def __init__(self, node: Node = Node.HOST) -> None:
        self.node = node
        self._specs = {spec.cls: spec for spec in _SPECS if spec.sender is node}
        self._alive: dict[int, int] = {}

    def encode(self, message: Message) -> list[can.Message]:
        """All frames of ``message``, in send order; raises ProtocolError on bad fields."""
        spec = self._specs.get(type(message))
        if spec is None:
            raise ProtocolError(
                f"{type(message).__name__} is not sent by the {self.node.value} "
                "on the CAN bus (see echodrive.dbc)"
            )
        values = _message_signals(message)
        parts = _parts(spec)
        payloads = []
        for part in parts:
            payloads.append(
                {
                    s.name: _check_value(spec, s, values[s.name])
                    for s in part.signals
                    if s.name not in _HEADER_SIGNALS
                }
            )
        if spec.cls is SensorFrame:
            problem = _sensor_problem({k: v for p in payloads for k, v in p.items()})
            if problem is not None:
                raise ProtocolError(problem)
        frames = []
        for part, payload in zip(parts, payloads, strict=True):
            counter = (self._alive.get(part.frame_id, -1) + 1) % ALIVE_MODULO
            self._alive[part.frame_id] = counter
            # Every value was range-checked above against the same DBC limits.
            raw = part.encode(
                {**payload, "crc": 0, "alive_counter": counter}, scaling=False, strict=False
            )
            data = bytearray(raw)
            data[0] = frame_crc(part.frame_id, data)
            frames.append(
                can.Message(arbitration_id=part.frame_id, is_extended_id=False, data=data)
            )
        return frames


@dataclass
class CanDecoderStats:
    """What a :class:`CanDecoder` saw, in frames unless the name says messages."""

    frames_ok: int = 0  # frames that passed CRC, counter and range checks
    messages_ok: int = 0  # whole messages delivered
    crc_errors: int = 0
    alive_repeats: int = 0  # counter did not advance: stale or duplicated frame
    alive_jumps: int = 0  # counter jumped more than MAX_DELTA_COUNTER: sequence error
    lost_frames: int = 0  # frames missing by the alive counter (accepted steps of 2..MAX)
    incomplete_messages: int = 0  # multi-frame messages dropped for a missing/bad part
    seq_gaps: int = 0  # missing message seq numbers, per message type
    seq_repeats: int = 0  # messages delivered with the seq of the previous one of their type
    malformed_frames: int = 0  # wrong DLC, remote or FD frames on our IDs
    out_of_range: int = 0  # CRC-valid frames (or whole sweeps) with a value out of range
    unknown_motions: int = 0  # MotorCommand frames whose action code is not a Motion
    unknown_ids: int = 0  # frames not addressed to this node, extended IDs (ignored)
    error_frames: int = 0  # CAN error frames the interface reported (bus errors)

    @property
    def alive_errors(self) -> int:
        """Alive counter errors that dropped a frame."""
        return self.alive_repeats + self.alive_jumps

    def counters(self) -> DecoderCounters:
        """These counts under the names serial and CAN share."""
        framing = self.malformed_frames + self.error_frames
        return DecoderCounters(
            crc_errors=self.crc_errors,
            framing_errors=framing,
            seq_gaps=self.seq_gaps,
            seq_repeats=self.seq_repeats,
            alive_errors=self.alive_errors,
            lost_frames=self.lost_frames,
            incomplete_messages=self.incomplete_messages,
            other_errors=self.out_of_range + self.unknown_motions,
            unknown_motions=self.unknown_motions,
            foreign_frames=self.unknown_ids,
            frames_rejected=self.crc_errors
            + framing
            + self.alive_errors
            + self.out_of_range
            + self.unknown_motions,
        )


@dataclass
class _Pending:
    seq: int
    next_part: int
    values: dict[str, int]


class CanDecoder:
    """Checks and reassembles the frames a node receives; never raises on frame content."""

    def __init__(self, node: Node = Node.HOST) -> None:
        self.node = node
        self.stats = CanDecoderStats()
        self._routes: dict[int, tuple[_Spec, int, Any]] = {}
        for spec in _SPECS:
            if spec.sender is node.peer:
                for index, part in enumerate(_parts(spec)):
                    self._routes[part.frame_id] = (spec, index, part)
        self._alive: dict[int, int] = {}
        self._pending: dict[str, _Pending] = {}
        self._started: set[str] = set()
        self._dropped_seq: dict[str, int] = {}
        self._seqs = {spec.msg_type: SequenceTracker() for spec in _SPECS}

    def reset_stats(self) -> None:
        self.stats = CanDecoderStats()

    def feed(self, frame: can.Message) -> Message | None:
        """Take one received frame; return the message it completes, if any."""
        if frame.is_error_frame:
            self.stats.error_frames += 1
            return None
        route = None if frame.is_extended_id else self._routes.get(frame.arbitration_id)
        if route is None:
            self.stats.unknown_ids += 1
            return None
        spec, part_index, part = route
        key = part.name if len(spec.part_names) == 1 else spec.part_names[0]
        data = bytes(frame.data)
        if frame.is_remote_frame or frame.is_fd or len(data) != FRAME_BYTES:
            self.stats.malformed_frames += 1
            self._drop(spec, key, None)
            return None
        if data[0] != frame_crc(frame.arbitration_id, data):
            self.stats.crc_errors += 1
            self._drop(spec, key, None)
            return None
        values = part.decode(data, decode_choices=False, scaling=False)
        if not self._alive_ok(frame.arbitration_id, values["alive_counter"]):
            self._drop(spec, key, values["seq"])
            return None
        if spec.msg_type is MsgType.MOTOR_COMMAND and motion_problem(values["action"]):
            self.stats.unknown_motions += 1  # a code the 4-bit field can carry, unknown here
            return None
        if any(not s.minimum <= values[s.name] <= s.maximum for s in part.signals):
            self.stats.out_of_range += 1
            self._drop(spec, key, values["seq"])
            return None
        self.stats.frames_ok += 1
        return self._assemble(spec, key, part_index, values)

    def _alive_ok(self, frame_id: int, counter: int) -> bool:
        last = self._alive.get(frame_id)
        if last is None:
            self._alive[frame_id] = counter
            return True
        delta = (counter - last) % ALIVE_MODULO
        if delta == 0:
            self.stats.alive_repeats += 1
            return False
        self._alive[frame_id] = counter
        if delta > MAX_DELTA_COUNTER:
            self.stats.alive_jumps += 1
            return False
        self.stats.lost_frames += delta - 1
        return True

    def _drop(self, spec: _Spec, key: str, seq: int | None) -> None:
        """Abandon the message being assembled; count each dropped message once."""
        pending = self._pending.pop(key, None)
        if pending is not None:
            seq = pending.seq
        if len(spec.part_names) == 1:
            return
        if seq is not None and key in self._started and self._dropped_seq.get(key) != seq:
            self.stats.incomplete_messages += 1
            self._dropped_seq[key] = seq

    def _assemble(
        self, spec: _Spec, key: str, part_index: int, values: dict[str, int]
    ) -> Message | None:
        seq = values["seq"]
        if part_index == 0:
            if key in self._pending:
                self._drop(spec, key, None)
            self._started.add(key)
            self._dropped_seq.pop(key, None)
            self._pending[key] = _Pending(seq, 0, {})
        pending = self._pending.get(key)
        if pending is None or pending.seq != seq or pending.next_part != part_index:
            self._drop(spec, key, seq)
            return None
        pending.values.update(values)
        pending.next_part += 1
        if pending.next_part < len(spec.part_names):
            return None
        del self._pending[key]
        if spec.cls is SensorFrame and _sensor_problem(pending.values) is not None:
            self.stats.out_of_range += 1
            return None
        tracker = self._seqs[spec.msg_type]
        repeats = tracker.repeats
        self.stats.seq_gaps += tracker.observe(seq)
        self.stats.seq_repeats += tracker.repeats - repeats
        self.stats.messages_ok += 1
        return _build_message(spec, pending.values)
