"""The ``echodrive`` command line.

Each package owns its commands: a ``cli`` module with ``register(subparsers)``
that adds its subcommands and sets ``func`` on them. Benchmarks live beside the
code they measure as ``bench`` modules with ``add_arguments(parser)`` and
``run(args) -> int``. Command modules import only argparse at the top, so
``echodrive run`` on the car never pulls in torch or pygame.

Any :class:`~echodrive.errors.EchodriveError` becomes ``echodrive: error: ...``
on stderr and exit code 2, without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from echodrive import __version__
from echodrive.errors import EchodriveError

COMMAND_MODULES = (
    "echodrive.sim.cli",
    "echodrive.train.cli",
    "echodrive.train.export_cli",
    "echodrive.deploy.cli",
    "echodrive.firmware_bridge.cli",
    "echodrive.hil",
)
BENCH_MODULES = {
    "sim": "echodrive.sim.bench",
    "paper": "echodrive.train.bench",
    "runtime": "echodrive.deploy.bench",
    "protocol": "echodrive.firmware_bridge.bench",
}


def _optional_module(name: str):
    """Import a command module; None only if that module itself does not exist yet."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name == name:
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="echodrive",
        description="Train, export and run ultrasonic obstacle-avoidance policies.",
    )
    parser.add_argument("--version", action="version", version=f"echodrive {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        module = _optional_module(name)
        if module is not None:
            module.register(subparsers)

    bench = subparsers.add_parser("bench", help="benchmarks that print JSON")
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCH")
    for bench_name, module_name in BENCH_MODULES.items():
        module = _optional_module(module_name)
        if module is None:
            continue
        sub = bench_sub.add_parser(bench_name, help=(module.__doc__ or "").strip().splitlines()[0])
        module.add_arguments(sub)
        sub.set_defaults(func=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    import logging

    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except EchodriveError as exc:
        print(f"echodrive: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("echodrive: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
