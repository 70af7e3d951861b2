"""One fault, one counter name: serial and CAN count what they reject the same way.

The host's links and the emulated device both read their decoders through
:class:`~echodrive.firmware_bridge.codec.counters.DecoderCounters`, and the
HIL summary reads the device's under those names, so a corrupted command is
``commands_bad_at_device`` on either wire.
"""

from __future__ import annotations

import os
import time

import can
import pytest
import serial

from echodrive.firmware_bridge.codec.can_codec import CanDecoder, CanEncoder, Node, frame_crc
from echodrive.firmware_bridge.codec.cobs import cobs_decode
from echodrive.firmware_bridge.codec.counters import DecoderCounters
from echodrive.firmware_bridge.codec.serial_codec import (
    Reject,
    check_frame,
    encode,
    frame_from_body,
)
from echodrive.firmware_bridge.codec.serial_decoder import FrameDecoder
from echodrive.firmware_bridge.device.config import EmulatorConfig
from echodrive.firmware_bridge.device.emulator import DeviceEmulator
from echodrive.firmware_bridge.host import open_link
from echodrive.firmware_bridge.messages import MotorCommand, SensorFrame
from echodrive.firmware_bridge.wire import LinkKind
from echodrive.hil.run import merge_summaries

SWEEP = SensorFrame((100, 200, 300, 400, 500, 600, 0xFFFF), (0,) * 6 + (1,), 1234, 0)
COMMAND = MotorCommand(0, 500, 500, answers_seq=0)
ONE_CRC_ERROR = DecoderCounters(crc_errors=1, frames_rejected=1)


def corrupted_serial(message) -> bytes:
    """``message``'s frame with one flipped bit that leaves COBS intact: a CRC error."""
    frame = encode(message)
    for i in range(len(frame) - 1):
        damaged = bytearray(frame)
        damaged[i] ^= 0x01
        if check_frame(bytes(damaged[:-1])) == (Reject.CRC, "CRC mismatch"):
            return bytes(damaged)
    raise AssertionError("no single-bit CRC error found")


def unknown_motion_serial() -> bytes:
    """COMMAND with action code 9: a good CRC around a code that is no Motion."""
    body = bytearray(cobs_decode(encode(COMMAND)[:-1])[:-2])
    body[3] = 9
    return frame_from_body(bytes(body))


def unknown_motion_can() -> list[can.Message]:
    """COMMAND with action code 9 in the DBC's 4-bit field, CRC-8 recomputed. Its
    alive counter is 15, so that the good command after it (counter 0) is the next."""
    (frame,) = CanEncoder(Node.HOST).encode(COMMAND)
    frame.data[1] = 15 | 9 << 4
    frame.data[0] = frame_crc(frame.arbitration_id, frame.data)
    return [frame]


def corrupted_can(encoder: CanEncoder, message) -> list[can.Message]:
    frames = encoder.encode(message)
    frames[0].data[5] ^= 0x80  # the CRC-8 catches it
    return frames


def errors_only(counters: DecoderCounters) -> DecoderCounters:
    """The receive-error part of a link's or decoder's counters, without the
    serial-only byte count (a CAN frame is dropped whole, not by the byte)."""
    names = set(DecoderCounters.__dataclass_fields__) - {"bytes_discarded"}
    return DecoderCounters(**{name: getattr(counters, name) for name in names})


def test_decoders_count_one_corrupted_frame_under_the_same_names():
    serial_decoder = FrameDecoder()
    assert serial_decoder.feed(corrupted_serial(COMMAND) + encode(COMMAND)) == [COMMAND]
    can_decoder = CanDecoder(Node.DEVICE)
    encoder = CanEncoder(Node.HOST)
    for frame in corrupted_can(encoder, COMMAND) + encoder.encode(COMMAND):
        can_decoder.feed(frame)
    serial_counts = errors_only(serial_decoder.stats.counters())
    assert serial_counts == errors_only(can_decoder.stats.counters()) == ONE_CRC_ERROR


