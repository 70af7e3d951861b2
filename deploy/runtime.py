"""The on-car control loop: sensor frame in, policy decision, motor command out.

Each cycle receives a sensor frame, validates it, asks the policy for an
action and sends a MOTOR_COMMAND answering that frame's sequence number, with
the duty the car config gives for the action; a frame that reports a broken
sensor is answered with STOP. When the policy is stuck, the
recovery manoeuvres (:mod:`echodrive.deploy.recovery`) choose the motion
instead: turn on the spot, back up, wait. Around that core:

- safety (:mod:`echodrive.deploy.safety`): the watchdog commands STOP when no
  valid frame came for ``watchdog_timeout_s``, and a lost port is re-opened
  with a doubling backoff while the loop keeps running;
- figures (:mod:`echodrive.deploy.stats`): counters, latency histograms, the
  periodic status line and the run's summary;
- a supervisor (the live page, :mod:`echodrive.deploy.dashboard.live`) may
  replace each command (e-stop, pause, manual drive) and is shown each cycle;
- shutdown: on a stop request, and before any unexpected exception
  propagates, the motors are sent STOP.

This module is on the car's import path: numpy and the firmware bridge only,
never torch, pygame, gymnasium or numba.
"""

from __future__ import annotations

import enum
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from echodrive.deploy.carconfig import CarConfig
from echodrive.deploy.linkcheck import is_transient, noise_advice
from echodrive.deploy.recovery import Recovery
from echodrive.deploy.recovery_config import RecoveryConfig
from echodrive.deploy.safety import Reconnector, Watchdog
from echodrive.deploy.stats import RunStats
from echodrive.deploy.telemetry_sinks import TelemetrySink
from echodrive.errors import LinkError
from echodrive.firmware_bridge.fields import HELD_BIT, MM_TO_M, NO_ECHO_BIT
from echodrive.firmware_bridge.host import Link
from echodrive.firmware_bridge.messages import NO_ECHO_MM, MotorCommand, SensorFrame
from echodrive.layout import NO_ECHO_M, NUM_SENSORS, Action

log = logging.getLogger(__name__)

POLL_S = 0.05  # [s] longest single recv wait, so stop requests are seen promptly


class FrameFault(enum.IntEnum):
    """Why a sensor frame was rejected (it is counted and not acted on)."""

    COUNT = 1  # not exactly NUM_SENSORS ranges and statuses
    RANGE = 2  # a reading outside MIN_RANGE_MM..MAX_RANGE_MM that is not NO_ECHO_MM
    STATUS = 3  # a sensor reports a fault bit (stuck, timeout, stale) or an unknown bit
    NO_ECHO_MISMATCH = 4  # status says no echo but the range is a number


_ACCEPTED_BITS = NO_ECHO_BIT | HELD_BIT


def frame_ranges_m(frame: SensorFrame, out: np.ndarray) -> FrameFault | None:
    """Validate ``frame`` and write its ranges into ``out`` [m], float32 ``(7,)``.

    The conversion is exactly the simulator's: ``float32(mm / 1000.0)``, and
    NO_ECHO_MM -> ``NO_ECHO_M``, so a policy sees bit-identical inputs on the
    car and in simulation. Only the NO_ECHO status bit (with the no-echo
    value) and HELD (a missed ping: the sensor's last good reading, which the
    device repeats for a bounded number of sweeps) are acceptable: STUCK,
    TIMEOUT, STALE or unknown bits mean a broken sensor the policy must not
    drive on. Returns the fault, or None for a valid frame (``out`` is only
    meaningful then).
    """
    ranges, status = frame.ranges_mm, frame.status
    if len(ranges) != NUM_SENSORS or len(status) != NUM_SENSORS:
        return FrameFault.COUNT
    if any(status):
        for mm, bits in zip(ranges, status, strict=True):
            if bits & ~_ACCEPTED_BITS:
                return FrameFault.STATUS
            if bits & NO_ECHO_BIT and mm != NO_ECHO_MM:
                return FrameFault.NO_ECHO_MISMATCH
    try:
        out[:] = [MM_TO_M[mm] for mm in ranges]  # float64 -> float32 rounds as np.float32()
    except KeyError:
        return FrameFault.RANGE
    return None


class StopReason(enum.IntEnum):
    """Why the loop ended."""

    REQUESTED = 0  # SIGINT / SIGTERM / stop event
    MAX_STEPS = 1
    DURATION = 2
    ERROR = 3  # an unexpected exception (motors were sent STOP first)


