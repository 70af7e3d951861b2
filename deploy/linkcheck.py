"""Opening the car's link: is the port there yet, and is it worth waiting for?

:func:`open_car_link` is what ``echodrive run`` opens its link with. It is
:func:`~echodrive.firmware_bridge.host.open_link` after one car-side check: a
SocketCAN interface (``can:socketcan:can0``) must exist and be up before the
bus is opened, since python-can binds to a down interface without complaint
and the car would then wait for frames that never come. A port refused with
EACCES or EPERM is explained by the link itself
(:mod:`echodrive.firmware_bridge.host.access`: device cgroup, group, serial
console or mode).

:func:`is_transient` says which open failures may pass by themselves (a port
not plugged in yet, can0 not up yet, a port busy for a moment) or by a reload
of the unit (a device cgroup that was set up before the port's driver loaded),
but not a refusal that only a change of configuration fixes (the user's
groups, the serial console); with ``--wait-for-link`` the runtime retries
those with the reconnect backoff. The stdlib only: this is on the car's path.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from echodrive.errors import ConfigError, LinkError
from echodrive.firmware_bridge.host import Link, LinkUrl, open_link, parse_link_url
from echodrive.firmware_bridge.host.access import port_access
from echodrive.firmware_bridge.messages import PROTOCOL_VERSION
from echodrive.firmware_bridge.wire import DEFAULT_BAUD, DEFAULT_BITRATE, LinkKind

SYS_CLASS_NET = Path("/sys/class/net")
IFF_UP = 0x1  # the administrative "up" bit of /sys/class/net/IFACE/flags

#: Open failures that may pass by themselves: the device is not there (yet),
#: is re-enumerating, or another program holds it for a moment.
TRANSIENT_ERRNOS = frozenset(
    {errno.ENOENT, errno.ENODEV, errno.ENXIO, errno.ENETDOWN, errno.EBUSY, errno.EAGAIN, errno.EIO}
)


def errno_of(exc: BaseException | None) -> int | None:
    """The first errno along an exception's cause chain (LinkError wraps the OS error)."""
    for _ in range(10):
        if exc is None:
            return None
        number = getattr(exc, "errno", None)
        if isinstance(number, int):
            return number
        exc = exc.__cause__ or exc.__context__
    return None


def is_transient(exc: LinkError, url: str | LinkUrl | None = None) -> bool:
    """True if waiting may fix this open failure: see :data:`TRANSIENT_ERRNOS`, and a
    refusal by the kernel's device cgroup (EPERM on a port whose file permissions
    allow this process: :func:`refused_by_device_cgroup`), which a reload or
    restart of the unit cures when its DeviceAllow= names a driver loaded late."""
    number = errno_of(exc)
    if number in TRANSIENT_ERRNOS:
        return True
    return number == errno.EPERM and url is not None and refused_by_device_cgroup(url)


def refused_by_device_cgroup(url: str | LinkUrl) -> bool:
    """True if the URL's port file lets this process read and write it (so an EPERM
    opening it came from the device cgroup, not from the file's permissions)."""
    try:
        parsed = url if isinstance(url, LinkUrl) else parse_link_url(url)
    except ConfigError:
        return False
    if parsed.kind not in (LinkKind.SERIAL, LinkKind.CAN_SLCAN):
        return False
    found = port_access(parsed.channel)
    return found is not None and found.file_access_ok


def _device_cgroup_note(url: LinkUrl) -> str:
    """Why a unit that allows the port's class may still refuse it, and the cure."""
    try:
        major = os.major(os.stat(url.channel).st_rdev)
    except OSError:
        major = None
    number = f"char-{major}" if major else "char-MAJOR"
    return (
        f". If the unit already names this device's class, systemd looked the name up in "
        "/proc/devices when the unit started, before the driver was loaded (a board plugged "
        f"in after boot): allow its major number instead, DeviceAllow={number} rw (the shipped "
        "unit does so for ttyUSB and ttyACM); systemctl daemon-reload or a restart applies "
        "it, and --wait-for-link keeps retrying meanwhile"
    )


def open_car_link(url: str | LinkUrl, *, sys_net: Path = SYS_CLASS_NET) -> Link:
    """Open the car's link by URL, after the SocketCAN check.

    Raises:
        ConfigError: the URL does not parse.
        LinkError: the port cannot be opened; the cause carries the errno, so
            :func:`is_transient` can judge it.
    """
    parsed = url if isinstance(url, LinkUrl) else parse_link_url(url)
    if parsed.kind is LinkKind.CAN_SOCKETCAN:
        _check_socketcan(parsed, sys_net)
    try:
        return open_link(parsed)
    except LinkError as exc:
        if errno_of(exc) == errno.EPERM and refused_by_device_cgroup(parsed):
            raise LinkError(f"{exc}{_device_cgroup_note(parsed)}") from exc
        raise


def _check_socketcan(url: LinkUrl, sys_net: Path) -> None:
    """LinkError (ENODEV, ENETDOWN) unless the interface exists and is up."""
    if not sys_net.is_dir():
        return  # not Linux sysfs: let python-can judge
    iface = sys_net / url.channel
    if not iface.exists():
        raise LinkError(
            f"cannot open {url.text}: there is no network interface {url.channel}. An MCP2515 "
            "HAT needs dtparam=spi=on and dtoverlay=mcp2515-can0,oscillator=...,interrupt=... "
            "in /boot/firmware/config.txt and a reboot (dmesg | grep -i mcp251x shows if it "
            "was found); a USB-CAN adapter speaking slcan is can:slcan:/dev/ttyACM0"
        ) from OSError(errno.ENODEV, os.strerror(errno.ENODEV))
    try:
        flags = int((iface / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return
    if not flags & IFF_UP:
        raise LinkError(
            f"cannot open {url.text}: {url.channel} exists but is down; bring it up with "
            f"sudo ip link set {url.channel} up type can bitrate {DEFAULT_BITRATE} restart-ms 100, "
            "or at every boot with deploy/systemd/80-can0.network (docs/raspberry-pi.md)"
        ) from OSError(errno.ENETDOWN, os.strerror(errno.ENETDOWN))


def noise_advice(url: str | LinkUrl) -> str:
    """What to check when input arrives on the link but not one valid frame does.

    A port that is another device's (a GPS, a modem, the wrong USB adapter),
    or the right one read at the wrong baud or bit rate, gives bytes the
    decoder throws away and nothing it accepts: the status line says so
    instead of looking like silence.
    """
    try:
        parsed = url if isinstance(url, LinkUrl) else parse_link_url(url)
    except ConfigError:
        return f"is {url} the microcontroller's link?"
    if parsed.kind is LinkKind.SERIAL:
        return (
            f"is {parsed.channel} the microcontroller's port, and {parsed.baud} baud its "
            f"firmware's rate (echodrive's firmware: {DEFAULT_BAUD}; ?baud=N in --link)? "
            "Another device's port, a wrong baud rate, or firmware of another protocol "
            f"version (this host's: {PROTOCOL_VERSION}; reflash it) looks like this"
        )
    if parsed.kind is LinkKind.CAN_SLCAN:
        return (
            f"is {parsed.channel} the CAN adapter, and {parsed.bitrate} bit/s the bus's bit "
            f"rate (the microcontroller's; echodrive's default: {DEFAULT_BITRATE})? A wrong bit "
            "rate, or a bus whose other nodes are all that is heard, looks like this"
        )
    return (
        f"is the microcontroller on {parsed.channel}, and does the bus run at its bit rate "
        f"(ip -details link show {parsed.channel}; echodrive's default: {DEFAULT_BITRATE})? "
        "A wrong bit rate, or a bus whose other nodes are all that is heard, looks like this"
    )
