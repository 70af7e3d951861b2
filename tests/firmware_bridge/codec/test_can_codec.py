"""The CAN codec: DBC layout, CRC-8, round trips and every kind of corrupted frame."""

from __future__ import annotations

import dataclasses
import json
import re
from importlib import resources

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from echodrive.errors import ProtocolError
from echodrive.firmware_bridge.codec.can_codec import (
    ALIVE_MODULO,
    MAX_DELTA_COUNTER,
    CanDecoder,
    CanEncoder,
    Node,
    frame_crc,
    frame_ids,
    frames_per_message,
    load_database,
)
from echodrive.firmware_bridge.codec.crc import CRC8_CHECK, crc8_j1850
from echodrive.firmware_bridge.messages import (
    MAX_RANGE_MM,
    MIN_RANGE_MM,
    NO_ECHO_MM,
    DeviceStatus,
    Heartbeat,
    MotorCommand,
    MsgType,
    SensorFrame,
    SensorStatus,
)

U32_MAX = 2**32 - 1
VECTORS = json.loads(
    resources.files("echodrive.firmware_bridge.codec").joinpath("test_vectors.json").read_text()
)["can"]
CLASSES = {"SENSOR_RANGES": SensorFrame, "MOTOR_COMMAND": MotorCommand}
CLASSES |= {"HEARTBEAT": Heartbeat, "DEVICE_STATUS": DeviceStatus}


def sweep(seq: int, base_mm: int = 1000) -> SensorFrame:
    return SensorFrame(
        ranges_mm=tuple(base_mm + i for i in range(7)),
        status=(0,) * 7,
        device_time_us=seq * 100_000,
        seq=seq,
    )


def roundtrip(message, sender: Node):
    frames = CanEncoder(sender).encode(message)
    decoder = CanDecoder(sender.peer)
    out = [decoder.feed(f) for f in frames]
    assert out[:-1] == [None] * (len(frames) - 1)
    return out[-1], decoder


# -- CRC and DBC -------------------------------------------------------------------


def test_crc8_j1850_matches_catalogue_check_value():
    assert crc8_j1850(b"123456789") == CRC8_CHECK == 0x4B


@pytest.mark.parametrize(
    ("data_hex", "crc"),
    [  # AUTOSAR SWS CRC Library, Crc_CalculateCRC8 examples
        ("00000000", 0x59),
        ("F20183", 0x37),
        ("0FAA0055", 0x79),
        ("00FF5511", 0xB8),
        ("332255AABBCCDDEEFF", 0xCB),
        ("926B55", 0x8C),
        ("FFFFFFFF", 0x74),
    ],
)
def test_crc8_j1850_matches_autosar_examples(data_hex, crc):
    assert crc8_j1850(bytes.fromhex(data_hex)) == crc


def test_every_dbc_frame_has_the_e2e_header_a_cycle_time_and_a_comment():
    db = load_database()
    assert len(db.messages) == 11
    for message in db.messages:
        assert message.length == 8 and not message.is_extended_frame
        assert message.frame_id <= 0x7FF
        header = {s.name: (s.start, s.length) for s in message.signals}
        assert header["crc"] == (0, 8)
        assert header["alive_counter"] == (8, 4)
        assert header["seq"] == (16, 8)
        assert message.cycle_time in (100, 200, 1000), message.name
        assert message.comment, message.name
        assert len(message.senders) == 1


def test_motor_command_wins_arbitration_and_parts_ascend_in_send_order():
    host_ids = frame_ids(Node.HOST)
    device_ids = frame_ids(Node.DEVICE)
    assert (
        min(host_ids + device_ids) == load_database().get_message_by_name("MotorCommand").frame_id
    )
    assert not set(host_ids) & set(device_ids)
    for msg in (sweep(3), DeviceStatus(1, 0, 0, 0, 0, 0)):
        ids = [f.arbitration_id for f in CanEncoder(Node.DEVICE).encode(msg)]
        assert ids == sorted(ids)
    assert frames_per_message(MsgType.SENSOR_RANGES) == 5
    assert frames_per_message(MsgType.DEVICE_STATUS) == 3


# -- round trips --------------------------------------------------------------------

