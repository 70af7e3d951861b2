"""The ``echodrive`` command line.

Each package owns its commands: a ``cli`` module with ``register(subparsers)``
that adds its subcommands and sets ``func`` on them. Benchmarks live beside the
code they measure as ``bench`` modules with ``add_arguments(parser)`` and
``run(args) -> int``. Command modules import only argparse at the top, so
``echodrive run`` on the car never pulls in torch or pygame.

The car's bare install (``pip install echodrive``) has no simulator or
training stack. Every command still lists and explains itself there; one that
needs an extra says which (``[needs echodrive[sim]]`` in the listing, an
epilog in its ``--help``) and refuses to start without it, before it writes
anything. ``--version`` prints the version and which extras this install can
use, read from the package's own metadata without importing any of them.

Any :class:`~echodrive.errors.EchodriveError` becomes ``echodrive: error: ...``
on stderr and exit code 2, without a traceback; so does a missing module that
one of the extras provides.
"""

from __future__ import annotations

import argparse
import difflib
import functools
import importlib
import importlib.metadata
import importlib.util
import re
import sys
from collections.abc import Sequence

from echodrive import __version__
from echodrive.errors import EchodriveError

#: Which module registers each command. Only the module of the command being
#: run is imported, so ``echodrive run`` on the car loads no simulator code.
COMMANDS = {
    "sim": "echodrive.sim.cli",
    "train": "echodrive.train.cli",
    "evaluate": "echodrive.train.cli",
    "export": "echodrive.train.export_cli",
    "run": "echodrive.deploy.cli",
    "telemetry": "echodrive.deploy.cli",
    "emulate": "echodrive.firmware_bridge.device.cli",
    "hil": "echodrive.hil.cli",
    "quickstart": "echodrive.hil.cli",
    "sweep": "echodrive.train.sweep.cli",
}
BENCH_MODULES = {
    "sim": "echodrive.sim.bench",
    "paper": "echodrive.train.bench",
    "runtime": "echodrive.deploy.bench",
    "protocol": "echodrive.firmware_bridge.bench",
    "firmware": "echodrive.firmware_bridge.device.fil_bench",
    "sweep": "echodrive.train.sweep.bench",
    "dashboard": "echodrive.deploy.dashboard.bench",
}
#: The extra each command needs beyond the bare install (absent: none). The
#: emulator, ``hil`` and ``evaluate`` step the simulated world; ``export`` reads
#: torch checkpoints. ``bench runtime`` checks its own needs (they depend on
#: its options).
NEEDS_EXTRA = {
    "sim": "sim",
    "train": "train",
    "evaluate": "sim",
    "export": "train",
    "emulate": "sim",
    "hil": "sim",
    "quickstart": "train",
    "sweep": "sweep",
}
BENCH_NEEDS_EXTRA = {"sim": "sim", "paper": "train", "sweep": "sweep", "dashboard": "sim"}
#: Import names of the extras' distributions where they differ from the name.
IMPORT_NAMES = {"pytest-timeout": "pytest_timeout", "mcap-ros2-support": "mcap_ros2"}
DIST_NAME = "echodrive"

_REQUIREMENT = re.compile(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(?:\[([^\]]*)\])?")
_EXTRA_MARKER = re.compile(r"""extra\s*==\s*["']([^"']+)["']""")


# -- extras: what this install can do ---------------------------------------------------


@functools.cache
def extras_requirements() -> dict[str, tuple[str, ...]] | None:
    """Each extra of the installed package -> every distribution it needs (nested extras
    resolved); None when echodrive runs from a source tree without package metadata."""
    try:
        lines = importlib.metadata.requires(DIST_NAME) or []
    except importlib.metadata.PackageNotFoundError:
        return None
    direct: dict[str, list[tuple[str, list[str]]]] = {}
    for line in lines:
        spec, _, marker = line.partition(";")
        extra = _EXTRA_MARKER.search(marker)
        match = _REQUIREMENT.match(spec)
        if extra is None or match is None:
            continue  # a base requirement: the bare install has it
        inner = [e.strip() for e in (match.group(2) or "").split(",") if e.strip()]
        direct.setdefault(extra.group(1), []).append((match.group(1), inner))

    def resolve(extra: str, seen: frozenset[str]) -> list[str]:
        names: list[str] = []
        for name, inner in direct.get(extra, []):
            if name.lower() == DIST_NAME:
                for sub in inner:
                    if sub not in seen:
                        names += resolve(sub, seen | {sub})
            else:
                names.append(name)
        return list(dict.fromkeys(names))

    return {extra: tuple(resolve(extra, frozenset({extra}))) for extra in direct}


