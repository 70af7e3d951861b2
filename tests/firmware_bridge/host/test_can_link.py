"""The CAN link: on python-can's virtual bus, over slcan to another process, on SocketCAN."""

from __future__ import annotations

import os
import select
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from echodrive.errors import LinkError
from echodrive.firmware_bridge.codec.can_codec import CanDecoder, CanEncoder, Node
from echodrive.firmware_bridge.host import open_link
from echodrive.firmware_bridge.messages import DeviceStatus, Heartbeat, MotorCommand, SensorFrame

REPO = Path(__file__).resolve().parents[3]


def sensor_frame(seq: int, first_mm: int = 100) -> SensorFrame:
    return SensorFrame((first_mm, 200, 300, 400, 500, 600, 0xFFFF), (0,) * 6 + (1,), 1234, seq)


STATUS = DeviceStatus(0x0103, 0, 0, 2, 1, 42)


# -- CAN on python-can's virtual bus -------------------------------------------------


@pytest.fixture
def virtual_device(request):
    channel = f"test-{request.node.name}-{os.getpid()}"
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        yield channel, bus
    finally:
        bus.shutdown()


def send_all(bus: can.BusABC, frames) -> None:
    for frame in frames:
        bus.send(frame)


def test_can_link_round_trip_on_a_virtual_bus(virtual_device):
    channel, device_bus = virtual_device
    encoder, decoder = CanEncoder(Node.DEVICE), CanDecoder(Node.DEVICE)
    with open_link(f"can:virtual:{channel}") as link:
        send_all(device_bus, encoder.encode(STATUS) + encoder.encode(Heartbeat(7)))
        send_all(device_bus, encoder.encode(sensor_frame(0)))
        assert link.recv(timeout=2.0) == sensor_frame(0)
        assert link.last_status == STATUS and link.last_heartbeat == Heartbeat(7)
        link.send(MotorCommand(2, 300, 700, answers_seq=0))
        link.heartbeat()
        got = [decoder.feed(device_bus.recv(2.0)) for _ in range(2)]
        counters = link.counters
    assert got[0] == MotorCommand(2, 300, 700, answers_seq=0, seq=0)
    assert isinstance(got[1], Heartbeat) and got[1].uptime_ms < 10_000
    assert (counters.messages_sent, counters.messages_received, counters.sensor_frames) == (2, 3, 1)


def test_can_link_counts_a_corrupted_frame_and_drops_that_sweep(virtual_device):
    channel, device_bus = virtual_device
    encoder = CanEncoder(Node.DEVICE)
    with open_link(f"can:virtual:{channel}") as link:
        bad = encoder.encode(sensor_frame(0))
        bad[1].data[5] ^= 0x80
        send_all(device_bus, bad + encoder.encode(sensor_frame(1)))
        assert link.recv(timeout=2.0) == sensor_frame(1)
        counters = link.counters
    assert counters.crc_errors == 1
    assert counters.incomplete_messages == 1


def test_can_link_recv_times_out_and_close_is_idempotent(virtual_device):
    channel, _ = virtual_device
    link = open_link(f"can:virtual:{channel}")
    start = time.monotonic()
    assert link.recv(timeout=0.15) is None
    assert 0.15 <= time.monotonic() - start < 2.0
    link.close()
    link.close()
    assert link.closed
    with pytest.raises(LinkError, match="closed"):
        link.heartbeat()


def test_recv_poll_drains_a_status_queued_before_the_sensor_frame(virtual_device):
    channel, device_bus = virtual_device
    encoder = CanEncoder(Node.DEVICE)
    with open_link(f"can:virtual:{channel}") as link:
        send_all(device_bus, encoder.encode(STATUS) + encoder.encode(sensor_frame(0)))
        time.sleep(0.05)
        assert link.recv(timeout=0.0) == sensor_frame(0)
        assert link.last_status == STATUS


def test_a_flood_of_heartbeats_cannot_hold_recv_past_its_deadline(virtual_device):
    channel, device_bus = virtual_device
    encoder = CanEncoder(Node.DEVICE)
    flood = 5000
    with open_link(f"can:virtual:{channel}") as link:
        for uptime_ms in range(flood):
            send_all(device_bus, encoder.encode(Heartbeat(uptime_ms)))
        assert link.recv(timeout=0.01) is None
        assert 0 < link.counters.heartbeats_received < flood


