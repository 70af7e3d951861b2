"""The on-car runtime: the control loop's rules, then whole runs against real devices.

The first half drives ``ControlLoop`` with an in-test fake link so each rule
(answering, validation, watchdog, reconnect, STOP on crash) is checked on its
own. The second half runs ``echodrive run`` as a process against the device
emulator over a pty (serial and slcan CAN) and in-process over
``can:virtual``, against a minimal in-test device on a pty (signals), and
with every kind of bad input.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import math
import os
import select
import signal
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pytest

from echodrive.deploy.carconfig import CarConfig, MotorConfig, RuntimeTiming
from echodrive.deploy.policy import load_policy
from echodrive.deploy.runtime import (
    LATENCY_MAX_US,
    ControlLoop,
    FrameFault,
    LatencyHistogram,
    RunLimits,
    StopReason,
    frame_ranges_m,
)
from echodrive.deploy.telemetry import TelemetryWriter, read_telemetry, summarize
from echodrive.errors import LinkError
from echodrive.firmware_bridge.messages import NO_ECHO_MM, MotorCommand, SensorFrame, SensorStatus
from echodrive.firmware_bridge.protocol import FrameDecoder, encode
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


def test_frames_that_keep_arriving_invalid_still_trip_the_watchdog():
    stuck = (0, 0, 0, int(SensorStatus.STUCK), 0, 0, 0)
    script = [frame(1)]
    for seq in range(2, 32):
        script += [("silence", 0.005), frame(seq, status=stuck)]
    port = FakePort([*script, frame(32)])
    loop, _, policy = run_loop(port, limits=RunLimits(max_steps=2))
    assert loop.stats.frames_invalid == 30
    assert len(policy.seen) == 2
    (trip,) = loop.stats.watchdog_trips
    assert trip.silent_s >= FAST.watchdog_timeout_s
    assert Action.STOP in [c.action for c in port.commands()[1:-1]]


def test_duration_limit_ends_the_run():
    port = FakePort([])
    t0 = time.monotonic()
    _, reason, _ = run_loop(port, limits=RunLimits(duration_s=0.2))
    assert reason is StopReason.DURATION
    assert time.monotonic() - t0 >= 0.2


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


def test_latency_histogram_gives_nearest_rank_percentiles_in_fixed_memory():
    values = [*np.random.default_rng(0).integers(0, 2000, size=10_001).tolist(), 10**9]
    hist = LatencyHistogram()
    hist.add(values[:5000])
    hist.add(values[5000:])
    for q in (50, 99, 100):
        want = min(np.percentile(values, q, method="inverted_cdf"), LATENCY_MAX_US)
        assert hist.percentile_us(q) == want
    assert hist.counts.size == LATENCY_MAX_US + 1
    hist.clear()
    assert hist.percentile_us(50) is None


def test_status_line_reports_rate_latency_and_counters(caplog):
    timing = RuntimeTiming(
        watchdog_timeout_s=0.05,
        reconnect_backoff_initial_s=0.01,
        reconnect_backoff_max_s=0.04,
        status_period_s=0.1,
    )
    port = FakePort([frame(1), frame(2), ("silence", 0.35), frame(3)])
    with caplog.at_level(logging.INFO, logger="echodrive.deploy.runtime"):
        run_loop(port, CarConfig(timing=timing), limits=RunLimits(max_steps=3))
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("status:")]
    assert len(lines) >= 2
    assert "cycles/s, latency p99" in lines[0]
    assert "crc errors 2" in lines[-1] and "watchdog trips 1" in lines[-1]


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


# -- whole runs against real links ---------------------------------------------------

ENV = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
PROC_TIMEOUT_S = 90.0  # [s] generous: two shared CPU cores, numba may compile
RUN_BOUND_S = 45.0  # [s] --duration of runs against the emulator, so a stall cannot hang


def echodrive(*args: str) -> list[str]:
    return [sys.executable, "-m", "echodrive", *map(str, args)]


# Models are written with the exporter's own file formats from seeded weights:
# the runtime needs valid files, not good policies, and training one through
# the CLI costs a minute on a loaded two-core CI box (the export tests do that).
MODEL_METADATA = {
    "algorithm": "test",
    "iterations": 0,
    "seed": 0,
    "scenario": "urban",
    "scenario_hash": "0" * 64,
}


@pytest.fixture(scope="session")
def table_model(tmp_path_factory) -> Path:
    """A ``qtable.npz`` of a seeded random Q-table, written by the exporter's table writer."""
    from echodrive.deploy.discretize import DEFAULT_BIN_EDGES_M, num_states
    from echodrive.deploy.policy import make_metadata, table_arrays, table_npz_bytes

    q = np.random.default_rng(0).normal(size=(num_states(DEFAULT_BIN_EDGES_M), len(Action)))
    arrays = table_arrays(q, DEFAULT_BIN_EDGES_M, make_metadata(**MODEL_METADATA))
    path = tmp_path_factory.mktemp("table") / "qtable.npz"
    path.write_bytes(table_npz_bytes(arrays))
    return path


