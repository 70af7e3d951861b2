"""The control loop's core rules against a scripted fake link: validation, answers, STOP.

The safety rules (watchdog, reconnect) are in test_safety.py, the figures in
test_stats.py, whole runs of ``echodrive run`` in test_deploy_cli.py.
"""

from __future__ import annotations

import json
import threading
import time
from importlib import resources

import numpy as np
import pytest
from runtime_fakes import FAST, FakePolicy, FakePort, frame, run_loop

from echodrive.deploy.carconfig import CarConfig, MotorConfig
from echodrive.deploy.recovery_config import RecoveryConfig
from echodrive.deploy.runtime import ControlLoop, FrameFault, RunLimits, StopReason, frame_ranges_m
from echodrive.deploy.telemetry import TelemetryWriter, read_telemetry
from echodrive.deploy.telemetry_report import summarize
from echodrive.firmware_bridge.codec.serial_codec import decode_frame
from echodrive.firmware_bridge.messages import NO_ECHO_MM, ResetCause, SensorFrame, SensorStatus
from echodrive.layout import NO_ECHO_M, Action, Motion


def test_conversion_is_the_simulators_float32_of_centimetres():
    out = np.zeros(7, dtype=np.float32)
    for cm in range(2, 400):
        f = SensorFrame((cm * 10,) * 6 + (NO_ECHO_MM,), (0,) * 6 + (1,), 0, 0)
        assert frame_ranges_m(f, out) is None
        assert out[0] == np.float32(cm / 100.0)  # the simulator's HC-SR04 quantisation
        assert out[6] == np.float32(NO_ECHO_M)


@pytest.mark.parametrize(
    ("ranges", "status", "fault"),
    [
        ((19,) + (1000,) * 6, (0,) * 7, FrameFault.RANGE),
        ((4001,) + (1000,) * 6, (0,) * 7, FrameFault.RANGE),
        ((1000,) * 7, (0, 0, int(SensorStatus.STUCK), 0, 0, 0, 0), FrameFault.STATUS),
        ((1000,) * 7, (int(SensorStatus.TIMEOUT),) + (0,) * 6, FrameFault.STATUS),
        ((1000,) * 7, (0x40,) + (0,) * 6, FrameFault.STATUS),
        ((1000,) * 7, (int(SensorStatus.NO_ECHO),) + (0,) * 6, FrameFault.NO_ECHO_MISMATCH),
        (
            (1000,) * 7,
            (int(SensorStatus.NO_ECHO | SensorStatus.HELD),) + (0,) * 6,
            FrameFault.NO_ECHO_MISMATCH,
        ),
        (
            (1000,) * 7,
            (int(SensorStatus.TIMEOUT | SensorStatus.HELD),) + (0,) * 6,
            FrameFault.STATUS,
        ),
    ],
)
def test_invalid_frames_are_classified(ranges, status, fault):
    assert frame_ranges_m(SensorFrame(ranges, status, 0, 0), np.zeros(7, np.float32)) is fault


def test_held_readings_are_valid_readings():
    """HELD: the device repeated a sensor's last good reading for a missed ping (a
    bounded number of sweeps); the policy drives on it, no echo included."""
    out = np.zeros(7, dtype=np.float32)
    held = int(SensorStatus.HELD)
    f = SensorFrame((500,) * 6 + (NO_ECHO_MM,), (held,) * 6 + (held | 1,), 0, 0)
    assert frame_ranges_m(f, out) is None
    assert out[0] == np.float32(0.5) and out[6] == np.float32(NO_ECHO_M)


def test_each_command_answers_its_frame_with_the_cars_trimmed_inverted_duty():
    car = CarConfig(left=MotorConfig(trim=0.8, inverted=True), timing=FAST)
    script = [frame(i, near_mm=500 if i % 3 == 0 else 1500) for i in range(1, 301)]
    port = FakePort(script)
    loop, reason, _ = run_loop(port, car, limits=RunLimits(max_steps=300))
    assert reason is StopReason.MAX_STEPS
    cmds = port.commands()
    assert len(cmds) == 302
    assert cmds[0].action == Action.STOP  # the device is armed before anything else
    drive = cmds[1:301]
    assert [c.answers_seq for c in drive] == [i % 256 for i in range(1, 301)]
    for i, c in enumerate(drive, start=1):
        want = Action.LEFT if i % 3 == 0 else Action.FORWARD
        assert c.action == want
        assert (c.left_permille, c.right_permille) == car.wire_duty_permille[want]
    assert car.wire_duty_permille[Action.FORWARD] == (-400, 500)
    assert cmds[-1].action == Action.STOP  # close() stops the motors
    assert loop.stats.frames_lost == 0
    s = loop.summary(reason)
    assert s["cycles"] == 300 and s["frames_received"] == 300
    assert s["crc_errors"] == 2  # the link's own counter, reported
    assert 0 <= s["latency_us_p50"] <= s["latency_us_p99"]


HOST_SWEEP_RULE = json.loads(
    resources.files("echodrive.firmware_bridge.codec").joinpath("test_vectors.json").read_text()
)["host_sweep_rule"]


