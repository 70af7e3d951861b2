"""A mutation fuzz of the serial stream decoder (part of ``echodrive bench protocol``).

The fuzz takes valid frames, damages them in one of the :class:`Mutation`
ways, feeds each one to a :class:`~.serial_decoder.FrameDecoder` between
delimiters, and counts exceptions and *corrupt accepts*: messages returned
that differ from every message the input was made from.

A CRC-16 is not a proof against everything. The classes below say which
results are guaranteed and which are statistical (see docs/protocol.md):
1 to 3 flipped bits are always caught (Hamming distance 4), and frames with a
good CRC around a bad header or value are always rejected by the field
checks. Random multi-byte damage that survives the COBS and length checks
passes the CRC with probability 2**-16, so the report lists, per class, how
many damaged frames reached the CRC check, how many got through it, and how
many of those the field checks still caught, next to the 2**-16 expectation.
"""

from __future__ import annotations

import enum
import random
import struct
import traceback
from typing import Any

from echodrive.firmware_bridge import messages as m
from echodrive.firmware_bridge.codec.cobs import cobs_decode
from echodrive.firmware_bridge.codec.serial_codec import encode, frame_from_body
from echodrive.firmware_bridge.codec.serial_decoder import FrameDecoder
from echodrive.firmware_bridge.fields import MAX_HELD_SWEEPS_LIMIT
from echodrive.layout import Motion

__all__ = ["GUARANTEED", "POOL_SIZE", "Mutation", "mutate", "random_message", "run_fuzz"]

_CRC_PASS_PROBABILITY = 2.0**-16  # random error pattern passing a 16-bit CRC
POOL_SIZE = 512  # valid frames each fuzz worker mutates
_STATS_KEYS = (
    "frames_ok",
    "framing_errors",
    "crc_errors",
    "bad_versions",
    "unknown_types",
    "bad_lengths",
    "unknown_motions",
    "bad_values",
    "oversize_frames",
    "bytes_discarded",
)


class Mutation(enum.IntEnum):
    """Ways the fuzzer damages a valid wire frame."""

    BIT_FLIPS = 0  # 1..3 bits in data bytes, none made 0x00: always caught (CRC HD 4)
    FRAMING_BIT_FLIPS = 1  # 1..3 bits that hit a COBS code byte or delimiter, or make a 0x00
    BURST = 2  # 2..16 adjacent bits scrambled inside the frame
    BYTE_SUBSTITUTION = 3  # 1..4 random bytes replaced by random values
    INSERT_DELETE = 4  # 1..3 bytes inserted or deleted
    TRUNCATE = 5  # frame cut short
    SPLICE = 6  # the head of one frame glued to the tail of another
    GARBAGE = 7  # random bytes, biased towards 0x00, 0xFF and header bytes
    RECRC = 8  # good CRC around a bad version, type, length or value: always caught


#: Classes whose corrupt accepts must be zero by construction, not by luck.
GUARANTEED = frozenset({Mutation.BIT_FLIPS, Mutation.RECRC})


def random_message(rng: random.Random) -> Any:
    """A valid message of a random type with random in-range fields."""
    kind = rng.randrange(4)
    seq = rng.randrange(256)
    if kind == 0:
        no_echo = [rng.random() < 0.2 for _ in range(7)]
        ranges = tuple(
            m.NO_ECHO_MM if ne else rng.randrange(m.MIN_RANGE_MM, m.MAX_RANGE_MM + 1)
            for ne in no_echo
        )
        status = tuple(
            (m.SensorStatus.NO_ECHO if ne else 0) | rng.choice((0, 0, 0, 2, 4, 8, 16))
            for ne in no_echo
        )
        return m.SensorFrame(ranges, tuple(int(s) for s in status), rng.getrandbits(32), seq)
    if kind == 1:
        return m.MotorCommand(
            rng.randrange(len(Motion)),
            rng.randint(-1000, 1000),
            rng.randint(-1000, 1000),
            rng.randrange(256),
            seq,
        )
    if kind == 2:
        return m.Heartbeat(rng.getrandbits(32), seq)
    return m.DeviceStatus(
        rng.getrandbits(16),
        rng.getrandbits(4),
        rng.randrange(len(m.WatchdogState)),
        rng.getrandbits(16),
        rng.getrandbits(16),
        rng.getrandbits(32),
        reset_cause=rng.getrandbits(4),
        max_held_sweeps=rng.randrange(MAX_HELD_SWEEPS_LIMIT + 1),
        unknown_motions=rng.getrandbits(8),
        seq=seq,
    )


