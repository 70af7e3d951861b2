"""A scripted lockstep drive of the firmware on simavr: the duties read back
from the motor pins are the ones commanded (a reversing channel at 0 for its
dead time first), and runs repeat exactly."""

from __future__ import annotations

import pytest
from fil_helpers import NO_ECHO_MM, Bench, DeviceFrame, Motion, Policy, SensorFrame, Trigger

WORLD = (812, 1530, 3990, NO_ECHO_MM, 2210, 640, 20)  # [mm]
FORWARD, STOP, LEFT, RIGHT = range(4)
#: (action, left, right) [permille], each held for HOLD periods.
SCRIPT = (
    (FORWARD, 500, 500),
    (LEFT, 300, 700),
    (RIGHT, 700, 300),
    (STOP, 0, 0),
    (LEFT, -1000, 1000),
    (FORWARD, 1, 999),
    (RIGHT, 1000, -250),
    (FORWARD, -500, -500),
    (FORWARD, 1000, 1000),
)
HOLD = 3
#: Timer1 has 2000 steps per PWM cycle: every whole permille is exact on the
#: pin. The meter reads edges up to a few cycles late (of 16,000 per PWM
#: cycle): within 0.25 permille, so rounding gives back the command.
METER_JITTER = 0.25  # [permille]


def drive(fil: Bench) -> Policy:
    policy = Policy()
    fil.open_host()
    for period in range(len(SCRIPT) * HOLD):
        policy.command = SCRIPT[period // HOLD]
        fil.step(WORLD, policy)
    return policy


def reverses(k: int, channel: int) -> bool:
    """Whether command k turns the channel the other way from command k - 1."""
    if k == 0:
        return False
    before, now = SCRIPT[k - 1][1 + channel], SCRIPT[k][1 + channel]
    return before * now < 0


def test_scripted_drive_reads_back_the_commanded_duties() -> None:
    with Bench() as fil:
        policy = drive(fil)
        assert len(policy.answered) == len(SCRIPT) * HOLD  # every sweep answered
        assert any(reverses(k, ch) for k in range(len(SCRIPT)) for ch in (0, 1))
        for period in fil.periods:
            k, nth = divmod(period.index, HOLD)
            for ch, (got, mean) in enumerate(
                ((period.left, period.left_mean), (period.right, period.right_mean))
            ):
                want = SCRIPT[k][1 + ch]
                # The answer to a period's sweep is applied in that period: its end
                # reads it, unless the channel reverses: then it is still at 0.
                end = 0 if reverses(k, ch) and nth == 0 else want
                assert got == pytest.approx(end, abs=METER_JITTER), (period, ch)
                assert round(got) == end
                # A whole period under one duty: the mean too.
                if nth == 2 or (nth == 1 and not reverses(k, ch)):
                    assert mean == pytest.approx(want, abs=METER_JITTER), (period, ch)


def test_lockstep_runs_are_reproducible() -> None:
    runs = []
    for _ in range(2):
        with Bench() as fil:
            drive(fil)
            frames = [m for m in fil.messages(SensorFrame)]
            runs.append((fil.periods, fil.of(Motion), fil.of(Trigger), frames, fil.received,
                         fil.of(DeviceFrame)))  # fmt: skip
    assert runs[0][0] == runs[1][0]  # D records
    assert runs[0][1] == runs[1][1]  # M records, to the microsecond
    assert runs[0][2] == runs[1][2]  # trigger times
    assert runs[0][3] == runs[1][3]  # sensor frames, device_time_us included
    assert runs[0][5] == runs[1][5]  # every frame leaving the UART, to the microsecond
    assert [(r.period, r.message) for r in runs[0][4]] == [
        (r.period, r.message) for r in runs[1][4]
    ]