# -- CAN over slcan across two processes --------------------------------------------

SLCAN_RESPONDER = r"""
import os, sys
from echodrive.firmware_bridge.codec.can_codec import CanDecoder, CanEncoder, Node
from echodrive.firmware_bridge.device.slcan_adapter import SlcanDevice
from echodrive.firmware_bridge.messages import DeviceStatus, Heartbeat, MotorCommand, SensorFrame

master, slave = os.openpty()
print(os.ttyname(slave), flush=True)
device = SlcanDevice(master)
encoder, decoder = CanEncoder(Node.DEVICE), CanDecoder(Node.DEVICE)
seq = 0
while True:
    for frame in device.poll(0.05):
        message = decoder.feed(frame)
        if isinstance(message, MotorCommand):
            reply = [SensorFrame((100 + message.answers_seq,) + (1000,) * 6, (0,) * 7, seq, seq)]
            seq = (seq + 1) % 256
        elif isinstance(message, Heartbeat):
            reply = [Heartbeat(message.uptime_ms), DeviceStatus(0x0100, 0, 0, 0, 0, 3)]
        else:
            continue
        for out in reply:
            for can_frame in encoder.encode(out):
                device.send(can_frame)
"""


def _first_line(proc: subprocess.Popen, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    line = b""
    while not line.endswith(b"\n"):
        remaining = deadline - time.monotonic()
        ready, _, _ = select.select([proc.stdout], [], [], max(0.0, remaining))
        if not ready:
            raise AssertionError(f"responder printed no path within {timeout} s")
        chunk = os.read(proc.stdout.fileno(), 1)
        if not chunk:
            raise AssertionError(f"responder exited: {proc.stderr.read().decode()}")
        line += chunk
    return line.decode().strip()


def test_slcan_link_talks_to_an_adapter_in_another_process():
    proc = subprocess.Popen(
        [sys.executable, "-c", SLCAN_RESPONDER],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=REPO,
    )
    link = None
    try:
        path = _first_line(proc, timeout=30.0)
        link = open_link(f"can:slcan:{path}?bitrate=500000")
        for answers in range(3):
            link.send(MotorCommand(0, 500, 500, answers_seq=answers))
            frame = link.recv(timeout=5.0)
            assert frame is not None and frame.ranges_mm[0] == 100 + answers
        link.heartbeat()
        deadline = time.monotonic() + 5.0
        while link.last_status is None and time.monotonic() < deadline:
            link.recv(timeout=0.05)
        assert link.last_status == DeviceStatus(0x0100, 0, 0, 0, 0, 3)
        assert link.counters.heartbeats_received == 1
        assert link.counters.crc_errors == link.counters.alive_errors == 0
        proc.kill()  # the adapter is unplugged: its pty goes away
        proc.wait(timeout=10)
        with pytest.raises(LinkError, match="went away"):
            link.recv(timeout=2.0)
        assert link.closed
    finally:
        if link is not None:
            link.close()
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        proc.stdout.close()
        proc.stderr.close()


# -- SocketCAN -------------------------------------------------------------------------

VCAN = "vcan0"


@pytest.mark.skipif(
    not Path(f"/sys/class/net/{VCAN}").exists(),
    reason=f"no {VCAN} interface (sudo modprobe vcan && sudo ip link add dev {VCAN} type vcan "
    f"&& sudo ip link set up {VCAN}); SocketCAN is tested where one exists",
)
def test_socketcan_link_round_trip_on_vcan():
    device_bus = can.Bus(interface="socketcan", channel=VCAN)
    try:
        encoder, decoder = CanEncoder(Node.DEVICE), CanDecoder(Node.DEVICE)
        with open_link(f"can:socketcan:{VCAN}") as link:
            send_all(device_bus, encoder.encode(sensor_frame(4)))
            assert link.recv(timeout=2.0) == sensor_frame(4)
            link.send(MotorCommand(1, 0, 0, answers_seq=4))
            assert decoder.feed(device_bus.recv(2.0)) == MotorCommand(1, 0, 0, 4, seq=0)
    finally:
        device_bus.shutdown()
