"""Telemetry as MCAP with ROS 2 messages, for Foxglove, Lichtblick and the ROS 2 tools.

:class:`McapTelemetryWriter` takes the same records as the JSON-lines
:class:`~echodrive.deploy.telemetry.TelemetryWriter` and keeps the same
file policy: rotated by size to ``FILE.rotated-N`` (an existing file at the
path is rotated away first: an MCAP file cannot be appended to), followed
to a new file when moved away behind its back, flushed and fsynced every
``fsync_period_s`` from a background thread so the loop never waits on the
SD card. Each flush closes the chunk in progress, so after a power cut
everything up to the last fsync is in the file; such a file lacks its
summary and footer, and ``mcap recover`` (docs/telemetry.md) completes it.

:func:`read_mcap_telemetry` reads a file back into the same
:class:`~echodrive.deploy.telemetry.TelemetryLog` as the JSON-lines reader,
value for value; :func:`read_any_telemetry` reads either format;
:func:`convert_to_mcap` writes an MCAP file from a JSON-lines one. The
messages are in :mod:`echodrive.deploy.mcap_messages`. ``mcap`` and
``mcap-ros2-support`` (the ``mcap`` extra) are imported only when an MCAP
file is written or read, so the bare install runs without them.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from echodrive import __version__
from echodrive.atomic import atomic_output
from echodrive.deploy import mcap_messages as mm
from echodrive.deploy.telemetry import (
    TelemetryFormatError,
    TelemetryRun,
    json_number,
    names_open_file,
    read_telemetry,
    select_runs,
    shift_rotated,
)
from echodrive.errors import EchodriveError
from echodrive.firmware_bridge.fields import MM_TO_M
from echodrive.firmware_bridge.messages import NO_ECHO_MM
from echodrive.layout import (
    DEFAULT_MOTION_DUTY_PERMILLE,
    NUM_SENSORS,
    SENSOR_ANGLES_DEG,
    Motion,
    motion_name,
)

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"  # the first bytes of every MCAP file (its specification)
EXTRA = "mcap"
#: A chunk is closed at this size even between fsyncs [bytes].
CHUNK_BYTES = 256 * 1024
#: The largest record the reader accepts [bytes]: a corrupt length cannot exhaust memory.
RECORD_LIMIT_BYTES = 256 * 1024 * 1024


def mcap_libraries():
    """The mcap writer and ROS 2 encoder, or an error naming the extra that installs them."""
    try:
        from mcap.writer import CompressionType, Writer
        from mcap_ros2._dynamic import serialize_dynamic
    except ImportError as exc:
        raise EchodriveError(
            f"MCAP telemetry needs the mcap and mcap-ros2-support packages ({exc}): "
            f"pip install 'echodrive[{EXTRA}]'"
        ) from None
    return Writer, CompressionType, serialize_dynamic


def is_mcap(path: str | Path) -> bool:
    """True if the file starts with the MCAP magic (False if it is missing or shorter)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


def whole_us(t_s: float) -> int:
    """A time [s] in whole microseconds, rounded as the JSON-lines writer prints it."""
    return round(float(f"{t_s:.6f}") * 1e6)


def _recorded_q(q_values: Sequence[float] | None) -> list[float]:
    """Q-values as the JSON-lines file records them: 7 significant digits, NaN if not finite."""
    if q_values is None:
        return []
    out = []
    for v in q_values:
        text = json_number(float(v))
        out.append(float("nan") if text == "null" else float(text))
    return out


