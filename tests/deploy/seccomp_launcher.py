"""Run a command inside a unit's system-call and socket filters, as systemd would load them.

    /usr/bin/python3 seccomp_launcher.py UNIT_FILE -- COMMAND ...

Reads ``SystemCallFilter=``, ``SystemCallErrorNumber=`` and
``RestrictAddressFamilies=`` from the unit file, resolves the ``@groups``
with ``systemd-analyze syscall-filter`` (the lists of the systemd installed
here), loads the filter with libseccomp (Debian's python3-seccomp, hence the
system Python) and execs COMMAND under it. As systemd does, ``@default`` is
always allowed, ``~`` lines take calls away, and any other call fails with
the error number. A socket of a family not in the list fails too (systemd
says EAFNOSUPPORT, this says the error number: either way it fails).
"""

from __future__ import annotations

import contextlib
import errno
import os
import socket
import subprocess
import sys
from functools import cache

import seccomp


def unit_values(path: str, key: str) -> list[str]:
    with open(path, encoding="utf-8") as fh:
        return [
            line.split("=", 1)[1].strip()
            for line in fh
            if line.startswith(f"{key}=") and not line.startswith("#")
        ]


@cache
def expand(name: str) -> frozenset[str]:
    """A system call, or every call of an ``@group`` (nested groups resolved)."""
    if not name.startswith("@"):
        return frozenset({name})
    out = subprocess.run(
        ["systemd-analyze", "syscall-filter", name], capture_output=True, text=True, check=True
    ).stdout
    calls: set[str] = set()
    for line in out.splitlines()[1:]:
        word = line.strip()
        if word and not word.startswith("#"):
            calls |= expand(word)
    return frozenset(calls)


def build_filter(unit: str) -> seccomp.SyscallFilter:
    allowed: set[str] = set(expand("@default"))
    denied: set[str] = set()
    for value in unit_values(unit, "SystemCallFilter"):
        names = value.removeprefix("~").split()
        target = denied if value.startswith("~") else allowed
        for name in names:
            target |= expand(name)
    (number,) = unit_values(unit, "SystemCallErrorNumber") or ["EPERM"]
    families = [
        getattr(socket, f) for v in unit_values(unit, "RestrictAddressFamilies") for f in v.split()
    ]
    rules = seccomp.SyscallFilter(defaction=seccomp.ERRNO(getattr(errno, number)))
    for name in sorted(allowed - denied):
        if name == "socket" and families:
            continue
        with contextlib.suppress(RuntimeError, ValueError, OSError):  # not on this architecture
            rules.add_rule(seccomp.ALLOW, name)
    for family in families:
        rules.add_rule(seccomp.ALLOW, "socket", seccomp.Arg(0, seccomp.EQ, family))
    return rules


def main(argv: list[str]) -> None:
    unit, sep, *command = argv
    if sep != "--" or not command:
        sys.exit("usage: seccomp_launcher.py UNIT_FILE -- COMMAND ...")
    build_filter(unit).load()
    os.execvp(command[0], command)


if __name__ == "__main__":
    main(sys.argv[1:])
