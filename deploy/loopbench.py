"""The whole-loop benchmark: `echodrive run` against `echodrive emulate` over a pty.

Both run as separate processes, as on the car: the emulator in lockstep mode
(one sensor frame per command, as fast as the link allows) and the runtime
with ``--max-steps``. The figures come from the runtime's own ``--summary``
(cycles, latency histogram, peak RSS) plus the launch time measured here, so
``start_s`` includes interpreter start, imports, model load and port open.
``echodrive bench runtime`` merges these keys into its JSON.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from echodrive.deploy.bench import build_model
from echodrive.deploy.model_format import ModelKind
from echodrive.errors import EchodriveError
from echodrive.firmware_bridge.device.announce import link_url
from echodrive.firmware_bridge.device.process import (
    STARTUP_TIMEOUT_S,
    read_announcement,
    stop_process,
)
from echodrive.firmware_bridge.wire import DEFAULT_BAUD

LOOP_STEPS = 5000  # commands per benchmark run
RUN_TIMEOUT_S = 120.0  # [s] for the runtime to finish its steps
TELEMETRY_RECORDS = 20_000  # records timed for the telemetry writer's cost


def _echodrive(*args: str) -> list[str]:
    return [sys.executable, "-m", "echodrive", *args]


def telemetry_write_us(folder: Path, records: int = TELEMETRY_RECORDS) -> tuple[float, float]:
    """p50 and p99 [us] of one ``TelemetryWriter.write_cycle`` to a real file in ``folder``."""
    import numpy as np

    from echodrive.deploy.telemetry import TelemetryWriter

    q = np.array([1.5, -2.25, 0.125, 3.0], dtype=np.float32)
    ranges = (1230, 2000, 0xFFFF, 20, 3990, 500, 777)
    samples = np.empty(records, dtype=np.int64)
    clock = time.perf_counter_ns
    with TelemetryWriter(folder / "bench.jsonl", {"model": "bench"}) as tel:
        for i in range(records):
            t0 = clock()
            tel.write_cycle(i * 0.001, i * 1000, i & 0xFF, ranges, i & 3, q, 42.0)
            samples[i] = clock() - t0
    p50, p99 = np.percentile(samples / 1000.0, [50, 99])
    return float(p50), float(p99)


def run_loop_bench(model_path: str | None, *, steps: int = LOOP_STEPS, page: bool = False) -> dict:
    """Run the loop for ``steps`` commands; return the runtime figures as a dict.

    With ``page`` the runtime serves its live page (``--web``) and one page
    watches it throughout (``page_updates_per_s``: the states it received).

    Keys: ``hil_steps_per_s``, ``cycle_latency_us_p50``, ``cycle_latency_us_p99``
    (frame received -> command sent, in the runtime), ``rss_mb`` (runtime peak
    RSS), ``start_s`` (runtime launch -> link open), the runtime's CPU per step,
    and the cost of one telemetry record (written after the command is sent, so
    it adds to the cycle time but not to the latency).
    """
    with tempfile.TemporaryDirectory(prefix="echodrive-loopbench-") as tmp:
        folder = Path(tmp)
        source = "given"
        if model_path is None:
            model_path, source = (
                str(build_model(ModelKind.ONNX, folder)),
                "built: train mlp-sarsa 20 it + export",
            )
        emu = subprocess.Popen(
            _echodrive("emulate", "--link-kind", "serial", "--mode", "lockstep", "--seed", "0"),
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            env={**os.environ, "SDL_VIDEODRIVER": "dummy"},
        )
        try:
            url = link_url(read_announcement(emu, STARTUP_TIMEOUT_S), DEFAULT_BAUD)
            summary_path = folder / "run-summary.json"
            cmd = _echodrive("run", "--model", str(model_path), "--link", url,
                             "--max-steps", str(steps), "--summary", str(summary_path))  # fmt: skip
            launched_s = time.monotonic()
            updates: list[float] = []
            code, stderr = _run_runtime(cmd + ["--web", "127.0.0.1:0"] * page, folder, updates)
        finally:
            stop_process(emu)
            emu.stdout.close()
        if code != 0:
            raise EchodriveError(f"echodrive run failed (exit {code}):\n{stderr}")
        s = json.loads(summary_path.read_text())
        tel_p50, tel_p99 = telemetry_write_us(folder)
    loop_s = s["duration_s"]
    return {
        "hil_steps_per_s": s["cycles"] / loop_s if loop_s > 0 else None,
        "cycle_latency_us_p50": s["latency_us_p50"],
        "cycle_latency_us_p99": s["latency_us_p99"],
        "rss_mb": s["max_rss_mb"],
        "start_s": s["ready_monotonic_s"] - launched_s,
        "loop_steps": s["cycles"],
        "runtime_cpu_us_per_step": 1e6 * s["loop_cpu_s"] / s["cycles"] if s["cycles"] else None,
        "telemetry_write_us_p50": tel_p50,
        "telemetry_write_us_p99": tel_p99,
        "loop_frames_lost": s["frames_lost"],
        "loop_watchdog_trips": len(s["watchdog_trips"]),
        "loop_link": "serial over a pty, echodrive emulate --mode lockstep",
        "loop_model": str(model_path) if source == "given" else source,
        **({"page_updates_per_s": _rate(updates)} if page else {}),
    }


def _run_runtime(cmd: list[str], folder: Path, updates: list[float]) -> tuple[int, str]:
    """Run the runtime to its end; with ``--web`` a page watches it, its states' times
    appended to ``updates``. (exit code, the end of its stderr)."""
    import threading

    log_path = folder / "runtime.log"
    stop = threading.Event()
    watcher = None
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log_file)
    try:
        if "--web" in cmd:
            url = _page_url(log_path, proc)
            watcher = threading.Thread(target=_watch, args=(url, stop, updates), daemon=True)
            watcher.start()
        proc.wait(timeout=RUN_TIMEOUT_S)
    finally:
        stop.set()
        if watcher is not None:
            watcher.join(timeout=5.0)
        stop_process(proc)
    return proc.returncode, log_path.read_text(errors="replace")[-3000:]


def _page_url(log_path: Path, proc: subprocess.Popen) -> str:
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline and proc.poll() is None:
        for line in log_path.read_text(errors="replace").splitlines():
            if "live page at " in line:
                return line.split("live page at ", 1)[1].split()[0]
        time.sleep(0.02)
    raise EchodriveError(f"the runtime logged no live page URL:\n{log_path.read_text()[-2000:]}")


def _watch(url: str, stop, updates: list[float]) -> None:
    """A page: take every state the runtime streams until ``stop`` or the runtime ends."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    host = url.split("/")[2]
    try:
        with connect(f"ws://{host}/ws", origin=f"http://{host}", open_timeout=10) as ws:
            while not stop.is_set():
                try:
                    ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                updates.append(time.monotonic())
    except (ConnectionClosed, OSError):
        pass  # the runtime finished its steps


def _rate(times: list[float]) -> float | None:
    """Events per second between the first and the last of ``times``."""
    return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 2 else None


if __name__ == "__main__":
    print(json.dumps(run_loop_bench(sys.argv[1] if len(sys.argv) > 1 else None), indent=2))
