"""The firmware on simavr as a host sees it: greeting, sweeps, firing
schedule, a host that comes and goes, rejected frames and sensor readings."""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import pytest
from fil_helpers import (
    ABSENT_MM,
    NO_ECHO_MM,
    Bench,
    DeviceFrame,
    DeviceStatus,
    FrameDecoder,
    Motion,
    Policy,
    SensorFrame,
    Trigger,
)

WORLD = (812, 1530, 3990, NO_ECHO_MM, 2210, 640, 20)  # [mm]
#: What the device reports for WORLD: whole centimetres, as the sensor model.
READ = (810, 1530, 3990, 0xFFFF, 2210, 640, 20)
FORWARD = (0, 500, 500)
FIRMWARE_VERSION = 0x0200
WATCHDOG_TRIPPED, SENSOR_FAULT = 0x0001, 0x0002
SENSOR_RANGES, DEVICE_STATUS = 1, 4
ARMED, DISARMED, POWER_ON = 0, 3, 0x01  # WatchdogState, ResetCause
MAX_HELD_SWEEPS = 2  # ED_MAX_HELD_SWEEPS


@pytest.fixture
def bench() -> Iterator[Bench]:
    b = Bench()
    yield b
    b.close()


def test_boot_greets_the_host_disarmed_is_armed_by_its_stop_then_sweeps(bench: Bench) -> None:
    bench.open_host()  # the AVR waits, frozen just after boot, until the host is heard
    first = bench.step(WORLD)
    greeting, armed, sweep = (r.message for r in bench.received[:3])
    assert greeting == DeviceStatus(
        FIRMWARE_VERSION, 0, DISARMED, 0, 0, 0, POWER_ON, MAX_HELD_SWEEPS, 0, seq=0
    )
    # The host's STOP arms it, and it says so at once.
    assert (armed.seq, armed.watchdog, armed.commands_received) == (1, ARMED, 1)
    assert type(sweep) is SensorFrame and sweep.seq == 0
    assert sweep.ranges_mm == READ and sweep.status == (0, 0, 0, 1, 0, 0, 0)
    assert 67_000 < sweep.device_time_us < 100_000  # measured and sent within the first period
    assert (first.left, first.right, first.left_mean, first.right_mean) == (0, 0, 0, 0)
    assert bench.of(Motion) == []  # motors off from boot on
    # The harness saw the same two frames leave the UART, both heard.
    assert [(f.type, f.seq, f.heard) for f in bench.of(DeviceFrame)] == [
        (DEVICE_STATUS, 0, True),
        (DEVICE_STATUS, 1, True),
        (SENSOR_RANGES, 0, True),
    ]
    assert bench.host.decoder.stats.frames_dropped == 0
    assert "fil: UART0 at 250000 bit/s (UBRR0 7, U2X0 1)" in bench.fil.log()


def test_sensors_fire_in_three_slots_33ms_apart_one_frame_per_sweep(bench: Bench) -> None:
    bench.open_host()
    for _ in range(10):
        bench.step(WORLD)
    slots = [t.slot for t in bench.of(Trigger)]
    assert slots == [0, 1, 2] * 10
    times = [t.t_us for t in bench.of(Trigger)]
    gaps = [b - a for a, b in itertools.pairwise(times)]
    # 33.3 ms, rounded to the firmware's 1 ms tick; slots fire on the sweep's clock
    # (the first, in the boot's first pass, after the greeting and the arming STOP).
    assert times[0] < 2_000 and all(32_000 <= g <= 35_000 for g in gaps), gaps
    assert all(99_000 <= b - a <= 101_000 for a, b in itertools.pairwise(times[3::3]))
    frames = bench.messages(SensorFrame)
    assert [f.seq for f in frames] == list(range(10))
    assert [r.period for r in bench.received if type(r.message) is SensorFrame] == list(range(10))


