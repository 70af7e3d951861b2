"""The on-car runtime's figures: counters, latency histograms, link totals, the summary.

:class:`RunStats` is updated by the control loop every cycle and turned into
the periodic status line and the ``--summary`` JSON at the end of a run.
Latencies are kept as exact 1 us histograms, so the percentiles of an
hours-long run cost a fixed 800 kB. Numpy and the stdlib only: on the car's path.
"""

from __future__ import annotations

import dataclasses
import resource
import sys
from dataclasses import asdict
from typing import Any

import numpy as np

from echodrive.deploy.safety import Reconnect, WatchdogTrip
from echodrive.firmware_bridge.fields import SequenceTracker
from echodrive.firmware_bridge.host import Link, LinkCounters
from echodrive.firmware_bridge.messages import DeviceStatus

LATENCY_MAX_US = 100_000  # [us] latencies above this land in the last (1 us wide) bin
LATENCY_FOLD_CYCLES = 4096  # latencies kept as a list before folding into the histograms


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


def add_counters(a: LinkCounters, b: LinkCounters) -> LinkCounters:
    """Field-by-field sum of two links' counters."""
    return LinkCounters(
        **{f.name: getattr(a, f.name) + getattr(b, f.name) for f in dataclasses.fields(a)}
    )


class RunStats:
    """Counters of one run; the loop updates them every cycle (not thread-safe)."""

    def __init__(self) -> None:
        self.cycles = 0  # commands sent answering a valid frame
        self.frames_received = 0
        self.frames_faulted = 0  # valid sensor frames reporting a broken sensor: not driven on
        self.stops_sent = 0  # STOP commands from the watchdog or on shutdown
        self.recoveries = 0  # recovery manoeuvres started
        self.loop_cpu_s = 0.0  # [s] CPU time of this process inside run() (all threads)
        self.sequence = SequenceTracker()  # sensor frames of the current link
        self.latency = LatencyHistogram()  # the whole run
        self._window = LatencyHistogram()  # since the last status line
        self._window_start = (0.0, 0)  # (time [s], cycles) at the last status line
        self._window_counters = LinkCounters()  # the link counters at the last status line
        self._pending_us: list[int] = []  # [us] not yet folded into the histograms
        self._closed_links = LinkCounters()  # summed over every link closed so far
        self._last_status: DeviceStatus | None = None  # of the last closed link

    @property
    def frames_lost(self) -> int:
        """Sequence numbers skipped between received frames (a reopened link starts afresh)."""
        return self.sequence.gaps

    def frame_received(self, seq: int) -> int:
        """Count a sensor frame; returns how many frames were missed before it."""
        self.frames_received += 1
        return self.sequence.observe(seq)

    def cycle_done(self, latency_us: int) -> None:
        """One command sent answering a valid frame, ``latency_us`` after it arrived."""
        self.cycles += 1
        self._pending_us.append(latency_us)
        if len(self._pending_us) >= LATENCY_FOLD_CYCLES:
            self._fold_latencies()

    def link_closed(self, link: Link) -> None:
        """Add a closing link's counters to the run's totals; keep its last device status."""
        self._closed_links = add_counters(self._closed_links, link.counters)
        self._last_status = link.last_status or self._last_status
        self.sequence.forget()  # a re-opened device may restart its sequence

    def link_counters(self, open_link: Link | None) -> LinkCounters:
        """Link counters so far: closed links' totals plus the open link's."""
        if open_link is None:
            return self._closed_links
        return add_counters(self._closed_links, open_link.counters)

    def reset_window(self, now_s: float) -> None:
        """Start the status window at ``now_s`` (the link was just opened)."""
        self._window_start = (now_s, self.cycles)

    def status_due(self, now_s: float, period_s: float) -> bool:
        return now_s - self._window_start[0] >= period_s

    def status_line(
        self, now_s: float, counters: LinkCounters, watchdog_trips: int, reconnects: int
    ) -> tuple[str, bool]:
        """The periodic status line (the window's rate and p99); starts the next window.

        Returns the line and whether the window was noise only: input arrived
        (bytes or frames the decoder threw away, frames of other CAN nodes) but
        not one valid message, which is what a port that is not the
        microcontroller's, or a wrong baud or bit rate, looks like. That line
        then gives the window's counts instead of the usual figures.
        """
        self._fold_latencies()
        start_s, start_cycles = self._window_start
        window = LinkCounters(
            **{
                f.name: getattr(counters, f.name) - getattr(self._window_counters, f.name)
                for f in dataclasses.fields(counters)
            }
        )
        noise = window.frames_rejected + window.bytes_discarded + window.foreign_frames
        rate = (self.cycles - start_cycles) / (now_s - start_s)
        p99_us = self._window.percentile_us(99)
        p99 = "n/a" if p99_us is None else f"{p99_us:.0f} us"
        self._window.clear()
        self._window_start = (now_s, self.cycles)
        self._window_counters = counters
        if window.messages_received == 0 and noise > 0:
            return (
                f"status: no valid frame in {now_s - start_s:.1f} s, yet input arrives: "
                f"{window.bytes_discarded} bytes discarded, {window.frames_rejected} frames "
                f"rejected ({window.framing_errors} framing errors, {window.crc_errors} crc "
                f"errors, {window.other_errors} other), {window.foreign_frames} frames of "
                "other CAN nodes",
                True,
            )
        return (
            f"status: {rate:.0f} cycles/s, latency p99 {p99}, frames lost {self.frames_lost}, "
            f"crc errors {counters.crc_errors}, framing errors {counters.framing_errors}, "
            f"bytes discarded {counters.bytes_discarded}, faulted frames {self.frames_faulted}, "
            f"watchdog trips {watchdog_trips}, reconnects {reconnects}",
            False,
        )

    def _fold_latencies(self) -> None:
        if self._pending_us:
            self.latency.add(self._pending_us)
            self._window.add(self._pending_us)
            self._pending_us = []

    def summary(
        self,
        *,
        stop_reason: str,
        error: str | None,
        duration_s: float,
        open_link: Link | None,
        watchdog_trips: list[WatchdogTrip],
        reconnects: list[Reconnect],
        recovery: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """The run's figures as a JSON-ready dict (the ``--summary`` file).

        ``recovery`` holds the recovery's counts (None: the run had it off).
        """
        self._fold_latencies()
        counters = self.link_counters(open_link)
        status = (open_link.last_status if open_link is not None else None) or self._last_status
        return {
            "stop_reason": stop_reason,
            "error": error,
            "duration_s": duration_s,
            "cycles": self.cycles,
            "cycle_rate_hz": self.cycles / duration_s if duration_s > 0 else 0.0,
            "frames_received": self.frames_received,
            "frames_faulted": self.frames_faulted,
            "frames_lost": self.frames_lost,
            "crc_errors": counters.crc_errors,
            "framing_errors": counters.framing_errors,
            "stops_sent": self.stops_sent,
            "recoveries": self.recoveries,
            "recovery": recovery,
            "watchdog_trips": [asdict(t) for t in watchdog_trips],
            "reconnects": [asdict(r) for r in reconnects],
            "latency_us_p50": self.latency.percentile_us(50),
            "latency_us_p99": self.latency.percentile_us(99),
            "link_counters": asdict(counters),
            "device_status": asdict(status) if status is not None else None,
            "loop_cpu_s": self.loop_cpu_s,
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
