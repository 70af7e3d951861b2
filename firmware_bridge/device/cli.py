"""``echodrive emulate``: run the emulated microcontroller on a pty for a host to drive.

At import time only the settings (``device/config.py``) load; the emulator and
the simulator load when the command runs.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from pathlib import Path

from echodrive.atomic import write_json_atomic
from echodrive.firmware_bridge.device import config as defaults
from echodrive.firmware_bridge.wire import DEFAULT_BAUD


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``echodrive emulate`` to the central CLI."""
    p = subparsers.add_parser(
        "emulate",
        help="emulate the car's microcontroller on a pty (serial or slcan CAN)",
        description=(
            "Emulate the microcontroller in the simulated world. Prints 'serial PATH' or "
            "'can-slcan PATH' as the first stdout line; PATH stays valid across simulated "
            "disconnects. Exits 0 on SIGTERM/SIGINT or after --episodes episodes."
        ),
    )
    p.add_argument(
        "--link-kind",
        choices=tuple(defaults.CLI_LINK_KINDS),
        default="serial",
        help="the wire: serial (COBS frames with CRC-16) or can (CAN frames through an "
        "emulated slcan USB-CAN adapter) (default serial)",
    )
    p.add_argument(
        "--device",
        choices=defaults.DEVICES,
        default=defaults.Device.EMULATOR.value,
        help="the Python emulator, or the real firmware on simavr (built on first use; "
        "needs gcc-avr avr-libc simavr libsimavr-dev libelf-dev pkg-config)",
    )
    p.add_argument(
        "--build-dir",
        default=None,
        help="--device firmware: build the firmware and harness here "
        "(default: a cache folder under ~/.cache/echodrive/firmware)",
    )
    p.add_argument(
        "--port",
        default=None,
        help="path of the stable link to create (default: a new temp folder), "
        "or an existing serial device to speak on",
    )
    p.add_argument(
        "--mode",
        choices=tuple(m.value for m in defaults.Mode),
        default=defaults.Mode.LOCKSTEP.value,
        help="lockstep: the world steps once per answered frame, deterministic for a seed "
        "and as fast as the link allows; realtime: a step every 0.1 s of wall clock with "
        "HC-SR04 timing and wire pacing (default lockstep)",
    )
    p.add_argument("--seed", type=int, default=0, help="episode i uses seed SEED+i (default 0)")
    p.add_argument(
        "--faults", default="", help="fault spec, e.g. drop=0.01,flip=0.001 (docs/emulator.md)"
    )
    p.add_argument("--render", action="store_true", help="draw the world with pygame")
    p.add_argument(
        "--scenario",
        default=defaults.DEFAULT_SCENARIO,
        help="the simulated world's scenario by name, as in `echodrive train --scenario` "
        f"(default {defaults.DEFAULT_SCENARIO}; docs/simulator.md lists them)",
    )
    p.add_argument("--episodes", type=int, default=None, help="exit 0 after K episodes")
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="lockstep: serve N control periods in all, then no more sweeps; exit 0 once "
        "the host has closed the port",
    )
    p.add_argument(
        "--max-steps",
        type=int,
        default=defaults.DEFAULT_MAX_STEPS,
        help=f"steps per episode (default {defaults.DEFAULT_MAX_STEPS})",
    )
    p.add_argument(
        "--baud", type=int, default=DEFAULT_BAUD, help="[bit/s] serial rate (realtime pacing)"
    )
    p.add_argument("--summary", default=None, help="write the run summary JSON here at exit")
    p.add_argument(
        "--watchdog-frames",
        type=int,
        default=defaults.WATCHDOG_FRAMES,
        help="lockstep: missed exchanges in a row that stop the motors "
        f"(default {defaults.WATCHDOG_FRAMES})",
    )
    p.add_argument(
        "--reply-timeout-ms",
        type=float,
        default=defaults.REPLY_TIMEOUT_S * 1000.0,
        help="lockstep: wait this long for the command answering a frame "
        f"(default {defaults.REPLY_TIMEOUT_S * 1000.0:g})",
    )
    p.set_defaults(func=run_emulate)


def _config_from_args(args: argparse.Namespace):
    from echodrive.errors import ConfigError
    from echodrive.firmware_bridge.device.fault_spec import parse_fault_spec

    if args.summary is not None and not Path(args.summary).resolve().parent.is_dir():
        raise ConfigError(f"--summary {args.summary}: folder does not exist")
    if args.episodes is not None and args.episodes < 1:
        raise ConfigError(f"--episodes {args.episodes}: must be >= 1")
    if args.steps is not None and (args.steps < 1 or args.mode != defaults.Mode.LOCKSTEP.value):
        raise ConfigError(f"--steps {args.steps}: must be >= 1, with --mode lockstep")
    if args.reply_timeout_ms <= 0:
        raise ConfigError(f"--reply-timeout-ms {args.reply_timeout_ms}: must be > 0")
    return defaults.EmulatorConfig(
        link_kind=defaults.CLI_LINK_KINDS[args.link_kind],
        device=defaults.Device(args.device),
        port=args.port,
        mode=defaults.Mode(args.mode),
        seed=args.seed,
        faults=parse_fault_spec(args.faults),
        scenario=args.scenario,
        episodes=args.episodes,
        steps=args.steps,
        max_steps=args.max_steps,
        baud=args.baud,
        watchdog_frames=args.watchdog_frames,
        reply_timeout_s=args.reply_timeout_ms / 1000.0,
        render=args.render,
    )


def _device(config, build_dir: str | None):
    """The device the config names, ready to serve (its port exists, its world is compiled)."""
    if config.device is defaults.Device.FIRMWARE:
        from echodrive.firmware_bridge.device.fil_build import build
        from echodrive.firmware_bridge.device.fil_world import FirmwareDevice

        return FirmwareDevice(config, build(Path(build_dir) if build_dir else None))
    from echodrive.firmware_bridge.device.emulator import DeviceEmulator

    return DeviceEmulator(config)


def run_emulate(args: argparse.Namespace) -> int:
    """Open the port, announce it, serve until SIGTERM/SIGINT or the episode budget; exit 0."""
    # pygame greets on stdout when imported; the first stdout line is the port.
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    config = _config_from_args(args)
    from echodrive.errors import ConfigError

    if config.render:
        try:
            import pygame  # noqa: F401
        except ImportError:
            raise ConfigError("--render needs pygame: pip install 'echodrive[sim]'") from None
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        with _device(config, args.build_dir) as emu:
            print(emu.announcement, flush=True)
            try:
                emu.run(stop)
            finally:  # a summary even when the loop died: it says what happened
                summary = emu.summary()
                if args.summary is not None:
                    write_json_atomic(args.summary, summary)
        outcome = {k: summary[k] for k in ("tp", "fp", "fn", "f1")}
        print(json.dumps({"episodes": len(summary["episodes"]), **outcome}), flush=True)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    sys.stdout.flush()
    return 0
