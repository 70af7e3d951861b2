"""The host's link to the microcontroller: one base class, backends by URL.

One small base class with a template method, as python-can's ``BusABC``: the
public :meth:`Link.send` and :meth:`Link.recv` own sequence numbers,
timeouts (on ``time.monotonic``), bookkeeping and error translation; a backend
(:class:`~echodrive.firmware_bridge.host.serial.SerialLink`,
:class:`~echodrive.firmware_bridge.host.can.CanLink`) implements only
``_send_internal``, ``_recv_internal``, ``_close_internal`` and
``_decoder_counters``. The device emulator is just another URL
(:mod:`~echodrive.firmware_bridge.host.url`), so the runtime cannot tell it
from hardware.
"""

from __future__ import annotations

import abc
import dataclasses
import errno
import logging
import math
import time
from dataclasses import dataclass
from typing import ClassVar

from echodrive.errors import ConfigError, LinkError, ProtocolError
from echodrive.firmware_bridge.codec.counters import DecoderCounters
from echodrive.firmware_bridge.fields import SEQ_MODULO
from echodrive.firmware_bridge.host.access import permission_advice, port_access
from echodrive.firmware_bridge.host.url import LinkUrl, parse_link_url
from echodrive.firmware_bridge.messages import (
    DeviceStatus,
    Heartbeat,
    Message,
    MotorCommand,
    ResetCause,
    SensorFrame,
    WatchdogState,
)
from echodrive.firmware_bridge.wire import LinkKind
from echodrive.layout import Motion

log = logging.getLogger(__name__)

#: A write blocked this long means the device stopped reading [s]; by then its
#: 250 ms motor watchdog has stopped the car, so waiting longer gains nothing,
#: and a loaded Pi can hold a pty or USB write for tens of milliseconds.
DEFAULT_SEND_TIMEOUT_S = 0.25
UPTIME_MODULO_MS = 1 << 32  # Heartbeat.uptime_ms is a uint32 [ms]
#: Messages recv() still takes after its deadline when they are already waiting.
MAX_LATE_MESSAGES = 16


def open_link(url: str | LinkUrl) -> Link:
    """Open the link a URL names; ConfigError for a bad URL, LinkError if it cannot open."""
    parsed = url if isinstance(url, LinkUrl) else parse_link_url(url)
    if parsed.kind is LinkKind.SERIAL:
        from echodrive.firmware_bridge.host.serial import SerialLink

        return SerialLink(parsed)
    from echodrive.firmware_bridge.host.can import CanLink

    return CanLink(parsed)


def _find_errno(exc: BaseException | None) -> int | None:
    """The first errno along an exception's cause chain (python-can wraps pyserial's)."""
    seen = 0
    while exc is not None and seen < 10:
        number = getattr(exc, "errno", None)
        if isinstance(number, int):
            return number
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return None


_BUSY = "it is busy: another program has it open; close it (fuser -v PATH shows which)"
#: What to do about an open failure, by errno. Permission errors on a device
#: file are examined instead (:mod:`.access`); this is their advice when the
#: file cannot be examined.
_OPEN_ADVICE = {
    errno.ENOENT: "it does not exist: is the device plugged in and the path right? "
    "(ls /dev/serial/by-id/ lists USB serial ports)",
    errno.EACCES: "permission denied: the user needs the port's group, usually dialout "
    "(sudo usermod -aG dialout $USER, then log in again)",
    errno.EPERM: "permission denied: the user needs the port's group, usually dialout "
    "(sudo usermod -aG dialout $USER, then log in again)",
    errno.EBUSY: _BUSY,
    errno.EAGAIN: _BUSY,
    errno.ENODEV: "no such network interface: bring it up with "
    "sudo ip link set CHANNEL up type can bitrate 500000 "
    "(a Pi MCP2515 HAT also needs dtoverlay=mcp2515-can0 in /boot/firmware/config.txt)",
    errno.ENXIO: "no such device: is it plugged in?",
    errno.EAFNOSUPPORT: "this kernel has no SocketCAN support: sudo modprobe can can-raw, "
    "or use a USB adapter with can:slcan:/dev/ttyACM0",
}
#: The Raspberry Pi's GPIO UART: /dev/serial0 is a link to ttyS0 or ttyAMA0,
#: there only while the UART is enabled, and the mini UART's ttyS0 answers
#: ENODEV while it is disabled.
_PI_UART_HINT = (
    "on a Raspberry Pi the GPIO UART needs enable_uart=1 in /boot/firmware/config.txt "
    "(/boot/config.txt on older images; raspi-config -> Interface Options -> Serial Port "
    "-> login shell: No, serial port hardware: Yes), then a reboot"
)
_PI_UARTS = ("/dev/serial0", "/dev/serial1", "/dev/ttyS0", "/dev/ttyAMA0")
_DEVICE_FILE_KINDS = (LinkKind.SERIAL, LinkKind.CAN_SLCAN)


