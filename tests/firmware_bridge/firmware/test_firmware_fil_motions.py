"""The motion codes on the firmware's pins: SPIN, REVERSE and MANUAL duties with
their signs, unknown codes rejected and counted, a reversal through 0 for the
dead time, and no torn 16-bit PWM write (the harness's TEMP-register model
shows what an unguarded one would do)."""

from __future__ import annotations

import pytest
from fil_helpers import (
    NO_ECHO_MM,
    Bench,
    DeviceStatus,
    Motion,
    Policy,
    SensorFrame,
    built,
    frame_from_body,
    mutant,
)

from echodrive.firmware_bridge.device.fil import Probe, Rejected, TornWrite
from echodrive.firmware_bridge.messages import PROTOCOL_VERSION, MsgType
from echodrive.layout import DEFAULT_MOTION_DUTY_PERMILLE
from echodrive.layout import Motion as Code

WORLD = (812, 1530, 3990, NO_ECHO_MM, 2210, 640, 20)  # [mm]
DEAD_TIME_US = 60_000  # [us] ED_REVERSE_DEAD_TIME_MS of board_config.h
PWM_CYCLE_US = 1_000  # [us] the meter knows a new duty after at most two cycles
LOOP_TICK_US = 1_000  # [us] the main loop runs at least once per 1 ms tick
REJECT_MOTION = 8  # enum ed_reject ED_REJECT_MOTION
METER_JITTER = 0.25  # [permille] see test_firmware_fil_drive.py


def duty(code: Code) -> tuple[int, int, int]:
    return (int(code), *DEFAULT_MOTION_DUTY_PERMILLE[code])


def drive(fil: Bench, script, hold: int = 2) -> list:
    """Answer every sweep with the script's (action, left, right), each for ``hold`` periods."""
    policy = Policy()
    periods = []
    for command in script:
        policy.command = command
        periods += [fil.step(WORLD, policy) for _ in range(hold)]
    return periods


def test_every_motion_code_drives_its_signed_duties_on_the_pins(armed_fil: Bench) -> None:
    script = [duty(c) for c in (Code.FORWARD, Code.SPIN_LEFT)] + [
        (int(Code.MANUAL), -1000, 350),
        duty(Code.STOP),
        duty(Code.REVERSE),
        duty(Code.SPIN_RIGHT),
        duty(Code.LEFT),
        duty(Code.RIGHT),
    ]
    periods = drive(armed_fil, script, hold=3)
    for k, (_, left, right) in enumerate(script):
        # The last period under each command: its dead time, if any, is over.
        end = periods[3 * k + 2]
        assert end.left == pytest.approx(left, abs=METER_JITTER), (k, end)
        assert end.right == pytest.approx(right, abs=METER_JITTER), (k, end)
    assert armed_fil.of(Rejected) == []


def test_an_unknown_motion_code_is_rejected_counted_and_changes_nothing(armed_fil: Bench) -> None:
    policy = Policy(duty(Code.FORWARD))
    for _ in range(2):
        armed_fil.step(WORLD, policy)

    def unknown(message: object) -> bytes | None:
        if type(message) is not SensorFrame:
            return None
        payload = bytes([8, message.seq]) + (900).to_bytes(2, "little") * 2
        return frame_from_body(bytes([PROTOCOL_VERSION, MsgType.MOTOR_COMMAND, 77]) + payload)

    # Two sweeps answered with code 8: not applied, and no answer feeds the watchdog.
    after = [armed_fil.step(WORLD, unknown) for _ in range(2)]
    assert [r.reason for r in armed_fil.of(Rejected)] == [REJECT_MOTION] * 2
    assert all(p.left == pytest.approx(500, abs=METER_JITTER) for p in after)
    for _ in range(8):  # on to the periodic status, 1 s after boot
        armed_fil.step(WORLD, policy)
    status = armed_fil.messages(DeviceStatus)[-1]
    assert (status.unknown_motions, status.framing_errors, status.crc_errors) == (2, 0, 0)
    # By 1 s: the arming STOP and the valid answers of periods 0..9 (two were code 8).
    assert status.commands_received == 1 + 10 - 2


