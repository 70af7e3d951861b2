"""The on-car control loop: sensor frame in, policy decision, motor command out.

Each cycle receives a sensor frame, validates it, asks the policy for an
action and sends a MOTOR_COMMAND answering that frame's sequence number, with
the duty the car config gives for the action. Around that core sit the safety
and recovery rules of issue 6:

- watchdog: no valid frame for ``watchdog_timeout_s`` (200 ms) -> STOP, logged
  and reported; driving resumes with the next valid frame;
- reconnect: when the port vanishes the loop keeps running and re-opens the
  link with a doubling backoff (50 ms .. 500 ms), so it is back within about
  a second of the port returning;
- shutdown: on a stop request, and before any unexpected exception
  propagates, the motors are sent STOP.

This module is on the car's import path: numpy and the firmware bridge only,
never torch, pygame, gymnasium or numba.
"""

from __future__ import annotations

import enum
import logging
import resource
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from echodrive.deploy.carconfig import CarConfig
from echodrive.deploy.telemetry import TelemetryWriter
from echodrive.errors import LinkError
from echodrive.firmware_bridge.messages import (
    MAX_RANGE_MM,
    MIN_RANGE_MM,
    NO_ECHO_MM,
    MotorCommand,
    SensorFrame,
    SensorStatus,
)
from echodrive.layout import NO_ECHO_M, NUM_SENSORS, Action

log = logging.getLogger(__name__)

POLL_S = 0.05  # [s] longest single recv wait, so stop requests are seen promptly
LATENCY_MAX_US = 100_000  # [us] latencies above this land in the last (1 us wide) bin
LATENCY_FOLD_CYCLES = 4096  # latencies kept as a list before folding into the histograms
_NO_ECHO_BIT = int(SensorStatus.NO_ECHO)  # plain ints: IntFlag arithmetic is slow
#: Every valid reading [mm] -> metres, as the simulator computes them (then
#: stored as float32); the no-echo value -> NO_ECHO_M. A dict lookup is both
#: the range check and the conversion, the cheapest per-cycle path.
_MM_TO_M: dict[int, float] = {mm: mm / 1000.0 for mm in range(MIN_RANGE_MM, MAX_RANGE_MM + 1)}
_MM_TO_M[NO_ECHO_MM] = NO_ECHO_M


class FrameFault(enum.IntEnum):
    """Why a sensor frame was rejected (it is counted and not acted on)."""

    COUNT = 1  # not exactly NUM_SENSORS ranges and statuses
    RANGE = 2  # a reading outside MIN_RANGE_MM..MAX_RANGE_MM that is not NO_ECHO_MM
    STATUS = 3  # a sensor reports a fault bit (stuck, timeout, stale) or an unknown bit
    NO_ECHO_MISMATCH = 4  # status says no echo but the range is a number


def frame_ranges_m(frame: SensorFrame, out: np.ndarray) -> FrameFault | None:
    """Validate ``frame`` and write its ranges into ``out`` [m], float32 ``(7,)``.

    The conversion is exactly the simulator's: ``float32(mm / 1000.0)``, and
    NO_ECHO_MM -> ``NO_ECHO_M``, so a policy sees bit-identical inputs on the
    car and in simulation. Only the NO_ECHO status bit (with the no-echo
    value) is acceptable: STUCK, TIMEOUT, STALE or unknown bits mean a broken
    sensor the policy must not drive on. Returns the fault, or None for a
    valid frame (``out`` is only meaningful then).
    """
    ranges, status = frame.ranges_mm, frame.status
    if len(ranges) != NUM_SENSORS or len(status) != NUM_SENSORS:
        return FrameFault.COUNT
    if any(status):
        for mm, bits in zip(ranges, status, strict=True):
            if bits & ~_NO_ECHO_BIT:
                return FrameFault.STATUS
            if bits and mm != NO_ECHO_MM:
                return FrameFault.NO_ECHO_MISMATCH
    try:
        out[:] = [_MM_TO_M[mm] for mm in ranges]  # float64 -> float32 rounds as np.float32()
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


@dataclass(frozen=True)
class WatchdogTrip:
    """One watchdog episode: when it tripped and how long the car stood still."""

    at_s: float  # [s] since the loop started
    silent_s: float  # [s] since the last valid frame, when it tripped
    link_down: bool  # True: the port was gone, STOP could not be sent
    stopped_s: float | None = None  # [s] until the next valid frame; None: never resumed


@dataclass(frozen=True)
class Reconnect:
    """One lost link and its recovery."""

    lost_at_s: float  # [s] since the loop started
    reason: str
    attempts: int = 0
    duration_s: float | None = None  # [s] lost -> link open again; None: never recovered


