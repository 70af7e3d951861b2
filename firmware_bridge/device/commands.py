"""Which MOTOR_COMMANDs a device applies: the rule of docs/protocol.md, "Device requirements".

The emulator follows it here; the firmware follows the same rule in C
(``firmware/src/device.c``, ``handle_command``):

- STOP is applied at once whatever its ``seq`` and ``answers_seq``, and
  always means 0/0 duty; the first STOP since the device started arms it;
- no other motion is applied before that STOP (the device is *disarmed*
  after every reset, until the host arms it);
- any other motion is applied only when it is *current*, answering the
  latest SENSOR_RANGES frame sent or the one before it (a host may be one
  sweep behind), and *new*, its ``seq`` differing from that of the previous
  applied command (a duplicated frame is not obeyed twice);
- an ignored command moves nothing and does not feed the motor watchdog.

Lockstep (the emulator only) is stricter: the device has given up on the
frame before its pending one and re-sent the state as a fresh frame, so only
an answer to the pending frame is current there.
"""

from __future__ import annotations

import enum

from echodrive.firmware_bridge.fields import SEQ_MODULO
from echodrive.firmware_bridge.messages import MotorCommand
from echodrive.layout import Action

__all__ = ["MAX_ANSWER_AGE", "CommandFilter", "Verdict"]

#: A command may answer the latest frame (age 0) or the one before (age 1).
MAX_ANSWER_AGE = 1
_STOP = int(Action.STOP)


class Verdict(enum.Enum):
    """What a device does with one valid MOTOR_COMMAND."""

    APPLY = "apply"
    DISARMED = "disarmed"  # a non-STOP before the first STOP since the device started: ignored
    STALE = "stale"  # answers no current frame (or none was sent yet): ignored
    REPEAT = "repeat"  # repeats the previous applied command's seq: ignored


class CommandFilter:
    """Applies the rule above; the device tells it which sensor frames it sent.

    Args:
        max_answer_age: Frames a non-STOP answer may lag the latest one
            (:data:`MAX_ANSWER_AGE`; 0 in lockstep).
    """

    def __init__(self, max_answer_age: int = MAX_ANSWER_AGE) -> None:
        self.max_answer_age = max_answer_age
        self.last_sent_seq: int | None = None  # seq of the latest SENSOR_RANGES sent
        self.last_applied_seq: int | None = None  # seq of the previous applied command
        self.armed = False  # a STOP came since the device started

    def sent(self, seq: int) -> None:
        """A SENSOR_RANGES frame with this seq went out."""
        self.last_sent_seq = seq

    def judge(self, command: MotorCommand) -> Verdict:
        """The verdict on ``command``; an APPLY also becomes the previous applied command."""
        if command.action == _STOP:
            self.armed = True
        else:
            if not self.armed:
                return Verdict.DISARMED
            if self.last_sent_seq is None:
                return Verdict.STALE
            age = (self.last_sent_seq - command.answers_seq) % SEQ_MODULO
            if age > self.max_answer_age:
                return Verdict.STALE
            if command.seq == self.last_applied_seq:
                return Verdict.REPEAT
        self.last_applied_seq = command.seq
        return Verdict.APPLY

    @staticmethod
    def duty(command: MotorCommand) -> tuple[int, int]:
        """(left, right) [permille] an applied command sets: STOP is always 0/0."""
        if command.action == _STOP:
            return (0, 0)
        return (command.left_permille, command.right_permille)