@dataclass(frozen=True)
class RunLimits:
    """When to end a run by itself (for tests and the HIL runner); None = never."""

    max_steps: int | None = None  # cycles that sent a command
    duration_s: float | None = None  # [s]


class DrivingPolicy(Protocol):
    """What the loop needs of a policy (``echodrive.deploy.policy.Policy`` is one)."""

    def act(self, ranges: np.ndarray) -> Action: ...

    def allowed(self, ranges: np.ndarray) -> list[bool]: ...

    def q_values(self, ranges: np.ndarray) -> np.ndarray: ...


class ControlLoop:
    """Runs a policy against a link until stopped; see the module docstring.

    Args:
        policy: anything with ``act(ranges) -> Action`` and ``q_values(ranges)``.
        link_url: the firmware-bridge URL, re-opened after the port vanishes.
        car: the car config (duty per action, trim, timing).
        open_link: ``url -> Link``; ``echodrive.firmware_bridge.host.open_link``
            on the car, a fake in unit tests.
        telemetry: optional per-cycle record writer.
        recovery: the recovery's settings; None drives with the policy alone.
        liveness: called once per loop iteration with whether the link is up
            (systemd's watchdog pings, :mod:`echodrive.deploy.sdnotify`); a
            loop that hangs stops calling it.
        supervisor: the live page's ``LiveState``: ``command(motion, left,
            right)`` may replace each command, ``observe(...)`` sees each
            frame, ``tick(loop)`` returns its changes as telemetry events.
    """

    def __init__(
        self,
        policy: DrivingPolicy,
        link_url: str,
        car: CarConfig,
        open_link: Callable[[str], Link],
        *,
        telemetry: TelemetrySink | None = None,
        recovery: RecoveryConfig | None = None,
        liveness: Callable[[bool], None] | None = None,
        supervisor: Any = None,
    ) -> None:
        self._policy = policy
        self._supervisor = supervisor
        self._liveness = liveness
        self._url = link_url
        self._timing = car.timing
        self._duty = car.wire_duty_permille
        self._open_link = open_link
        self._telemetry = telemetry
        self._link: Link | None = None
        self._ranges = np.full(NUM_SENSORS, NO_ECHO_M, dtype=np.float32)
        self._t0 = time.monotonic()
        self._answer_seq = 0  # seq of the last valid frame, answered by STOPs
        self.recovery = None if recovery is None else Recovery(recovery, 1)
        self.stats = RunStats()
        self.watchdog = Watchdog(self._timing.watchdog_timeout_s, self._event)
        self.reconnector = Reconnector(link_url, open_link, self._timing, self._event)

    # -- lifecycle -----------------------------------------------------------

    def open(self, *, wait: bool = False) -> None:
        """Open the link the first time.

        A LinkError here is the user's to fix (exit 2), unless ``wait`` is set
        and waiting may fix it (:func:`~echodrive.deploy.linkcheck.is_transient`:
        no port yet, can0 down, busy, a stale device cgroup): then :meth:`run`
        retries it with the reconnect backoff, as for a port that vanished while
        driving.
        """
        try:
            self._link = self._open_link(self._url)
        except LinkError as exc:
            if not (wait and is_transient(exc, self._url)):
                raise
            self._t0 = time.monotonic()
            self.reconnector.lost(0.0, str(exc), at_start=True)
        else:
            self._t0 = time.monotonic()
            self._arm(self._link)
        self.stats.reset_window(0.0)

    def close(self) -> None:
        """Send STOP (if the link is up), fold in its counters and close it; idempotent."""
        if self._link is None:
            return
        self._send_stop("shutdown")
        self._drop_link()

    def __enter__(self) -> ControlLoop:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def now_s(self) -> float:
        """Seconds since the loop started [s], on time.monotonic."""
        return time.monotonic() - self._t0

    # -- the loop ------------------------------------------------------------

    def run(self, stop: threading.Event, limits: RunLimits = RunLimits()) -> StopReason:
        """Drive until ``stop`` is set or a limit is reached; STOP before any crash."""
        cpu0_s = time.process_time()
        try:
            while True:
                reason = self._limit_reached(stop, limits)
                if reason is not None:
                    return reason
                if self._liveness is not None:
                    self._liveness(self._link is not None)
                if self._supervisor is not None:
                    self._supervise()
                if self._link is None:
                    self._try_reconnect(stop)
                else:
                    self._cycle(self._link)
                    self._note_device_resets()
                self._maybe_log_status()
        except BaseException:
            if self._link is not None:
                self._send_stop("error")
            raise
        finally:
            self.stats.loop_cpu_s += time.process_time() - cpu0_s

    def _limit_reached(self, stop: threading.Event, limits: RunLimits) -> StopReason | None:
        if stop.is_set():
            return StopReason.REQUESTED
        if limits.max_steps is not None and self.stats.cycles >= limits.max_steps:
            return StopReason.MAX_STEPS
        if limits.duration_s is not None and self.now_s() >= limits.duration_s:
            return StopReason.DURATION
        return None

    def _cycle(self, link: Link) -> None:
        """Receive one frame (or time out), then act on it or let the watchdog judge."""
        try:
            frame = link.recv(self.watchdog.recv_timeout_s(self.now_s(), POLL_S))
        except LinkError as exc:
            self._on_link_lost(str(exc))
            return
        t_rx_ns = time.perf_counter_ns()
        if frame is None:
            self._check_watchdog(self.now_s())
            return
        if self.stats.frame_received(frame.seq) and self.recovery is not None:
            self._reset_recovery("sequence gap")  # its clock counts sweeps, and some are gone
        fault = frame_ranges_m(frame, self._ranges)
        if fault is not None:
            self._on_faulted_frame(frame, fault)
            return
        self._answer_seq = frame.seq
        self.watchdog.valid_frame(self.now_s())
        action = self._policy.act(self._ranges)
        motion = int(action) if self.recovery is None else self._recover(action)
        left, right = self._duty[motion]
        if self._supervisor is not None:
            motion, left, right = self._supervisor.command(motion, left, right)
        try:
            link.send(MotorCommand(motion, left, right, answers_seq=frame.seq))
        except LinkError as exc:
            self._on_link_lost(str(exc))
            return
        latency_us = (time.perf_counter_ns() - t_rx_ns) // 1000
        self.stats.cycle_done(latency_us)
        if self._supervisor is not None:
            self._supervisor.observe(frame, action, motion, (left, right), latency_us, self._ranges)
        if self._telemetry is not None:
            self._telemetry.write_cycle(
                self._telemetry.now_s(),
                frame.device_time_us,
                frame.seq,
                frame.ranges_mm,
                action,
                self._policy.q_values(self._ranges),
                float(latency_us),
                motion=motion,
                duty_permille=(left, right),
            )

    def _recover(self, action: Action) -> int:
        """The Motion the recovery makes of the policy's ``action``; its changes are logged."""
        rec = self.recovery
        motion = rec.step_one(
            self._ranges.tolist(), self._policy.allowed(self._ranges), int(action)
        )
        for ev in rec.events:
            self._recovery_event(ev.kind, ev.phase.name.lower(), ev.reason)
        return motion

    def _reset_recovery(self, why: str) -> None:
        rec = self.recovery
        rec.reset()
        for ev in rec.events:
            self._recovery_event(ev.kind, ev.phase.name.lower(), why)
        rec.events = []

    def _recovery_event(self, kind: str, phase: str, reason: str) -> None:
        if kind == "start":
            self.stats.recoveries += 1
        log.info("recovery %s: %s (%s)", kind, phase, reason)
        self._event("recovery", step=kind, phase=phase, reason=reason)

    def _on_faulted_frame(self, frame: SensorFrame, fault: FrameFault) -> None:
        """A valid frame the policy must not drive on: answer it with STOP at once.

        The device then stops within the cycle instead of driving on its last
        command until a watchdog runs out, and the STOPs keep its watchdog fed.
        The host's watchdog still judges: only a frame it drives on clears it.
        """
        self.stats.frames_faulted += 1
        if self._supervisor is not None:
            self._supervisor.observe(frame, None, None, (0, 0), 0, None)
        log.debug("faulted sensor frame seq %d (%s): answered with STOP", frame.seq, fault.name)
        self._event("faulted_frame", seq=frame.seq, reason=fault.name.lower())
        if self.recovery is not None:
            self._reset_recovery("sensor fault")
        self._answer_seq = frame.seq
        self._send_stop("faulted frame")
        self._check_watchdog(self.now_s())

    # -- safety ----------------------------------------------------------------

    def _check_watchdog(self, now_s: float) -> None:
        if self.watchdog.stop_due(now_s, link_down=self._link is None):
            if self.recovery is not None:
                self._reset_recovery("watchdog")
            self._send_stop("watchdog")

    def _send_stop(self, why: str) -> None:
        """Best-effort STOP answering the last valid frame; a dead link is handled, not raised."""
        left, right = self._duty[Action.STOP]
        try:
            self._link.send(MotorCommand(int(Action.STOP), left, right, self._answer_seq))
        except LinkError as exc:
            log.warning("could not send STOP (%s): %s", why, exc)
            if why == "watchdog":
                self._on_link_lost(str(exc))
            return
        self.stats.stops_sent += 1
        log.debug("STOP sent (%s)", why)

    def _supervise(self) -> None:
        """The live page's changes go to the telemetry; an e-stop's STOP goes out at once.

        An e-stop or a change of who drives ends any recovery manoeuvre: what it
        counted and turned no longer describes the car.
        """
        for kind, fields in self._supervisor.tick(self):
            self._event(kind, **fields)
            if self.recovery is not None and kind in ("estop", "mode"):
                self._reset_recovery(f"live page {kind}")
            if kind == "estop" and fields["latched"] and self._link is not None:
                self._send_stop("estop")

    @property
    def link(self) -> Link | None:
        """The open link, None while it is lost."""
        return self._link

    @property
    def url(self) -> str:
        return self._url

    def _on_link_lost(self, reason: str) -> None:
        now_s = self.now_s()
        if self.recovery is not None:
            self._reset_recovery("link lost")
        self._drop_link()
        self.reconnector.lost(now_s, reason)

    def _drop_link(self) -> None:
        """Close the link (idempotent) and add its counters to the run's totals."""
        link, self._link = self._link, None
        self.stats.link_closed(link)
        try:
            link.close()
        except Exception as exc:  # closing a vanished port may fail; it is gone either way
            log.debug("closing the lost link failed: %s", exc)

    def _try_reconnect(self, stop: threading.Event) -> None:
        """One reconnect attempt when its backoff has elapsed (the watchdog keeps running)."""
        wait_s = self.reconnector.wait_s(self.now_s())
        if wait_s > 0:
            stop.wait(min(wait_s, POLL_S))
            self._check_watchdog(self.now_s())
            return
        self._link = self.reconnector.attempt(self.now_s)
        if self._link is not None:
            self._arm(self._link)

    def _arm(self, link: Link) -> None:
        """A link just opened: arm the device, a STOP before anything else (Link.arm)."""
        try:
            link.arm(self._answer_seq)
        except LinkError as exc:
            self._on_link_lost(str(exc))
            return
        self.stats.stops_sent += 1

    def _note_device_resets(self) -> None:
        """A reset the host did not ask for leaves the device disarmed: tell the telemetry."""
        for reset in self._link.take_device_resets() if self._link is not None else ():
            self._event("device_reset", cause=reset.cause_names, link_s=reset.at_s)

    # -- reporting -----------------------------------------------------------

    def _event(self, kind: str, **fields: Any) -> None:
        if self._telemetry is not None:
            self._telemetry.write_event(self._telemetry.now_s(), kind, **fields)

    def _maybe_log_status(self) -> None:
        """Every ``status_period_s``: one log line with the window's rate and latency p99."""
        now_s = self.now_s()
        if not self.stats.status_due(now_s, self._timing.status_period_s):
            return
        counters = self.stats.link_counters(self._link)
        trips, reconnects = len(self.watchdog.trips), len(self.reconnector.history)
        line, noise_only = self.stats.status_line(now_s, counters, trips, reconnects)
        if noise_only:
            log.warning("%s: %s", line, noise_advice(self._url))
        else:
            log.info("%s", line)
            if self.watchdog.last_valid_s is None:
                log.warning("no valid sensor frame yet after %.1f s on %s", now_s, self._url)

    def summary(self, reason: StopReason, *, error: str | None = None) -> dict:
        """The run's figures as a JSON-ready dict (written by ``--summary``)."""
        return self.stats.summary(
            stop_reason=reason.name.lower(),
            error=error,
            duration_s=self.now_s(),
            open_link=self._link,
            watchdog_trips=self.watchdog.trips,
            reconnects=self.reconnector.history,
            recovery=None if self.recovery is None else self.recovery.counts(),
        )
