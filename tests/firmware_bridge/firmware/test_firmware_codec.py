"""The firmware's C codec, compiled for the host, against every protocol vector
and against the Python decoder on damaged streams."""

from __future__ import annotations

import dataclasses
import random
import shutil
import subprocess
from pathlib import Path

import pytest
from fil_helpers import (
    FIRMWARE_DIR,
    REPO,
    DeviceStatus,
    FrameDecoder,
    Heartbeat,
    MotorCommand,
    SensorFrame,
    encode,
    frame_from_body,
)

SRC = FIRMWARE_DIR / "src"
HOST_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-O2"]
TYPES = {SensorFrame: "SENSOR_RANGES", MotorCommand: "MOTOR_COMMAND",
         Heartbeat: "HEARTBEAT", DeviceStatus: "DEVICE_STATUS"}  # fmt: skip
LISTS = ("ranges_mm", "status")
STAT_KEYS = ("frames_ok", "framing_errors", "crc_errors", "bad_versions", "unknown_types",
             "bad_lengths", "unknown_motions", "bad_values", "oversize_frames", "seq_gaps",
             "seq_repeats", "bytes_discarded")  # fmt: skip


def _vectors() -> dict:
    import json

    found = [
        p for p in sorted(REPO.glob("firmware_bridge/**/test_vectors.json"))
        if FIRMWARE_DIR not in p.parents
    ]  # fmt: skip
    assert found, "firmware_bridge/**/test_vectors.json not found"
    return json.loads(found[0].read_text())


VECTORS = _vectors()