def test_device_talks_from_boot_and_only_hosts_that_have_the_port_open_hear_it(
    bench: Bench,
) -> None:
    """No host line on the board: the firmware always sends, and the pty, like a
    USB bridge, drops what nobody reads. Nobody had the pty open yet, so the
    harness must not take the master's EAGAIN for a host."""
    for _ in range(3):
        bench.step(WORLD)
    unheard = [f for f in bench.of(DeviceFrame) if f.type == SENSOR_RANGES]
    assert [(f.seq, f.heard) for f in unheard] == [(0, False), (1, False), (2, False)]
    bench.open_host(arm=False)  # arrives at 0.3 s of AVR time, between two frames
    for _ in range(2):
        bench.step(WORLD)
    # It joins the stream at a frame boundary: no damaged first frame. The
    # greeting went out at boot; the sweeps keep their numbers.
    assert [type(m) for m in (r.message for r in bench.received)] == [SensorFrame] * 2
    assert [m.seq for m in bench.messages(SensorFrame)] == [3, 4]
    assert bench.host.decoder.stats.frames_dropped == 0
    bench.close_host()
    bench.step(WORLD)
    bench.step(WORLD)
    assert [f.heard for f in bench.of(DeviceFrame) if f.type == SENSOR_RANGES][-2:] == [False] * 2
    count = len(bench.received)
    bench.open_host(arm=False)
    for _ in range(4):  # past 1 s of AVR time: the periodic status
        bench.step(WORLD)
    again = [r.message for r in bench.received[count:]]
    assert [m.seq for m in again if type(m) is SensorFrame] == [7, 8, 9, 10]
    (status,) = [m for m in again if type(m) is DeviceStatus]
    assert status.seq == 1 and status.commands_received == 0 and status.watchdog == DISARMED
    assert bench.host.decoder.stats.frames_dropped == 0


def _damaged(policy: Policy, frame_seq: int, kind: str) -> bytes:
    """A MOTOR_COMMAND to 900/900 permille, damaged so the reference decoder
    drops it for ``kind``: one flipped data bit (crc) or a COBS code byte
    pointing past the end (framing)."""
    good = bytearray(policy.motor(0, 900, 900, frame_seq))
    if kind == "framing":
        good[0] = 0x30
    else:
        for i in range(3, len(good) - 1):
            if good[i] ^ 0x10:
                good[i] ^= 0x10
                break
    decoder = FrameDecoder()
    assert decoder.feed(bytes(good)) == []
    assert getattr(decoder.stats, f"{kind}_errors") == 1
    return bytes(good)


def test_damaged_commands_are_rejected_and_counted_in_device_status(bench: Bench) -> None:
    policy = Policy(FORWARD)
    damage = {2: "crc", 3: "framing", 4: "crc", 5: "framing", 6: "crc"}

    def reply(message: object) -> bytes | None:
        if type(message) is SensorFrame and message.seq in damage:
            return _damaged(policy, message.seq, damage[message.seq])
        return policy(message)

    bench.open_host()
    periods = [bench.step(WORLD, reply) for _ in range(11)]
    # The periodic status, 1 s after boot, counts the sweeps 0..9 answered.
    (status,) = [
        r.message for r in bench.received if type(r.message) is DeviceStatus and r.period == 10
    ]
    assert (status.crc_errors, status.framing_errors) == (3, 2)
    assert status.commands_received == 1 + 10 - len(damage)  # the arming STOP, the good ones
    assert status.fault_flags == 0 and status.watchdog == 0
    assert all(abs(p.left) < 600 and abs(p.right) < 600 for p in periods)  # 900 never applied


def test_no_echo_and_absent_sensors_read_0xffff_with_their_status(bench: Bench) -> None:
    world = (4500, NO_ECHO_MM, 10, 4000, 3999, ABSENT_MM, 25)
    bench.open_host(arm=False)  # no command: the periodic status is the only one
    for _ in range(11):
        bench.step(world)
    sweep = bench.messages(SensorFrame)[-1]
    # Beyond 4 m and a ping without echo: 0xFFFF with NO_ECHO; below the blind
    # zone: 20 mm; no module answering: NO_ECHO | TIMEOUT and SENSOR_FAULT.
    assert sweep.ranges_mm == (0xFFFF, 0xFFFF, 20, 0xFFFF, 3990, 0xFFFF, 20)
    assert sweep.status == (1, 1, 0, 1, 0, 5, 0)
    pairs = zip(sweep.ranges_mm, sweep.status, strict=True)
    assert all((mm == 0xFFFF) == bool(st & 1) for mm, st in pairs)  # one rule: both or neither
    periodic = bench.messages(DeviceStatus)[-1]
    assert periodic.seq == 1 and periodic.fault_flags == SENSOR_FAULT
    for _ in range(10):
        bench.step(WORLD)
    assert bench.messages(SensorFrame)[-1].ranges_mm == READ
    assert bench.messages(DeviceStatus)[-1].fault_flags == 0  # the sensor is back