@pytest.mark.parametrize("vector", HOST_SWEEP_RULE["sweeps"], ids=lambda v: v["name"])
def test_host_sweep_rule_vector_is_a_valid_frame_the_host_drives_on_or_stops_for(vector):
    message = decode_frame(bytes.fromhex(vector["frame_hex"]))
    assert message == SensorFrame(**{k: tuple(v) if isinstance(v, list) else v
                                     for k, v in vector["fields"].items()})  # fmt: skip
    fault = frame_ranges_m(message, np.zeros(7, dtype=np.float32))
    assert ("drive" if fault is None else "stop") == vector["host"]
    if fault is not None:
        port = FakePort([message, frame(message.seq + 1)])
        loop, _, policy = run_loop(port, limits=RunLimits(max_steps=1))
        assert (Action.STOP, message.seq) in [(c.action, c.answers_seq) for c in port.commands()]
        assert len(policy.seen) == 1 and loop.stats.frames_faulted == 1


@pytest.mark.parametrize("fault", [SensorStatus.STALE, SensorStatus.TIMEOUT])
def test_faulted_frames_are_counted_answered_with_stop_and_never_driven_on(fault):
    """The leftmost sensor (no echo) reports the fault: a frame the codec accepts."""
    bad = frame(2, status=(0,) * 6 + (int(SensorStatus.NO_ECHO | fault),))
    port = FakePort([frame(1), bad, frame(3), frame(5)])
    loop, _, policy = run_loop(port, limits=RunLimits(max_steps=3))
    assert len(policy.seen) == 3
    answers = [(c.action, c.answers_seq) for c in port.commands()]
    assert [a for m, a in answers if m != Action.STOP] == [1, 3, 5]
    # The STOP answering the faulted frame comes before the next frame's command.
    assert answers.index((Action.STOP, 2)) < answers.index((Action.FORWARD, 3))
    assert loop.stats.frames_faulted == 1
    assert loop.stats.frames_lost == 1  # seq 4 never arrived


def test_duration_limit_ends_the_run():
    port = FakePort([])
    t0 = time.monotonic()
    _, reason, _ = run_loop(port, limits=RunLimits(duration_s=0.2))
    assert reason is StopReason.DURATION
    assert time.monotonic() - t0 >= 0.2


def test_an_unexpected_exception_sends_stop_first_then_propagates():
    policy = FakePolicy()
    policy.crash_after = 2
    port = FakePort([frame(i) for i in range(1, 10)])
    loop = ControlLoop(policy, "fake:", CarConfig(timing=FAST), port)
    loop.open()
    with pytest.raises(RuntimeError, match="blew up"):
        loop.run(threading.Event())
    assert port.commands()[-1].action == Action.STOP
    assert port.commands()[-1].answers_seq == 3


def test_stop_event_ends_the_run_and_close_stops_the_motors():
    stop = threading.Event()
    port = FakePort([frame(i) for i in range(1, 5)])
    loop = ControlLoop(FakePolicy(), "fake:", CarConfig(timing=FAST), port)
    timer = threading.Timer(0.2, stop.set)
    timer.start()
    try:
        with loop:
            assert loop.run(stop) is StopReason.REQUESTED
    finally:
        timer.cancel()
    assert port.commands()[-1].action == Action.STOP
    assert port.links[0].closed
    loop.close()  # idempotent


def test_a_device_reset_nobody_asked_for_is_a_telemetry_event(tmp_path):
    path = tmp_path / "t.jsonl"
    port = FakePort([frame(1), ("reset", int(ResetCause.WATCHDOG)), frame(2)])
    with TelemetryWriter(path, {"model": "fake"}) as tel:
        run_loop(port, limits=RunLimits(max_steps=2), tel=tel)
    events = [e for e in read_telemetry(path).runs[0].events if e["kind"] == "device_reset"]
    assert [(e["cause"], e["link_s"]) for e in events] == [("watchdog", 1.5)]
    assert port.commands()[0].action == Action.STOP  # armed on connect, before anything


def test_telemetry_records_every_cycle_and_the_watchdog(tmp_path):
    path = tmp_path / "t.jsonl"
    port = FakePort([frame(1), frame(2, near_mm=700), ("silence", 0.15), frame(3)])
    with TelemetryWriter(path, {"model": "fake"}) as tel:
        run_loop(port, limits=RunLimits(max_steps=3), tel=tel)
    run = read_telemetry(path).runs[0]
    assert run.seq.tolist() == [1, 2, 3]
    assert run.actions.tolist() == [Action.FORWARD, Action.LEFT, Action.FORWARD]
    assert run.ranges_m[1, 3] == np.float32(0.7)
    assert run.q_values[1, 2] == np.float32(0.7)
    s = summarize(run)
    assert s.watchdog_trips == 1 and s.watchdog_stopped_s > 0