def test_a_reversal_passes_through_zero_for_the_dead_time(armed_fil: Bench) -> None:
    drive(
        armed_fil, [duty(Code.FORWARD), duty(Code.SPIN_LEFT), duty(Code.STOP), duty(Code.REVERSE)]
    )
    moves = armed_fil.of(Motion)
    # FORWARD (500, 500) -> SPIN_LEFT (-200, 200): the right wheel keeps its
    # direction and changes at once; the left one stops, then reverses.
    slowed = next(m for m in moves if m.right == pytest.approx(200, abs=1))
    stopped = next(m for m in moves if m.left == 0 and m.t_us >= slowed.t_us)
    assert stopped.t_us - slowed.t_us <= 2 * PWM_CYCLE_US  # the same command
    reversed_ = next(m for m in moves if m.left == pytest.approx(-200, abs=1))
    held = reversed_.t_us - stopped.t_us
    assert DEAD_TIME_US <= held <= DEAD_TIME_US + LOOP_TICK_US + 2 * PWM_CYCLE_US, held
    # STOP is 0/0 at once; REVERSE comes 200 ms later, after the dead time: at once too.
    stop = next(m for m in moves if m.t_us > reversed_.t_us and (m.left, m.right) == (0, 0))
    back = next(m for m in moves if m.left == pytest.approx(-90, abs=1))
    both = next(m for m in moves if (m.left, m.right) == (pytest.approx(-90, abs=1),) * 2)
    assert both.t_us == back.t_us and back.t_us - stop.t_us > DEAD_TIME_US
    assert [m for m in moves if stop.t_us < m.t_us < back.t_us] == []


UNGUARDED = (
    "src/board_avr.c",
    "        ATOMIC_BLOCK(ATOMIC_RESTORESTATE)\n        {\n            if (ch)\n"
    "                OCR1B = ocr;",
    "        {\n            if (ch)\n                OCR1B = ocr;",
)


@pytest.mark.parametrize("build", ["firmware", "unguarded"])
def test_an_echo_edge_between_the_two_pwm_register_stores_cannot_tear_the_duty(build) -> None:
    """The harness models Timer1's shared TEMP byte and fires an echo edge at the
    OCR1A high-byte store. The firmware writes OCR1x inside ATOMIC_BLOCK, so the
    echo interrupt waits and the duty is right; a build without that block gets
    TCNT1's high byte into OCR1A, a wrong duty that stays."""
    elf = built("firmware") if build == "firmware" else mutant("unguarded", *UNGUARDED)
    with Bench(elf) as fil:
        fil.open_host()
        policy = Policy((int(Code.FORWARD), 300, 500))  # OCR1A = 599 = 0x0257
        fil.step(WORLD)  # armed, first sweep; motors still off
        fil.fil.arm_race_probe(0)
        periods = [fil.step(WORLD, policy) for _ in range(3)]
        (probe,) = fil.of(Probe)
        assert probe.reg == 2  # OCR1A, the left motor
        torn = fil.of(TornWrite)
        if build == "firmware":
            assert torn == []
            assert all(p.left == pytest.approx(300, abs=METER_JITTER) for p in periods)
        else:
            ((reg, written, committed),) = [(t.reg, t.written, t.committed) for t in torn]
            assert (reg, written) == (2, 0x02) and committed != written
            ocr = committed << 8 | 0x57  # high for OCR + 1 of 2000 ticks; never low past TOP
            wrong = 1000.0 if ocr >= 1999 else (ocr + 1) / 2.0  # [permille]
            assert all(abs(p.left - 300) > 10 for p in periods), periods
            assert periods[-1].left == pytest.approx(wrong, abs=1), periods
        assert all(p.right == pytest.approx(500, abs=METER_JITTER) for p in periods)
