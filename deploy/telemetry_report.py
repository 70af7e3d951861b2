"""What ``echodrive telemetry summarize`` prints and plots for one run of a telemetry file.

The figures come from the records alone (:func:`summarize`), the text block
from those (:func:`summary_text`); the plot draws
the seven ranges and the action over the device's own clock, which in a
lockstep emulation is the simulated time (1,000 steps are 100 s of driving,
however fast the host ran them).
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from echodrive.atomic import atomic_output
from echodrive.deploy.telemetry import CONTINUED_KEY, TelemetryFormatError, TelemetryRun
from echodrive.errors import EchodriveError
from echodrive.firmware_bridge.fields import SEQ_MODULO
from echodrive.layout import ACTION_NAMES, NO_ECHO_M

#: The event of a sensor frame the runtime would not drive on; an older runtime
#: wrote the same event as ``invalid_frame``, and both are counted.
FAULTED_FRAME_EVENTS = ("faulted_frame", "invalid_frame")
#: Events after which the gap to the next frame is an outage, not lost frames.
OUTAGE_EVENTS = frozenset({"watchdog_trip", "link_lost", "link_wait"})
DEVICE_CLOCK_MODULO_US = 1 << 32  # [us] SensorFrame.device_time_us is a uint32
#: A device clock step above this is the device restarting, not elapsed time.
DEVICE_CLOCK_RESET_US = 1 << 31  # [us] about 36 minutes


@dataclass(frozen=True)
class TelemetrySummary:
    """The figures ``echodrive telemetry summarize`` prints for one run."""

    cycles: int
    duration_s: float  # [s] first to last cycle
    cycle_rate_hz: float  # [Hz]
    latency_us_p50: float | None  # [us]
    latency_us_p99: float | None  # [us]
    latency_us_max: float | None  # [us]
    frames_missing: int  # sequence numbers skipped between acted-on frames, outages excluded
    faulted_frames: int  # sensor frames the runtime did not drive on (a sensor fault)
    watchdog_trips: int
    watchdog_stopped_s: float  # [s] total time the watchdog held the car stopped
    reconnects: int
    action_counts: dict[str, int]
    min_range_m: float | None  # [m] closest reading of any sensor
    no_echo_fraction: float  # share of readings with no echo
    end: dict | None  # the runtime's own final counters, if it exited cleanly

    def to_dict(self) -> dict:
        return asdict(self)


def summarize(run: TelemetryRun) -> TelemetrySummary:
    """Compute the summary figures of one run from its records."""
    n = len(run.t_s)
    events = run.events
    kinds = [e.get("kind") for e in events]
    duration = float(run.t_s[-1] - run.t_s[0]) if n > 1 else 0.0
    lat = run.latency_us
    clears = [e for e in events if e.get("kind") == "watchdog_clear"]
    return TelemetrySummary(
        cycles=n,
        duration_s=duration,
        cycle_rate_hz=(n - 1) / duration if duration > 0 else 0.0,
        latency_us_p50=float(np.percentile(lat, 50)) if n else None,
        latency_us_p99=float(np.percentile(lat, 99)) if n else None,
        latency_us_max=float(lat.max()) if n else None,
        frames_missing=_frames_missing(run),
        faulted_frames=sum(kinds.count(k) for k in FAULTED_FRAME_EVENTS),
        watchdog_trips=kinds.count("watchdog_trip"),
        watchdog_stopped_s=float(sum(e.get("stopped_s", 0.0) for e in clears)),
        reconnects=kinds.count("reconnected"),
        action_counts={
            name: int(np.count_nonzero(run.actions == a)) for a, name in enumerate(ACTION_NAMES)
        },
        min_range_m=float(run.ranges_m.min()) if n else None,
        no_echo_fraction=float(np.mean(run.ranges_m == NO_ECHO_M)) if n else 0.0,
        end=next((e for e in reversed(events) if e.get("kind") == "end"), None),
    )


def _frames_missing(run: TelemetryRun) -> int:
    """Skipped sequence numbers between consecutive cycles, not counting outages.

    Across a watchdog trip or a lost link the 8-bit counter may have wrapped
    any number of times, so those gaps are reported as outages instead.
    """
    if len(run.seq) < 2:
        return 0
    gaps = (np.diff(run.seq) - 1) % SEQ_MODULO
    outage_t = np.array(sorted(e["t_s"] for e in run.events if e.get("kind") in OUTAGE_EVENTS))
    if outage_t.size:
        # An outage event between cycle i and i+1 lies after t[i] and before t[i+1].
        before = np.searchsorted(outage_t, run.t_s[:-1], side="right")
        after = np.searchsorted(outage_t, run.t_s[1:], side="right")
        gaps = gaps[after == before]
    return int(gaps.sum())


def device_time_s(run: TelemetryRun) -> np.ndarray:
    """Each cycle's time on the device's clock [s] since the run's first frame.

    The uint32 microsecond clock is unwrapped; a step backwards by more than
    :data:`DEVICE_CLOCK_RESET_US` (the device restarted, e.g. across a
    reconnect) counts as no time.
    """
    if len(run.device_time_us) == 0:
        return np.zeros(0)
    steps = np.diff(run.device_time_us) % DEVICE_CLOCK_MODULO_US
    steps[steps > DEVICE_CLOCK_RESET_US] = 0
    return np.concatenate(([0.0], np.cumsum(steps) / 1e6))


def _link_words(link: str) -> str:
    """A link URL for a title: temporary paths (the emulator's ptys) are left out."""
    kind, _, rest = link.partition(":")
    if kind == "can":
        kind, _, rest = rest.partition(":")
        kind = f"CAN ({kind})"
    channel = rest.split("?")[0]
    temporary = (tempfile.gettempdir(), "/tmp/", "/dev/pts/")
    if any(channel.startswith(t) for t in temporary):
        return f"a {kind} pty (the device emulator)"
    return f"{kind} {channel}" if channel else kind


def run_title(header: dict) -> str:
    """Which model drove on which link with which car config, from a run's header."""
    if header.get(CONTINUED_KEY):
        return "a run whose header is in an earlier (rotated) file"
    car = repr(header.get("car", "?"))
    if "car_config" in header:
        config = header["car_config"]
        car += f" from {config}" if config else " (built-in config)"
    part = f", part {header['part']}" if header.get("part", 1) > 1 else ""
    return f"model {header.get('model', '?')} on {header.get('link', '?')}, car {car}{part}"


def summary_text(path, header: dict, s: TelemetrySummary) -> str:
    """The human-readable block of one run (``echodrive telemetry summarize``)."""

    def us(x: float | None) -> str:
        return "n/a" if x is None else f"{x:.0f}"

    total = max(1, s.cycles)
    actions = "  ".join(f"{k} {100.0 * v / total:.1f}%" for k, v in s.action_counts.items())
    lines = [
        f"{path}: {run_title(header)}",
        f"  cycles           {s.cycles} in {s.duration_s:.2f} s ({s.cycle_rate_hz:.1f} Hz)",
        f"  latency          p50 {us(s.latency_us_p50)} us, p99 {us(s.latency_us_p99)} us, "
        f"max {us(s.latency_us_max)} us (frame received -> command sent)",
        f"  frames missing   {s.frames_missing} (outside outages), faulted {s.faulted_frames}",
        f"  watchdog trips   {s.watchdog_trips} (stopped {s.watchdog_stopped_s:.2f} s)",
        f"  reconnects       {s.reconnects}",
        f"  actions          {actions}",
        "  closest reading  "
        + ("n/a" if s.min_range_m is None else f"{s.min_range_m:.2f} m")
        + f", no echo in {100.0 * s.no_echo_fraction:.1f}% of readings",
    ]
    if s.end is not None:
        lines.append(
            f"  runtime counters frames received {s.end.get('frames_received')}, "
            f"lost {s.end.get('frames_lost')}, crc errors {s.end.get('crc_errors')}, "
            f"stop reason {s.end.get('stop_reason')}"
        )
    return "\n".join(lines)


def plot_title(header: dict, cycles: int) -> str:
    """Model file, link, car and start time, without the paths of temporary folders."""
    if header.get(CONTINUED_KEY):
        return f"continued run (header in an earlier file), {cycles:,} cycles"
    model = Path(str(header.get("model", "?"))).name
    link = _link_words(str(header.get("link", "?")))
    parts = [
        f"{model} ({header.get('model_kind', '?')}) over {link}",
        f"car {header.get('car', '?')!r}",
    ]
    started = header.get("started_unix_s")
    if started is not None:
        parts.append(time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(started)))
    parts.append(f"{cycles:,} cycles")
    return ", ".join(parts)


