"""The device's plant: the sweep model reproduces the sim's readings on the wire."""

from __future__ import annotations

import numpy as np
import pytest

from echodrive.firmware_bridge.codec.serial_codec import encode
from echodrive.firmware_bridge.device.plant import (
    FIRING_GROUPS,
    MIN_CROSSTALK_GAP_S,
    SLOT_S,
    sweep_from_obs,
)
from echodrive.firmware_bridge.fields import MM_TO_M
from echodrive.firmware_bridge.messages import NO_ECHO_MM, SensorFrame
from echodrive.layout import NO_ECHO_M
from echodrive.sim import CONTROL_PERIOD_S


def to_metres(frame: SensorFrame) -> np.ndarray:
    """The runtime's conversion: float32(mm / 1000), no-echo -> NO_ECHO_M."""
    return np.array([MM_TO_M[mm] for mm in frame.ranges_mm], dtype=np.float32)


def test_every_sim_reading_survives_the_wire_bit_for_bit():
    cms = np.arange(2, 400)
    obs = np.concatenate([(cms / 100.0).astype(np.float32), [np.float32(NO_ECHO_M)]])
    for chunk in np.array_split(obs, len(obs) // 7 + 1):
        chunk = np.resize(chunk, 7).astype(np.float32)
        ranges, status, clamped = sweep_from_obs(chunk)
        assert clamped == 0
        frame = SensorFrame(tuple(ranges), tuple(status), 0)
        assert to_metres(frame).tobytes() == chunk.tobytes()
        for r, s, x in zip(ranges, status, chunk, strict=True):
            assert (r == NO_ECHO_MM) == (x == NO_ECHO_M) == bool(s)


def test_impossible_readings_are_clamped_as_firmware_would_and_counted():
    obs = np.array([0.0, -1.0, np.nan, 0.019, 0.02, 3.999, 4.0], dtype=np.float32)
    ranges, status, clamped = sweep_from_obs(obs)
    assert clamped == 4
    assert ranges == [20, 20, NO_ECHO_MM, 20, 20, 4000, NO_ECHO_MM]
    SensorFrame(tuple(ranges), tuple(status), 0)  # encodable
    encode(SensorFrame(tuple(ranges), tuple(status), 0))


def test_firing_schedule_keeps_neighbours_29ms_apart():
    slot_of = {i: k for k, group in enumerate(FIRING_GROUPS) for i in group}
    assert sorted(slot_of) == list(range(7))
    assert SLOT_S * len(FIRING_GROUPS) == pytest.approx(CONTROL_PERIOD_S)
    for i in range(6):
        gap_slots = (slot_of[i + 1] - slot_of[i]) % len(FIRING_GROUPS)
        assert min(gap_slots, len(FIRING_GROUPS) - gap_slots) >= 1
    assert SLOT_S >= MIN_CROSSTALK_GAP_S
