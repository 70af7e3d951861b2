"""The device emulator end to end: a host on the real pty / CAN bus talks to it as to firmware.

In-process tests run the emulator in a thread and a small host (pyserial and
the real FrameDecoder, or python-can and the real CAN codec) in the test; the
CLI tests start ``echodrive emulate`` as a subprocess and always kill it.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import serial

from echodrive.firmware_bridge.codec.serial_codec import encode
from echodrive.firmware_bridge.codec.serial_decoder import FrameDecoder
from echodrive.firmware_bridge.device.config import MAX_HELD_SWEEPS, EmulatorConfig, Mode
from echodrive.firmware_bridge.device.emulator import DeviceEmulator
from echodrive.firmware_bridge.device.fault_spec import parse_fault_spec
from echodrive.firmware_bridge.fields import HELD_BIT, MM_TO_M, NO_ECHO_BIT
from echodrive.firmware_bridge.messages import (
    DeviceStatus,
    FaultFlags,
    MotorCommand,
    SensorFrame,
    SensorStatus,
    WatchdogState,
)
from echodrive.firmware_bridge.wire import LinkKind, wire_time_s
from echodrive.layout import DEFAULT_DUTY_PERMILLE, NO_ECHO_M, Action
from echodrive.sim import CONTROL_PERIOD_S, UrbanEnv
from echodrive.sim.baselines import POLICIES
from echodrive.sim.outcomes import outcome_of

pytestmark = pytest.mark.timeout(120)
NO_ECHO_TIMEOUT = NO_ECHO_BIT | int(SensorStatus.TIMEOUT)


def to_metres(frame: SensorFrame) -> np.ndarray:
    """The runtime's conversion: float32(mm / 1000), no-echo -> NO_ECHO_M."""
    return np.array([MM_TO_M[mm] for mm in frame.ranges_mm], dtype=np.float32)


class Host:
    """A minimal car computer on the emulator's pty: pyserial plus the real decoder."""

    def __init__(self, path: str, arm: bool = True) -> None:
        self.path = path
        self.port = serial.Serial(path, 250000, timeout=0.02)
        self.decoder = FrameDecoder()
        self.statuses: list[DeviceStatus] = []
        self.frames: list[tuple[float, SensorFrame]] = []  # (arrival [monotonic s], frame)
        self._seq = 0
        self._queue: list[SensorFrame] = []
        self._arming = arm
        if arm:  # as the runtime does on connecting: the device obeys no motion before a STOP
            self._arm()

    def _arm(self) -> None:
        """A STOP, again while the device says DISARMED (one lost to a fault), as Link.arm."""
        self.port.write(encode(MotorCommand(int(Action.STOP), 0, 0, 0, self._seq)))
        self._seq = (self._seq + 1) & 0xFF

    def recv(self, timeout_s: float) -> SensorFrame | None:
        deadline = time.monotonic() + timeout_s
        while not self._queue and time.monotonic() < deadline:
            data = self.port.read(max(1, self.port.in_waiting))
            now = time.monotonic()
            for m in self.decoder.feed(data):
                if type(m) is SensorFrame:
                    self.frames.append((now, m))
                    self._queue.append(m)
                elif type(m) is DeviceStatus:
                    self.statuses.append(m)
                    if self._arming and m.watchdog == WatchdogState.DISARMED:
                        self._arm()
        return self._queue.pop(0) if self._queue else None

    def answer(self, frame: SensorFrame, action: Action = Action.FORWARD) -> float:
        left, right = DEFAULT_DUTY_PERMILLE[action]
        self.port.write(encode(MotorCommand(int(action), left, right, frame.seq, self._seq)))
        self._seq = (self._seq + 1) & 0xFF
        return time.monotonic()

    def drive(self, emu: DeviceEmulator, policy=None, timeout_s: float = 60.0) -> None:
        """Answer every frame (FORWARD, or ``policy(ranges)``) until the emulator finishes."""
        deadline = time.monotonic() + timeout_s
        while not emu.finished.is_set() and time.monotonic() < deadline:
            frame = self.recv(0.05)
            if frame is not None:
                self.answer(frame, Action.FORWARD if policy is None else policy(to_metres(frame)))
        assert emu.finished.is_set(), "emulator did not finish its episodes"

    def drain(self, quiet_s: float = 0.2, max_s: float = 3.0) -> None:
        """Read until the line is quiet for ``quiet_s`` (at most ``max_s``)."""
        deadline = time.monotonic() + max_s
        while self.recv(quiet_s) is not None and time.monotonic() < deadline:
            pass
        self._queue.clear()

    def close(self) -> None:
        self.port.close()


