"""The control loop's side of the live page: what it publishes, and the page's say in it.

:class:`LiveState` is the loop's supervisor (``ControlLoop(supervisor=...)``).
Each cycle the loop asks it which command to send (the page's
:class:`~echodrive.deploy.dashboard.controls.Controls` decide) and hands it
the cycle's facts; each loop iteration it collects the page's changes for
the telemetry. Publishing is one assignment of a tuple, never a wait: the
page's server thread builds its JSON from the latest tuple at its own rate
(:meth:`snapshot`), so a slow or absent page cannot hold the loop.
"""

from __future__ import annotations

import collections
import dataclasses
import time

import numpy as np

from echodrive.deploy.dashboard.controls import Controls
from echodrive.firmware_bridge.fields import HELD_BIT, NO_ECHO_BIT
from echodrive.firmware_bridge.messages import NO_ECHO_MM
from echodrive.layout import ACTION_NAMES, SENSOR_ANGLES_DEG, motion_name

LINK_PERIOD_S = 0.1  # [s] how often the loop publishes its link state and counters
LATENCY_WINDOW = 512  # cycles whose latencies give the page's p50/p99


class LiveState:
    """What the page shows of a running loop, and the page's controls over it.

    Args:
        controls: the page's requests.
        policy: the loop's policy (its ``allowed(ranges)`` is shown).
        about: fixed facts shown on the page (model, algorithm, link URL, car).
        angles_deg: the sensors' angles, for the sonar view [deg].
    """

    def __init__(
        self, controls: Controls, policy, about: dict, angles_deg=SENSOR_ANGLES_DEG
    ) -> None:
        self.controls = controls
        self._policy = policy
        self._about = {**about, "angles_deg": list(angles_deg), "actions": list(ACTION_NAMES)}
        self._cycle: tuple | None = None  # the latest cycle, replaced whole (one assignment)
        self._link: dict = {"connected": False}
        self._next_link_s = 0.0
        self._latencies: collections.deque[int] = collections.deque(maxlen=LATENCY_WINDOW)
        self.t0 = time.monotonic()

    # -- called by the control loop, in its thread ---------------------------------------

    def command(self, motion: int, left: int, right: int) -> tuple[int, int, int]:
        """The command to send instead of the loop's (motion, left, right)."""
        return self.controls.command(motion, left, right)

    def observe(self, frame, action, motion, duty, latency_us: int, ranges_m) -> None:
        """One cycle's facts, published for the page; ``action`` None for a frame the loop
        refused (a faulty sensor), which is shown but was not acted on."""
        allowed = None
        if action is not None:
            self._latencies.append(int(latency_us))
            allowed = [bool(a) for a in self._policy.allowed(ranges_m)]
        self._cycle = (time.monotonic() - self.t0, frame.seq, tuple(frame.ranges_mm),
                       tuple(frame.status), action, motion, tuple(duty), allowed,
                       int(latency_us))  # fmt: skip

    def tick(self, loop) -> list[tuple[str, dict]]:
        """Once per loop iteration: the link state (every LINK_PERIOD_S) and the page's changes."""
        now = time.monotonic()
        if now >= self._next_link_s:
            self._next_link_s = now + LINK_PERIOD_S
            self._link = self._link_state(loop)
        return self.controls.take_events()

    def _link_state(self, loop) -> dict:
        counters = loop.stats.link_counters(loop.link)
        status = loop.link.last_status if loop.link is not None else None
        recovery = loop.recovery
        return {
            "connected": loop.link is not None,
            "reconnecting": loop.link is None,
            "url": loop.url,
            "counters": dataclasses.asdict(counters),
            "frames_lost": loop.stats.frames_lost,
            "frames_faulted": loop.stats.frames_faulted,
            "cycles": loop.stats.cycles,
            "watchdog_trips_host": len(loop.watchdog.trips),
            "watchdog_device": None if status is None else int(status.watchdog),
            "device_faults": None if status is None else int(status.fault_flags),
            "reconnects": len(loop.reconnector.history),
            "recovery": None if recovery is None else recovery.phase_name(0),
            "recoveries": loop.stats.recoveries,
        }

    # -- called by the page's server, in its thread --------------------------------------

    def about(self) -> dict:
        return self._about

    def snapshot(self) -> dict:
        """The latest state as a JSON-ready dict."""
        cycle, link = self._cycle, self._link  # each read once: the loop may replace them
        out: dict = {"type": "state", "link": link, "controls": self.controls.state()}
        recent = tuple(self._latencies)  # copied in one step: the loop appends meanwhile
        lat = np.array(recent, dtype=np.int64) if recent else None
        out["latency_us"] = (
            None
            if lat is None
            else {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99))}
        )
        if cycle is not None:
            t_s, seq, ranges_mm, status, action, motion, duty, allowed, latency_us = cycle
            out["cycle"] = {
                "t_s": round(t_s, 3),
                "seq": seq,
                "ranges_m": [None if mm == NO_ECHO_MM else mm / 1000.0 for mm in ranges_mm],
                "no_echo": [mm == NO_ECHO_MM for mm in ranges_mm],
                "held": [bool(s & HELD_BIT) for s in status],
                "faulty": [bool(s & ~(NO_ECHO_BIT | HELD_BIT)) for s in status],
                "acted_on": action is not None,
                "action": None if action is None else ACTION_NAMES[action],
                "motion": None if motion is None else motion_name(motion),
                "duty_permille": list(duty),
                "allowed": allowed,
                "latency_us": latency_us,
            }
        return out