def framing_positions(frame: bytes) -> frozenset[int]:
    """Indices of a wire frame's COBS code bytes and its delimiter."""
    positions = {len(frame) - 1}
    i = 0
    while i < len(frame) - 1:
        positions.add(i)
        i += frame[i]
    return frozenset(positions)


def _flip_bits(
    rng: random.Random, frame: bytes, framing: frozenset[int], in_framing: bool
) -> bytes:
    """Flip 1..3 bits of ``frame``, drawn until they are of the wanted kind.

    Flips that miss the framing bytes and leave no byte 0x00 reach the CRC as
    exactly those bit errors (COBS copies data bytes unchanged). The others
    (``in_framing``) hit a code byte or the delimiter, or make a new 0x00, and
    so move or split the frame.
    """
    n_bits = rng.randint(1, 3)
    while True:
        out = bytearray(frame)
        touched = set()
        for bit in rng.sample(range(len(frame) * 8), n_bits):
            out[bit >> 3] ^= 1 << (bit & 7)
            touched.add(bit >> 3)
        changes_framing = not framing.isdisjoint(touched) or not all(out[i] for i in touched)
        if changes_framing == in_framing:
            return bytes(out)


def _burst(rng: random.Random, frame: bytes) -> bytearray:
    width = rng.randint(2, 16)  # [bits]
    start = rng.randrange(len(frame) * 8 - width + 1)
    # First and last bit of the burst always flip, so its length is exactly `width`.
    pattern = 1 | (1 << (width - 1)) | rng.getrandbits(width)
    value = int.from_bytes(frame, "big") ^ (pattern << (len(frame) * 8 - start - width))
    return bytearray(value.to_bytes(len(frame), "big"))


def _recrc(rng: random.Random, frame: bytes) -> bytes:
    """A frame with a good CRC but a header or payload the decoder must refuse."""
    body = bytearray(cobs_decode(frame[:-1])[:-2])  # type: ignore[index]
    how = rng.randrange(4)
    if how == 0:
        body[0] = rng.choice([v for v in range(256) if v != m.PROTOCOL_VERSION])
    elif how == 1:
        body[1] = rng.choice([v for v in range(256) if not 1 <= v <= 4])
    elif how == 2:
        body = body[: rng.randrange(len(body))] if rng.random() < 0.5 else body + rng.randbytes(3)
    else:
        _break_a_value(rng, body)
    return frame_from_body(bytes(body))


def _break_a_value(rng: random.Random, body: bytearray) -> None:
    """Put one field out of its documented range (header bytes 0..2 stay)."""
    kind = body[1]
    if kind == 1:  # SENSOR_RANGES: range beyond 4000 mm or a reserved status bit
        if rng.random() < 0.5:
            struct.pack_into("<H", body, 7 + 2 * rng.randrange(7), rng.randint(4001, 0xFFFE))
        else:
            body[21 + rng.randrange(7)] |= 0x20 << rng.randrange(3)
    elif kind == 2:  # MOTOR_COMMAND: an action that is no Motion, or |duty| > 1000
        if rng.random() < 0.5:
            body[3] = rng.randint(len(Motion), 255)
        else:
            struct.pack_into(
                "<h",
                body,
                5 + 2 * rng.randrange(2),
                rng.choice((-1, 1)) * rng.randint(1001, 0x7FFF),
            )
    elif kind == 4:  # DEVICE_STATUS: no WatchdogState, reserved fault or reset bits, held > 15
        which = rng.randrange(4)
        if which == 0:
            body[15] = rng.randint(len(m.WatchdogState), 255)
        elif which == 1:
            struct.pack_into("<H", body, 5, rng.randint(0x10, 0xFFFF) & ~0xF | 0x10)
        elif which == 2:
            body[16] |= 0x10 << rng.randrange(4)
        else:
            body[17] = rng.randint(MAX_HELD_SWEEPS_LIMIT + 1, 255)
    else:  # HEARTBEAT has no invalid values: break its length instead
        del body[-1]


