"""The control loop against an in-test fake link: answering, validation, watchdog, reconnect.

Whole-process runs against the device emulator (pty and CAN) are in
test_runtime_emulator.py; these tests drive ``ControlLoop`` directly so each
rule is checked on its own, deterministically.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from echodrive.deploy.carconfig import CarConfig, MotorConfig, RuntimeTiming
from echodrive.deploy.runtime import (
    ControlLoop,
    FrameFault,
    RunLimits,
    StopReason,
    frame_ranges_m,
)
from echodrive.deploy.telemetry import TelemetryWriter, read_telemetry, summarize
from echodrive.firmware_bridge.messages import NO_ECHO_MM, MotorCommand, SensorFrame, SensorStatus

from echodrive.errors import LinkError
from echodrive.layout import NO_ECHO_M, Action

FAST = RuntimeTiming(
    watchdog_timeout_s=0.05, reconnect_backoff_initial_s=0.01, reconnect_backoff_max_s=0.04
)


def frame(seq: int, near_mm: int = 1500, status=(0,) * 7) -> SensorFrame:
    """A frame whose front sensor reads ``near_mm``; the fake policy turns below 1 m."""
    ranges = [2000, 2000, 2000, near_mm, 2000, 2000, NO_ECHO_MM]
    return SensorFrame(tuple(ranges), tuple(status), device_time_us=seq * 1000, seq=seq % 256)


class FakePolicy:
    """Turns LEFT when the front reads under 1 m, else FORWARD; can be told to crash."""

    kind = "fake"

    def __init__(self) -> None:
        self.seen: list[np.ndarray] = []
        self.crash_after: int | None = None

    def act(self, ranges: np.ndarray) -> Action:
        self.seen.append(ranges.copy())
        if self.crash_after is not None and len(self.seen) > self.crash_after:
            raise RuntimeError("policy blew up")
        return Action.LEFT if ranges[3] < 1.0 else Action.FORWARD

    def q_values(self, ranges: np.ndarray) -> np.ndarray:
        return np.array([1.0, 0.0, float(ranges[3]), -1.0], dtype=np.float32)


class FakeLink:
    """Plays a script: frames, ``("silence", s)`` (recv times out) or ``("lost",)`` (LinkError)."""

    def __init__(self, script, sent: list) -> None:
        self.script = list(script)
        self.sent = sent
        self.closed = False
        self.counters = {"crc_errors": 2, "frames_received": 0}
        self.last_status = None
        self._silent_until = 0.0

    def recv(self, timeout: float):
        assert timeout > 0
        now = time.monotonic()
        if now < self._silent_until:
            time.sleep(min(timeout, self._silent_until - now))
            return None
        if not self.script:
            time.sleep(timeout)
            return None
        item = self.script.pop(0)
        if isinstance(item, SensorFrame):
            return item
        if item[0] == "silence":
            self._silent_until = now + item[1]
            return None
        raise LinkError("port vanished")

    def send(self, message) -> None:
        if self.closed:
            raise LinkError("closed")
        self.sent.append((time.monotonic(), message))

    def close(self) -> None:
        self.closed = True


class FakePort:
    """``open_link`` stand-in: hands out FakeLinks, failing while the port is 'unplugged'."""

    def __init__(self, *scripts, fail_opens: int = 0) -> None:
        self.scripts = list(scripts)
        self.fail_opens = fail_opens
        self.sent: list[tuple[float, MotorCommand]] = []
        self.opens: list[tuple[float, bool]] = []
        self.links: list[FakeLink] = []

    def __call__(self, url: str) -> FakeLink:
        first = not self.opens
        if not first and self.fail_opens > 0:
            self.fail_opens -= 1
            self.opens.append((time.monotonic(), False))
            raise LinkError(f"{url}: no such port")
        self.opens.append((time.monotonic(), True))
        self.links.append(FakeLink(self.scripts.pop(0) if self.scripts else [], self.sent))
        return self.links[-1]

    def commands(self) -> list[MotorCommand]:
        return [m for _, m in self.sent]


FAST_CAR = CarConfig(timing=FAST)


def run_loop(port, car=FAST_CAR, policy=None, limits=None, tel=None):
    policy = policy or FakePolicy()
    limits = limits or RunLimits()
    loop = ControlLoop(policy, "fake:", car, port, telemetry=tel)
    with loop:
        reason = loop.run(threading.Event(), limits)
    return loop, reason, policy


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
    ],
)
def test_invalid_frames_are_classified(ranges, status, fault):
    assert frame_ranges_m(SensorFrame(ranges, status, 0, 0), np.zeros(7, np.float32)) is fault


def test_each_command_answers_its_frame_with_the_cars_trimmed_inverted_duty():
    car = CarConfig(left=MotorConfig(trim=0.8, inverted=True), timing=FAST)
    script = [frame(i, near_mm=500 if i % 3 == 0 else 1500) for i in range(1, 301)]
    port = FakePort(script)
    loop, reason, _ = run_loop(port, car, limits=RunLimits(max_steps=300))
    assert reason is StopReason.MAX_STEPS
    cmds = port.commands()
    assert len(cmds) == 301
    drive = cmds[:300]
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


def test_invalid_frames_are_counted_and_never_acted_on():
    bad = frame(2, status=(0, 0, 0, int(SensorStatus.STALE), 0, 0, 0))
    port = FakePort([frame(1), bad, frame(3), frame(5)])
    loop, _, policy = run_loop(port, limits=RunLimits(max_steps=3))
    assert len(policy.seen) == 3
    assert [c.answers_seq for c in port.commands() if c.action != Action.STOP] == [1, 3, 5]
    assert loop.stats.frames_invalid == 1
    assert loop.stats.frames_lost == 1  # seq 4 never arrived


def test_watchdog_stops_after_silence_and_resumes_when_frames_return():
    port = FakePort([frame(1), frame(2), ("silence", 0.2), frame(3), frame(4)])
    loop, _, _ = run_loop(port, limits=RunLimits(max_steps=4))
    trips = loop.stats.watchdog_trips
    assert len(trips) == 1
    assert trips[0].silent_s >= FAST.watchdog_timeout_s
    assert not trips[0].link_down
    assert trips[0].stopped_s is not None and trips[0].stopped_s > 0.1
    # STOP answering the last good frame came between frame 2's and frame 3's commands.
    seqs = [(c.action, c.answers_seq) for c in port.commands()]
    i2 = seqs.index((Action.FORWARD, 2))
    i3 = seqs.index((Action.FORWARD, 3))
    assert (Action.STOP, 2) in seqs[i2 + 1 : i3]
    t_stop = next(t for t, m in port.sent[i2 + 1 :] if m.action == Action.STOP)
    assert t_stop - port.sent[i2][0] >= FAST.watchdog_timeout_s


def test_no_watchdog_trip_before_the_first_frame():
    port = FakePort([("silence", 0.15), frame(1)])
    loop, _, _ = run_loop(port, limits=RunLimits(max_steps=1))
    assert loop.stats.watchdog_trips == []


def test_lost_port_is_reopened_with_doubling_backoff_and_driving_resumes():
    port = FakePort([frame(1), ("lost",)], [frame(7), frame(8)], fail_opens=4)
    loop, _, _ = run_loop(port, limits=RunLimits(max_steps=3))
    assert [ok for _, ok in port.opens] == [True, False, False, False, False, True]
    gaps = np.diff([t for t, _ in port.opens[1:]])
    # Delays 0.01, 0.02, 0.04, 0.04 (capped) before attempts 2..5.
    assert gaps[0] >= 0.018 and gaps[1] >= 0.038 and gaps[2] >= 0.038 and gaps[3] >= 0.038
    (rec,) = loop.stats.reconnects
    assert rec.attempts == 5 and rec.duration_s is not None and "vanished" in rec.reason
    assert port.links[0].closed
    assert [c.answers_seq for c in port.commands() if c.action != Action.STOP] == [1, 7, 8]
    assert loop.stats.frames_lost == 0  # a re-opened device may restart its sequence
    assert len(loop.stats.watchdog_trips) == 1 and loop.stats.watchdog_trips[0].link_down
    assert loop.summary(StopReason.MAX_STEPS)["crc_errors"] == 4  # both links' counters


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


def test_runtime_path_imports_no_torch_pygame_gymnasium_or_numba():
    code = (
        "import sys\n"
        "import echodrive.deploy.cli, echodrive.deploy.runtime, echodrive.deploy.carconfig\n"
        "import echodrive.deploy.telemetry, echodrive.deploy.policy\n"
        "import echodrive.firmware_bridge.link, echodrive.firmware_bridge.serial_link\n"
        "import echodrive.firmware_bridge.can_link\n"
        "heavy = [m for m in ('torch', 'pygame', 'gymnasium', 'numba') if m in sys.modules]\n"
        "print(heavy)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
