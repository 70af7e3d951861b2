"""Which commands a device obeys (docs/protocol.md, "Device requirements"), and the
emulator's step budget that leaves no sweep unanswered at the end of a run."""

from __future__ import annotations

import json
import time
from importlib import resources

import pytest
import serial

from echodrive.firmware_bridge.codec.serial_codec import encode
from echodrive.firmware_bridge.codec.serial_decoder import FrameDecoder
from echodrive.firmware_bridge.device.commands import CommandFilter, Verdict
from echodrive.firmware_bridge.device.config import EmulatorConfig, Mode
from echodrive.firmware_bridge.device.emulator import LINGER_S, DeviceEmulator
from echodrive.firmware_bridge.messages import MotorCommand, SensorFrame
from echodrive.layout import Action, Motion

FORWARD, STOP = int(Action.FORWARD), int(Action.STOP)
COMMAND_RULE = json.loads(
    resources.files("echodrive.firmware_bridge.codec").joinpath("test_vectors.json").read_text()
)["command_rule"]


def cmd(action: int, answers: int, seq: int, duty: tuple[int, int] = (500, 500)) -> MotorCommand:
    return MotorCommand(action, *duty, answers_seq=answers, seq=seq)


@pytest.mark.parametrize("scenario", COMMAND_RULE["scenarios"], ids=lambda s: s["name"])
def test_command_rule_vector_gives_its_verdicts(scenario):
    """The vectors a third party's device checks its command rule against."""
    f = CommandFilter()
    verdicts = []
    for step in scenario["steps"]:
        if "sweep_sent" in step:
            f.sent(step["sweep_sent"])
        else:
            verdicts.append(f.judge(MotorCommand(**step["command"])).value)
    assert verdicts == [step["verdict"] for step in scenario["steps"] if "command" in step]


def test_command_rule_vectors_reach_every_verdict():
    verdicts = {
        step["verdict"]
        for s in COMMAND_RULE["scenarios"]
        for step in s["steps"]
        if "verdict" in step
    }
    assert verdicts == {v.value for v in Verdict}


def test_stop_is_always_applied_and_means_zero_duty():
    f = CommandFilter()
    assert f.judge(cmd(STOP, 0, 0, (300, 300))) is Verdict.APPLY  # before any frame, too
    f.sent(10)
    assert f.judge(cmd(STOP, 200, 0)) is Verdict.APPLY  # stale and repeated: still applied
    assert f.judge(cmd(STOP, 200, 0)) is Verdict.APPLY
    assert CommandFilter.duty(cmd(STOP, 10, 1, (300, 300))) == (0, 0)


def test_no_motion_is_obeyed_before_the_stop_that_arms_the_device():
    f = CommandFilter()
    f.sent(0)
    for motion in (FORWARD, *range(2, 8)):  # every Motion but STOP
        assert f.judge(cmd(motion, 0, motion)) is Verdict.DISARMED
    assert f.judge(cmd(STOP, 200, 9)) is Verdict.APPLY and f.armed
    assert f.judge(cmd(int(Motion.SPIN_LEFT), 0, 10, (-200, 200))) is Verdict.APPLY
    assert CommandFilter.duty(cmd(int(Motion.MANUAL), 0, 11, (-1000, 350))) == (-1000, 350)


def test_other_actions_need_a_current_frame_and_a_new_seq():
    f = CommandFilter()
    f.judge(cmd(STOP, 0, 99))  # armed
    assert f.judge(cmd(FORWARD, 0, 0)) is Verdict.STALE  # no frame sent yet
    f.sent(255)
    f.sent(0)  # the latest frame; 255 is the one before (mod 256)
    assert f.judge(cmd(FORWARD, 254, 5)) is Verdict.STALE  # two sweeps old
    assert f.judge(cmd(FORWARD, 255, 5)) is Verdict.APPLY  # one behind: still current
    assert f.judge(cmd(FORWARD, 0, 5)) is Verdict.REPEAT  # the same seq again
    assert f.judge(cmd(FORWARD, 0, 6)) is Verdict.APPLY
    lockstep = CommandFilter(max_answer_age=0)
    lockstep.judge(cmd(STOP, 0, 99))
    lockstep.sent(7)
    assert lockstep.judge(cmd(FORWARD, 6, 0)) is Verdict.STALE
    assert lockstep.judge(cmd(FORWARD, 7, 0)) is Verdict.APPLY


