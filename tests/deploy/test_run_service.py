"""``echodrive run`` as the service runs it: waiting for its link, and the car-side bad input.

Each test runs the real CLI: a serial port that appears a second after the
start, a SocketCAN interface that never does, a model the service's sandbox
hides, a file that is no model, a port the device cgroup refuses, a port
where another device talks, a telemetry file logrotate moved away, and the
summary's header line.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import random
import re
import signal
import sys
import threading
import time

from run_process import PROC_TIMEOUT_S, PtyDevice, assert_refused, runtime_process

from echodrive.deploy.telemetry import TelemetryWriter, read_telemetry
from echodrive.layout import Action
from echodrive.testing.cli import run_cli


def test_a_serial_port_that_appears_later_is_waited_for_and_driven(synthetic_table, tmp_path):
    late = tmp_path / "ttyLATE0"
    summ = tmp_path / "s.json"
    cmd = [sys.executable, "-m", "echodrive", "run", "--wait-for-link", "--model",
           str(synthetic_table), "--link", f"serial:{late}", "--max-steps", "5",
           "--summary", str(summ), "--duration", "60"]  # fmt: skip
    log_path = tmp_path / "run.log"
    with PtyDevice() as device, runtime_process(cmd, log_path) as proc:
        deadline = time.monotonic() + PROC_TIMEOUT_S
        while "link not there yet" not in log_path.read_text():  # the board powers up late
            assert proc.poll() is None and time.monotonic() < deadline, log_path.read_text()
            time.sleep(0.05)
        time.sleep(0.5)  # a few attempts in vain
        os.symlink(device.path, late)
        device.drive(5, timeout_s=PROC_TIMEOUT_S)
        code = proc.wait(timeout=PROC_TIMEOUT_S)
    log = log_path.read_text()
    assert code == 0, log
    assert "link not there yet" in log and "does not exist" in log
    s = json.loads(summ.read_text())
    assert s["stop_reason"] == "max_steps" and s["cycles"] == 5
    (wait,) = s["reconnects"]
    assert wait["reason"].startswith("at start:")
    # The clock starts after the interpreter and model load, well inside the 1 s.
    assert wait["attempts"] >= 3 and wait["duration_s"] >= 0.2
    assert device.commands[-1].action == Action.STOP


def test_while_can0_is_missing_the_run_waits_or_says_what_is_wrong(synthetic_table, tmp_path):
    link = "can:socketcan:edcan9"  # an interface this machine does not have
    summ = tmp_path / "s.json"
    out = run_cli("run", "--model", synthetic_table, "--link", link, timeout=PROC_TIMEOUT_S)
    assert_refused(out, "no network interface edcan9", "mcp2515")
    waited = run_cli("run", "--model", synthetic_table, "--link", link, "--wait-for-link",
                     "--duration", "1.5", "--summary", summ, timeout=PROC_TIMEOUT_S)  # fmt: skip
    assert waited.returncode == 0, waited.stderr
    assert "link not there yet" in waited.stderr
    s = json.loads(summ.read_text())
    assert s["stop_reason"] == "duration" and s["cycles"] == 0
    (wait,) = s["reconnects"]
    assert wait["attempts"] >= 3 and wait["duration_s"] is None


def test_a_model_hidden_by_the_service_sandbox_is_named_as_such(
    synthetic_table, monkeypatch, capsys
):
    import echodrive.deploy.cli
    from echodrive.cli import main

    monkeypatch.setattr(echodrive.deploy.cli, "service_unit", lambda: "echodrive.service")
    for hidden in ("/home/nobody/policy.onnx", "/tmp/echodrive-none/policy.onnx"):
        assert main(["run", "--model", hidden, "--link", "serial:/dev/null"]) == 2
        err = capsys.readouterr().err
        assert hidden in err and "hidden from echodrive.service" in err
        assert "/opt/echodrive/models" in err
    args = ["run", "--model", str(synthetic_table), "--config", "/root/car.toml"]
    assert main([*args, "--link", "serial:/dev/null"]) == 2
    assert "--config /root/car.toml: not found" in capsys.readouterr().err
    monkeypatch.setattr(echodrive.deploy.cli, "service_unit", lambda: None)  # by hand
    assert main(["run", "--model", "/home/nobody/policy.onnx", "--link", "serial:/dev/null"]) == 2
    err = capsys.readouterr().err
    assert "/home/nobody/policy.onnx" in err and "hidden" not in err


def test_the_service_is_recognised_by_its_cgroup_not_by_the_environment_alone(
    tmp_path, monkeypatch
):
    from echodrive.deploy.cli import service_unit

    cgroup = tmp_path / "cgroup"
    cgroup.write_text("0::/system.slice/echodrive.service\n")
    monkeypatch.delenv("INVOCATION_ID", raising=False)
    assert service_unit(cgroup) is None
    monkeypatch.setenv("INVOCATION_ID", "0123456789abcdef")
    assert service_unit(cgroup) == "echodrive.service"
    cgroup.write_text("0::/user.slice/user-1000.slice/user@1000.service/app.slice/term.scope\n")
    assert service_unit(cgroup) is None  # a shell in a desktop terminal


def test_a_file_that_is_no_model_says_what_run_expects(tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("remember to charge the battery\n")
    out = run_cli("run", "--model", notes, "--link", "serial:/dev/null")
    assert_refused(out, "notes.txt", "policy.onnx", "qtable.npz")


def test_eperm_on_a_port_is_reported_as_the_device_cgroup(
    synthetic_table, tmp_path, monkeypatch, capsys
):
    """Root (CI) opens any port, so the kernel's EPERM is injected where pyserial raises it."""
    import serial

    from echodrive.cli import main

    port = tmp_path / "ttyS9"
    port.write_bytes(b"")

    def refused(name, **kwargs):
        raise serial.SerialException(errno.EPERM, f"could not open port {name}: [Errno 1]")

    monkeypatch.setattr(serial, "serial_for_url", refused)
    assert main(["run", "--model", str(synthetic_table), "--link", f"serial:{port}"]) == 2
    err = capsys.readouterr().err
    assert "device cgroup" in err and "DeviceAllow=" in err and "usermod" not in err


