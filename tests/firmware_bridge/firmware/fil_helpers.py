"""Helpers of the firmware tests: the builds, and a host on the harness's pty.

The harness and its records are the package's (``firmware_bridge/device/fil.py``,
built by ``fil_build.py``); this module adds what only tests need: a car
computer on the pty that decodes what the firmware sends and answers it
(:class:`HostPort`, :class:`Policy`), and :class:`Bench`, harness plus host.
The Python codec imported here is the reference the firmware must match.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import pytest
import serial

from echodrive.firmware_bridge.codec.serial_codec import encode, frame_from_body
from echodrive.firmware_bridge.codec.serial_decoder import FrameDecoder
from echodrive.firmware_bridge.device.fil import (
    ABSENT_MM,
    NO_ECHO_MM,
    Command,
    DeviceFrame,
    FilHarness,
    Motion,
    Overrun,
    Period,
    Reset,
    Trigger,
)
from echodrive.firmware_bridge.device.fil_build import FIRMWARE_DIR, ToolchainError, build
from echodrive.firmware_bridge.messages import DeviceStatus, Heartbeat, MotorCommand, SensorFrame
from echodrive.firmware_bridge.wire import DEFAULT_BAUD

__all__ = [
    "ABSENT_MM",
    "FIRMWARE_DIR",
    "NO_ECHO_MM",
    "REPO",
    "Bench",
    "Command",
    "DeviceFrame",
    "DeviceStatus",
    "FrameDecoder",
    "Heartbeat",
    "Motion",
    "MotorCommand",
    "Overrun",
    "Period",
    "Policy",
    "Reset",
    "SensorFrame",
    "Trigger",
    "built",
    "encode",
    "frame_from_body",
    "mutant",
    "require",
]

REPO = Path(__file__).resolve().parents[3]
REPLY_TIMEOUT_MS = 3000  # [ms] lockstep: the harness waits this long for each answer
HOST_WAIT_MS = 10_000  # [ms] W record: a host that opened the pty is heard within 50 ms


def require(harness: bool = True) -> None:
    """Skip, naming the apt packages, unless the toolchain (and simavr) are there."""
    from echodrive.firmware_bridge.device.fil_build import check_toolchain

    try:
        check_toolchain(harness)
    except ToolchainError as exc:
        pytest.skip(str(exc))


_built: dict[str, Path] = {}


def mutant(name: str, path: str, old: str, new: str) -> Path:
    """The firmware ELF built from its sources with ``old`` (found exactly once in
    ``path``) replaced by ``new``: a deliberately broken build, to show that a test
    catches what the real firmware fixes. Built once per test process."""
    key = f"mutant-{name}"
    if key not in _built:
        require(harness=False)
        built("firmware")  # the temporary root
        src = _built["root"] / key / "src"
        shutil.copytree(FIRMWARE_DIR, src, ignore=shutil.ignore_patterns("build*", "arduino"))
        target = src / path
        text = target.read_text()
        assert text.count(old) == 1, f"{path} does not hold the text to change exactly once"
        target.write_text(text.replace(old, new))
        _built[key] = build(_built["root"] / key / "out", harness=False, firmware_dir=src).elf
    return _built[key]


def built(kind: str) -> Path:
    """``firmware``, ``stall_firmware`` or ``harness``, built once per test process by the
    package's own builder, into a temporary folder removed at exit."""
    if kind not in _built:
        require(harness=kind == "harness")
        if "root" not in _built:
            root = Path(tempfile.mkdtemp(prefix="echodrive-fw-"))
            atexit.register(shutil.rmtree, root, True)
            _built["root"] = root
        made = build(_built["root"], harness=kind == "harness", stall_test=kind == "stall_firmware")
        _built[kind] = made.harness if kind == "harness" else made.elf
    return _built[kind]


@dataclass
class Received:
    """A message the host decoded, with the number of periods completed before it arrived."""

    period: int
    message: object


Reply = Callable[[object], bytes | None]