def _importable(distribution: str) -> bool:
    """True if the distribution's top-level module can be found (it is not imported)."""
    module = IMPORT_NAMES.get(distribution, distribution.lower().replace("-", "_"))
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def missing_for_extra(extra: str) -> list[str]:
    """The distributions of ``extra`` that this install lacks ([] if unknown)."""
    requirements = extras_requirements() or {}
    return [d for d in requirements.get(extra, ()) if not _importable(d)]


def extra_providing(module: str | None) -> str | None:
    """The smallest extra that installs ``module`` (a missing import), or None."""
    if not module:
        return None
    top = module.split(".")[0]
    candidates = [
        (len(dists), extra)
        for extra, dists in (extras_requirements() or {}).items()
        if any(IMPORT_NAMES.get(d, d.lower().replace("-", "_")) == top for d in dists)
    ]
    return min(candidates)[1] if candidates else None


def install_hint(extra: str) -> str:
    return f"pip install 'echodrive[{extra}]'"


def version_text() -> str:
    """``--version``: the version, the Python, and each extra with what it lacks."""
    lines = [f"echodrive {__version__} (Python {sys.version.split()[0]})"]
    requirements = extras_requirements()
    if requirements is None:
        lines.append("extras: unknown (echodrive runs from a source tree, not an install)")
        return "\n".join(lines)
    usable = [e for e in requirements if not missing_for_extra(e)]
    lines.append(f"extras this install can use: {', '.join(usable) or 'none (the bare install)'}")
    for extra in requirements:
        missing = missing_for_extra(extra)
        if missing:
            more = f" +{len(missing) - 3} more" if len(missing) > 3 else ""
            lines.append(
                f"  {extra:<6} {install_hint(extra):<30} (lacks {', '.join(missing[:3])}{more})"
            )
    if not usable:
        lines.append("the bare install runs `echodrive run`, `telemetry`, `bench runtime` with")
        lines.append("--model/--table/--no-loop, and `bench protocol`")
    return "\n".join(lines)


class _VersionAction(argparse.Action):
    """``--version``: computed when asked for, so other commands never read metadata."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, **kwargs) -> None:
        kwargs.pop("default", None)
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(version_text())
        parser.exit()


# -- the parser -------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser that knows its option names and marks itself as the one chosen.

    After parsing, ``args._echodrive_parser`` is the deepest (sub)parser of the
    command line, so a leftover argument is reported with that command's usage.
    """

    def __init__(self, *args, **kwargs) -> None:
        self.option_names: list[str] = []
        super().__init__(*args, **kwargs)
        self.set_defaults(_echodrive_parser=self)

    def add_argument(self, *names, **kwargs):
        self.option_names += [n for n in names if isinstance(n, str) and n.startswith("-")]
        return super().add_argument(*names, **kwargs)


class _Commands:
    """The subparsers action as command modules see it: notes each command's extra."""

    def __init__(self, action, needs: dict[str, str], check_missing: bool) -> None:
        self._action = action
        self._needs = needs
        self._check_missing = check_missing

    def add_parser(self, name: str, **kwargs):
        extra = self._needs.get(name)
        missing = missing_for_extra(extra) if extra and self._check_missing else []
        if missing:
            kwargs["help"] = f"{kwargs.get('help') or ''} [needs echodrive[{extra}]]".strip()
            note = (
                f"This command needs the '{extra}' extra, which this install lacks "
                f"({', '.join(missing)}): {install_hint(extra)}"
            )
            kwargs["epilog"] = f"{kwargs['epilog']}\n\n{note}" if kwargs.get("epilog") else note
        return self._action.add_parser(name, **kwargs)

    def __getattr__(self, name: str):
        return getattr(self._action, name)