@contextlib.contextmanager
def running(config: EmulatorConfig):
    emu = DeviceEmulator(config)
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()


@contextlib.contextmanager
def session(config: EmulatorConfig):
    """An emulator with a host that opened the port before the device sent anything
    (pyserial flushes input on open, which would eat the first frames)."""
    emu = DeviceEmulator(config)
    try:
        host = Host(emu.path)
        try:
            emu.start()
            yield emu, host
        finally:
            host.close()
    finally:
        emu.stop()


def forward_rollout(seed: int, max_steps: int) -> list[np.ndarray]:
    """Pure simulation, FORWARD every step: the observation before each step."""
    env = UrbanEnv(max_steps=max_steps)
    obs, _ = env.reset(seed=seed)
    seen = [obs]
    while True:
        obs, _, terminated, truncated, _ = env.step(Action.FORWARD)
        if terminated or truncated:
            return seen
        seen.append(obs)


# ---------------------------------------------------------------- transports


def test_realtime_pacing_holds_each_frame_for_its_wire_time():
    from echodrive.firmware_bridge.codec.serial_codec import SENSOR_FRAME_BYTES
    from echodrive.firmware_bridge.device.fault_spec import FaultSpec
    from echodrive.firmware_bridge.device.faults import FaultInjector
    from echodrive.firmware_bridge.device.serial_transport import SerialTransport

    transport = SerialTransport(FaultInjector(FaultSpec(), 0), baud=9600, pace=True)
    host = serial.Serial(transport.path, 9600, timeout=0.01)
    try:
        deadline = time.monotonic() + 5
        while not transport.host_present():
            assert time.monotonic() < deadline
            time.sleep(0.01)
        frame = SensorFrame((1000,) * 7, (0,) * 7, 0)
        t0 = time.monotonic()
        for _ in range(3):  # queued back to back, as on a UART
            assert transport.send(frame)
        transport.flush(timeout_s=2.0)
        got = b""
        while len(got) < 3 * SENSOR_FRAME_BYTES and time.monotonic() < t0 + 2:
            got += host.read(256)
        elapsed = time.monotonic() - t0
    finally:
        host.close()
        transport.close()
    assert len(got) == 3 * SENSOR_FRAME_BYTES
    assert elapsed >= 3 * wire_time_s(SENSOR_FRAME_BYTES, 9600)  # 3 x 33.3 ms at 9600 baud


def test_nothing_is_sent_while_no_host_has_the_port_open(tmp_path):
    link = tmp_path / "car-tty"
    cfg = EmulatorConfig(port=str(link), reply_timeout_s=0.02)
    with running(cfg) as emu:
        assert emu.path == str(link) and os.path.realpath(link).startswith("/dev/pts/")
        time.sleep(0.3)
        before = emu.summary()["frames"]
        host = Host(str(link))
        try:
            frame = host.recv(5.0)
            assert frame is not None and frame.seq == 0  # the first frame ever sent
            assert host.statuses and host.statuses[0].seq == 0  # greeted first
        finally:
            host.close()
    assert before["sensor_frames_sent"] == 0 and before["messages_dropped_no_host"] > 0
    assert before["exchanges_without_host"] > 0 and before["lost_exchanges"] == 0


def test_bad_config_values_are_config_errors():
    from echodrive.errors import ConfigError

    with pytest.raises(ConfigError, match="watchdog_frames"):
        EmulatorConfig(watchdog_frames=0)
    with pytest.raises(ConfigError, match="can-virtual link needs port"):
        EmulatorConfig(link_kind=LinkKind.CAN_VIRTUAL)


# ---------------------------------------------------------------- lockstep