class Policy:
    """A host that answers each SENSOR_RANGES frame with ``command`` (action,
    left, right) as a MOTOR_COMMAND naming the frame; None stays silent."""

    def __init__(self, command: tuple[int, int, int] | None = None) -> None:
        self.command = command
        self.seq = 0  # next MOTOR_COMMAND seq
        self.answered: list[SensorFrame] = []

    def motor(self, action: int, left: int, right: int, answers_seq: int,
              seq: int | None = None) -> bytes:  # fmt: skip
        """One MOTOR_COMMAND frame; ``seq`` defaults to the next of this host's counter."""
        if seq is None:
            seq, self.seq = self.seq, (self.seq + 1) & 0xFF
        return encode(MotorCommand(action, left, right, answers_seq, seq))

    def __call__(self, message: object) -> bytes | None:
        if type(message) is not SensorFrame or self.command is None:
            return None
        self.answered.append(message)
        return self.motor(*self.command, message.seq)


class HostPort:
    """The car computer on the harness's pty: pyserial and the reference decoder."""

    def __init__(self, path: str, periods: Callable[[], int], received: list[Received]) -> None:
        self.port = serial.Serial(path, DEFAULT_BAUD, timeout=0, exclusive=True)
        self.decoder = FrameDecoder()
        self.reply: Reply | None = None
        self._periods = periods
        self._received = received

    def fileno(self) -> int:
        return self.port.fileno()

    def serve(self) -> None:
        """Decode what arrived; hand each message to ``reply`` and send its answer."""
        for message in self.decoder.feed(self.port.read(4096)):
            self._received.append(Received(self._periods(), message))
            answer = self.reply(message) if self.reply else None
            if answer:
                self.port.write(answer)

    def close(self) -> None:
        self.port.close()


class Bench:
    """The harness (its world channel) and, when opened, a host on its pty."""

    def __init__(
        self, elf: Path | None = None, *, mode: str = "lockstep", pace: float = 0.0,
        uart: str = "flow",
    ) -> None:  # fmt: skip
        self.fil = FilHarness(built("harness"), elf or built("firmware"), mode=mode,
                              reply_timeout_ms=REPLY_TIMEOUT_MS, pace=pace, uart=uart)  # fmt: skip
        self.host: HostPort | None = None
        self.received: list[Received] = []

    @property
    def periods(self) -> list[Period]:
        return self.fil.periods

    def of(self, kind: type) -> list:
        return self.fil.of(kind)

    def messages(self, kind: type) -> list:
        return [r.message for r in self.received if type(r.message) is kind]

    def open_host(self, wait: bool = True, arm: bool = True) -> None:
        """Open the pty as the car computer opens its serial port and, as it does, ``arm``
        the device with a STOP (it obeys no motion before one); ``wait``: until it is heard."""
        self.host = HostPort(self.fil.port, lambda: len(self.fil.periods), self.received)
        if arm:
            self.arm()
        if wait:
            assert self.fil.wait_for_host(HOST_WAIT_MS, self.host), (
                "the harness never heard the host"
            )

    def arm(self) -> None:
        """A STOP, as the runtime's Link.arm sends it, answering frame 0. Its seq is 255,
        so that it repeats no seq of the test's own :class:`Policy` (which counts from 0)."""
        self.send(encode(MotorCommand(1, 0, 0, 0, seq=0xFF)))

    def close_host(self) -> None:
        if self.host is not None:
            self.host.close()
            self.host = None

    def send(self, data: bytes) -> None:
        assert self.host is not None, "open_host() first"
        self.host.port.write(data)

    def step(self, ranges_mm: Sequence[int], reply: Reply | None = None,
             reply_timeout_ms: int | None = None) -> Period:  # fmt: skip
        """Lockstep: one control period with these ranges [mm]; the harness waits for
        the host's answer to the sweep only when there is a ``reply``."""
        if self.host is not None:
            self.host.reply = reply
        if reply is None:
            reply_timeout_ms = 0
        return self.fil.step(ranges_mm, self.host, reply_timeout_ms)

    def set_world(self, ranges_mm: Sequence[int]) -> None:
        self.fil.set_world(ranges_mm)

    def run_until(self, done: Callable[[], bool], reply: Reply | None = None,
                  timeout_s: float = 60.0) -> None:  # fmt: skip
        """Free mode: serve until ``done()`` holds after some record."""
        if self.host is not None:
            self.host.reply = reply
        if not done():
            self.fil.pump(lambda _record: done(), self.host, timeout_s)

    def close(self) -> int | None:
        self.close_host()
        return self.fil.close()

    def __enter__(self) -> Bench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
