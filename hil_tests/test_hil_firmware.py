"""The real firmware in the loop: simavr runs it, the simulator is its world, and
``echodrive run`` drives it over a pty, each a process of its own.

Skipped, naming the apt packages, where avr-gcc or libsimavr are missing (CI
installs them). The firmware is built once per session into the cache folder
of ``firmware_bridge/device/fil_build.py``.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from echodrive.firmware_bridge.device.announce import link_url
from echodrive.firmware_bridge.device.config import Device
from echodrive.firmware_bridge.device.fil_build import ToolchainError, build
from echodrive.firmware_bridge.device.process import (
    STARTUP_TIMEOUT_S,
    read_announcement,
    stop_process,
)
from echodrive.hil.run import HilSpec, run_hil
from echodrive.layout import Motion

SEED = 10_019
STEPS = 300
WATCHDOG_S = 0.250  # [s] the firmware's motor watchdog (docs/protocol.md)
LOOP_TICK_S = 0.001  # [s] the firmware's main loop looks at least once per 1 ms tick
DRIVEN_CYCLES = 50  # control cycles the runtime drives before it is killed


@pytest.fixture(scope="session")
def firmware_built(real_link):
    if real_link is not None:
        pytest.skip("runs the firmware on simavr, not on a real device")
    try:
        return build()
    except ToolchainError as exc:
        pytest.skip(str(exc))


def _wait_for_cycles(telemetry, cycles: int, *procs, deadline_s: float = 120.0) -> None:
    """Until the runtime's telemetry holds ``cycles`` control cycles (both processes alive)."""
    deadline = time.monotonic() + deadline_s
    while time.monotonic() < deadline:
        assert all(p.poll() is None for p in procs), "a process ended on its own"
        if telemetry.exists() and telemetry.read_text().count('"type":"cycle"') >= cycles:
            return
        time.sleep(0.05)
    pytest.fail(f"{telemetry}: fewer than {cycles} cycles within {deadline_s:.0f} s")


def _cycles(folder) -> list[tuple[int, tuple[int, ...], int, int]]:
    """(seq, ranges_mm, action, motion) of every cycle the runtime's telemetry recorded."""
    records = (json.loads(line) for line in (folder / "telemetry.jsonl").open())
    return [
        (r["seq"], tuple(r["ranges_mm"]), r["action"], r.get("motion", r["action"]))
        for r in records
        if r["type"] == "cycle"
    ]


def test_firmware_lockstep_gives_the_emulators_episodes_exactly(
    firmware_built, forward_onnx_model, tmp_path
):
    """Same model, seed and steps: the firmware on simavr and the Python emulator
    produce the same sweeps, the same actions and the same episodes, exactly. The
    model drives on into whatever is ahead, so episodes end within the run."""
    onnx_model = forward_onnx_model
    runs = {}
    for device in (Device.FIRMWARE, Device.EMULATOR):
        out = tmp_path / device.value
        s = run_hil(HilSpec(model=onnx_model, device=device, seed=SEED, steps=STEPS), out)
        f = s["frames"]
        trips = json.loads((out / "runtime_summary.json").read_text())["watchdog_trips"]
        assert (s["watchdog_trips_host"], s["watchdog_trips_device"]) == (0, 0), (device, trips)
        assert s["steps"] == STEPS
        assert f["sensor_sent_by_device"] == f["sensor_received_by_host"] == STEPS, device
        assert f["lost_exchanges"] == 0 and f["sensor_lost"] == 0, device
        assert f["sensor_corrupt_detected"] == 0 and f["commands_bad_at_device"] == 0, device
        # The answers, the STOP that arms the device and the exit STOP.
        assert f["commands_received_by_device"] == STEPS + 2, device
        emu = json.loads((out / "emulator_summary.json").read_text())
        runs[device] = (emu["episodes"], _cycles(out))
    (fw_episodes, fw_cycles), (emu_episodes, emu_cycles) = runs.values()
    assert len(fw_cycles) == STEPS and fw_cycles == emu_cycles  # sweep for sweep, action for action
    assert fw_episodes == emu_episodes and len(fw_episodes) >= 2
    assert {e["outcome"] for e in fw_episodes} & {"FP", "FN"}  # crashes, ended the same way


