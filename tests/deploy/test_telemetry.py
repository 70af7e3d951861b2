"""Telemetry: records round-trip, a torn last line is survived, summary and plot are right.

Rotation (by the writer, or by logrotate's copytruncate behind its back) is
in test_telemetry_rotation.py.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from echodrive.atomic import write_json_atomic
from echodrive.deploy.telemetry import TelemetryFormatError, TelemetryWriter, read_telemetry
from echodrive.deploy.telemetry_report import summarize
from echodrive.firmware_bridge.messages import NO_ECHO_MM
from echodrive.layout import NO_ECHO_M, Action


def _write_run(path, n=50, *, seq_step=1, header=None):
    with TelemetryWriter(path, header or {"model": "m.onnx", "link": "fake"}) as tel:
        for i in range(n):
            ranges = [1000 + i, 2000, NO_ECHO_MM, 20, 3990, 500, 777]
            tel.write_cycle(
                t_s=i * 0.01,
                device_time_us=i * 10_000,
                seq=(i * seq_step) % 256,
                ranges_mm=ranges,
                action=i % 4,
                q_values=np.array([0.5, -1.25, 3.0, float(i)], dtype=np.float32),
                latency_us=40.0 + i,
            )


def test_cycles_round_trip_with_no_echo_as_the_sim_reading(tmp_path):
    path = tmp_path / "t.jsonl"
    _write_run(path)
    log = read_telemetry(path)
    assert log.torn_lines == 0
    (run,) = log.runs
    assert run.header["model"] == "m.onnx"
    assert len(run.t_s) == 50
    assert run.ranges_m.dtype == np.float32
    assert run.ranges_m[3, 0] == np.float32(1003 / 1000.0)
    assert run.ranges_m[0, 2] == np.float32(NO_ECHO_M)
    assert run.ranges_m[0, 3] == np.float32(0.02)
    assert run.actions.tolist() == [i % 4 for i in range(50)]
    np.testing.assert_array_equal(run.q_values[7], np.float32([0.5, -1.25, 3.0, 7.0]))
    assert run.latency_us[10] == pytest.approx(50.0)
    assert run.seq[-1] == 49


def test_each_line_is_on_disk_before_close_and_a_torn_last_line_is_skipped(tmp_path):
    path = tmp_path / "t.jsonl"
    tel = TelemetryWriter(path, {"model": "m"})
    tel.write_cycle(0.0, 0, 0, [1000] * 7, Action.FORWARD, None, 10.0)
    # Line buffering: the record is visible to another reader while still open.
    assert len(read_telemetry(path).runs[0].t_s) == 1
    tel.close()
    tel.close()  # idempotent
    with open(path, "a") as fh:  # a power cut in the middle of a record
        fh.write('{"type":"cycle","t_s":0.01,"device_ti')
    log = read_telemetry(path)
    assert log.torn_lines == 1
    assert len(log.runs[0].t_s) == 1
    assert math.isnan(log.runs[0].q_values[0, 0])
    # The next run (after the reboot) starts on a fresh line; both runs read back.
    _write_run(path, 3)
    log = read_telemetry(path)
    assert log.torn_lines == 1
    assert [len(r.t_s) for r in log.runs] == [1, 3]


def test_a_header_torn_at_start_up_does_not_block_the_next_run(tmp_path):
    path = tmp_path / "t.jsonl"
    path.write_text('{"type":"header","format":"echodr')
    _write_run(path, 2)
    log = read_telemetry(path)
    assert log.torn_lines == 1 and len(log.runs[0].t_s) == 2


def test_writer_refuses_to_append_to_a_file_that_is_not_telemetry(tmp_path):
    path = tmp_path / "policy.onnx"
    path.write_bytes(b"\x08\x07model bytes")
    with pytest.raises(TelemetryFormatError, match="refusing to append"):
        TelemetryWriter(path, {"model": "m"})
    assert path.read_bytes() == b"\x08\x07model bytes"


def test_appending_a_second_run_keeps_the_first(tmp_path):
    path = tmp_path / "t.jsonl"
    _write_run(path, 5)
    _write_run(path, 7, header={"model": "second"})
    runs = read_telemetry(path).runs
    assert [len(r.t_s) for r in runs] == [5, 7]
    assert runs[1].header["model"] == "second"


def test_summary_counts_gaps_but_not_across_outages(tmp_path):
    path = tmp_path / "t.jsonl"
    with TelemetryWriter(path, {"model": "m"}) as tel:
        seqs = [0, 1, 2, 5, 6, 200, 201]  # 2 missing, then an outage
        for i, seq in enumerate(seqs):
            t = i * 0.01 + (0.5 if i >= 5 else 0.0)
            tel.write_cycle(t, 0, seq, [500] * 7, Action.LEFT if i else Action.STOP, None, 30.0)
            if i == 4:
                tel.write_event(0.1, "watchdog_trip", since_s=0.04)
                tel.write_event(0.55, "watchdog_clear", stopped_s=0.45)
        tel.write_event(0.6, "faulted_frame", seq=202, reason="status")
        tel.write_event(0.6, "invalid_frame", seq=203, reason="status")  # an older runtime's name
        tel.write_event(0.61, "end", cycles=7)
    s = summarize(read_telemetry(path).runs[0])
    assert s.cycles == 7
    assert s.frames_missing == 2
    assert s.watchdog_trips == 1
    assert s.watchdog_stopped_s == pytest.approx(0.45)
    assert s.faulted_frames == 2
    assert s.action_counts == {"FORWARD": 0, "STOP": 1, "LEFT": 6, "RIGHT": 0}
    assert s.min_range_m == pytest.approx(0.5)
    assert s.end["cycles"] == 7
    json.dumps(s.to_dict())


def test_summary_of_a_wrapping_sequence_has_no_gaps(tmp_path):
    path = tmp_path / "t.jsonl"
    _write_run(path, 600)
    s = summarize(read_telemetry(path).runs[0])
    assert s.frames_missing == 0
    assert s.cycle_rate_hz == pytest.approx(100.0)
    assert s.latency_us_max == pytest.approx(40.0 + 599)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "no telemetry header"),
        ("hello\nworld\n!\n", ":2:"),
        ('{"type":"header","format":"other","version":1}\n', "not echodrive-telemetry"),
        ('{"type":"header","format":"echodrive-telemetry","version":1}\nxx\n{}\n', ":2:"),
        ('{"type":"header","format":"echodrive-telemetry","version":1}\n{"type":"x"}\n', ":2:"),
    ],
)
def test_foreign_or_corrupt_files_name_the_file_and_line(tmp_path, text, match):
    path = tmp_path / "t.jsonl"
    path.write_text(text)
    with pytest.raises(TelemetryFormatError, match=match) as info:
        read_telemetry(path)
    assert str(path) in str(info.value)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(TelemetryFormatError, match="cannot read"):
        read_telemetry(tmp_path / "none.jsonl")


def test_atomic_json_leaves_no_temp_file_and_keeps_old_file_on_error(tmp_path):
    path = tmp_path / "s.json"
    write_json_atomic(path, {"a": 1})
    with pytest.raises(TypeError):
        write_json_atomic(path, {"a": object()})
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["s.json"]


def test_plot_draws_a_png(tmp_path):
    pytest.importorskip("matplotlib")
    from echodrive.deploy.telemetry_report import plot_telemetry

    path = tmp_path / "t.jsonl"
    _write_run(path, 20)
    out = tmp_path / "plot.png"
    plot_telemetry(read_telemetry(path).runs[0], out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
