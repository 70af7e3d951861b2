"""The emulator as a child process: wait for its announcement, stop it for sure.

``echodrive hil``, the runtime's loop benchmark and the HIL tests start
``echodrive emulate`` with :mod:`subprocess` and use these two helpers.
"""

from __future__ import annotations

import selectors
import signal
import subprocess
import time

from echodrive.errors import EchodriveError

__all__ = ["STARTUP_TIMEOUT_S", "read_announcement", "stop_process"]

#: [s] start to announcement. A device compiles its world before it announces;
#: with a cold numba cache that took 250 s on 2 shared cores at load 8 (7 s on
#: a quiet machine), so this only bounds a device that hangs.
STARTUP_TIMEOUT_S = 600.0
STOP_TIMEOUT_S = 10.0  # [s] wait after SIGTERM before SIGKILL


def read_announcement(proc: subprocess.Popen, timeout_s: float) -> str:
    """The emulator's first stdout line (see :mod:`.announce`); EchodriveError if none comes."""
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if sel.select(timeout=0.2):
            line = proc.stdout.readline()
            if line:
                return line.strip()
        if proc.poll() is not None:
            break
    err = proc.stderr.read() if proc.poll() is not None and proc.stderr is not None else ""
    raise EchodriveError(
        f"the emulator did not announce its port within {timeout_s:.0f} s: {err.strip()[-500:]}"
    )


def stop_process(proc: subprocess.Popen | None, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
    """SIGTERM, then SIGKILL if it will not go; returns the exit code."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode
