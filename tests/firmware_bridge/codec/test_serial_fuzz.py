"""Serial protocol property tests (hypothesis) and a small run of the bench's mutation fuzz."""

from __future__ import annotations

import dataclasses
import itertools

from hypothesis import given, settings
from hypothesis import strategies as st

from echodrive.errors import ProtocolError
from echodrive.firmware_bridge.codec.fuzz import GUARANTEED, Mutation, run_fuzz
from echodrive.firmware_bridge.codec.serial_codec import decode_frame, encode
from echodrive.firmware_bridge.codec.serial_decoder import FrameDecoder
from echodrive.firmware_bridge.messages import (
    MAX_RANGE_MM,
    MIN_RANGE_MM,
    NO_ECHO_MM,
    DeviceStatus,
    Heartbeat,
    MotorCommand,
    SensorFrame,
)

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFF_FFFF)


@st.composite
def sensor_frames(draw: st.DrawFn) -> SensorFrame:
    ranges, status = [], []
    for _ in range(7):
        no_echo = draw(st.booleans())
        ranges.append(NO_ECHO_MM if no_echo else draw(st.integers(MIN_RANGE_MM, MAX_RANGE_MM)))
        # The NO_ECHO bit exactly with NO_ECHO_MM (fields.py), other bits at random.
        status.append(draw(st.integers(0, 0x1F)) & ~0x01 | (0x01 if no_echo else 0))
    return SensorFrame(tuple(ranges), tuple(status), draw(u32), draw(u8))


messages = st.one_of(
    sensor_frames(),
    st.builds(
        MotorCommand, st.integers(0, 7), st.integers(-1000, 1000), st.integers(-1000, 1000), u8, u8
    ),
    st.builds(Heartbeat, u32, u8),
    st.builds(
        DeviceStatus, u16, st.integers(0, 0x0F), st.integers(0, 3), u16, u16, u32,
        st.integers(0, 0x0F), st.integers(0, 15), u8, seq=u8,
    ),
)  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(messages)
def test_any_valid_message_round_trips(message: object) -> None:
    frame = encode(message)
    assert frame.endswith(b"\x00") and b"\x00" not in frame[:-1]
    assert decode_frame(frame) == message
    assert FrameDecoder().feed(frame) == [message]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_decoder_never_raises_and_accounts_for_every_byte(data: bytes) -> None:
    decoder = FrameDecoder()
    got = decoder.feed(data)
    stats = decoder.stats
    assert stats.frames_ok == len(got)
    # Every non-delimiter byte is either buffered, part of an accepted frame, or discarded.
    accepted = sum(len(encode(m)) - 1 for m in got)
    assert accepted + stats.bytes_discarded + decoder.buffered_bytes == len(data) - data.count(0)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.one_of(messages.map(encode), st.binary(max_size=40)), max_size=12),
    st.lists(st.integers(0, 2000), max_size=20),
)
def test_chunked_feeding_equals_whole_feeding(pieces: list[bytes], cuts: list[int]) -> None:
    stream = b"".join(pieces)
    whole = FrameDecoder()
    expected = whole.feed(stream)
    chunked = FrameDecoder()
    got = []
    bounds = sorted({min(c, len(stream)) for c in cuts} | {0, len(stream)})
    for start, stop in itertools.pairwise(bounds):
        got += chunked.feed(stream[start:stop])
    assert got == expected
    assert chunked.stats == whole.stats
    assert chunked.buffered_bytes == whole.buffered_bytes


@settings(max_examples=150, deadline=None)
@given(
    st.sampled_from([SensorFrame, MotorCommand, Heartbeat, DeviceStatus]),
    st.lists(
        st.one_of(
            st.integers(-(2**33), 2**33), st.floats(allow_nan=True), st.none(), st.text(max_size=2)
        ),
        min_size=7,
        max_size=7,
    ),
)
def test_encoder_either_round_trips_or_raises_protocol_error(cls: type, values: list) -> None:
    fields = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for name, value in zip(fields, values, strict=False):
        kwargs[name] = (value,) * 7 if name in ("ranges_mm", "status") else value
    message = cls(**kwargs)
    try:
        frame = encode(message)
    except ProtocolError:
        return
    assert decode_frame(frame) == message


def test_mutation_fuzz_small_budget_finds_no_exception_and_no_corrupt_accept() -> None:
    report = run_fuzz(n_inputs=9000, seed=1, workers=1)
    assert report["first_error"] is None
    by_class = report["by_class"]
    assert set(by_class) == {m.name.lower() for m in Mutation}
    for name, counts in by_class.items():
        assert counts["inputs"] > 500
        assert counts["exceptions"] == 0
        assert counts["corrupt_accepted"] == 0, name
    for mutation in GUARANTEED:
        assert by_class[mutation.name.lower()]["guaranteed_zero"]
    # Frames with a good CRC around a bad header or value all reach the field checks.
    recrc = by_class["recrc"]
    assert recrc["frames_ok"] == 0 and recrc["corrupt_passed_crc"] > 0