def _optional_module(name: str):
    """Import a command module; None only if it (or its package) does not exist yet."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name and (name == exc.name or name.startswith(exc.name + ".")):
            return None
        raise


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``command`` given, only that command's module is imported."""
    parser = _Parser(
        prog="echodrive",
        description="Train, export and run ultrasonic obstacle-avoidance policies.",
        epilog="`echodrive COMMAND --help` explains each command. `echodrive --version` "
        "lists the extras this install can use; a command marked [needs echodrive[X]] "
        "runs after pip install 'echodrive[X]'.",
    )
    parser.add_argument("--version", action=_VersionAction, help="version and installed extras")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    action = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    known = command in COMMANDS
    wanted = [COMMANDS[command]] if known else list(dict.fromkeys(COMMANDS.values()))
    # The extras are looked up for the listing and for a command that needs one,
    # never for `echodrive run` (a few milliseconds the car does not spend).
    commands = _Commands(action, NEEDS_EXTRA, check_missing=not known or command in NEEDS_EXTRA)
    for name in wanted:
        module = _optional_module(name)
        if module is not None:
            module.register(commands)
    if not known:
        _add_bench(action)
    return parser


def _add_bench(subparsers) -> None:
    bench = subparsers.add_parser(
        "bench",
        help="benchmarks that print JSON",
        description="Benchmarks that measure speed, size or learning and print one JSON "
        "object (--json); figures are medians or ratios, measured on this machine.",
    )
    bench_sub = _Commands(
        bench.add_subparsers(dest="bench", metavar="BENCH"), BENCH_NEEDS_EXTRA, True
    )
    for bench_name, module_name in BENCH_MODULES.items():
        module = _optional_module(module_name)
        if module is None:
            continue
        doc = (module.__doc__ or "").strip().splitlines()[0]
        sub = bench_sub.add_parser(bench_name, help=doc, description=doc)
        module.add_arguments(sub)
        sub.set_defaults(func=module.run)


def _command_of(argv: Sequence[str]) -> str | None:
    for arg in argv:
        if not arg.startswith("-"):
            return arg
    return None


def _unrecognized(parser: argparse.ArgumentParser, extras: list[str]) -> str:
    """The error for leftover arguments, with the closest option names as a hint."""
    message = f"unrecognized arguments: {' '.join(extras)}"
    names = getattr(parser, "option_names", [])
    for extra in extras:
        if extra.startswith("--"):
            close = difflib.get_close_matches(extra.split("=")[0], names, n=2, cutoff=0.6)
            if close:
                message += f" (did you mean {' or '.join(close)}?)"
    return message


def _check_extra(args: argparse.Namespace) -> None:
    """Refuse, before anything is written, a command whose extra is not installed."""
    if args.command == "bench":
        label, extra = f"bench {args.bench}", BENCH_NEEDS_EXTRA.get(args.bench or "")
    else:
        label, extra = args.command, NEEDS_EXTRA.get(args.command)
    missing = missing_for_extra(extra) if extra else []
    if missing:
        raise EchodriveError(
            f"`echodrive {label}` needs the '{extra}' extra ({', '.join(missing)} "
            f"not installed): {install_hint(extra)}"
        )


#: Exit code after the reader of our output went away: what a shell reports for
#: a program killed by SIGPIPE (128 + 13), as ``cat big | head -1`` gives for cat.
EXIT_CLOSED_PIPE = 141


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; a closed standard output (``| head -1``) ends it quietly."""
    try:
        try:
            return _main(argv)
        finally:  # (also after --help's SystemExit) not at interpreter exit, where it can't be caught
            sys.stdout.flush()
    except BrokenPipeError:
        _silence_stdout()
        return EXIT_CLOSED_PIPE


def _silence_stdout() -> None:
    """Point standard output at /dev/null, so the interpreter's last flush cannot fail."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # no stdout at all, or not a file descriptor (a test's capture)
        pass


def _main(argv: Sequence[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_command_of(argv))
    args, extras = parser.parse_known_args(argv)
    chosen = getattr(args, "_echodrive_parser", parser)
    if extras:
        chosen.error(_unrecognized(chosen, extras))
    if getattr(args, "func", None) is None:
        chosen.print_help()
        return 2
    import logging

    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        _check_extra(args)
        return int(args.func(args) or 0)
    except EchodriveError as exc:
        print(f"echodrive: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        extra = extra_providing(exc.name)
        if extra is None:
            raise
        print(
            f"echodrive: error: this needs {exc.name}, part of the '{extra}' extra: "
            f"{install_hint(extra)}",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        print("echodrive: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
