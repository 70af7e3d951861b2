"""Telemetry files that rotate: by the writer at a size limit, or by logrotate behind its back.

The case that put a service into a crash loop: ``logrotate copytruncate``
empties the file while the runtime keeps appending, so the file starts with a
``cycle`` record; the next start must append to it, and the reader must read it.
logrotate's default renames the file instead: the writer must notice (or be
told by SIGUSR1) and start a new file at the path, and the two rotations'
file names must never collide.
"""

from __future__ import annotations

import shutil
import time

import numpy as np
import pytest

from echodrive.deploy.telemetry import (
    CONTINUED_KEY,
    TelemetryFormatError,
    TelemetryWriter,
    read_telemetry,
    rotated_path,
)
from echodrive.deploy.telemetry_report import device_time_s, plot_title, summarize
from echodrive.layout import Action

RANGES = (1230, 2000, 0xFFFF, 20, 3990, 500, 777)


def _cycles(tel: TelemetryWriter, first: int, n: int) -> None:
    for i in range(first, first + n):
        tel.write_cycle(i * 0.1, i * 100_000, i % 256, RANGES, Action.FORWARD, None, 30.0)


def test_a_file_emptied_by_copytruncate_is_appended_to_and_read(tmp_path):
    path = tmp_path / "telemetry.jsonl"
    with TelemetryWriter(path, {"model": "m.onnx"}) as tel:
        _cycles(tel, 0, 20)
        shutil.copyfile(path, tmp_path / "telemetry.jsonl.1")  # logrotate's copy ...
        with open(path, "r+b") as fh:  # ... and truncate, while the runtime writes on
            fh.truncate(0)
        _cycles(tel, 20, 30)
        tel.write_event(tel.now_s(), "end", cycles=50)
    assert path.read_text().startswith('{"type":"cycle"')
    # The next start (a service restart) appends instead of refusing the file.
    with TelemetryWriter(path, {"model": "m.onnx"}) as tel:
        _cycles(tel, 0, 5)
    log = read_telemetry(path)
    continued, fresh = log.runs
    assert continued.header[CONTINUED_KEY] is True
    assert continued.seq.tolist() == list(range(20, 50))
    assert continued.events[-1]["kind"] == "end"
    assert fresh.header["model"] == "m.onnx" and len(fresh.t_s) == 5
    assert len(read_telemetry(tmp_path / "telemetry.jsonl.1").runs[0].t_s) == 20
    assert summarize(continued).cycles == 30
    assert "earlier file" in plot_title(continued.header, 30)


def test_a_file_cut_mid_record_is_appended_to_and_its_first_line_skipped(tmp_path):
    path = tmp_path / "t.jsonl"
    with TelemetryWriter(path, {"model": "m"}) as tel:
        _cycles(tel, 0, 10)
    data = path.read_bytes()
    path.write_bytes(data[data.index(b'{"type":"cycle"') + 7 :])  # starts inside a record
    with TelemetryWriter(path, {"model": "m"}) as tel:
        _cycles(tel, 0, 3)
    log = read_telemetry(path)
    assert log.torn_lines == 1
    assert [len(r.t_s) for r in log.runs] == [9, 3]


