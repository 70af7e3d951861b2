"""``echodrive hil`` and ``echodrive quickstart``: the whole loop as a user runs it.

``hil`` starts ``echodrive emulate`` (the microcontroller, its seven HC-SR04s
and the motors) and ``echodrive run`` (the on-car runtime) as two processes
joined by a pty, exactly as they would talk over USB serial or an slcan
adapter, then merges their summaries. ``quickstart`` trains MLP-SARSA on a
short budget, exports it to ONNX and runs ``hil`` over serial.

Both processes are always cleaned up, whatever goes wrong.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import selectors
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from echodrive.atomic import write_json_atomic
from echodrive.errors import ConfigError, EchodriveError

STARTUP_TIMEOUT_S = 60.0  # [s] emulator import + pty + announcement (numba cache may compile)


@dataclass(frozen=True)
class HilSpec:
    """One HIL run: what model, which link, how long, which faults."""

    model: Path
    link_kind: str = "serial"  # "serial" | "can"
    steps: int = 2000
    faults: str | None = None
    realtime: bool = False
    render: bool = False
    seed: int = 0
    episodes: int | None = None  # stop after K episodes instead of `steps`
    baud: int = 115200  # [bit/s]
    reply_timeout_ms: float = 50.0  # [ms] lockstep: device waits this long for each command
    timeout_s: float = 600.0  # [s] wall-clock cap of the whole run


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "echodrive", *args]


def read_announcement(proc: subprocess.Popen, timeout_s: float) -> str:
    """The emulator's first stdout line (``serial PATH`` / ``can-slcan PATH``)."""
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if sel.select(timeout=0.2):
            line = proc.stdout.readline()
            if line:
                return line.strip()
        if proc.poll() is not None:
            break
    err = proc.stderr.read() if proc.poll() is not None else ""
    raise EchodriveError(
        f"the emulator did not announce its port within {timeout_s:.0f} s: {err.strip()[-500:]}"
    )


def link_url(announcement: str, baud: int) -> str:
    """The runtime's ``--link`` URL for an emulator announcement."""
    kind, _, path = announcement.partition(" ")
    if kind == "serial":
        return f"serial:{path}?baud={baud}"
    if kind == "can-slcan":
        return f"can:slcan:{path}"
    raise EchodriveError(f"unexpected emulator announcement {announcement!r}")