def _advice(url: LinkUrl, number: int, exc: BaseException) -> str:
    """What to do about ``url`` failing to open with ``number``."""
    device_file = url.kind in _DEVICE_FILE_KINDS
    if device_file and number in (errno.EACCES, errno.EPERM):
        access = port_access(url.channel)
        if access is not None:
            return permission_advice(number, access)
    if device_file and number == errno.ENODEV:
        return f"no device answers behind {url.channel}: is it plugged in? {_PI_UART_HINT}"
    advice = _OPEN_ADVICE.get(number, f"{exc}")
    if device_file and number == errno.ENOENT and url.channel in _PI_UARTS:
        advice = f"it does not exist: {_PI_UART_HINT}"
    return advice


def open_error(url: LinkUrl, exc: BaseException) -> LinkError:
    """A LinkError for a port that failed to open, saying what to do about it."""
    number = _find_errno(exc)
    advice = _advice(url, number, exc) if number is not None else f"{exc}"
    advice = advice.replace("PATH", url.channel).replace("CHANNEL", url.channel)
    return LinkError(f"cannot open {url.text}: {advice}")


@dataclass(frozen=True)
class DeviceReset:
    """A reset of the device this link did not ask for: it was armed and is DISARMED again."""

    at_s: float  # [s] since the link opened
    cause: int  # ResetCause bits the device reported

    @property
    def cause_names(self) -> str:
        """The causes as words, e.g. ``watchdog``; ``unknown`` when no bit is set."""
        names = [c.name.lower() for c in ResetCause if c and self.cause & c]
        return "+".join(names) or "unknown"


@dataclass(frozen=True)
class LinkCounters(DecoderCounters):
    """What a link sent and received, and every kind of bad input its decoder detected.

    The decoder's counters (:class:`DecoderCounters`) carry the same names on
    serial and CAN links.
    """

    messages_sent: int = 0  # a CAN message may be several CAN frames
    messages_received: int = 0  # valid messages received, any type
    sensor_frames: int = 0
    heartbeats_received: int = 0
    statuses_received: int = 0
    unexpected_received: int = 0  # valid messages of the host's own direction (MotorCommand)
    recv_timeouts: int = 0  # recv() calls that returned None


@dataclass
class _Tally:
    """The link's own counts, named as the LinkCounters fields they fill."""

    messages_sent: int = 0
    messages_received: int = 0
    sensor_frames: int = 0
    heartbeats_received: int = 0
    statuses_received: int = 0
    unexpected_received: int = 0
    recv_timeouts: int = 0


