"""Training test fixtures: tiny runs of each learner through the real CLI."""

from __future__ import annotations

from pathlib import Path

import pytest
from train_cli_helpers import TINY_ITERATIONS, run_cli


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
