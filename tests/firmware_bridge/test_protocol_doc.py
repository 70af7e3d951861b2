"""docs/protocol.md's tables against the code: message types, field offsets,
status bits, motion codes, receive checks and the counter table.

A device maker implements the protocol from the document alone, so every
table there must say what the codec does. Each test reads a table and checks
it through the codec's public behaviour (encoding a message and reading the
bytes at the documented offsets), not through the codec's internals.
"""

from __future__ import annotations

import dataclasses
import json
import re
import struct
from importlib import resources
from pathlib import Path

import pytest

from echodrive.deploy.stats import RunStats
from echodrive.firmware_bridge.codec.cobs import cobs_decode
from echodrive.firmware_bridge.codec.counters import DecoderCounters
from echodrive.firmware_bridge.codec.serial_codec import encode, frame_bytes
from echodrive.firmware_bridge.codec.serial_decoder import DecoderStats, FrameDecoder
from echodrive.firmware_bridge.device.report import FrameCounts
from echodrive.firmware_bridge.host import LinkCounters
from echodrive.firmware_bridge.messages import (
    PROTOCOL_VERSION,
    DeviceStatus,
    FaultFlags,
    Heartbeat,
    MotorCommand,
    MsgType,
    ResetCause,
    SensorFrame,
    SensorStatus,
    WatchdogState,
)
from echodrive.layout import DEFAULT_MOTION_DUTY_PERMILLE, SENSOR_ANGLES_DEG, Motion

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
VECTORS = json.loads(
    resources.files("echodrive.firmware_bridge.codec").joinpath("test_vectors.json").read_text()
)


@dataclasses.dataclass(frozen=True)
class Table:
    heading: str  # the section it stands in
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]


def _cells(line: str) -> tuple[str, ...]:
    """A markdown table row's cells, stripped; ``\\|`` is a literal bar."""
    parts = re.split(r"(?<!\\)\|", line.strip().strip("|"))
    return tuple(p.strip().replace("\\|", "|") for p in parts)


def read_tables(text: str) -> list[Table]:
    tables, heading, block = [], "", []
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            block.append(line)
            continue
        if block:
            if len(block) < 2 or not set(block[1]) <= set("|-: "):
                raise AssertionError(f"{DOC.name}: table under {heading!r} has no header rule")
            tables.append(Table(heading, _cells(block[0]), tuple(_cells(r) for r in block[2:])))
            block = []
        if line.startswith("#"):
            heading = line.lstrip("#").strip()
    return tables


TABLES = read_tables(DOC.read_text())


def table(first_header: str, heading: str | None = None) -> Table:
    """The one table whose first header cell is ``first_header`` (under ``heading``)."""
    found = [
        t for t in TABLES
        if t.header[0] == first_header and (heading is None or t.heading.startswith(heading))
    ]  # fmt: skip
    assert len(found) == 1, f"{DOC.name}: {len(found)} tables start with {first_header!r}"
    return found[0]


def code(cell: str) -> str:
    """The text inside the first backticks of a cell, or the cell."""
    match = re.search(r"`([^`]*)`", cell)
    return match.group(1) if match else cell


def number(cell: str) -> int:
    return int(code(cell), 0)


def test_the_message_type_table_gives_each_types_code_direction_and_sizes():
    rows = table("Type").rows
    assert {code(r[1]) for r in rows} == {t.name for t in MsgType}
    for type_cell, name, _direction, payload, decoded, wire in rows:
        msg_type = MsgType[code(name)]
        assert number(type_cell) == msg_type
        assert int(wire) == frame_bytes(msg_type)
        assert int(decoded) == frame_bytes(msg_type) - 2  # COBS byte and delimiter
        assert int(payload) == int(decoded) - 5  # header 3, CRC 2


