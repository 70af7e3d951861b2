"""The firmware device through the real CLI: clear errors without the toolchain or
with emulator-only options, and ``echodrive bench firmware`` on a tiny budget."""

from __future__ import annotations

import json

import pytest
from fil_helpers import require

from echodrive.testing.cli import run_cli


def test_a_missing_toolchain_names_the_apt_packages_and_exits_2(tmp_path) -> None:
    (tmp_path / "bin").mkdir()  # a PATH with neither avr-gcc nor make on it
    done = run_cli("emulate", "--device", "firmware", "--build-dir", tmp_path / "build",
                   env={"PATH": str(tmp_path / "bin")}, timeout=120)  # fmt: skip
    assert done.returncode == 2, done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert "sudo apt-get install gcc-avr avr-libc make" in line and "Traceback" not in line


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--faults", "drop=0.01"), "fault injection is an emulator feature"),
        (("--link-kind", "can"), "it speaks serial"),
        (("--mode", "realtime", "--steps", "10"), "--steps 10"),
    ],
)
def test_emulator_only_options_are_refused_for_the_firmware(args, needle) -> None:
    done = run_cli("emulate", "--device", "firmware", *args, timeout=120)
    assert done.returncode == 2 and needle in done.stderr and "Traceback" not in done.stderr


def test_bench_firmware_reports_size_and_loop_speed_as_json(tmp_path) -> None:
    require()
    done = run_cli("bench", "firmware", "--steps", "30", "--avr-periods", "5", "--json",
                   "--build-dir", tmp_path, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    r = json.loads(done.stdout.strip().splitlines()[-1])
    assert 0 < r["flash_bytes"] <= r["flash_goal_bytes"] == 8192
    assert 0 < r["ram_bytes"] <= r["ram_goal_bytes"] == 1024
    assert r["fil_steps"] == r["fil_sensor_frames_heard"] == 30 and r["fil_lost_exchanges"] == 0
    assert r["fil_device_armed"] is True
    assert r["fil_steps_per_s"] > 0 and r["fil_sim_to_wall"] > 0 and r["avr_only_sim_to_wall"] > 0
