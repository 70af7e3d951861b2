"""Link URLs: which wire a host link opens, and with what options.

::

    serial:/dev/ttyUSB0?baud=250000
    can:slcan:/dev/ttyACM0?bitrate=500000
    can:socketcan:can0
    can:virtual:bench

Each URL names one :class:`~echodrive.firmware_bridge.wire.LinkKind`;
:func:`parse_link_url` checks it completely before anything is opened, so a
typo fails with a message that shows how to write it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from urllib.parse import parse_qsl

from echodrive.errors import ConfigError
from echodrive.firmware_bridge.wire import DEFAULT_BAUD, DEFAULT_BITRATE, SLCAN_TTY_BAUD, LinkKind

__all__ = ["MAX_SETTLE_S", "LinkUrl", "link_url_for", "parse_link_url"]

MAX_SETTLE_S = 10.0  # [s] longest wait after opening a port we accept

#: Query options each link kind accepts.
_OPTIONS: dict[LinkKind, tuple[str, ...]] = {
    LinkKind.SERIAL: ("baud", "settle_s"),
    LinkKind.CAN_SLCAN: ("bitrate", "baud", "settle_s"),
    LinkKind.CAN_SOCKETCAN: (),
    LinkKind.CAN_VIRTUAL: (),
}


@dataclass(frozen=True)
class LinkUrl:
    """A parsed port URL; build it with :func:`parse_link_url`."""

    text: str  # the URL as given, for messages
    kind: LinkKind
    channel: str  # device path (serial, slcan) or interface/bus name (socketcan, virtual)
    baud: int | None  # [bit/s] UART rate (serial, slcan adapter tty); None if not a UART
    bitrate: int | None  # [bit/s] CAN bit rate the link sets (slcan); None if not set by us
    settle_s: float = 0.0  # [s] wait after opening, for boards that reset when the port opens
    options: tuple[tuple[str, str], ...] = ()  # every query option as given, sorted

    @property
    def interface(self) -> str | None:
        """The python-can interface of a CAN link (``slcan``, ...); None for serial."""
        return self.kind.can_interface


def link_url_for(kind: LinkKind, channel: str, baud: int = DEFAULT_BAUD) -> str:
    """The URL text that opens ``channel`` as ``kind`` (``baud`` only for serial links)."""
    if kind is LinkKind.SERIAL:
        return f"serial:{channel}?baud={baud}"
    return f"can:{kind.can_interface}:{channel}"


def _bad(url: str, what: str) -> ConfigError:
    return ConfigError(
        f"link URL {url!r}: {what} (examples: serial:/dev/ttyUSB0?baud=250000, "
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


def _kind_and_channel(url: str, head: str) -> tuple[LinkKind, str]:
    """``serial:PATH`` or ``can:INTERFACE:CHANNEL`` -> (kind, path or channel)."""
    scheme, sep, rest = head.partition(":")
    if scheme not in ("serial", "can"):
        raise _bad(url, f"unknown link kind {scheme!r}; use serial: or can:")
    if not sep or not rest:
        raise _bad(url, "missing the port after the kind")
    if scheme == "serial":
        return LinkKind.SERIAL, rest
    iface_text, sep, channel = rest.partition(":")
    try:
        kind = LinkKind.of_can_interface(iface_text)
    except ValueError:
        known = ", ".join(k.can_interface for k in LinkKind if k.is_can)
        raise _bad(url, f"unknown CAN interface {iface_text!r} (use one of {known})") from None
    if not sep or not channel:
        raise _bad(url, f"missing the channel after can:{iface_text}:")
    return kind, channel


def parse_link_url(url: str) -> LinkUrl:
    """Parse ``serial:PATH[?opts]`` or ``can:INTERFACE:CHANNEL[?opts]``; ConfigError if bad."""
    if not isinstance(url, str) or not url.strip():
        raise _bad(str(url), "empty URL")
    head, _, query = url.partition("?")
    kind, channel = _kind_and_channel(url, head)
    where = "serial" if kind is LinkKind.SERIAL else f"can:{kind.can_interface}"
    advice = None
    if kind is LinkKind.CAN_SOCKETCAN:
        advice = {
            "bitrate": "SocketCAN bit rates are set by the system, not the URL: "
            f"sudo ip link set {channel} up type can bitrate 500000"
        }
    options = _parse_options(url, query, _OPTIONS[kind], where, advice)
    baud = bitrate = None
    if kind is LinkKind.SERIAL:
        baud = _int_option(url, options, "baud", DEFAULT_BAUD)
    elif kind is LinkKind.CAN_SLCAN:
        from echodrive.firmware_bridge.codec.slcan import SLCAN_BITRATES

        baud = _int_option(url, options, "baud", SLCAN_TTY_BAUD)
        bitrate = _int_option(url, options, "bitrate", DEFAULT_BITRATE)
        if bitrate not in SLCAN_BITRATES.values():
            rates = ", ".join(str(r) for r in sorted(SLCAN_BITRATES.values()))
            raise _bad(url, f"slcan adapters cannot run at bitrate={bitrate}; use one of {rates}")
    return LinkUrl(
        url,
        kind,
        channel,
        baud,
        bitrate,
        _settle_option(url, options),
        tuple(sorted(options.items())),
    )
