"""``echodrive hil`` as a function: the device and the runtime as separate processes.

:func:`run_hil` starts ``echodrive emulate`` (the microcontroller, its seven
HC-SR04s and the motors: the Python emulator, or with ``device`` firmware the
real firmware on simavr, which starts its harness as a third process) and
``echodrive run`` (the on-car runtime) joined by a pty, exactly as they would
talk over USB serial or an slcan adapter, then merges their summaries
(:func:`merge_summaries`). In lockstep the device gets the same step budget
as the runtime, so it sends no sweep after the runtime's last cycle. Every
process is always cleaned up, whatever goes wrong.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from echodrive.errors import ConfigError, EchodriveError
from echodrive.firmware_bridge.device.announce import link_url
from echodrive.firmware_bridge.device.config import CLI_LINK_KINDS, REPLY_TIMEOUT_S, Device
from echodrive.firmware_bridge.device.fault_spec import parse_fault_spec
from echodrive.firmware_bridge.device.process import (
    STARTUP_TIMEOUT_S,
    read_announcement,
    stop_process,
)
from echodrive.firmware_bridge.wire import DEFAULT_BAUD, LinkKind

__all__ = ["HilSpec", "cli_command", "merge_summaries", "run_hil"]

#: [s] a device whose step budget is spent exits by itself after the host; it
#: needs well under a second, but its interpreter's exit took over 2 s on a
#: machine loaded 5x over its cores, and a SIGTERM then kills it mid-exit.
LINGER_TIMEOUT_S = 15.0
#: [ms] lockstep reply timeout without faults: every answer comes, so the wait only
#: has to outlast scheduling stalls of a loaded machine (over 1 s was seen with two
#: cores under a load of 28; with faults each lost exchange costs the device's
#: own, shorter, default).
FAULT_FREE_REPLY_TIMEOUT_MS = 3000.0

#: ``--link-kind`` word of ``echodrive emulate`` for each kind it offers.
_CLI_WORD = {kind: word for word, kind in CLI_LINK_KINDS.items()}


@dataclass(frozen=True)
class HilSpec:
    """One HIL run: what model, which link, how long, which faults."""

    model: Path
    link_kind: LinkKind = LinkKind.SERIAL  # a kind of CLI_LINK_KINDS: a pty between processes
    device: Device = Device.EMULATOR  # the Python emulator, or the firmware on simavr
    steps: int = 2000
    faults: str | None = None
    realtime: bool = False
    render: bool = False
    seed: int = 0
    episodes: int | None = None  # stop after K episodes instead of `steps`
    baud: int = DEFAULT_BAUD  # [bit/s]
    reply_timeout_ms: float | None = None  # [ms] lockstep: device waits per command; None: auto
    timeout_s: float = 600.0  # [s] wall-clock cap of the whole run
    recovery: bool = True  # the runtime's recovery manoeuvres (``echodrive run --recovery``)
    web: str | None = None  # [HOST:]PORT of the runtime's live page (``echodrive run --web``)

    @property
    def reply_timeout(self) -> float:
        """[ms] the device's lockstep wait per answer: given, or by whether faults are injected."""
        if self.reply_timeout_ms is not None:
            return self.reply_timeout_ms
        return REPLY_TIMEOUT_S * 1000.0 if self.faults else FAULT_FREE_REPLY_TIMEOUT_MS


def cli_command(*args: str) -> list[str]:
    """``echodrive ARGS`` as a child process command line."""
    return [sys.executable, "-m", "echodrive", *args]


def _tail(path: Path, chars: int = 800) -> str:
    try:
        return path.read_text(errors="replace").strip()[-chars:]
    except OSError:
        return ""


