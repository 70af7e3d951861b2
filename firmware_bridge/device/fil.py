"""The firmware-in-the-loop harness as a Python object: its world channel, typed.

``fil_harness`` (``firmware/fil/``) runs the firmware ELF on simavr and
talks to its world over stdin/stdout, one ASCII record per line
(docs/firmware.md, "Firmware in the loop"). :class:`FilHarness` starts it,
reads its announcement, writes world records (:meth:`~FilHarness.step`,
:meth:`~FilHarness.wait_for_host`, :meth:`~FilHarness.quiesce`) and parses
everything it reports into the dataclasses below, kept in order in
:attr:`~FilHarness.records`. A host on the harness's pty is the caller's: pass
anything with ``fileno()`` and ``serve()`` and it is served while the
harness runs.
"""

from __future__ import annotations

import os
import select
import subprocess
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from echodrive.errors import EchodriveError
from echodrive.firmware_bridge.device.announce import Announcement
from echodrive.firmware_bridge.wire import LinkKind

__all__ = [
    "ABSENT_MM",
    "LONG_NO_ECHO_MM",
    "NO_ECHO_MM",
    "STATUS_FIELDS",
    "STUCK_HIGH_MM",
    "UNPLUGGED_MM",
    "Command",
    "DeviceFrame",
    "FilHarness",
    "HarnessError",
    "Lost",
    "Motion",
    "Overrun",
    "Period",
    "Presence",
    "Probe",
    "Quiesced",
    "Rejected",
    "Reset",
    "TornWrite",
    "Trigger",
]

# World ranges beyond the valid mm (FIL_RANGE_* in firmware/fil/fil.h).
NO_ECHO_MM = 0xFFFF  # the ping gets no echo (the module's 38 ms pulse)
ABSENT_MM = 0xFFFE  # the module misses the trigger: no echo pulse at all
UNPLUGGED_MM = 0xFFFD  # nothing on the line: it reads the pull-up, or floats
STUCK_HIGH_MM = 0xFFFC  # the module holds its line high
LONG_NO_ECHO_MM = 0xFFFB  # a clone's no-echo pulse of 130 ms
#: The DEVICE_STATUS fields an ``F`` record carries, in its order.
STATUS_FIELDS = (
    "watchdog", "fault_flags", "crc_errors", "framing_errors", "commands_received",
    "reset_cause", "max_held_sweeps", "unknown_motions",
)  # fmt: skip
STARTUP_TIMEOUT_S = 30.0  # [s] harness start to announcement (the AVR boots in ~0.2 ms)
RECORD_TIMEOUT_S = 60.0  # [s] wall clock for one awaited record, generous for a loaded machine


class HarnessError(EchodriveError):
    """The harness exited, went silent or wrote something that is not a record."""


@dataclass(frozen=True)
class Period:
    """``D``: the end of control period ``index``, the motor pins read back."""

    index: int
    t_us: int  # [us] AVR time at the period's end, (index + 1) * 100000
    left: float  # [permille] signed duty of the last PWM cycle (or the constant level)
    right: float
    left_mean: float  # [permille] signed duty averaged over the whole period
    right_mean: float
    resets: int  # AVR resets so far


@dataclass(frozen=True)
class Motion:
    """``M``: a channel's duty or direction changed (two equal PWM cycles, or a level)."""

    t_us: int
    left: float  # [permille]
    right: float


@dataclass(frozen=True)
class Trigger:
    """``T``: the firmware fired a slot's HC-SR04s (the trigger pulse ended)."""

    t_us: int
    slot: int


@dataclass(frozen=True)
class Reset:
    """``B``: the AVR was reset (its hardware watchdog)."""

    t_us: int


@dataclass(frozen=True)
class DeviceFrame:
    """``F``: a frame the firmware sent; ``heard`` if a host got all of it.

    DEVICE_STATUS frames (type 4) carry ``status``, the values of :data:`STATUS_FIELDS`.
    """

    t_us: int
    type: int
    seq: int
    heard: bool
    status: tuple[int, ...] = ()


@dataclass(frozen=True)
class Command:
    """``C``: a valid host frame went into the AVR's UART, as the firmware's codec read it.

    ``fields`` is (action, answers_seq, left, right) for MOTOR_COMMAND, (uptime_ms,) for HEARTBEAT.
    """

    t_us: int
    type: int
    seq: int
    fields: tuple[int, ...]


@dataclass(frozen=True)
class Rejected:
    """``X``: a host frame the firmware's codec drops; ``reason`` is its ``enum ed_reject``."""

    t_us: int
    reason: int