class Link(abc.ABC):
    """A connection to the microcontroller; not thread-safe (one owner thread).

    After a :class:`LinkError` from :meth:`send` or :meth:`recv` the link is
    closed: call :func:`open_link` again (with backoff) to reconnect.
    """

    #: Exceptions of the backend that mean "the port went away".
    _io_errors: ClassVar[tuple[type[BaseException], ...]] = (OSError,)

    def __init__(self, url: LinkUrl) -> None:
        self.url = url
        self.last_status: DeviceStatus | None = None
        self.last_heartbeat: Heartbeat | None = None
        self.last_rx_s: float | None = None  # [s] monotonic time of the last valid message
        self._opened_s = time.monotonic()  # [s]
        self._tally = _Tally()
        self._next_seq: dict[type, int] = {}  # per message type, before the modulo
        self._closed = False
        self._arming = False  # arm() sent its STOP; the device has not said ARMED yet
        self._armed = False  # the device said it was armed since arm()
        self._last_sensor_seq = 0  # of the last SensorFrame received, for the arming STOPs
        self._resets: list[DeviceReset] = []

    # -- public API (template methods) ------------------------------------------

    def send(self, message: Message, timeout: float = DEFAULT_SEND_TIMEOUT_S) -> None:
        """Send ``message`` with this link's next seq for its type; LinkError if the port died."""
        self._check_open()
        if not isinstance(message, (MotorCommand, Heartbeat, SensorFrame, DeviceStatus)):
            raise ProtocolError(f"cannot send {message!r}: not an echodrive message")
        seq = self._next_seq.get(type(message), -1) + 1
        numbered = dataclasses.replace(message, seq=seq % SEQ_MODULO)
        self._guarded("send", self._send_internal, numbered, _checked_timeout(timeout))
        self._next_seq[type(message)] = seq
        self._tally.messages_sent += 1

    def arm(self, answers_seq: int | None = None, timeout: float = DEFAULT_SEND_TIMEOUT_S) -> None:
        """Arm the device: a STOP, the first thing to send after opening the link.

        A device is DISARMED after every reset and obeys no motion until a
        STOP (docs/protocol.md, "Starting to talk"). If it sweeps while its
        last status still says DISARMED (the STOP came while it was booting),
        the link sends another STOP with the next sensor frame it receives;
        once it said armed, a DISARMED status means it reset again unasked,
        recorded for :meth:`take_device_resets`. The STOP answers
        ``answers_seq``, by default the last sensor frame received, as every
        STOP out of the control cycle does.
        """
        seq = self._last_sensor_seq if answers_seq is None else answers_seq
        self.send(MotorCommand(int(Motion.STOP), 0, 0, answers_seq=seq), timeout)
        self._arming = True
        self._armed = False

    def take_device_resets(self) -> list[DeviceReset]:
        """The resets of an armed device seen since the last call (each also logged)."""
        resets, self._resets = self._resets, []
        return resets

    def heartbeat(self, timeout: float = DEFAULT_SEND_TIMEOUT_S) -> None:
        """Send a Heartbeat carrying the time since this link opened."""
        uptime_ms = int((time.monotonic() - self._opened_s) * 1000) % UPTIME_MODULO_MS
        self.send(Heartbeat(uptime_ms=uptime_ms), timeout)

    def recv(self, timeout: float) -> SensorFrame | None:
        """The next SensorFrame, or None after ``timeout`` [s].

        DeviceStatus messages on the way are kept in :attr:`last_status`,
        heartbeats in :attr:`last_heartbeat`; both are counted.
        """
        self._check_open()
        deadline = time.monotonic() + _checked_timeout(timeout)
        late = 0
        while True:
            remaining = max(0.0, deadline - time.monotonic())
            message = self._guarded("recv", self._recv_internal, remaining)
            if message is not None:
                self.last_rx_s = time.monotonic()
                self._tally.messages_received += 1
                if isinstance(message, SensorFrame):
                    self._tally.sensor_frames += 1
                    self._last_sensor_seq = message.seq
                    if self._arming and self._disarmed():
                        self.arm(message.seq)  # sweeping, yet our STOP never reached it
                    return message
                self._note(message)
            if time.monotonic() >= deadline:
                # Past the deadline, keep draining what is already there (a poll
                # with timeout 0 sees a status queued before the sensor frame),
                # but only so much: a flood of heartbeats must not hold recv.
                late += message is not None
                if message is None or late > MAX_LATE_MESSAGES:
                    self._tally.recv_timeouts += 1
                    return None

    @property
    def counters(self) -> LinkCounters:
        """A snapshot of every counter."""
        return LinkCounters(
            **dataclasses.asdict(self._tally), **dataclasses.asdict(self._decoder_counters())
        )

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Release the port; safe to call more than once, never raises for a dead port."""
        if self._closed:
            return
        self._closed = True
        try:
            self._close_internal()
        except self._io_errors as exc:
            log.debug("closing %s: %s", self.url.text, exc)

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<{type(self).__name__} {self.url.text} {state}>"

    # -- backend interface --------------------------------------------------------

    @abc.abstractmethod
    def _send_internal(self, message: Message, timeout: float) -> None:
        """Write one message within ``timeout`` [s]."""

    @abc.abstractmethod
    def _recv_internal(self, timeout: float) -> Message | None:
        """Return the next valid message within ``timeout`` [s] (0 = poll), else None."""

    @abc.abstractmethod
    def _close_internal(self) -> None:
        """Release the port (called once)."""

    @abc.abstractmethod
    def _decoder_counters(self) -> DecoderCounters:
        """The backend decoder's counters (``stats.counters()`` of its codec)."""

    # -- helpers ------------------------------------------------------------------

    def _note(self, message: Message) -> None:
        if isinstance(message, DeviceStatus):
            self.last_status = message
            self._tally.statuses_received += 1
            self._track_arming(message)
        elif isinstance(message, Heartbeat):
            self.last_heartbeat = message
            self._tally.heartbeats_received += 1
        else:
            self._tally.unexpected_received += 1

    def _disarmed(self) -> bool:
        return self.last_status is not None and self.last_status.watchdog == WatchdogState.DISARMED

    def _track_arming(self, status: DeviceStatus) -> None:
        """After arm(): note the device armed; record a reset once it was (see :meth:`arm`)."""
        if status.watchdog != WatchdogState.DISARMED:
            if self._arming:
                self._arming, self._armed = False, True
        elif self._armed:
            self._armed = False
            reset = DeviceReset(round(time.monotonic() - self._opened_s, 6), status.reset_cause)
            self._resets.append(reset)
            log.warning(
                "%s: the device reset (%s) %.1f s after the link opened: it stays disarmed, "
                "motors off, until the link is opened again",
                self.url.text, reset.cause_names, reset.at_s,
            )  # fmt: skip

    def _check_open(self) -> None:
        if self._closed:
            raise LinkError(f"{self.url.text}: the link is closed; open it again with open_link")

    def _guarded(self, what: str, call, *args):
        try:
            return call(*args)
        except LinkError:
            self.close()
            raise
        except self._io_errors as exc:
            self.close()
            raise LinkError(
                f"{self.url.text}: {what} failed, the port went away ({exc}); "
                "check the cable or device, then reconnect with open_link"
            ) from exc


def _checked_timeout(timeout: float) -> float:
    if not isinstance(timeout, (int, float)) or not 0.0 <= timeout < math.inf:
        raise ConfigError(f"timeout must be a finite number of seconds >= 0, got {timeout!r}")
    return float(timeout)
