"""``echodrive run`` (drive the car), ``echodrive telemetry summarize`` and ``convert``.

Only the standard library is imported here; the runtime modules are imported
inside the commands, so ``echodrive run`` on the car never pulls in torch or
pygame.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from pathlib import Path

log = logging.getLogger("echodrive.deploy.run")

#: Summary fields repeated in the telemetry file's closing ``end`` event.
END_EVENT_KEYS = (
    "stop_reason",
    "error",
    "cycles",
    "frames_received",
    "frames_faulted",
    "frames_lost",
    "crc_errors",
    "framing_errors",
    "latency_us_p50",
    "latency_us_p99",
)


def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text}")
    return value


def register(subparsers) -> None:
    """Add ``run`` and ``telemetry`` to the central CLI."""
    from echodrive.firmware_bridge.wire import DEFAULT_BAUD

    run = subparsers.add_parser(
        "run",
        help="drive the car: sensor frames in, policy, motor commands out",
        description="Run an exported policy against the microcontroller link until "
        "SIGINT, SIGTERM, SIGHUP, SIGQUIT or SIGPIPE (or --max-steps / --duration). Motors get "
        "STOP on every exit path; SIGUSR1 reopens the --telemetry file (after logrotate). "
        "Exit 0 on a requested stop, 2 on bad input (model, config, link URL, a port that "
        "cannot be opened), 1 on an unexpected error. docs/runtime.md has the details.",
    )
    run.add_argument(
        "--model",
        required=True,
        help="policy.onnx (MLP-SARSA) or qtable.npz (Q-learning, SARSA) from echodrive export",
    )
    run.add_argument(
        "--link",
        required=True,
        help=f"'serial:/dev/ttyUSB0?baud={DEFAULT_BAUD}', 'serial:/dev/serial0' (the Pi's GPIO "
        "UART), can:slcan:/dev/ttyACM0, can:socketcan:can0 (quote URLs with ? in a shell)",
    )
    run.add_argument(
        "--wait-for-link",
        action="store_true",
        help="if the port or CAN interface is not there yet (or busy), keep retrying with "
        "backoff instead of exiting 2, as after losing it while driving (the service does this)",
    )
    run.add_argument(
        "--config", help="car config TOML (default, and with an empty value: built-in defaults)"
    )
    run.add_argument("--telemetry", help="append per-cycle JSON-lines records to this file")
    run.add_argument(
        "--mcap",
        help="also (or instead) write the telemetry as MCAP with ROS 2 messages to this file, "
        "for Foxglove or Lichtblick (an MCAP file already there is rotated away; needs "
        "pip install 'echodrive[mcap]'; docs/telemetry.md)",
    )
    run.add_argument(
        "--web",
        metavar="[HOST:]PORT",
        help="serve the live page here: watch the car, e-stop it (space), drive it by hand; "
        "loopback unless HOST is given; control needs the token in the logged URL (the car "
        "config's [web] token, $ECHODRIVE_WEB_TOKEN, or a fresh one); needs "
        "pip install 'echodrive[web]' (docs/raspberry-pi.md, section 10)",
    )
    run.add_argument(
        "--web-max-duty",
        type=int,
        default=500,
        metavar="PERMILLE",
        help="the page's throttle cap: largest manual duty, 0..1000 permille (default 500)",
    )
    run.add_argument("--max-steps", type=_positive_int, help="stop after N commands")
    run.add_argument("--duration", type=_positive_float, help="stop after S seconds")
    run.add_argument("--summary", help="write the run's figures as JSON here at exit (atomic)")
    run.add_argument(
        "--recovery",
        choices=("on", "off"),
        help="turn on the spot or back up when the policy is stuck, with the settings the "
        "model brings and the car config's [recovery] (default: the car config's, on)",
    )
    run.set_defaults(func=run_command)

    telemetry = subparsers.add_parser(
        "telemetry",
        help="read telemetry written by echodrive run",
        description="Read the telemetry that echodrive run writes, as JSON lines (--telemetry) "
        "or MCAP (--mcap): one record per control cycle, with its ranges, action, latency and "
        "link events.",
    )
    telemetry.set_defaults(func=lambda _args: _print_help(telemetry))
    sub = telemetry.add_subparsers(dest="telemetry_command", metavar="SUBCOMMAND")
    summarize = sub.add_parser(
        "summarize",
        help="print a telemetry file's figures, --plot them",
        description="Print each run's figures in a telemetry file (cycles, stop reason, "
        "latency, watchdog trips, actions); --json prints them as JSON and --plot FILE "
        "draws the ranges and actions over device time.",
    )
    summarize.add_argument("file", help="telemetry file: .jsonl or .mcap (told apart by content)")
    summarize.add_argument("--plot", help="draw ranges and actions over time to this PNG")
    summarize.add_argument("--run", type=int, help="only run N (1-based; -1 = last) of the file")
    summarize.add_argument("--json", action="store_true", help="print JSON instead of text")
    summarize.set_defaults(func=summarize_command)
    convert = sub.add_parser(
        "convert",
        help="write a JSON-lines telemetry file as MCAP, for Foxglove or Lichtblick",
        description="Convert JSON-lines telemetry to MCAP with ROS 2 messages (sensor_msgs/Range "
        "per sensor, the motor command, the events), as echodrive run --mcap writes it. A file "
        "with several runs gives OUT.run-K.mcap for each, unless --run picks one. Needs "
        "pip install 'echodrive[mcap]'; docs/telemetry.md shows how to open the result.",
    )
    convert.add_argument("file", help="telemetry .jsonl file")
    convert.add_argument("out", help="the .mcap file to write (atomically)")
    convert.add_argument("--run", type=int, help="only run N (1-based; -1 = last) of the file")
    convert.set_defaults(func=convert_command)


def _print_help(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


#: Signals that end a run as a requested stop (STOP, the telemetry's ``end``
#: record, the summary, exit 0): SIGINT is Ctrl-C and SIGTERM systemd's stop;
#: SIGHUP comes when the terminal of a run by hand goes (an SSH session that
#: drops), SIGQUIT from Ctrl-\, SIGPIPE when whoever reads our output has gone
#: (Python ignores it by default, so a closed pipe would otherwise go unnoticed).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGPIPE)


class StopRequest(threading.Event):
    """The run's stop flag, set by a signal handler; remembers the first signal's name.

    SIGUSR1 asks the run's telemetry writer to reopen its path (after logrotate
    moved the file); without a writer it is ignored, never the default's exit.
    """

    signal_name: str | None = None
    telemetry = None  # the run's TelemetryWriter, once open

    def on_reopen(self, _signum: int, _frame) -> None:
        if self.telemetry is not None:
            self.telemetry.request_reopen()

    def on_signal(self, signum: int, _frame) -> None:
        name = signal.Signals(signum).name
        if not self.is_set():
            self.signal_name = name
            log.info("%s received: stopping", name)
        self.set()


def run_command(args: argparse.Namespace) -> int:
    """Load config and model, open the link, drive; exit 0 on stop, 1 on a crash."""
    import contextlib
    import faulthandler

    # A hang that systemd's watchdog ends (SIGABRT) leaves every thread's stack in the journal.
    with contextlib.suppress(ValueError, OSError):  # a stderr with no file descriptor
        faulthandler.enable()
    stop = StopRequest()
    previous = {s: signal.signal(s, stop.on_signal) for s in STOP_SIGNALS}
    previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, stop.on_reopen)
    try:
        return _drive(args, stop)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _drive(args: argparse.Namespace, stop: StopRequest) -> int:
    from echodrive.atomic import write_json_atomic
    from echodrive.deploy.carconfig import load_car_config
    from echodrive.deploy.linkcheck import open_car_link
    from echodrive.deploy.policy import load_policy
    from echodrive.deploy.runtime import ControlLoop, RunLimits, StopReason
    from echodrive.deploy.sdnotify import ServiceNotifier
    from echodrive.errors import ConfigError
    from echodrive.firmware_bridge.host import parse_link_url

    t_start = time.monotonic()
    # systemd passes an unset ${ECHODRIVE_CONFIG} as one empty argument: that is no config.
    args.config = args.config or None
    _check_visible_to_service(args)
    car = load_car_config(args.config)
    parse_link_url(args.link)  # a bad URL is reported before anything else happens
    if args.mcap:  # so is a missing extra
        from echodrive.deploy.telemetry_mcap import mcap_libraries

        mcap_libraries()
        if args.telemetry and Path(args.mcap).resolve() == Path(args.telemetry).resolve():
            raise ConfigError(f"--mcap {args.mcap}: the same file as --telemetry")
    if args.web:
        from echodrive.deploy.dashboard.server import parse_web_address, websockets_modules

        parse_web_address(args.web)
        websockets_modules()
    if args.summary and not Path(args.summary).resolve().parent.is_dir():
        raise ConfigError(f"--summary {args.summary}: folder does not exist")
    policy = load_policy(args.model, expected_layout=car.expected_layout())
    recovery = _recovery(args, car, policy)
    live, server = _open_web(args, car, policy)
    try:
        telemetry = _open_telemetry(args, car, policy.kind, recovery)
    except BaseException:
        if server is not None:
            server.close()
        raise
    stop.telemetry = telemetry
    notifier = ServiceNotifier.from_environment()
    loop = ControlLoop(
        policy,
        args.link,
        car,
        open_car_link,
        telemetry=telemetry,
        recovery=recovery,
        liveness=None if notifier is None else lambda up: notifier.alive(up, args.link),
        supervisor=live,
    )
    try:
        # A LinkError (no port, busy, permission) exits 2 with nothing driven; with
        # --wait-for-link a port that is not there yet is waited for instead.
        loop.open(wait=args.wait_for_link)
    except BaseException:
        if telemetry is not None:
            telemetry.close()
        if server is not None:
            server.close()
        raise
    start_s = time.monotonic() - t_start
    log.info("driving %s (%s) on %s; ready in %.2f s", args.model, policy.kind, args.link, start_s)
    reason, error = StopReason.ERROR, None
    try:
        reason = loop.run(stop, RunLimits(max_steps=args.max_steps, duration_s=args.duration))
    except Exception as exc:  # the loop has already sent STOP
        error = f"{type(exc).__name__}: {exc}"
        log.critical("unexpected error, motors commanded STOP: %s", error, exc_info=True)
    finally:
        loop.close()  # STOP first, whatever happened
        if server is not None:
            server.close()
        if notifier is not None:
            notifier.stopping(reason.name.lower())
            notifier.close()
        summary = loop.summary(reason, error=error)
        summary.update(
            start_s=start_s, ready_monotonic_s=t_start + start_s, stop_signal=stop.signal_name
        )
        _finish_files(args, telemetry, summary, write_json_atomic)
    log.info(
        "stopped (%s): %d cycles, %d frames lost, %d faulted, %d watchdog trips, %d reconnects",
        *(summary[k] for k in ("stop_reason", "cycles", "frames_lost", "frames_faulted")),
        len(summary["watchdog_trips"]),
        len(summary["reconnects"]),
    )
    return 0 if error is None else 1


#: What echodrive.service cannot see: ProtectHome=yes hides the first three,
#: PrivateTmp=yes gives it empty private /tmp and /var/tmp.
HIDDEN_FROM_SERVICE = ("/home", "/root", "/run/user", "/tmp", "/var/tmp")


def service_unit(cgroup_file: Path = Path("/proc/self/cgroup")) -> str | None:
    """The systemd system service this process runs in (``echodrive.service``), or None.

    Both signs must agree: systemd's ``INVOCATION_ID`` in the environment, and
    a cgroup under ``/system.slice/`` (a shell in a desktop terminal may have
    the first, never the second).
    """
    import os

    if "INVOCATION_ID" not in os.environ:
        return None
    try:
        text = cgroup_file.read_text()
    except OSError:
        return None
    for line in text.splitlines():
        path = line.rsplit(":", 1)[-1]
        if path.startswith("/system.slice/") and path.endswith(".service"):
            return path.rsplit("/", 1)[-1]
    return None


def _check_visible_to_service(args: argparse.Namespace) -> None:
    """Under systemd, a model or config that is missing because the sandbox hides it
    is reported as such (ConfigError), with where the files belong instead."""
    from echodrive.errors import ConfigError

    unit = service_unit()
    if unit is None:
        return
    for flag, path in (("--model", args.model), ("--config", args.config)):
        if path is None or Path(path).exists():
            continue
        absolute = str(Path(path).absolute())
        hidden = [d for d in HIDDEN_FROM_SERVICE if absolute == d or absolute.startswith(d + "/")]
        if hidden:
            raise ConfigError(
                f"{flag} {path}: not found, and {hidden[0]} is hidden from {unit} "
                "(ProtectHome=yes, PrivateTmp=yes): put the model in /opt/echodrive/models "
                "and the car config in /etc/echodrive (docs/raspberry-pi.md, section 7)"
            )


def _recovery(args: argparse.Namespace, car, policy):
    """The recovery's settings for this run, or None when it is off.

    On unless ``--recovery off`` or the car config's ``[recovery] enabled =
    false``; a model exported without recovery settings drives without it, as
    it always did.
    """
    wanted = car.recovery if args.recovery is None else args.recovery == "on"
    if not wanted:
        return None
    if policy.recovery is None:
        log.info("%s brings no recovery settings: driving without recovery manoeuvres", args.model)
        return None
    return car.recovery_config(policy.recovery)


def _open_web(args: argparse.Namespace, car, policy):
    """The live page's state and server for ``--web``; (None, None) without it."""
    if not args.web:
        return None, None
    from echodrive.deploy.dashboard import open_dashboard
    from echodrive.errors import ConfigError

    if not 0 <= args.web_max_duty <= 1000:
        raise ConfigError(f"--web-max-duty {args.web_max_duty}: outside 0..1000 permille")
    live, server = open_dashboard(args.web, car, policy, args.model, args.web_max_duty)
    where = "this machine only" if server.loopback else "anyone on this network with the token"
    log.warning("live page at %s (%s)", server.url, where)
    return live, server


