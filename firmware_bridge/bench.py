"""Serial protocol: codec speed, frame size and a mutation fuzz of the decoder (JSON).

``echodrive bench protocol --json`` prints one JSON object: encode and decode
rates of the car's hot path, frame sizes, and the fuzz report of
:mod:`echodrive.firmware_bridge.codec.fuzz` (which results are guaranteed and
which statistical is explained there and in docs/protocol.md).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import time
from collections.abc import Callable
from typing import Any


def _median_rates(count: int, work: Callable[[], object], repeats: int = 3) -> tuple[float, float]:
    """``count`` items per wall-clock second and per CPU second, medians of ``repeats`` runs.

    The CPU rate is what the code costs; the wall rate also shows how busy the
    machine was (the cores here are shared), so both are reported.
    """
    wall, cpu = [], []
    for _ in range(repeats):
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        work()
        wall.append(time.perf_counter() - start_wall)
        cpu.append(time.process_time() - start_cpu)
    return count / statistics.median(wall), count / statistics.median(cpu)


def measure_codec(n_frames: int, seed: int) -> dict[str, float]:
    """Encode and decode rates over varied SENSOR_RANGES frames, the car's hot path."""
    from echodrive.firmware_bridge.codec.fuzz import POOL_SIZE, random_message
    from echodrive.firmware_bridge.codec.serial_codec import encode
    from echodrive.firmware_bridge.codec.serial_decoder import FrameDecoder
    from echodrive.firmware_bridge.messages import SensorFrame

    rng = random.Random(seed)
    pool = [
        msg
        for msg in (random_message(rng) for _ in range(4 * POOL_SIZE))
        if isinstance(msg, SensorFrame)
    ]
    msgs = [pool[i % len(pool)] for i in range(n_frames)]
    stream = b"".join(encode(msg) for msg in msgs)

    def decode_in(chunk: int) -> Callable[[], object]:
        def work() -> None:
            decoder = FrameDecoder()
            got = sum(
                len(decoder.feed(stream[i : i + chunk])) for i in range(0, len(stream), chunk)
            )
            assert got == n_frames, f"decoded {got} of {n_frames} frames"

        return work

    rates = {}
    for name, work in (
        ("encode", lambda: [encode(msg) for msg in msgs]),
        ("decode", decode_in(4096)),
        ("decode_32b_reads", decode_in(32)),
    ):
        rates[f"{name}_frames_per_s"], rates[f"{name}_frames_per_cpu_s"] = _median_rates(
            n_frames, work
        )
    return rates


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``echodrive bench protocol``."""
    parser.add_argument("--json", action="store_true", help="print JSON (the only output format)")
    parser.add_argument(
        "--fuzz-inputs",
        type=int,
        default=1_000_000,
        metavar="N",
        help="mutated inputs to fuzz (default 1,000,000)",
    )
    parser.add_argument(
        "--frames",
        type=int,
        default=100_000,
        metavar="N",
        help="frames per speed measurement (default 100,000)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="fuzz processes (1: no subprocess)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of frames and mutations")


def run(args: argparse.Namespace) -> int:
    """Print the JSON report; exit 1 if the fuzz saw an exception or a guaranteed class failed."""
    from echodrive.errors import ConfigError
    from echodrive.firmware_bridge.codec import serial_codec as protocol
    from echodrive.firmware_bridge.codec.fuzz import run_fuzz
    from echodrive.firmware_bridge.messages import MsgType
    from echodrive.firmware_bridge.wire import DEFAULT_BAUD, wire_time_s

    for name in ("fuzz_inputs", "frames", "workers"):
        if getattr(args, name) < 1:
            raise ConfigError(
                f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}"
            )
    started = time.perf_counter()
    result: dict[str, Any] = {
        "load_avg_1min_at_start": round(os.getloadavg()[0], 2),
        "crc": protocol.CRC_NAME,
        "max_frame_bytes": protocol.MAX_FRAME_BYTES,
        "sensor_frame_bytes": protocol.SENSOR_FRAME_BYTES,
        "frame_bytes": {t.name: protocol.frame_bytes(t) for t in MsgType},
        "baud": DEFAULT_BAUD,
        "sensor_frame_wire_ms": round(
            1e3 * wire_time_s(protocol.SENSOR_FRAME_BYTES, DEFAULT_BAUD), 4
        ),
    }
    result.update({k: round(v) for k, v in measure_codec(args.frames, args.seed).items()})
    fuzz_started = time.perf_counter()
    fuzz = run_fuzz(args.fuzz_inputs, args.seed, args.workers)
    by_class = fuzz["by_class"]
    result.update(
        fuzz_inputs=sum(c["inputs"] for c in by_class.values()),
        fuzz_exceptions=sum(c["exceptions"] for c in by_class.values()),
        fuzz_corrupt_accepted=sum(c["corrupt_accepted"] for c in by_class.values()),
        fuzz_corrupt_accepted_guaranteed_classes=sum(
            c["corrupt_accepted"] for c in by_class.values() if c["guaranteed_zero"]
        ),
        fuzz_corrupt_passed_crc=sum(
            c["corrupt_passed_crc"] for name, c in by_class.items() if name != "recrc"
        ),
        fuzz_expected_corrupt_passed_crc=round(
            sum(c.get("expected_corrupt_passed_crc", 0.0) for c in by_class.values()), 3
        ),
        fuzz_by_class=by_class,
        fuzz_first_exception=fuzz["first_error"],
        fuzz_workers=args.workers,
        fuzz_s=round(time.perf_counter() - fuzz_started, 2),
        seed=args.seed,
        total_s=round(time.perf_counter() - started, 2),
    )
    print(json.dumps(result, indent=None if args.json else 2))
    return (
        0
        if result["fuzz_exceptions"] == 0
        and result["fuzz_corrupt_accepted_guaranteed_classes"] == 0
        else 1
    )
