"""Serial protocol: test vectors both ways, encoder errors, decoder counters and resync."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import subprocess
import sys
from importlib import resources

import numpy as np
import pytest

from echodrive.errors import ProtocolError
from echodrive.firmware_bridge import wire
from echodrive.firmware_bridge.codec import crc
from echodrive.firmware_bridge.codec import serial_codec as protocol
from echodrive.firmware_bridge.codec.cobs import cobs_decode, cobs_encode
from echodrive.firmware_bridge.codec.serial_codec import (
    MAX_ENCODED_BYTES,
    MAX_FRAME_BYTES,
    decode_frame,
    encode,
    frame_from_body,
)
from echodrive.firmware_bridge.codec.serial_decoder import DecoderStats, FrameDecoder
from echodrive.firmware_bridge.messages import (
    NO_ECHO_MM,
    DeviceStatus,
    Heartbeat,
    MotorCommand,
    MsgType,
    SensorFrame,
)
from echodrive.testing.cli import run_cli

VECTORS = json.loads(
    resources.files("echodrive.firmware_bridge.codec").joinpath("test_vectors.json").read_text()
)
CLASSES = {"SENSOR_RANGES": SensorFrame, "MOTOR_COMMAND": MotorCommand}
CLASSES |= {"HEARTBEAT": Heartbeat, "DEVICE_STATUS": DeviceStatus}
REJECT_COUNTER = {
    "framing": "framing_errors",
    "crc": "crc_errors",
    "version": "bad_versions",
    "unknown_type": "unknown_types",
    "length": "bad_lengths",
    "motion": "unknown_motions",
    "value": "bad_values",
    "oversize": "oversize_frames",
}
SENSOR = SensorFrame(
    (812, 1530, 3990, NO_ECHO_MM, 2210, 640, 20), (0, 0, 0, 1, 0, 0, 0), 1234567, 42
)


def _as_fields(fields: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}


def vector_message(vector: dict) -> object:
    return CLASSES[vector["type"]](**_as_fields(vector["fields"]))


def crc16_bitwise(data: bytes) -> int:
    """Textbook bit-at-a-time CRC from the published parameters: the oracle for crc16."""
    reg = crc.CRC_INIT
    for byte in data:
        reg ^= byte << 8
        for _ in range(8):
            reg = ((reg << 1) ^ crc.CRC_POLY if reg & 0x8000 else reg << 1) & 0xFFFF
    return reg ^ crc.CRC_XOROUT


def test_crc_matches_its_catalogue_parameters() -> None:
    assert crc.crc16(b"123456789") == crc.CRC_CHECK == 0xD64E
    rng = np.random.default_rng(0)
    for n in (0, 1, 2, 30, 61):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc.crc16(data) == crc16_bitwise(data)
    assert VECTORS["crc"]["name"] == protocol.CRC_NAME
    for example in VECTORS["crc_examples"]:
        assert crc.crc16(bytes.fromhex(example["input_hex"])) == int(example["crc"], 16)


def test_cobs_matches_reference_examples_both_ways() -> None:
    assert len(VECTORS["cobs_examples"]) >= 9
    for example in VECTORS["cobs_examples"]:
        data, encoded = bytes.fromhex(example["data_hex"]), bytes.fromhex(example["encoded_hex"])
        assert cobs_encode(data) == encoded
        assert cobs_decode(encoded) == data


@pytest.mark.parametrize("bad", [b"", b"\x00", b"\x05\x01\x02", b"\x02\x01\x00\x01", b"\x03\x01"])
def test_cobs_decode_rejects_invalid_input(bad: bytes) -> None:
    assert cobs_decode(bad) is None


@pytest.mark.parametrize("vector", VECTORS["valid"], ids=lambda v: v["name"])
def test_vector_encodes_to_its_hex(vector: dict) -> None:
    frame = encode(vector_message(vector))
    assert frame.hex() == vector["frame_hex"]
    assert cobs_decode(frame[:-1]).hex() == vector["decoded_hex"]
    assert len(frame) == protocol.frame_bytes(MsgType[vector["type"]])


@pytest.mark.parametrize("vector", VECTORS["valid"], ids=lambda v: v["name"])
def test_vector_hex_decodes_to_its_fields(vector: dict) -> None:
    frame = bytes.fromhex(vector["frame_hex"])
    message = decode_frame(frame)
    assert type(message).__name__ == CLASSES[vector["type"]].__name__
    fields = {
        k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(message).items()
    }
    assert fields == vector["fields"]
    decoder = FrameDecoder()
    assert decoder.feed(frame) == [message]
    assert decoder.stats.frames_ok == 1 and decoder.stats.frames_dropped == 0


@pytest.mark.parametrize("vector", VECTORS["invalid"], ids=lambda v: v["name"])
def test_invalid_vector_is_dropped_and_counted_under_its_reason(vector: dict) -> None:
    frame = bytes.fromhex(vector["frame_hex"])
    decoder = FrameDecoder()
    assert decoder.feed(frame) == []
    stats = decoder.stats.to_dict()
    counter = REJECT_COUNTER[vector["reject"]]
    assert stats[counter] == 1
    assert decoder.stats.frames_dropped == 1
    assert stats["bytes_discarded"] == len(frame) - 1
    assert decoder.last_reject.startswith(vector["reject"])
    with pytest.raises(ProtocolError, match=vector["reject"]):
        decode_frame(frame)


@pytest.mark.parametrize("vector", VECTORS["streams"], ids=lambda v: v["name"])
def test_stream_vector_gives_its_messages_and_counters_fed_whole_or_bytewise(vector: dict) -> None:
    stream = bytes.fromhex(vector["stream_hex"])
    expected = [CLASSES[m["type"]](**_as_fields(m["fields"])) for m in vector["messages"]]
    for chunk in (len(stream), 1):
        decoder = FrameDecoder()
        got = []
        for i in range(0, len(stream), chunk):
            got += decoder.feed(stream[i : i + chunk])
        assert got == expected
        assert decoder.stats.to_dict() == vector["stats"]
        assert decoder.buffered_bytes == vector["buffered_bytes"]


def test_every_reject_reason_has_a_vector() -> None:
    assert {v["reject"] for v in VECTORS["invalid"]} == set(REJECT_COUNTER)


def test_frame_sizes() -> None:
    assert protocol.SENSOR_FRAME_BYTES == protocol.sensor_frame_bytes() == len(encode(SENSOR)) == 32
    assert VECTORS["max_frame_bytes"] == MAX_FRAME_BYTES
    assert all(protocol.frame_bytes(t) <= MAX_FRAME_BYTES for t in MsgType)
    assert math.isclose(wire.wire_time_s(32, 250_000), 32 * 10 / 250_000)
    assert wire.DEFAULT_BAUD == 250_000


@pytest.mark.parametrize(
    ("message", "match"),
    [
        (SensorFrame((20,) * 7, (0,) * 7, -1), r"device_time_us=-1 is outside"),
        (SensorFrame((20,) * 7, (0,) * 7, 2**32), r"device_time_us=4294967296 is outside"),
        (SensorFrame((float("nan"),) + (20,) * 6, (0,) * 7, 1), r"ranges_mm\[0\] is NaN"),
        (SensorFrame((20.0,) * 7, (0,) * 7, 1), r"ranges_mm\[0\]=20.0 \(float\) is not an integer"),
        (SensorFrame((20,) * 6 + (-5,), (0,) * 7, 1), r"ranges_mm\[6\]=-5 is outside"),
        (SensorFrame((20,) * 6 + (4001,), (0,) * 7, 1), r"ranges_mm\[6\]=4001 is outside 20..4000"),
        (SensorFrame((19,) * 7, (0,) * 7, 1), r"ranges_mm\[0\]=19"),
        (SensorFrame((20,) * 7, (0x20,) + (0,) * 6, 1), r"status\[0\]=0x20 has bits outside"),
        (SensorFrame((20,) * 7, (1,) * 7, 1), r"status\[0\] says NO_ECHO but ranges_mm\[0\]=20"),
        (SensorFrame((20,) * 7, (0,) * 7, 1, seq=256), r"seq=256 is outside 0..255"),
        (SensorFrame((20,) * 7, (0,) * 7, True), r"device_time_us=True is a bool"),
        (MotorCommand(8, 0, 0, 0), r"action=8 is not a Motion \(0..7\)"),
        (MotorCommand(0, 1001, 0, 0), r"left_permille=1001 is outside -1000..1000"),
        (MotorCommand(0, 0, -1001, 0), r"right_permille=-1001 is outside"),
        (MotorCommand(0, 0, 0, -1), r"answers_seq=-1 is outside 0..255"),
        (MotorCommand(0, "500", 0, 0), r"left_permille='500' \(str\) is not an integer"),
        (Heartbeat(float("nan")), r"uptime_ms is NaN"),
        (Heartbeat(None), r"uptime_ms=None \(NoneType\) is not an integer"),
        (DeviceStatus(0x0103, 0x10, 0, 0, 0, 0), r"fault_flags=0x0010 has bits outside"),
        (DeviceStatus(0x0103, 0, 4, 0, 0, 0), r"watchdog=4 is not a WatchdogState"),
        (DeviceStatus(1, 0, 0, 0, 0, 0, reset_cause=0x10), r"reset_cause=0x10 has bits outside"),
        (
            DeviceStatus(1, 0, 0, 0, 0, 0, max_held_sweeps=16),
            r"max_held_sweeps=16 is outside 0..15",
        ),
        (DeviceStatus(1, 0, 0, 0, 0, 0, unknown_motions=256), r"unknown_motions=256 is outside"),
        (DeviceStatus(0x10000, 0, 0, 0, 0, 0), r"firmware_version=65536 is outside 0..65535"),
        (DeviceStatus(1, 0, 0, -1, 0, 0), r"crc_errors=-1 is outside"),
    ],
)
def test_encoder_refuses_invalid_fields_with_the_field_named(message: object, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        encode(message)


def test_encoder_refuses_wrong_count_and_foreign_objects() -> None:
    frame = SensorFrame((20,) * 7, (0,) * 7, 1)
    object.__setattr__(frame, "ranges_mm", (20,) * 6)  # bypass __post_init__ on purpose
    with pytest.raises(ProtocolError, match=r"ranges_mm has 6 values; it needs 7"):
        encode(frame)
    with pytest.raises(ProtocolError, match="not a protocol message"):
        encode(b"\x01\x02")  # type: ignore[arg-type]


def test_encoder_accepts_numpy_integers_as_their_values() -> None:
    as_numpy = SensorFrame(
        tuple(np.array(SENSOR.ranges_mm, dtype=np.uint16)),
        tuple(np.array(SENSOR.status, dtype=np.uint8)),
        np.uint32(SENSOR.device_time_us),
        np.int64(SENSOR.seq),
    )
    assert encode(as_numpy) == encode(SENSOR)


GARBAGE = {
    "random_bytes": bytes(np.random.default_rng(1).integers(0, 256, 50, dtype=np.uint8)),
    "zeros": b"\x00" * 20,
    "ff_run": b"\xff" * 40,
    "oversize_run": b"\x01" * 500,
    "truncated_frame": encode(SENSOR)[:17],
    "bad_crc_frame": encode(SENSOR)[:-3] + b"\x55\x00",
    "wrong_version_frame": frame_from_body(b"\x01\x03\x00\x01\x02\x03\x04"),
    "unknown_type_frame": frame_from_body(b"\x02\x09\x00\x01\x02\x03\x04"),
    "lone_code_byte": b"\x05",
    "frame_tail": encode(SENSOR)[9:],
    "half_a_frame_then_delimiter": encode(SENSOR)[:12] + b"\x00",
}


@pytest.mark.parametrize("garbage", GARBAGE.values(), ids=GARBAGE.keys())
def test_decoder_resyncs_after_garbage_within_the_next_frame(garbage: bytes) -> None:
    first = Heartbeat(1000, 7)
    second = MotorCommand(2, 300, 700, 42, 8)
    decoder = FrameDecoder()
    got = decoder.feed(garbage + encode(first) + encode(second))
    # Garbage with no 0x00 of its own swallows the frame it runs into; never more.
    assert got[-1] == second
    assert got in ([first, second], [second])
    if garbage.endswith(b"\x00"):
        assert got == [first, second]
    assert decoder.buffered_bytes == 0
    # Whatever was dropped was counted, and the bytes add up.
    stats = decoder.stats
    assert stats.frames_ok == len(got)
    assert (stats.frames_dropped > 0) == (garbage.strip(b"\x00") != b"")


def _flip(frame: bytes, bits: tuple[int, ...]) -> bytes:
    out = bytearray(frame)
    for bit in bits:
        out[bit // 8] ^= 1 << (bit % 8)
    return bytes(out)


def test_crc_detects_every_1_and_2_bit_error_in_a_sensor_frame() -> None:
    """Exhaustive over the CRC-protected bytes (header, payload, CRC) of two sensor frames."""
    for message in (SENSOR, SensorFrame((NO_ECHO_MM,) * 7, (1,) * 7, 0xFFFFFFFF, 255)):
        decoded = cobs_decode(encode(message)[:-1])
        n_bits = len(decoded) * 8
        for k in (1, 2):
            for bits in itertools.combinations(range(n_bits), k):
                damaged = _flip(decoded, bits)
                assert crc.crc16(damaged[:-2]) != int.from_bytes(damaged[-2:], "big"), bits


def test_decoder_accepts_no_1_or_2_bit_error_anywhere_on_the_wire() -> None:
    """Exhaustive over the wire frame, COBS code bytes and delimiter included.

    A flipped code byte or delimiter moves zeros around, so the damage the CRC
    sees is not a 1- or 2-bit error; this checks that the frame is still never
    accepted (by the COBS, length, CRC or value checks) and that no such
    damage ever makes the decoder raise.
    """
    frame = encode(SENSOR)
    for k in (1, 2):
        for bits in itertools.combinations(range(len(frame) * 8), k):
            got = FrameDecoder().feed(_flip(frame, bits) + b"\x00")
            assert got == [], bits


@pytest.mark.parametrize("vector", VECTORS["valid"], ids=lambda v: v["name"])
def test_no_single_bit_flip_of_any_vector_is_accepted(vector: dict) -> None:
    frame = bytes.fromhex(vector["frame_hex"])
    for bit in range(len(frame) * 8):
        assert FrameDecoder().feed(_flip(frame, (bit,)) + b"\x00") == [], bit


def test_seq_gaps_are_counted_per_message_type() -> None:
    decoder = FrameDecoder()
    stream = [
        SensorFrame(SENSOR.ranges_mm, SENSOR.status, 0, seq) for seq in (250, 251, 254, 255, 0, 3)
    ]
    stream.insert(2, Heartbeat(5, 10))
    stream.insert(4, Heartbeat(6, 12))
    stream.append(Heartbeat(7, 12))  # a repeat: not a gap
    got = decoder.feed(b"".join(encode(m) for m in stream))
    assert got == stream
    stats = decoder.stats
    assert stats.seq_gaps_by_type == {MsgType.SENSOR_RANGES: 4, MsgType.HEARTBEAT: 1}
    assert stats.seq_gaps == 5 and stats.seq_repeats == 1
    assert stats.to_dict()["seq_gaps_by_type"] == {"SENSOR_RANGES": 4, "HEARTBEAT": 1}


def test_oversize_input_is_discarded_without_buffering_it() -> None:
    decoder = FrameDecoder()
    junk = bytes(range(1, 256)) * 40
    for i in range(0, len(junk), 100):
        assert decoder.feed(junk[i : i + 100]) == []
        assert decoder.buffered_bytes <= MAX_ENCODED_BYTES
    assert decoder.feed(b"\x00" + encode(SENSOR)) == [SENSOR]
    stats = decoder.stats
    assert stats.oversize_frames == 1 and stats.bytes_discarded == len(junk)
    assert stats.frames_dropped == 1


def test_largest_frame_is_accepted_and_one_more_byte_is_oversize() -> None:
    decoder = FrameDecoder()
    assert decoder.feed(b"\x01" * MAX_ENCODED_BYTES + b"\x00") == []
    assert decoder.stats.oversize_frames == 0 and decoder.stats.frames_dropped == 1
    assert decoder.feed(b"\x01" * (MAX_ENCODED_BYTES + 1) + b"\x00") == []
    assert decoder.stats.oversize_frames == 1


def test_idle_delimiters_are_not_errors_and_reset_stats_zeroes_counters() -> None:
    decoder = FrameDecoder()
    assert decoder.feed(b"\x00" * 10 + encode(SENSOR) + b"\x00" * 3) == [SENSOR]
    assert decoder.stats.frames_dropped == 0 and decoder.stats.bytes_discarded == 0
    decoder.feed(b"\x07\x07\x00")
    assert decoder.stats.framing_errors == 1
    decoder.reset_stats()
    assert decoder.stats == DecoderStats()
    # Sequence history survives reset_stats, so the next frame's gap is still seen.
    decoder.feed(encode(dataclasses.replace(SENSOR, seq=SENSOR.seq + 2)))
    assert decoder.stats.seq_gaps == 1
    decoder.reset()
    decoder.feed(encode(dataclasses.replace(SENSOR, seq=0)))
    assert decoder.stats.seq_gaps == 1


def test_bench_protocol_through_the_cli_prints_json_with_the_keys() -> None:
    done = run_cli(
        "bench", "protocol", "--json", "--fuzz-inputs", 3000, "--frames", 2000, "--workers", 1,
        timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    for key in (
        "decode_frames_per_s",
        "encode_frames_per_s",
        "sensor_frame_bytes",
        "sensor_frame_wire_ms",
        "fuzz_inputs",
        "fuzz_exceptions",
        "fuzz_corrupt_accepted",
    ):
        assert key in result
    assert result["fuzz_inputs"] == 3000
    assert result["fuzz_exceptions"] == 0
    assert result["fuzz_corrupt_accepted_guaranteed_classes"] == 0
    assert result["sensor_frame_bytes"] == 32
    assert result["decode_frames_per_s"] > 0
    assert sum(c["inputs"] for c in result["fuzz_by_class"].values()) == 3000


def test_bench_protocol_refuses_a_zero_budget() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "echodrive", "bench", "protocol", "--fuzz-inputs", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    assert "echodrive: error: --fuzz-inputs must be at least 1" in done.stderr
    assert "Traceback" not in done.stderr
