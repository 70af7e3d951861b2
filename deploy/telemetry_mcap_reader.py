"""Reading MCAP telemetry back into the arrays the JSON-lines reader gives.

:func:`read_mcap_telemetry` decodes the ROS 2 messages of an MCAP file that
``echodrive run --mcap`` or ``echodrive telemetry convert`` wrote (see
:mod:`echodrive.deploy.mcap_messages`) into a
:class:`~echodrive.deploy.telemetry.TelemetryLog` equal, value for value, to
what :func:`~echodrive.deploy.telemetry.read_telemetry` reads from the same
run's JSON lines; :func:`read_any_telemetry` reads either format, told
apart by the file's first bytes. An MCAP file is read whole and checked
(record CRCs, every cycle complete); a file cut short or corrupt is refused
with a message naming it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from echodrive.deploy import mcap_messages as mm
from echodrive.deploy.telemetry import (
    TelemetryFormatError,
    TelemetryLog,
    TelemetryRun,
    read_telemetry,
)
from echodrive.deploy.telemetry_mcap import EXTRA, MAGIC, RECORD_LIMIT_BYTES, is_mcap, whole_us
from echodrive.errors import EchodriveError
from echodrive.firmware_bridge.messages import NO_ECHO_MM
from echodrive.layout import ACTION_NAMES, NO_ECHO_M, NUM_SENSORS

_SONAR_INDEX = {topic: i for i, topic in enumerate(mm.SONAR_TOPICS)}


def read_any_telemetry(path: str | Path) -> TelemetryLog:
    """A telemetry file of either format: MCAP if it starts with the MCAP magic, else JSON lines."""
    return read_mcap_telemetry(path) if is_mcap(path) else read_telemetry(path)


def read_mcap_telemetry(path: str | Path) -> TelemetryLog:
    """Read an echodrive MCAP telemetry file (one run, or one part of a rotated run).

    Raises:
        TelemetryFormatError: missing, truncated (no footer: the writer did not
            finish), corrupt, or not echodrive telemetry; the message names the file.
    """
    path = Path(path)
    try:
        from mcap.exceptions import EndOfFile
        from mcap.records import Channel, Message, Metadata, Schema
        from mcap.stream_reader import StreamReader
        from mcap_ros2.decoder import DecoderFactory
    except ImportError as exc:
        raise EchodriveError(
            f"{path}: reading MCAP needs the mcap and mcap-ros2-support packages ({exc}): "
            f"pip install 'echodrive[{EXTRA}]'"
        ) from None
    collector = _Collector(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    factory = DecoderFactory()
    try:
        with path.open("rb") as fh:
            fh.seek(max(0, path.stat().st_size - len(MAGIC)))
            if fh.read() != MAGIC:
                raise EndOfFile()  # a complete file ends with the magic it starts with
            fh.seek(0)
            reader = StreamReader(fh, validate_crcs=True, record_size_limit=RECORD_LIMIT_BYTES)
            for record in reader.records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata) and record.name == mm.HEADER_METADATA:
                    collector.header = json.loads(record.metadata["header"])
                elif isinstance(record, Message):
                    channel = channels[record.channel_id]
                    decode = factory.decoder_for(
                        channel.message_encoding, schemas[channel.schema_id]
                    )
                    collector.add(channel.topic, record.log_time, decode(record.data))
    except OSError as exc:
        raise TelemetryFormatError(f"{path}: cannot read MCAP telemetry: {exc.strerror}") from None
    except TelemetryFormatError:
        raise
    except EndOfFile:
        raise TelemetryFormatError(
            f"{path}: the MCAP file ends before its footer (cut short: a crash or power cut "
            "while it was written); `mcap recover` completes it (docs/telemetry.md)"
        ) from None
    except Exception as exc:  # the parsers' many errors on bytes that are not what they claim
        raise TelemetryFormatError(
            f"{path}: corrupt MCAP telemetry ({type(exc).__name__}: {exc})"
        ) from None
    return TelemetryLog(path=path, runs=(collector.run(),), torn_lines=0)


class _Collector:
    """Gathers a file's decoded messages into the columns of one :class:`TelemetryRun`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.header: dict | None = None
        self._pending: list[tuple[int, float] | None] = [None] * NUM_SENSORS
        self._cycles: list[tuple] = []
        self._events: list[tuple[int, str, dict]] = []

    def add(self, topic: str, log_time: int, msg) -> None:
        if topic in _SONAR_INDEX:
            self._pending[_SONAR_INDEX[topic]] = (log_time, float(msg.range))
        elif topic == mm.MOTOR_TOPIC:
            ranges = self._pending
            if any(r is None or r[0] != log_time for r in ranges):
                raise TelemetryFormatError(
                    f"{self.path}: a motor command at log time {log_time} ns without the "
                    f"{NUM_SENSORS} ranges of its cycle"
                )
            self._pending = [None] * NUM_SENSORS
            q = list(msg.q_values)
            self._cycles.append(
                (
                    log_time,
                    msg.device_time_us,
                    msg.seq,
                    [r[1] for r in ranges],
                    msg.action,
                    msg.motion,
                    q,
                    msg.latency_us,
                    (msg.duty_left_permille, msg.duty_right_permille),
                )
            )
        elif topic == mm.EVENTS_TOPIC:
            self._events.append((log_time, msg.name, json.loads(msg.msg)))

    def run(self) -> TelemetryRun:
        if self.header is None:
            raise TelemetryFormatError(
                f"{self.path}: an MCAP file without echodrive's {mm.HEADER_METADATA!r} "
                "metadata (not written by echodrive)"
            )
        t0_ns = whole_us(self.header.get("started_unix_s", 0.0)) * 1000
        cycles = self._cycles
        n = len(cycles)
        ranges = np.array([c[3] for c in cycles], dtype=np.float64).reshape(n, NUM_SENSORS)
        no_echo = np.isinf(ranges)
        ranges_mm = np.where(no_echo, NO_ECHO_MM, np.rint(np.where(no_echo, 0, ranges) * 1000))
        q = np.full((n, len(ACTION_NAMES)), np.nan, dtype=np.float32)
        for i, c in enumerate(cycles):
            if c[6]:
                q[i] = c[6]
        events = tuple(
            {"type": "event", "t_s": round((t - t0_ns) / 1e9, 6), "kind": kind, **fields}
            for t, kind, fields in self._events
        )
        return TelemetryRun(
            header=self.header,
            t_s=np.array([(c[0] - t0_ns) / 1e9 for c in cycles], dtype=np.float64),
            device_time_us=np.array([c[1] for c in cycles], dtype=np.int64),
            seq=np.array([c[2] for c in cycles], dtype=np.int64),
            ranges_mm=ranges_mm.astype(np.int64),
            ranges_m=np.where(no_echo, NO_ECHO_M, ranges).astype(np.float32),
            actions=np.array([c[4] for c in cycles], dtype=np.int64),
            motions=np.array([c[5] for c in cycles], dtype=np.int64),
            duty_permille=np.array([c[8] for c in cycles], dtype=np.int64).reshape(n, 2),
            q_values=q,
            latency_us=np.array([c[7] for c in cycles], dtype=np.float64),
            events=events,
        )
