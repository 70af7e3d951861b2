"""The device's motor watchdog: motors stop when valid commands stop coming."""

from __future__ import annotations

from dataclasses import dataclass

from echodrive.firmware_bridge.messages import WatchdogState

__all__ = ["MotorWatchdog", "WatchdogTrip"]


@dataclass(frozen=True)
class WatchdogTrip:
    """One stop of the motors by the watchdog."""

    at_s: float  # [s] since the emulator loop started
    frame: int  # sensor frames sent by then
    latency_s: float  # [s] since the last valid command

    def to_dict(self) -> dict[str, float | int]:
        return {"at_s": self.at_s, "frame": self.frame, "latency_s": self.latency_s}


class MotorWatchdog:
    """Stops the motors when valid commands stop; trips only after a command was seen.

    At boot the motors are already stopped and the device is DISARMED until
    the host's first STOP (:mod:`.commands`), so the watchdog does not trip
    before the first applied command (nor twice without a command between).
    """

    def __init__(self) -> None:
        self.state = WatchdogState.DISARMED
        self.last_command_s: float | None = None  # [monotonic s]
        self.misses = 0
        self.trips: list[WatchdogTrip] = []

    def feed(self, now: float) -> bool:
        """A command was applied; True if this arms the watchdog (it was tripped or disarmed)."""
        rearmed = self.state is not WatchdogState.ARMED
        self.state = WatchdogState.ARMED
        self.last_command_s = now
        self.misses = 0
        return rearmed

    def _trip(self, now: float, t0: float, frame: int) -> bool:
        if self.state is WatchdogState.TRIPPED or self.last_command_s is None:
            return False
        self.state = WatchdogState.TRIPPED
        latency = now - self.last_command_s
        self.trips.append(WatchdogTrip(round(now - t0, 6), frame, round(latency, 6)))
        return True

    def miss(self, now: float, t0: float, frame: int, limit: int) -> bool:
        """Lockstep: one exchange went unanswered; True when this trips the watchdog."""
        self.misses += 1
        return self.misses >= limit and self._trip(now, t0, frame)

    def check(self, now: float, t0: float, frame: int, timeout_s: float) -> bool:
        """Realtime: True when the last valid command is older than ``timeout_s``."""
        if self.last_command_s is None or now - self.last_command_s < timeout_s:
            return False
        return self._trip(now, t0, frame)