def _open_telemetry(args: argparse.Namespace, car, model_kind: str, recovery):
    """The run's telemetry writers (None without --telemetry and --mcap), their header
    saying what drove on which link; both files get the same header and clock."""
    if not (args.telemetry or args.mcap):
        return None
    from echodrive.deploy.telemetry import TelemetryWriter, run_header
    from echodrive.deploy.telemetry_sinks import TelemetryTee

    fields = {
        "model": str(args.model),
        "model_kind": model_kind,
        "link": args.link,
        "car": car.name,
        "car_config": None if args.config is None else str(args.config),
        "sensor_angles_deg": list(car.sensor_angles_deg),
        "wire_duty_permille": [list(d) for d in car.wire_duty_permille],
        "recovery": None if recovery is None else recovery.to_json(),
    }
    timing = car.timing
    policy = {
        "fsync_period_s": timing.telemetry_fsync_period_s,
        "max_bytes": round(timing.telemetry_max_mb * 1e6),
        "keep_files": timing.telemetry_keep_files,
    }
    sinks = [TelemetryWriter(args.telemetry, fields, **policy)] if args.telemetry else []
    if args.mcap:
        from echodrive.deploy.telemetry_mcap import McapTelemetryWriter

        header = sinks[0].header if sinks else run_header(fields, time.monotonic())
        try:
            sinks.append(McapTelemetryWriter(args.mcap, header, **policy))
        except BaseException:
            for sink in sinks:
                sink.close()
            raise
    return sinks[0] if len(sinks) == 1 else TelemetryTee(sinks)