def _rule_run(seed: int) -> tuple[list[dict], list[tuple]]:
    rule = POLICIES["rule"]
    rng = np.random.default_rng(0)

    def policy(ranges: np.ndarray) -> Action:
        return Action(int(rule(ranges[None, :], rng)[0]))

    # A generous reply timeout: one frame per command even on a loaded machine.
    cfg = EmulatorConfig(seed=seed, episodes=3, max_steps=60, reply_timeout_s=2.0)
    with session(cfg) as (emu, host):
        host.drive(emu, policy)
        summary = emu.summary()
        return summary["episodes"], [(f.device_time_us, f.ranges_mm) for _, f in host.frames]


def test_lockstep_equals_pure_simulation_and_is_deterministic():
    episodes, frames = _rule_run(seed=11)
    rule = POLICIES["rule"]
    rng = np.random.default_rng(0)
    for k, ep in enumerate(episodes):
        env = UrbanEnv(max_steps=60)
        obs, _ = env.reset(seed=11 + k)
        steps = 0
        while True:
            obs, _, terminated, truncated, info = env.step(int(rule(obs[None, :], rng)[0]))
            steps += 1
            if terminated or truncated:
                break
        outcome = outcome_of(info["collision"] if terminated else None).name
        assert ep == {
            "seed": 11 + k,
            "outcome": outcome,
            "steps": steps,
            "distance_m": info["distance_m"],
        }
    assert _rule_run(seed=11) == (episodes, frames)


def test_lockstep_watchdog_trips_after_n_missed_commands_and_rearms():
    cfg = EmulatorConfig(watchdog_frames=3, reply_timeout_s=0.2)
    with session(cfg) as (emu, host):
        for _ in range(5):
            host.answer(host.recv(10.0))
        deadline = time.monotonic() + 10
        while emu.summary()["watchdog"]["trip_count"] == 0 and time.monotonic() < deadline:
            host.recv(0.02)  # read but never answer
        host.drain(0.1)
        summary = emu.summary()
        trips = summary["watchdog"]["trips"]
        assert len(trips) == 1
        assert trips[0]["frame"] == 5 + 3  # 5 answered, then the 3rd unanswered frame
        assert trips[0]["latency_s"] >= 3 * 0.2
        tripped = [s for s in host.statuses if s.watchdog == WatchdogState.TRIPPED]
        assert tripped and tripped[0].fault_flags & FaultFlags.WATCHDOG_TRIPPED
        host.answer(host.recv(5.0))
        host.recv(1.0)
        assert host.statuses[-1].watchdog == WatchdogState.ARMED
        assert emu.watchdog.state is WatchdogState.ARMED


# ---------------------------------------------------------------- realtime


def test_realtime_sweeps_at_10hz_and_watchdog_stops_motors_after_250ms():
    cfg = EmulatorConfig(mode=Mode.REALTIME)
    with session(cfg) as (emu, host):
        last = host.answer(host.recv(10.0))
        t_end = time.monotonic() + 0.6
        while time.monotonic() < t_end:
            frame = host.recv(0.2)
            if frame is not None:
                last = host.answer(frame)
        while time.monotonic() < last + 0.7:
            host.recv(0.05)
        summary = emu.summary()
    trips = summary["watchdog"]["trips"]
    # The last trip is the one after the host went quiet. (On a loaded box the
    # host thread, sharing the GIL, can also starve the device into earlier ones.)
    assert trips and trips[-1]["at_s"] > 0.6
    assert 0.25 <= trips[-1]["latency_s"] < 0.45
    assert summary["watchdog"]["state"] == "TRIPPED"
    assert any(s.watchdog == WatchdogState.TRIPPED for s in host.statuses)
    gaps = np.diff([t for t, _ in host.frames])
    assert 0.08 < float(np.median(gaps)) < 0.13  # one sweep per control period


# ---------------------------------------------------------------- faults


def _faulty_forward_run(spec: str, seed: int = 0, max_steps: int = 1000, **kw):
    cfg = EmulatorConfig(
        seed=seed, episodes=1, max_steps=max_steps, faults=parse_fault_spec(spec),
        reply_timeout_s=0.02, **kw,
    )  # fmt: skip
    with session(cfg) as (emu, host):
        host.drive(emu)
        host.drain()
        return emu.summary(), host


def _check_frames_match_world(host: Host, truth: list[np.ndarray]) -> list[tuple[int, np.ndarray]]:
    """(world step, ranges received) for every accepted frame; device time = world time."""
    out = []
    for _, frame in host.frames:
        k = round(frame.device_time_us / (CONTROL_PERIOD_S * 1e6))
        out.append((k, to_metres(frame)))
    assert {k for k, _ in out} == set(range(len(truth)))
    return out