class LatencyHistogram:
    """Cycle latencies [us] in 1 us bins: exact percentiles of a long run in fixed memory."""

    def __init__(self) -> None:
        self.counts = np.zeros(LATENCY_MAX_US + 1, dtype=np.int64)

    def add(self, latencies_us: list[int]) -> None:
        values = np.minimum(np.asarray(latencies_us, dtype=np.int64), LATENCY_MAX_US)
        self.counts += np.bincount(values, minlength=len(self.counts))

    def percentile_us(self, q: float) -> float | None:
        """The ``q``-th percentile [us] (nearest rank), None if empty."""
        total = int(self.counts.sum())
        if total == 0:
            return None
        rank = max(1, int(np.ceil(q / 100.0 * total)))
        return float(np.searchsorted(np.cumsum(self.counts), rank))

    def clear(self) -> None:
        self.counts[:] = 0


@dataclass
class LoopStats:
    """Counters of one run (mutable: the loop updates it every cycle)."""

    cycles: int = 0  # commands sent answering a valid frame
    frames_received: int = 0
    frames_invalid: int = 0
    frames_lost: int = 0  # sequence numbers skipped between received frames
    stops_sent: int = 0  # STOP commands from the watchdog or on shutdown
    loop_cpu_s: float = 0.0  # [s] CPU time of this process inside run() (all threads)
    link_counters: dict = field(default_factory=dict)  # summed over every link opened
    watchdog_trips: list[WatchdogTrip] = field(default_factory=list)
    reconnects: list[Reconnect] = field(default_factory=list)
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)


def link_counters(link) -> dict[str, int]:
    """The link's counters as a flat dict of ints (works for dataclass or dict counters)."""
    counters = getattr(link, "counters", None)
    if counters is None:
        return {}
    items = counters.items() if isinstance(counters, dict) else asdict(counters).items()
    return {k: int(v) for k, v in items if isinstance(v, int | np.integer)}


