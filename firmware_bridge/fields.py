"""Field rules every side of the wire shares: value ranges, wire integers, units,
sequence numbers.

The serial codec, the CAN codec, the device emulator and the on-car runtime
all check message values, convert millimetres to metres and count sequence
gaps; they do it here, once, so the two transports and the two ends cannot
drift apart. Numpy, stdlib and echodrive only: this module is on the car's path.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence

import numpy as np

from echodrive.errors import ProtocolError
from echodrive.firmware_bridge.messages import (
    MAX_RANGE_MM,
    MIN_RANGE_MM,
    NO_ECHO_MM,
    FaultFlags,
    ResetCause,
    SensorStatus,
    WatchdogState,
)
from echodrive.layout import NO_ECHO_M, NUM_SENSORS, Motion

__all__ = [
    "HELD_BIT",
    "MAX_HELD_SWEEPS_LIMIT",
    "MM_TO_M",
    "NO_ECHO_BIT",
    "PERMILLE_MAX",
    "SEQ_MODULO",
    "STATUS_MASK",
    "U8_MAX",
    "U16_MAX",
    "U32_MAX",
    "SequenceTracker",
    "is_wire_int",
    "metres_to_mm",
    "motion_problem",
    "motor_problem",
    "sensor_problem",
    "seq_gap",
    "status_problem",
    "wire_int",
    "wire_ints",
]

U8_MAX, U16_MAX, U32_MAX = 0xFF, 0xFFFF, 0xFFFF_FFFF  # largest unsigned wire integers
PERMILLE_MAX = 1000  # [permille] full motor duty, either direction

SEQ_MODULO = 256  # 8-bit sequence numbers in every header
_RANGE_OK = frozenset(range(MIN_RANGE_MM, MAX_RANGE_MM + 1)) | {NO_ECHO_MM}
STATUS_MASK = sum(int(flag) for flag in SensorStatus)  # every defined status bit
NO_ECHO_BIT = int(SensorStatus.NO_ECHO)  # plain int: IntFlag arithmetic is slow
HELD_BIT = int(SensorStatus.HELD)
_STATUS_OK = frozenset(range(STATUS_MASK + 1))
_HAS_NO_ECHO_BIT = frozenset(v for v in range(256) if v & NO_ECHO_BIT)
_FAULT_MASK = sum(int(flag) for flag in FaultFlags)  # every defined fault bit
_MOTIONS = frozenset(int(m) for m in Motion)
_WATCHDOG_STATES = frozenset(int(s) for s in WatchdogState)
_RESET_MASK = sum(int(flag) for flag in ResetCause)
#: Largest DEVICE_STATUS ``max_held_sweeps``: a 4-bit field on CAN.
MAX_HELD_SWEEPS_LIMIT = 15  # [sweeps]

#: Every valid reading [mm] -> metres, as the simulator computes them
#: (``mm / 1000.0``, stored as float32 by the caller); NO_ECHO_MM -> NO_ECHO_M.
#: A dict lookup is both the range check and the conversion.
MM_TO_M: dict[int, float] = {mm: mm / 1000.0 for mm in range(MIN_RANGE_MM, MAX_RANGE_MM + 1)}
MM_TO_M[NO_ECHO_MM] = NO_ECHO_M


def metres_to_mm(ranges_m: np.ndarray) -> np.ndarray:
    """Ranges [m] -> the nearest whole millimetre, int64 (no clamping, no no-echo mapping)."""
    return np.rint(np.asarray(ranges_m, dtype=np.float64) * 1000.0).astype(np.int64)


def sensor_problem(ranges_mm: Sequence[int], status: Sequence[int]) -> str | None:
    """What breaks the sensor-value rules of docs/protocol.md, or None.

    A range is MIN_RANGE_MM..MAX_RANGE_MM or NO_ECHO_MM; a status byte holds
    only SensorStatus bits; NO_ECHO_MM and the NO_ECHO bit come together, each
    requires the other (one rule on serial and CAN: a device that reports "no
    echo" sends both, so either alone means a broken sender).
    """
    if not _RANGE_OK.issuperset(ranges_mm):
        i, v = next((i, v) for i, v in enumerate(ranges_mm) if v not in _RANGE_OK)
        return (
            f"ranges_mm[{i}]={v} is outside {MIN_RANGE_MM}..{MAX_RANGE_MM} mm "
            f"and not NO_ECHO_MM ({NO_ECHO_MM})"
        )
    if not _STATUS_OK.issuperset(status):
        i, v = next((i, v) for i, v in enumerate(status) if v not in _STATUS_OK)
        return f"status[{i}]=0x{v:02X} has bits outside SensorStatus (mask 0x{STATUS_MASK:02X})"
    if NO_ECHO_MM in ranges_mm or not _HAS_NO_ECHO_BIT.isdisjoint(status):
        for i, s in enumerate(status):
            no_echo_bit, no_echo_value = bool(s & NO_ECHO_BIT), ranges_mm[i] == NO_ECHO_MM
            if no_echo_bit and not no_echo_value:
                return (
                    f"status[{i}] says NO_ECHO but ranges_mm[{i}]={ranges_mm[i]}, not {NO_ECHO_MM}"
                )
            if no_echo_value and not no_echo_bit:
                return (
                    f"ranges_mm[{i}]={NO_ECHO_MM} (no echo) but status[{i}]=0x{s:02X} "
                    "lacks the NO_ECHO bit"
                )
    return None


def motion_problem(action: int) -> str | None:
    """What is wrong with a MOTOR_COMMAND's action code, or None: it must be a Motion.

    A receiver drops such a frame under its own counter (``unknown_motions``):
    a host speaking codes this device does not know.
    """
    if action not in _MOTIONS:
        return f"action={action} is not a Motion (0..{len(_MOTIONS) - 1})"
    return None


def motor_problem(action: int, left_permille: int, right_permille: int) -> str | None:
    """Like :func:`sensor_problem`, for MOTOR_COMMAND: a known Motion, duties in +-1000."""
    problem = motion_problem(action)
    if problem is not None:
        return problem
    for name, v in (("left_permille", left_permille), ("right_permille", right_permille)):
        if not -PERMILLE_MAX <= v <= PERMILLE_MAX:
            return f"{name}={v} is outside -{PERMILLE_MAX}..{PERMILLE_MAX} permille"
    return None


def status_problem(
    fault_flags: int, watchdog: int, reset_cause: int = 0, max_held_sweeps: int = 0
) -> str | None:
    """Like :func:`sensor_problem`, for DEVICE_STATUS: known fault and reset bits, a
    WatchdogState, and a held-sweep limit of at most MAX_HELD_SWEEPS_LIMIT."""
    if fault_flags & ~_FAULT_MASK:
        return (
            f"fault_flags=0x{fault_flags:04X} has bits outside FaultFlags "
            f"(mask 0x{_FAULT_MASK:04X})"
        )
    if watchdog not in _WATCHDOG_STATES:
        return f"watchdog={watchdog} is not a WatchdogState"
    if reset_cause & ~_RESET_MASK:
        return (
            f"reset_cause=0x{reset_cause:02X} has bits outside ResetCause "
            f"(mask 0x{_RESET_MASK:02X})"
        )
    if not 0 <= max_held_sweeps <= MAX_HELD_SWEEPS_LIMIT:
        return f"max_held_sweeps={max_held_sweeps} is outside 0..{MAX_HELD_SWEEPS_LIMIT}"
    return None


def wire_int(where: str, value: object, lo: int, hi: int) -> int:
    """``value`` as a plain int in ``lo..hi``, or a ProtocolError naming ``where``.

    Numpy integers pass; bools, floats (NaN included) and strings do not, so a
    field is never rounded or truncated on its way to the wire.
    """
    if isinstance(value, float) and math.isnan(value):
        raise ProtocolError(f"{where} is NaN; it must be an integer in {lo}..{hi}")
    if isinstance(value, bool):
        raise ProtocolError(f"{where}={value!r} is a bool; it must be an integer in {lo}..{hi}")
    try:
        number = operator.index(value)
    except TypeError:
        raise ProtocolError(
            f"{where}={value!r} ({type(value).__name__}) is not an integer in {lo}..{hi}"
        ) from None
    if not lo <= number <= hi:
        raise ProtocolError(f"{where}={number} is outside {lo}..{hi}")
    return number


def is_wire_int(value: object, lo: int, hi: int) -> bool:
    """True for a plain (non-bool) int in ``lo..hi``: an encoder's fast path."""
    return type(value) is int and lo <= value <= hi


def wire_ints(where: str, value: object, lo: int, hi: int) -> tuple[int, ...]:
    """A per-sensor field as a tuple of NUM_SENSORS checked ints (see :func:`wire_int`)."""
    try:
        items = tuple(value)  # type: ignore[call-overload]
    except TypeError:
        raise ProtocolError(f"{where} must be a sequence of integers") from None
    if len(items) != NUM_SENSORS:
        raise ProtocolError(f"{where} has {len(items)} values; it needs {NUM_SENSORS}")
    return tuple(wire_int(f"{where}[{i}]", v, lo, hi) for i, v in enumerate(items))


def seq_gap(last: int, seq: int) -> int:
    """Sequence numbers missing between ``last`` and ``seq`` (mod 256); -1 for a repeat."""
    gap = (seq - last - 1) % SEQ_MODULO
    return -1 if gap == SEQ_MODULO - 1 else gap


class SequenceTracker:
    """Counts frames missed and repeated in one stream of 8-bit sequence numbers.

    A gap of 256 or more frames is invisible modulo 256. A repeated number is
    counted apart and loses nothing.
    """

    __slots__ = ("_last", "gaps", "repeats")

    def __init__(self) -> None:
        self._last: int | None = None
        self.gaps = 0
        self.repeats = 0

    def observe(self, seq: int) -> int:
        """Take the next accepted number; return how many were missed before it."""
        last, self._last = self._last, seq
        if last is None:
            return 0
        gap = seq_gap(last, seq)
        if gap < 0:
            self.repeats += 1
            return 0
        self.gaps += gap
        return gap

    def clear_counts(self) -> None:
        """Zero the counts; the last number stays, so the next one is still compared."""
        self.gaps = 0
        self.repeats = 0

    def forget(self) -> None:
        """Start afresh (a reopened port): the next number is not compared; counts stay."""
        self._last = None

    def reset(self) -> None:
        """Forget the history and zero the counts."""
        self._last = None
        self.gaps = 0
        self.repeats = 0