@pytest.mark.parametrize(
    "spec", ["drop=0.01", "flip=0.002", "burst=0.1:5", "drop=0.004,flip=0.001,burst=0.03:3"]
)
def test_byte_faults_are_detected_by_the_host_exactly(spec):
    truth = forward_rollout(0, 1000)
    summary, host = _faulty_forward_run(spec)
    injected = summary["faults_injected"]
    sent = summary["frames"]["sensor_frames_sent"] + summary["frames"]["status_frames_sent"]
    stats = host.decoder.stats
    assert injected["frames_corrupted"] + injected["bursts"] > 0
    assert stats.frames_ok == sent - injected["frames_undeliverable"]
    assert stats.frames_dropped > 0
    assert summary["frames"]["lost_exchanges"] > 0
    for k, ranges in _check_frames_match_world(host, truth):
        assert ranges.tobytes() == truth[k].tobytes(), "a corrupted frame was accepted"
    assert summary["episodes"][0]["steps"] == len(truth)  # faults never change the world


def test_stuck_sensor_is_seen_by_the_host_as_injected():
    truth = forward_rollout(0, 1000)
    summary, host = _faulty_forward_run("stuck=4:30f")
    injected = summary["faults_injected"]
    received = _check_frames_match_world(host, truth)
    assert len(received) == summary["frames"]["sensor_frames_sent"]  # nothing lost
    assert all(r[4] == truth[k][4] for k, r in received[:30])
    stuck = {float(r[4]) for _, r in received[30:]}
    assert len(stuck) == 1
    differing = sum(r[4] != truth[k][4] for k, r in received[30:])
    assert injected["stuck_readings"] == len(received) - 30
    assert injected["stuck_readings_differing"] == differing > 0


def test_noecho_count_matches_the_host_exactly():
    truth = forward_rollout(0, 1000)
    summary, host = _faulty_forward_run("noecho=0.05")
    seen = sum(
        int(np.sum((r != truth[k]) & (r == NO_ECHO_M)))
        for k, r in _check_frames_match_world(host, truth)
    )
    assert seen == summary["faults_injected"]["noecho_readings"] > 0


def test_delay_shows_up_as_latency_at_the_host():
    cfg = EmulatorConfig(faults=parse_fault_spec("delay=30:5"))
    with session(cfg) as (emu, host):
        host.recv(10.0)
        frame = host.frames[-1][1]
        waits = []
        for _ in range(8):
            sent = host.answer(frame)
            frame = host.recv(2.0)
            waits.append(host.frames[-1][0] - sent)
        injected = emu.summary()["faults_injected"]
    assert min(waits) >= 0.025
    assert injected["frames_delayed"] >= 9


def test_stall_freezes_the_device_for_its_duration():
    summary, host = _faulty_forward_run("stall=20f:0.4", max_steps=40)
    gaps = np.diff([t for t, _ in host.frames])
    assert float(np.max(gaps)) >= 0.38
    events = summary["faults_injected"]["stall_events"]
    assert len(events) == 1 and events[0]["frame"] == 20 and events[0]["duration_s"] == 0.4


def test_the_emulator_holds_missed_pings_as_the_firmware_does():
    summary, host = _faulty_forward_run("miss=0.3", max_steps=120)
    assert summary["faults_injected"]["missed_pings"] > 0
    counts = summary["held_readings"]
    assert counts["max_held_sweeps"] == MAX_HELD_SWEEPS == 2
    held = timeouts = 0
    for i in range(7):
        run = 0  # HELD readings in a row of sensor i
        for _, frame in host.frames:
            bits = frame.status[i]
            run = run + 1 if bits & HELD_BIT else 0
            assert run <= MAX_HELD_SWEEPS
            held += bool(bits & HELD_BIT)
            timeouts += bits == NO_ECHO_TIMEOUT
    assert held > 0 and timeouts > 0  # 0.3 per ping: three in a row happen
    # Every reading the device sent was heard: the host saw what it counted.
    assert (held, timeouts) == (counts["held"], counts["timeouts"])
    assert host.statuses[-1].max_held_sweeps == MAX_HELD_SWEEPS


