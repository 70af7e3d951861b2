"""Shared helpers of the training tests (a unique module name: tests/conftest.py exists)."""

from __future__ import annotations

import os
import subprocess
import sys

TINY_ITERATIONS = 20


def cli_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("SDL_VIDEODRIVER", "dummy")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def run_cli(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    """``echodrive ARGS`` as a user runs it; killed on timeout so nothing outlives the test."""
    return subprocess.run(
        [sys.executable, "-m", "echodrive", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=cli_env(),
        check=False,
    )