@pytest.fixture(scope="module")
def codec(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The test driver and codec.c built with the system gcc."""
    if shutil.which("gcc") is None:
        pytest.skip("gcc not found: apt-get install gcc")
    out = tmp_path_factory.mktemp("codec") / "codec_vectors"
    subprocess.run(
        ["gcc", *HOST_FLAGS, f"-I{SRC}", str(FIRMWARE_DIR / "test" / "codec_vectors.c"),
         str(SRC / "codec.c"), "-o", str(out)],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    return out


def run(codec: Path, commands: list[str]) -> list[str]:
    done = subprocess.run(
        [str(codec)], input="\n".join(commands) + "\n", capture_output=True, text=True,
        check=True, timeout=60,
    )  # fmt: skip
    return done.stdout.splitlines()


def parse_message(line: str) -> dict:
    """``TYPE seq=N k=v ...`` as {"type": TYPE, "fields": {...}}."""
    kind, *pairs = line.split()
    fields = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        fields[key] = [int(v) for v in value.split(",")] if key in LISTS else int(value)
    return {"type": kind, "fields": fields}


def as_command(kind: str, fields: dict) -> str:
    items = (f"{k}={','.join(map(str, v)) if k in LISTS else v}" for k, v in fields.items())
    return f"encode {kind} {' '.join(items)}"


def python_view(message: object) -> dict:
    fields = {k: list(v) if isinstance(v, tuple) else v
              for k, v in dataclasses.asdict(message).items()}  # fmt: skip
    return {"type": TYPES[type(message)], "fields": fields}


def test_crc_examples_and_check_value(codec: Path) -> None:
    examples = VECTORS["crc_examples"]
    out = run(codec, [f"crc {e['input_hex']}" for e in examples])
    assert out == [f"crc {int(e['crc'], 16):04x}" for e in examples]
    assert run(codec, ["crc " + b"123456789".hex()]) == [
        f"crc {int(VECTORS['crc']['check'], 16):04x}"
    ]


def test_cobs_examples_encode_and_decode(codec: Path) -> None:
    examples = VECTORS["cobs_examples"]
    encoded = run(codec, [f"cobs_encode {e['data_hex']}" for e in examples])
    decoded = run(codec, [f"cobs_decode {e['encoded_hex']}" for e in examples])
    assert encoded == [e["encoded_hex"] for e in examples]
    assert decoded == [e["data_hex"] for e in examples]


def test_valid_vectors_encode_to_their_frames(codec: Path) -> None:
    valid = VECTORS["valid"]
    out = run(codec, [as_command(v["type"], v["fields"]) for v in valid])
    assert dict(zip([v["name"] for v in valid], out, strict=True)) == {
        v["name"]: v["frame_hex"] for v in valid
    }


def test_valid_vectors_decode_to_their_fields(codec: Path) -> None:
    valid = VECTORS["valid"]
    out = run(codec, [f"decode {v['frame_hex']}" for v in valid])
    for v, line in zip(valid, out, strict=True):
        assert parse_message(line) == {"type": v["type"], "fields": v["fields"]}, v["name"]
    # The COBS layer and the CRC of each frame, as the vectors spell them out.
    bodies = run(codec, [f"cobs_decode {v['frame_hex'][:-2]}" for v in valid])
    assert bodies == [v["decoded_hex"] for v in valid]
    crcs = run(codec, [f"crc {v['decoded_hex'][:-4]}" for v in valid])
    assert crcs == [f"crc {v['crc_hex']}" for v in valid]


def test_invalid_vectors_are_rejected_for_their_reason(codec: Path) -> None:
    invalid = VECTORS["invalid"]
    out = run(codec, [f"decode {v['frame_hex']}" for v in invalid])
    assert {v["name"]: line for v, line in zip(invalid, out, strict=True)} == {
        v["name"]: f"reject {v['reject']}" for v in invalid
    }


def stream_result(lines: list[str]) -> tuple[list[dict], dict]:
    messages, stats = [], {}
    for line in lines:
        if line.startswith("stats "):
            for pair in line.split()[1:]:
                key, _, value = pair.partition("=")
                if key == "seq_gaps_by_type":
                    stats[key] = {t: int(n) for t, _, n in
                                  (x.partition(":") for x in value.split(",") if x)}  # fmt: skip
                else:
                    stats[key] = int(value)
        else:
            messages.append(parse_message(line))
    return messages, stats


def run_streams(codec: Path, streams: list[bytes]) -> list[tuple[list[dict], dict]]:
    out = run(codec, [f"stream {s.hex()}" for s in streams])
    results, current = [], []
    for line in out:
        if line == "end":
            results.append(stream_result(current))
            current = []
        else:
            current.append(line)
    return results


def test_stream_vectors_give_their_messages_and_counters(codec: Path) -> None:
    streams = VECTORS["streams"]
    results = run_streams(codec, [bytes.fromhex(s["stream_hex"]) for s in streams])
    for s, (messages, stats) in zip(streams, results, strict=True):
        assert messages == s["messages"], s["name"]
        assert stats == {**s["stats"], "buffered_bytes": s["buffered_bytes"]}, s["name"]


@pytest.mark.parametrize(
    ("kind", "fields"),
    [
        ("SENSOR_RANGES", {"ranges_mm": [4001, 20, 20, 20, 20, 20, 20], "status": [0] * 7}),
        ("SENSOR_RANGES", {"ranges_mm": [19, 20, 20, 20, 20, 20, 20], "status": [0] * 7}),
        ("SENSOR_RANGES", {"ranges_mm": [20] * 7, "status": [0x20, 0, 0, 0, 0, 0, 0]}),
        ("SENSOR_RANGES", {"ranges_mm": [20] * 7, "status": [1, 0, 0, 0, 0, 0, 0]}),
        ("MOTOR_COMMAND", {"action": 8}),
        ("MOTOR_COMMAND", {"action": 255}),
        ("MOTOR_COMMAND", {"action": 0, "left_permille": 1001}),
        ("MOTOR_COMMAND", {"action": 0, "right_permille": -1001}),
        ("DEVICE_STATUS", {"watchdog": 4}),
        ("DEVICE_STATUS", {"fault_flags": 0x10}),
        ("DEVICE_STATUS", {"reset_cause": 0x10}),
        ("DEVICE_STATUS", {"max_held_sweeps": 16}),
    ],
)
def test_encoder_refuses_values_outside_the_protocol(codec: Path, kind: str, fields: dict) -> None:
    assert run(codec, [as_command(kind, fields)]) == ["refused"]


def _random_message(rng: random.Random) -> object:
    ranges = [rng.choice([0xFFFF, 20, 4000, rng.randint(20, 4000)]) for _ in range(7)]
    status = [(1 if r == 0xFFFF else rng.choice([0, 2, 4, 8])) | rng.choice([0, 0x10])
              for r in ranges]  # fmt: skip
    seq = rng.randint(0, 255)
    return rng.choice([
        SensorFrame(tuple(ranges), tuple(status), rng.getrandbits(32), seq),
        MotorCommand(rng.randint(0, 7), rng.randint(-1000, 1000), rng.randint(-1000, 1000),
                     rng.randint(0, 255), seq),
        Heartbeat(rng.getrandbits(32), seq),
        DeviceStatus(rng.getrandbits(16), rng.randint(0, 15), rng.randint(0, 3),
                     rng.getrandbits(16), rng.getrandbits(16), rng.getrandbits(32),
                     rng.randint(0, 15), rng.randint(0, 15), rng.getrandbits(8), seq=seq),
    ])  # fmt: skip


def _recrc(rng: random.Random, frame: bytes) -> bytes:
    """A good CRC around a changed header or payload: the checks after the CRC must catch it."""
    body = bytearray(_body(frame))
    i = rng.randrange(len(body) + 1)
    if i == len(body):
        body += bytes([rng.getrandbits(8)])  # one byte too long
    elif rng.random() < 0.2:
        del body[i]  # one byte short
    else:
        body[i] = rng.getrandbits(8)
    return frame_from_body(bytes(body))


def _body(frame: bytes) -> bytes:
    """Header and payload of a wire frame (COBS undone, CRC and delimiter cut)."""
    out, i, enc = bytearray(), 0, frame[:-1]
    while i < len(enc):
        code = enc[i]
        out += enc[i + 1 : i + code]
        i += code
        if code != 0xFF and i < len(enc):
            out.append(0)
    return bytes(out[:-2])


def _damage(rng: random.Random, frame: bytes) -> bytes:
    data = bytearray(frame)
    kind = rng.randrange(7)
    if kind == 6:
        return _recrc(rng, frame)
    if kind == 0:  # bit flips anywhere, delimiter included
        for _ in range(rng.randint(1, 3)):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    elif kind == 1:  # insert or delete bytes
        i = rng.randrange(len(data))
        data[i:i] = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 3)))
        del data[rng.randrange(len(data))]
    elif kind == 2:  # truncate
        data = data[: rng.randrange(1, len(data))]
    elif kind == 3:  # garbage, sometimes longer than a frame
        data = bytearray(rng.getrandbits(8) for _ in range(rng.choice([5, 40, 70, 130])))
    return bytes(data)  # 4, 5: intact


def test_c_decoder_matches_the_python_decoder_on_damaged_streams(codec: Path) -> None:
    rng = random.Random(20240601)
    streams = []
    for _ in range(300):
        stream = b"".join(
            _damage(rng, encode(_random_message(rng))) for _ in range(rng.randint(1, 12))
        )
        streams.append(stream)
    for stream, (messages, stats) in zip(streams, run_streams(codec, streams), strict=True):
        decoder = FrameDecoder()
        expected = [python_view(m) for m in decoder.feed(stream)]
        py = decoder.stats
        want = {k: getattr(py, k) for k in STAT_KEYS}
        want["seq_gaps_by_type"] = {t.name: n for t, n in py.seq_gaps_by_type.items()}
        want["buffered_bytes"] = decoder.buffered_bytes
        assert (messages, stats) == (expected, want), stream.hex()


def test_portable_sources_compile_for_the_host_without_avr_headers(tmp_path: Path) -> None:
    """codec.c, device.c and app.c are plain C99: the host gcc builds them as they are."""
    if shutil.which("gcc") is None:
        pytest.skip("gcc not found: apt-get install gcc")
    for name in ("codec.c", "device.c", "app.c"):
        assert "<avr/" not in (SRC / name).read_text(), name
        subprocess.run(
            ["gcc", *HOST_FLAGS, "-DECHODRIVE_TEST_STALL", f"-I{SRC}", "-c", str(SRC / name),
             "-o", str(tmp_path / f"{name}.o")],
            check=True, capture_output=True, text=True,
        )  # fmt: skip