EXTREME_MESSAGES = [
    (SensorFrame((NO_ECHO_MM,) * 7, (1,) * 7, U32_MAX, seq=255), Node.DEVICE),
    (SensorFrame((MIN_RANGE_MM,) * 7, (0,) * 7, 0, seq=0), Node.DEVICE),
    (
        SensorFrame(
            (MIN_RANGE_MM, MAX_RANGE_MM, NO_ECHO_MM, 21, 3999, 1000, NO_ECHO_MM),
            (0, 2, 1, 4, 8, 14, 15),
            77,
            9,
        ),
        Node.DEVICE,
    ),
    (MotorCommand(0, 500, 500, answers_seq=0, seq=0), Node.HOST),
    (MotorCommand(3, -1000, 1000, answers_seq=255, seq=255), Node.HOST),
    (MotorCommand(7, -1000, 350, answers_seq=3, seq=4), Node.HOST),
    (MotorCommand(1, 0, 0, answers_seq=17, seq=18), Node.HOST),
    (Heartbeat(0, seq=0), Node.HOST),
    (Heartbeat(U32_MAX, seq=255), Node.HOST),
    (Heartbeat(U32_MAX, seq=255), Node.DEVICE),
    (DeviceStatus(0x0102, 0x000F, 2, 0xFFFF, 0xFFFF, U32_MAX, 0x0F, 15, 255, seq=255), Node.DEVICE),
    (DeviceStatus(0, 0, 3, 0, 0, 0, reset_cause=8, max_held_sweeps=2, seq=0), Node.DEVICE),
]


@pytest.mark.parametrize(("message", "sender"), EXTREME_MESSAGES)
def test_every_message_round_trips_including_extremes(message, sender):
    decoded, decoder = roundtrip(message, sender)
    assert decoded == message
    assert decoder.stats.messages_ok == 1
    assert decoder.stats.frames_ok == frames_per_message(
        {SensorFrame: MsgType.SENSOR_RANGES, DeviceStatus: MsgType.DEVICE_STATUS}.get(
            type(message), MsgType.HEARTBEAT
        )
    )


@st.composite
def sensor_frames(draw) -> SensorFrame:
    status = draw(st.lists(st.integers(0, 31), min_size=7, max_size=7))
    # NO_ECHO_MM exactly where the NO_ECHO bit is set: the rule of fields.py.
    ranges = [
        NO_ECHO_MM if s & SensorStatus.NO_ECHO else draw(st.integers(MIN_RANGE_MM, MAX_RANGE_MM))
        for s in status
    ]
    return SensorFrame(
        tuple(ranges), tuple(status), draw(st.integers(0, U32_MAX)), draw(st.integers(0, 255))
    )


@settings(max_examples=60, deadline=None)
@given(sensor_frames())
def test_arbitrary_sensor_frames_round_trip(message):
    assert roundtrip(message, Node.DEVICE)[0] == message


def test_no_echo_is_decoded_as_its_raw_value():
    decoded, _ = roundtrip(SensorFrame((NO_ECHO_MM,) * 7, (1,) * 7, 0), Node.DEVICE)
    assert decoded.ranges_mm == (0xFFFF,) * 7


@pytest.mark.parametrize(
    ("message", "field"),
    [
        (MotorCommand(8, 0, 0, 0), "MotorCommand.action"),
        (MotorCommand(0, 1001, 0, 0), "MotorCommand.left_permille"),
        (MotorCommand(0, 0, -1001, 0), "MotorCommand.right_permille"),
        (MotorCommand(0, 0, 0, 256), "MotorCommand.answers_seq"),
        (MotorCommand(0, 0.5, 0, 0), "MotorCommand.left_permille"),
        (MotorCommand(0, 0, 0, 0, seq=-1), "MotorCommand.seq"),
        (Heartbeat(2**32), "Heartbeat.uptime_ms"),
        (Heartbeat(float("nan")), "Heartbeat.uptime_ms"),
        (DeviceStatus(1, 0x10, 0, 0, 0, 0), "DeviceStatus.fault_flags"),
        (DeviceStatus(1, 0, 4, 0, 0, 0), "DeviceStatus.watchdog"),
        (DeviceStatus(1, 0, 0, 0, 0, 0, reset_cause=16), "DeviceStatus.reset_cause"),
        (DeviceStatus(1, 0, 0, 0, 0, 0, max_held_sweeps=16), "DeviceStatus.max_held_sweeps"),
        (DeviceStatus(1, 0, 0, 0, 0, 0, unknown_motions=256), "DeviceStatus.unknown_motions"),
        (SensorFrame((19,) + (100,) * 6, (0,) * 7, 0), r"SensorFrame.ranges_mm[0]=19"),
        (SensorFrame((100,) * 6 + (4001,), (0,) * 7, 0), r"SensorFrame.ranges_mm[6]=4001"),
        (SensorFrame((100,) * 7, (0,) * 6 + (32,), 0), r"SensorFrame.status[6]=32"),
        (SensorFrame((100,) * 7, (1,) + (0,) * 6, 0), r"SensorFrame.status[0] says NO_ECHO"),
    ],
)
def test_encoder_rejects_bad_fields_naming_them(message, field):
    sender = Node.HOST if isinstance(message, (MotorCommand, Heartbeat)) else Node.DEVICE
    with pytest.raises(ProtocolError, match=re.escape(field)):
        CanEncoder(sender).encode(message)


