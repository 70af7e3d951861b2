"""The firmware builds: avr-gcc image within its flash and RAM goals, the
make targets, and the Arduino sketch wrapper."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

from fil_helpers import FIRMWARE_DIR, require

from echodrive.firmware_bridge.device.fil_build import build

FLASH_GOAL = 8 * 1024  # [bytes] of the ATmega328P's 32 KB
RAM_GOAL = 1024  # [bytes] static RAM of its 2 KB; the stack has the rest
AVR_FLAGS = ["-mmcu=atmega328p", "-DF_CPU=16000000L", "-Os", "-Wall", "-Wextra", "-Werror"]


def make(*args: str) -> str:
    done = subprocess.run(["make", "-C", str(FIRMWARE_DIR), *args], capture_output=True,
                          text=True, check=True)  # fmt: skip
    return done.stdout


def test_make_size_reports_flash_and_ram_within_the_goals(tmp_path: Path) -> None:
    require(harness=False)
    for stall_test in (False, True):
        elf = build(tmp_path, harness=False, stall_test=stall_test).elf
        out = elf.parent
        report = make("size", f"BUILD={out}", *(["STALL_TEST=1"] if stall_test else []))
        flash = int(re.search(r"Program:\s+(\d+) bytes", report)[1])
        ram = int(re.search(r"Data:\s+(\d+) bytes", report)[1])
        assert flash <= FLASH_GOAL and ram <= RAM_GOAL, report
        assert (out / "echodrive.hex").read_text().startswith(":")


def test_make_flash_uploads_the_hex_with_avrdude() -> None:
    require(harness=False)
    cmd = make("-n", "flash", "PORT=/dev/ttyACM7", "BUILD=/tmp/echodrive-fw")
    assert "avrdude -p m328p -c arduino -P /dev/ttyACM7 -b 115200" in cmd
    assert "-U flash:w:/tmp/echodrive-fw/echodrive.hex:i" in cmd


def test_make_fuses_sets_brown_out_at_4_3_v_through_an_isp_programmer() -> None:
    require(harness=False)
    cmd = make("-n", "fuses")
    assert "avrdude -p m328p -c usbasp -P usb -U efuse:w:0xFC:m" in cmd  # BODLEVEL 100
    assert "-U lfuse" not in cmd and "-U hfuse" not in cmd  # clock and bootloader untouched
    arduino_as_isp = make("-n", "fuses", "FUSE_PROGRAMMER=stk500v1", "FUSE_PORT=/dev/ttyACM3")
    assert "-c stk500v1 -P /dev/ttyACM3" in arduino_as_isp


def test_the_uart_rate_is_a_build_flag_and_an_inexact_one_does_not_build(tmp_path: Path) -> None:
    """250,000 bit/s by default (UBRR 7 with U2X, exact at 16 MHz); BAUD=115200 builds
    the slower rate (2.1 % off); a rate more than 2.5 % off is refused."""
    require(harness=False)
    make(f"BUILD={tmp_path / 'b115200'}", "BAUD=115200")
    assert (tmp_path / "b115200" / "echodrive.hex").is_file()
    done = subprocess.run(["make", "-C", str(FIRMWARE_DIR), f"BUILD={tmp_path / 'b300k'}",
                           "BAUD=300000"], capture_output=True, text=True, check=False)  # fmt: skip
    assert done.returncode != 0 and "more than 2.5 % off" in done.stderr


def run(*cmd: str) -> None:
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert done.returncode == 0, f"{' '.join(cmd)}:\n{done.stderr}"


def test_arduino_sketch_builds_from_the_copied_sources(tmp_path: Path) -> None:
    """``make arduino`` gives a sketch whose .ino (C++) links against the C firmware
    as the Arduino core's main.cpp would: setup() once, then loop()."""
    require(harness=False)
    sketch = tmp_path / "echodrive_firmware"
    make("arduino", f"SKETCH_OUT={sketch}")
    sources = sorted((sketch / "src").glob("*.c"))
    assert {p.name for p in sources} == {"app.c", "board_avr.c", "codec.c", "device.c"}
    objects = []
    for src in sources:
        objects.append(str(tmp_path / f"{src.name}.o"))
        run("avr-gcc", *AVR_FLAGS, "-std=gnu11", "-c", str(src), "-o", objects[-1])
    core = tmp_path / "core_main.cpp"
    core.write_text("void setup();\nvoid loop();\nint main() { setup(); for (;;) loop(); }\n")
    for src, lang in ((sketch / "echodrive_firmware.ino", "c++"), (core, "c++")):
        objects.append(str(tmp_path / f"{src.name}.o"))
        run("avr-g++", *AVR_FLAGS, "-std=gnu++11", "-x", lang, "-c", str(src), "-o", objects[-1])
    elf = tmp_path / "sketch.elf"
    run("avr-gcc", "-mmcu=atmega328p", "-Wl,--gc-sections", *objects, "-o", str(elf))
    assert elf.stat().st_size > 0
