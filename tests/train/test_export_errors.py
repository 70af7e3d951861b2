"""``echodrive export`` on bad input through the real CLI: exit 2, one line naming the
problem, no traceback, nothing written or lost."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from echodrive.testing.cli import run_cli

CLI_TIMEOUT_S = 300  # [s] export on a loaded two-core machine


def _cli(*args: str | Path) -> subprocess.CompletedProcess:
    return run_cli(*args, timeout=CLI_TIMEOUT_S)


def _fails_cleanly(done: subprocess.CompletedProcess, message: str, out: Path) -> None:
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    assert done.stderr.startswith("echodrive: error: ") and message in done.stderr
    assert not out.exists()


def test_header_request_for_mlp_run(tiny_runs, tmp_path):
    out = tmp_path / "o"
    done = _cli("export", tiny_runs["mlp-sarsa"], "--out", out, "--format", "header")
    _fails_cleanly(done, "a C header needs a tabular run", out)


def test_onnx_request_for_table_run(tiny_runs, tmp_path):
    out = tmp_path / "o"
    done = _cli("export", tiny_runs["q-learning"], "--out", out, "--format", "onnx")
    _fails_cleanly(done, "not onnx", out)


def test_missing_run_folder(tmp_path):
    out = tmp_path / "o"
    _fails_cleanly(_cli("export", tmp_path / "nope", "--out", out), "no such run folder", out)


def test_truncated_checkpoint(tiny_runs, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_runs["mlp-sarsa"], run)
    ckpt = run / "checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[:200])
    out = tmp_path / "o"
    _fails_cleanly(_cli("export", run, "--out", out), "checkpoint.pt", out)


def test_out_is_a_file(tiny_runs, tmp_path):
    out = tmp_path / "file"
    out.write_text("keep me")
    done = _cli("export", tiny_runs["q-learning"], "--out", out)
    assert done.returncode == 2 and f"--out {out}: {out} is a file, not a folder" in done.stderr
    assert out.read_text() == "keep me"


@pytest.mark.parametrize("kind", ["file-in-the-way", "unwritable-parent"])
def test_unwritable_out_exits_2_naming_the_path(tiny_runs, tmp_path, kind):
    notes = tmp_path / "notes.txt"
    notes.write_text("keep me")
    if kind == "file-in-the-way":
        out, reason = notes / "m", f"{notes} is a file, not a folder"
    else:
        out, reason = Path("/proc/echodrive-model"), "cannot create /proc/echodrive-model"
    done = _cli("export", tiny_runs["q-learning"], "--out", out)
    assert done.returncode == 2, done.stderr
    message = done.stderr.strip()
    assert "\n" not in message and "Traceback" not in message
    assert message.startswith(f"echodrive: error: --out {out}: ") and reason in message
    assert notes.read_text() == "keep me"