def test_rx_faults_are_reported_in_device_status():
    summary, host = _faulty_forward_run("rxflip=0.01", max_steps=60, status_every_frames=10)
    bad = summary["bad_frames_received"]
    assert summary["faults_injected"]["rx_bits_flipped"] > 0
    assert bad["crc_errors"] + bad["framing_errors"] > 0
    assert max(s.crc_errors + s.framing_errors for s in host.statuses) > 0


def test_disconnect_removes_the_port_and_recreates_it_at_the_same_path():
    cfg = EmulatorConfig(faults=parse_fault_spec("disconnect_at=10f:0.6"), reply_timeout_s=0.02)
    with running(cfg) as emu:
        path = emu.path
        host = Host(path)
        try:
            with pytest.raises((serial.SerialException, OSError)):  # EIO: port gone
                while True:
                    frame = host.recv(0.1)
                    if frame is not None:
                        host.answer(frame)
        finally:
            host.close()
        assert not os.path.lexists(path)  # gone while "unplugged"
        deadline = time.monotonic() + 5
        while not os.path.lexists(path) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert os.path.realpath(path).startswith("/dev/pts/")
        host = Host(path)
        try:
            for _ in range(5):
                host.answer(host.recv(5.0))
        finally:
            host.close()
        summary = emu.summary()
    events = summary["faults_injected"]["disconnect_events"]
    assert len(events) == 1 and events[0]["frame"] == 10
    assert summary["frames"]["world_steps"] > 10  # it drove on after the return
    assert not os.path.lexists(path)  # removed at close


# ---------------------------------------------------------------- CAN


def test_can_virtual_lockstep_matches_simulation_and_detects_flips():
    import can

    from echodrive.firmware_bridge.codec.can_codec import CanDecoder, CanEncoder, Node

    truth = forward_rollout(0, 1000)
    cfg = EmulatorConfig(
        link_kind=LinkKind.CAN_VIRTUAL, port="emu-test", episodes=1,
        faults=parse_fault_spec("flip=0.002"), reply_timeout_s=0.02,
    )  # fmt: skip
    bus = can.Bus(interface="virtual", channel="emu-test")
    encoder, decoder = CanEncoder(Node.HOST), CanDecoder(Node.HOST)
    seq = 1
    try:
        with running(cfg) as emu:
            # Arm it; on CAN the device cannot see the host come, and its first
            # sweep is out already: the arming STOP names it, but answers nothing.
            for f in encoder.encode(MotorCommand(int(Action.STOP), 0, 0, 0, 0)):
                bus.send(f)
            deadline = time.monotonic() + 60
            while not emu.finished.is_set() and time.monotonic() < deadline:
                frame = bus.recv(0.05)
                m = decoder.feed(frame) if frame is not None else None
                if type(m) is SensorFrame:
                    k = round(m.device_time_us / 1e5)
                    assert to_metres(m).tobytes() == truth[k].tobytes()
                    for f in encoder.encode(MotorCommand(0, 500, 500, m.seq, seq)):
                        bus.send(f)
                    seq = (seq + 1) & 0xFF
            summary = emu.summary()
    finally:
        bus.shutdown()
    assert summary["episodes"][0]["steps"] == len(truth)
    assert decoder.stats.crc_errors == summary["faults_injected"]["frames_corrupted"] > 0


