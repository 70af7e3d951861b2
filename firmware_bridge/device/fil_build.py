"""Build the firmware and its simavr harness on demand, into a cache folder.

``make`` runs in ``firmware_bridge/firmware/`` with its outputs redirected
(``BUILD=``, ``HOST_BUILD=``) to a folder named after a digest of the
sources, under ``$XDG_CACHE_HOME/echodrive/firmware`` (``~/.cache`` by
default) unless a folder is given: a second run reuses the build, an edited
source gets a fresh one. A lock file keeps two processes from building the
same folder at once. Missing tools raise :class:`ToolchainError` naming the
Debian packages to install.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

from echodrive.errors import EchodriveError

__all__ = [
    "APT_AVR",
    "APT_SIMAVR",
    "FIRMWARE_DIR",
    "FilBuild",
    "ToolchainError",
    "build",
    "source_digest",
]

#: The C sources, the Makefile and the Arduino sketch.
FIRMWARE_DIR = Path(__file__).resolve().parents[1] / "firmware"
APT_AVR = "gcc-avr avr-libc make"  # what builds the firmware
APT_SIMAVR = "simavr libsimavr-dev libelf-dev pkg-config gcc"  # what builds the harness
MAKE_TIMEOUT_S = 300.0  # [s] a cold build takes a few seconds; a loaded machine more
_SOURCE_GLOBS = ("Makefile", "src/*.[ch]", "fil/*.[ch]", "test/*.c")


class ToolchainError(EchodriveError):
    """The AVR toolchain or simavr is missing, or the firmware does not build."""


@dataclass(frozen=True)
class FilBuild:
    """What a build made: the firmware ELF and, if asked for, the harness binary."""

    folder: Path
    elf: Path
    harness: Path | None


def source_digest(firmware_dir: Path = FIRMWARE_DIR) -> str:
    """A short digest of every source file: the cache folder's name."""
    h = hashlib.sha256()
    for pattern in _SOURCE_GLOBS:
        for path in sorted(firmware_dir.glob(pattern)):
            h.update(path.relative_to(firmware_dir).as_posix().encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def default_cache() -> Path:
    """``$XDG_CACHE_HOME/echodrive/firmware``, ``~/.cache/echodrive/firmware`` by default."""
    root = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(root) / "echodrive" / "firmware"


def check_toolchain(harness: bool) -> None:
    """ToolchainError naming the apt packages if avr-gcc (and for the harness, simavr) is missing."""
    missing = [tool for tool in ("avr-gcc", "make") if shutil.which(tool) is None]
    if missing:
        raise ToolchainError(
            f"building the firmware needs {', '.join(missing)}: sudo apt-get install {APT_AVR}"
        )
    if not harness:
        return
    simavr = shutil.which("pkg-config") is not None and (
        subprocess.run(["pkg-config", "--exists", "simavr"], check=False).returncode == 0
    )
    if not simavr or shutil.which("gcc") is None:
        raise ToolchainError(
            "the firmware-in-the-loop harness needs libsimavr (pkg-config simavr) and gcc: "
            f"sudo apt-get install {APT_SIMAVR}"
        )


def _make(firmware_dir: Path, *args: str) -> None:
    try:
        done = subprocess.run(
            ["make", "-C", str(firmware_dir), *args],
            capture_output=True,
            text=True,
            timeout=MAKE_TIMEOUT_S,
            check=False,
        )
    except subprocess.TimeoutExpired as exc:
        raise ToolchainError(f"make {' '.join(args)} took over {MAKE_TIMEOUT_S:.0f} s") from exc
    if done.returncode:
        tail = (done.stderr or done.stdout).strip()[-1500:]
        raise ToolchainError(f"make {' '.join(args)} in {firmware_dir} failed:\n{tail}")


def build(
    folder: Path | None = None,
    *,
    harness: bool = True,
    stall_test: bool = False,
    firmware_dir: Path = FIRMWARE_DIR,
) -> FilBuild:
    """Build (or reuse) the firmware ELF and the harness; returns their paths.

    Args:
        folder: Where to build; default a digest-named folder in the cache.
        harness: Also build ``fil_harness`` (needs simavr).
        stall_test: The test build with the deliberate stall trigger
            (``make STALL_TEST=1``), in its own subfolder.
        firmware_dir: The firmware sources (``firmware_bridge/firmware``).
    """
    if not (firmware_dir / "Makefile").is_file():
        raise ToolchainError(
            f"{firmware_dir}: no firmware sources in this install; "
            "use a source checkout of echodrive (pip install -e .)"
        )
    check_toolchain(harness)
    folder = folder or default_cache() / source_digest(firmware_dir)
    folder.mkdir(parents=True, exist_ok=True)
    elf_dir = folder / ("avr-stall" if stall_test else "avr")
    host_dir = folder / "host"
    with open(folder / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        _make(firmware_dir, f"BUILD={elf_dir}", *(["STALL_TEST=1"] if stall_test else []))
        if harness:
            _make(firmware_dir, "fil", f"HOST_BUILD={host_dir}")
    return FilBuild(
        folder=folder,
        elf=elf_dir / "echodrive.elf",
        harness=host_dir / "fil_harness" if harness else None,
    )
