"""Links: URL parsing, opening errors, serial over a pty, CAN on virtual/slcan/socketcan."""

from __future__ import annotations

import contextlib
import errno
import os
import select
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from echodrive.errors import ConfigError, LinkError, ProtocolError
from echodrive.firmware_bridge import protocol
from echodrive.firmware_bridge.can_codec import CanDecoder, CanEncoder, Node
from echodrive.firmware_bridge.link import (
    CanInterface,
    LinkKind,
    open_error,
    open_link,
    parse_link_url,
)
from echodrive.firmware_bridge.messages import (
    DeviceStatus,
    Heartbeat,
    MotorCommand,
    SensorFrame,
)
from echodrive.firmware_bridge.slcan_device import SlcanDevice, format_frame, parse_frame

REPO = Path(__file__).resolve().parents[2]


def sensor_frame(seq: int, first_mm: int = 100) -> SensorFrame:
    return SensorFrame((first_mm, 200, 300, 400, 500, 600, 0xFFFF), (0,) * 6 + (1,), 1234, seq)


STATUS = DeviceStatus(0x0103, 0, 0, 2, 1, 42)

# -- URLs ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "kind", "interface", "channel", "baud", "bitrate", "settle_s"),
    [
        ("serial:/dev/ttyUSB0?baud=115200", LinkKind.SERIAL, None, "/dev/ttyUSB0", 115200, None, 0),
        ("serial:/dev/ttyUSB0", LinkKind.SERIAL, None, "/dev/ttyUSB0", 115200, None, 0),
        (
            "serial:/dev/ttyAMA0?baud=1000000&settle_s=2",
            LinkKind.SERIAL,
            None,
            "/dev/ttyAMA0",
            1000000,
            None,
            2.0,
        ),
        ("serial:loop://", LinkKind.SERIAL, None, "loop://", 115200, None, 0),
        (
            "can:slcan:/dev/ttyACM0",
            LinkKind.CAN,
            CanInterface.SLCAN,
            "/dev/ttyACM0",
            115200,
            500000,
            0,
        ),
        (
            "can:slcan:/dev/ttyACM0?bitrate=250000&baud=921600",
            LinkKind.CAN,
            CanInterface.SLCAN,
            "/dev/ttyACM0",
            921600,
            250000,
            0,
        ),
        ("can:socketcan:can0", LinkKind.CAN, CanInterface.SOCKETCAN, "can0", None, None, 0),
        ("can:virtual:bench", LinkKind.CAN, CanInterface.VIRTUAL, "bench", None, None, 0),
    ],
)
def test_good_urls_parse_into_their_parts(url, kind, interface, channel, baud, bitrate, settle_s):
    parsed = parse_link_url(url)
    assert (parsed.kind, parsed.interface, parsed.channel) == (kind, interface, channel)
    assert (parsed.baud, parsed.bitrate, parsed.settle_s) == (baud, bitrate, settle_s)
    assert parsed.text == url
    assert parsed.kind == kind.value  # plain strings compare equal too


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("", "empty URL"),
        ("usb:/dev/ttyUSB0", "unknown link kind 'usb'"),
        ("/dev/ttyUSB0", "unknown link kind"),
        ("serial:", "missing the port"),
        ("serial:/dev/ttyUSB0?baud=fast", "baud must be a positive integer"),
        ("serial:/dev/ttyUSB0?baud=0", "baud must be a positive integer"),
        ("serial:/dev/ttyUSB0?speed=9600", "unknown option 'speed'"),
        ("serial:/dev/ttyUSB0?baud=9600&baud=19200", "given twice"),
        ("serial:/dev/ttyUSB0?baud", "cannot read the options"),
        ("serial:/dev/ttyUSB0?settle_s=-1", "settle_s must be seconds"),
        ("serial:/dev/ttyUSB0?settle_s=nan", "settle_s must be seconds"),
        ("can:pcan:PCAN_USBBUS1", "unknown CAN interface 'pcan'"),
        ("can:slcan", "missing the channel"),
        ("can:slcan:", "missing the channel"),
        ("can:slcan:/dev/ttyACM0?bitrate=123456", "cannot run at bitrate=123456"),
        ("can:socketcan:can0?bitrate=500000", "ip link set can0 up type can bitrate"),
        ("can:virtual:bench?baud=9600", "unknown option 'baud'"),
    ],
)
def test_bad_urls_raise_config_error_naming_url_and_problem(url, reason):
    with pytest.raises(ConfigError) as info:
        parse_link_url(url)
    assert repr(url) in str(info.value)
    assert reason in str(info.value)


def test_open_link_rejects_a_bad_url_before_touching_anything():
    with pytest.raises(ConfigError, match="unknown link kind"):
        open_link("tcp://localhost:1234")


# -- opening errors --------------------------------------------------------------------


@pytest.mark.parametrize(
    "url", ["serial:/dev/echodrive-no-such-port", "can:slcan:/dev/echodrive-nope"]
)
def test_port_that_does_not_exist_is_a_link_error_saying_so(url):
    with pytest.raises(LinkError, match="does not exist: is the device plugged in"):
        open_link(url)


