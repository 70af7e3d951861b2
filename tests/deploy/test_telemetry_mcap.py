"""MCAP telemetry: ROS 2 messages that equal the JSON lines value for value, conversion,
rotation as the JSON-lines writer rotates, and clear refusals of files cut short or corrupt.

The messages are checked with the mcap packages' own reader and decoder
(what Foxglove and the ROS 2 tools see), and the arrays with echodrive's
reader against the JSON-lines reader's.
"""

from __future__ import annotations

import json
import math
import os
import select
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory
from run_process import PROC_TIMEOUT_S, PtyDevice, assert_refused, runtime_process

from echodrive.deploy import mcap_messages as mm
from echodrive.deploy.telemetry import TelemetryWriter, read_telemetry, rotated_path, run_header
from echodrive.deploy.telemetry_mcap import McapTelemetryWriter, convert_to_mcap
from echodrive.deploy.telemetry_mcap_reader import read_any_telemetry, read_mcap_telemetry
from echodrive.deploy.telemetry_sinks import TelemetryTee
from echodrive.firmware_bridge.messages import NO_ECHO_MM
from echodrive.layout import RANGE_MAX_M, RANGE_MIN_M, Motion
from echodrive.testing.cli import cli_env, run_cli

WIRE_DUTY = [[500, 500], [0, 0], [300, 700], [700, 300], [-200, 200], [200, -200], [-90, -90]]
FIELDS = {"model": "m.onnx", "link": "fake", "car": "bench", "wire_duty_permille": WIRE_DUTY}
REPO = Path(__file__).resolve().parents[2]
ARRAYS = ("t_s", "device_time_us", "seq", "ranges_mm", "ranges_m", "actions", "motions",
          "duty_permille", "q_values", "latency_us")  # fmt: skip


def _drive(sink, n: int, *, seed: int = 0, first: int = 0) -> None:
    """``n`` cycles of random readings (no echo, the range's ends) and some events."""
    rng = np.random.default_rng(seed)
    for i in range(first, first + n):
        ranges = rng.integers(20, 4001, size=7)
        ranges[rng.random(7) < 0.2] = NO_ECHO_MM
        ranges[i % 7] = (20, 4000, NO_ECHO_MM)[i % 3]
        q = rng.standard_normal(4).astype(np.float32) * 10.0
        if i % 11 == 0:
            q[1] = np.nan  # a value the JSON lines record as null
        motion = int(Motion.SPIN_LEFT) if i % 9 == 0 else Motion.MANUAL if i % 10 == 3 else None
        sink.write_cycle(
            sink.now_s() + i * 1e-3,
            (i * 123_457) % (1 << 32),
            i % 256,
            ranges.tolist(),
            i % 4,
            None if i % 13 == 0 else q,
            float(rng.integers(30, 900)),
            motion=motion,
            duty_permille=(int(rng.integers(-500, 501)), -250) if motion == Motion.MANUAL else None,
        )
        if i % 17 == 0:
            sink.write_event(sink.now_s() + i * 1e-3, "watchdog_trip", silent_s=0.25, seq=i % 256)
        if i % 29 == 0:
            sink.write_event(sink.now_s() + i * 1e-3, "recovery", step="start", phase="spin")


def _assert_same_run(a, b) -> None:
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert a.events == b.events
    assert a.header == b.header


def _both(tmp_path, n=300, **policy):
    jsonl, mcap = tmp_path / "t.jsonl", tmp_path / "t.mcap"
    j = TelemetryWriter(jsonl, FIELDS, **policy)
    with TelemetryTee([j, McapTelemetryWriter(mcap, j.header, **policy)]) as tee:
        _drive(tee, n)
        tee.write_event(tee.now_s() + 1.0, "end", cycles=n, error=None)
    return jsonl, mcap