def stop_process(proc: subprocess.Popen | None, timeout_s: float = 10.0) -> int | None:
    """SIGTERM, then SIGKILL if it will not go; returns the exit code."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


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


def run_hil(spec: HilSpec, workdir: Path) -> dict:
    """Run emulator and runtime as two processes; return the merged summary."""
    if not spec.model.is_file():
        raise ConfigError(f"--model {spec.model}: no such file")
    if spec.steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {spec.steps}")
    workdir.mkdir(parents=True, exist_ok=True)
    emu_sum, run_sum = workdir / "emulator_summary.json", workdir / "runtime_summary.json"
    telemetry = workdir / "telemetry.jsonl"
    for stale in (emu_sum, run_sum, telemetry):
        stale.unlink(missing_ok=True)
    emu_cmd = _cli("emulate", "--link-kind", spec.link_kind, "--seed", str(spec.seed),
                   "--mode", "realtime" if spec.realtime else "lockstep",
                   "--baud", str(spec.baud), "--summary", str(emu_sum),
                   "--reply-timeout-ms", str(spec.reply_timeout_ms))  # fmt: skip
    if spec.episodes is not None:
        emu_cmd += ["--episodes", str(spec.episodes)]
    if spec.faults:
        emu_cmd += ["--faults", spec.faults]
    if spec.render:
        emu_cmd += ["--render"]
    run_cmd = _cli("run", "--model", str(spec.model), "--summary", str(run_sum),
                   "--telemetry", str(telemetry))  # fmt: skip
    if spec.episodes is None:
        run_cmd += ["--max-steps", str(spec.steps)]
    t0 = time.monotonic()
    # Logs go to files: an unread stderr pipe fills up and stalls the process.
    with (
        open(workdir / "emulator.log", "w") as emu_log,
        open(workdir / "runtime.log", "w") as run_log,
    ):
        run_rc, emu_rc = _run_pair(spec, emu_cmd, run_cmd, emu_log, run_log)
    if run_rc != 0 or emu_rc != 0:
        raise EchodriveError(
            f"HIL processes failed (runtime exit {run_rc}, emulator exit {emu_rc}):\n"
            f"runtime: {_tail(workdir / 'runtime.log')}\nemulator: {_tail(workdir / 'emulator.log')}"
        )
    return merge_summaries(_load(emu_sum), _load(run_sum), time.monotonic() - t0, workdir)


def _run_pair(spec: HilSpec, emu_cmd, run_cmd, emu_log, run_log) -> tuple[int | None, int | None]:
    """Start the emulator, then the runtime on its port; wait; stop both. Exit codes."""
    emu = run = None
    try:
        emu = subprocess.Popen(emu_cmd, stdout=subprocess.PIPE, stderr=emu_log, text=True)
        url = link_url(read_announcement(emu, STARTUP_TIMEOUT_S), spec.baud)
        run = subprocess.Popen([*run_cmd, "--link", url], stdout=subprocess.DEVNULL, stderr=run_log)
        deadline = time.monotonic() + spec.timeout_s
        while run.poll() is None:
            if spec.episodes is not None and emu.poll() is not None:
                time.sleep(0.3)  # the device finished its episodes: let the runtime notice
                break
            if time.monotonic() > deadline:
                raise EchodriveError(f"the HIL run did not finish within {spec.timeout_s:.0f} s")
            time.sleep(0.02)
        return stop_process(run), stop_process(emu)
    finally:
        stop_process(run)
        stop_process(emu)
        if emu is not None and emu.stdout is not None:
            emu.stdout.close()


_BAD_RX_KEYS = ("crc_errors", "framing_errors", "bad_versions", "unknown_types", "bad_lengths",
                "bad_values", "oversize_frames")  # fmt: skip


def merge_summaries(emu: dict, run: dict, wall_s: float, workdir: Path) -> dict:
    """The user-facing figures from the device's and the runtime's own summaries."""
    frames = emu.get("frames", {})
    bad_rx = emu.get("bad_frames_received", {})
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
            "commands_bad_at_device": sum(bad_rx.get(k, 0) for k in _BAD_RX_KEYS),
            "lost_exchanges": frames.get("lost_exchanges"),
        },
        "watchdog_trips_host": len(run["watchdog_trips"]),
        "watchdog_trips_device": emu["watchdog"]["trip_count"],
        "reconnects": len(run["reconnects"]),
        "latency_us_p50": run["latency_us_p50"],
        "latency_us_p99": run["latency_us_p99"],
        "faults": emu.get("faults"),
        "faults_injected": emu.get("faults_injected"),
        "wall_s": round(wall_s, 3),
        "workdir": str(workdir),
    }


def _table(rows: list[tuple[str, object]]) -> str:
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def _hil_rows(s: dict) -> list[tuple[str, object]]:
    f = s["frames"]
    return [
        ("steps", s["steps"]),
        ("episodes (TP/FP/FN)", f"{s['episodes']} ({s['tp']}/{s['fp']}/{s['fn']})"),
        ("F1", "n/a" if s["f1"] is None else f"{s['f1']:.4f}"),
        ("crashes obstacle/border", f"{s['crashes']['obstacle']}/{s['crashes']['border']}"),
        (
            "sensor frames sent/received",
            f"{f['sensor_sent_by_device']}/{f['sensor_received_by_host']}",
        ),
        ("frames lost / corrupt", f"{f['sensor_lost']} / {f['sensor_corrupt_detected']}"),
        ("watchdog trips host/device", f"{s['watchdog_trips_host']}/{s['watchdog_trips_device']}"),
        (
            "cycle latency p50/p99 [us]",
            f"{_num(s['latency_us_p50'])} / {_num(s['latency_us_p99'])}",
        ),
    ]


def _num(x) -> str:
    return "n/a" if x is None else f"{x:.0f}"


def register(subparsers) -> None:
    hil = subparsers.add_parser("hil", help="run emulator + runtime as two processes over a pty")
    hil.add_argument("--model", type=Path, required=True, help="policy.onnx or qtable.npz")
    hil.add_argument("--link-kind", choices=("serial", "can"), default="serial")
    hil.add_argument("--steps", type=int, default=2000, help="control cycles (default 2000)")
    hil.add_argument("--episodes", type=int, help="stop after K episodes instead")
    hil.add_argument("--faults", help="emulator fault spec, e.g. drop=0.001,flip=0.0001")
    hil.add_argument("--realtime", action="store_true", help="HC-SR04 timing and wire pacing")
    hil.add_argument("--render", action="store_true", help="draw the emulated world")
    hil.add_argument("--seed", type=int, default=0, help="first episode seed (default 0)")
    hil.add_argument("--out", type=Path, help="folder for summaries and telemetry (default: temp)")
    hil.add_argument("--json", action="store_true", help="print only the JSON summary")
    hil.set_defaults(func=hil_command)
    qs = subparsers.add_parser(
        "quickstart", help="train MLP-SARSA briefly, export to ONNX, run HIL"
    )
    qs.add_argument("--out", type=Path, default=Path("runs/quickstart"))
    qs.add_argument("--iterations", type=int, default=QUICKSTART_ITERATIONS)
    qs.add_argument("--steps", type=int, default=2000)
    qs.add_argument("--seed", type=int, default=0)
    qs.set_defaults(func=quickstart_command)


def hil_command(args: argparse.Namespace) -> int:
    spec = HilSpec(model=args.model, link_kind=args.link_kind, steps=args.steps, faults=args.faults,
                   realtime=args.realtime, render=args.render, seed=args.seed, episodes=args.episodes)  # fmt: skip
    with contextlib.ExitStack() as stack:
        workdir = args.out or Path(
            stack.enter_context(tempfile.TemporaryDirectory(prefix="echodrive-hil-"))
        )
        summary = run_hil(spec, workdir)
        if args.out is None:
            summary["workdir"] = None  # a temporary folder, removed on return
    if not args.json:
        print(f"HIL over {args.link_kind} ({'realtime' if args.realtime else 'lockstep'}):")
        print(_table(_hil_rows(summary)))
    print(json.dumps(summary))
    return 0


QUICKSTART_ITERATIONS = 8000  # episodes: ~2 minutes of MLP-SARSA training measured here


def _step(title: str, cmd: list[str]) -> None:
    print(f"\n== {title}: {' '.join(cmd[2:])}", flush=True)
    rc = subprocess.run(cmd, check=False).returncode
    if rc != 0:
        raise EchodriveError(f"quickstart step '{title}' failed with exit code {rc}")


def quickstart_command(args: argparse.Namespace) -> int:
    out: Path = args.out
    train_dir, model_dir, hil_dir = out / "train", out / "model", out / "hil"
    if args.iterations < 1 or args.steps < 1:
        raise ConfigError("--iterations and --steps must be >= 1")
    t0 = time.monotonic()
    train_cmd = _cli("train", "--algo", "mlp-sarsa", "--iterations", str(args.iterations),
                     "--seed", str(args.seed), "--out", str(train_dir))  # fmt: skip
    if (train_dir / "config.json").exists():
        train_cmd.append("--resume")
    _step("train", train_cmd)
    _step("export", _cli("export", str(train_dir), "--out", str(model_dir)))
    print(f"\n== hil: {args.steps} steps over a pty serial link", flush=True)
    summary = run_hil(
        HilSpec(model=model_dir / "policy.onnx", steps=args.steps, seed=10_000), hil_dir
    )
    plot = out / "hil_ranges_actions.png"
    subprocess.run(_cli("telemetry", "summarize", str(hil_dir / "telemetry.jsonl"), "--plot", str(plot)),
                   check=False, stdout=subprocess.DEVNULL)  # fmt: skip
    from echodrive.train.plots import write_plots  # the training machine has matplotlib

    plots = write_plots(out / "plots", [train_dir])
    write_json_atomic(out / "quickstart_summary.json", summary)
    print("\nquickstart finished in", f"{time.monotonic() - t0:.0f} s")
    print(_table(_hil_rows(summary)))
    print("\nwrote:")
    for path in (train_dir, model_dir / "policy.onnx", model_dir / "export_report.json",
                 hil_dir / "telemetry.jsonl", plot, *plots):  # fmt: skip
        if path.exists():
            print(f"  {path}")
    return 0