def test_the_header_table_places_version_type_and_seq():
    rows = {code(r[2]): r for r in table("Offset (decoded)").rows}
    assert number(rows["version"][3]) == PROTOCOL_VERSION
    decoded = cobs_decode(encode(Heartbeat(7, seq=201))[:-1])
    for field, expected in (("version", PROTOCOL_VERSION), ("type", MsgType.HEARTBEAT),
                            ("seq", 201)):  # fmt: skip
        assert decoded[int(rows[field][0])] == expected


#: One message per type with a distinct value in every field, all of them valid.
SAMPLES = {
    MsgType.SENSOR_RANGES: SensorFrame(
        (100, 200, 300, 400, 500, 600, 700), (0, 2, 8, 16, 18, 24, 26), 0x12345678, 1
    ),
    MsgType.MOTOR_COMMAND: MotorCommand(4, -321, 654, answers_seq=0x5A, seq=2),
    MsgType.HEARTBEAT: Heartbeat(0xDEADBEEF, seq=3),
    MsgType.DEVICE_STATUS: DeviceStatus(
        0x0203,
        0x0005,
        3,
        0x1234,
        0x2345,
        0x3456789A,
        reset_cause=0x0A,
        max_held_sweeps=7,
        unknown_motions=0x42,
        seq=4,
    ),
}
WIRE_TYPES = {"uint8": "B", "uint16": "H", "int16": "h", "uint32": "I"}


def _expand(offset: str, field: str) -> list[tuple[int, str, int | None]]:
    """``4 + 2i`` and ``ranges_mm[i]`` as (offset, field, index) for i = 0..6."""
    if "i" not in offset:
        return [(int(offset), field, None)]
    base, step = re.fullmatch(r"(\d+) \+ (\d*)i", offset).groups()
    name = field.removesuffix("[i]")
    return [(int(base) + int(step or 1) * i, name, i) for i in range(len(SENSOR_ANGLES_DEG))]


@pytest.mark.parametrize("msg_type", list(MsgType), ids=lambda t: t.name)
def test_each_field_table_says_where_the_codec_puts_every_field(msg_type):
    fields = table("Payload offset", f"{msg_type.name} (0x{msg_type:02X})")
    message = SAMPLES[msg_type]
    decoded = cobs_decode(encode(message)[:-1])
    covered = 0
    for payload_offset, frame_offset, wire_type, field, *_ in fields.rows:
        fmt = "<" + WIRE_TYPES[wire_type.split(" x ")[0]]
        places = _expand(payload_offset, code(field))
        assert [o + 3 for o, _, _ in places] == [o for o, _, _ in _expand(frame_offset, "x[i]")]
        for offset, name, index in places:
            value = getattr(message, name)
            expected = value if index is None else value[index]
            assert struct.unpack_from(fmt, decoded, offset + 3)[0] == expected, (name, index)
            covered += struct.calcsize(fmt)
    assert covered == frame_bytes(msg_type) - 7  # the whole payload, nothing twice
    documented = {name for row in fields.rows for _, name, _ in _expand(row[0], code(row[3]))}
    assert documented == {f.name for f in dataclasses.fields(message)} - {"seq"}


@pytest.mark.parametrize(
    ("first_header", "flags"),
    [("SensorStatus bit", SensorStatus), ("FaultFlags bit", FaultFlags),
     ("ResetCause bit", ResetCause), ("WatchdogState", WatchdogState)],
    ids=lambda v: v if isinstance(v, str) else "",
)  # fmt: skip
def test_each_bit_and_state_table_matches_its_enum(first_header, flags):
    rows = table(first_header).rows
    documented = {code(r[1]): number(r[0]) for r in rows}
    assert documented == {f.name: int(f) for f in flags if f.name not in ("OK", "NONE", "UNKNOWN")}


def test_the_sensor_status_table_says_which_bits_the_host_drives_on():
    rows = table("SensorStatus bit").rows
    drives_on = {code(r[1]) for r in rows if r[3] == "yes"}
    assert {code(r[1]) for r in rows if r[3] not in ("yes", "no")} == set()
    for vector in VECTORS["host_sweep_rule"]["sweeps"]:
        bits = {f.name for s in vector["fields"]["status"] for f in SensorStatus if f and s & f}
        assert (vector["host"] == "drive") == bits.issubset(drives_on), vector["name"]


