"""The live page's say in the next command: e-stop wins and latches, pause stops, manual
drive is capped and dies after 300 ms; its messages are refused unless fully right."""

from __future__ import annotations

import json

import pytest

from echodrive.deploy.dashboard.controls import Controls, Mode, Request
from echodrive.deploy.dashboard.protocol import MAX_MESSAGE_BYTES, Refused, parse_request
from echodrive.layout import Motion

POLICY_CMD = (int(Motion.FORWARD), 500, 500)
STOP = (int(Motion.STOP), 0, 0)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _controls(**kwargs):
    clock = Clock()
    trim = lambda left, right: (round(left * 0.9), -right)  # noqa: E731  a trimmed, inverted right motor
    return Controls(400, trim, clock=clock, **kwargs), clock


def test_policy_mode_passes_the_loops_command_through():
    controls, _ = _controls()
    assert controls.command(*POLICY_CMD) == POLICY_CMD
    assert controls.take_events() == []


def test_estop_wins_in_every_mode_latches_and_clears_to_paused():
    controls, _ = _controls()
    for mode in Mode:
        controls.request(Request("mode", mode=mode))
        controls.request(Request("estop"))
        controls.request(Request("drive", left_permille=300, right_permille=300))
        controls.request(Request("mode", mode=Mode.POLICY))  # a mode switch does not clear it
        assert controls.command(*POLICY_CMD) == STOP
        controls.request(Request("clear_estop"))
        assert controls.mode == Mode.PAUSED and controls.command(*POLICY_CMD) == STOP
    kinds = [kind for kind, _ in controls.take_events()]
    assert kinds.count("estop") == 2 * len(Mode)


def test_paused_sends_stop():
    controls, _ = _controls()
    controls.request(Request("mode", mode=Mode.PAUSED))
    assert controls.command(*POLICY_CMD) == STOP
    assert controls.take_events() == [("mode", {"from": "policy", "to": "paused"})]


def test_manual_drive_is_capped_trimmed_and_dies_after_the_dead_man():
    controls, clock = _controls()
    assert controls.command(*POLICY_CMD) == POLICY_CMD
    controls.request(Request("drive", left_permille=900, right_permille=900))  # not in manual
    controls.request(Request("mode", mode=Mode.MANUAL))
    assert controls.command(*POLICY_CMD) == STOP  # manual, but no command yet
    controls.request(Request("drive", left_permille=900, right_permille=-1000))
    assert controls.command(*POLICY_CMD) == (int(Motion.MANUAL), 360, 400)  # cap 400, trim
    clock.t += 0.29
    assert controls.command(*POLICY_CMD)[0] == Motion.MANUAL
    clock.t += 0.02  # 310 ms old
    assert controls.command(*POLICY_CMD) == STOP
    controls.request(Request("drive", left_permille=100, right_permille=100))
    assert controls.command(*POLICY_CMD)[0] == Motion.MANUAL
    controls.page_lost()  # the page closed: no waiting for the dead man
    assert controls.command(*POLICY_CMD) == STOP


def _msg(**fields) -> str:
    return json.dumps({"token": "t" * 20, "seq": 5, **fields})


def test_a_well_formed_message_is_parsed():
    assert parse_request(_msg(type="drive", left=-300, right=200), "t" * 20, 4) == (
        5,
        Request("drive", left_permille=-300, right_permille=200),
    )
    assert parse_request(_msg(type="mode", mode="manual"), "t" * 20, 4)[1].mode == Mode.MANUAL
    assert parse_request(_msg(type="estop"), "t" * 20, -1)[1].kind == "estop"


@pytest.mark.parametrize(
    ("raw", "reason"),
    [
        ("{", "not_json"),
        ("[1, 2]", "not_json"),
        ("\udcff", "not_json"),
        ("x" * (MAX_MESSAGE_BYTES + 1), "oversized"),
        (json.dumps({"seq": 5, "type": "estop"}), "bad_token"),
        (json.dumps({"token": "t" * 19, "seq": 5, "type": "estop"}), "bad_token"),
        (json.dumps({"token": 7, "seq": 5, "type": "estop"}), "bad_token"),
        (_msg(type="estop", seq=4), "out_of_order"),
        (_msg(type="estop", seq=True), "bad_field"),
        (_msg(type="fly"), "unknown_type"),
        (_msg(type="drive", left=1001, right=0), "bad_field"),
        (_msg(type="drive", left=1.5, right=0), "bad_field"),
        (_msg(type="drive", left=0), "bad_field"),
        (_msg(type="drive", left=0, right=0, turbo=1), "bad_field"),
        (_msg(type="mode", mode="autopilot"), "bad_field"),
        ("[" * 100_000, "oversized"),
    ],
)
def test_a_bad_message_is_refused_with_its_reason(raw, reason):
    with pytest.raises(Refused) as info:
        parse_request(raw, "t" * 20, 4)
    assert info.value.reason == reason