def plot_telemetry(run: TelemetryRun, out_path: str | Path) -> None:
    """Draw ranges and actions over device time (watchdog stops shaded) to a PNG, atomically."""
    from echodrive.layout import SENSOR_ANGLES_DEG

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise EchodriveError(
            "plotting needs matplotlib: pip install 'echodrive[train]' (or pip install matplotlib)"
        ) from None
    out_path = Path(out_path)
    x = device_time_s(run)
    fig, (ax_r, ax_a) = plt.subplots(
        2, 1, sharex=True, figsize=(10, 6.5), height_ratios=(3, 1), layout="constrained"
    )
    for i, angle in enumerate(SENSOR_ANGLES_DEG):
        ax_r.plot(x, run.ranges_m[:, i], lw=0.8, label=f"{angle:+.0f} deg")
    ax_r.set_ylabel(f"range [m] ({NO_ECHO_M:.1f} = no echo)")
    ax_r.set_ylim(0.0, NO_ECHO_M + 0.1)
    # Above the axes: inside, it would hide the no-echo readings along the top.
    ax_r.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=7, fontsize="small",
                frameon=False, title="sensor angle", title_fontsize="small")  # fmt: skip
    ax_a.step(x, run.actions, where="post", lw=0.8, color="black")
    ax_a.set_yticks(range(len(ACTION_NAMES)), ACTION_NAMES)
    ax_a.set_xlabel("device time [s] since the run's first sensor frame")
    if len(x):
        for event in run.events:
            if event.get("kind") == "watchdog_clear" and "stopped_s" in event:
                t0, t1 = np.interp([event["t_s"] - event["stopped_s"], event["t_s"]], run.t_s, x)
                for ax in (ax_r, ax_a):
                    ax.axvspan(t0, t1, color="red", alpha=0.2)
    fig.suptitle(plot_title(run.header, len(x)), fontsize="medium")
    try:
        with atomic_output(out_path) as fh:
            fig.savefig(fh, format="png", dpi=100)
    except OSError as exc:
        raise TelemetryFormatError(f"{out_path}: cannot write the plot: {exc.strerror}") from None
    finally:
        plt.close(fig)