def test_summary_names_the_car_and_its_config_once(tmp_path, capsys):
    from echodrive.cli import main

    path = tmp_path / "t.jsonl"
    header = {"model": "policy.onnx", "link": "serial:/dev/ttyUSB0", "car": "car",
              "car_config": None}  # fmt: skip
    with TelemetryWriter(path, header) as tel:
        tel.write_cycle(0.0, 0, 0, [1000] * 7, Action.FORWARD, None, 10.0)
    with TelemetryWriter(path, {**header, "car": "red", "car_config": "/etc/echodrive/car.toml"}):
        pass
    assert main(["telemetry", "summarize", str(path)]) == 0
    out = capsys.readouterr().out
    assert "car 'car' (built-in config)" in out
    assert "car 'red' from /etc/echodrive/car.toml" in out
    assert "car car" not in out
    with contextlib.suppress(FileNotFoundError):
        path.unlink()


def test_bytes_that_are_no_frame_are_reported_as_a_wrong_port_or_baud(synthetic_table, tmp_path):
    """Another device on the port: bytes arrive, none decodes; the status line says so."""
    device = PtyDevice()
    car = tmp_path / "car.toml"
    car.write_text("[runtime]\nstatus_period_s = 0.5\n")
    stop = threading.Event()

    def chatter() -> None:  # an NMEA-like talker, with the odd zero byte a COBS decoder splits at
        rng = random.Random(5)
        while not stop.wait(0.01):
            with contextlib.suppress(OSError):
                os.write(device.master, bytes(rng.choice(b"$GPGGA,0123.\0\r\n") for _ in range(64)))
            device.read(0)  # keep the pty's other direction drained

    talker = threading.Thread(target=chatter, daemon=True)
    talker.start()
    try:
        out = run_cli("run", "--model", synthetic_table, "--config", car, "--link",
                      f"serial:{device.path}?baud=9600", "--duration", "2.5",
                      timeout=PROC_TIMEOUT_S)  # fmt: skip
    finally:
        stop.set()
        talker.join()
        device.close()
    assert out.returncode == 0, out.stderr
    noise = [line for line in out.stderr.splitlines() if "no valid frame in" in line]
    assert noise, out.stderr
    assert "WARNING" in noise[0] and "9600 baud" in noise[0]
    assert re.search(r"[1-9]\d* bytes discarded", noise[0]), noise[0]
    assert "no valid sensor frame yet" not in out.stderr


def test_sigusr1_after_logrotate_moved_the_file_writes_on_in_a_new_one(synthetic_table, tmp_path):
    tel, summ = tmp_path / "telemetry.jsonl", tmp_path / "s.json"
    with PtyDevice() as device:
        cmd = [sys.executable, "-m", "echodrive", "run", "--model", synthetic_table,
               "--link", f"serial:{device.path}", "--telemetry", tel, "--summary", summ]  # fmt: skip
        with runtime_process(cmd, tmp_path / "run.log") as proc:
            device.drive(10)
            tel.rename(tmp_path / "telemetry.jsonl.1")  # what logrotate does without copytruncate
            proc.send_signal(signal.SIGUSR1)  # ... and its postrotate: systemctl kill -s USR1
            device.drive(10)
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=PROC_TIMEOUT_S)
    log = (tmp_path / "run.log").read_text()
    assert code == 0, log
    assert "was moved away; writing on in a new file there" in log
    (old,) = read_telemetry(tmp_path / "telemetry.jsonl.1").runs
    (new,) = read_telemetry(tel).runs
    assert old.header["model"] == new.header["model"] and new.header["part"] == 2
    assert new.events[-1]["kind"] == "end"
    assert len(old.t_s) >= 9 and len(new.t_s) >= 1  # the 10th record may follow the move
    assert len(old.t_s) + len(new.t_s) == json.loads(summ.read_text())["cycles"]
