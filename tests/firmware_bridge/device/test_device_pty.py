"""'No host yet' on a pty nobody opened: the device's port must not mistake it for a host."""

from __future__ import annotations

import errno
import fcntl
import os
import struct
import time

import pytest
import serial

from echodrive.firmware_bridge.device.fault_spec import FaultSpec
from echodrive.firmware_bridge.device.faults import FaultInjector
from echodrive.firmware_bridge.device.pty import open_pty, prime, slave_name
from echodrive.firmware_bridge.device.serial_transport import HOST_SETTLE_S, SerialTransport
from echodrive.firmware_bridge.messages import Heartbeat


def _read_errno(master: int) -> int | None:
    """The errno a read of the master fails with, or None if it returns bytes."""
    try:
        os.read(master, 64)
    except OSError as exc:
        return exc.errno
    return None


@pytest.fixture
def raw_master():
    """A pty master as posix_openpt() makes it: its slave never opened by anyone."""
    master = os.open("/dev/ptmx", os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    fcntl.ioctl(master, 0x40045431, struct.pack("i", 0))  # TIOCSPTLCK: unlockpt()
    yield master
    os.close(master)


def test_a_never_opened_slave_reads_eagain_and_priming_makes_it_eio(raw_master):
    # The trap: nobody ever opened the slave, yet the master reads "no data
    # yet" as with a host that is there and quiet, not EIO.
    assert _read_errno(raw_master) == errno.EAGAIN
    prime(raw_master)
    assert _read_errno(raw_master) == errno.EIO  # no host: now it says so


def test_open_pty_says_no_host_until_one_opens_the_slave_and_again_after_it_left():
    master, name = open_pty()
    try:
        assert name == slave_name(master) and name.startswith("/dev/pts/")
        assert _read_errno(master) == errno.EIO  # never opened by a host: no host
        host = os.open(name, os.O_RDWR | os.O_NOCTTY)
        assert _read_errno(master) == errno.EAGAIN  # a host, quiet
        os.write(host, b"\x00")
        assert os.read(master, 64) == b"\x00"  # raw: the host's byte as sent, no echo
        os.close(host)
        assert _read_errno(master) == errno.EIO  # it left
    finally:
        os.close(master)


def test_serial_transport_sends_nothing_on_a_port_nobody_has_opened_yet():
    transport = SerialTransport(FaultInjector(FaultSpec(), 0))
    try:
        deadline = time.monotonic() + 0.2
        while time.monotonic() < deadline:
            assert not transport.host_present()
            time.sleep(0.01)
        assert transport.send(Heartbeat(1)) is False
        assert transport.messages_dropped_no_host == 1 and transport.messages_sent == 0
        host = serial.Serial(transport.path, 115200, timeout=0)
        try:
            deadline = time.monotonic() + 5.0
            while not transport.host_present() and time.monotonic() < deadline:
                time.sleep(0.01)
            assert transport.host_present() and transport.host_arrivals == 1
            assert transport.send(Heartbeat(2)) is True
        finally:
            host.close()
        time.sleep(HOST_SETTLE_S)
        assert not transport.host_present()
    finally:
        transport.close()