@pytest.mark.parametrize("fsync_period_s", [1.0, 0.0])
def test_mcap_beside_the_jsonl_reads_back_value_for_value(fsync_period_s, tmp_path):
    jsonl, mcap = _both(tmp_path, fsync_period_s=fsync_period_s)
    (a,), (b,) = read_telemetry(jsonl).runs, read_mcap_telemetry(mcap).runs
    assert len(a.t_s) == 300 and len(a.events) > 10
    assert np.isnan(a.q_values).any() and (a.ranges_mm == NO_ECHO_MM).any()
    _assert_same_run(a, b)


def test_the_messages_are_ros2_ranges_motor_commands_and_logs(tmp_path):
    jsonl, mcap = _both(tmp_path, n=50)
    run = read_telemetry(jsonl).runs[0]
    with mcap.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        decoded = list(reader.iter_decoded_messages(log_time_order=False))
        (meta,) = [m for m in reader.iter_metadata() if m.name == mm.HEADER_METADATA]
    assert json.loads(meta.metadata["header"]) == run.header
    by_topic: dict[str, list] = {}
    for schema, channel, _, msg in decoded:
        by_topic.setdefault(channel.topic, []).append((schema.name, msg))
    for i, topic in enumerate(mm.SONAR_TOPICS):
        ranges = by_topic[topic]
        assert len(ranges) == 50 and {s for s, _ in ranges} == {"sensor_msgs/msg/Range"}
        for k, (_, msg) in enumerate(ranges):
            assert msg.radiation_type == 0 and msg.header.frame_id == f"sonar_{i}"
            assert msg.field_of_view == pytest.approx(math.radians(15.0))
            assert (msg.min_range, msg.max_range) == pytest.approx((RANGE_MIN_M, RANGE_MAX_M))
            mm_ = run.ranges_mm[k, i]
            assert msg.range == (math.inf if mm_ == NO_ECHO_MM else pytest.approx(mm_ / 1000.0))
    commands = [msg for _, msg in by_topic[mm.MOTOR_TOPIC]]
    assert [c.motion for c in commands] == run.motions.tolist()
    assert [c.motion_name for c in commands] == [Motion(m).name for m in run.motions]
    assert [c.action_name for c in commands][:3] == ["FORWARD", "STOP", "LEFT"]
    duties = [(c.duty_left_permille, c.duty_right_permille) for c in commands]
    assert duties == [tuple(d) for d in run.duty_permille.tolist()]
    assert [d for d, m in zip(duties, run.motions, strict=True) if m != Motion.MANUAL] == [
        tuple(WIRE_DUTY[m]) for m in run.motions if m != Motion.MANUAL
    ]
    assert (run.motions == Motion.MANUAL).sum() >= 3
    assert [c.latency_us for c in commands] == run.latency_us.tolist()
    logs = [msg for _, msg in by_topic[mm.EVENTS_TOPIC]]
    assert [g.name for g in logs] == [e["kind"] for e in run.events]
    assert logs[0].level == 30 and json.loads(logs[0].msg) == {"silent_s": 0.25, "seq": 0}
    ((_, tf),) = by_topic[mm.TF_STATIC_TOPIC]
    assert [t.child_frame_id for t in tf.transforms] == list(mm.SONAR_FRAMES)
    z = tf.transforms[0].transform.rotation.z
    assert z == pytest.approx(math.sin(math.radians(-75.0) / 2))


def test_conversion_round_trip_and_summarize_read_either_format(tmp_path):
    jsonl = tmp_path / "runs.jsonl"
    for seed in (1, 2):  # two runs in one file, as across a service restart
        with TelemetryWriter(jsonl, FIELDS) as tel:
            _drive(tel, 120, seed=seed)
            tel.write_event(tel.now_s() + 1.0, "end", cycles=120)
    out = run_cli("telemetry", "convert", jsonl, tmp_path / "runs.mcap", timeout=120)
    assert out.returncode == 0, out.stderr
    parts = [tmp_path / "runs.run-1.mcap", tmp_path / "runs.run-2.mcap"]
    assert out.stdout.split() == ["wrote", str(parts[0]), "wrote", str(parts[1])]
    runs = read_telemetry(jsonl).runs
    for run, part in zip(runs, parts, strict=True):
        _assert_same_run(run, read_any_telemetry(part).runs[0])
    (last,) = convert_to_mcap(jsonl, tmp_path / "last.mcap", run=-1)
    _assert_same_run(runs[-1], read_mcap_telemetry(last).runs[0])
    texts = [
        run_cli("telemetry", "summarize", f, "--run", -1, "--json", timeout=120)
        for f in (jsonl, last)
    ]
    assert all(t.returncode == 0 for t in texts), [t.stderr for t in texts]
    assert json.loads(texts[0].stdout) == json.loads(texts[1].stdout)
    assert json.loads(texts[1].stdout)[0]["cycles"] == 120


