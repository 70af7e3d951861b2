"""Pseudo-terminals with a stable path, for the emulator's serial and slcan transports.

A pty transport announces a *stable path*: a symlink (like udev's
``/dev/serial/by-id`` links) that points at the current ``/dev/pts/N``. A
simulated disconnect removes the link and closes the pty; the return makes a
new pty and points the same link at it, so the host reopens the same path.

The device tells "a host has the port open" from its master: reads fail with
EIO while nobody holds the slave. On Linux that is so only after the slave
was opened once: the master of a slave that was never opened reads EAGAIN,
exactly as with a host that has it open and sent nothing, so a device would
take a port nobody opened yet for a host and talk into the void.
:func:`open_pty` therefore opens the slave once itself (:func:`prime`) before
anyone is told the path.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import select
import stat
import struct
import tempfile
import termios
import tty
from pathlib import Path

from echodrive.errors import ConfigError, LinkError

__all__ = [
    "StablePty",
    "is_char_device",
    "open_existing",
    "open_pty",
    "prime",
    "readable",
    "slave_name",
]

_TIOCGPTN = getattr(termios, "TIOCGPTN", 0x80045430)  # Linux: the pty's number
_TIOCSPTLCK = getattr(termios, "TIOCSPTLCK", 0x40045431)  # Linux: (un)lock the slave


def slave_name(master: int) -> str:
    """The ``/dev/pts/N`` of a pty master."""
    (number,) = struct.unpack("I", fcntl.ioctl(master, _TIOCGPTN, b"\0" * 4))
    return f"/dev/pts/{number}"


def prime(master: int) -> None:
    """Open the slave once, raw, and close it: from now on the master reads EIO
    while no host has the slave open (see the module docstring)."""
    slave = os.open(slave_name(master), os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        tty.setraw(slave)
    finally:
        os.close(slave)


def open_pty() -> tuple[int, str]:
    """A new pty, primed: (master fd, non-blocking; the slave's path)."""
    master = os.open("/dev/ptmx", os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        fcntl.ioctl(master, _TIOCSPTLCK, struct.pack("i", 0))  # unlockpt()
        prime(master)
        return master, slave_name(master)
    except OSError:
        os.close(master)
        raise


class StablePty:
    """A pty whose slave is reachable through a symlink that survives re-creation.

    The device closes its own slave fd at once, so reads on the master fail
    with EIO exactly while no host has the port open: that is how the device
    knows a host is there (a CDC-ACM gadget sees the same through DTR).
    """

    def __init__(self, link_path: str | None, name: str) -> None:
        if link_path is None:
            self._tmpdir: str | None = tempfile.mkdtemp(prefix="echodrive-emu-")
            self.link = Path(self._tmpdir) / name
        else:
            self._tmpdir = None
            self.link = Path(link_path)
            if self.link.is_symlink() and not self.link.exists():
                self.link.unlink()  # dangling link left by a killed emulator
            elif self.link.exists() or self.link.is_symlink():
                raise ConfigError(
                    f"--port {link_path}: already exists and is not a serial device; "
                    "give a new path for the emulator's link"
                )
            if not self.link.parent.is_dir():
                raise ConfigError(f"--port {link_path}: folder {self.link.parent} does not exist")
        self.master = -1
        self.open()

    def open(self) -> None:
        master, name = open_pty()
        self.master = master
        tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(name, tmp)
        os.replace(tmp, self.link)  # atomic re-point: the path is never half-made

    def shut(self) -> None:
        """Remove the link and close the pty (the host's reads fail with EIO)."""
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()
        if self.master >= 0:
            with contextlib.suppress(OSError):
                os.close(self.master)
        self.master = -1

    def remove(self) -> None:
        self.shut()
        if self._tmpdir is not None:
            with contextlib.suppress(OSError):
                os.rmdir(self._tmpdir)
            self._tmpdir = None


def readable(fd: int, timeout_s: float) -> bool:
    if fd < 0:
        return False
    ready, _, _ = select.select([fd], [], [], timeout_s)
    return bool(ready)


def is_char_device(path: str) -> bool:
    """True for an existing serial device (or a link to one, like /dev/serial/by-id/...)."""
    try:
        return stat.S_ISCHR(os.stat(path).st_mode)
    except OSError:
        return False


def open_existing(port: str, baud: int):
    """Open a real serial device (e.g. a USB-serial adapter wired to the car computer)."""
    import serial

    try:
        return serial.Serial(port, baudrate=baud, timeout=0, exclusive=True)
    except (serial.SerialException, OSError) as exc:
        raise LinkError(
            f"cannot open {port}: {exc} (is it in use? is your user in the dialout group? "
            "sudo usermod -aG dialout $USER)"
        ) from exc
