"""Missed pings: the device holds a sensor's last good reading (HELD) for at most
N sweeps, then reads TIMEOUT (the emulator's run of it is in test_emulator.py)."""

from __future__ import annotations

import json
from importlib import resources

from echodrive.firmware_bridge.device.echo_hold import HeldReadings
from echodrive.firmware_bridge.device.fault_spec import parse_fault_spec
from echodrive.firmware_bridge.fields import HELD_BIT, NO_ECHO_BIT
from echodrive.firmware_bridge.messages import NO_ECHO_MM, SensorStatus

TIMEOUT = NO_ECHO_BIT | int(SensorStatus.TIMEOUT)


def sweep(hold: HeldReadings, mm: int, missed: bool, sensor: int = 2) -> tuple[int, int]:
    """One sweep where only ``sensor`` may miss; its (range, status) as sent."""
    ranges, status = [1000] * 7, [0] * 7
    ranges[sensor] = mm
    status[sensor] = NO_ECHO_BIT if mm == NO_ECHO_MM else 0
    missed_pings = [False] * 7
    missed_pings[sensor] = missed
    hold.apply(ranges, status, missed_pings)
    assert ranges[:sensor] + ranges[sensor + 1 :] == [1000] * 6  # the others untouched
    return ranges[sensor], status[sensor]


def test_a_missed_ping_repeats_the_last_good_reading_n_times_then_times_out():
    hold = HeldReadings(max_held_sweeps=2)
    assert sweep(hold, 812, False) == (812, 0)
    assert sweep(hold, 900, True) == (812, HELD_BIT)  # the world's 900 was never measured
    assert sweep(hold, 900, True) == (812, HELD_BIT)
    assert sweep(hold, 900, True) == (NO_ECHO_MM, TIMEOUT)
    assert sweep(hold, 900, True) == (NO_ECHO_MM, TIMEOUT)  # nothing to hold any more
    assert sweep(hold, 640, False) == (640, 0)  # measured again
    assert sweep(hold, 640, True) == (640, HELD_BIT)
    assert (hold.held_readings, hold.timeouts) == (3, 2)


def test_a_held_no_echo_keeps_its_no_echo_bit_and_nothing_is_held_before_a_reading():
    hold = HeldReadings(max_held_sweeps=2)
    assert sweep(hold, 640, True) == (NO_ECHO_MM, TIMEOUT)  # no good reading yet
    assert sweep(hold, NO_ECHO_MM, False) == (NO_ECHO_MM, NO_ECHO_BIT)
    assert sweep(hold, 640, True) == (NO_ECHO_MM, NO_ECHO_BIT | HELD_BIT)


def test_miss_is_a_fault_spec_item():
    spec = parse_fault_spec("miss=0.05,seed=3")
    assert spec.miss_p == 0.05 and spec.sensors_faulty
    assert parse_fault_spec(spec.to_string()) == spec


def test_the_held_then_timeout_stream_vector_is_what_the_device_rule_sends():
    """The vector a device maker reads the rule from, sweep by sweep: sensor 4
    measures, misses three pings (N = 2), then measures again."""
    vectors = resources.files("echodrive.firmware_bridge.codec").joinpath("test_vectors.json")
    (vector,) = [
        v for v in json.loads(vectors.read_text())["streams"]
        if v["name"] == "missed_pings_held_then_timeout"
    ]  # fmt: skip
    hold = HeldReadings(max_held_sweeps=2)
    measured = {0: 2210, 4: 1980}  # sweep index -> what sensor 4 measures; the rest miss
    for i, message in enumerate(vector["messages"]):
        got = sweep(hold, measured.get(i, 1234), i not in measured, sensor=4)
        fields = message["fields"]
        assert got == (fields["ranges_mm"][4], fields["status"][4]), i
