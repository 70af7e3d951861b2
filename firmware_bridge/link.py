"""Host-side links to the microcontroller, chosen by a port URL.

One small base class with a template method, as python-can's ``BusABC``: the
public :meth:`Link.send` and :meth:`Link.recv` own sequence numbers,
timeouts (on ``time.monotonic``), bookkeeping and error translation; a backend
(:class:`~echodrive.firmware_bridge.serial_link.SerialLink`,
:class:`~echodrive.firmware_bridge.can_link.CanLink`) implements only
``_send_internal``, ``_recv_internal``, ``_close_internal`` and
``_decoder_counters``. The device emulator is just another URL, so the
runtime cannot tell it from hardware.

URLs::

    serial:/dev/ttyUSB0?baud=115200
    can:slcan:/dev/ttyACM0?bitrate=500000
    can:socketcan:can0
    can:virtual:bench
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import errno
import logging
import math
import time
from dataclasses import dataclass, field
from typing import ClassVar
from urllib.parse import parse_qsl

from echodrive.errors import ConfigError, LinkError, ProtocolError
from echodrive.firmware_bridge.messages import (
    DeviceStatus,
    Heartbeat,
    Message,
    MotorCommand,
    SensorFrame,
)

log = logging.getLogger(__name__)

DEFAULT_BAUD = 115_200  # [bit/s] UART rate of serial links and slcan adapters
#: A write blocked this long means the device stopped reading [s]; by then its
#: 250 ms motor watchdog has stopped the car, so waiting longer gains nothing,
#: and a loaded Pi can hold a pty or USB write for tens of milliseconds.
DEFAULT_SEND_TIMEOUT_S = 0.25
MAX_SETTLE_S = 10.0  # [s] longest wait after opening a port we accept
SEQ_MODULO = 256  # header sequence numbers are 8 bits
UPTIME_MODULO_MS = 1 << 32  # Heartbeat.uptime_ms is a uint32 [ms]
#: Messages recv() still takes after its deadline when they are already waiting.
MAX_LATE_MESSAGES = 16


class LinkKind(str, enum.Enum):
    """What carries the messages."""

    SERIAL = "serial"
    CAN = "can"


class CanInterface(str, enum.Enum):
    """python-can interfaces a CAN link can use."""

    SLCAN = "slcan"  # USB-CAN adapters speaking Lawicel slcan (CANable, ...)
    SOCKETCAN = "socketcan"  # Linux SocketCAN, e.g. a Pi with an MCP2515 HAT
    VIRTUAL = "virtual"  # python-can's in-process bus (tests, in-process emulator)


#: Query options each link accepts (kind or CAN interface -> option names).
_OPTIONS: dict[str, tuple[str, ...]] = {
    LinkKind.SERIAL.value: ("baud", "settle_s"),
    CanInterface.SLCAN.value: ("bitrate", "baud", "settle_s"),
    CanInterface.SOCKETCAN.value: (),
    CanInterface.VIRTUAL.value: (),
}


@dataclass(frozen=True)
class LinkUrl:
    """A parsed port URL; build it with :func:`parse_link_url`."""

    text: str  # the URL as given, for messages
    kind: LinkKind
    interface: CanInterface | None  # None for serial links
    channel: str  # device path (serial, slcan) or interface/bus name (socketcan, virtual)
    baud: int | None  # [bit/s] UART rate (serial, slcan adapter tty); None if not a UART
    bitrate: int | None  # [bit/s] CAN bit rate the link sets (slcan); None if not set by us
    settle_s: float = 0.0  # [s] wait after opening, for boards that reset when the port opens
    options: tuple[tuple[str, str], ...] = ()  # every query option as given, sorted


def _bad(url: str, what: str) -> ConfigError:
    return ConfigError(
        f"link URL {url!r}: {what} (examples: serial:/dev/ttyUSB0?baud=115200, "
        "can:slcan:/dev/ttyACM0, can:socketcan:can0, can:virtual:bench)"
    )


def _int_option(url: str, options: dict[str, str], name: str, default: int | None) -> int | None:
    if name not in options:
        return default
    text = options[name]
    if not text.isdigit() or int(text) <= 0:
        raise _bad(url, f"{name} must be a positive integer in bit/s, got {text!r}")
    return int(text)


def _settle_option(url: str, options: dict[str, str]) -> float:
    text = options.get("settle_s", "0")
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 <= value <= MAX_SETTLE_S:
        raise _bad(url, f"settle_s must be seconds in 0..{MAX_SETTLE_S:g}, got {text!r}")
    return value


def _parse_options(
    url: str, query: str, allowed: tuple[str, ...], where: str, advice: dict[str, str] | None = None
) -> dict[str, str]:
    """Query options as a dict; ``advice`` explains why a known-but-wrong option is refused."""
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError:
        raise _bad(
            url, f"cannot read the options {query!r}; write them as key=value&key=value"
        ) from None
    options: dict[str, str] = {}
    for key, value in pairs:
        if key in options:
            raise _bad(url, f"option {key!r} is given twice")
        if advice and key in advice:
            raise _bad(url, advice[key])
        if key not in allowed:
            known = ", ".join(allowed) if allowed else "none"
            raise _bad(url, f"unknown option {key!r} for {where} links (allowed: {known})")
        options[key] = value
    return options


def parse_link_url(url: str) -> LinkUrl:
    """Parse ``serial:PATH[?opts]`` or ``can:INTERFACE:CHANNEL[?opts]``; ConfigError if bad."""
    if not isinstance(url, str) or not url.strip():
        raise _bad(str(url), "empty URL")
    head, _, query = url.partition("?")
    kind_text, sep, rest = head.partition(":")
    try:
        kind = LinkKind(kind_text)
    except ValueError:
        raise _bad(url, f"unknown link kind {kind_text!r}; use serial: or can:") from None
    if not sep or not rest:
        raise _bad(url, "missing the port after the kind")
    if kind is LinkKind.SERIAL:
        options = _parse_options(url, query, _OPTIONS[kind.value], "serial")
        baud = _int_option(url, options, "baud", DEFAULT_BAUD)
        return LinkUrl(
            url,
            kind,
            None,
            rest,
            baud,
            None,
            _settle_option(url, options),
            tuple(sorted(options.items())),
        )
    iface_text, sep, channel = rest.partition(":")
    try:
        interface = CanInterface(iface_text)
    except ValueError:
        known = ", ".join(i.value for i in CanInterface)
        raise _bad(url, f"unknown CAN interface {iface_text!r} (use one of {known})") from None
    if not sep or not channel:
        raise _bad(url, f"missing the channel after can:{iface_text}:")
    advice = None
    if interface is CanInterface.SOCKETCAN:
        advice = {
            "bitrate": "SocketCAN bit rates are set by the system, not the URL: "
            f"sudo ip link set {channel} up type can bitrate 500000"
        }
    options = _parse_options(url, query, _OPTIONS[interface.value], f"can:{iface_text}", advice)
    baud = bitrate = None
    if interface is CanInterface.SLCAN:
        from echodrive.firmware_bridge.can_codec import DEFAULT_BITRATE
        from echodrive.firmware_bridge.slcan_device import SLCAN_BITRATES

        baud = _int_option(url, options, "baud", DEFAULT_BAUD)
        bitrate = _int_option(url, options, "bitrate", DEFAULT_BITRATE)
        if bitrate not in SLCAN_BITRATES.values():
            rates = ", ".join(str(r) for r in sorted(SLCAN_BITRATES.values()))
            raise _bad(url, f"slcan adapters cannot run at bitrate={bitrate}; use one of {rates}")
    return LinkUrl(
        url,
        kind,
        interface,
        channel,
        baud,
        bitrate,
        _settle_option(url, options),
        tuple(sorted(options.items())),
    )


def open_link(url: str | LinkUrl) -> Link:
    """Open the link a URL names; ConfigError for a bad URL, LinkError if it cannot open."""
    parsed = url if isinstance(url, LinkUrl) else parse_link_url(url)
    if parsed.kind is LinkKind.SERIAL:
        from echodrive.firmware_bridge.serial_link import SerialLink

        return SerialLink(parsed)
    from echodrive.firmware_bridge.can_link import CanLink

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


_OPEN_ADVICE = {
    errno.ENOENT: "it does not exist: is the device plugged in and the path right? "
    "(ls /dev/serial/by-id/ lists USB serial ports)",
    errno.EACCES: "permission denied: add your user to the dialout group "
    "(sudo usermod -aG dialout $USER, then log in again)",
    errno.EPERM: "permission denied: add your user to the dialout group "
    "(sudo usermod -aG dialout $USER, then log in again)",
    errno.EBUSY: "it is busy: another program has it open; close it (fuser -v PATH shows which)",
    errno.EAGAIN: "it is busy: another program has it open; close it (fuser -v PATH shows which)",
    errno.ENODEV: "no such network interface: bring it up with "
    "sudo ip link set CHANNEL up type can bitrate 500000 "
    "(a Pi MCP2515 HAT also needs dtoverlay=mcp2515-can0 in /boot/config.txt)",
    errno.ENXIO: "no such device: is it plugged in?",
    errno.EAFNOSUPPORT: "this kernel has no SocketCAN support: sudo modprobe can can-raw, "
    "or use a USB adapter with can:slcan:/dev/ttyACM0",
}


def open_error(url: LinkUrl, exc: BaseException) -> LinkError:
    """A LinkError for a port that failed to open, saying what to do about it."""
    number = _find_errno(exc)
    advice = _OPEN_ADVICE.get(number, f"{exc}") if number is not None else f"{exc}"
    advice = advice.replace("PATH", url.channel).replace("CHANNEL", url.channel)
    return LinkError(f"cannot open {url.text}: {advice}")


@dataclass(frozen=True)
class LinkCounters:
    """What a link sent and received, and every kind of bad input it detected."""

    frames_sent: int = 0  # messages sent (a CAN message may be several CAN frames)
    frames_received: int = 0  # valid messages received, any type
    sensor_frames: int = 0
    heartbeats_received: int = 0
    statuses_received: int = 0
    unexpected_received: int = 0  # valid messages a host does not expect (MotorCommand)
    recv_timeouts: int = 0  # recv() calls that returned None
    crc_errors: int = 0
    framing_errors: int = 0  # serial: bad COBS/short frames; CAN: bad DLC/remote/FD, error frames
    seq_gaps: int = 0  # messages missing by their seq numbers, per type
    sequence_errors: int = 0  # serial: repeated seq; CAN: alive counter repeated or jumped
    lost_frames: int = 0  # serial: = seq_gaps; CAN: CAN frames missing by alive counter
    incomplete_messages: int = 0  # CAN: multi-frame messages dropped for a bad/missing part
    other_errors: int = 0  # bad version/type/length/value, oversize, out-of-range fields
    bytes_discarded: int = 0  # serial: bytes of rejected frames and garbage
    foreign_frames: int = 0  # CAN: frames of other nodes' IDs (ignored, not errors)

    def to_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


@dataclass
class _Tally:
    frames_sent: int = 0
    frames_received: int = 0
    sensor_frames: int = 0
    heartbeats_received: int = 0
    statuses_received: int = 0
    unexpected_received: int = 0
    recv_timeouts: int = 0
    seq: dict[type, int] = field(default_factory=dict)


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
        self._closed = False

    # -- public API (template methods) ------------------------------------------

    def send(self, message: Message, timeout: float = DEFAULT_SEND_TIMEOUT_S) -> None:
        """Send ``message`` with this link's next seq for its type; LinkError if the port died."""
        self._check_open()
        if not isinstance(message, (MotorCommand, Heartbeat, SensorFrame, DeviceStatus)):
            raise ProtocolError(f"cannot send {message!r}: not an echodrive message")
        seq = self._tally.seq.get(type(message), -1) + 1
        numbered = dataclasses.replace(message, seq=seq % SEQ_MODULO)
        self._guarded("send", self._send_internal, numbered, _checked_timeout(timeout))
        self._tally.seq[type(message)] = seq
        self._tally.frames_sent += 1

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
                self._tally.frames_received += 1
                if isinstance(message, SensorFrame):
                    self._tally.sensor_frames += 1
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
        t = self._tally
        return LinkCounters(
            frames_sent=t.frames_sent,
            frames_received=t.frames_received,
            sensor_frames=t.sensor_frames,
            heartbeats_received=t.heartbeats_received,
            statuses_received=t.statuses_received,
            unexpected_received=t.unexpected_received,
            recv_timeouts=t.recv_timeouts,
            **self._decoder_counters(),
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
    def _decoder_counters(self) -> dict[str, int]:
        """Error counters of the backend's decoder, named as LinkCounters fields."""

    # -- helpers ------------------------------------------------------------------

    def _note(self, message: Message) -> None:
        if isinstance(message, DeviceStatus):
            self.last_status = message
            self._tally.statuses_received += 1
        elif isinstance(message, Heartbeat):
            self.last_heartbeat = message
            self._tally.heartbeats_received += 1
        else:
            self._tally.unexpected_received += 1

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