def test_the_sensor_order_table_matches_the_layout():
    (index_row,) = table("Index `i`").rows
    assert [float(c) for c in index_row[1:]] == list(SENSOR_ANGLES_DEG)


def test_the_motion_table_gives_every_code_and_its_default_duty():
    rows = table("Motion code").rows
    assert {r[1]: int(r[0]) for r in rows} == {m.name: int(m) for m in Motion}
    for row in rows:
        duty = DEFAULT_MOTION_DUTY_PERMILLE[int(row[0])] if int(row[0]) < 7 else None
        documented = None if row[2] == "none" else tuple(int(v) for v in row[2].split(","))
        assert documented == duty, row[1]


def _counter_of(frame: bytes) -> str:
    """The DecoderStats counter that one dropped frame lands in."""
    decoder = FrameDecoder()
    assert decoder.feed(frame) == []
    counts = decoder.stats.to_dict()
    (name,) = [k for k, v in counts.items() if v == 1 and k not in ("frames_ok", "seq_gaps")]
    return name


def test_the_receive_checks_table_names_the_counter_each_vector_lands_in():
    rows = table("#").rows
    assert [int(r[0]) for r in rows] == list(range(1, len(rows) + 1))
    assert f"`version == {PROTOCOL_VERSION}`" in [r[1] for r in rows]
    invalid = {v["name"]: bytes.fromhex(v["frame_hex"]) for v in VECTORS["invalid"]}
    for _, _, counter, examples in rows:
        for example in re.findall(r"`([^`]+)`", examples):
            assert _counter_of(invalid[example]) == code(counter), example
    rejects = {f.name for f in dataclasses.fields(DecoderStats)} - {
        "frames_ok", "seq_gaps", "seq_repeats", "bytes_discarded", "seq_gaps_by_type"
    }  # fmt: skip
    assert {code(r[2]) for r in rows} == rejects


def _runtime_counters() -> set[str]:
    summary = RunStats().summary(
        stop_reason="max_steps", error=None, duration_s=1.0, open_link=None,
        watchdog_trips=[], reconnects=[],
    )  # fmt: skip
    return {k for k, v in summary.items() if type(v) is int}


def _device_status_counters() -> set[str]:
    not_counters = {"firmware_version", "fault_flags", "watchdog", "reset_cause",
                    "max_held_sweeps", "seq"}  # fmt: skip
    return {f.name for f in dataclasses.fields(DeviceStatus)} - not_counters


def _fields(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def test_the_counter_table_names_every_counter_once_where_it_is_reported():
    rows = table("Counter").rows
    names = [code(r[0]) for r in rows]
    assert len(names) == len(set(names)), "a counter is named twice"
    reporters = {code(r[0]): {w.strip() for w in r[1].split(",")} for r in rows}
    by_reporter = {
        "decoder": _fields(DecoderStats) - {"seq_gaps_by_type"},
        "shared": _fields(DecoderCounters),
        "link": _fields(LinkCounters) - _fields(DecoderCounters),
        "runtime": _runtime_counters(),
        "DEVICE_STATUS": _device_status_counters(),
    }
    assert set().union(*reporters.values()) <= {*by_reporter, "emulator"}
    for reporter, expected in by_reporter.items():
        documented = {name for name, where in reporters.items() if reporter in where}
        assert documented == expected, reporter
    emulator = {name for name, where in reporters.items() if "emulator" in where}
    assert emulator <= _fields(FrameCounts)
    wire_counts = {
        f for f in _fields(FrameCounts)
        if f.endswith(("_commands", "_received", "_sent")) or f.startswith("commands_")
    }  # fmt: skip
    assert wire_counts <= emulator
