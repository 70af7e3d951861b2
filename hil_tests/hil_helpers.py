"""Helpers shared by the HIL tests (a plain module: conftest names collide across suites)."""

from __future__ import annotations

import subprocess
import sys


def cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "echodrive", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip
