"""Why a device file refused to open: file permissions, group, console or device cgroup.

EACCES and EPERM on a serial port have four common causes on a car
computer, each with its own fix: the user lacks the port's group (usually
``dialout``), the serial login console holds the UART (group ``tty``), the
group may not read and write it (the mode a udev rule set), or the
permissions allow it and the kernel's device cgroup refused it (a systemd
unit with ``DevicePolicy=closed`` whose ``DeviceAllow=`` does not name the
port's class). :func:`port_access` gathers the facts, :func:`permission_advice`
says which cause it is. The stdlib only: this is on the car's path.
"""

from __future__ import annotations

import errno
import grp
import os
import pwd
from dataclasses import dataclass
from pathlib import Path

__all__ = ["PortAccess", "device_class", "permission_advice", "port_access"]

PROC_DEVICES = Path("/proc/devices")
#: Device classes a unit may allow by name: the Pi's GPIO UART drivers are built
#: into its kernel, so /proc/devices always lists them when the unit starts.
#: Any other class (ttyUSB, ttyACM: drivers loaded as modules, maybe after the
#: unit started) is allowed by its major number, as the shipped unit does.
BUILT_IN_CLASSES = frozenset({"ttyS", "ttyAMA"})


@dataclass(frozen=True)
class PortAccess:
    """What decides whether this process may open a device file."""

    path: str  # the device as named in the URL
    device: str  # the file it resolves to (/dev/serial0 -> /dev/ttyS0)
    owner: str
    group: str
    mode: int  # permission bits, e.g. 0o660
    user: str  # who this process runs as
    in_group: bool  # the process has the file's group (primary or supplementary)
    file_access_ok: bool  # the file's permissions let this process read and write it
    device_class: str | None  # /proc/devices name of the major number (ttyS, ttyAMA, ttyUSB)
    major: int  # the device's major number (188 ttyUSB, 166 ttyACM, 4 ttyS, 204 ttyAMA)


def port_access(path: str) -> PortAccess | None:
    """Examine ``path``; None if it cannot be stat()ed (then there is nothing to explain)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    device = os.path.realpath(path)
    return PortAccess(
        path=path,
        device=device,
        owner=_name(pwd.getpwuid, st.st_uid),
        group=_name(grp.getgrgid, st.st_gid),
        mode=st.st_mode & 0o777,
        user=_name(pwd.getpwuid, os.geteuid()),
        in_group=st.st_gid == os.getegid() or st.st_gid in os.getgroups(),
        file_access_ok=os.access(path, os.R_OK | os.W_OK),
        device_class=device_class(os.major(st.st_rdev), os.path.basename(device)),
        major=os.major(st.st_rdev),
    )


def _name(lookup, number: int) -> str:
    try:
        return lookup(number)[0]
    except KeyError:
        return str(number)


def device_class(major: int, basename: str, proc_devices: Path = PROC_DEVICES) -> str | None:
    """The systemd ``char-NAME`` class of a character device: its /proc/devices name.

    A major number may carry several names (4: tty and ttyS); the longest one
    the device's file name starts with is the class.
    """
    try:
        text = proc_devices.read_text()
    except OSError:
        return None
    names = []
    for line in text.split("Block devices:")[0].splitlines():
        number, _, name = line.strip().partition(" ")
        if number.isdigit() and int(number) == major and basename.startswith(name.strip()):
            names.append(name.strip())
    return max(names, key=len) if names else None


def permission_advice(number: int, access: PortAccess) -> str:
    """What to do about a device that refused to open with EACCES or EPERM."""
    where = f"{access.path}" + (f" (-> {access.device})" if access.device != access.path else "")
    facts = f"{where} is {access.owner}:{access.group} mode {access.mode:04o}"
    if access.file_access_ok:
        klass = access.device_class
        entry = klass if klass in BUILT_IN_CLASSES else str(access.major)
        return (
            f"{errno.errorcode.get(number, number)}: {facts}, which lets {access.user} open it, "
            "so the kernel's device cgroup refused it, not the file permissions. Under systemd "
            "DevicePolicy=closed allows only the unit's DeviceAllow= devices: add "
            f"DeviceAllow=char-{entry} rw to echodrive.service (the shipped unit allows "
            "char-188 and char-166, ttyUSB and ttyACM by major number, and char-ttyS and "
            "char-ttyAMA by name), then sudo systemctl daemon-reload"
        )
    if access.group == "tty":
        return (
            f"permission denied: {facts}: the serial login console holds this UART. Free it "
            "with sudo raspi-config -> Interface Options -> Serial Port -> login shell: No, "
            "serial port hardware: Yes, then reboot"
        )
    if not access.in_group:
        return (
            f"permission denied: {facts}, and {access.user} is not in group {access.group}: "
            f"sudo usermod -aG {access.group} {access.user}, then log in again (the service "
            f"gets the group from SupplementaryGroups={access.group})"
        )
    return (
        f"permission denied: {facts}: {access.user} is in group {access.group}, but the group "
        "may not read and write it (a udev rule sets the mode; see docs/raspberry-pi.md)"
    )
