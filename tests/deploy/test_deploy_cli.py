"""``echodrive run`` as a process: whole runs against real links, signals, bad input.

Runs go against the device emulator over a pty (serial and slcan CAN) and
in-process over ``can:virtual``, against a minimal in-test device on a pty
(signals, a car without the training stack), and with every kind of bad input.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import select
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from run_process import PtyDevice, assert_refused, runtime_process
from runtime_fakes import FakePolicy, FakePort, frame

from echodrive.deploy.carconfig import CarConfig
from echodrive.deploy.policy import load_policy
from echodrive.deploy.runtime import ControlLoop, RunLimits, StopReason
from echodrive.deploy.telemetry import read_telemetry
from echodrive.errors import EchodriveError
from echodrive.firmware_bridge.device.announce import link_url
from echodrive.firmware_bridge.device.process import (
    STARTUP_TIMEOUT_S,
    read_announcement,
    stop_process,
)
from echodrive.layout import Action
from echodrive.testing.cli import cli_env, run_cli

PROC_TIMEOUT_S = 90.0  # [s] generous: two shared CPU cores, numba may compile
RUN_BOUND_S = 45.0  # [s] --duration of runs against the emulator, so a stall cannot hang


def echodrive(*args) -> list[str]:
    """The command line of ``echodrive ARGS`` for a child process we drive ourselves."""
    return [sys.executable, "-m", "echodrive", *map(str, args)]


@contextlib.contextmanager
def emulator(tmp_path: Path, *args: str):
    """``echodrive emulate`` in lockstep; yields (link URL, summary path); always stopped.

    Its log goes to a file: an unread stderr pipe fills up and stalls the emulator.
    """
    summary, log_path = tmp_path / "emulator.json", tmp_path / "emulator.log"
    cmd = echodrive("emulate", "--mode", "lockstep", "--summary", summary, *args)
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=log_file, env=cli_env(), text=True
        )
    try:
        try:
            line = read_announcement(proc, STARTUP_TIMEOUT_S)
        except EchodriveError as exc:
            raise AssertionError(f"{exc}\n{log_path.read_text()[-3000:]}") from None
        yield link_url(line), summary
    finally:
        stop_process(proc)
        proc.stdout.close()


def run_against_emulator(tmp_path: Path, *args) -> subprocess.CompletedProcess:
    """``echodrive run`` bounded by ``--duration`` (a stalled device fails, not hangs)."""
    out = run_cli("run", *args, "--duration", RUN_BOUND_S, timeout=PROC_TIMEOUT_S)
    log_path = tmp_path / "emulator.log"
    emulator_log = log_path.read_text()[-3000:] if log_path.exists() else ""
    assert out.returncode == 0, f"{out.stderr}\n--- emulator log ---\n{emulator_log}"
    return out


@pytest.mark.parametrize(
    ("link_kind", "model"), [("serial", "synthetic_onnx"), ("can", "synthetic_table")]
)
def test_normal_run_against_the_emulator_on_a_pty(link_kind, model, request, tmp_path):
    model_path = request.getfixturevalue(model)
    tel, summ = tmp_path / "t.jsonl", tmp_path / "s.json"
    with emulator(tmp_path, "--link-kind", link_kind, "--seed", "3") as (url, emu_summary):
        run_against_emulator(tmp_path, "--model", model_path, "--link", url,
                             "--max-steps", 300, "--telemetry", tel, "--summary", summ)  # fmt: skip
    s = json.loads(summ.read_text())
    assert (s["stop_reason"], s["cycles"], s["frames_faulted"]) == ("max_steps", 300, 0)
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
    # Each answer steps the world; a STOP out of turn (the shutdown's) is obeyed but steps nothing.
    assert emu["world_steps"] >= 300 - emu["stale_commands"]
    assert emu["world_steps"] <= emu["commands_applied"] <= emu["world_steps"] + s["stops_sent"]
    run = read_telemetry(tel).runs[0]
    assert len(run.t_s) == 300
    policy = load_policy(model_path)
    assert run.actions.tolist() == policy.act_batch(run.ranges_m).tolist()
    np.testing.assert_allclose(run.q_values, policy.q_values_batch(run.ranges_m), rtol=1e-6)
    # ... and the CLI summarises and plots what was recorded.
    png = tmp_path / "t.png"
    text = run_cli("telemetry", "summarize", tel, "--plot", png, timeout=PROC_TIMEOUT_S)
    assert text.returncode == 0, text.stderr
    assert "cycles           300" in text.stdout
    assert png.read_bytes()[:4] == b"\x89PNG"
    js = run_cli("telemetry", "summarize", tel, "--json", timeout=PROC_TIMEOUT_S)
    (summary,) = json.loads(js.stdout)
    assert summary["cycles"] == 300 and summary["end"]["stop_reason"] == "max_steps"


def test_normal_run_over_can_virtual_in_process(synthetic_table):
    from echodrive.firmware_bridge.device.config import EmulatorConfig
    from echodrive.firmware_bridge.device.emulator import DeviceEmulator
    from echodrive.firmware_bridge.host import open_link
    from echodrive.firmware_bridge.wire import LinkKind

    channel = f"runtime-{os.getpid()}"
    emu = DeviceEmulator(EmulatorConfig(link_kind=LinkKind.CAN_VIRTUAL, port=channel, seed=1))
    emu.start()
    try:
        loop = ControlLoop(
            load_policy(synthetic_table), f"can:virtual:{channel}", CarConfig(), open_link
        )
        with loop:
            assert loop.run(threading.Event(), RunLimits(max_steps=200)) is StopReason.MAX_STEPS
    finally:
        emu_summary = emu.stop()
    # The STOP that arms the device, 200 steps, then the STOP on exit, which the
    # device applies whatever its sequence number
    assert emu_summary["frames"]["commands_applied"] == 202
    # (Watchdog trips are not asserted: on a loaded box the two threads share one GIL.)
    assert loop.stats.frames_faulted == 0 and loop.stats.frames_lost == 0


def test_watchdog_stops_the_car_while_the_emulator_stalls(synthetic_table, tmp_path):
    tel, summ = tmp_path / "t.jsonl", tmp_path / "s.json"
    with emulator(tmp_path, "--faults", "stall=50f:0.6") as (url, _):
        out = run_against_emulator(tmp_path, "--model", synthetic_table, "--link", url,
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
def test_reconnects_within_a_second_after_the_port_returns(link_kind, synthetic_table, tmp_path):
    summ = tmp_path / "s.json"
    down_s = 0.5
    faults = f"disconnect_at=60f:{down_s}"
    with emulator(tmp_path, "--link-kind", link_kind, "--faults", faults) as (url, _):
        out = run_against_emulator(
            tmp_path,
            "--model",
            synthetic_table,
            "--link",
            url,
            "--max-steps",
            200,
            "--summary",
            summ,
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


@pytest.mark.parametrize(
    "signum", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT, signal.SIGPIPE]
)
def test_signal_sends_stop_flushes_telemetry_and_exits_0(signum, synthetic_table, tmp_path):
    """SIGHUP is an SSH session that dropped, SIGQUIT Ctrl-\\, SIGPIPE a reader gone."""
    tel, summ = tmp_path / "t.jsonl", tmp_path / "s.json"
    with PtyDevice() as device:
        cmd = echodrive("run", "--model", synthetic_table, "--link", f"serial:{device.path}",
                        "--telemetry", tel, "--summary", summ)  # fmt: skip
        with runtime_process(cmd, tmp_path / "run.log") as proc:
            device.drive(20)
            proc.send_signal(signum)
            code = proc.wait(timeout=10)
            device.read(0.2)
    assert code == 0
    last = device.commands[-1]
    assert last.action == Action.STOP and (last.left_permille, last.right_permille) == (0, 0)
    s = json.loads(summ.read_text())
    answered = [(int(c.action), c.answers_seq) for c in device.commands]
    assert s["stop_reason"] == "requested" and s["cycles"] >= 20, (s, answered)
    assert s["stop_signal"] == signal.Signals(signum).name
    run = read_telemetry(tel).runs[0]
    assert len(run.t_s) == s["cycles"]
    assert run.events[-1]["kind"] == "end"


def test_car_without_the_training_stack_runs(synthetic_table, tmp_path):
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
    log_path = tmp_path / "run.log"
    with PtyDevice() as device:
        cmd = [sys.executable, "-c", code, "run", "--model", str(synthetic_table),
               "--link", f"serial:{device.path}", "--max-steps", "5"]  # fmt: skip
        with runtime_process(cmd, log_path) as proc:
            with contextlib.suppress(AssertionError):  # if it fails, exit code and log say why
                device.drive(5, timeout_s=30)
            code_ = proc.wait(timeout=30)
    assert code_ == 0, log_path.read_text()
    assert device.commands[-1].action == Action.STOP


# -- bad input -------------------------------------------------------------------------


def _bad_input_cases(tmp: Path, synthetic_table: Path) -> dict[str, tuple[list, tuple[str, ...]]]:
    corrupt = tmp / "corrupt.onnx"
    corrupt.write_bytes(b"\x08\x07garbage" * 10)
    truncated = tmp / "truncated.npz"
    truncated.write_bytes(synthetic_table.read_bytes()[:200])
    wrong_angles = tmp / "angles.toml"
    wrong_angles.write_text("[sensors]\nangles_deg = [-90, -60, -30, 0, 30, 60, 90]\n")
    bad_field = tmp / "bad.toml"
    bad_field.write_text("[motors.left]\ntrim = 7\n")
    return {
        "missing model": (["--model", tmp / "none.onnx"], ("none.onnx",)),
        "corrupt model": (["--model", corrupt], ("corrupt.onnx",)),
        "truncated table": (["--model", truncated], ("truncated.npz",)),
        "layout mismatch": (
            ["--model", synthetic_table, "--config", wrong_angles],
            ("sensor_angles_deg",),
        ),
        "bad config field": (
            ["--model", synthetic_table, "--config", bad_field],
            ("motors.left.trim",),
        ),
        "telemetry folder missing": (
            ["--model", synthetic_table, "--telemetry", tmp / "no" / "t.jsonl"],
            ("t.jsonl",),
        ),
        "summary folder missing": (
            ["--model", synthetic_table, "--summary", tmp / "no" / "s.json"],
            ("--summary",),
        ),
    }


def test_bad_model_or_config_exits_2_before_a_single_byte_is_sent(synthetic_table, tmp_path):
    device = PtyDevice()
    try:
        for name, (args, needles) in _bad_input_cases(tmp_path, synthetic_table).items():
            out = run_cli("run", *args, "--link", f"serial:{device.path}", timeout=PROC_TIMEOUT_S)
            assert_refused(out, *needles)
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
def test_bad_link_exits_2_with_what_to_do(url, needles, synthetic_table):
    out = run_cli("run", "--model", synthetic_table, "--link", url, timeout=PROC_TIMEOUT_S)
    assert_refused(out, *needles)


def test_busy_port_exits_2(synthetic_table):
    import serial

    device = PtyDevice()
    holder = serial.Serial(device.path, exclusive=True)
    try:
        link = f"serial:{device.path}"
        out = run_cli("run", "--model", synthetic_table, "--link", link, timeout=PROC_TIMEOUT_S)
        assert_refused(out, "busy")
    finally:
        holder.close()
        device.close()


def test_permission_denied_says_add_the_user_to_dialout(synthetic_table, monkeypatch, capsys):
    """Root (CI) opens any port, so the kernel's EACCES is injected where pyserial raises it."""
    import serial

    from echodrive.cli import main

    def denied(port, **kwargs):
        raise serial.SerialException(
            errno.EACCES, f"could not open port {port}: [Errno 13] Permission denied"
        )

    monkeypatch.setattr(serial, "serial_for_url", denied)
    assert main(["run", "--model", str(synthetic_table), "--link", "serial:/dev/ttyUSB0"]) == 2
    err = capsys.readouterr().err
    assert "dialout" in err and "usermod" in err