class WallPolicy(FakePolicy):
    """Its shield allows only STOP while the front reads under 0.5 m, and it then stops."""

    def allowed(self, ranges: np.ndarray) -> list[bool]:
        ok = bool(ranges[3] >= 0.5)
        return [ok, True, ok, ok]

    def act(self, ranges: np.ndarray) -> Action:
        self.seen.append(ranges.copy())
        return Action.FORWARD if ranges[3] >= 0.5 else Action.STOP


RECOVERY = RecoveryConfig(radius_m=1.0, period_s=0.1, spin_rate_radps=1.2, reverse_speed_mps=0.5)


def _recovering_run(script, steps, tel=None):
    port = FakePort(*script) if isinstance(script, tuple) else FakePort(script)
    loop = ControlLoop(WallPolicy(), "fake:", CarConfig(timing=FAST), port, telemetry=tel,
                       recovery=RECOVERY)  # fmt: skip
    with loop:
        reason = loop.run(threading.Event(), RunLimits(max_steps=steps))
    return loop, reason, port.drive_commands()[:steps]


def test_a_blocked_car_spins_after_a_second_and_hands_back_when_clear(tmp_path):
    script = [frame(i, near_mm=400) for i in range(1, 16)] + [frame(i) for i in range(16, 21)]
    path = tmp_path / "t.jsonl"
    with TelemetryWriter(path, {"model": "fake"}) as tel:
        loop, _, cmds = _recovering_run(script, 20, tel)
    car = CarConfig()
    motions = [c.action for c in cmds]
    # One period at rest between the spin and FORWARD: the left wheel changes direction.
    assert motions == [Motion.STOP] * 9 + [Motion.SPIN_LEFT] * 6 + [Motion.STOP] + [Motion.FORWARD] * 4
    spin = cmds[9]
    assert (spin.left_permille, spin.right_permille) == car.wire_duty_permille[Motion.SPIN_LEFT]
    s = loop.summary(StopReason.MAX_STEPS)
    assert s["recoveries"] == 1 and s["recovery"]["spins"] == 1
    run = read_telemetry(path).runs[0]
    assert run.actions.tolist() == [Action.STOP] * 15 + [Action.FORWARD] * 5  # the policy's
    assert run.motions.tolist() == motions
    events = [(e["step"], e["phase"], e["reason"]) for e in run.events if e["kind"] == "recovery"]
    assert events == [("start", "spin", "blocked"), ("end", "off", "clear")]


def test_a_sequence_gap_restarts_the_recovery_clock():
    script = [frame(i, near_mm=400) for i in (*range(1, 9), *range(12, 30))]
    _, _, cmds = _recovering_run(script, 26)
    motions = [c.action for c in cmds]
    # 8 blocked frames, then 3 missing: the count starts again at the gap.
    assert motions[:17] == [Motion.STOP] * 17
    assert motions[17] == Motion.SPIN_LEFT


def test_a_reconnect_ends_a_manoeuvre_and_restarts_the_count():
    first = [frame(i, near_mm=400) for i in range(1, 13)] + [("lost",)]
    second = [frame(i, near_mm=400) for i in range(1, 15)]
    loop, _, cmds = _recovering_run((first, second), 26)
    # Commands answering frames, per link: the second link's seq starts at 1 again.
    answers = [(c.answers_seq, c.action) for c in cmds]
    restart = next(k for k in range(1, len(answers)) if answers[k][0] < answers[k - 1][0])
    before = [a for seq, a in answers[:restart]]
    after = [a for seq, a in answers[restart:]]
    assert before[9:12] == [Motion.SPIN_LEFT] * 3  # spinning when the port vanished
    assert after[:9] == [Motion.STOP] * 9 and after[9] == Motion.SPIN_LEFT  # counted afresh
    assert loop.stats.recoveries == 2


class _PausingPage:
    """A live page stand-in that pauses the car after ``after`` cycles (one mode event)."""

    def __init__(self, after: int) -> None:
        self.after, self.cycles, self.paused, self._said = after, 0, False, False

    def command(self, motion, left, right):
        return (int(Motion.STOP), 0, 0) if self.paused else (motion, left, right)

    def observe(self, *args) -> None:
        self.cycles += 1
        self.paused = self.paused or self.cycles >= self.after

    def tick(self, loop):
        if self.paused and not self._said:
            self._said = True
            return [("mode", {"from": "policy", "to": "paused"})]
        return []


def test_a_pause_from_the_live_page_ends_the_recovery(tmp_path):
    script = [frame(i, near_mm=400) for i in range(1, 21)]
    path = tmp_path / "t.jsonl"
    page = _PausingPage(after=12)
    with TelemetryWriter(path, {"model": "fake"}) as tel:
        loop = ControlLoop(WallPolicy(), "fake:", CarConfig(timing=FAST), FakePort(script),
                           telemetry=tel, recovery=RECOVERY, supervisor=page)  # fmt: skip
        with loop:
            loop.run(threading.Event(), RunLimits(max_steps=14))
    assert loop.recovery.phase[0] == 0  # the spin that started at cycle 10 is over
    run = read_telemetry(path).runs[0]
    events = [(e["step"], e["reason"]) for e in run.events if e["kind"] == "recovery"]
    assert events == [("start", "blocked"), ("end", "live page mode")]