def _finish_files(args: argparse.Namespace, telemetry, summary: dict, write_json) -> None:
    """Close telemetry with its ``end`` record, then write the summary; a full or
    vanished disk is logged, and one failing file does not cost the other."""
    if telemetry is not None:
        try:
            try:
                end = {k: summary[k] for k in END_EVENT_KEYS}
                telemetry.write_event(telemetry.now_s(), "end", **end)
            finally:
                telemetry.close()
        except OSError as exc:
            files = " and ".join(f for f in (args.telemetry, args.mcap) if f)
            log.error("telemetry %s could not be finished: %s", files, exc)
    if args.summary:
        try:
            write_json(args.summary, summary)
        except OSError as exc:
            log.error("summary %s could not be written: %s", args.summary, exc)


def summarize_command(args: argparse.Namespace) -> int:
    """Print the figures of each run in a telemetry file; optionally plot one."""
    import json

    from echodrive.deploy.telemetry import select_runs
    from echodrive.deploy.telemetry_mcap_reader import read_any_telemetry
    from echodrive.deploy.telemetry_report import plot_telemetry, summarize, summary_text

    tel = read_any_telemetry(args.file)
    runs = select_runs(tel, args.run)
    summaries = [summarize(r) for r in runs]
    if args.json:
        out = [{"header": r.header, **s.to_dict()} for r, s in zip(runs, summaries, strict=True)]
        print(json.dumps(out, indent=2))
    else:
        for r, s in zip(runs, summaries, strict=True):
            print(summary_text(tel.path, r.header, s))
        if tel.torn_lines:
            print(f"note: {tel.torn_lines} incomplete record(s) (power cut or crash) skipped")
    if args.plot:
        plot_telemetry(runs[-1], args.plot)
        print(f"plot written to {args.plot}")
    return 0


def convert_command(args: argparse.Namespace) -> int:
    """Write a JSON-lines telemetry file as MCAP; print the files written."""
    from echodrive.deploy.telemetry_mcap import convert_to_mcap
    from echodrive.errors import ConfigError

    if not Path(args.out).resolve().parent.is_dir():
        raise ConfigError(f"{args.out}: folder does not exist")
    for path in convert_to_mcap(args.file, args.out, args.run):
        print(f"wrote {path}")
    return 0
