"""Helpers of the tests that run ``echodrive run`` as a process.

:class:`PtyDevice` is the smallest honest device: sensor frames out, motor
commands in, over a pty; :class:`StreamingDevice` offers frames by itself and
times the commands. :func:`runtime_process` starts the runtime and
never leaves it running; :class:`NotifySocket` stands in for systemd's
notify socket; :func:`assert_refused` checks a bad-input exit.
"""

from __future__ import annotations

import contextlib
import os
import re
import select
import socket
import subprocess
import sys
import threading
import time
import tty
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

from runtime_fakes import frame

from echodrive.firmware_bridge.codec.serial_codec import encode
from echodrive.firmware_bridge.codec.serial_decoder import FrameDecoder
from echodrive.firmware_bridge.messages import MotorCommand
from echodrive.testing.cli import cli_env

PROC_TIMEOUT_S = 90.0  # [s] generous: two shared CPU cores


@contextlib.contextmanager
def runtime_process(
    cmd: Sequence[str | Path], log_path: Path, env: Mapping[str, str] | None = None
) -> Iterator[subprocess.Popen]:
    """``cmd`` (an ``echodrive run``) as a child, stderr to ``log_path``; killed if still running."""
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen(
            [str(c) for c in cmd], stdout=subprocess.DEVNULL, stderr=log_file, env=env or cli_env()
        )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def assert_refused(out: subprocess.CompletedProcess, *needles: str) -> str:
    """Exit 2, no traceback, one ``echodrive: error:`` line holding every needle; the line."""
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    line = out.stderr.strip().splitlines()[-1]
    assert line.startswith("echodrive: error: ")
    for needle in needles:
        assert needle in line, line
    return line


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

    def __enter__(self) -> PtyDevice:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def front_mm(seq: int) -> int:
    return 300 + (seq * 37) % 3000


FRAME_PERIOD_S = 0.05  # [s] StreamingDevice's frame period


class StreamingDevice(PtyDevice):
    """Sends a frame every FRAME_PERIOD_S and keeps (time, command) of everything it gets."""

    def __init__(self) -> None:
        super().__init__()
        self.timed: list[tuple[float, MotorCommand]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        while not self._stop.is_set():
            os.write(self.master, encode(frame(seq, near_mm=front_mm(seq))))
            until = time.monotonic() + FRAME_PERIOD_S
            while (left := until - time.monotonic()) > 0:
                ready, _, _ = select.select([self.master], [], [], left)
                if ready:
                    try:
                        data = os.read(self.master, 4096)
                    except OSError:
                        return
                    now = time.time()
                    for msg in self.decoder.feed(data):
                        if isinstance(msg, MotorCommand):
                            self.timed.append((now, msg))
            seq = (seq + 1) % 256

    def first_after(self, t: float, want) -> float | None:
        """When the first command after ``t`` that satisfies ``want`` came, or None."""
        return next((at for at, cmd in list(self.timed) if at >= t and want(cmd)), None)

    def since(self, t: float) -> list[MotorCommand]:
        return [cmd for at, cmd in list(self.timed) if at >= t]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        super().close()


@contextlib.contextmanager
def web_runtime(
    model: Path, tmp_path: Path, *args
) -> Iterator[tuple[str, StreamingDevice, subprocess.Popen]]:
    """``echodrive run --web 127.0.0.1:0`` against a :class:`StreamingDevice`, telemetry to
    ``tmp_path/t.jsonl``; yields (the page's URL from its log, the device, the process)."""
    log_path = tmp_path / "run.log"
    with StreamingDevice() as device:
        cmd = [sys.executable, "-m", "echodrive", "run", "--model", model,
               "--link", f"serial:{device.path}", "--web", "127.0.0.1:0", "--web-max-duty", "400",
               "--telemetry", tmp_path / "t.jsonl", "--duration", 120, *args]  # fmt: skip
        with runtime_process(cmd, log_path) as proc:
            deadline = time.monotonic() + PROC_TIMEOUT_S
            while not (found := re.search(r"live page at (\S+)", log_path.read_text())):
                assert proc.poll() is None, log_path.read_text()
                assert time.monotonic() < deadline, "the runtime never logged its page's URL"
                time.sleep(0.05)
            yield found.group(1), device, proc


class NotifySocket:
    """A stand-in for systemd's notify socket: collects (time, {key: value}) datagrams."""

    def __init__(self) -> None:
        self.name = f"@echodrive-test-notify-{os.getpid()}-{id(self)}"
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind("\0" + self.name[1:])
        self._sock.settimeout(0.05)
        self.messages: list[tuple[float, dict[str, str]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._collect, daemon=True)
        self._thread.start()

    def _collect(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(4096)
            except TimeoutError:
                continue
            fields = dict(line.split("=", 1) for line in data.decode().splitlines())
            self.messages.append((time.monotonic(), fields))

    def times(self, key: str, since: float = 0.0) -> list[float]:
        return [t for t, m in self.messages if key in m and t >= since]

    def wait_for(self, key: str, timeout_s: float = PROC_TIMEOUT_S) -> dict[str, str]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for _, m in self.messages:
                if key in m:
                    return m
            time.sleep(0.02)
        raise AssertionError(f"no {key} in {self.messages}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._sock.close()
