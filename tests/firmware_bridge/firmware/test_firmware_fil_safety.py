"""Safety of the firmware on simavr: the 250 ms motor watchdog, STOP always
obeyed, the hardware watchdog resetting a stalled main loop, the device
disarmed after every reset until a STOP arms it, and the UART under load."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fil_helpers import (
    NO_ECHO_MM,
    Bench,
    Command,
    DeviceStatus,
    Heartbeat,
    Motion,
    Overrun,
    Policy,
    Reset,
    SensorFrame,
    built,
    encode,
)

WORLD = (812, 1530, 3990, NO_ECHO_MM, 2210, 640, 20)  # [mm]
FORWARD, STOP = (0, 500, 500), (1, 0, 0)
WATCHDOG_US = 250_000  # [us] the protocol's motor watchdog
#: The stop is timed from the answered sweep's device_time_us: the command
#: reaches the device a few ms after it, and the loop checks every 1 ms; one
#: sweep (100 ms) of tolerance on top covers both with room.
SWEEP_US = 100_000
LOOP_TICK_US = 1_000  # [us] the firmware's loop runs at least once per 1 ms tick
COMMAND_WIRE_US = 13 * 10 * 1e6 / 250_000  # [us] a MOTOR_COMMAND at the firmware's 250,000 bit/s
STALL_MAGIC = 0x057A11ED  # ED_TEST_STALL_MAGIC in firmware/src/device.h
BLOCK_MAGIC = 0x0B10C4ED  # ED_TEST_BLOCK_MAGIC: interrupts off for 2 ms
DISARMED, WATCHDOG_RESET = 3, 0x08  # WatchdogState.DISARMED, ResetCause.WATCHDOG
HW_WATCHDOG_US = (120_000, 140_000)  # [us] WDP = 3: 16K cycles of 128 kHz = 128 ms


@pytest.fixture
def fil() -> Iterator[Bench]:
    bench = Bench()
    yield bench
    bench.close()


def first_stop_after(motions: list[Motion], t_us: int) -> Motion:
    return next(m for m in motions if m.t_us > t_us and m.left == 0 and m.right == 0)


def test_motor_watchdog_stops_the_motors_when_commands_stop(fil: Bench) -> None:
    policy = Policy(FORWARD)
    fil.open_host()
    for _ in range(5):
        assert fil.step(WORLD, policy).left == pytest.approx(500, abs=4)
    last = policy.answered[-1]
    silent = [fil.step(WORLD) for _ in range(5)]  # host there, not answering
    stop = first_stop_after(fil.of(Motion), last.device_time_us)
    assert WATCHDOG_US <= stop.t_us - last.device_time_us <= WATCHDOG_US + SWEEP_US
    # On the pins, to the microsecond: 250 ms after the last command arrived
    # (its delimiter through the UART), at the next pass of the 1 ms loop.
    arrived = fil.of(Command)[-1].t_us + COMMAND_WIRE_US
    assert WATCHDOG_US <= stop.t_us - arrived <= WATCHDOG_US + LOOP_TICK_US
    assert (silent[-1].left, silent[-1].right) == (0, 0)
    tripped = [m for m in fil.messages(DeviceStatus) if m.watchdog == 1]
    assert len(tripped) == 1 and tripped[0].fault_flags & 0x0001  # told at once, once
    # The next valid command re-arms it: a status says so and the motors run.
    fil.step(WORLD, policy)
    rearmed = fil.messages(DeviceStatus)[-1]
    assert rearmed.watchdog == 0 and rearmed.fault_flags == 0
    assert fil.step(WORLD, policy).left == pytest.approx(500, abs=4)


def test_motor_watchdog_stops_the_motors_when_the_host_dies_mid_run() -> None:
    """Free-running at real-time pace: the host goes away, the AVR runs on.

    The host cycles through three commands, so each one applied shows as a
    motor change; the stop is timed from the last change the meter saw."""
    commands = (FORWARD, (2, 300, 700), (3, 700, 300))
    policy = Policy()

    def reply(message: object) -> bytes | None:
        policy.command = commands[len(policy.answered) % len(commands)]
        return policy(message)

    def stopped() -> bool:
        return any(m.left == 0 and m.right == 0 for m in fil.of(Motion))

    with Bench(mode="free", pace=1.0) as fil:
        fil.set_world(WORLD)
        fil.open_host()
        fil.run_until(lambda: len(fil.of(Motion)) >= 8, reply, timeout_s=30)
        fil.close_host()  # killed: nobody has the port open any more
        fil.run_until(stopped, timeout_s=30)
        stop = next(m for m in fil.of(Motion) if m.left == 0 and m.right == 0)
        applied = [m for m in fil.of(Motion) if m.t_us < stop.t_us and m.left and m.right][-1]
        # The meter sees a change and a stop each within half a millisecond.
        assert WATCHDOG_US - 1_000 <= stop.t_us - applied.t_us <= WATCHDOG_US + SWEEP_US
        until = len(fil.periods) + 5
        fil.run_until(lambda: len(fil.periods) >= until, timeout_s=30)
        assert fil.periods[-1].t_us > stop.t_us + 400_000  # the AVR keeps running
        assert (fil.periods[-1].left, fil.periods[-1].right) == (0, 0)


def test_stop_is_applied_whatever_its_sequence_numbers(fil: Bench) -> None:
    policy = Policy(FORWARD)
    fil.open_host()
    for _ in range(3):
        fil.step(WORLD, policy)
    assert fil.periods[-1].left == pytest.approx(500, abs=4)
    repeated_seq = (policy.seq - 1) & 0xFF

    def send_once(make):
        sent = []

        def reply(message: object) -> bytes | None:
            if type(message) is SensorFrame and not sent:
                sent.append(message)
                return make(message)
            return None

        return reply

    # STOP answering a sweep ten frames old, with the seq of the last command: applied.
    stale_stop = send_once(lambda f: policy.motor(*STOP, (f.seq - 10) & 0xFF, repeated_seq))
    assert (fil.step(WORLD, stale_stop).left, fil.periods[-1].right) == (0, 0)
    # The same staleness does not get a FORWARD applied, nor does a repeated seq.
    stale = send_once(lambda f: policy.motor(*FORWARD, (f.seq - 10) & 0xFF))
    assert fil.step(WORLD, stale).left == 0
    repeat = send_once(lambda f: policy.motor(*FORWARD, f.seq, repeated_seq))
    assert fil.step(WORLD, repeat).left == 0
    assert fil.step(WORLD, policy).left == pytest.approx(500, abs=4)  # a fresh one is
    # The ignored commands did not feed the watchdog: it tripped 250 ms after
    # the STOP and the fresh command re-armed it. Every valid frame is counted,
    # applied or not: the arming STOP, 3 FORWARD, the STOP, the stale and the
    # repeated one. Before the arming STOP the device greeted DISARMED.
    statuses = [(s.watchdog, s.commands_received) for s in fil.messages(DeviceStatus)]
    assert statuses == [(DISARMED, 0), (0, 1), (1, 7), (0, 8)]


def test_a_watchdog_reset_mid_drive_leaves_the_motors_off_until_the_host_arms_again() -> None:
    """Test build only (make STALL_TEST=1): a magic HEARTBEAT stalls the loop, the
    hardware watchdog resets the MCU, and the device reboots DISARMED."""
    with Bench(built("stall_firmware")) as fil:
        policy = Policy(FORWARD)
        fil.open_host()
        for _ in range(3):
            fil.step(WORLD, policy)
        stalled = []

        def stall(message: object) -> bytes | None:
            if type(message) is SensorFrame and not stalled:
                stalled.append(message)
                return encode(Heartbeat(STALL_MAGIC, seq=0))
            return None

        fil.step(WORLD, stall)
        before = len(fil.received)
        for _ in range(4):  # 128 ms to the reset and its greeting, then sweeps the host answers
            fil.step(WORLD, policy)
        (reset_us,) = [r.t_us for r in fil.of(Reset)]
        assert fil.periods[-1].resets == 1
        delay = reset_us - stalled[0].device_time_us
        assert HW_WATCHDOG_US[0] <= delay <= HW_WATCHDOG_US[1]
        stop = first_stop_after(fil.of(Motion), stalled[0].device_time_us)
        assert stop.t_us == reset_us  # the reset itself stops the motors
        # Rebooted: greeted afresh, counters from zero, the cause named, DISARMED.
        greeting, *rest = (r.message for r in fil.received[before:])
        assert type(greeting) is DeviceStatus
        assert (greeting.seq, greeting.commands_received) == (0, 0)
        assert (greeting.watchdog, greeting.reset_cause) == (DISARMED, WATCHDOG_RESET)
        assert [m.seq for m in rest if type(m) is SensorFrame][:2] == [0, 1]
        # The host's answers are current and valid, yet they move nothing.
        assert [m for m in fil.of(Motion) if m.t_us > reset_us] == []
        assert all((p.left, p.right) == (0, 0) for p in fil.periods[-2:])
        # The host arms the device with a STOP: the next FORWARD drives again.
        fil.arm()
        fil.step(WORLD, policy)
        armed = fil.messages(DeviceStatus)[-1]
        assert (armed.watchdog, armed.reset_cause) == (0, WATCHDOG_RESET)
        assert fil.periods[-1].left == pytest.approx(500, abs=4)


@pytest.mark.parametrize("uart", ["line", "flow"])
def test_bytes_sent_while_interrupts_are_off_overrun_the_uart_and_are_counted(uart) -> None:
    """--uart line: host bytes enter at 250,000 bit/s, ready or not. A test-build
    HEARTBEAT holds interrupts off for 2 ms; of the commands right behind it the
    AVR keeps three bytes, the rest is lost, and DEVICE_STATUS says RX_OVERFLOW.
    With flow control (the harness's default) the same bytes all arrive."""
    with Bench(built("stall_firmware"), uart=uart) as fil:
        policy = Policy(FORWARD)
        fil.open_host()
        fil.step(WORLD, policy)

        def block(message: object) -> bytes | None:
            if type(message) is not SensorFrame:
                return None
            burst = [policy.motor(*FORWARD, message.seq) for _ in range(6)]
            return encode(Heartbeat(BLOCK_MAGIC, seq=0)) + b"".join(burst)

        fil.step(WORLD, block)
        for _ in range(9):  # past the periodic status, 1 s after boot
            fil.step(WORLD, policy)
        lost = fil.of(Overrun)
        status = fil.messages(DeviceStatus)[-1]
    if uart == "line":
        assert 40 <= lost[-1].total <= 6 * 13  # 2 ms at 40 us a byte, less three kept
        assert status.fault_flags & 0x0008  # RX_OVERFLOW
        assert status.crc_errors + status.framing_errors >= 1
    else:
        assert lost == [] and status.fault_flags & 0x0008 == 0
        # The status at 1 s counts the arming STOP, period 0's answer, the burst that
        # answered period 1, and the answers of periods 2..9.
        assert status.commands_received == 1 + 1 + 6 + 8


def test_the_firmware_keeps_up_with_commands_back_to_back_at_the_line_rate() -> None:
    with Bench(uart="line") as fil:
        policy = Policy(FORWARD)
        fil.open_host()

        def flood(message: object) -> bytes | None:
            if type(message) is not SensorFrame:
                return None
            return b"".join(policy.motor(*FORWARD, message.seq) for _ in range(40))

        for _ in range(10):
            fil.step(WORLD, flood)
        for _ in range(11):  # on to the status at 2 s
            fil.step(WORLD, policy)
        status = fil.messages(DeviceStatus)[-1]
        assert fil.of(Overrun) == [] and status.fault_flags == 0
        # Every one counted: the arming STOP, the floods, the answers of periods 10..19.
        assert status.commands_received == 1 + 40 * 10 + 10
        assert (status.crc_errors, status.framing_errors) == (0, 0)


def test_the_stall_trigger_is_not_in_the_normal_build(fil: Bench) -> None:
    fil.open_host()
    fil.step(
        WORLD, lambda m: encode(Heartbeat(STALL_MAGIC, seq=0)) if type(m) is SensorFrame else None
    )
    for _ in range(3):
        fil.step(WORLD)
    assert fil.of(Reset) == [] and fil.periods[-1].resets == 0
    assert [m.seq for m in fil.messages(SensorFrame)] == [0, 1, 2, 3]
