"""The loop without faults agrees with pure simulation, over serial and over CAN (slcan)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from echodrive.firmware_bridge.wire import LinkKind
from echodrive.hil.run import HilSpec, run_hil
from echodrive.testing.cli import run_cli
from echodrive.testing.replay import replay_back_to_back

SEEDS = (10_000, 10_001, 10_002)


def _evaluate(model, seeds, recovery: str) -> dict:
    res = run_cli(
        "evaluate", model, "--seeds", f"{seeds[0]}-{seeds[-1]}", "--recovery", recovery, "--json"
    )
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout)


@pytest.mark.parametrize(
    ("link_kind", "model_fixture", "recovery"),
    [
        (LinkKind.SERIAL, "onnx_model", "off"),
        (LinkKind.CAN_SLCAN, "table_model", "off"),
        (LinkKind.SERIAL, "table_model", "on"),
        (LinkKind.CAN_SLCAN, "onnx_model", "on"),
    ],
)
def test_no_faults_loses_nothing_and_matches_the_simulator(
    link_kind, model_fixture, recovery, request, tmp_path, needs_emulator
):
    """Episode for episode what the simulator gives: ``evaluate`` without the recovery;
    with it, the episodes replayed back to back (the recovery carries over between them
    on the device, as a car has no episodes)."""
    model = request.getfixturevalue(model_fixture)
    s = run_hil(
        # A patient device (250 ms per exchange): no exchange may be lost to a busy CPU here.
        HilSpec(
            model=model,
            link_kind=link_kind,
            seed=SEEDS[0],
            episodes=len(SEEDS),
            reply_timeout_ms=250,
            recovery=recovery == "on",
        ),
        tmp_path,
    )
    f = s["frames"]
    assert f["sensor_lost"] == 0 and f["sensor_corrupt_detected"] == 0
    assert f["commands_bad_at_device"] == 0
    # Every frame the device sent reached the host; at most the last is still in flight.
    assert 0 <= f["sensor_sent_by_device"] - f["sensor_received_by_host"] <= 1
    assert s["watchdog_trips_device"] == 0
    # The device exits after its episodes; the runtime's only trip may be that final loss.
    run = json.loads((tmp_path / "runtime_summary.json").read_text())
    assert all(t["link_down"] and t["stopped_s"] is None for t in run["watchdog_trips"])
    assert len(run["watchdog_trips"]) <= 1

    emu = json.loads((tmp_path / "emulator_summary.json").read_text())["episodes"]
    assert [e["seed"] for e in emu] == list(SEEDS)
    if recovery == "off":
        ev = _evaluate(model, SEEDS, "off")
        want = ev["episodes"]
        assert (s["tp"], s["fp"], s["fn"]) == (ev["tp"], ev["fp"], ev["fn"])
        assert s["f1"] == pytest.approx(ev["f1"], abs=0.01)
        assert s["recovery"] is None
    else:
        want = replay_back_to_back(model, "urban", list(SEEDS))
        assert s["recovery"]["started"] > 0  # the manoeuvres did drive
    assert [e["outcome"] for e in emu] == [e["outcome"] for e in want]
    assert [e["steps"] for e in emu] == [e["steps"] for e in want]


@pytest.mark.parametrize(
    ("link_kind", "model_fixture"),
    [(LinkKind.SERIAL, "onnx_model"), (LinkKind.CAN_SLCAN, "table_model")],
)
def test_fault_free_steps_lose_no_exchange_and_trip_no_watchdog(
    link_kind, model_fixture, request, tmp_path, needs_emulator
):
    """A run of N steps: N sweeps sent and received, none lost, no watchdog trip
    on either side; the device obeys the runtime's exit STOP and sends no sweep
    after the last step (nobody would answer it)."""
    steps = 400
    s = run_hil(
        HilSpec(model=request.getfixturevalue(model_fixture), link_kind=link_kind, steps=steps),
        tmp_path,
    )
    f = s["frames"]
    assert f["sensor_sent_by_device"] == f["sensor_received_by_host"] == steps
    assert (f["lost_exchanges"], f["sensor_lost"], f["sensor_corrupt_detected"]) == (0, 0, 0)
    assert (s["watchdog_trips_host"], s["watchdog_trips_device"]) == (0, 0)
    emu = json.loads((tmp_path / "emulator_summary.json").read_text())["frames"]
    # The answers, the STOP that arms the device and the exit STOP.
    assert emu["commands_received"] == emu["commands_applied"] == steps + 2
    assert (emu["world_steps"], emu["stale_commands"]) == (steps, 0)


def test_hil_cli_prints_summary_json(onnx_model, tmp_path, needs_emulator):
    res = run_cli(
        "hil",
        "--model",
        onnx_model,
        "--link-kind",
        "serial",
        "--steps",
        300,
        "--json",
        "--out",
        tmp_path,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    s = json.loads(res.stdout.strip().splitlines()[-1])
    assert s["steps"] == 300
    for key in (
        "crashes",
        "f1",
        "frames",
        "watchdog_trips_host",
        "latency_us_p50",
        "latency_us_p99",
    ):
        assert key in s


def test_hil_cli_prints_a_table_without_json(onnx_model, tmp_path, needs_emulator):
    res = run_cli("hil", "--model", onnx_model, "--steps", 50, "--out", tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = res.stdout.strip().splitlines()
    assert lines[0] == "HIL, emulator over serial (lockstep):"
    assert any(line.split() == ["sensor", "frames", "sent/received", "50/50"] for line in lines)
    assert not any(line.lstrip().startswith("{") for line in lines)  # no JSON without --json


def test_hil_cli_bad_model_exits_2(tmp_path):
    res = run_cli("hil", "--model", tmp_path / "missing.onnx", "--steps", 10)
    assert res.returncode == 2 and "missing.onnx" in res.stderr and "Traceback" not in res.stderr


def test_real_port_loop(real_link, onnx_model, tmp_path):
    """With --link, drive the real device for 200 cycles: nothing lost, nothing crashed."""
    if real_link is None:
        pytest.skip("give --link URL to run against a real device")
    summ = tmp_path / "s.json"
    res = run_cli(
        "run", "--model", onnx_model, "--link", real_link, "--max-steps", 200, "--summary", summ
    )
    assert res.returncode == 0, res.stderr[-2000:]
    s = json.loads(summ.read_text())
    assert s["cycles"] == 200 and s["frames_lost"] == 0 and s["frames_faulted"] == 0


def test_sigterm_ends_a_hil_run_with_both_processes_and_their_summaries(
    forward_onnx_model, tmp_path, needs_emulator
):
    """A desk run stopped with SIGTERM (a closed terminal sends SIGHUP) ends as at its end:
    the runtime stops the car, both write their summaries, hil prints its own, and
    neither child is left running."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from echodrive.testing.cli import cli_env

    out = tmp_path / "hil"
    cmd = [sys.executable, "-m", "echodrive", "hil", "--model", str(forward_onnx_model),
           "--realtime", "--steps", "100000", "--out", str(out), "--json"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=cli_env())  # fmt: skip
    try:
        deadline = time.monotonic() + 180.0  # the emulator loads the simulator's kernels
        telemetry = out / "telemetry.jsonl"
        while not (telemetry.exists() and telemetry.read_text().count('"type":"cycle"') >= 20):
            assert proc.poll() is None, proc.stderr.read()[-2000:]
            assert time.monotonic() < deadline, "no 20 cycles within 180 s"
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr[-2000:]
    summary = json.loads(stdout)
    assert 20 <= summary["steps"] < 100_000
    run = json.loads((out / "runtime_summary.json").read_text())
    assert run["stop_reason"] == "requested"
    assert (out / "emulator_summary.json").exists()
    left = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmdline = (Path("/proc") / pid / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if str(out) in cmdline:
            left.append(cmdline.replace("\0", " "))
    assert left == [], left