def test_host_links_count_one_corrupted_sweep_under_the_same_names(pty_pair, request):
    master, path = pty_pair
    with open_link(f"serial:{path}") as link:
        os.write(master, corrupted_serial(SWEEP) + encode(SWEEP))
        assert link.recv(timeout=2.0) == SWEEP
        serial_counts = errors_only(link.counters)
    channel = f"parity-{request.node.name}-{os.getpid()}"
    device_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        encoder = CanEncoder(Node.DEVICE)
        with open_link(f"can:virtual:{channel}") as link:
            for frame in corrupted_can(encoder, SWEEP) + encoder.encode(SWEEP):
                device_bus.send(frame)
            assert link.recv(timeout=2.0) == SWEEP
            can_counts = errors_only(link.counters)
    finally:
        device_bus.shutdown()
    assert serial_counts == can_counts == ONE_CRC_ERROR


RUNTIME_SUMMARY = {  # the figures merge_summaries takes from the runtime, all zero here
    "cycles": 0, "frames_received": 0, "frames_lost": 0, "crc_errors": 0,
    "framing_errors": 0, "watchdog_trips": [], "reconnects": [],
    "latency_us_p50": None, "latency_us_p99": None,
}  # fmt: skip


#: Host -> device damage, per wire: what the host writes instead of one good command.
BAD_COMMAND = {
    (LinkKind.SERIAL, "crc"): lambda: corrupted_serial(COMMAND),
    (LinkKind.SERIAL, "framing"): lambda: b"\x05\x01\x02\x00",  # COBS code past the end
    (LinkKind.CAN_VIRTUAL, "crc"): lambda: corrupted_can(CanEncoder(Node.HOST), COMMAND),
    (LinkKind.CAN_VIRTUAL, "framing"): lambda: [  # a command frame with DLC 4, not 8
        can.Message(arbitration_id=CanEncoder(Node.HOST).encode(COMMAND)[0].arbitration_id,
                    is_extended_id=False, data=b"\x00\x01\x02\x03")
    ],
    (LinkKind.SERIAL, "motion"): unknown_motion_serial,
    (LinkKind.CAN_VIRTUAL, "motion"): unknown_motion_can,
}  # fmt: skip
EXPECTED = {
    "crc": ONE_CRC_ERROR,
    "framing": DecoderCounters(framing_errors=1, frames_rejected=1),
    "motion": DecoderCounters(other_errors=1, unknown_motions=1, frames_rejected=1),
}


def _send_to_device(emu: DeviceEmulator, kind: LinkKind, fault: str) -> None:
    """A host writes one damaged and one good command; the device reads both."""
    bad = BAD_COMMAND[kind, fault]()
    if kind is LinkKind.SERIAL:
        host = serial.Serial(emu.path, 115200, timeout=0)
        try:
            host.write(bad + encode(COMMAND))
            _poll_until_command(emu)
        finally:
            host.close()
        return
    bus = can.Bus(interface="virtual", channel=emu.path, receive_own_messages=False)
    try:
        for frame in [*bad, *CanEncoder(Node.HOST).encode(COMMAND)]:
            bus.send(frame)
        _poll_until_command(emu)
    finally:
        bus.shutdown()


def _poll_until_command(emu: DeviceEmulator) -> None:
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        if any(type(m) is MotorCommand for m in emu.transport.poll(0.05)):
            return
    raise AssertionError("the device never received the good command")


@pytest.mark.parametrize("fault", ["crc", "framing", "motion"])
@pytest.mark.parametrize("kind", [LinkKind.SERIAL, LinkKind.CAN_VIRTUAL])
def test_a_damaged_command_is_one_bad_command_at_the_device_on_either_wire(kind, fault, tmp_path):
    """An unknown motion code (9) too: one ``unknown_motions`` on either wire, the
    name the emulator's summary shares with DEVICE_STATUS (the firmware's included)."""
    port = f"parity-dev-{os.getpid()}" if kind is LinkKind.CAN_VIRTUAL else None
    with DeviceEmulator(EmulatorConfig(link_kind=kind, port=port)) as emu:
        _send_to_device(emu, kind, fault)
        summary = emu.summary()
    assert errors_only(DecoderCounters(**summary["rx_errors"])) == EXPECTED[fault]
    assert summary["bad_frames_received"].get("unknown_motions", 0) == (fault == "motion")
    merged = merge_summaries(summary, RUNTIME_SUMMARY, 0.0, tmp_path)
    assert merged["frames"]["commands_bad_at_device"] == 1
