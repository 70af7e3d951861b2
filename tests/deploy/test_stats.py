"""The run's figures: latency histograms, the status line (noise named as such), link totals."""

from __future__ import annotations

import dataclasses
import logging
import re
import threading
import time

import numpy as np
from runtime_fakes import FakeLink, FakePolicy, FakePort, frame, run_loop

from echodrive.deploy.carconfig import CarConfig, RuntimeTiming
from echodrive.deploy.runtime import ControlLoop, RunLimits, StopReason
from echodrive.deploy.stats import LATENCY_MAX_US, LatencyHistogram, RunStats, add_counters
from echodrive.firmware_bridge.host import DEFAULT_BAUD, LinkCounters


def test_latency_histogram_gives_nearest_rank_percentiles_in_fixed_memory():
    values = [*np.random.default_rng(0).integers(0, 2000, size=10_001).tolist(), 10**9]
    hist = LatencyHistogram()
    hist.add(values[:5000])
    hist.add(values[5000:])
    for q in (50, 99, 100):
        want = min(np.percentile(values, q, method="inverted_cdf"), LATENCY_MAX_US)
        assert hist.percentile_us(q) == want
    assert hist.counts.size == LATENCY_MAX_US + 1
    hist.clear()
    assert hist.percentile_us(50) is None


def test_status_line_reports_rate_latency_and_counters(caplog):
    timing = RuntimeTiming(
        watchdog_timeout_s=0.05,
        reconnect_backoff_initial_s=0.01,
        reconnect_backoff_max_s=0.04,
        status_period_s=0.1,
    )
    port = FakePort([frame(1), frame(2), ("silence", 0.35), frame(3)])
    with caplog.at_level(logging.INFO, logger="echodrive.deploy.runtime"):
        run_loop(port, CarConfig(timing=timing), limits=RunLimits(max_steps=3))
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("status:")]
    assert len(lines) >= 2
    assert "cycles/s, latency p99" in lines[0]
    assert "crc errors 2" in lines[-1] and "watchdog trips 1" in lines[-1]


def test_link_counters_are_summed_over_every_link_under_their_typed_names():
    stats = RunStats()
    first, second = FakeLink([], []), FakeLink([], [])
    second.counters = LinkCounters(crc_errors=1, framing_errors=3, messages_received=7)
    stats.link_closed(first)
    total = stats.link_counters(second)
    assert total == add_counters(first.counters, second.counters)
    assert (total.crc_errors, total.framing_errors, total.messages_received) == (3, 3, 7)
    assert stats.link_counters(None) == first.counters  # closed links only


def test_summary_reports_every_link_counter_and_the_loops_figures():
    port = FakePort([frame(1), ("lost",)], [frame(2), frame(3)])
    loop, reason, _ = run_loop(port, limits=RunLimits(max_steps=3))
    s = loop.summary(reason)
    assert s["stop_reason"] == "max_steps" and s["error"] is None
    assert s["link_counters"] == dataclasses.asdict(LinkCounters(crc_errors=4))
    assert (s["crc_errors"], s["framing_errors"]) == (4, 0)
    assert (s["cycles"], s["frames_received"], s["frames_lost"]) == (3, 3, 0)
    assert len(s["reconnects"]) == 1 and s["reconnects"][0]["duration_s"] is not None
    assert s["max_rss_mb"] > 0 and s["loop_cpu_s"] >= 0
    assert loop.summary(StopReason.ERROR, error="boom")["error"] == "boom"


class NoisyLink(FakeLink):
    """A port that is not the microcontroller's: every recv, bytes the decoder throws away."""

    def recv(self, timeout: float):
        time.sleep(min(timeout, 0.005))
        c = self.counters
        self.counters = dataclasses.replace(
            c, bytes_discarded=c.bytes_discarded + 40, framing_errors=c.framing_errors + 1,
            frames_rejected=c.frames_rejected + 1,
        )  # fmt: skip
        return None


def test_input_without_a_valid_frame_is_named_a_wrong_port_or_baud(caplog):
    timing = RuntimeTiming(status_period_s=0.1)
    link = NoisyLink([], [])
    url = "serial:/dev/ttyUSB0?baud=9600"
    loop = ControlLoop(FakePolicy(), url, CarConfig(timing=timing), lambda _url: link)
    with caplog.at_level(logging.INFO, logger="echodrive.deploy.runtime"), loop:
        loop.run(threading.Event(), RunLimits(duration_s=0.45))
    status = [r for r in caplog.records if r.getMessage().startswith("status:")]
    assert len(status) >= 3
    for record in status:
        text = record.getMessage()
        assert record.levelno == logging.WARNING
        assert "no valid frame in 0.1 s, yet input arrives" in text, text
        discarded = int(re.search(r"(\d+) bytes discarded", text).group(1))
        framing = int(re.search(r"(\d+) framing errors", text).group(1))
        assert discarded == 40 * framing > 0  # this window's counts, not the run's
        assert "9600 baud" in text and f"{DEFAULT_BAUD};" in text and "/dev/ttyUSB0" in text
        assert "protocol version" in text  # a firmware older than the host
    # The plain "no frame yet" warning is not said beside it: that would read as silence.
    assert not any("no valid sensor frame yet" in r.getMessage() for r in caplog.records)


def test_the_status_line_counts_framing_errors_and_discarded_bytes():
    stats = RunStats()
    counters = LinkCounters(framing_errors=42, bytes_discarded=13616, messages_received=5)
    line, noise_only = stats.status_line(10.0, counters, 0, 0)
    assert not noise_only  # valid messages came too
    assert "framing errors 42" in line and "bytes discarded 13616" in line
