"""Output into a pipe whose reader has gone (``echodrive ... | head -1``) ends quietly.

The reader's end is closed before the command writes a byte, so every write
meets EPIPE, as the tail of a long output does after ``head`` has its line.
No command may print a traceback then; one that had more to say exits 141,
the code a shell reports for ``cat`` in the same place.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from echodrive import cli
from echodrive.cli import EXIT_CLOSED_PIPE
from echodrive.deploy.telemetry import TelemetryWriter
from echodrive.layout import Action
from echodrive.testing.cli import cli_env


def into_closed_pipe(*args: str) -> subprocess.CompletedProcess:
    """``echodrive ARGS`` with standard output a pipe nobody reads any more."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        return subprocess.run(
            [sys.executable, "-m", "echodrive", *args],
            stdout=write_end,
            stderr=subprocess.PIPE,
            text=True,
            env=cli_env(),
            timeout=120,
            check=False,
        )
    finally:
        os.close(write_end)


@pytest.fixture(scope="module")
def telemetry_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("pipe") / "t.jsonl"
    for run in range(3):
        with TelemetryWriter(path, {"model": f"m{run}.onnx"}) as tel:
            for i in range(40):
                tel.write_cycle(i * 0.1, i * 100_000, i, [1000] * 7, Action.FORWARD, None, 30.0)
    return path


@pytest.mark.parametrize("json_flag", [[], ["--json"]])
def test_telemetry_summarize_into_a_closed_pipe_exits_141_without_a_traceback(
    telemetry_file, json_flag
):
    out = into_closed_pipe("telemetry", "summarize", str(telemetry_file), *json_flag)
    assert out.stderr == "" and out.returncode == EXIT_CLOSED_PIPE


def test_version_into_a_closed_pipe_exits_141_without_a_traceback():
    out = into_closed_pipe("--version")
    assert out.stderr == "" and out.returncode == EXIT_CLOSED_PIPE


@pytest.mark.parametrize("command", [[], *([name] for name in cli.COMMANDS), ["bench", "runtime"]])
def test_help_into_a_closed_pipe_prints_no_traceback(command):
    out = into_closed_pipe(*command, "--help")
    assert "Traceback" not in out.stderr and "Exception ignored" not in out.stderr, out.stderr
    assert out.returncode in (0, EXIT_CLOSED_PIPE)
