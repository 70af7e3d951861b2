"""Every emulator fault kind through the two-process loop: nobody crashes, the host sees what was injected.

Tolerance, documented: byte faults can make a frame undeliverable in ways a
host cannot tell apart (a flipped delimiter merges two frames into one bad
one; a burst without a trailing 0x00 swallows the next frame). So the check
is on frames lost: the sensor-frame sequence gaps the host counted equal the
frames the injector made undeliverable, less the DEVICE_STATUS frames among
them (at most the statuses the host did not receive) and less at most two
sensor frames lost before the first or after the last one the host received
(a gap is only seen between two received frames); the decode errors the
host counted lie between one per two undeliverable frames and one per
undeliverable frame plus one per burst and one per flipped bit (a flip that
makes a 0x00 splits a frame in two bad ones). The device sends only while a
host has the port open, so every frame it sent is accounted for: received by
the host or made undeliverable by the injector.
"""

from __future__ import annotations

import json

import pytest

from echodrive.deploy.telemetry import read_telemetry
from echodrive.firmware_bridge.wire import LinkKind
from echodrive.hil.run import HilSpec, run_hil
from echodrive.layout import NO_ECHO_M

SEED = 20_000
WATCHDOG_S = 0.2  # [s] runtime watchdog (car config default)
WATCHDOG_SLACK_S = 0.1  # [s] loop granularity and scheduling on two shared cores


def _run(model, tmp_path, faults: str, *, episodes=None, steps=600, link_kind=LinkKind.SERIAL):
    s = run_hil(HilSpec(model=model, link_kind=link_kind, seed=SEED, faults=faults, steps=steps,
                        episodes=episodes), tmp_path)  # fmt: skip
    emu = json.loads((tmp_path / "emulator_summary.json").read_text())
    run = json.loads((tmp_path / "runtime_summary.json").read_text())
    return s, emu, run


@pytest.mark.parametrize(
    "faults", ["drop=0.003", "flip=0.001", "burst=0.05:6", "drop=0.002,flip=0.0005,burst=0.02:4"]
)
def test_byte_faults_are_detected_as_injected(faults, onnx_model, tmp_path, needs_emulator):
    s, emu, run = _run(onnx_model, tmp_path, faults, steps=800)
    inj = emu["faults_injected"]
    undeliverable = inj["frames_undeliverable"]
    assert undeliverable > 0, "the fault rate injected nothing; raise it"
    statuses_lost = emu["frames"]["status_frames_sent"] - run["link_counters"]["statuses_received"]
    lost = run["link_counters"]["lost_frames"]
    assert undeliverable - statuses_lost - 2 <= lost <= undeliverable
    in_flight = (
        emu["frames"]["messages_sent"] - undeliverable - run["link_counters"]["messages_received"]
    )
    assert 0 <= in_flight <= 1
    detected = s["frames"]["sensor_corrupt_detected"]
    assert (
        (undeliverable + 1) // 2 <= detected <= undeliverable + inj["bursts"] + inj["bits_flipped"]
    )
    assert run["frames_faulted"] == 0  # nothing corrupt reached the policy


def test_flipped_bits_over_can_are_detected(table_model, tmp_path, needs_emulator):
    s, emu, run = _run(table_model, tmp_path, "flip=0.001", steps=500, link_kind=LinkKind.CAN_SLCAN)
    assert emu["faults_injected"]["frames_corrupted"] > 0
    assert (
        s["frames"]["sensor_corrupt_detected"] + run["link_counters"].get("incomplete_messages", 0)
        > 0
    )
    assert run["frames_faulted"] == 0


def test_delay_adds_latency_without_watchdog_trips(onnx_model, tmp_path, needs_emulator):
    s, emu, run = _run(onnx_model, tmp_path, "delay=20:5", steps=150)
    assert emu["faults_injected"]["frames_delayed"] > 0
    assert s["watchdog_trips_host"] == 0 and s["steps"] == 150
    # Lockstep at one exchange per delayed frame: at least 15 ms per cycle.
    assert run["duration_s"] >= 150 * 0.015


def test_stall_trips_the_runtime_watchdog_then_driving_resumes(
    onnx_model, tmp_path, needs_emulator
):
    s, emu, run = _run(onnx_model, tmp_path, "stall=100f:0.8", steps=400)
    (event,) = emu["faults_injected"]["stall_events"]
    assert event["duration_s"] == pytest.approx(0.8)
    trips = run["watchdog_trips"]
    assert len(trips) >= 1
    assert WATCHDOG_S <= trips[0]["silent_s"] <= WATCHDOG_S + WATCHDOG_SLACK_S
    assert not trips[0]["link_down"]
    assert trips[0]["stopped_s"] is not None  # frames came back and the car drove on
    assert run["stops_sent"] >= 1 and s["steps"] == 400


def test_disconnect_and_return_reconnects_within_a_second(onnx_model, tmp_path, needs_emulator):
    down_s = 0.6
    s, emu, run = _run(onnx_model, tmp_path, f"disconnect_at=100f:{down_s}", steps=400)
    (event,) = emu["faults_injected"]["disconnect_events"]
    assert event["duration_s"] == pytest.approx(down_s)
    (rec,) = run["reconnects"]
    assert rec["duration_s"] is not None
    assert rec["duration_s"] - down_s <= 1.0  # back within 1 s of the port returning
    assert s["steps"] == 400


def test_noecho_readings_reach_the_policy_as_no_echo(onnx_model, tmp_path, needs_emulator):
    _s, emu, run = _run(onnx_model, tmp_path, "noecho=0.2", steps=300)
    injected = emu["faults_injected"]["noecho_readings"]
    assert injected > 0 and run["frames_faulted"] == 0
    ranges = read_telemetry(tmp_path / "telemetry.jsonl").runs[-1].ranges_m
    assert int((ranges == NO_ECHO_M).sum()) >= injected


def test_stuck_sensor_freezes_one_reading(onnx_model, tmp_path, needs_emulator):
    _s, emu, _run_summary = _run(onnx_model, tmp_path, "stuck=3", steps=300)
    assert emu["faults_injected"]["stuck_readings"] > 0
    ranges = read_telemetry(tmp_path / "telemetry.jsonl").runs[-1].ranges_m
    assert len(set(ranges[:, 3].tolist())) == 1  # sensor 3 never changes
    assert len(set(ranges.flatten().tolist())) > 1  # the others do
