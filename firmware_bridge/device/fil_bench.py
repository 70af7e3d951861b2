"""Firmware: flash and RAM of the ATmega328P image, and firmware-in-the-loop speed (JSON).

``echodrive bench firmware --json`` builds (or reuses) the firmware and its
simavr harness, reads the image's size with ``avr-size``, then measures two
things on this machine:

- ``fil_*``: the whole lockstep loop in one process pair: the simulated world
  (:class:`~.fil_world.FirmwareDevice`) drives the firmware on simavr, and a
  host thread on the harness's pty (the runtime's own serial link) answers
  every sweep. Steps per second and simulated seconds per wall second.
- ``avr_only_*``: the AVR alone (free mode, no host, no world stepping):
  how fast simavr runs the firmware, the ceiling of the loop above.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import threading
import time
from pathlib import Path

FLASH_BYTES = 32 * 1024  # [bytes] ATmega328P flash
RAM_BYTES = 2 * 1024  # [bytes] ATmega328P SRAM
FLASH_GOAL, RAM_GOAL = 8 * 1024, 1024  # [bytes] the size goals of docs/firmware.md
PERIOD_S = 0.1  # [s] one control period of AVR time


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, default=1000, help="lockstep loop periods (default 1000)")
    p.add_argument(
        "--avr-periods", type=int, default=200, help="free-running AVR periods (default 200)"
    )
    p.add_argument("--build-dir", type=Path, default=None, help="build here (default: the cache)")
    p.add_argument("--json", action="store_true", help="one JSON line")


def image_size(elf: Path) -> dict[str, int]:
    """flash (text + data) and static RAM (data + bss) [bytes] as ``avr-size`` reports them."""
    out = subprocess.run(
        ["avr-size", "--format=avr", "--mcu=atmega328p", str(elf)],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    return {
        "flash_bytes": int(re.search(r"Program:\s+(\d+) bytes", out)[1]),
        "ram_bytes": int(re.search(r"Data:\s+(\d+) bytes", out)[1]),
    }


def _answer_every_sweep(url: str, sweeps: int, ready: threading.Event, errors: list) -> None:
    """The host: the runtime's serial link, FORWARD to each of ``sweeps`` sensor frames."""
    from echodrive.firmware_bridge.host import open_link
    from echodrive.firmware_bridge.messages import MotorCommand
    from echodrive.layout import DEFAULT_DUTY_PERMILLE, Action

    left, right = DEFAULT_DUTY_PERMILLE[Action.FORWARD]
    try:
        with open_link(url) as link:
            link.arm()  # as the runtime does: the device obeys no motion before a STOP
            ready.set()
            answered = 0
            while answered < sweeps:
                frame = link.recv(5.0)
                if frame is None:
                    raise TimeoutError(f"no sensor frame after {answered} answers")
                link.send(MotorCommand(int(Action.FORWARD), left, right, answers_seq=frame.seq))
                answered += 1
    except Exception as exc:  # reported by the caller
        errors.append(exc)
        ready.set()


def measure_loop(fil_build, steps: int) -> dict[str, float]:
    """The lockstep loop: world + firmware on simavr + a host thread, ``steps`` periods."""
    from echodrive.errors import EchodriveError
    from echodrive.firmware_bridge.device.config import Device, EmulatorConfig
    from echodrive.firmware_bridge.device.fil_world import FirmwareDevice

    config = EmulatorConfig(device=Device.FIRMWARE, steps=steps, reply_timeout_s=1.0)
    with FirmwareDevice(config, fil_build) as device:
        ready, errors = threading.Event(), []
        url = f"serial:{device.harness.port}"
        host = threading.Thread(target=_answer_every_sweep, args=(url, steps, ready, errors))
        host.start()
        ready.wait(30)
        started = time.perf_counter()
        summary = device.run()
        wall_s = time.perf_counter() - started
        host.join(30)
    if errors:
        raise EchodriveError(f"bench host failed: {errors[0]}")
    f = summary["frames"]
    return {
        "fil_steps": f["world_steps"],
        "fil_wall_s": round(wall_s, 3),
        "fil_steps_per_s": round(f["world_steps"] / wall_s, 1),
        "fil_sim_to_wall": round(f["world_steps"] * PERIOD_S / wall_s, 2),
        "fil_lost_exchanges": f["lost_exchanges"],
        "fil_sensor_frames_heard": f["sensor_frames_sent"],
        # The host armed the device and the motors followed it (DISARMED would be 3).
        "fil_device_armed": (summary["firmware"]["last_status"] or {}).get("watchdog") == 0,
    }


def measure_avr(fil_build, periods: int) -> dict[str, float]:
    """The AVR alone: free mode flat out, no host; ``periods`` periods of AVR time."""
    from echodrive.firmware_bridge.device.fil import FilHarness, Period

    with FilHarness(fil_build.harness, fil_build.elf, mode="free", pace=0.0) as fil:
        fil.pump(lambda r: type(r) is Period)  # running
        started, first = time.perf_counter(), len(fil.periods)
        fil.pump(lambda r: type(r) is Period and len(fil.periods) >= first + periods)
        wall_s = time.perf_counter() - started
    return {
        "avr_only_periods": periods,
        "avr_only_wall_s": round(wall_s, 3),
        "avr_only_sim_to_wall": round(periods * PERIOD_S / wall_s, 1),
    }


def run(args: argparse.Namespace) -> int:
    """Print the JSON report; exit 1 if the image misses its size goals, the loop lost a
    step, or the device was not armed (it would have ignored every command)."""
    from echodrive.errors import ConfigError
    from echodrive.firmware_bridge.device.fil_build import build

    if args.steps < 1 or args.avr_periods < 1:
        raise ConfigError("--steps and --avr-periods must be at least 1")
    started = time.perf_counter()
    fil_build = build(args.build_dir)
    result: dict[str, object] = {"load_avg_1min_at_start": round(os.getloadavg()[0], 2)}
    size = image_size(fil_build.elf)
    result.update(size)
    result.update(
        flash_percent=round(100.0 * size["flash_bytes"] / FLASH_BYTES, 1),
        ram_percent=round(100.0 * size["ram_bytes"] / RAM_BYTES, 1),
        flash_goal_bytes=FLASH_GOAL,
        ram_goal_bytes=RAM_GOAL,
    )
    result.update(measure_loop(fil_build, args.steps))
    result.update(measure_avr(fil_build, args.avr_periods))
    result.update(total_s=round(time.perf_counter() - started, 2), elf=str(fil_build.elf))
    print(json.dumps(result, indent=None if args.json else 2))
    ok = size["flash_bytes"] <= FLASH_GOAL and size["ram_bytes"] <= RAM_GOAL
    return 0 if ok and result["fil_lost_exchanges"] == 0 and result["fil_device_armed"] else 1
