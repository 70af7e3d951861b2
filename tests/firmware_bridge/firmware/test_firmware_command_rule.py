"""The firmware's command rule (src/device.c on a fake board, compiled for the
host) against the command_rule vectors that the emulator's rule passes too."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from fil_helpers import FIRMWARE_DIR, REPO

SRC = FIRMWARE_DIR / "src"
HOST_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-O2"]
SCENARIOS = json.loads((REPO / "firmware_bridge/codec/test_vectors.json").read_text())[
    "command_rule"
]["scenarios"]


@pytest.fixture(scope="module")
def driver(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """test/command_rule.c with device.c and codec.c, built with the system gcc."""
    if shutil.which("gcc") is None:
        pytest.skip("gcc not found: apt-get install gcc")
    out = tmp_path_factory.mktemp("command_rule") / "command_rule"
    sources = [FIRMWARE_DIR / "test" / "command_rule.c", SRC / "device.c", SRC / "codec.c"]
    subprocess.run(
        ["gcc", *HOST_FLAGS, f"-I{SRC}", *map(str, sources), "-o", str(out)],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    return out


def _line(step: dict) -> str:
    if "sweep_sent" in step:
        return f"sweep {step['sweep_sent']}"
    c = step["command"]
    return (
        f"command {c['action']} {c['seq']} {c['answers_seq']} "
        f"{c['left_permille']} {c['right_permille']}"
    )


def _expected(step: dict) -> str:
    if "sweep_sent" in step:
        return f"sent {step['sweep_sent']}"
    return "apply" if step["verdict"] == "apply" else "ignored"


@pytest.mark.parametrize("scenario", SCENARIOS, ids=lambda s: s["name"])
def test_the_firmware_applies_and_ignores_as_the_command_rule_vectors_say(driver, scenario):
    """The firmware counts every ignored command as one (commands_ignored), so
    disarmed, stale and repeat all read as ignored here."""
    steps = scenario["steps"]
    done = subprocess.run(
        [str(driver)], input="\n".join(map(_line, steps)) + "\n", capture_output=True,
        text=True, check=True, timeout=60,
    )  # fmt: skip
    assert done.stdout.splitlines() == [_expected(s) for s in steps]