@pytest.fixture(scope="session")
def onnx_model(tmp_path_factory) -> Path:
    """A ``policy.onnx`` MLP (7 -> 16 -> 4, seeded weights) in the exporter's graph contract."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    from echodrive.deploy.policy import ONNX_INPUT, ONNX_OUTPUT, make_metadata

    rng = np.random.default_rng(1)
    weights = {
        "w1": rng.normal(size=(7, 16)).astype(np.float32),
        "b1": rng.normal(size=16).astype(np.float32),
        "w2": rng.normal(size=(16, 4)).astype(np.float32),
        "b2": rng.normal(size=4).astype(np.float32),
    }
    graph = helper.make_graph(
        [
            helper.make_node("Gemm", [ONNX_INPUT, "w1", "b1"], ["h"]),
            helper.make_node("Relu", ["h"], ["r"]),
            helper.make_node("Gemm", ["r", "w2", "b2"], [ONNX_OUTPUT]),
        ],
        "policy",
        [helper.make_tensor_value_info(ONNX_INPUT, TensorProto.FLOAT, ["batch", 7])],
        [helper.make_tensor_value_info(ONNX_OUTPUT, TensorProto.FLOAT, ["batch", 4])],
        [numpy_helper.from_array(v, k) for k, v in weights.items()],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for key, value in make_metadata(**MODEL_METADATA).items():
        model.metadata_props.add(key=key, value=json.dumps(value))
    onnx.checker.check_model(model, full_check=True)
    path = tmp_path_factory.mktemp("onnx") / "policy.onnx"
    path.write_bytes(model.SerializeToString())
    return path


@contextlib.contextmanager
def emulator(tmp_path: Path, *args: str):
    """``echodrive emulate`` in lockstep; yields (link URL, summary path); always stopped.

    Its log goes to a file: an unread stderr pipe fills up and stalls the emulator.
    """
    summary, log_path = tmp_path / "emulator.json", tmp_path / "emulator.log"
    cmd = echodrive("emulate", "--mode", "lockstep", "--summary", summary, *args)
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log_file, env=ENV)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], PROC_TIMEOUT_S)
        assert ready, "the emulator announced no port"
        kind, _, path = proc.stdout.readline().decode().strip().partition(" ")
        assert path, log_path.read_text()
        yield ("serial:" if kind == "serial" else "can:slcan:") + path, summary
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()


def run_cli(*args, timeout: float = PROC_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run(
        echodrive("run", *args), capture_output=True, text=True, timeout=timeout, env=ENV
    )


def run_against_emulator(tmp_path: Path, *args) -> subprocess.CompletedProcess:
    """``echodrive run`` bounded by ``--duration`` (a stalled device fails, not hangs)."""
    out = run_cli(*args, "--duration", RUN_BOUND_S)
    log_path = tmp_path / "emulator.log"
    emulator_log = log_path.read_text()[-3000:] if log_path.exists() else ""
    assert out.returncode == 0, f"{out.stderr}\n--- emulator log ---\n{emulator_log}"
    return out


@pytest.mark.parametrize(("link_kind", "model"), [("serial", "onnx_model"), ("can", "table_model")])
def test_normal_run_against_the_emulator_on_a_pty(link_kind, model, request, tmp_path):
    model_path = request.getfixturevalue(model)
    tel, summ = tmp_path / "t.jsonl", tmp_path / "s.json"
    with emulator(tmp_path, "--link-kind", link_kind, "--seed", "3") as (url, emu_summary):
        run_against_emulator(tmp_path, "--model", model_path, "--link", url,
                             "--max-steps", 300, "--telemetry", tel, "--summary", summ)  # fmt: skip
    s = json.loads(summ.read_text())
    assert (s["stop_reason"], s["cycles"], s["frames_invalid"]) == ("max_steps", 300, 0)
    assert s["crc_errors"] == 0
    emu = json.loads(emu_summary.read_text())["frames"]
    if link_kind == "serial":
        assert s["reconnects"] == []
        # Every command sent arrived; each answering the frame in hand moved the world.
        assert emu["commands_received"] == s["cycles"] + s["stops_sent"]
    else:
        # python-can's slcan reports a write timeout (a starved emulator on a loaded
        # box) as a dead port; the runtime must then be back at once.
        assert all(r["duration_s"] is not None and r["duration_s"] < 1.0 for r in s["reconnects"])
        assert emu["commands_received"] <= s["cycles"] + s["stops_sent"]
    assert emu["world_steps"] == emu["commands_applied"] >= 300 - emu["stale_commands"]
    run = read_telemetry(tel).runs[0]
    assert len(run.t_s) == 300
    policy = load_policy(model_path)
    assert run.actions.tolist() == policy.act_batch(run.ranges_m).tolist()
    np.testing.assert_allclose(run.q_values, policy.q_values_batch(run.ranges_m), rtol=1e-6)
    # ... and the CLI summarises and plots what was recorded.
    png = tmp_path / "t.png"
    text = subprocess.run(
        echodrive("telemetry", "summarize", tel, "--plot", png),
        capture_output=True, text=True, timeout=PROC_TIMEOUT_S, env=ENV,
    )  # fmt: skip
    assert text.returncode == 0, text.stderr
    assert "cycles           300" in text.stdout
    assert png.read_bytes()[:4] == b"\x89PNG"
    js = subprocess.run(
        echodrive("telemetry", "summarize", tel, "--json"),
        capture_output=True, text=True, timeout=PROC_TIMEOUT_S, env=ENV,
    )  # fmt: skip
    (summary,) = json.loads(js.stdout)
    assert summary["cycles"] == 300 and summary["end"]["stop_reason"] == "max_steps"


def test_normal_run_over_can_virtual_in_process(table_model):
    from echodrive.firmware_bridge.emulator import DeviceEmulator, EmulatorConfig, LinkKind
    from echodrive.firmware_bridge.link import open_link

    channel = f"runtime-{os.getpid()}"
    emu = DeviceEmulator(EmulatorConfig(link_kind=LinkKind.CAN_VIRTUAL, port=channel, seed=1))
    emu.start()
    try:
        loop = ControlLoop(
            load_policy(table_model), f"can:virtual:{channel}", CarConfig(), open_link
        )
        with loop:
            assert loop.run(threading.Event(), RunLimits(max_steps=200)) is StopReason.MAX_STEPS
    finally:
        emu_summary = emu.stop()
    assert emu_summary["frames"]["commands_applied"] == 200
    # (Watchdog trips are not asserted: on a loaded box the two threads share one GIL.)
    assert loop.stats.frames_invalid == 0 and loop.stats.frames_lost == 0


def test_watchdog_stops_the_car_while_the_emulator_stalls(table_model, tmp_path):
    tel, summ = tmp_path / "t.jsonl", tmp_path / "s.json"
    with emulator(tmp_path, "--faults", "stall=50f:0.6") as (url, _):
        out = run_against_emulator(tmp_path, "--model", table_model, "--link", url,
                                   "--max-steps", 150, "--telemetry", tel, "--summary", summ)  # fmt: skip
    s = json.loads(summ.read_text())
    trip = max(s["watchdog_trips"], key=lambda t: t["stopped_s"])  # a loaded CI box may add more
    assert trip["silent_s"] >= 0.2 and not trip["link_down"]
    assert 0.2 <= trip["stopped_s"] <= 1.5  # stall 0.6 s minus the 0.2 s before tripping
    assert s["stops_sent"] >= 2  # the watchdog's STOP(s), then the shutdown STOP
    assert s["cycles"] == 150
    assert "watchdog: no valid sensor frame" in out.stderr
    kinds = [e["kind"] for e in read_telemetry(tel).runs[0].events]
    assert kinds.index("watchdog_trip") < kinds.index("watchdog_clear")


@pytest.mark.parametrize("link_kind", ["serial", "can"])
def test_reconnects_within_a_second_after_the_port_returns(link_kind, table_model, tmp_path):
    summ = tmp_path / "s.json"
    down_s = 0.5
    faults = f"disconnect_at=60f:{down_s}"
    with emulator(tmp_path, "--link-kind", link_kind, "--faults", faults) as (url, _):
        out = run_against_emulator(
            tmp_path, "--model", table_model, "--link", url, "--max-steps", 200, "--summary", summ
        )
    s = json.loads(summ.read_text())
    # The longest is the disconnect (slcan may add a short one); never-recovered counts longest.
    rec = max(
        s["reconnects"], key=lambda r: math.inf if r["duration_s"] is None else r["duration_s"]
    )
    assert rec["attempts"] >= 2 and rec["duration_s"] is not None
    assert down_s * 0.8 <= rec["duration_s"] <= down_s + 1.0
    assert s["cycles"] == 200
    assert "link lost" in out.stderr and "reconnected" in out.stderr


# -- signals, against a minimal device on a pty ---------------------------------------


class PtyDevice:
    """The smallest honest device: sensor frames out, motor commands in, over a pty."""

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.path = os.ttyname(self._slave)
        self.decoder = FrameDecoder()
        self.commands: list[MotorCommand] = []

    def send_frame(self, seq: int) -> None:
        os.write(self.master, encode(frame(seq)))

    def read(self, timeout_s: float) -> None:
        ready, _, _ = select.select([self.master], [], [], timeout_s)
        if ready:
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            msgs = self.decoder.feed(data)
            self.commands += [m for m in msgs if isinstance(m, MotorCommand)]

    def drive(self, cycles: int, timeout_s: float = PROC_TIMEOUT_S) -> None:
        """Offer frames (a fresh seq every 100 ms, as firmware would) until ``cycles`` are answered."""
        deadline = time.monotonic() + timeout_s
        seq = answered = 0
        while answered < cycles:
            assert time.monotonic() < deadline, "the runtime never answered"
            self.send_frame(seq)
            first, until = len(self.commands), time.monotonic() + 0.1
            while time.monotonic() < until and not self._answered(seq, first):
                self.read(max(0.0, until - time.monotonic()))
            answered += self._answered(seq, first)
            seq = (seq + 1) % 256

    def _answered(self, seq: int, first: int) -> bool:
        return any(c.answers_seq == seq for c in self.commands[first:])

    def close(self) -> None:
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_sends_stop_flushes_telemetry_and_exits_0(signum, table_model, tmp_path):
    device = PtyDevice()
    tel, summ = tmp_path / "t.jsonl", tmp_path / "s.json"
    cmd = echodrive("run", "--model", table_model, "--link", f"serial:{device.path}",
                    "--telemetry", tel, "--summary", summ)  # fmt: skip
    with open(tmp_path / "run.log", "wb") as log_file:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log_file, env=ENV)
    try:
        device.drive(20)
        proc.send_signal(signum)
        code = proc.wait(timeout=10)
        device.read(0.2)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        device.close()
    assert code == 0
    last = device.commands[-1]
    assert last.action == Action.STOP and (last.left_permille, last.right_permille) == (0, 0)
    s = json.loads(summ.read_text())
    answered = [(int(c.action), c.answers_seq) for c in device.commands]
    assert s["stop_reason"] == "requested" and s["cycles"] >= 20, (s, answered)
    run = read_telemetry(tel).runs[0]
    assert len(run.t_s) == s["cycles"]
    assert run.events[-1]["kind"] == "end"


def test_car_without_the_training_stack_runs(table_model, tmp_path):
    """``pip install echodrive`` on the Pi has no torch, pygame, gymnasium or numba."""
    blocked = ("torch", "pygame", "gymnasium", "numba")
    code = (
        "import sys, importlib.abc\n"
        f"BLOCKED = {blocked!r}\n"
        "class Block(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in BLOCKED:\n"
        "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "from echodrive.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    device = PtyDevice()
    cmd = [sys.executable, "-c", code, "run", "--model", str(table_model),
           "--link", f"serial:{device.path}", "--max-steps", "5"]  # fmt: skip
    log_path = tmp_path / "run.log"
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log_file, env=ENV)
    try:
        with contextlib.suppress(AssertionError):  # if it fails, exit code and log say why
            device.drive(5, timeout_s=30)
        code_ = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        device.close()
    assert code_ == 0, log_path.read_text()
    assert device.commands[-1].action == Action.STOP


# -- bad input -------------------------------------------------------------------------


def _assert_refused(out: subprocess.CompletedProcess, *needles: str) -> None:
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    line = out.stderr.strip().splitlines()[-1]
    assert line.startswith("echodrive: error: ")
    for needle in needles:
        assert needle in line, line


def _bad_input_cases(tmp: Path, table_model: Path) -> dict[str, tuple[list, tuple[str, ...]]]:
    corrupt = tmp / "corrupt.onnx"
    corrupt.write_bytes(b"\x08\x07garbage" * 10)
    truncated = tmp / "truncated.npz"
    truncated.write_bytes(table_model.read_bytes()[:200])
    wrong_angles = tmp / "angles.toml"
    wrong_angles.write_text("[sensors]\nangles_deg = [-90, -60, -30, 0, 30, 60, 90]\n")
    bad_field = tmp / "bad.toml"
    bad_field.write_text("[motors.left]\ntrim = 7\n")
    return {
        "missing model": (["--model", tmp / "none.onnx"], ("none.onnx",)),
        "corrupt model": (["--model", corrupt], ("corrupt.onnx",)),
        "truncated table": (["--model", truncated], ("truncated.npz",)),
        "layout mismatch": (
            ["--model", table_model, "--config", wrong_angles],
            ("sensor_angles_deg",),
        ),
        "bad config field": (
            ["--model", table_model, "--config", bad_field],
            ("motors.left.trim",),
        ),
        "telemetry folder missing": (
            ["--model", table_model, "--telemetry", tmp / "no" / "t.jsonl"],
            ("t.jsonl",),
        ),
        "summary folder missing": (
            ["--model", table_model, "--summary", tmp / "no" / "s.json"],
            ("--summary",),
        ),
    }


def test_bad_model_or_config_exits_2_before_a_single_byte_is_sent(table_model, tmp_path):
    device = PtyDevice()
    try:
        for name, (args, needles) in _bad_input_cases(tmp_path, table_model).items():
            out = run_cli(*args, "--link", f"serial:{device.path}")
            _assert_refused(out, *needles)
            ready, _, _ = select.select([device.master], [], [], 0)
            assert not ready, f"{name}: the runtime wrote to the port"
    finally:
        device.close()


@pytest.mark.parametrize(
    ("url", "needles"),
    [
        ("serial", ("link URL",)),
        ("usb:/dev/ttyUSB0", ("unknown link kind",)),
        ("serial:/dev/ttyUSB0?baud=fast", ("baud",)),
        ("serial:/dev/echodrive-no-such-port", ("does not exist",)),
    ],
)
def test_bad_link_exits_2_with_what_to_do(url, needles, table_model):
    _assert_refused(run_cli("--model", table_model, "--link", url), *needles)


def test_busy_port_exits_2(table_model):
    import serial

    device = PtyDevice()
    holder = serial.Serial(device.path, exclusive=True)
    try:
        _assert_refused(run_cli("--model", table_model, "--link", f"serial:{device.path}"), "busy")
    finally:
        holder.close()
        device.close()


def test_permission_denied_says_add_the_user_to_dialout(table_model, monkeypatch, capsys):
    """Root (CI) opens any port, so the kernel's EACCES is injected where pyserial raises it."""
    import serial

    from echodrive.cli import main

    def denied(port, **kwargs):
        raise serial.SerialException(
            errno.EACCES, f"could not open port {port}: [Errno 13] Permission denied"
        )

    monkeypatch.setattr(serial, "serial_for_url", denied)
    assert main(["run", "--model", str(table_model), "--link", "serial:/dev/ttyUSB0"]) == 2
    err = capsys.readouterr().err
    assert "dialout" in err and "usermod" in err


def test_crash_in_the_cli_sends_stop_writes_the_summary_and_exits_1(tmp_path, monkeypatch):
    import echodrive.deploy.policy
    import echodrive.firmware_bridge.link
    from echodrive.cli import main

    policy = FakePolicy()
    policy.crash_after = 3
    port = FakePort([frame(i) for i in range(1, 10)])
    monkeypatch.setattr(echodrive.deploy.policy, "load_policy", lambda *a, **k: policy)
    monkeypatch.setattr(echodrive.firmware_bridge.link, "open_link", port)
    summ = tmp_path / "s.json"
    code = main(["run", "--model", "m", "--link", "can:virtual:x", "--summary", str(summ)])
    assert code == 1
    assert port.commands()[-1].action == Action.STOP
    s = json.loads(summ.read_text())
    assert s["stop_reason"] == "error" and "blew up" in s["error"]
