"""Training test helpers: the real CLI in a subprocess, and tiny runs of each learner."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

TINY_ITERATIONS = 20


def cli_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("SDL_VIDEODRIVER", "dummy")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def run_cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    """``echodrive ARGS`` as a user runs it; killed on timeout so nothing outlives the test."""
    return subprocess.run(
        [sys.executable, "-m", "echodrive", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=cli_env(),
        check=False,
    )


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory) -> dict[str, Path]:
    """One 20-iteration run per algorithm, trained through ``echodrive train``."""
    root = tmp_path_factory.mktemp("runs")
    runs = {}
    for algo in ("q-learning", "sarsa", "mlp-sarsa"):
        out = root / algo
        proc = run_cli(
            "train",
            "--algo",
            algo,
            "--iterations",
            str(TINY_ITERATIONS),
            "--seed",
            "0",
            "--out",
            str(out),
            "--no-progress",
        )
        assert proc.returncode == 0, proc.stderr
        runs[algo] = out
    return runs
