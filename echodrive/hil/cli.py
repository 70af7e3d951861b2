"""``echodrive hil`` and ``echodrive quickstart``: the whole loop as a user runs it.

``hil`` runs the device (the emulator, or the firmware on simavr) and the
on-car runtime as separate processes over a pty (:mod:`echodrive.hil.run`)
and prints their merged summary. ``quickstart``
trains MLP-SARSA on a short budget, exports it to ONNX and runs ``hil`` over
serial. Only argparse and the settings load at import time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import subprocess
import tempfile
import threading
import time
from pathlib import Path

from echodrive.atomic import write_json_atomic
from echodrive.errors import ConfigError, EchodriveError
from echodrive.firmware_bridge.device.config import CLI_LINK_KINDS, DEVICES, Device


def _table(rows: list[tuple[str, object]]) -> str:
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def _hil_rows(s: dict) -> list[tuple[str, object]]:
    f = s["frames"]
    return [
        ("steps", s["steps"]),
        ("episodes (TP/FP/FN)", f"{s['episodes']} ({s['tp']}/{s['fp']}/{s['fn']})"),
        ("F1", f"{s['f1']:.4f}"),
        ("crashes obstacle/border", f"{s['crashes']['obstacle']}/{s['crashes']['border']}"),
        (
            "sensor frames sent/received",
            f"{f['sensor_sent_by_device']}/{f['sensor_received_by_host']}",
        ),
        ("frames lost / corrupt", f"{f['sensor_lost']} / {f['sensor_corrupt_detected']}"),
        *_unreceived_note(f),
        ("watchdog trips host/device", f"{s['watchdog_trips_host']}/{s['watchdog_trips_device']}"),
        ("recoveries (spins/reverses/waits)", _recoveries(s.get("recovery"))),
        (
            "cycle latency p50/p99 [us]",
            f"{_num(s['latency_us_p50'])} / {_num(s['latency_us_p99'])}",
        ),
    ]


def _unreceived_note(f: dict) -> list[tuple[str, object]]:
    """A row saying why sent and received differ, if they do.

    "frames lost" counts the gaps the host saw in the sequence numbers of the
    frames it received; a frame sent after the host's last one (in flight as
    the runtime stopped) or rejected as corrupt is no gap.
    """
    sent, received = f["sensor_sent_by_device"], f["sensor_received_by_host"]
    if sent is None or sent == received:
        return []
    missing = sent - received
    explained = f["sensor_lost"] + f["sensor_corrupt_detected"]
    why = f"{f['sensor_lost']} seen missing in seq, {f['sensor_corrupt_detected']} corrupt"
    if missing > explained:
        why += f", {missing - explained} sent after the host's last frame (in flight at its exit)"
    return [("  sent, not received", f"{missing}: {why}")]


def _recoveries(rec: dict | None) -> str:
    """The runtime's recovery counts, or that it was off."""
    if rec is None:
        return "off"
    return f"{rec['started']} ({rec['spins']}/{rec['reverses']}/{rec['waits']})"


def _num(x) -> str:
    return "n/a" if x is None else f"{x:.0f}"


QUICKSTART_ITERATIONS = 8000  # episodes: ~2 minutes of MLP-SARSA training measured here
#: The drive's first episode seed: held out, as evaluate's default seeds (training's
#: episodes use seeds from 1,000,000 up).
QUICKSTART_HIL_SEED = 10_000
HIL_DESCRIPTION = (
    "Run the whole loop on this machine: a device (the emulator, or the firmware on simavr "
    "with --device firmware) and `echodrive run` as two processes over a pty, lockstep "
    "unless --realtime; prints the merged summary, JSON with --json; --out keeps the "
    "summaries and telemetry."
)
QUICKSTART_DESCRIPTION = """\
Try the whole pipeline in a few minutes: train MLP-SARSA in the simulator,
export it to policy.onnx, drive it against the device emulator over a pty in
lockstep, and plot the run.

It writes under --out:
  train/                     the training run (config.json, metrics.csv,
                             checkpoint.pt, summary.json); a second quickstart
                             continues this run rather than starting over
  model/policy.onnx          the exported model, the file the car loads
  model/export_report.json   the export's parity check (ONNX against torch)
  hil/telemetry.jsonl        the drive, one JSON record per control cycle
  hil/emulator_summary.json, hil/runtime_summary.json
                             what the emulator and the runtime each counted
  hil/emulator.log, hil/runtime.log
                             the two processes' output
  quickstart_summary.json    the merged summary, the table printed at the end
  hil_ranges_actions.png     the seven ranges and the actions over the drive
  plots/f1.png, plots/mlp_loss.png, plots/distance.png
                             training curves: F1, the MLP's loss, distance
"""