def mutate(rng: random.Random, how: Mutation, frame: bytes, other: bytes) -> bytes:
    """``frame`` (a full wire frame) damaged the ``how`` way; ``other`` feeds SPLICE."""
    if how in (Mutation.BIT_FLIPS, Mutation.FRAMING_BIT_FLIPS):
        return _flip_bits(rng, frame, framing_positions(frame), how == Mutation.FRAMING_BIT_FLIPS)
    if how == Mutation.BURST:
        return bytes(_burst(rng, frame[:-1])) + frame[-1:]
    if how == Mutation.BYTE_SUBSTITUTION:
        out = bytearray(frame)
        for i in rng.sample(range(len(frame)), rng.randint(1, 4)):
            out[i] = rng.getrandbits(8)
        return bytes(out)
    if how == Mutation.INSERT_DELETE:
        out = bytearray(frame)
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(len(out) + 1)
            if rng.random() < 0.5 and len(out) > 1:
                del out[min(i, len(out) - 1)]
            else:
                out.insert(i, rng.getrandbits(8))
        return bytes(out)
    if how == Mutation.TRUNCATE:
        return frame[: rng.randrange(1, len(frame) - 1)]
    if how == Mutation.SPLICE:
        return frame[: rng.randrange(1, len(frame))] + other[rng.randrange(1, len(other)) :]
    if how == Mutation.GARBAGE:
        alphabet = (0x00, 0xFF, 0x01, 0x02, 0x03, 0x04)
        return bytes(
            rng.choice(alphabet) if rng.random() < 0.3 else rng.getrandbits(8)
            for _ in range(rng.randint(1, 80))
        )
    return _recrc(rng, frame)


def fuzz_chunk(job: tuple[int, int]) -> dict[str, Any]:
    """Run ``n`` fuzz inputs with seed ``seed``; per-class counters as plain dicts."""
    n, seed = job
    rng = random.Random(seed)
    pool = [(msg, encode(msg)) for msg in (random_message(rng) for _ in range(POOL_SIZE))]
    decoders = [FrameDecoder() for _ in Mutation]
    classes = [
        {"inputs": 0, "intact_accepted": 0, "corrupt_accepted": 0, "exceptions": 0}
        for _ in Mutation
    ]
    first_error = None
    for _ in range(n):
        how = Mutation(rng.randrange(len(Mutation)))
        msg, frame = pool[rng.randrange(POOL_SIZE)]
        other_msg, other = pool[rng.randrange(POOL_SIZE)]
        counts = classes[how]
        counts["inputs"] += 1
        try:
            data = mutate(rng, how, frame, other)
            for got in decoders[how].feed(b"\x00" + data + b"\x00"):
                if got == msg or (how == Mutation.SPLICE and got == other_msg):
                    counts["intact_accepted"] += 1
                else:
                    counts["corrupt_accepted"] += 1
        except Exception:  # the decoder must never raise: count and keep going
            counts["exceptions"] += 1
            first_error = first_error or traceback.format_exc()
    for counts, decoder in zip(classes, decoders, strict=True):
        stats = decoder.stats.to_dict()
        counts.update({key: stats[key] for key in _STATS_KEYS})
    return {"classes": classes, "first_error": first_error}


def _merge(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Sum per-class counters of all chunks and derive the CRC figures."""
    by_class: dict[str, dict[str, Any]] = {}
    for how in Mutation:
        total = {
            key: sum(r["classes"][how][key] for r in results) for key in results[0]["classes"][how]
        }
        passed_crc_rejected = sum(
            total[k]
            for k in (
                "bad_versions",
                "unknown_types",
                "bad_lengths",
                "unknown_motions",
                "bad_values",
            )
        )
        corrupt_passed_crc = passed_crc_rejected + total["corrupt_accepted"]
        total["corrupt_passed_crc"] = corrupt_passed_crc
        if how != Mutation.RECRC:  # RECRC frames carry a good CRC on purpose
            reached_crc = total["crc_errors"] + corrupt_passed_crc
            total["corrupt_reached_crc"] = reached_crc
            total["expected_corrupt_passed_crc"] = round(reached_crc * _CRC_PASS_PROBABILITY, 3)
        total["guaranteed_zero"] = how in GUARANTEED
        by_class[how.name.lower()] = total
    first_error = next((r["first_error"] for r in results if r["first_error"]), None)
    return {"by_class": by_class, "first_error": first_error}


def run_fuzz(n_inputs: int, seed: int, workers: int) -> dict[str, Any]:
    """Fuzz with ``n_inputs`` inputs, split over ``workers`` processes (1: in this one)."""
    n_jobs = max(1, min(n_inputs, 4 * workers))
    jobs = [
        (n_inputs // n_jobs + (i < n_inputs % n_jobs), seed * 1_000_003 + i) for i in range(n_jobs)
    ]
    if workers <= 1:
        results = [fuzz_chunk(job) for job in jobs]
    else:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            results = pool.map(fuzz_chunk, jobs)
    return _merge(results)