def test_socketcan_interface_that_is_missing_is_a_link_error():
    # Without SocketCAN in the kernel (CI containers) or without the interface
    # (a Pi before `ip link set`), opening fails with advice either way.
    with pytest.raises(
        LinkError, match=r"cannot open can:socketcan:echodrive9: .*(ip link|modprobe)"
    ):
        open_link("can:socketcan:echodrive9")


def test_permission_denied_tells_the_user_about_the_dialout_group():
    # As python-can reports it: CanInitializationError caused by pyserial's error.
    try:
        try:
            raise PermissionError(errno.EACCES, "Permission denied: '/dev/ttyACM0'")
        except PermissionError as cause:
            raise can.CanInitializationError("could not open port") from cause
    except can.CanInitializationError as exc:
        error = open_error(parse_link_url("can:slcan:/dev/ttyACM0"), exc)
    assert isinstance(error, LinkError)
    assert "sudo usermod -aG dialout $USER" in str(error)
    assert "can:slcan:/dev/ttyACM0" in str(error)


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    try:
        yield master, os.ttyname(slave)
    finally:
        for fd in (master, slave):
            with contextlib.suppress(OSError):  # a test closed it: device unplugged
                os.close(fd)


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
        self.decoder = protocol.FrameDecoder()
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
                    self.write(protocol.encode(answer))


def test_serial_link_round_trips_commands_and_sensor_frames(pty_pair):
    master, path = pty_pair
    with TinySerialDevice(master) as device, open_link(f"serial:{path}?baud=115200") as link:
        device.write(protocol.encode(STATUS) + protocol.encode(Heartbeat(5)))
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
    assert (counters.frames_sent, counters.sensor_frames) == (4, 3)
    assert (counters.statuses_received, counters.heartbeats_received) == (1, 1)
    assert counters.frames_received == 5


def test_serial_link_counts_garbage_and_corrupt_frames(pty_pair):
    master, path = pty_pair
    good = protocol.encode(sensor_frame(0))
    corrupt = bytearray(protocol.encode(sensor_frame(1)))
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
    assert counters.frames_received == 2 and counters.sensor_frames == 0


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
    assert 0 < link.counters.frames_sent < 100_000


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
        assert link.counters.frames_sent == 0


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
    assert (counters.frames_sent, counters.frames_received, counters.sensor_frames) == (2, 3, 1)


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
from echodrive.firmware_bridge.can_codec import CanDecoder, CanEncoder, Node
from echodrive.firmware_bridge.messages import DeviceStatus, Heartbeat, MotorCommand, SensorFrame
from echodrive.firmware_bridge.slcan_device import SlcanDevice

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
        assert link.counters.crc_errors == link.counters.sequence_errors == 0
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


def _replies(slave: int, timeout: float = 2.0) -> bytes:
    """Everything the adapter wrote, read until it goes quiet."""
    out = b""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([slave], [], [], 0.05)
        if not ready:
            if out:
                return out
            continue
        out += os.read(slave, 4096)
    return out


def test_slcan_device_answers_commands_as_a_lawicel_adapter_does():
    master, slave = os.openpty()
    try:
        device = SlcanDevice(master)
        script = [
            (b"V\r", b"V1013\r", 0),
            (b"t1002AABB\r", b"\a", 0),  # channel still closed
            (b"S5\r", b"\r", 0),
            (b"O\r", b"\r", 0),
            (b"S6\r", b"\a", 0),  # bit rate only while closed
            (b"t1002AABB\r", b"z\r", 1),
            (b"T123456783010203\r", b"Z\r", 1),
            (b"t1003AABB\r", b"\a", 0),  # DLC says 3, two data bytes
            (b"t8001AA\r", b"\a", 0),  # 0x800 is not an 11-bit ID
            (b"X\r", b"\a", 0),
        ]
        for command, reply, n_frames in script:
            os.write(slave, command)
            frames = device.poll(timeout=1.0) if n_frames else device.poll(timeout=0.1)
            assert len(frames) == n_frames, command
            assert _replies(slave) == reply, command
        assert device.bitrate == 250_000 and device.is_open
        assert device.stats.errors == 5 and device.stats.frames_from_host == 2
        device.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=b"\x01\x02"))
        assert _replies(slave) == b"t18120102\r"
        os.write(slave, b"C\r")
        device.poll(timeout=0.1)
        assert not device.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=b""))
        assert device.stats.frames_dropped == 1
        device.close()
        device.close()
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize(
    "frame",
    [
        can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(range(8))),
        can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=b"\xff"),
        can.Message(arbitration_id=0x100, is_extended_id=False, is_remote_frame=True, dlc=8),
        can.Message(arbitration_id=0x0, is_extended_id=False, data=b""),
    ],
)
def test_slcan_frame_text_round_trips(frame):
    text = format_frame(frame)
    assert text.endswith(b"\r")
    parsed = parse_frame(text[:-1].decode())
    assert parsed is not None
    assert parsed.equals(frame, timestamp_delta=None)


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


# -- the on-car import budget ------------------------------------------------------------


def test_link_modules_do_not_import_heavy_packages():
    code = (
        "import sys\n"
        "from echodrive.firmware_bridge import link, serial_link, can_link, can_codec, slcan_device\n"
        "link.parse_link_url('can:slcan:/dev/ttyACM0')\n"
        "can_codec.load_database()\n"
        "heavy = [m for m in ('torch', 'pygame', 'gymnasium', 'numba') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=60)