def test_encoder_accepts_numpy_integers():
    command = MotorCommand(np.int64(2), np.int16(300), np.int32(700), np.uint8(5))
    decoded, _ = roundtrip(command, Node.HOST)
    assert decoded == MotorCommand(2, 300, 700, 5)


def test_encoder_names_the_bad_sensor_and_keeps_its_counters_on_error():
    encoder = CanEncoder(Node.DEVICE)
    bad = SensorFrame((100, 100, 70_000, 100, 100, 100, 100), (0,) * 7, 0)
    with pytest.raises(ProtocolError, match=r"SensorFrame\.ranges_mm\[2\]=70000"):
        encoder.encode(bad)
    first = encoder.encode(sweep(0))
    assert [f.data[1] & 0x0F for f in first] == [0] * 5


def test_a_node_cannot_send_the_other_nodes_messages():
    with pytest.raises(ProtocolError, match="SensorFrame is not sent by the HOST"):
        CanEncoder(Node.HOST).encode(sweep(0))
    with pytest.raises(ProtocolError, match="MotorCommand is not sent by the DEVICE"):
        CanEncoder(Node.DEVICE).encode(MotorCommand(0, 0, 0, 0))


def test_alive_counter_advances_per_id_and_wraps():
    encoder, decoder = CanEncoder(Node.DEVICE), CanDecoder(Node.HOST)
    delivered = 0
    for seq in range(2 * ALIVE_MODULO + 3):
        frames = encoder.encode(sweep(seq % 256))
        assert {f.data[1] & 0x0F for f in frames} == {seq % ALIVE_MODULO}
        delivered += [decoder.feed(f) for f in frames][-1] is not None
    assert delivered == 2 * ALIVE_MODULO + 3
    assert decoder.stats.alive_errors == 0 and decoder.stats.lost_frames == 0


# -- corrupted frames ---------------------------------------------------------------


def frames_of(encoder: CanEncoder, seqs) -> list[list[can.Message]]:
    return [encoder.encode(sweep(s)) for s in seqs]


def feed_all(decoder: CanDecoder, frames) -> list:
    return [m for f in frames if (m := decoder.feed(f)) is not None]