@dataclass(frozen=True)
class Presence:
    """``P``: a host began (True) or stopped (False) hearing the device."""

    t_us: int
    hears: bool


@dataclass(frozen=True)
class Lost:
    """``L``: lockstep, no answer to sensor frame ``seq`` within the reply timeout."""

    t_us: int
    seq: int


@dataclass(frozen=True)
class Quiesced:
    """``Q``: the harness took in the last bytes of a host that left."""

    t_us: int


@dataclass(frozen=True)
class TornWrite:
    """``W``: a 16-bit Timer1 write committed another high byte than the one written.

    ``reg`` is 0 TCNT1, 1 ICR1, 2 OCR1A, 3 OCR1B: an interrupt read TCNT1
    between the two byte stores and overwrote the shared TEMP byte.
    """

    t_us: int
    reg: int
    written: int
    committed: int


@dataclass(frozen=True)
class Probe:
    """``K``: the race probe fired, an echo edge at the high-byte store of ``reg``."""

    t_us: int
    reg: int


@dataclass(frozen=True)
class Overrun:
    """``O``: with ``--uart line``, a host byte found the AVR's receive buffer full."""

    t_us: int
    total: int  # bytes lost so far


Record = (
    Period
    | Motion
    | Trigger
    | Reset
    | DeviceFrame
    | Command
    | Rejected
    | Presence
    | Lost
    | Quiesced
    | TornWrite
    | Probe
    | Overrun
)


def parse_record(line: str) -> Record:
    """One harness output line as its record; HarnessError if it is not one."""
    kind, *f = line.split() or ("",)
    try:
        if kind == "D":
            return Period(int(f[0]), int(f[1]), *map(float, f[2:6]), int(f[6]))
        if kind == "M":
            return Motion(int(f[0]), float(f[1]), float(f[2]))
        n = [int(x) for x in f]
        if kind == "T":
            return Trigger(n[0], n[1])
        if kind == "B":
            return Reset(n[0])
        if kind == "F":
            return DeviceFrame(n[0], n[1], n[2], bool(n[3]), tuple(n[4:]))
        if kind == "C":
            return Command(n[0], n[1], n[2], tuple(n[3:]))
        if kind == "X":
            return Rejected(n[0], n[1])
        if kind == "P":
            return Presence(n[0], bool(n[1]))
        if kind == "L":
            return Lost(n[0], n[1])
        if kind == "Q":
            return Quiesced(n[0])
        if kind == "W":
            return TornWrite(n[0], n[1], n[2], n[3])
        if kind == "K":
            return Probe(n[0], n[1])
        if kind == "O":
            return Overrun(n[0], n[1])
    except (IndexError, ValueError):
        pass
    raise HarnessError(f"fil_harness wrote {line!r}, which is not a record")


class Host(Protocol):
    """A host on the harness's pty, served while the harness runs."""

    def fileno(self) -> int: ...

    def serve(self) -> None: ...


