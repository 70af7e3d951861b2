"""The serial link over a pty: round trips, counters, timeouts, unplugging, bad input."""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time

import pytest

from echodrive.errors import ConfigError, LinkError, ProtocolError
from echodrive.firmware_bridge.codec.serial_codec import encode
from echodrive.firmware_bridge.codec.serial_decoder import FrameDecoder
from echodrive.firmware_bridge.host import open_link
from echodrive.firmware_bridge.messages import DeviceStatus, Heartbeat, MotorCommand, SensorFrame


def sensor_frame(seq: int, first_mm: int = 100) -> SensorFrame:
    return SensorFrame((first_mm, 200, 300, 400, 500, 600, 0xFFFF), (0,) * 6 + (1,), 1234, seq)


STATUS = DeviceStatus(0x0103, 0, 0, 2, 1, 42)


def test_busy_port_is_a_link_error_saying_another_program_has_it(pty_pair):
    _, path = pty_pair
    with open_link(f"serial:{path}"), pytest.raises(LinkError, match="busy"):
        open_link(f"serial:{path}")


# -- serial link over a pty -------------------------------------------------------------


class TinySerialDevice:
    """Answers each MotorCommand with a SensorFrame whose first range encodes answers_seq."""

    def __init__(self, master: int) -> None:
        self.master = master
        self.received: list = []
        self.decoder = FrameDecoder()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._seq = 0

    def __enter__(self) -> TinySerialDevice:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.master], [], [], 0.02)
                data = os.read(self.master, 4096) if ready else b""
            except OSError:
                return  # the test closed the master: device unplugged
            for message in self.decoder.feed(data):
                self.received.append(message)
                if isinstance(message, MotorCommand):
                    answer = sensor_frame(self._seq, 100 + message.answers_seq)
                    self._seq = (self._seq + 1) % 256
                    self.write(encode(answer))


def test_serial_link_round_trips_commands_and_sensor_frames(pty_pair):
    master, path = pty_pair
    with TinySerialDevice(master) as device, open_link(f"serial:{path}?baud=115200") as link:
        device.write(encode(STATUS) + encode(Heartbeat(5)))
        for answers in range(3):
            link.send(MotorCommand(0, 500, 500, answers_seq=answers, seq=99))
            frame = link.recv(timeout=2.0)
            assert frame is not None and frame.ranges_mm[0] == 100 + answers
        link.heartbeat()
        deadline = time.monotonic() + 2.0
        while len(device.received) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        counters = link.counters
    assert link.last_status == STATUS
    assert link.last_heartbeat == Heartbeat(5)
    # The link numbers each message type on its own, ignoring the caller's seq.
    assert [m.seq for m in device.received if isinstance(m, MotorCommand)] == [0, 1, 2]
    assert [type(m) for m in device.received][-1] is Heartbeat
    assert device.received[-1].seq == 0
    assert (counters.messages_sent, counters.sensor_frames) == (4, 3)
    assert (counters.statuses_received, counters.heartbeats_received) == (1, 1)
    assert counters.messages_received == 5


def test_serial_link_counts_garbage_and_corrupt_frames(pty_pair):
    master, path = pty_pair
    good = encode(sensor_frame(0))
    corrupt = bytearray(encode(sensor_frame(1)))
    corrupt[5] ^= 0x01
    with open_link(f"serial:{path}") as link:
        os.write(master, b"\x01\x02garbage\x00" + bytes(corrupt) + good)
        assert link.recv(timeout=2.0) == sensor_frame(0)
        counters = link.counters
    assert counters.framing_errors + counters.crc_errors == 2
    assert counters.bytes_discarded > 0


def test_recv_returns_none_after_about_the_timeout(pty_pair):
    _, path = pty_pair
    with open_link(f"serial:{path}") as link:
        start = time.monotonic()
        assert link.recv(timeout=0.2) is None
        elapsed = time.monotonic() - start
        assert link.recv(timeout=0.0) is None
        assert link.counters.recv_timeouts == 2
    assert 0.2 <= elapsed < 2.0


def test_endless_garbage_cannot_hold_recv_past_its_deadline(pty_pair):
    master, path = pty_pair
    stop = threading.Event()

    def babble() -> None:
        while not stop.is_set():
            with contextlib.suppress(BlockingIOError):
                os.write(master, b"\x55" * 512)
            time.sleep(0.001)

    os.set_blocking(master, False)
    writer = threading.Thread(target=babble, daemon=True)
    with open_link(f"serial:{path}") as link:
        writer.start()
        try:
            start = time.monotonic()
            assert link.recv(timeout=0.2) is None
            elapsed = time.monotonic() - start
        finally:
            stop.set()
            writer.join(timeout=5)
        assert link.counters.bytes_discarded > 0
    assert 0.2 <= elapsed < 2.0