class _ListFormatter(argparse.HelpFormatter):
    """Fills prose paragraphs to the terminal's width; keeps a paragraph with indented lines
    (a list) as written."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        paragraphs = []
        for par in text.split("\n\n"):
            if "\n " in par:
                paragraphs.append("\n".join(indent + line for line in par.splitlines()))
            else:
                paragraphs.append(super()._fill_text(par, width, indent))
        return "\n\n".join(paragraphs)


def register(subparsers) -> None:
    hil = subparsers.add_parser(
        "hil",
        help="run the device (emulator or firmware on simavr) + runtime over a pty",
        description=HIL_DESCRIPTION,
    )
    hil.add_argument("--model", type=Path, required=True, help="policy.onnx or qtable.npz")
    hil.add_argument(
        "--link-kind",
        choices=tuple(CLI_LINK_KINDS),
        default="serial",
        help="the wire between the two processes: serial (COBS frames) or can (through an "
        "emulated slcan USB-CAN adapter) (default serial)",
    )
    hil.add_argument(
        "--device",
        choices=DEVICES,
        default=Device.EMULATOR.value,
        help="what plays the microcontroller: the Python emulator, or the real firmware "
        "on simavr (serial only; built on first use)",
    )
    hil.add_argument("--steps", type=int, default=2000, help="control cycles (default 2000)")
    hil.add_argument("--episodes", type=int, help="stop after K episodes instead")
    hil.add_argument("--faults", help="emulator fault spec, e.g. drop=0.001,flip=0.0001")
    hil.add_argument("--realtime", action="store_true", help="HC-SR04 timing and wire pacing")
    hil.add_argument("--render", action="store_true", help="draw the emulated world")
    hil.add_argument("--seed", type=int, default=0, help="first episode seed (default 0)")
    hil.add_argument("--out", type=Path, help="folder for summaries and telemetry (default: temp)")
    hil.add_argument(
        "--recovery",
        choices=("on", "off"),
        default="on",
        help="the runtime's recovery manoeuvres when the policy is stuck (default on)",
    )
    hil.add_argument(
        "--web",
        metavar="[HOST:]PORT",
        help="serve the runtime's live page there (echodrive run --web; its URL, with the "
        "token, goes to stderr); with --realtime the car drives at its own pace",
    )
    hil.add_argument(
        "--json", action="store_true", help="print the summary as one JSON line (default: a table)"
    )
    hil.set_defaults(func=hil_command)
    qs = subparsers.add_parser(
        "quickstart",
        help="train MLP-SARSA briefly, export to ONNX, run HIL",
        description=QUICKSTART_DESCRIPTION,
        formatter_class=_ListFormatter,
    )
    qs.add_argument(
        "--out",
        type=Path,
        default=Path("runs/quickstart"),
        metavar="DIR",
        help="folder for everything listed above (default %(default)s)",
    )
    qs.add_argument(
        "--iterations",
        type=int,
        default=QUICKSTART_ITERATIONS,
        metavar="N",
        help="training episodes (default %(default)s, about 2 minutes)",
    )
    qs.add_argument(
        "--steps",
        type=int,
        default=2000,
        metavar="N",
        help="control cycles of the drive against the emulator (default %(default)s)",
    )
    qs.add_argument(
        "--seed",
        type=int,
        default=0,
        metavar="N",
        help="the training run's seed (default %(default)s); the drive's episodes use the "
        f"held-out seeds from {QUICKSTART_HIL_SEED} on",
    )
    qs.set_defaults(func=quickstart_command)


@contextlib.contextmanager
def _stopped_by_signals():
    """An Event set on SIGTERM or SIGHUP while the run lasts: the run then ends as at its
    end, its processes stopped and their summaries kept (by default the signal would end
    this process alone and leave the emulator and the runtime running)."""
    stop = threading.Event()
    wanted = (signal.SIGTERM, signal.SIGHUP)
    previous = {s: signal.signal(s, lambda _signum, _frame: stop.set()) for s in wanted}
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def hil_command(args: argparse.Namespace) -> int:
    from echodrive.hil.run import HilSpec, run_hil

    spec = HilSpec(model=args.model, link_kind=CLI_LINK_KINDS[args.link_kind],
                   device=Device(args.device), steps=args.steps,
                   faults=args.faults, realtime=args.realtime, render=args.render, seed=args.seed,
                   episodes=args.episodes, recovery=args.recovery == "on",
                   web=args.web)  # fmt: skip
    with contextlib.ExitStack() as stack:
        workdir = args.out or Path(
            stack.enter_context(tempfile.TemporaryDirectory(prefix="echodrive-hil-"))
        )
        summary = run_hil(spec, workdir, stack.enter_context(_stopped_by_signals()))
        if args.out is None:
            summary["workdir"] = None  # a temporary folder, removed on return
    if args.json:
        print(json.dumps(summary))
        return 0
    mode = "realtime" if args.realtime else "lockstep"
    print(f"HIL, {args.device} over {args.link_kind} ({mode}):")
    print(_table(_hil_rows(summary)))
    if args.out is not None:
        print(f"summaries and telemetry in {args.out}")
    return 0


def _step(title: str, cmd: list[str]) -> None:
    """Run one quickstart command in the foreground; EchodriveError if it fails."""
    print(f"\n== {title}: {' '.join(cmd[2:])}", flush=True)
    rc = subprocess.run(cmd, check=False).returncode
    if rc != 0:
        raise EchodriveError(f"quickstart step '{title}' failed with exit code {rc}")


def quickstart_command(args: argparse.Namespace) -> int:
    from echodrive.hil.run import HilSpec, cli_command, run_hil

    out: Path = args.out
    train_dir, model_dir, hil_dir = out / "train", out / "model", out / "hil"
    if args.iterations < 1 or args.steps < 1:
        raise ConfigError("--iterations and --steps must be >= 1")
    t0 = time.monotonic()
    train_cmd = cli_command("train", "--algo", "mlp-sarsa", "--iterations", str(args.iterations),
                     "--seed", str(args.seed), "--out", str(train_dir))  # fmt: skip
    if (train_dir / "config.json").exists():
        train_cmd.append("--resume")
    _step("train", train_cmd)
    _step("export", cli_command("export", str(train_dir), "--out", str(model_dir)))
    print(f"\n== hil: {args.steps} steps over a pty serial link", flush=True)
    summary = run_hil(
        HilSpec(model=model_dir / "policy.onnx", steps=args.steps, seed=QUICKSTART_HIL_SEED),
        hil_dir,
    )
    plot = out / "hil_ranges_actions.png"
    subprocess.run(cli_command("telemetry", "summarize", str(hil_dir / "telemetry.jsonl"), "--plot", str(plot)),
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