class ControlLoop:
    """Runs a policy against a link until stopped; see the module docstring.

    Args:
        policy: anything with ``act(ranges) -> Action`` and ``q_values(ranges)``.
        link_url: the firmware-bridge URL, re-opened after the port vanishes.
        car: the car config (duty per action, trim, timing).
        open_link: ``url -> Link``; ``echodrive.firmware_bridge.link.open_link``
            on the car, a fake in unit tests.
        telemetry: optional per-cycle record writer.
    """

    def __init__(
        self,
        policy,
        link_url: str,
        car: CarConfig,
        open_link: Callable[[str], object],
        *,
        telemetry: TelemetryWriter | None = None,
    ) -> None:
        self._policy = policy
        self._url = link_url
        self._timing = car.timing
        self._duty = car.wire_duty_permille
        self._open_link = open_link
        self._telemetry = telemetry
        self._link = None
        self._ranges = np.full(NUM_SENSORS, NO_ECHO_M, dtype=np.float32)
        self.stats = LoopStats()
        self._t0 = time.monotonic()
        self._last_seq: int | None = None  # of the last frame received on this link
        self._answer_seq = 0  # seq of the last valid frame, answered by STOPs
        self._last_valid_s: float | None = None  # None until the first valid frame
        self._trip: WatchdogTrip | None = None
        self._last_status = None  # the last DEVICE_STATUS of a closed link
        self._next_stop_s = 0.0  # [s] when a tripped watchdog re-sends STOP
        self._backoff_s = self._timing.reconnect_backoff_initial_s
        self._next_attempt_s = 0.0
        self._latencies: list[int] = []  # [us] not yet folded into the histograms
        self._window = LatencyHistogram()  # since the last status line
        self._window_start = (0.0, 0)  # (time, cycles) at the last status line

    # -- lifecycle -----------------------------------------------------------

    def open(self) -> None:
        """Open the link the first time; a LinkError here is the user's to fix (exit 2)."""
        self._link = self._open_link(self._url)
        self._t0 = time.monotonic()
        self._window_start = (0.0, 0)
        # No STOP here: the motors are stopped until the first command (the
        # device's own watchdog sees to that), and a command answering a frame
        # we never saw could be taken by a lockstep device as that frame's answer.

    def close(self) -> None:
        """Send STOP (if the link is up), fold in its counters and close it; idempotent."""
        if self._link is None:
            return
        self._send_stop("shutdown")
        self._drop_link()

    def __enter__(self) -> ControlLoop:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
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
                if self._link is None:
                    self._try_reconnect(stop)
                else:
                    self._cycle()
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

    def _cycle(self) -> None:
        """Receive one frame (or time out), then act on it or let the watchdog judge."""
        try:
            frame = self._link.recv(self._recv_timeout_s())
        except LinkError as exc:
            self._on_link_lost(str(exc))
            return
        t_rx_ns = time.perf_counter_ns()
        if frame is None:
            self._watchdog(self.now_s())
            return
        self._count_frame(frame.seq)
        fault = frame_ranges_m(frame, self._ranges)
        if fault is not None:
            self._on_invalid_frame(frame, fault)
            return
        self._answer_seq = frame.seq
        if self._trip is not None:
            self._clear_watchdog()
        self._last_valid_s = self.now_s()
        action = self._policy.act(self._ranges)
        left, right = self._duty[action]
        try:
            self._link.send(MotorCommand(int(action), left, right, answers_seq=frame.seq))
        except LinkError as exc:
            self._on_link_lost(str(exc))
            return
        latency_us = (time.perf_counter_ns() - t_rx_ns) // 1000
        self.stats.cycles += 1
        self._latencies.append(latency_us)
        if len(self._latencies) >= LATENCY_FOLD_CYCLES:
            self._fold_latencies()
        if self._telemetry is not None:
            self._telemetry.write_cycle(
                self._telemetry.now_s(),
                frame.device_time_us,
                frame.seq,
                frame.ranges_mm,
                action,
                self._policy.q_values(self._ranges),
                float(latency_us),
            )

    def _recv_timeout_s(self) -> float:
        """Wait at most until the watchdog deadline (or POLL_S), never less than 1 ms."""
        if self._last_valid_s is None or self._trip is not None:
            return POLL_S
        deadline = self._last_valid_s + self._timing.watchdog_timeout_s
        return min(POLL_S, max(0.001, deadline - self.now_s()))

    def _count_frame(self, seq: int) -> None:
        self.stats.frames_received += 1
        if self._last_seq is not None and seq != self._last_seq:  # a repeat loses nothing
            self.stats.frames_lost += (seq - self._last_seq - 1) % 256
        self._last_seq = seq

    def _on_invalid_frame(self, frame: SensorFrame, fault: FrameFault) -> None:
        self.stats.frames_invalid += 1
        log.debug("invalid sensor frame seq %d (%s): not acted on", frame.seq, fault.name)
        self._event("invalid_frame", seq=frame.seq, reason=fault.name.lower())
        self._watchdog(self.now_s())

    # -- watchdog ------------------------------------------------------------

    def _watchdog(self, now_s: float) -> None:
        """Trip after ``watchdog_timeout_s`` without a valid frame; re-send STOP while tripped."""
        if self._last_valid_s is None:
            return  # never driven: the motors have not been commanded yet
        if self._trip is None:
            silent_s = now_s - self._last_valid_s
            if silent_s < self._timing.watchdog_timeout_s:
                return
            self._trip = WatchdogTrip(at_s=now_s, silent_s=silent_s, link_down=self._link is None)
            log.warning(
                "watchdog: no valid sensor frame for %.0f ms, %s",
                silent_s * 1e3,
                "link down (the device's own watchdog stops the motors)"
                if self._link is None
                else "commanding STOP",
            )
            self._event("watchdog_trip", silent_s=round(silent_s, 6), link_down=self._link is None)
            self._next_stop_s = now_s
        if self._link is not None and now_s >= self._next_stop_s:
            self._send_stop("watchdog")
            self._next_stop_s = now_s + self._timing.watchdog_timeout_s

    def _clear_watchdog(self) -> None:
        now_s = self.now_s()
        trip = self._trip
        stopped_s = now_s - trip.at_s
        self.stats.watchdog_trips.append(
            WatchdogTrip(trip.at_s, trip.silent_s, trip.link_down, stopped_s)
        )
        self._trip = None
        log.info("watchdog: sensor frames are back after %.0f ms stopped, driving", stopped_s * 1e3)
        self._event("watchdog_clear", stopped_s=round(stopped_s, 6))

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

    # -- link loss and reconnect ---------------------------------------------

    def _on_link_lost(self, reason: str) -> None:
        now_s = self.now_s()
        log.warning("link lost: %s; reconnecting to %s", reason, self._url)
        self._drop_link()
        self.stats.reconnects.append(Reconnect(lost_at_s=now_s, reason=reason))
        self._event("link_lost", reason=reason)
        self._backoff_s = self._timing.reconnect_backoff_initial_s
        self._next_attempt_s = now_s + self._backoff_s

    def _drop_link(self) -> None:
        """Close the link (idempotent) and add its counters to the run's totals."""
        link, self._link = self._link, None
        self._last_seq = None  # a re-opened device may restart its sequence
        self._last_status = getattr(link, "last_status", None) or self._last_status
        totals = self.stats.link_counters
        for name, value in link_counters(link).items():
            totals[name] = totals.get(name, 0) + value
        try:
            link.close()
        except Exception as exc:  # closing a vanished port may fail; it is gone either way
            log.debug("closing the lost link failed: %s", exc)

    def _try_reconnect(self, stop: threading.Event) -> None:
        """One reconnect attempt when its backoff has elapsed (the watchdog keeps running)."""
        wait_s = self._next_attempt_s - self.now_s()
        if wait_s > 0:
            stop.wait(min(wait_s, POLL_S))
            self._watchdog(self.now_s())
            return
        pending = self.stats.reconnects[-1]
        attempts = pending.attempts + 1
        try:
            link = self._open_link(self._url)
        except LinkError as exc:
            self._backoff_s = min(2.0 * self._backoff_s, self._timing.reconnect_backoff_max_s)
            self._next_attempt_s = self.now_s() + self._backoff_s
            self.stats.reconnects[-1] = Reconnect(pending.lost_at_s, pending.reason, attempts)
            log.info(
                "reconnect attempt %d failed: %s; next in %.0f ms",
                attempts,
                exc,
                self._backoff_s * 1e3,
            )
            return
        duration_s = self.now_s() - pending.lost_at_s
        self.stats.reconnects[-1] = Reconnect(
            pending.lost_at_s, pending.reason, attempts, duration_s
        )
        self._link = link
        log.info(
            "reconnected to %s after %.0f ms (%d attempts)", self._url, duration_s * 1e3, attempts
        )
        self._event("reconnected", duration_s=round(duration_s, 6), attempts=attempts)
        # A tripped watchdog re-sends STOP on the next timeout; until then the
        # device's own watchdog has the motors stopped (no commands while down).

    # -- reporting -----------------------------------------------------------

    def _event(self, kind: str, **fields) -> None:
        if self._telemetry is not None:
            self._telemetry.write_event(self._telemetry.now_s(), kind, **fields)

    def _maybe_log_status(self) -> None:
        """Every ``status_period_s``: one log line with the window's rate and latency p99."""
        now_s = self.now_s()
        start_s, start_cycles = self._window_start
        if now_s - start_s < self._timing.status_period_s:
            return
        self._fold_latencies()
        rate = (self.stats.cycles - start_cycles) / (now_s - start_s)
        p99_us = self._window.percentile_us(99)
        p99 = "n/a" if p99_us is None else f"{p99_us:.0f} us"
        self._window.clear()
        s = self.stats
        counters = self._counters()
        log.info(
            "status: %.0f cycles/s, latency p99 %s, frames lost %d, crc errors %d, "
            "invalid frames %d, watchdog trips %d, reconnects %d",
            rate,
            p99,
            s.frames_lost,
            counters.get("crc_errors", 0),
            s.frames_invalid,
            len(s.watchdog_trips) + (self._trip is not None),
            len(s.reconnects),
        )
        if self._last_valid_s is None:
            log.warning("no valid sensor frame yet after %.1f s on %s", now_s, self._url)
        self._window_start = (now_s, self.stats.cycles)

    def _fold_latencies(self) -> None:
        if self._latencies:
            self.stats.latency.add(self._latencies)
            self._window.add(self._latencies)
            self._latencies = []

    def _counters(self) -> dict[str, int]:
        """Link counters so far: closed links' totals plus the open link's."""
        totals = dict(self.stats.link_counters)
        for name, value in link_counters(self._link).items():
            totals[name] = totals.get(name, 0) + value
        return totals

    def summary(self, reason: StopReason, *, error: str | None = None) -> dict:
        """The run's figures as a JSON-ready dict (written by ``--summary``)."""
        self._fold_latencies()
        s = self.stats
        trips = [*s.watchdog_trips, *([self._trip] if self._trip is not None else [])]
        duration_s = self.now_s()
        counters = self._counters()
        status = getattr(self._link, "last_status", None) or self._last_status
        return {
            "stop_reason": reason.name.lower(),
            "error": error,
            "duration_s": duration_s,
            "cycles": s.cycles,
            "cycle_rate_hz": s.cycles / duration_s if duration_s > 0 else 0.0,
            "frames_received": s.frames_received,
            "frames_invalid": s.frames_invalid,
            "frames_lost": s.frames_lost,
            "crc_errors": counters.get("crc_errors", 0),
            "framing_errors": counters.get("framing_errors", 0),
            "stops_sent": s.stops_sent,
            "watchdog_trips": [asdict(t) for t in trips],
            "reconnects": [asdict(r) for r in s.reconnects],
            "latency_us_p50": s.latency.percentile_us(50),
            "latency_us_p99": s.latency.percentile_us(99),
            "link_counters": counters,
            "device_status": asdict(status) if status is not None else None,
            "loop_cpu_s": s.loop_cpu_s,
            "max_rss_mb": max_rss_mb(),
        }


def max_rss_mb() -> float:
    """Peak resident memory of this process [MB].

    On Linux this is ``VmHWM`` of /proc/self/status: ``ru_maxrss`` also counts
    the pre-exec image of the parent that forked us (a bench or a shell with
    big libraries loaded), which is not the runtime's memory.
    """
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0