def test_crash_in_the_cli_sends_stop_writes_the_summary_and_exits_1(tmp_path, monkeypatch):
    import echodrive.deploy.linkcheck
    import echodrive.deploy.policy
    from echodrive.cli import main

    policy = FakePolicy()
    policy.crash_after = 3
    port = FakePort([frame(i) for i in range(1, 10)])
    monkeypatch.setattr(echodrive.deploy.policy, "load_policy", lambda *a, **k: policy)
    monkeypatch.setattr(echodrive.deploy.linkcheck, "open_car_link", port)
    summ = tmp_path / "s.json"
    code = main(["run", "--model", "m", "--link", "can:virtual:x", "--summary", str(summ)])
    assert code == 1
    assert port.commands()[-1].action == Action.STOP
    s = json.loads(summ.read_text())
    assert s["stop_reason"] == "error" and "blew up" in s["error"]


def test_a_model_exported_without_recovery_settings_drives_without_them(
    synthetic_q_table, tmp_path
):
    """A model from before the recovery manoeuvres drives as it did: no manoeuvre, whatever
    --recovery says; a model that brings its settings drives with them unless turned off."""
    import argparse

    from synthetic_models import synthetic_metadata, write_synthetic_table

    from echodrive.deploy.cli import _recovery
    from echodrive.deploy.model_format import NPZ_FILE
    from echodrive.deploy.recovery_config import RECOVERY_KEY, RecoveryConfig

    car = CarConfig()
    (tmp_path / "old").mkdir()
    (tmp_path / "new").mkdir()
    old = load_policy(write_synthetic_table(tmp_path / "old" / NPZ_FILE, synthetic_q_table))
    brought = RecoveryConfig(radius_m=0.2, period_s=0.1, spin_rate_radps=1.2,
                             reverse_speed_mps=0.5, idle_s=6.0)  # fmt: skip
    meta = synthetic_metadata(**{RECOVERY_KEY: brought.to_json()})
    new = load_policy(write_synthetic_table(tmp_path / "new" / NPZ_FILE, synthetic_q_table, meta))
    try:
        assert old.recovery is None and new.recovery == brought
        for flag in ("on", None):
            args = argparse.Namespace(recovery=flag, model=tmp_path / "old")
            assert _recovery(args, car, old) is None
            assert _recovery(argparse.Namespace(recovery=flag, model="new"), car, new) == brought
        assert _recovery(argparse.Namespace(recovery="off", model="new"), car, new) is None
    finally:
        old.close()
        new.close()