# ---------------------------------------------------------------- the CLI


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--scenario", "bogus"], "unknown scenario 'bogus'"),
        (["--max-steps", "0"], "max_steps=0 must be >= 1"),
        (["--episodes", "0"], "--episodes 0: must be >= 1"),
        (["--port", "/nonexistent/dir/tty"], "folder /nonexistent/dir does not exist"),
        (["--summary", "/nonexistent/s.json"], "--summary /nonexistent/s.json: folder"),
        (["--link-kind", "can", "--faults", "rxflip=0.1"], "rxdrop/rxflip act on serial"),
        (["--faults", "stall=3"], "stall: expected stall=AT:DURATION_S"),
    ],
)
def test_cli_bad_input_exits_2_with_a_clear_message(args, needle, capsys):
    from echodrive.cli import main

    assert main(["emulate", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("echodrive: error: ") and needle in err
    assert "Traceback" not in err


def _start_cli(*args: str, tmp_path: Path) -> subprocess.Popen:
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    return subprocess.Popen(
        [sys.executable, "-m", "echodrive", "emulate", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
    )  # fmt: skip


def _first_line(proc: subprocess.Popen, timeout_s: float = 60.0) -> str:
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    assert ready, "no first line from echodrive emulate"
    return proc.stdout.readline().strip()


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(10)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_cli_prints_the_path_first_and_exits_0_on_a_signal_with_a_summary(tmp_path, signum):
    summary_path = tmp_path / "summary.json"
    proc = _start_cli("--seed", "3", "--summary", str(summary_path), tmp_path=tmp_path)
    try:
        kind, path = _first_line(proc).split(" ", 1)
        assert kind == "serial" and os.path.realpath(path).startswith("/dev/pts/")
        host = Host(path)
        try:
            for _ in range(20):
                frame = host.recv(10.0)
                if frame is None:
                    _kill(proc)
                    pytest.fail(f"no frame from the emulator; its stderr:\n{proc.stderr.read()}")
                host.answer(frame)
            # Lockstep: the next frame comes only once the 20th command was applied.
            assert host.recv(10.0) is not None
        finally:
            host.close()
        proc.send_signal(signum)
        assert proc.wait(20) == 0, proc.stderr.read()
    finally:
        _kill(proc)
    summary = json.loads(summary_path.read_text())
    assert summary["seed"] == 3 and summary["frames"]["commands_received"] >= 20
    for key in ("episodes", "tp", "fp", "fn", "f1", "faults_injected", "watchdog", "frames"):
        assert key in summary
    assert not os.path.lexists(path)


def test_cli_exits_0_by_itself_after_its_episodes(tmp_path):
    summary_path = tmp_path / "s.json"
    proc = _start_cli(
        "--episodes", "2", "--max-steps", "15", "--seed", "7", "--summary", str(summary_path),
        tmp_path=tmp_path,
    )  # fmt: skip
    try:
        path = _first_line(proc).split(" ", 1)[1]
        host = Host(path)
        try:
            while proc.poll() is None:
                frame = host.recv(0.1)
                if frame is not None:
                    host.answer(frame)
        except serial.SerialException:
            pass  # the port went away as the emulator exited
        finally:
            host.close()
        assert proc.wait(20) == 0
    finally:
        _kill(proc)
    episodes = json.loads(summary_path.read_text())["episodes"]
    assert [e["seed"] for e in episodes] == [7, 8]


def test_cli_slcan_serves_a_python_can_host(tmp_path):
    import can

    from echodrive.firmware_bridge.codec.can_codec import CanDecoder, CanEncoder, Node

    summary_path = tmp_path / "s.json"
    proc = _start_cli("--link-kind", "can", "--episodes", "1", "--max-steps", "10",
                      "--summary", str(summary_path), tmp_path=tmp_path)  # fmt: skip
    try:
        kind, path = _first_line(proc).split(" ", 1)
        assert kind == "can-slcan"
        bus = can.Bus(interface="slcan", channel=path, bitrate=500_000)
        encoder, decoder = CanEncoder(Node.HOST), CanDecoder(Node.HOST)
        answered, seq = 0, 1
        try:
            for f in encoder.encode(MotorCommand(int(Action.STOP), 0, 0, 0, 0)):  # arm it
                bus.send(f)
            deadline = time.monotonic() + 30
            while proc.poll() is None and time.monotonic() < deadline:
                with contextlib.suppress(can.CanOperationError):
                    frame = bus.recv(0.1)
                    m = decoder.feed(frame) if frame is not None else None
                    if type(m) is SensorFrame:
                        for f in encoder.encode(MotorCommand(0, 500, 500, m.seq, seq)):
                            bus.send(f)
                        seq, answered = (seq + 1) & 0xFF, answered + 1
        finally:
            with contextlib.suppress(Exception):
                bus.shutdown()
        assert proc.wait(20) == 0
    finally:
        _kill(proc)
    summary = json.loads(summary_path.read_text())
    # Answers that arrive after the device gave up on a frame are counted as stale.
    assert summary["frames"]["commands_applied"] == 1 + 10  # the arming STOP, the answers
    assert answered == 10 + summary["frames"]["stale_commands"]
    assert summary["episodes"][0]["outcome"] == "TP"