def test_pyserial_url_loopback_counts_heartbeats_and_unexpected_messages():
    with open_link("serial:loop://?baud=9600") as link:
        link.heartbeat()
        link.send(MotorCommand(1, 0, 0, answers_seq=3))
        assert link.recv(timeout=0.2) is None  # what comes back is not a SensorFrame
        counters = link.counters
        assert link.last_heartbeat is not None and link.last_heartbeat.seq == 0
    assert counters.heartbeats_received == 1
    assert counters.unexpected_received == 1
    assert counters.messages_received == 2 and counters.sensor_frames == 0


def test_unplugged_serial_device_makes_recv_and_send_raise_link_error(pty_pair):
    master, path = pty_pair
    link = open_link(f"serial:{path}")
    os.close(master)  # the device vanishes
    with pytest.raises(LinkError, match="went away"):
        link.recv(timeout=1.0)
    assert link.closed
    with pytest.raises(LinkError, match="closed"):
        link.send(MotorCommand(1, 0, 0, 0))
    link.close()


def test_device_that_stops_reading_makes_send_fail_instead_of_hang(pty_pair):
    _, path = pty_pair  # nobody ever reads the master: the pty buffer fills up
    link = open_link(f"serial:{path}")
    with pytest.raises(LinkError, match="not reading"):
        for _ in range(100_000):
            link.send(MotorCommand(0, 0, 0, 0), timeout=0.05)
    assert link.closed
    assert 0 < link.counters.messages_sent < 100_000


def test_close_is_idempotent_and_a_closed_link_refuses_work(pty_pair):
    _, path = pty_pair
    link = open_link(f"serial:{path}")
    with link:
        assert not link.closed
    assert link.closed
    link.close()
    link.close()
    with pytest.raises(LinkError, match="closed"):
        link.recv(timeout=0.1)
    with open_link(f"serial:{path}") as again:  # the port was really released
        assert not again.closed


def test_send_rejects_bad_messages_and_timeouts(pty_pair):
    _, path = pty_pair
    with open_link(f"serial:{path}") as link:
        with pytest.raises(ProtocolError):
            link.send("FORWARD")
        with pytest.raises(ProtocolError):
            link.send(MotorCommand(0, 5000, 0, 0))
        with pytest.raises(ConfigError, match="timeout"):
            link.recv(timeout=-1)
        assert not link.closed  # bad input does not kill the link
        assert link.counters.messages_sent == 0


# -- arming the device --------------------------------------------------------------------


def _status(watchdog: int, reset_cause: int = 1) -> bytes:
    return encode(DeviceStatus(0x0200, 0, watchdog, 0, 0, 0, reset_cause=reset_cause))


def _stops(decoder: FrameDecoder, master: int) -> list[MotorCommand]:
    """The STOPs the host wrote so far (read from the device's side)."""
    time.sleep(0.05)
    data = os.read(master, 4096) if select.select([master], [], [], 0.2)[0] else b""
    return [m for m in decoder.feed(data) if isinstance(m, MotorCommand) and m.action == 1]


def test_arm_sends_stop_again_while_the_device_boots_and_records_a_later_reset(pty_pair, caplog):
    master, path = pty_pair
    decoder = FrameDecoder()
    with open_link(f"serial:{path}") as link:
        link.arm()
        assert len(_stops(decoder, master)) == 1  # the first thing the host sends
        # A greeting sent before the STOP arrived says DISARMED: no hurry yet.
        os.write(master, _status(3))
        assert link.recv(timeout=0.2) is None and _stops(decoder, master) == []
        # Sweeping while still DISARMED: that STOP came while it was booting; again.
        os.write(master, encode(sensor_frame(4)))
        assert link.recv(timeout=2.0) == sensor_frame(4)
        (again,) = _stops(decoder, master)
        assert again.answers_seq == 4
        os.write(master, _status(0) + encode(sensor_frame(5)))  # ARMED: done
        assert link.recv(timeout=2.0) is not None
        assert _stops(decoder, master) == [] and link.take_device_resets() == []
        # DISARMED again with a watchdog reset: unasked, recorded once, logged, not re-armed.
        with caplog.at_level("WARNING"):
            os.write(master, _status(3, 8) + encode(sensor_frame(0)) + _status(3, 8))
            assert link.recv(timeout=2.0) is not None
            link.recv(timeout=0.2)
        (reset,) = link.take_device_resets()
        assert reset.cause_names == "watchdog" and reset.at_s > 0
        assert link.take_device_resets() == []
        assert _stops(decoder, master) == []
        assert "the device reset (watchdog)" in caplog.text


def test_a_link_that_never_armed_reports_no_resets(pty_pair):
    master, path = pty_pair
    with open_link(f"serial:{path}") as link:
        os.write(master, _status(0) + _status(3, 8) + encode(sensor_frame(1)))
        assert link.recv(timeout=2.0) is not None
        assert link.take_device_resets() == []
