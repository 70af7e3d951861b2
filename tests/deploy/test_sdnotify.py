"""systemd's notify protocol: READY once the link is up, watchdog pings that stop with the loop.

The tests bind their own ``$NOTIFY_SOCKET`` (an abstract AF_UNIX datagram
socket) and read what ``echodrive run`` tells it: start timeout extensions
while the port is not there yet, READY when it is, WATCHDOG pings while the
loop turns, none while the process is frozen (SIGSTOP) or the loop itself is
stuck, and STOPPING at the end. systemd itself is not PID 1 here: that the
unit makes systemd act on missing pings is checked in test_systemd_unit.py.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from run_process import NotifySocket, PtyDevice, runtime_process
from runtime_fakes import FAST_CAR, FakePolicy, FakePort, frame

from echodrive.deploy.runtime import ControlLoop, RunLimits
from echodrive.deploy.sdnotify import ServiceNotifier
from echodrive.layout import Action
from echodrive.testing.cli import cli_env

WATCHDOG_S = 0.4  # [s] the WATCHDOG_USEC the tests give: a ping every 0.2 s


@pytest.fixture
def notify_socket():
    sock = NotifySocket()
    yield sock
    sock.close()


def test_the_environment_says_where_to_notify_and_whose_watchdog_it_is():
    pid = 4242
    path = ServiceNotifier.from_environment({"NOTIFY_SOCKET": "/run/systemd/notify"}, pid)
    assert path is not None and path.watchdog_s is None
    abstract = ServiceNotifier.from_environment(
        {"NOTIFY_SOCKET": "@sd", "WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "4242"}, pid
    )
    assert abstract is not None and abstract.watchdog_s == 3.0 and abstract.ping_s == 1.5
    other = ServiceNotifier.from_environment(
        {"NOTIFY_SOCKET": "@sd", "WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "1"}, pid
    )
    assert other is not None and other.watchdog_s is None  # a parent's watchdog, not ours
    for env in ({}, {"NOTIFY_SOCKET": ""}, {"NOTIFY_SOCKET": "relative/path"}):
        assert ServiceNotifier.from_environment(env, pid) is None
    for n in (path, abstract, other):
        n.close()


def test_a_vanished_notify_socket_is_said_once_and_never_stops_the_loop(caplog):
    notifier = ServiceNotifier("\0echodrive-test-nobody-listens", 0.1)
    with caplog.at_level("WARNING"):
        for _ in range(3):
            notifier.alive(True, "serial:/dev/null")
            assert notifier.send(WATCHDOG=1) is False
    assert len([r for r in caplog.records if "cannot notify systemd" in r.getMessage()]) == 1
    notifier.close()


def _pings_while_frozen(proc: subprocess.Popen, sock: NotifySocket, frozen_s: float) -> list:
    """SIGSTOP the runtime for ``frozen_s``; the WATCHDOG pings sent meanwhile."""
    proc.send_signal(signal.SIGSTOP)
    time.sleep(0.1)  # a datagram already on its way may still land
    frozen_at = time.monotonic()
    time.sleep(frozen_s)
    during = sock.times("WATCHDOG", since=frozen_at)
    proc.send_signal(signal.SIGCONT)
    return during


def test_ready_once_the_late_port_is_up_pings_stop_while_frozen_and_stopping_at_exit(
    synthetic_table, tmp_path, notify_socket
):
    late = tmp_path / "ttyLATE0"
    cmd = [sys.executable, "-m", "echodrive", "run", "--wait-for-link", "--model",
           str(synthetic_table), "--link", f"serial:{late}"]  # fmt: skip
    env = cli_env(
        {"NOTIFY_SOCKET": notify_socket.name, "WATCHDOG_USEC": str(int(WATCHDOG_S * 1e6))}
    )
    env.pop("WATCHDOG_PID", None)
    with PtyDevice() as device, runtime_process(cmd, tmp_path / "run.log", env) as proc:
        extend = notify_socket.wait_for("EXTEND_TIMEOUT_USEC")
        assert extend["EXTEND_TIMEOUT_USEC"] == str(int(WATCHDOG_S * 1e6))
        time.sleep(0.6)
        assert notify_socket.times("READY") == []  # not ready while the port is missing
        assert any("waiting for the link" in m.get("STATUS", "") for _, m in notify_socket.messages)
        os.symlink(device.path, late)
        device.drive(5)
        ready = notify_socket.wait_for("READY")
        assert ready["READY"] == "1" and ready["STATUS"].startswith("driving on serial:")
        time.sleep(1.0)  # pings while the loop turns (frames or none: the watchdog STOPs)
        pings = notify_socket.times("WATCHDOG", since=notify_socket.times("READY")[0])
        assert len(pings) >= 3
        assert max(b - a for a, b in itertools.pairwise(pings)) < WATCHDOG_S
        assert _pings_while_frozen(proc, notify_socket, 1.0) == []  # systemd would kill it
        thawed = time.monotonic()
        time.sleep(0.8)
        assert notify_socket.times("WATCHDOG", since=thawed)  # alive again
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=10)
        device.read(0.2)
    assert code == 0, (tmp_path / "run.log").read_text()
    assert notify_socket.wait_for("STOPPING")["STATUS"] == "stopping: requested"
    assert device.commands[-1].action == Action.STOP


class StuckPolicy(FakePolicy):
    """A policy whose ``act`` hangs (a deadlock, a wedged library) until released."""

    def __init__(self, stuck_after: int) -> None:
        super().__init__()
        self.stuck_after = stuck_after
        self.stuck = threading.Event()
        self.release = threading.Event()

    def act(self, ranges):
        if len(self.seen) == self.stuck_after:
            self.stuck.set()
            self.release.wait(30)
        return super().act(ranges)


def test_pings_stop_while_the_control_loop_is_stuck_though_the_process_lives(notify_socket):
    notifier = ServiceNotifier("\0" + notify_socket.name[1:], WATCHDOG_S)
    policy = StuckPolicy(stuck_after=5)
    port = FakePort([frame(i) for i in range(1, 400)])
    loop = ControlLoop(
        policy, "fake:", FAST_CAR, port, liveness=lambda up: notifier.alive(up, "fake:")
    )
    stop = threading.Event()
    loop.open()
    runner = threading.Thread(target=loop.run, args=(stop, RunLimits(duration_s=30)), daemon=True)
    runner.start()
    try:
        assert policy.stuck.wait(10)
        stuck_at = time.monotonic() + 0.05
        time.sleep(1.0)
        assert notify_socket.times("WATCHDOG", since=stuck_at) == []
        assert runner.is_alive()
        policy.release.set()
        released = time.monotonic()
        time.sleep(0.6)
        assert notify_socket.times("WATCHDOG", since=released)
    finally:
        policy.release.set()
        stop.set()
        runner.join(10)
        with contextlib.suppress(Exception):
            loop.close()
        notifier.close()
    assert notify_socket.times("READY")
