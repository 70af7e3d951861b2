"""One set of receive-error counters that the serial and the CAN decoder both fill.

Each codec keeps its own detailed statistics (:class:`~.serial_decoder.DecoderStats`,
:class:`~.can_codec.CanDecoderStats`, their names fixed by the wire docs) and
says once, beside them, how they map onto :class:`DecoderCounters`. The host's
links, the emulated device's report and the HIL summary read only these
names, so one fault is counted under the same name on either wire. The
counter table of docs/protocol.md names every one of them, and a test holds
the table and these fields together.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

__all__ = ["DecoderCounters"]


@dataclass(frozen=True)
class DecoderCounters:
    """What a receiver's decoder rejected or found missing, under wire-neutral names."""

    crc_errors: int = 0
    framing_errors: int = 0  # serial: bad COBS/short frames; CAN: bad DLC/remote/FD, error frames
    seq_gaps: int = 0  # messages missing by their seq numbers, per type
    seq_repeats: int = 0  # messages delivered with the seq of the previous one of their type
    alive_errors: int = 0  # CAN: frames dropped for their alive counter (repeated or jumped)
    lost_frames: int = 0  # serial: = seq_gaps; CAN: CAN frames missing by alive counter
    incomplete_messages: int = 0  # CAN: multi-frame messages dropped for a bad/missing part
    other_errors: int = 0  # bad version/type/length/value, oversize, out-of-range fields
    unknown_motions: int = 0  # MOTOR_COMMANDs whose action is no Motion (also in other_errors)
    bytes_discarded: int = 0  # serial: bytes of rejected frames and garbage
    foreign_frames: int = 0  # CAN: frames of other nodes' IDs (ignored, not errors)
    frames_rejected: int = 0  # received frames (serial or CAN) dropped for any defect

    def to_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)
