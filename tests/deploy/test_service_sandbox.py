"""The runtime drives inside the service's system-call and socket filters.

systemd is not PID 1 here, so the unit cannot be started; its seccomp part
can be. seccomp_launcher.py loads the unit's ``SystemCallFilter=``,
``SystemCallErrorNumber=`` and ``RestrictAddressFamilies=`` as systemd
would (libseccomp, the groups as this systemd defines them) and execs
``echodrive run`` under them: the ONNX model loads, a serial port opens and
is driven, telemetry and the summary are written, the notify socket
(AF_UNIX) hears READY, and SIGTERM still stops the motors. A socket of a
family the unit does not list is refused in the same filter, so the test
sees the filter at work. SocketCAN itself needs a can0 (no vcan module in
this container): its family, AF_CAN, is what the filter must let through.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from run_process import PROC_TIMEOUT_S, NotifySocket, PtyDevice, runtime_process

import echodrive.deploy
from echodrive.deploy.telemetry import read_telemetry
from echodrive.layout import Action
from echodrive.testing.cli import cli_env

UNIT = Path(echodrive.deploy.__file__).parent / "systemd" / "echodrive.service"
LAUNCHER = Path(__file__).with_name("seccomp_launcher.py")
SYSTEM_PYTHON = "/usr/bin/python3"


def _has_seccomp() -> bool:
    if not Path(SYSTEM_PYTHON).exists() or shutil.which("systemd-analyze") is None:
        return False
    probe = [SYSTEM_PYTHON, "-c", "import seccomp"]
    return subprocess.run(probe, capture_output=True, check=False).returncode == 0


pytestmark = pytest.mark.skipif(
    not _has_seccomp(),
    reason="needs systemd-analyze and Debian's python3-seccomp (bash .ci/system-packages.sh)",
)


def confined(*cmd: str | Path) -> list[str]:
    return [SYSTEM_PYTHON, str(LAUNCHER), str(UNIT), "--", *map(str, cmd)]


def test_the_filter_refuses_what_the_unit_does_not_allow():
    ip = "import socket; socket.socket(socket.AF_INET, socket.SOCK_DGRAM)"
    unix = "import socket; socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM); print('ok')"
    nice = "import os; os.setpriority(os.PRIO_PROCESS, 0, 5)"  # @resources is taken away
    for code, allowed in ((ip, False), (nice, False), (unix, True)):
        done = subprocess.run(confined(sys.executable, "-c", code), capture_output=True,
                              text=True, timeout=60, check=False)  # fmt: skip
        assert (done.returncode == 0) is allowed, (code, done.stderr)
        if not allowed:
            assert "Operation not permitted" in done.stderr, done.stderr


def test_the_runtime_drives_and_stops_inside_the_units_filters(synthetic_onnx, tmp_path):
    tel, summ = tmp_path / "t.jsonl", tmp_path / "s.json"
    notify = NotifySocket()
    env = cli_env({"NOTIFY_SOCKET": notify.name, "WATCHDOG_USEC": "2000000"})
    try:
        with PtyDevice() as device:
            cmd = confined(sys.executable, "-m", "echodrive", "run", "--model", synthetic_onnx,
                           "--link", f"serial:{device.path}", "--telemetry", tel,
                           "--summary", summ)  # fmt: skip
            with runtime_process(cmd, tmp_path / "run.log", env) as proc:
                device.drive(30)
                assert notify.wait_for("READY")["READY"] == "1"
                proc.send_signal(signal.SIGTERM)
                code = proc.wait(timeout=PROC_TIMEOUT_S)
                device.read(0.2)
    finally:
        notify.close()
    assert code == 0, (tmp_path / "run.log").read_text()
    assert device.commands[-1].action == Action.STOP
    s = json.loads(summ.read_text())
    assert s["cycles"] >= 30 and s["stop_signal"] == "SIGTERM"
    assert len(read_telemetry(tel).runs[0].t_s) == s["cycles"]
    assert notify.times("WATCHDOG")
