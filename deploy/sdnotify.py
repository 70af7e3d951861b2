"""Telling systemd how the runtime is doing: READY, WATCHDOG pings, STATUS (sd_notify(3)).

The protocol is one datagram of newline-separated ``KEY=VALUE`` lines to the
AF_UNIX socket named in ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the
abstract namespace); the standard library's socket module is all it takes.
echodrive.service is ``Type=notify`` with ``WatchdogSec=``:

- while the link is not there yet (``--wait-for-link``), every ping is
  ``EXTEND_TIMEOUT_USEC``: systemd's start timeout is pushed on as long as
  the loop turns, so a car may wait for its microcontroller for hours, but
  a loop that hangs while waiting is still killed and restarted;
- ``READY=1`` once the link is up, then ``WATCHDOG=1`` pings;
- ``STOPPING=1`` when the run ends.

:class:`ServiceNotifier.alive` is called once per loop iteration and sends
at most one ping per half watchdog period (sd_watchdog_enabled(3)'s advice),
so the pings stop when the loop stops, whatever other threads still do.
Sending never raises: a car keeps driving if systemd's socket goes away.
The stdlib only: this is on the car's path.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping

log = logging.getLogger(__name__)

#: [s] ping period while no watchdog is configured: the start timeout is
#: still extended, by twice this, while the link is awaited.
DEFAULT_PING_S = 5.0


class ServiceNotifier:
    """sd_notify messages to ``$NOTIFY_SOCKET``; use :meth:`from_environment`.

    Args:
        address: the socket's address (a path, or ``\\0name`` for an abstract one).
        watchdog_s: systemd's watchdog timeout [s] (``$WATCHDOG_USEC``), None if off.
        clock: monotonic seconds, replaceable in tests.
    """

    def __init__(
        self,
        address: str,
        watchdog_s: float | None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._address = address
        self.watchdog_s = watchdog_s
        self.ping_s = watchdog_s / 2.0 if watchdog_s else DEFAULT_PING_S  # [s]
        self._clock = clock
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._next_ping_s = 0.0  # [s] on clock
        self.ready = False
        self._link_up: bool | None = None
        self._failed = False

    @classmethod
    def from_environment(
        cls, environ: Mapping[str, str] = os.environ, pid: int | None = None
    ) -> ServiceNotifier | None:
        """The notifier systemd asked for, or None when not run by systemd as ``Type=notify``.

        ``$WATCHDOG_PID``, when set, must be this process (as in libsystemd);
        the watchdog is off otherwise, and also when ``$WATCHDOG_USEC`` is
        missing or not a positive number.
        """
        name = environ.get("NOTIFY_SOCKET", "")
        if not name or name[0] not in "/@":
            return None
        address = "\0" + name[1:] if name[0] == "@" else name
        watchdog_s = None
        try:
            usec = int(environ.get("WATCHDOG_USEC", "0"))
            owner = int(environ.get("WATCHDOG_PID", str(pid or os.getpid())))
        except ValueError:
            usec, owner = 0, -1
        if usec > 0 and owner == (pid or os.getpid()):
            watchdog_s = usec / 1e6
        return cls(address, watchdog_s)

    def send(self, **fields: str | int) -> bool:
        """One message (``READY=1``, ``STATUS=...``); False if it could not be sent."""
        payload = "\n".join(f"{key}={value}" for key, value in fields.items()).encode()
        try:
            self._sock.sendto(payload, self._address)
        except OSError as exc:
            if not self._failed:  # said once: a car without systemd's socket still drives
                log.warning("cannot notify systemd at %s: %s", self._address.lstrip("\0"), exc)
                self._failed = True
            return False
        return True

    def alive(self, link_up: bool, url: str) -> None:
        """The control loop turned once; ``link_up`` says whether its link is open."""
        if link_up != self._link_up:
            self._link_up = link_up
            status = f"driving on {url}" if link_up else f"waiting for the link {url}"
            if link_up and not self.ready:
                self.ready = True
                self.send(READY=1, STATUS=status)
                self._next_ping_s = 0.0  # the first watchdog ping right away
            else:
                self.send(STATUS=status)
        now_s = self._clock()
        if now_s < self._next_ping_s:
            return
        self._next_ping_s = now_s + self.ping_s
        if self.ready:
            if self.watchdog_s:
                self.send(WATCHDOG=1)
        else:
            extend_s = self.watchdog_s or 2.0 * self.ping_s
            self.send(EXTEND_TIMEOUT_USEC=round(extend_s * 1e6))

    def stopping(self, reason: str) -> None:
        """The run is ending (motors commanded STOP next)."""
        self.send(STOPPING=1, STATUS=f"stopping: {reason}")

    def close(self) -> None:
        self._sock.close()