class FilHarness:
    """The ``fil_harness`` process (see the module docstring).

    Args:
        harness: The ``fil_harness`` binary.
        elf: The firmware ELF.
        mode: ``lockstep`` (reproducible) or ``free``.
        reply_timeout_ms: Lockstep: how long the AVR waits, frozen, for the
            host's answer to each sensor frame [ms, wall clock].
        pace: Free mode: AVR time per wall time (1 = real time, 0 = flat out).
        uart: ``flow`` (the host's bytes wait until the AVR's UART has room) or
            ``line`` (they enter at the baud rate; an overrun loses them).
        link: A symlink to create for the pty (the announced path then).
    """

    def __init__(self, harness: Path, elf: Path, *, mode: str = "lockstep",
                 reply_timeout_ms: int = 200, pace: float = 0.0, uart: str = "flow",
                 link: str | None = None) -> None:  # fmt: skip
        cmd = [str(harness), "--mode", mode, "--reply-timeout-ms", str(reply_timeout_ms),
               "--pace", str(pace), "--uart", uart]  # fmt: skip
        cmd += (["--link", link] if link else []) + [str(elf)]
        self._log = tempfile.TemporaryFile()  # noqa: SIM115 (its stderr; closed in close())
        self._proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log
        )
        self._out = b""
        self._closed = False
        self.records: list[Record] = []
        self.periods: list[Period] = []
        line = self._line(time.monotonic() + STARTUP_TIMEOUT_S)
        self.announcement = Announcement.parse(line)
        if self.announcement.kind is not LinkKind.SERIAL:
            raise HarnessError(f"fil_harness announced {line!r}, not a serial port")
        self.port = self.announcement.channel

    # -- records -------------------------------------------------------------------

    def of(self, kind: type) -> list:
        """The records of one kind, in order."""
        return [r for r in self.records if type(r) is kind]

    def _line(self, deadline: float) -> str:
        fd = self._proc.stdout.fileno()
        while b"\n" not in self._out:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                raise HarnessError(f"fil_harness went silent; its log:\n{self.log()}")
            chunk = os.read(fd, 65536)
            if not chunk:
                raise HarnessError(f"fil_harness exited; its log:\n{self.log()}")
            self._out += chunk
        line, _, self._out = self._out.partition(b"\n")
        return line.decode()

    def _take(self, line: str) -> Record:
        record = parse_record(line)
        self.records.append(record)
        if type(record) is Period:
            self.periods.append(record)
        return record

    def pump(self, done: Callable[[Record], bool], host: Host | None = None,
             timeout_s: float = RECORD_TIMEOUT_S) -> Record:  # fmt: skip
        """Take records until one satisfies ``done``; the host is served meanwhile."""
        deadline = time.monotonic() + timeout_s
        fd = self._proc.stdout.fileno()
        while True:
            while b"\n" in self._out:
                record = self._take(self._line(deadline))
                if done(record):
                    if host is not None:
                        host.serve()  # what the device sent before this record
                    return record
            fds = [fd] + ([host.fileno()] if host is not None else [])
            left = deadline - time.monotonic()
            if left <= 0:
                raise HarnessError(
                    f"fil_harness: no progress in {timeout_s:g} s; log:\n{self.log()}"
                )
            ready = select.select(fds, [], [], min(left, 0.5))[0]
            if host is not None and host.fileno() in ready:
                host.serve()
            if fd in ready:
                chunk = os.read(fd, 65536)
                if not chunk:
                    raise HarnessError(f"fil_harness exited; its log:\n{self.log()}")
                self._out += chunk

    def _write(self, text: str) -> None:
        try:
            self._proc.stdin.write(text.encode())
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError) as exc:
            raise HarnessError(f"fil_harness is gone ({exc}); its log:\n{self.log()}") from exc

    # -- world records ---------------------------------------------------------------

    def wait_for_host(self, timeout_ms: int, host: Host | None = None) -> bool:
        """``W``: the AVR frozen until a host hears it or ``timeout_ms`` pass; whether one does."""
        self._write(f"W {int(timeout_ms)}\n")
        record = self.pump(lambda r: type(r) is Presence, host, timeout_ms / 1000.0 + 30.0)
        return record.hears

    def step(self, ranges_mm: Sequence[int], host: Host | None = None,
             reply_timeout_ms: int | None = None) -> Period:  # fmt: skip
        """``R``: one control period with these seven ranges [mm]; its ``D`` record.

        ``reply_timeout_ms`` overrides the harness's lockstep wait for this period.
        """
        if len(ranges_mm) != 7:
            raise ValueError(f"seven ranges, got {len(ranges_mm)}")
        extra = "" if reply_timeout_ms is None else f" {int(reply_timeout_ms)}"
        self._write(f"R {' '.join(str(int(r)) for r in ranges_mm)}{extra}\n")
        count = len(self.periods)
        return self.pump(lambda r: type(r) is Period and len(self.periods) > count, host)

    def set_world(self, ranges_mm: Sequence[int]) -> None:
        """Free mode: the ranges from now on (applied when the harness reads them)."""
        self._write(f"R {' '.join(str(int(r)) for r in ranges_mm)}\n")

    def arm_race_probe(self, sensor: int) -> None:
        """``K``: an echo edge of ``sensor`` at the firmware's next OCR1A/OCR1B high-byte store."""
        self._write(f"K {int(sensor)}\n")

    def quiesce(self, timeout_ms: int, host: Host | None = None) -> Quiesced:
        """``Q``: wait for the host to close the port, take in its last bytes; the ``Q`` record."""
        self._write(f"Q {int(timeout_ms)}\n")
        return self.pump(lambda r: type(r) is Quiesced, host, timeout_ms / 1000.0 + 30.0)

    # -- lifecycle ----------------------------------------------------------------------

    def log(self) -> str:
        """The tail of the harness's stderr."""
        if self._log.closed:
            return ""
        self._log.seek(0)
        return self._log.read().decode(errors="replace")[-3000:]

    def close(self) -> int | None:
        """Close the world channel (the harness exits); its exit code. Safe to call twice."""
        if self._closed:
            return self._proc.returncode
        self._closed = True
        if self._proc.poll() is None:
            try:
                self._proc.stdin.close()
                self._proc.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self._proc.kill()
                self._proc.wait()
        self._proc.stdout.close()
        self._log.close()
        return self._proc.returncode

    def __enter__(self) -> FilHarness:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
