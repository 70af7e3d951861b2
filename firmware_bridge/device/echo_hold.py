"""A device's rule for missed pings: hold the last good reading for a few sweeps, then TIMEOUT.

An HC-SR04 sometimes misses a trigger, and some clones hold their no-echo
pulse past the next ping. The firmware (``missed`` in
``firmware/src/device.c``) then repeats that sensor's last good reading with
the HELD status bit, at most ``max_held_sweeps`` sweeps in a row; past that,
or with no good reading yet, the sensor reads TIMEOUT (0xFFFF, NO_ECHO |
TIMEOUT). The emulator applies the same rule here to the pings its fault
injector makes miss (``miss=P``, docs/emulator.md). The host accepts HELD
readings (docs/protocol.md, "Sweeps").
"""

from __future__ import annotations

from collections.abc import Sequence

from echodrive.firmware_bridge.device.config import MAX_HELD_SWEEPS
from echodrive.firmware_bridge.messages import NO_ECHO_MM, SensorStatus
from echodrive.layout import NUM_SENSORS

__all__ = ["HeldReadings"]

_HELD = int(SensorStatus.HELD)
_TIMEOUT = int(SensorStatus.TIMEOUT)
_NO_ECHO_TIMEOUT = int(SensorStatus.NO_ECHO | SensorStatus.TIMEOUT)


class HeldReadings:
    """Each sensor's last good reading and how many sweeps in a row it has been held.

    Args:
        max_held_sweeps: The longest run of HELD readings of one sensor (the firmware's).
    """

    def __init__(self, max_held_sweeps: int = MAX_HELD_SWEEPS) -> None:
        self.max_held_sweeps = max_held_sweeps
        self._good: list[tuple[int, int] | None] = [None] * NUM_SENSORS  # (mm, status)
        self._held = [0] * NUM_SENSORS
        self.held_readings = 0  # readings sent HELD
        self.timeouts = 0  # misses past the limit (or with nothing to hold): TIMEOUT

    def apply(self, ranges_mm: list[int], status: list[int], missed: Sequence[bool]) -> None:
        """One sweep, in place: a missed ping's reading becomes HELD or TIMEOUT; others are kept."""
        for i in range(NUM_SENSORS):
            good = self._good[i]
            if not missed[i]:
                measured = not status[i] & _TIMEOUT
                self._good[i] = (ranges_mm[i], status[i]) if measured else None
                self._held[i] = 0
            elif good is not None and self._held[i] < self.max_held_sweeps:
                self._held[i] += 1
                self.held_readings += 1
                ranges_mm[i], status[i] = good[0], good[1] | _HELD
            else:
                self._good[i] = None
                self.timeouts += 1
                ranges_mm[i], status[i] = NO_ECHO_MM, _NO_ECHO_TIMEOUT
