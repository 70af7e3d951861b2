"""Fakes of the control loop's surroundings: a scripted link, a port that fails, a policy.

Each rule of the loop (answering, validation, watchdog, reconnect, STOP on
crash) is checked against these, one at a time, without a device.
"""

from __future__ import annotations

import errno
import os
import threading
import time

import numpy as np

from echodrive.deploy.carconfig import CarConfig, RuntimeTiming
from echodrive.deploy.runtime import ControlLoop, RunLimits
from echodrive.errors import LinkError
from echodrive.firmware_bridge.fields import NO_ECHO_BIT
from echodrive.firmware_bridge.host import DeviceReset, LinkCounters
from echodrive.firmware_bridge.messages import NO_ECHO_MM, MotorCommand, SensorFrame
from echodrive.layout import Action

FAST = RuntimeTiming(
    watchdog_timeout_s=0.05, reconnect_backoff_initial_s=0.01, reconnect_backoff_max_s=0.04
)


def frame(seq: int, near_mm: int = 1500, status=None) -> SensorFrame:
    """A frame whose front sensor reads ``near_mm``; the fake policy turns below 1 m.

    The leftmost sensor has no echo (status NO_ECHO, as firmware reports it)
    unless ``status`` says otherwise.
    """
    ranges = [2000, 2000, 2000, near_mm, 2000, 2000, NO_ECHO_MM]
    if status is None:
        status = [NO_ECHO_BIT if mm == NO_ECHO_MM else 0 for mm in ranges]
    return SensorFrame(tuple(ranges), tuple(status), device_time_us=seq * 1000, seq=seq % 256)


class FakePolicy:
    """Turns LEFT when the front reads under 1 m, else FORWARD; can be told to crash."""

    kind = "fake"
    recovery = None  # a model exported without recovery settings

    def __init__(self) -> None:
        self.seen: list[np.ndarray] = []
        self.crash_after: int | None = None

    def act(self, ranges: np.ndarray) -> Action:
        self.seen.append(ranges.copy())
        if self.crash_after is not None and len(self.seen) > self.crash_after:
            raise RuntimeError("policy blew up")
        return Action.LEFT if ranges[3] < 1.0 else Action.FORWARD

    def q_values(self, ranges: np.ndarray) -> np.ndarray:
        return np.array([1.0, 0.0, float(ranges[3]), -1.0], dtype=np.float32)


class FakeLink:
    """Plays a script: frames, ``("silence", s)`` (recv times out), ``("lost",)``
    (LinkError) or ``("reset", cause)`` (the device reset after it was armed).

    It has the parts of :class:`~echodrive.firmware_bridge.host.Link` the loop
    uses; its counters say two CRC errors, so sums over links can be checked.
    """

    def __init__(self, script, sent: list) -> None:
        self.script = list(script)
        self.sent = sent
        self.closed = False
        self.counters = LinkCounters(crc_errors=2)
        self.last_status = None
        self._silent_until = 0.0
        self._resets: list[DeviceReset] = []
        self.arming: list[MotorCommand] = []  # what arm() sent

    def recv(self, timeout: float):
        assert timeout > 0
        now = time.monotonic()
        if now < self._silent_until:
            time.sleep(min(timeout, self._silent_until - now))
            return None
        if not self.script:
            time.sleep(timeout)
            return None
        item = self.script.pop(0)
        if isinstance(item, SensorFrame):
            return item
        if item[0] == "silence":
            self._silent_until = now + item[1]
            return None
        if item[0] == "reset":
            self._resets.append(DeviceReset(at_s=1.5, cause=item[1]))
            return None
        raise LinkError("port vanished")

    def send(self, message) -> None:
        if self.closed:
            raise LinkError("closed")
        self.sent.append((time.monotonic(), message))

    def arm(self, answers_seq: int) -> None:
        """The device's arming STOP, sent as Link.arm sends it."""
        stop = MotorCommand(int(Action.STOP), 0, 0, answers_seq=answers_seq)
        self.send(stop)
        self.arming.append(stop)

    def take_device_resets(self) -> list[DeviceReset]:
        resets, self._resets = self._resets, []
        return resets

    def close(self) -> None:
        self.closed = True


class FakePort:
    """``open_link`` stand-in: hands out FakeLinks, failing while the port is 'unplugged'.

    ``fail_opens`` re-opens fail after the first open; ``fail_first`` opens fail
    from the very first (a port not there yet), with ``open_errno`` as the cause.
    """

    def __init__(
        self, *scripts, fail_opens: int = 0, fail_first: int = 0, open_errno: int = errno.ENODEV
    ) -> None:
        self.scripts = list(scripts)
        self.fail_opens = fail_opens
        self.fail_first = fail_first
        self.open_errno = open_errno
        self.sent: list[tuple[float, MotorCommand]] = []
        self.opens: list[tuple[float, bool]] = []
        self.links: list[FakeLink] = []

    def __call__(self, url: str) -> FakeLink:
        first = not self.opens
        if self.fail_first > 0 or (not first and self.fail_opens > 0):
            if self.fail_first > 0:
                self.fail_first -= 1
            else:
                self.fail_opens -= 1
            self.opens.append((time.monotonic(), False))
            raise LinkError(f"{url}: no such port") from OSError(
                self.open_errno, os.strerror(self.open_errno)
            )
        self.opens.append((time.monotonic(), True))
        self.links.append(FakeLink(self.scripts.pop(0) if self.scripts else [], self.sent))
        return self.links[-1]

    def commands(self) -> list[MotorCommand]:
        return [m for _, m in self.sent]

    def drive_commands(self) -> list[MotorCommand]:
        """The commands without each link's arming STOP."""
        arming = {id(m) for link in self.links for m in link.arming}
        return [m for _, m in self.sent if id(m) not in arming]


FAST_CAR = CarConfig(timing=FAST)


def run_loop(port, car=FAST_CAR, policy=None, limits=None, tel=None):
    policy = policy or FakePolicy()
    limits = limits or RunLimits()
    loop = ControlLoop(policy, "fake:", car, port, telemetry=tel)
    with loop:
        reason = loop.run(threading.Event(), limits)
    return loop, reason, policy