class _McapFile:
    """One MCAP file being written: its schemas, the run's header and the records."""

    def __init__(self, fh, header: dict) -> None:
        Writer, CompressionType, serialize_dynamic = mcap_libraries()
        self._writer = Writer(fh, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._writer.start(profile=mm.PROFILE, library=f"echodrive {__version__}")
        self._channels: dict[str, tuple[int, object]] = {}
        schemas = {}
        for name, text in mm.SCHEMAS:
            encoder = serialize_dynamic(name, text)[name]
            schemas[name] = (self._writer.register_schema(name, "ros2msg", text.encode()), encoder)
        topics = [(t, mm.RANGE_TYPE) for t in mm.SONAR_TOPICS]
        topics += [
            (mm.MOTOR_TOPIC, mm.MOTOR_TYPE),
            (mm.EVENTS_TOPIC, mm.LOG_TYPE),
            (mm.TF_STATIC_TOPIC, mm.TF_TYPE),
        ]
        for topic, kind in topics:
            schema_id, encoder = schemas[kind]
            channel = self._writer.register_channel(topic, "cdr", schema_id)
            self._channels[topic] = (channel, encoder)
        self._writer.add_metadata(mm.HEADER_METADATA, {"header": json.dumps(header)})
        started = header.get("started_unix_s", 0.0)
        self._t0_ns = whole_us(started) * 1000
        angles = header.get("sensor_angles_deg")
        if not (isinstance(angles, list) and len(angles) == NUM_SENSORS):
            angles = SENSOR_ANGLES_DEG
        self._put(mm.TF_STATIC_TOPIC, self._t0_ns, mm.tf_static_message(self._t0_ns, angles))
        # The duty of each Motion, as the runtime sent it; a run without the table
        # in its header (one continued from a rotated file) shows the defaults.
        table = header.get("wire_duty_permille")
        self._duty = (
            [tuple(d) for d in table] if isinstance(table, list) else DEFAULT_MOTION_DUTY_PERMILLE
        )

    def _put(self, topic: str, t_ns: int, message: dict) -> None:
        channel, encoder = self._channels[topic]
        self._writer.add_message(channel, log_time=t_ns, data=encoder(message), publish_time=t_ns)

    def cycle(self, t_s, device_time_us, seq, ranges_mm, action, q_values, latency_us, motion,
              duty=None):  # fmt: skip
        """One cycle's seven ranges and its motor command, all stamped with its time.

        ``q_values`` are as recorded (empty: none); a reading outside the sensor's
        range (only in a foreign or hand-edited file) is written as ``mm / 1000``.
        """
        t_ns = self._t0_ns + whole_us(t_s) * 1000
        for i, mm_ in enumerate(ranges_mm):
            range_m = float("inf") if mm_ == NO_ECHO_MM else MM_TO_M.get(mm_, mm_ / 1000.0)
            self._put(mm.SONAR_TOPICS[i], t_ns, mm.range_message(t_ns, i, range_m))
        motion = int(action) if motion is None else int(motion)
        if duty is None:
            duty = self._duty[motion] if 0 <= motion < len(self._duty) else (0, 0)
        left, right = duty
        self._put(
            mm.MOTOR_TOPIC,
            t_ns,
            {
                "header": {"stamp": mm.stamp(t_ns), "frame_id": mm.BASE_FRAME},
                "device_time_us": int(device_time_us),
                "seq": int(seq),
                "action": int(action),
                "action_name": motion_name(int(action)),
                "motion": motion,
                "motion_name": motion_name(motion),
                "duty_left_permille": int(left),
                "duty_right_permille": int(right),
                "q_values": q_values,
                "latency_us": round(float(latency_us), 1),
            },
        )

    def event(self, t_s: float, kind: str, fields: dict) -> None:
        t_ns = self._t0_ns + whole_us(t_s) * 1000
        message = {
            "stamp": mm.stamp(t_ns),
            "level": mm.LOG_WARN if kind in mm.WARNING_EVENTS else mm.LOG_INFO,
            "name": kind,
            "msg": json.dumps(fields, separators=(",", ":")),
            "file": "",
            "function": "",
            "line": 0,
        }
        self._put(mm.EVENTS_TOPIC, t_ns, message)

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the file object."""
        self._writer.flush()

    def finish(self) -> None:
        """Write the summary and the footer: the file is complete."""
        self._writer.finish()


class McapTelemetryWriter:
    """Writes a run's telemetry to an MCAP file; the interface of ``TelemetryWriter``.

    The loop only queues its records; the background thread encodes them
    (a few hundred microseconds a cycle in pure Python), writes, flushes and
    fsyncs every ``fsync_period_s``. An error there (a full disk) is raised
    by the loop's next write, as the JSON-lines writer's own would be.

    Args:
        path: the ``.mcap`` file; an existing MCAP file there is rotated away,
            anything else is refused.
        header: the run's header record (``TelemetryWriter.header``, or
            :func:`~echodrive.deploy.telemetry.run_header` without one).
        fsync_period_s: write, flush and fsync this often [s]; 0: each
            record at once, in the caller's thread.
        max_bytes: rotate when the file reaches this size [bytes]; 0 never.
        keep_files: rotated files kept (``FILE.rotated-1`` .. ``-keep_files``).
    """

    def __init__(
        self,
        path: str | Path,
        header: dict,
        *,
        fsync_period_s: float = 1.0,
        max_bytes: int = 0,
        keep_files: int = 3,
    ) -> None:
        mcap_libraries()  # a missing extra is reported before any file is touched
        self.path = Path(path)
        self.header = header
        self.t0_monotonic_s = float(header.get("t0_monotonic_s", time.monotonic()))
        self.part = 1
        self._max_bytes = max_bytes
        self._keep_files = keep_files
        self._every_record = fsync_period_s <= 0.0
        self._queue: collections.deque[tuple] = collections.deque()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._reopen = threading.Event()
        self._failed: BaseException | None = None
        self._closed = False
        with self._lock:
            self._open_locked()
        self._thread: threading.Thread | None = None
        if not self._every_record:
            self._thread = threading.Thread(
                target=self._write_loop, args=(fsync_period_s,), name="mcap-writer", daemon=True
            )
            self._thread.start()

    def now_s(self) -> float:
        """Host time of this run [s]: monotonic seconds since the header's clock."""
        return time.monotonic() - self.t0_monotonic_s

    def write_cycle(
        self,
        t_s,
        device_time_us,
        seq,
        ranges_mm,
        action,
        q_values,
        latency_us,
        motion=None,
        duty_permille=None,
    ) -> None:
        """One control cycle (the arguments of ``TelemetryWriter.write_cycle``)."""
        ranges = tuple(ranges_mm)
        q = None if q_values is None else tuple(map(float, q_values))
        duty = None if motion != Motion.MANUAL or duty_permille is None else tuple(duty_permille)
        self._put(("cycle", t_s, device_time_us, seq, ranges, action, q, latency_us, motion, duty))

    def write_event(self, t_s: float, kind: str, **fields) -> None:
        self._put(("event", t_s, kind, fields))

    def request_reopen(self) -> None:
        """Start a new file at the path if it was moved away (SIGUSR1); signal-safe."""
        self._reopen.set()

    def _put(self, record: tuple) -> None:
        if self._failed is not None:
            raise self._failed
        if self._closed:
            raise TelemetryFormatError(f"{self.path}: the MCAP writer is closed")
        self._queue.append(record)
        if self._every_record:
            with self._lock:
                self._drain_locked()
                self._file.flush()
                os.fsync(self._fh.fileno())

    def _drain_locked(self) -> None:
        """Encode and write every queued record, rotating and reopening as due."""
        if self._reopen.is_set() or self._moved_locked():
            self._reopen.clear()
            if self._moved_locked():
                self._next_part_locked(rotate=False)
        while self._queue:
            record = self._queue.popleft()
            if record[0] == "cycle":
                _, t_s, device_time_us, seq, ranges, action, q, latency_us, motion, duty = record
                q = _recorded_q(q)
                self._file.cycle(
                    t_s, device_time_us, seq, ranges, action, q, latency_us, motion, duty
                )
            else:
                self._file.event(*record[1:])
            if self._max_bytes and self._fh.tell() >= self._max_bytes:
                self._next_part_locked(rotate=True)

    def _open_locked(self) -> None:
        """Rotate away what is at the path (only an MCAP file), open it, write the header."""
        if self.path.exists() and self.path.stat().st_size > 0:
            if not is_mcap(self.path):
                raise TelemetryFormatError(
                    f"{self.path}: exists and is not an MCAP file; refusing to replace it "
                    "(give --mcap a new or MCAP file)"
                )
            shift_rotated(self.path, self._keep_files)
        try:
            self._fh = open(self.path, "wb")  # noqa: SIM115
        except OSError as exc:
            raise TelemetryFormatError(
                f"{self.path}: cannot open the MCAP telemetry file: {exc.strerror}"
            ) from None
        header = self.header if self.part == 1 else {**self.header, "part": self.part}
        self._file = _McapFile(self._fh, header)

    def _moved_locked(self) -> bool:
        return not names_open_file(self.path, self._fh.fileno())

    def _next_part_locked(self, *, rotate: bool) -> None:
        """Complete the open file and go on in a new one at the path (the run's next part)."""
        self._finish_locked()
        if rotate:
            shift_rotated(self.path, self._keep_files)
        self.part += 1
        self._open_locked()

    def _finish_locked(self) -> None:
        try:
            self._file.finish()
            self._fh.flush()
            os.fsync(self._fh.fileno())
        finally:
            self._fh.close()

    def _write_loop(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            try:
                with self._lock:
                    if self._closed:
                        return
                    self._drain_locked()
                    self._file.flush()
                    fd = os.dup(self._fh.fileno())  # a rotation may close the file meanwhile
                try:
                    os.fsync(fd)  # outside the lock: close() need not wait for the SD card
                finally:
                    os.close(fd)
            except Exception as exc:  # raised by the loop's next write
                log.error("MCAP telemetry %s failed: %s", self.path, exc)
                self._failed = exc
                return

    def close(self) -> None:
        """Write what is queued, complete the file (summary, footer), fsync, close; idempotent."""
        if not hasattr(self, "_file"):
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                if self._failed is None:
                    self._drain_locked()
            finally:
                self._finish_locked()

    def __enter__(self) -> McapTelemetryWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def convert_to_mcap(source: str | Path, out: str | Path, run: int | None = None) -> list[Path]:
    """Write the runs of a JSON-lines telemetry file as MCAP files; the paths written.

    One run goes to ``out``; several (one file may hold several runs) to
    ``OUT.run-K.mcap`` each, unless ``run`` (1-based; -1 = the last) picks one.
    Each file is written whole or not at all.
    """
    mcap_libraries()
    runs = select_runs(read_telemetry(source), run)
    out = Path(out)
    if len(runs) == 1:
        paths = [out]
    else:
        paths = [out.with_name(f"{out.stem}.run-{k}{out.suffix}") for k in range(1, len(runs) + 1)]
    for r, path in zip(runs, paths, strict=True):
        try:
            with atomic_output(path) as fh:
                _write_run(_McapFile(fh, r.header), r)
        except OSError as exc:
            raise TelemetryFormatError(f"{path}: cannot write MCAP: {exc.strerror}") from None
    return paths


def _write_run(file: _McapFile, run: TelemetryRun) -> None:
    """A run's cycles and events, in time order, then the file's summary and footer."""
    order = sorted(
        [(float(t), 1, i) for i, t in enumerate(run.t_s)]
        + [(float(e.get("t_s", 0.0)), 0, i) for i, e in enumerate(run.events)]
    )
    for _, is_cycle, i in order:
        if is_cycle:
            q = run.q_values[i]
            file.cycle(
                float(run.t_s[i]),
                int(run.device_time_us[i]),
                int(run.seq[i]),
                run.ranges_mm[i].tolist(),
                int(run.actions[i]),
                [] if np.isnan(q).all() else q.tolist(),
                float(run.latency_us[i]),
                int(run.motions[i]),
                tuple(run.duty_permille[i].tolist()),
            )
        else:
            event = run.events[i]
            fields = {k: v for k, v in event.items() if k not in ("type", "t_s", "kind")}
            file.event(float(event.get("t_s", 0.0)), str(event.get("kind")), fields)
    file.finish()