def test_every_single_bit_flip_is_caught_by_the_crc():
    encoder = CanEncoder(Node.DEVICE)
    good = encoder.encode(sweep(1))
    for part in range(5):
        for bit in range(64):
            decoder = CanDecoder(Node.HOST)
            frames = [
                can.Message(
                    arbitration_id=f.arbitration_id, is_extended_id=False, data=bytearray(f.data)
                )
                for f in good
            ]
            frames[part].data[bit // 8] ^= 1 << (bit % 8)
            assert feed_all(decoder, frames) == []
            assert decoder.stats.crc_errors == 1


def test_bad_crc_drops_the_sweep_and_the_next_one_arrives():
    encoder, decoder = CanEncoder(Node.DEVICE), CanDecoder(Node.HOST)
    s0, s1, s2 = frames_of(encoder, (0, 1, 2))
    s1[2].data[4] ^= 0x10
    got = feed_all(decoder, s0 + s1 + s2)
    assert [m.seq for m in got] == [0, 2]
    assert decoder.stats.crc_errors == 1
    assert decoder.stats.incomplete_messages == 1
    assert decoder.stats.seq_gaps == 1


def test_a_frame_on_the_wrong_id_fails_the_crc():
    frame = CanEncoder(Node.DEVICE).encode(sweep(0))[0]
    decoder = CanDecoder(Node.HOST)
    moved = can.Message(
        arbitration_id=frame.arbitration_id + 1, is_extended_id=False, data=frame.data
    )
    assert decoder.feed(moved) is None
    assert decoder.stats.crc_errors == 1


def test_repeated_alive_counter_is_a_sequence_error_and_drops_the_sweep():
    encoder, decoder = CanEncoder(Node.DEVICE), CanDecoder(Node.HOST)
    s0, s1 = frames_of(encoder, (0, 1))
    duplicated = [*s0[:3], s0[2], *s0[3:]]
    assert feed_all(decoder, duplicated + s1) == [sweep(1)]
    assert decoder.stats.alive_repeats == 1
    assert decoder.stats.incomplete_messages == 1


def test_stale_sweep_replayed_whole_is_not_delivered_twice():
    encoder, decoder = CanEncoder(Node.DEVICE), CanDecoder(Node.HOST)
    (s0,) = frames_of(encoder, (0,))
    assert feed_all(decoder, s0 + s0) == [sweep(0)]
    assert decoder.stats.alive_repeats == 5


def test_skipped_alive_counter_counts_lost_frames_and_missing_part_drops_the_sweep():
    encoder, decoder = CanEncoder(Node.DEVICE), CanDecoder(Node.HOST)
    s0, s1, s2 = frames_of(encoder, (0, 1, 2))
    del s1[3]  # part 4 of sweep 1 never arrives
    got = feed_all(decoder, s0 + s1 + s2)
    assert [m.seq for m in got] == [0, 2]
    assert decoder.stats.lost_frames == 1  # part 4's counter skipped one in sweep 2
    assert decoder.stats.incomplete_messages == 1
    assert decoder.stats.seq_gaps == 1


def test_missing_last_part_is_noticed_when_the_next_sweep_starts():
    encoder, decoder = CanEncoder(Node.DEVICE), CanDecoder(Node.HOST)
    s0, s1 = frames_of(encoder, (0, 1))
    assert feed_all(decoder, s0[:4] + s1) == [sweep(1)]
    assert decoder.stats.incomplete_messages == 1


def test_parts_of_two_sweeps_are_never_mixed():
    encoder, decoder = CanEncoder(Node.DEVICE), CanDecoder(Node.HOST)
    s0, s1, s2 = frames_of(encoder, (0, 1, 2))
    assert feed_all(decoder, s0[:2] + s1[2:] + s2) == [sweep(2)]
    assert decoder.stats.incomplete_messages == 2  # sweep 0 cut short, sweep 1 headless


def test_alive_counter_jump_beyond_max_delta_drops_and_resyncs():
    encoder, decoder = CanEncoder(Node.DEVICE), CanDecoder(Node.HOST)
    sweeps = frames_of(encoder, range(MAX_DELTA_COUNTER + 3))
    kept = [sweeps[0], sweeps[-2], sweeps[-1]]  # MAX_DELTA_COUNTER + 1 sweeps vanished
    got = feed_all(decoder, [f for s in kept for f in s])
    assert [m.seq for m in got] == [0, MAX_DELTA_COUNTER + 2]
    assert decoder.stats.alive_jumps == 5
    assert decoder.stats.incomplete_messages == 1


def test_host_joining_mid_sweep_waits_quietly_for_the_next_one():
    encoder, decoder = CanEncoder(Node.DEVICE), CanDecoder(Node.HOST)
    s0, s1 = frames_of(encoder, (0, 1))
    assert feed_all(decoder, s0[2:] + s1) == [sweep(1)]
    assert decoder.stats.incomplete_messages == 0


def _raw_frame(name: str, signals: dict) -> can.Message:
    """A frame with a correct CRC but values the encoder would refuse."""
    part = load_database().get_message_by_name(name)
    data = bytearray(part.encode({"crc": 0, **signals}, scaling=False, strict=False))
    data[0] = frame_crc(part.frame_id, data)
    return can.Message(arbitration_id=part.frame_id, is_extended_id=False, data=data)


def test_out_of_range_values_with_a_valid_crc_are_dropped():
    decoder = CanDecoder(Node.DEVICE)
    command = {"alive_counter": 0, "seq": 0, "answers_seq": 0, "right_permille": 0}
    frame = _raw_frame("MotorCommand", {**command, "action": 0, "left_permille": 2000})
    assert decoder.feed(frame) is None
    assert decoder.stats.out_of_range == 1
    # An unknown action code is the first value that fails, under its own counter.
    both = _raw_frame(
        "MotorCommand", {**command, "alive_counter": 1, "action": 9, "left_permille": 2000}
    )
    assert decoder.feed(both) is None
    assert (decoder.stats.unknown_motions, decoder.stats.out_of_range) == (1, 1)
    counters = decoder.stats.counters()
    assert counters.unknown_motions == 1 and counters.other_errors == counters.frames_rejected == 2


# -- the CAN vectors of test_vectors.json -----------------------------------------------


def _vector_frames(vector: dict) -> list[can.Message]:
    return [
        can.Message(
            arbitration_id=int(f["id"], 16), is_extended_id=False, data=bytes.fromhex(f["data_hex"])
        )
        for f in vector["frames"]
    ]


@pytest.mark.parametrize("vector", VECTORS["valid"], ids=lambda v: v["name"])
def test_can_vector_encodes_to_its_frames_and_decodes_to_its_fields(vector):
    sender = Node(vector["sender"])
    message = CLASSES[vector["type"]](
        **{k: tuple(v) if isinstance(v, list) else v for k, v in vector["fields"].items()}
    )
    encoded = [
        {"id": f"0x{f.arbitration_id:03X}", "data_hex": bytes(f.data).hex()}
        for f in CanEncoder(sender).encode(message)
    ]
    assert encoded == vector["frames"]
    assert feed_all(CanDecoder(sender.peer), _vector_frames(vector)) == [message]


@pytest.mark.parametrize("vector", VECTORS["invalid"], ids=lambda v: v["name"])
def test_invalid_can_vector_is_dropped_and_counted_once_under_its_counter(vector):
    decoder = CanDecoder(Node(vector["sender"]).peer)
    assert feed_all(decoder, _vector_frames(vector)) == []
    stats = dataclasses.asdict(decoder.stats)
    assert stats[vector["counter"]] == 1
    assert sum(stats[k] for k in ("crc_errors", "out_of_range", "unknown_motions")) == 1


def test_a_sweep_with_an_impossible_range_is_dropped_whole():
    host = CanDecoder(Node.HOST)
    frames = CanEncoder(Node.DEVICE).encode(sweep(0))
    frames[0] = _raw_frame(
        "SensorRanges1",
        {"alive_counter": 0, "seq": 0, "range0_mm": 5, "range1_mm": 1001, "status0": 0},
    )
    assert feed_all(host, frames) == []
    assert host.stats.out_of_range == 1 and host.stats.crc_errors == 0


def test_malformed_and_foreign_frames_are_counted_not_decoded():
    decoder = CanDecoder(Node.HOST)
    good = CanEncoder(Node.DEVICE).encode(sweep(0))[0]
    frame_id = good.arbitration_id
    short = can.Message(arbitration_id=frame_id, is_extended_id=False, data=good.data[:7])
    remote = can.Message(arbitration_id=frame_id, is_extended_id=False, is_remote_frame=True, dlc=8)
    extended = can.Message(arbitration_id=frame_id, is_extended_id=True, data=good.data)
    own = CanEncoder(Node.HOST).encode(MotorCommand(0, 0, 0, 0))[0]
    other = can.Message(arbitration_id=0x7DF, is_extended_id=False, data=bytes(8))
    error = can.Message(arbitration_id=frame_id, is_extended_id=False, is_error_frame=True)
    for frame in (short, remote, extended, own, other, error):
        assert decoder.feed(frame) is None
    assert decoder.stats.malformed_frames == 2
    assert decoder.stats.unknown_ids == 3
    assert decoder.stats.error_frames == 1


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from((*frame_ids(Node.DEVICE), 0x80, 0x7FF)),
            st.binary(min_size=0, max_size=8),
        ),
        max_size=20,
    )
)
def test_decoder_never_raises_on_arbitrary_frames(frames):
    decoder = CanDecoder(Node.HOST)
    for frame_id, data in frames:
        decoder.feed(can.Message(arbitration_id=frame_id, is_extended_id=False, data=data))