class _Host:
    """pyserial and the reference decoder on the emulator's pty."""

    def __init__(self, path: str) -> None:
        self.port = serial.Serial(path, 250000, timeout=0.02)
        self.decoder = FrameDecoder()
        self.seq = 0
        self.send(STOP, 0)  # arm the device, as the runtime does on connecting

    def frame(self, timeout_s: float = 10.0) -> SensorFrame:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for m in self.decoder.feed(self.port.read(max(1, self.port.in_waiting))):
                if type(m) is SensorFrame:
                    return m
        raise AssertionError("no sensor frame")

    def latest(self) -> SensorFrame:
        """The newest sensor frame: the first to come, then any already behind it."""
        newest = self.frame()
        for m in self.decoder.feed(self.port.read(4096)):
            if type(m) is SensorFrame:
                newest = m
        return newest

    def send(self, action: int, answers: int, duty=(500, 500)) -> None:
        self.port.write(encode(MotorCommand(action, *duty, answers, self.seq)))
        self.seq = (self.seq + 1) & 0xFF


def test_lockstep_obeys_a_stop_out_of_turn_without_stepping_the_world():
    emu = DeviceEmulator(EmulatorConfig(mode=Mode.LOCKSTEP, reply_timeout_s=2.0))
    host = _Host(emu.path)
    emu.start()
    try:
        for _ in range(3):
            host.send(FORWARD, host.frame().seq)
        pending = host.frame()
        host.send(STOP, (pending.seq - 1) & 0xFF)  # the host's exit or watchdog STOP
        deadline = time.monotonic() + 5
        while emu._duty != (0, 0) and time.monotonic() < deadline:
            time.sleep(0.01)
        frames = emu.summary()["frames"]
        assert emu._duty == (0, 0) and frames["world_steps"] == 3  # obeyed, not an answer
        host.send(FORWARD, pending.seq)  # the real answer still steps the world
        host.frame()
        frames = emu.summary()["frames"]
        assert frames["world_steps"] == 4 and frames["commands_applied"] == 6  # arming STOP too
        assert frames["stale_commands"] == 0 and frames["lost_exchanges"] == 0
    finally:
        host.port.close()
        emu.stop()


def test_realtime_ignores_stale_and_repeated_commands_and_counts_them():
    emu = DeviceEmulator(EmulatorConfig(mode=Mode.REALTIME))
    host = _Host(emu.path)
    emu.start()
    try:
        f = host.latest()  # realtime: the device may send the next frame meanwhile (age 1)
        host.send(FORWARD, (f.seq - 2) & 0xFF)  # older than the frame before the latest
        host.port.write(encode(MotorCommand(FORWARD, 500, 500, f.seq, 9)))
        host.port.write(encode(MotorCommand(FORWARD, 300, 700, f.seq, 9)))  # a repeat of 9
        deadline = time.monotonic() + 5
        while emu.summary()["frames"]["commands_received"] < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        frames = emu.summary()["frames"]
        assert (frames["stale_commands"], frames["repeated_commands"]) == (1, 1)
        # Only the first seq 9 was obeyed (500/500; the 300/700 repeat was not).
        assert frames["commands_applied"] == 2 and emu._duty in ((500, 500), (0, 0))
    finally:
        host.port.close()
        emu.stop()


def test_a_step_budget_sends_no_sweep_after_the_last_step_and_takes_the_exit_stop():
    emu = DeviceEmulator(EmulatorConfig(steps=5, reply_timeout_s=2.0))
    host = _Host(emu.path)
    emu.start()
    try:
        for _ in range(5):
            host.send(FORWARD, host.frame().seq)
        assert emu.finished.wait(5)
        host.send(STOP, 4)  # exit STOP, answering the last frame again
        time.sleep(0.3)
        with pytest.raises(AssertionError, match="no sensor frame"):
            host.frame(timeout_s=0.3)  # nothing more was sent
    finally:
        host.port.close()
    emu._thread.join(5)
    assert not emu._thread.is_alive()  # the host left: the device is done
    summary = emu.stop()
    f = summary["frames"]
    assert (f["sensor_frames_sent"], f["world_steps"], f["lost_exchanges"]) == (5, 5, 0)
    assert (f["commands_received"], f["commands_applied"]) == (7, 7)  # the arming STOP too
    assert summary["watchdog"]["trip_count"] == 0


def test_a_host_that_stays_after_the_budget_is_served_on():
    """The lockstep world can step on a STOP that answers the pending frame (the
    host's watchdog STOP after its answer got lost): then the budget is spent
    before the host's count of cycles. A host still there after LINGER_S gets
    its sweeps again instead of waiting for ever."""
    emu = DeviceEmulator(EmulatorConfig(steps=2, reply_timeout_s=2.0))
    host = _Host(emu.path)
    emu.start()
    try:
        host.send(FORWARD, host.frame().seq)
        host.send(STOP, host.frame().seq)  # a STOP naming the pending frame: a world step
        assert emu.finished.wait(5)
        t0 = time.monotonic()
        frame = host.frame(timeout_s=10.0)  # the host stays and waits
        assert time.monotonic() - t0 >= LINGER_S * 0.9 and frame.seq == 2
        host.send(FORWARD, frame.seq)
        host.frame()
    finally:
        host.port.close()
    summary = emu.stop()
    assert summary["frames"]["served_past_budget"] is True
    assert summary["frames"]["world_steps"] == 3