def test_a_foreign_file_is_still_refused(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_text("shopping list\nmilk\n")
    with pytest.raises(TelemetryFormatError, match="not an echodrive telemetry file"):
        TelemetryWriter(path, {"model": "m"})
    assert path.read_text() == "shopping list\nmilk\n"


def test_the_writer_rotates_by_size_and_keeps_the_newest_files(tmp_path):
    path = tmp_path / "telemetry.jsonl"
    max_bytes, n = 4_000, 300
    with TelemetryWriter(path, {"model": "m"}, max_bytes=max_bytes, keep_files=2) as tel:
        _cycles(tel, 0, n)
        parts = tel.part
    files = [rotated_path(path, 2), rotated_path(path, 1), path]
    assert all(f.exists() for f in files) and not rotated_path(path, 3).exists()
    assert parts > 3  # the oldest parts were deleted
    line_bytes = len(path.read_text().splitlines()[-1]) + 1
    assert all(f.stat().st_size < max_bytes + line_bytes for f in files)
    runs = [read_telemetry(f).runs for f in files]
    assert all(len(r) == 1 for r in runs)  # each file reads on its own
    headers = [r[0].header for r in runs]
    assert [h["part"] for h in headers] == [parts - 2, parts - 1, parts]
    assert len({h["t0_monotonic_s"] for h in headers}) == 1  # one run: one clock
    seq = np.concatenate([r[0].seq for r in runs])
    assert seq[-1] == (n - 1) % 256 and (np.diff(seq) % 256 == 1).all()  # no record lost


def test_a_full_file_from_earlier_runs_is_rotated_at_start(tmp_path):
    path = tmp_path / "t.jsonl"
    with TelemetryWriter(path, {"model": "old"}) as tel:
        _cycles(tel, 0, 100)
    size = path.stat().st_size
    with TelemetryWriter(path, {"model": "new"}, max_bytes=size // 2, keep_files=1) as tel:
        _cycles(tel, 0, 2)
    assert read_telemetry(rotated_path(path, 1)).runs[0].header["model"] == "old"
    (run,) = read_telemetry(path).runs
    assert run.header["model"] == "new" and "part" not in run.header


def test_device_time_unwraps_the_uint32_clock_and_ignores_a_device_restart(tmp_path):
    path = tmp_path / "t.jsonl"
    stamps = [2**32 - 200_000, 2**32 - 100_000, 0, 100_000, 5_000, 105_000]  # wrap, then reset
    with TelemetryWriter(path, {"model": "m"}) as tel:
        for i, us in enumerate(stamps):
            tel.write_cycle(i * 0.001, us, i, RANGES, Action.STOP, None, 10.0)
    run = read_telemetry(path).runs[0]
    np.testing.assert_allclose(device_time_s(run), [0.0, 0.1, 0.2, 0.3, 0.3, 0.4])


def test_the_plot_title_leaves_out_temporary_paths():
    header = {
        "model": "/tmp/echodrive-hil-x/model/policy.onnx",
        "model_kind": "onnx",
        "link": "serial:/tmp/echodrive-emu-y/ttyEMU0?baud=115200",
        "car": "car",
        "started_unix_s": 0.0,
    }
    title = plot_title(header, 1000)
    assert "/tmp" not in title
    assert title.startswith("policy.onnx (onnx) over a serial pty (the device emulator)")
    assert "1970-01-01 00:00 UTC" in title and "1,000 cycles" in title
    real = plot_title({**header, "link": "can:socketcan:can0"}, 5)
    assert "over CAN (socketcan) can0" in real


def _seqs(*files) -> list[int]:
    return [int(s) for f in files for run in read_telemetry(f).runs for s in run.seq]


@pytest.mark.parametrize("fsync_period_s", [0.05, 0.0])
def test_a_file_moved_away_is_noticed_and_a_new_file_started_at_the_path(tmp_path, fsync_period_s):
    """logrotate's default (and ``mv``) renames the file; the writer must not follow it."""
    path, moved = tmp_path / "telemetry.jsonl", tmp_path / "telemetry.jsonl.1"
    with TelemetryWriter(path, {"model": "m"}, fsync_period_s=fsync_period_s) as tel:
        _cycles(tel, 0, 10)
        path.rename(moved)
        deadline, i = time.monotonic() + 10.0, 10
        while not path.exists():  # the fsync thread checks every period; period 0: every record
            assert time.monotonic() < deadline, "the moved file was never noticed"
            _cycles(tel, i, 1)
            i += 1
            time.sleep(0.005)
        _cycles(tel, i, 20)
        assert tel.part == 2
    (new_run,) = read_telemetry(path).runs
    assert new_run.header["part"] == 2 and new_run.header["model"] == "m"
    assert _seqs(moved, path) == list(range(i + 20))  # nothing lost, nothing twice


def test_sigusr1s_reopen_request_follows_a_move_at_the_next_record(tmp_path):
    path, moved = tmp_path / "t.jsonl", tmp_path / "t.jsonl-20250101"
    with TelemetryWriter(path, {"model": "m"}, fsync_period_s=60.0) as tel:
        _cycles(tel, 0, 5)
        tel.request_reopen()  # nothing moved: the same file goes on, no new header
        _cycles(tel, 5, 5)
        assert tel.part == 1
        path.rename(moved)
        tel.request_reopen()
        _cycles(tel, 10, 5)
    assert _seqs(moved) == list(range(10)) and _seqs(path) == list(range(10, 15))


def test_a_file_that_cannot_be_reopened_is_kept_and_the_run_goes_on(tmp_path):
    folder = tmp_path / "logs"
    folder.mkdir()
    path = folder / "t.jsonl"
    with TelemetryWriter(path, {"model": "m"}, fsync_period_s=60.0) as tel:
        _cycles(tel, 0, 3)
        path.rename(tmp_path / "kept.jsonl")
        folder.rmdir()  # the folder itself is gone: nowhere to reopen
        tel.request_reopen()
        _cycles(tel, 3, 3)
        assert tel.part == 1
    assert _seqs(tmp_path / "kept.jsonl") == list(range(6))


def test_the_writers_rotation_never_touches_logrotates_files(tmp_path):
    path = tmp_path / "telemetry.jsonl"
    theirs = {
        tmp_path / "telemetry.jsonl.1": b"logrotate's first\n",
        tmp_path / "telemetry.jsonl.2.gz": b"\x1f\x8b compressed\n",
        tmp_path / "telemetry.jsonl-20250101": b"dateext\n",
    }
    for file, data in theirs.items():
        file.write_bytes(data)
    with TelemetryWriter(path, {"model": "m"}, max_bytes=2_000, keep_files=2) as tel:
        _cycles(tel, 0, 200)
        assert tel.part > 3
    assert all(file.read_bytes() == data for file, data in theirs.items())
    ours = sorted(p.name for p in tmp_path.iterdir() if p not in theirs)
    assert ours == ["telemetry.jsonl", "telemetry.jsonl.rotated-1", "telemetry.jsonl.rotated-2"]