def test_a_truncated_corrupt_or_foreign_mcap_exits_2_naming_the_file(tmp_path):
    _, mcap = _both(tmp_path, n=400)
    data = mcap.read_bytes()
    cases = {
        "cut.mcap": (data[: len(data) // 2], "ends before its footer"),
        "flipped.mcap": (data[:300] + bytes(b ^ 0x5A for b in data[300:600]) + data[600:], "MCAP"),
        "empty.mcap": (b"", "no telemetry header"),
    }
    foreign = tmp_path / "foreign.mcap"
    with foreign.open("wb") as fh:
        writer = Writer(fh)
        writer.start(profile="ros2", library="someone else")
        writer.finish()
    for name, (content, _) in cases.items():
        (tmp_path / name).write_bytes(content)
    cases["foreign.mcap"] = (None, "not written by echodrive")
    for name, (_, needle) in cases.items():
        out = run_cli("telemetry", "summarize", tmp_path / name, timeout=120)
        assert_refused(out, name, needle)
    out = run_cli("telemetry", "convert", tmp_path / "missing.jsonl", tmp_path / "x.mcap")
    assert_refused(out, "missing.jsonl")
    assert not (tmp_path / "x.mcap").exists()


def test_each_fsync_leaves_the_records_so_far_in_the_file(tmp_path):
    path = tmp_path / "t.mcap"
    tel = McapTelemetryWriter(path, run_header(FIELDS, time.monotonic()), fsync_period_s=0.05)
    try:
        _drive(tel, 40)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            time.sleep(0.1)
            if _messages_on_disk(path, mm.MOTOR_TOPIC) == 40:
                break
        assert _messages_on_disk(path, mm.MOTOR_TOPIC) == 40  # before close: a power cut now
    finally:
        tel.close()
        tel.close()  # idempotent
    assert len(read_mcap_telemetry(path).runs[0].t_s) == 40


def _messages_on_disk(path, topic: str) -> int:
    """Messages of ``topic`` in a file that may lack its footer (read until it ends)."""
    channels, count = {}, 0
    with path.open("rb") as fh:
        try:
            for record in StreamReader(fh).records:
                if type(record).__name__ == "Channel":
                    channels[record.id] = record.topic
                elif isinstance(record, Message) and channels.get(record.channel_id) == topic:
                    count += 1
        except EndOfFile:
            pass
    return count


def test_rotates_by_size_as_the_jsonl_does_and_keeps_the_newest_files(tmp_path):
    path = tmp_path / "t.mcap"
    header = run_header(FIELDS, time.monotonic())
    path.write_bytes(b"")  # an empty file is simply written over
    with McapTelemetryWriter(path, header, max_bytes=20_000, keep_files=2, fsync_period_s=0) as tel:
        _drive(tel, 300)
    files = [path, rotated_path(path, 1), rotated_path(path, 2)]
    assert all(f.exists() for f in files) and not rotated_path(path, 3).exists()
    runs = [read_mcap_telemetry(f).runs[0] for f in files]
    parts = [r.header.get("part", 1) for r in runs]
    assert parts[0] > parts[1] > parts[2] >= 2  # newest at the path; the oldest deleted
    assert runs[0].seq[-1] == 299 % 256
    assert runs[1].t_s[-1] < runs[0].t_s[0]
    # The next run rotates the finished file away: an MCAP file cannot be appended to.
    newest = path.read_bytes()
    with McapTelemetryWriter(path, run_header(FIELDS, time.monotonic()), keep_files=2) as tel:
        _drive(tel, 3)
    assert rotated_path(path, 1).read_bytes() == newest
    assert len(read_mcap_telemetry(path).runs[0].t_s) == 3


def test_a_file_moved_away_is_completed_and_followed_by_a_new_one(tmp_path):
    path, moved = tmp_path / "t.mcap", tmp_path / "t.mcap.1"
    with McapTelemetryWriter(
        path, run_header(FIELDS, time.monotonic()), fsync_period_s=0.05
    ) as tel:
        _drive(tel, 30)
        time.sleep(0.2)  # written and fsynced
        shutil.move(path, moved)  # logrotate's default, then its SIGUSR1
        tel.request_reopen()
        time.sleep(0.2)
        _drive(tel, 20, first=30)
    first, second = read_mcap_telemetry(moved).runs[0], read_mcap_telemetry(path).runs[0]
    assert len(first.t_s) == 30 and second.header["part"] == 2
    assert second.seq.tolist() == list(range(30, 50))


def test_a_foreign_file_at_the_path_is_refused_and_left_alone(tmp_path):
    path = tmp_path / "notes.mcap"
    path.write_text("my notes\n")
    with pytest.raises(Exception, match="not an MCAP file") as info:
        McapTelemetryWriter(path, run_header(FIELDS, time.monotonic()))
    assert "notes.mcap" in str(info.value)
    assert path.read_text() == "my notes\n" and not rotated_path(path, 1).exists()


def test_a_tee_gives_every_writer_each_record_though_one_fails(tmp_path):
    class Broken:
        header: ClassVar[dict] = {"type": "header"}

        def write_event(self, *args, **kwargs):
            raise OSError(28, "No space left on device")

        def close(self):
            pass

    jsonl = tmp_path / "t.jsonl"
    good = TelemetryWriter(jsonl, FIELDS)
    tee = TelemetryTee([Broken(), good])
    with pytest.raises(OSError, match="No space"):
        tee.write_event(0.5, "link_lost", reason="gone")
    tee.close()
    assert read_telemetry(jsonl).runs[0].events[0]["kind"] == "link_lost"


def test_the_writer_thread_never_holds_the_loop(tmp_path):
    """The loop only queues: a write returns while the writer thread holds the file."""
    tel = McapTelemetryWriter(tmp_path / "t.mcap", run_header(FIELDS, time.monotonic()))
    try:
        with tel._lock:  # the writer thread mid-flush, as on a slow SD card
            loop = threading.Thread(target=_drive, args=(tel, 50))
            loop.start()
            loop.join(timeout=10.0)
            assert not loop.is_alive(), "a write waited for the writer thread"
    finally:
        tel.close()
    assert len(read_mcap_telemetry(tmp_path / "t.mcap").runs[0].t_s) == 50
    assert os.path.getsize(tmp_path / "t.mcap") > 0


# -- echodrive run --mcap, as a process --------------------------------------------------

BLOCK_MCAP = (
    "import sys, importlib.abc\n"
    "class Block(importlib.abc.MetaPathFinder):\n"
    "    def find_spec(self, name, path=None, target=None):\n"
    "        if name.split('.')[0] in ('mcap', 'mcap_ros2'):\n"
    "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
    "sys.meta_path.insert(0, Block())\n"
    "from echodrive.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


@pytest.mark.parametrize("jsonl_too", [True, False])
def test_run_writes_the_mcap_beside_or_instead_of_the_jsonl(jsonl_too, synthetic_table, tmp_path):
    tel, mcap = tmp_path / "t.jsonl", tmp_path / "t.mcap"
    files = ["--telemetry", tel] if jsonl_too else []
    with PtyDevice() as device:
        cmd = [sys.executable, "-m", "echodrive", "run", "--model", synthetic_table,
               "--link", f"serial:{device.path}", "--max-steps", 25, "--mcap", mcap, *files]  # fmt: skip
        with runtime_process(cmd, tmp_path / "run.log") as proc:
            device.drive(25)
            code = proc.wait(timeout=PROC_TIMEOUT_S)
    assert code == 0, (tmp_path / "run.log").read_text()
    run = read_mcap_telemetry(mcap).runs[0]
    assert len(run.t_s) == 25 and run.events[-1]["kind"] == "end"
    assert run.header["model"] == str(synthetic_table)
    # Each cycle is a command the device got, in order (among the arming and watchdog STOPs).
    received = iter([(c.answers_seq, int(c.action)) for c in device.commands])
    cycles = list(zip(run.seq.tolist(), run.motions.tolist(), strict=True))
    assert all(cycle in received for cycle in cycles), (cycles, device.commands)
    if jsonl_too:
        _assert_same_run(read_telemetry(tel).runs[0], run)
    else:
        assert not tel.exists()


def test_run_refuses_one_file_for_both_formats(synthetic_table, tmp_path):
    tel = tmp_path / "t.jsonl"
    with PtyDevice() as device:
        out = run_cli("run", "--model", synthetic_table, "--link", f"serial:{device.path}",
                      "--telemetry", tel, "--mcap", tmp_path / "." / "t.jsonl", timeout=PROC_TIMEOUT_S)  # fmt: skip
    assert_refused(out, "--mcap", "the same file as --telemetry")
    assert not tel.exists()


def test_without_the_mcap_extra_run_and_convert_refuse_before_writing(synthetic_table, tmp_path):
    tel, mcap = tmp_path / "t.jsonl", tmp_path / "t.mcap"
    with PtyDevice() as device:
        out = subprocess.run(
            [sys.executable, "-c", BLOCK_MCAP, "run", "--model", str(synthetic_table),
             "--link", f"serial:{device.path}", "--telemetry", str(tel), "--mcap", str(mcap)],
            capture_output=True, text=True, timeout=PROC_TIMEOUT_S, env=cli_env(),
        )  # fmt: skip
        ready, _, _ = select.select([device.master], [], [], 0)
    assert_refused(out, "pip install 'echodrive[mcap]'")
    assert not ready and not tel.exists() and not mcap.exists()
    with TelemetryWriter(tel, FIELDS) as writer:
        _drive(writer, 3)
    out = subprocess.run(
        [sys.executable, "-c", BLOCK_MCAP, "telemetry", "convert", str(tel), str(mcap)],
        capture_output=True, text=True, timeout=PROC_TIMEOUT_S, env=cli_env(),
    )  # fmt: skip
    assert_refused(out, "pip install 'echodrive[mcap]'")
    assert not mcap.exists()
    # The JSON lines still summarize without the extra.
    out = subprocess.run(
        [sys.executable, "-c", BLOCK_MCAP, "telemetry", "summarize", str(tel)],
        capture_output=True, text=True, timeout=PROC_TIMEOUT_S, env=cli_env(),
    )  # fmt: skip
    assert out.returncode == 0 and "cycles" in out.stdout, out.stderr


def test_the_foxglove_layout_shows_topics_and_fields_the_writer_writes():
    layout = json.loads((REPO / "docs" / "foxglove" / "echodrive-layout.json").read_text())
    fields = {
        **{t: mm.RANGE_DEFINITION for t in mm.SONAR_TOPICS},
        mm.MOTOR_TOPIC: mm.MOTOR_DEFINITION,
    }
    plotted = []
    for panel in layout["configById"].values():
        for path in panel.get("paths", []):
            topic, _, field = path["value"].partition(".")
            assert f" {field}" in fields[topic].split("=" * 80)[0], path
            plotted.append(topic)
    assert set(mm.SONAR_TOPICS) <= set(plotted) and mm.MOTOR_TOPIC in plotted
    assert layout["configById"]["RosOut!events"]["topicToRender"] == mm.EVENTS_TOPIC
