"""The page's control messages: parsed, checked and refused before anything acts on them.

A control message is one JSON object of at most :data:`MAX_MESSAGE_BYTES`::

    {"token": "...", "seq": 12, "type": "drive", "left": 300, "right": 300}
    {"token": "...", "seq": 13, "type": "mode", "mode": "manual"}   # policy, manual, paused
    {"token": "...", "seq": 14, "type": "estop"}                    # or "clear_estop"

Every message carries the page's token (compared in constant time) and a
sequence number larger than the last accepted one on its connection, so a
message replayed or overtaken is refused. Anything else (not JSON, too big,
a wrong token, an unknown type or field, a value of the wrong type or out of
range) is refused with a :class:`Refused` naming why; the server counts it and
goes on. Only the standard library: on the car's import path.
"""

from __future__ import annotations

import hmac
import json

from echodrive.deploy.dashboard.controls import Mode, Request

MAX_MESSAGE_BYTES = 512  # [bytes] the largest control message (a drive command is ~80)
MAX_DUTY_PERMILLE = 1000  # [permille] the wire's full duty
_FIELDS = {
    "drive": {"left", "right"},
    "mode": {"mode"},
    "estop": set(),
    "clear_estop": set(),
}
_MODES = {m.name.lower(): m for m in Mode}


class Refused(ValueError):
    """A control message that is not acted on; ``reason`` is one word for the counters."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def _int(value, name: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise Refused("bad_field", f"{name} must be an integer {low}..{high}")
    return value


def parse_request(raw: str | bytes, token: str, last_seq: int) -> tuple[int, Request]:
    """Check one message against the token and the connection's last ``seq``; (seq, request).

    Raises:
        Refused: the message is not acted on (its ``reason`` says why).
    """
    if len(raw) > MAX_MESSAGE_BYTES:
        raise Refused("oversized", f"{len(raw)} bytes, at most {MAX_MESSAGE_BYTES}")
    try:
        msg = json.loads(raw)
    except (ValueError, UnicodeDecodeError, RecursionError):
        raise Refused("not_json") from None
    if not isinstance(msg, dict):
        raise Refused("not_json", "not an object")
    given = msg.get("token")
    if not isinstance(given, str) or not hmac.compare_digest(given.encode(), token.encode()):
        raise Refused("bad_token")
    seq = _int(msg.get("seq"), "seq", 0, 2**53)
    if seq <= last_seq:
        raise Refused("out_of_order", f"seq {seq} after {last_seq}")
    kind = msg.get("type")
    if not isinstance(kind, str) or kind not in _FIELDS:
        raise Refused("unknown_type")
    extra = set(msg) - {"token", "seq", "type"} - _FIELDS[kind]
    missing = _FIELDS[kind] - set(msg)
    if extra or missing:
        raise Refused("bad_field", f"unexpected {sorted(extra)}, missing {sorted(missing)}")
    if kind == "drive":
        left = _int(msg["left"], "left", -MAX_DUTY_PERMILLE, MAX_DUTY_PERMILLE)
        right = _int(msg["right"], "right", -MAX_DUTY_PERMILLE, MAX_DUTY_PERMILLE)
        return seq, Request("drive", left_permille=left, right_permille=right)
    if kind == "mode":
        mode = msg["mode"]
        if not isinstance(mode, str) or mode not in _MODES:
            raise Refused("bad_field", f"mode must be one of {sorted(_MODES)}")
        return seq, Request("mode", mode=_MODES[mode])
    return seq, Request(kind)
