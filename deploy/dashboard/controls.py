"""What the live page may change about the car's next command, decided in the loop.

The page's server thread only records requests here (:meth:`Controls.request`);
the control loop asks :meth:`Controls.command` each cycle which command to
send instead of the policy's. The order of precedence is fixed:

1. **E-stop** latches until cleared from the page: STOP, whatever the mode;
   clearing it leaves the car paused, so it never drives off by itself.
2. **Paused**: STOP.
3. **Manual**: the page's last drive command, capped at ``max_duty_permille``,
   as long as it is at most ``dead_man_s`` old; older (a page gone quiet,
   a closed tab, a dropped Wi-Fi) it is STOP.
4. **Policy**: the loop's own motion, as without a page.

Every change (e-stop set or cleared, a mode switch) becomes a telemetry event.
Only the standard library: on the car's import path.
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from echodrive.layout import Motion

DEAD_MAN_S = 0.3  # [s] a manual command older than this is STOP
DEFAULT_MAX_DUTY_PERMILLE = 500  # [permille] the page's throttle cap unless --web-max-duty


class Mode(enum.IntEnum):
    """Who drives: the policy, a person on the page, or nobody (paused)."""

    POLICY = 0
    MANUAL = 1
    PAUSED = 2


@dataclass(frozen=True)
class Request:
    """One validated control message from the page (``protocol.parse_request``)."""

    kind: str  # "mode", "estop", "clear_estop", "drive"
    mode: Mode | None = None
    left_permille: int = 0  # drive: the wanted duty before the cap, -1000..1000
    right_permille: int = 0


class Controls:
    """The page's requests, shared by its server thread and the control loop.

    Args:
        max_duty_permille: largest duty a manual command may have [permille].
        apply_trim: (left, right) -> the duties on the wire (the car's trim
            and inversion, :meth:`MotorConfig.apply`).
        dead_man_s: a manual command's lifetime [s].
        clock: time source [s] (time.monotonic; a fake in tests).
    """

    def __init__(
        self,
        max_duty_permille: int = DEFAULT_MAX_DUTY_PERMILLE,
        apply_trim: Callable[[int, int], tuple[int, int]] = lambda left, right: (left, right),
        *,
        dead_man_s: float = DEAD_MAN_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 0 <= max_duty_permille <= 1000:
            raise ValueError(f"max_duty_permille {max_duty_permille} is outside 0..1000")
        self.max_duty_permille = max_duty_permille
        self._trim = apply_trim
        self._dead_man_s = dead_man_s
        self._clock = clock
        self._lock = threading.Lock()
        self.mode = Mode.POLICY
        self.estop = False
        self._drive: tuple[float, int, int] | None = None  # (received at [s], left, right)
        self._events: list[tuple[str, dict]] = []

    def request(self, req: Request) -> None:
        """Record a page's request (any thread); it takes effect at the loop's next cycle."""
        with self._lock:
            if req.kind == "estop" and not self.estop:
                self.estop = True
                self._drive = None
                self._events.append(("estop", {"latched": True}))
            elif req.kind == "clear_estop" and self.estop:
                self.estop = False  # and paused: the car never drives off by itself
                self._events.append(("estop", {"latched": False}))
                if self.mode != Mode.PAUSED:
                    self._events.append(("mode", {"from": self.mode.name.lower(), "to": "paused"}))
                    self.mode = Mode.PAUSED
            elif req.kind == "mode" and req.mode is not None and req.mode != self.mode:
                self._events.append(
                    ("mode", {"from": self.mode.name.lower(), "to": req.mode.name.lower()})
                )
                self.mode = req.mode
                self._drive = None
            elif req.kind == "drive" and self.mode == Mode.MANUAL and not self.estop:
                cap = self.max_duty_permille
                left = max(-cap, min(cap, req.left_permille))
                right = max(-cap, min(cap, req.right_permille))
                self._drive = (self._clock(), left, right)

    def page_lost(self) -> None:
        """A page disconnected: its manual command ends now, not at the dead man's time."""
        with self._lock:
            self._drive = None

    def command(self, motion: int, left: int, right: int) -> tuple[int, int, int]:
        """The (motion, left, right) to send instead of the loop's own; the loop's thread."""
        with self._lock:
            if self.estop or self.mode == Mode.PAUSED:
                return int(Motion.STOP), 0, 0
            if self.mode == Mode.POLICY:
                return motion, left, right
            drive = self._drive
            if drive is None or self._clock() - drive[0] > self._dead_man_s:
                return int(Motion.STOP), 0, 0
        wire_left, wire_right = self._trim(drive[1], drive[2])
        return int(Motion.MANUAL), wire_left, wire_right

    def take_events(self) -> list[tuple[str, dict]]:
        """The changes since the last call, as (kind, fields) for the telemetry."""
        with self._lock:
            events, self._events = self._events, []
        return events

    def state(self) -> dict:
        """What the page shows of the controls."""
        with self._lock:
            drive = self._drive
            age = None if drive is None else self._clock() - drive[0]
            return {
                "mode": self.mode.name.lower(),
                "estop": self.estop,
                "max_duty_permille": self.max_duty_permille,
                "dead_man_s": self._dead_man_s,
                "drive": None if drive is None or age > self._dead_man_s else list(drive[1:]),
            }