def test_firmware_with_the_recovery_manoeuvres_gives_the_emulators_episodes_exactly(
    firmware_built, onnx_model, tmp_path
):
    """The trained model behind its shield, with the runtime's recovery on: the
    manoeuvres' wire codes (spins, reverses) drive the firmware's motors as the
    emulator's drive model moves its car, sweep for sweep. The recovery settles
    at rest before any change of wheel direction, so the firmware's reversal dead
    time never acts within a control period."""
    runs = {}
    for device in (Device.FIRMWARE, Device.EMULATOR):
        out = tmp_path / device.value
        spec = HilSpec(model=onnx_model, device=device, seed=10_000, episodes=2, recovery=True)
        s = run_hil(spec, out)
        f = s["frames"]
        # The device ends the link after its episodes: at most that one trip, link down.
        trips = json.loads((out / "runtime_summary.json").read_text())["watchdog_trips"]
        assert all(t["link_down"] and t["stopped_s"] is None for t in trips), (device, trips)
        assert len(trips) <= 1 and s["watchdog_trips_device"] == 0, device
        assert f["lost_exchanges"] == 0 and f["sensor_lost"] == 0, device
        assert f["commands_bad_at_device"] == 0, device
        emu = json.loads((out / "emulator_summary.json").read_text())
        runs[device] = (emu["episodes"], _cycles(out), s["recovery"])
    (fw_episodes, fw_cycles, fw_rec), (emu_episodes, emu_cycles, emu_rec) = runs.values()
    manoeuvres = {c[3] for c in fw_cycles} & {Motion.SPIN_LEFT, Motion.SPIN_RIGHT, Motion.REVERSE}
    assert fw_rec["started"] > 0 and manoeuvres, "the recovery never drove"
    assert fw_cycles == emu_cycles  # sweep for sweep, motion for motion
    assert fw_episodes == emu_episodes and len(fw_episodes) == 2
    assert fw_rec == emu_rec


def test_sigkill_of_the_runtime_firmware_watchdog_stops_the_motors(
    firmware_built, onnx_model, tmp_path
):
    summary = tmp_path / "firmware.json"
    emu = subprocess.Popen(
        [sys.executable, "-m", "echodrive", "emulate", "--device", "firmware", "--seed", "3",
         "--steps", "2000", "--build-dir", str(firmware_built.folder), "--summary", str(summary)],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    run = None
    try:
        url = link_url(read_announcement(emu, STARTUP_TIMEOUT_S))
        telemetry = tmp_path / "telemetry.jsonl"
        run = subprocess.Popen(
            [sys.executable, "-m", "echodrive", "run", "--model", str(onnx_model), "--link", url,
             "--telemetry", str(telemetry)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        _wait_for_cycles(telemetry, DRIVEN_CYCLES, run, emu)
        run.send_signal(signal.SIGKILL)
        run.wait(timeout=10)
        assert emu.wait(timeout=60) == 0  # the rest of its steps, host gone: it exits by itself
    finally:
        stop_process(run)
        stop_process(emu)
        emu.stdout.close()
    s = json.loads(summary.read_text())
    assert s["frames"]["commands_received"] >= DRIVEN_CYCLES  # it really was driving
    (trip,) = s["watchdog"]["trips"]
    # Simulated time: the motors stop 250 ms after the last command arrived, at
    # the loop pass that sees it (one 1 ms tick at most). On the pins that is
    # exact; when the last command was a STOP the pins show nothing and the
    # trip's status frame times it, up to one sensor frame (2.7 ms) late.
    slack = 0.0002 if trip["seen_on"] == "pins" else 0.003
    assert WATCHDOG_S <= trip["latency_s"] <= WATCHDOG_S + LOOP_TICK_S + slack, trip
    assert s["watchdog"]["state"] == "TRIPPED" and s["frames"]["world_steps"] == 2000
