"""The serial stream decoder: any bytes in, whole validated messages out.

:class:`FrameDecoder` cuts the stream at every 0x00, checks each piece with
:func:`~.serial_codec.check_frame`, never raises, keeps memory bounded and
counts why each dropped frame was dropped (:class:`DecoderStats`). This module
is on the car's runtime path: stdlib and echodrive only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from echodrive.firmware_bridge.codec.counters import DecoderCounters
from echodrive.firmware_bridge.codec.serial_codec import (
    DELIMITER,
    MAX_ENCODED_BYTES,
    Reject,
    check_frame,
    type_code,
)
from echodrive.firmware_bridge.fields import SequenceTracker
from echodrive.firmware_bridge.messages import Message, MsgType

__all__ = ["DecoderStats", "FrameDecoder"]


@dataclass(frozen=True)
class DecoderStats:
    """What a :class:`FrameDecoder` has seen since it was made or last reset.

    Every dropped frame is counted once, under the first check it failed, in
    the order of the fields below; ``bytes_discarded`` adds up their encoded
    bytes (delimiters not counted). ``seq_gaps`` is the number of sequence
    numbers missing between consecutive accepted frames of the same type,
    summed over types (``seq_gaps_by_type`` splits it); a gap of 256 or more
    frames is invisible modulo 256. ``seq_repeats`` counts accepted frames
    whose number equals the previous one of their type.
    """

    frames_ok: int = 0
    framing_errors: int = 0
    crc_errors: int = 0
    bad_versions: int = 0
    unknown_types: int = 0
    bad_lengths: int = 0
    unknown_motions: int = 0  # MOTOR_COMMANDs whose action code is not a Motion
    bad_values: int = 0
    oversize_frames: int = 0
    seq_gaps: int = 0
    seq_repeats: int = 0
    bytes_discarded: int = 0
    seq_gaps_by_type: dict[MsgType, int] = field(default_factory=dict)

    @property
    def frames_dropped(self) -> int:
        """Frames rejected for any reason."""
        return (
            self.framing_errors
            + self.crc_errors
            + self.bad_versions
            + self.unknown_types
            + self.bad_lengths
            + self.unknown_motions
            + self.bad_values
            + self.oversize_frames
        )

    def to_dict(self) -> dict[str, object]:
        """JSON-ready counters, message types by name."""
        out: dict[str, object] = {
            name: getattr(self, name)
            for name in self.__dataclass_fields__
            if name != "seq_gaps_by_type"
        }
        out["seq_gaps_by_type"] = {t.name: n for t, n in self.seq_gaps_by_type.items()}
        return out

    def counters(self) -> DecoderCounters:
        """These counts under the names serial and CAN share."""
        return DecoderCounters(
            crc_errors=self.crc_errors,
            framing_errors=self.framing_errors,
            seq_gaps=self.seq_gaps,
            seq_repeats=self.seq_repeats,
            lost_frames=self.seq_gaps,
            other_errors=(
                self.bad_versions
                + self.unknown_types
                + self.bad_lengths
                + self.unknown_motions
                + self.bad_values
                + self.oversize_frames
            ),
            unknown_motions=self.unknown_motions,
            bytes_discarded=self.bytes_discarded,
            frames_rejected=self.frames_dropped,
        )


_REJECT_COUNTER = {
    Reject.FRAMING: "framing_errors",
    Reject.CRC: "crc_errors",
    Reject.VERSION: "bad_versions",
    Reject.UNKNOWN_TYPE: "unknown_types",
    Reject.LENGTH: "bad_lengths",
    Reject.MOTION: "unknown_motions",
    Reject.VALUE: "bad_values",
    Reject.OVERSIZE: "oversize_frames",
}


class FrameDecoder:
    """Incremental decoder: feed any bytes, get whole validated messages back.

    It never raises on input. Frames are cut at every 0x00; each piece is
    checked (size, COBS, length, CRC, version, type, payload length, field
    ranges) and either returned as a message or dropped and counted in
    :attr:`stats`. Empty pieces (0x00 runs) are idle filler and are ignored,
    so a sender may put a 0x00 before its first frame to flush garbage. A
    piece longer than ``MAX_ENCODED_BYTES`` is discarded without being
    buffered, so memory stays bounded whatever the peer sends. After garbage
    the decoder is in step again at the next delimiter: at most the one frame
    that the garbage ran into is lost.
    """

    def __init__(self) -> None:
        self._pending = b""
        self._discarding = False  # inside an oversize piece, waiting for 0x00
        self._seqs: dict[int, SequenceTracker] = {}  # per message type code
        self.last_reject: str | None = None
        """Why the most recent frame was dropped, for logs; None if none was."""
        self.reset_stats()

    def reset_stats(self) -> None:
        """Zero every counter; the buffered partial frame and sequence history stay."""
        self._counts = dict.fromkeys(_REJECT_COUNTER.values(), 0)
        self._frames_ok = 0
        self._bytes_discarded = 0
        for tracker in self._seqs.values():
            tracker.clear_counts()

    def reset(self) -> None:
        """Forget the partial frame and sequence history (e.g. after reopening the port)."""
        self._pending = b""
        self._discarding = False
        for tracker in self._seqs.values():
            tracker.forget()

    @property
    def stats(self) -> DecoderStats:
        """A snapshot of the counters."""
        gaps = {MsgType(t): s.gaps for t, s in sorted(self._seqs.items()) if s.gaps}
        return DecoderStats(
            frames_ok=self._frames_ok,
            seq_gaps=sum(gaps.values()),
            seq_repeats=sum(s.repeats for s in self._seqs.values()),
            bytes_discarded=self._bytes_discarded,
            seq_gaps_by_type=gaps,
            **self._counts,
        )

    @property
    def buffered_bytes(self) -> int:
        """Bytes of a partial frame waiting for its delimiter."""
        return len(self._pending)

    def feed(self, data: bytes) -> list[Message]:
        """Take the next bytes from the link; return the messages they complete."""
        if not data:
            return []
        parts = (self._pending + bytes(data)).split(DELIMITER)
        tail = parts.pop()
        if self._discarding:
            if not parts:
                self._bytes_discarded += len(tail)
                return []
            self._bytes_discarded += len(parts[0])
            parts[0] = b""
            self._discarding = False
        out: list[Message] = []
        for part in parts:
            if part:
                message = self._accept(part)
                if message is not None:
                    out.append(message)
        if len(tail) > MAX_ENCODED_BYTES:
            self._reject(
                Reject.OVERSIZE, f"over {MAX_ENCODED_BYTES} bytes without a delimiter", tail
            )
            self._discarding = True
            tail = b""
        self._pending = tail
        return out

    def _accept(self, part: bytes) -> Message | None:
        result = check_frame(part)
        if type(result) is tuple:
            self._reject(*result, part)
            return None
        code = type_code(result)
        tracker = self._seqs.get(code)
        if tracker is None:
            tracker = self._seqs[code] = SequenceTracker()
        tracker.observe(result.seq)
        self._frames_ok += 1
        return result

    def _reject(self, reason: Reject, detail: str, part: bytes) -> None:
        self._counts[_REJECT_COUNTER[reason]] += 1
        self._bytes_discarded += len(part)
        self.last_reject = f"{reason.name.lower()}: {detail}"
