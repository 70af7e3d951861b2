"""The firmware's echo lines on simavr: pull-ups make an unplugged or stuck
sensor read as the fault it is, a missed ping repeats the last good reading
(HELD) for at most ED_MAX_HELD_SWEEPS sweeps, and a clone's 130 ms no-echo
pulse never stops the car."""

from __future__ import annotations

import pytest
from fil_helpers import (
    ABSENT_MM,
    NO_ECHO_MM,
    Bench,
    DeviceStatus,
    Policy,
    SensorFrame,
    mutant,
)

from echodrive.firmware_bridge.device.fil import LONG_NO_ECHO_MM, STUCK_HIGH_MM, UNPLUGGED_MM
from echodrive.firmware_bridge.fields import HELD_BIT
from echodrive.firmware_bridge.messages import FaultFlags, SensorStatus

WORLD = [812, 1530, 3990, NO_ECHO_MM, 2210, 640, 20]  # [mm]
READ = (810, 1530, 3990, 0xFFFF, 2210, 640, 20)  # what the firmware reports for WORLD
MAX_HELD = 2  # ED_MAX_HELD_SWEEPS of board_config.h
NO_ECHO, TIMEOUT = int(SensorStatus.NO_ECHO), int(SensorStatus.TIMEOUT)
FORWARD = (0, 500, 500)


def world(sensor: int, mm: int) -> list[int]:
    w = list(WORLD)
    w[sensor] = mm
    return w


def readings(fil: Bench, sensor: int, since: int = 0) -> list[tuple[int, int]]:
    """(range, status) of one sensor in each sweep the host received from ``since`` on."""
    frames = fil.messages(SensorFrame)[since:]
    return [(f.ranges_mm[sensor], f.status[sensor]) for f in frames]


def test_an_unplugged_sensor_reads_timeout_never_a_range(armed_fil: Bench) -> None:
    policy = Policy(FORWARD)  # the motors run: their PWM is what a loose wire picks up
    for _ in range(11):
        armed_fil.step(world(4, UNPLUGGED_MM), policy)
    assert set(readings(armed_fil, 4)) == {(0xFFFF, NO_ECHO | TIMEOUT)}
    assert readings(armed_fil, 3)[-1] == (0xFFFF, NO_ECHO)  # the others read on
    assert armed_fil.messages(DeviceStatus)[-1].fault_flags & FaultFlags.SENSOR_FAULT
    assert armed_fil.periods[-1].left == pytest.approx(500, abs=1)


def test_without_pull_ups_an_unplugged_line_would_read_believable_ranges() -> None:
    """What the pull-ups fix, shown on a build without them: the floating line follows
    the motor PWM, and the firmware measures its pulses as ranges with no fault."""
    no_pull_ups = mutant(
        "no-pull-ups", "src/board_avr.c",
        "    HIGH(ED_PIN_ECHO0);\n    HIGH(ED_PIN_ECHO1);\n    HIGH(ED_PIN_ECHO2);\n"
        "    HIGH(ED_PIN_ECHO3);\n    HIGH(ED_PIN_ECHO4);\n    HIGH(ED_PIN_ECHO5);\n"
        "    HIGH(ED_PIN_ECHO6);\n", "",
    )  # fmt: skip
    with Bench(no_pull_ups) as fil:
        fil.open_host()
        policy = Policy(FORWARD)
        for _ in range(6):
            fil.step(world(4, UNPLUGGED_MM), policy)
        driving = readings(fil, 4, since=2)  # the motors run from the first answer on
        assert driving and all(st == 0 and mm < 4000 for mm, st in driving), driving


def test_a_stuck_high_line_is_held_for_n_sweeps_then_reads_timeout(armed_fil: Bench) -> None:
    for _ in range(2):
        armed_fil.step(WORLD)
    for _ in range(MAX_HELD + 2):
        armed_fil.step(world(1, STUCK_HIGH_MM))
    held = [(1530, HELD_BIT)] * MAX_HELD
    assert readings(armed_fil, 1)[2:] == held + [(0xFFFF, NO_ECHO | TIMEOUT)] * 2
    armed_fil.step(WORLD)  # freed: the next ping is measured again
    armed_fil.step(WORLD)
    assert readings(armed_fil, 1)[-1] == (1530, 0)


def test_missed_pings_repeat_the_last_good_reading_at_most_n_times(armed_fil: Bench) -> None:
    armed_fil.step(WORLD)
    armed_fil.step(world(2, ABSENT_MM))  # one missed trigger
    armed_fil.step(WORLD)
    for _ in range(MAX_HELD + 1):  # a module that stopped answering
        armed_fil.step(world(2, ABSENT_MM))
    got = readings(armed_fil, 2)
    held = (3990, HELD_BIT)
    assert got == [(3990, 0), held, (3990, 0), *[held] * MAX_HELD, (0xFFFF, NO_ECHO | TIMEOUT)]
    # A held no-echo keeps its NO_ECHO bit with 0xFFFF.
    armed_fil.step(WORLD)
    armed_fil.step(world(3, ABSENT_MM))
    assert readings(armed_fil, 3)[-1] == (0xFFFF, NO_ECHO | HELD_BIT)


def test_a_clone_holding_its_no_echo_pulse_130_ms_never_reads_timeout(armed_fil: Bench) -> None:
    """Such a module is still high when it is due again, and answers every other
    ping: each missed one is held, so the car drives on."""
    armed_fil.step(WORLD)
    for _ in range(10):
        armed_fil.step(world(0, LONG_NO_ECHO_MM))
    got = readings(armed_fil, 0, since=1)
    assert got == [(0xFFFF, NO_ECHO), (0xFFFF, NO_ECHO | HELD_BIT)] * 5
    assert armed_fil.messages(DeviceStatus)[-1].fault_flags & FaultFlags.SENSOR_FAULT == 0