def _load(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise EchodriveError(f"{path}: no readable summary ({exc})") from exc


def run_hil(spec: HilSpec, workdir: Path, stop: threading.Event | None = None) -> dict:
    """Run emulator and runtime as two processes; return the merged summary.

    ``stop`` set (``echodrive hil`` sets it on SIGTERM and SIGHUP) ends the run
    early as its end would: the runtime stops the motors and both write their
    summaries.
    """
    if not spec.model.is_file():
        raise ConfigError(f"--model {spec.model}: no such file")
    if spec.steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {spec.steps}")
    if spec.episodes is not None and spec.episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {spec.episodes}")
    try:  # the device would refuse it too, but only after it started
        parse_fault_spec(spec.faults)
    except ConfigError as exc:
        raise ConfigError(f"--faults {spec.faults}: {exc}") from None
    if spec.link_kind not in _CLI_WORD:
        kinds = ", ".join(k.value for k in _CLI_WORD)
        raise ConfigError(
            f"HIL runs over a pty: link kind {spec.link_kind.value} is not one of {kinds}"
        )
    if spec.device is Device.FIRMWARE and (spec.link_kind is not LinkKind.SERIAL or spec.faults):
        raise ConfigError(
            "--device firmware speaks serial and takes no --faults (fault injection is an "
            "emulator feature)"
        )
    workdir.mkdir(parents=True, exist_ok=True)
    emu_sum, run_sum = workdir / "emulator_summary.json", workdir / "runtime_summary.json"
    telemetry = workdir / "telemetry.jsonl"
    for stale in (emu_sum, run_sum, telemetry):
        stale.unlink(missing_ok=True)
    emu_cmd = cli_command("emulate", "--device", spec.device.value,
                   "--link-kind", _CLI_WORD[spec.link_kind], "--seed", str(spec.seed),
                   "--mode", "realtime" if spec.realtime else "lockstep",
                   "--baud", str(spec.baud), "--summary", str(emu_sum),
                   "--reply-timeout-ms", str(spec.reply_timeout))  # fmt: skip
    if spec.episodes is not None:
        emu_cmd += ["--episodes", str(spec.episodes)]
    elif not spec.realtime:
        # The device's own budget: after the runtime's last cycle it sends no
        # sweep nobody would answer, and it obeys the runtime's exit STOP.
        emu_cmd += ["--steps", str(spec.steps)]
    if spec.faults:
        emu_cmd += ["--faults", spec.faults]
    if spec.render:
        emu_cmd += ["--render"]
    run_cmd = cli_command("run", "--model", str(spec.model), "--summary", str(run_sum),
                   "--telemetry", str(telemetry),
                   "--recovery", "on" if spec.recovery else "off")  # fmt: skip
    if spec.episodes is None:
        run_cmd += ["--max-steps", str(spec.steps)]
    if spec.web is not None:
        run_cmd += ["--web", spec.web]
    t0 = time.monotonic()
    # Logs go to files: an unread stderr pipe fills up and stalls the process.
    with (
        open(workdir / "emulator.log", "w") as emu_log,
        open(workdir / "runtime.log", "w") as run_log,
    ):
        run_rc, emu_rc = _run_pair(spec, emu_cmd, run_cmd, emu_log, run_log, stop)
    if run_rc != 0 or emu_rc != 0:
        raise EchodriveError(
            f"HIL processes failed (runtime exit {run_rc}, emulator exit {emu_rc}):\n"
            f"runtime: {_tail(workdir / 'runtime.log')}\nemulator: {_tail(workdir / 'emulator.log')}"
        )
    return merge_summaries(_load(emu_sum), _load(run_sum), time.monotonic() - t0, workdir)


def _run_pair(
    spec: HilSpec, emu_cmd, run_cmd, emu_log, run_log, stop: threading.Event | None
) -> tuple[int | None, int | None]:
    """Start the emulator, then the runtime on its port; wait; stop both. Exit codes."""
    emu = run = None
    try:
        emu = subprocess.Popen(emu_cmd, stdout=subprocess.PIPE, stderr=emu_log, text=True)
        url = link_url(read_announcement(emu, STARTUP_TIMEOUT_S), spec.baud)
        run = subprocess.Popen([*run_cmd, "--link", url], stdout=subprocess.DEVNULL, stderr=run_log)
        if spec.web is not None:
            _announce_page(Path(run_log.name), run)
        deadline = time.monotonic() + spec.timeout_s
        while run.poll() is None:
            if stop is not None and stop.is_set():
                break
            if spec.episodes is not None and emu.poll() is not None:
                time.sleep(0.3)  # the device finished its episodes: let the runtime notice
                break
            if time.monotonic() > deadline:
                raise EchodriveError(f"the HIL run did not finish within {spec.timeout_s:.0f} s")
            time.sleep(0.02)
        run_rc = stop_process(run)
        if "--steps" in emu_cmd:
            # Its budget spent, the device exits by itself once the runtime has
            # closed the port; a signal then could only race that exit. (Faults
            # can leave the budget unspent: then the signal ends it.)
            with contextlib.suppress(subprocess.TimeoutExpired):
                emu.wait(timeout=LINGER_TIMEOUT_S)
        return run_rc, stop_process(emu)
    finally:
        stop_process(run)
        stop_process(emu)
        if emu is not None and emu.stdout is not None:
            emu.stdout.close()


def _announce_page(log_path: Path, run: subprocess.Popen) -> None:
    """Print the URL of the runtime's live page (its log goes to a file) to stderr."""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while run.poll() is None and time.monotonic() < deadline:
        for line in log_path.read_text(errors="replace").splitlines():
            if "live page at " in line:
                print(line.split("live page at ", 1)[1].split()[0], file=sys.stderr, flush=True)
                return
        time.sleep(0.05)


def merge_summaries(emu: dict, run: dict, wall_s: float, workdir: Path) -> dict:
    """The user-facing figures from the device's and the runtime's own summaries."""
    frames = emu.get("frames", {})
    return {
        "steps": run["cycles"],
        "episodes": len(emu["episodes"]),
        "crashes": {"obstacle": emu["fp"], "border": emu["fn"]},
        "tp": emu["tp"],
        "fp": emu["fp"],
        "fn": emu["fn"],
        "f1": emu["f1"],
        "frames": {
            "sensor_sent_by_device": frames.get("sensor_frames_sent"),
            "sensor_received_by_host": run["frames_received"],
            "sensor_lost": run["frames_lost"],
            "sensor_corrupt_detected": run["crc_errors"] + run["framing_errors"],
            "commands_received_by_device": frames.get("commands_received"),
            "commands_bad_at_device": emu.get("rx_errors", {}).get("frames_rejected", 0),
            "lost_exchanges": frames.get("lost_exchanges"),
        },
        "watchdog_trips_host": len(run["watchdog_trips"]),
        "watchdog_trips_device": emu["watchdog"]["trip_count"],
        "reconnects": len(run["reconnects"]),
        "recovery": run.get("recovery"),
        "latency_us_p50": run["latency_us_p50"],
        "latency_us_p99": run["latency_us_p99"],
        "faults": emu.get("faults"),
        "faults_injected": emu.get("faults_injected"),
        "wall_s": round(wall_s, 3),
        "workdir": str(workdir),
    }
