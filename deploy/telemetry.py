"""Per-cycle telemetry of the on-car runtime: an append-only JSON-lines file.

Every line is one JSON object with a ``type``: a ``header`` opens each run
(one file may hold several runs, e.g. across systemd restarts), then one
``cycle`` record per control cycle and an ``event`` record for each watchdog
trip, resume, lost link, reconnect or invalid frame. Lines reach the kernel
as they are written (line buffering) and are fsynced every
``fsync_period_s`` from a background thread, so the loop never waits on the
SD card. After a power cut everything up to the last fsync is on disk and a
torn last line is skipped by the reader (also one before a later run's
header: the writer starts each run on a fresh line).

The writer rotates its own file by size (FILE -> FILE.rotated-1 ->
FILE.rotated-2 ..., the oldest deleted: names logrotate never makes, so
neither deletes the other's files); the new file starts with the run's header
again, marked with its ``part``, so every file reads on its own. A file moved
away behind the writer's back (``mv``, logrotate's default) is noticed within
a second, or at once after :meth:`TelemetryWriter.request_reopen` (SIGUSR1),
and writing goes on in a new file at the path. A writer only appends to a file
that is empty or already holds telemetry records (a header, or the records of
a run whose header was rotated away, as ``logrotate copytruncate`` leaves it),
so a wrong ``--telemetry`` path cannot damage another file. The summary and
the plot are in :mod:`echodrive.deploy.telemetry_report`; the format is in
docs/runtime.md.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from echodrive.atomic import fsync_folder
from echodrive.errors import ConfigError, EchodriveError
from echodrive.firmware_bridge.fields import MM_TO_M
from echodrive.layout import ACTION_NAMES, DEFAULT_MOTION_DUTY_PERMILLE, NUM_SENSORS, Motion

log = logging.getLogger(__name__)

FORMAT_NAME = "echodrive-telemetry"
FORMAT_VERSION = 1
HEADER_PREFIX = b'{"type":"header"'  # how every header line starts (compact JSON)
RECORD_TYPES = frozenset({"header", "cycle", "event"})
#: Header key of the run the reader makes of records whose header is in an
#: earlier, rotated file (a file truncated by ``logrotate copytruncate``).
CONTINUED_KEY = "continued"


class TelemetryFormatError(EchodriveError):
    """A telemetry file is missing, foreign or corrupt before its last line."""


def json_number(x: float) -> str:
    """A float as a JSON number (``null`` where it is not finite)."""
    return f"{x:.7g}" if math.isfinite(x) else "null"


def _record_type(line: str | bytes) -> str | None:
    """The ``type`` of a telemetry record line, or None if the line is not one."""
    try:
        record = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    kind = record.get("type") if isinstance(record, dict) else None
    return kind if kind in RECORD_TYPES else None


def _is_header(line: str | bytes) -> bool:
    return _record_type(line) == "header"


def _check_appendable(path: Path) -> bool:
    """Refuse to append to a file that is not telemetry; True if its last line is torn.

    Telemetry is a file whose first line is a record (a header, or after a
    ``copytruncate`` a cycle or event), or whose second one is (the first cut
    by the truncation), or that starts with a header torn by a power cut.
    """
    if not path.exists() or path.stat().st_size == 0:
        return False
    with path.open("rb") as fh:
        first = fh.readline(1 << 16)
        second = fh.readline(1 << 16)
        fh.seek(-1, os.SEEK_END)
        torn = fh.read(1) != b"\n"
    ours = (
        first.startswith(HEADER_PREFIX)
        or _record_type(first) is not None
        or (first.endswith(b"\n") and _record_type(second) is not None)
    )
    if not ours:
        raise TelemetryFormatError(
            f"{path}: exists and is not an echodrive telemetry file; refusing to append "
            "to it (give --telemetry a new or telemetry file)"
        )
    return torn


def rotated_path(path: Path, index: int) -> Path:
    """The ``index``-th file the writer rotated away (1 = the most recent): ``FILE.rotated-1``.

    Not ``FILE.1``: that is logrotate's name, and each would delete the other's.
    """
    return path.with_name(f"{path.name}.rotated-{index}")


class TelemetryWriter:
    """Appends telemetry records to ``path``; one writer per run.

    Args:
        path: the ``.jsonl`` file; created if missing, appended to otherwise.
        header: JSON-ready facts about the run (model, link, car), stored in
            the header record (:attr:`header`, with the format and the clocks).
        fsync_period_s: how often a background thread fsyncs [s]; 0 fsyncs
            after every record (strongest, slowest).
        max_bytes: rotate the file when it reaches this size [bytes]; 0 never.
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
        self.path = Path(path)
        self.t0_monotonic_s = time.monotonic()
        self.part = 1  # files this run has written to, counting the current one
        self._max_bytes = max_bytes
        self._keep_files = keep_files
        self._fsync_every_record = fsync_period_s <= 0.0
        self._stop = threading.Event()
        self._reopen = threading.Event()  # set from a signal handler: no lock taken there
        self._stay_put = False  # a reopen failed: stay with the moved file until asked again
        self._lock = threading.Lock()
        self.header = run_header(header, self.t0_monotonic_s)
        with self._lock:
            if self._max_bytes and _size(self.path) >= self._max_bytes:
                shift_rotated(
                    self.path, self._keep_files
                )  # full with earlier runs: this one starts a fresh file
            self._open_locked()
        self._thread: threading.Thread | None = None
        if not self._fsync_every_record:
            self._thread = threading.Thread(
                target=self._fsync_loop, args=(fsync_period_s,), name="telemetry-fsync", daemon=True
            )
            self._thread.start()

    def now_s(self) -> float:
        """Host time of this run [s]: monotonic seconds since the header."""
        return time.monotonic() - self.t0_monotonic_s

    def write_cycle(
        self,
        t_s: float,
        device_time_us: int,
        seq: int,
        ranges_mm: Sequence[int],
        action: int,
        q_values: Sequence[float] | None,
        latency_us: float,
        motion: int | None = None,
        duty_permille: tuple[int, int] | None = None,
    ) -> None:
        """One control cycle: the frame acted on, the decision and its latency.

        ``action`` is the policy's; ``motion`` the Motion sent, written only
        where it differs (a recovery manoeuvre took over).
        """
        q = (
            "null"
            if q_values is None
            else "[" + ",".join(json_number(float(v)) for v in q_values) + "]"
        )
        extra = "" if motion is None or motion == action else f',"motion":{int(motion)}'
        if motion == Motion.MANUAL and duty_permille is not None:
            extra += f',"duty":[{int(duty_permille[0])},{int(duty_permille[1])}]'
        self._write(
            f'{{"type":"cycle","t_s":{t_s:.6f},"device_time_us":{device_time_us},'
            f'"seq":{seq},"ranges_mm":[{",".join(map(str, ranges_mm))}],'
            f'"action":{int(action)}{extra},"q_values":{q},"latency_us":{latency_us:.1f}}}\n'
        )

    def write_event(self, t_s: float, kind: str, **fields) -> None:
        """A rare event (watchdog_trip, watchdog_clear, link_lost, reconnected, ...)."""
        record = {"type": "event", "t_s": round(t_s, 6), "kind": kind, **fields}
        self._write(json.dumps(record, separators=(",", ":")) + "\n")

    def request_reopen(self) -> None:
        """Reopen the path before the next record (SIGUSR1 after a rotation); signal-safe."""
        self._reopen.set()

    def _write(self, line: str) -> None:
        with self._lock:
            if self._reopen.is_set() or (self._fsync_every_record and self._moved_locked()):
                self._reopen_locked()
            self._fh.write(line)
            if self._fsync_every_record:
                os.fsync(self._fh.fileno())
            self._bytes += len(line)  # JSON is ASCII: characters are bytes
            if self._max_bytes and self._bytes >= self._max_bytes:
                # Measured again: a copytruncate behind our back may have emptied it.
                self._bytes = os.fstat(self._fh.fileno()).st_size
                if self._bytes >= self._max_bytes:
                    self._rotate_locked()

    def _open_locked(self) -> None:
        """Open ``path`` for appending (checked first) and write this run's header to it."""
        try:
            torn = _check_appendable(self.path)
            self._fh = open(self.path, "a", buffering=1, encoding="utf-8")  # noqa: SIM115
        except OSError as exc:
            raise TelemetryFormatError(
                f"{self.path}: cannot open telemetry file for appending: {exc.strerror}"
            ) from None
        self._bytes = os.fstat(self._fh.fileno()).st_size
        if torn:
            self._fh.write("\n")  # the torn record keeps its own line; ours starts clean
        header = self.header if self.part == 1 else {**self.header, "part": self.part}
        line = json.dumps(header, separators=(",", ":")) + "\n"
        self._fh.write(line)
        self._bytes += len(line) + torn

    def _rotate_locked(self) -> None:
        """Close FILE, shift the rotated files and go on in a fresh FILE (the next part)."""
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        shift_rotated(self.path, self._keep_files)
        self.part += 1
        self._open_locked()

    def _moved_locked(self) -> bool:
        """True if the path no longer names the open file (moved or deleted)."""
        return not self._stay_put and not names_open_file(self.path, self._fh.fileno())

    def _reopen_locked(self) -> None:
        """Finish the open file and go on at the path (a fresh file: the next part)."""
        self._reopen.clear()
        self._stay_put = False
        if not self._moved_locked():
            return  # a SIGUSR1 with nothing moved: keep appending
        old, old_bytes = self._fh, self._bytes
        old.flush()
        os.fsync(old.fileno())
        self.part += 1
        try:
            self._open_locked()
        except TelemetryFormatError as exc:  # the car drives on; records go where they went
            self._fh, self._bytes, self.part = old, old_bytes, self.part - 1
            self._stay_put = True
            log.warning("telemetry: %s was moved away but cannot be reopened: %s", self.path, exc)
            return
        old.close()
        log.info("telemetry: %s was moved away; writing on in a new file there", self.path)

    def _fsync_loop(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            with self._lock:
                if self._fh.closed:
                    return
                if self._reopen.is_set() or self._moved_locked():
                    self._reopen_locked()  # fsynced the old file; the new one is next time
                    continue
                fd = self._fh.fileno()
            try:
                os.fsync(fd)  # outside the lock: the loop keeps writing meanwhile
            except OSError as exc:
                if exc.errno != errno.EBADF:  # EBADF: rotated meanwhile; the next one fsyncs
                    raise

    def close(self) -> None:
        """Flush, fsync and close; safe to call twice."""
        if not hasattr(self, "_fh"):
            return  # the file never opened
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        with self._lock:
            if not self._fh.closed:
                try:
                    self._fh.flush()
                    os.fsync(self._fh.fileno())
                finally:  # a full disk still releases the file
                    self._fh.close()

    def __enter__(self) -> TelemetryWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run_header(fields: dict, t0_monotonic_s: float) -> dict:
    """The header record of a run that starts now, its clock at ``t0_monotonic_s`` [s]."""
    return {
        "type": "header",
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "started_unix_s": round(time.time(), 6),
        "t0_monotonic_s": round(t0_monotonic_s, 6),
        **fields,
    }


def shift_rotated(path: Path, keep_files: int) -> None:
    """FILE -> FILE.rotated-1 -> -2 ... ; the oldest kept file is replaced (deleted)."""
    try:
        for index in range(keep_files, 0, -1):
            source = path if index == 1 else rotated_path(path, index - 1)
            if source.exists():
                os.replace(source, rotated_path(path, index))
        fsync_folder(path.parent)  # a power cut must not undo a rotation
    except OSError as exc:
        raise TelemetryFormatError(
            f"{path}: cannot rotate the telemetry file: {exc.strerror}"
        ) from None


def names_open_file(path: Path, fd: int) -> bool:
    """True if ``path`` still names the open file ``fd`` (not moved away or deleted)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    mine = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (mine.st_dev, mine.st_ino)


def _size(path: Path) -> int:
    """The file's size [bytes]; 0 if it does not exist."""
    try:
        return path.stat().st_size
    except FileNotFoundError:
        return 0


@dataclass(frozen=True)
class TelemetryRun:
    """One run read back from a telemetry file, as arrays (one row per cycle)."""

    header: dict
    t_s: np.ndarray  # [s] (N,) float64, host monotonic since the header
    device_time_us: np.ndarray  # [us] (N,) int64, the device's clock (uint32, wraps)
    seq: np.ndarray  # (N,) int64, sensor frame sequence numbers
    ranges_mm: np.ndarray  # [mm] (N, 7) int64, the readings as recorded, no-echo as NO_ECHO_MM
    ranges_m: np.ndarray  # [m] (N, 7) float32, no-echo as NO_ECHO_M
    actions: np.ndarray  # (N,) int64, Action values: the policy's choices
    motions: np.ndarray  # (N,) int64, Motion values: what was sent (a manoeuvre or the action)
    duty_permille: np.ndarray  # [permille] (N, 2) int64, (left, right) on the wire
    q_values: np.ndarray  # (N, 4) float32, NaN where not recorded
    latency_us: np.ndarray  # [us] (N,) float64, frame received -> command sent
    events: tuple[dict, ...]


@dataclass(frozen=True)
class TelemetryLog:
    """A whole telemetry file: its runs, and how many torn records were skipped."""

    path: Path
    runs: tuple[TelemetryRun, ...]
    torn_lines: int  # records cut by a power cut or crash: the file's last, or a run's last


def read_telemetry(path: str | Path) -> TelemetryLog:
    """Read a telemetry file, skipping torn records (a power cut mid-write).

    A record is torn if it does not parse and is the file's first or last
    line or the line before a run header. Anything else that does not parse is
    corruption. Records before the first header (their header was rotated
    away) form a run whose header says ``continued``.

    Raises:
        TelemetryFormatError: missing file, a foreign header or version, or a
            corrupt line (the message names the line).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise TelemetryFormatError(f"{path}: cannot read telemetry: {exc.strerror}") from None
    lines = text.split("\n")
    if lines[-1] == "":  # a complete file ends with a newline
        lines.pop()
    runs: list[tuple[dict, list[dict], list[dict]]] = []
    torn = 0
    for number, line in enumerate(lines, start=1):
        try:
            record = json.loads(line)
            kind = record["type"]
        except (json.JSONDecodeError, KeyError, TypeError):
            if number in (1, len(lines)) or _is_header(lines[number]):
                torn += 1
                continue
            raise TelemetryFormatError(f"{path}:{number}: not a telemetry record") from None
        if kind == "header":
            if record.get("format") != FORMAT_NAME or record.get("version") != FORMAT_VERSION:
                raise TelemetryFormatError(
                    f"{path}:{number}: not {FORMAT_NAME} version {FORMAT_VERSION} "
                    f"(format={record.get('format')!r}, version={record.get('version')!r})"
                )
            runs.append((record, [], []))
        elif kind not in ("cycle", "event"):
            raise TelemetryFormatError(f"{path}:{number}: unknown record type {kind!r}")
        elif not runs:
            runs.append(({"type": "header", CONTINUED_KEY: True}, [], []))
        if kind == "cycle":
            runs[-1][1].append(record)
        elif kind == "event":
            runs[-1][2].append(record)
    if not runs:
        raise TelemetryFormatError(f"{path}: no telemetry header (empty or foreign file)")
    try:
        built = tuple(_run_arrays(h, c, e) for h, c, e in runs)
    except (KeyError, TypeError, ValueError) as exc:
        raise TelemetryFormatError(f"{path}: cycle record with a bad field: {exc}") from None
    return TelemetryLog(path=path, runs=built, torn_lines=torn)


def select_runs(log: TelemetryLog, run: int | None) -> list[TelemetryRun]:
    """Every run of a telemetry file, or only run ``run`` (1-based; -1 = the last)."""
    runs = list(log.runs)
    if run is None:
        return runs
    if not (1 <= run <= len(runs) or -len(runs) <= run <= -1):
        raise ConfigError(f"--run {run}: {log.path} holds runs 1..{len(runs)}")
    return [runs[run - 1 if run > 0 else run]]


def _ranges_m(ranges_mm: np.ndarray) -> np.ndarray:
    """Recorded readings [mm] -> float32 metres, converted as the runtime converted them.

    Values the runtime never records (outside the sensor's range) still read
    as ``mm / 1000``, so a foreign or hand-edited file can be inspected.
    """
    values, index = np.unique(ranges_mm, return_inverse=True)
    metres = [MM_TO_M.get(mm, mm / 1000.0) for mm in values.tolist()]
    return np.asarray(metres, dtype=np.float32)[index].reshape(ranges_mm.shape)


def _duties(header: dict, cycles: list[dict], motions: np.ndarray) -> np.ndarray:
    """Each cycle's duties: recorded (MANUAL), or the header's table for its motion.

    A run whose header is in an earlier file has no table: the defaults stand in.
    """
    table = header.get("wire_duty_permille") or DEFAULT_MOTION_DUTY_PERMILLE
    out = np.zeros((len(cycles), 2), dtype=np.int64)
    for i, (c, motion) in enumerate(zip(cycles, motions.tolist(), strict=True)):
        if "duty" in c:
            out[i] = c["duty"]
        elif 0 <= motion < len(table):
            out[i] = table[motion]
    return out


def _run_arrays(header: dict, cycles: list[dict], events: list[dict]) -> TelemetryRun:
    n = len(cycles)
    ranges_mm = np.array([c["ranges_mm"] for c in cycles], dtype=np.int64).reshape(n, NUM_SENSORS)
    motions = np.array([c.get("motion", c["action"]) for c in cycles], dtype=np.int64)
    q = np.full((n, len(ACTION_NAMES)), np.nan, dtype=np.float32)
    for i, c in enumerate(cycles):
        if c["q_values"] is not None:
            q[i] = [np.nan if v is None else v for v in c["q_values"]]
    return TelemetryRun(
        header=header,
        t_s=np.array([c["t_s"] for c in cycles], dtype=np.float64),
        device_time_us=np.array([c["device_time_us"] for c in cycles], dtype=np.int64),
        seq=np.array([c["seq"] for c in cycles], dtype=np.int64),
        ranges_mm=ranges_mm,
        ranges_m=_ranges_m(ranges_mm),
        actions=np.array([c["action"] for c in cycles], dtype=np.int64),
        motions=motions,
        duty_permille=_duties(header, cycles, motions),
        q_values=q,
        latency_us=np.array([c["latency_us"] for c in cycles], dtype=np.float64),
        events=tuple(events),
    )
