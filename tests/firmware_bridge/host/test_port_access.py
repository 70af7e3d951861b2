"""A port that refuses to open says why: device cgroup, group, console, mode, or a disabled Pi UART."""

from __future__ import annotations

import errno
import os

import pytest

from echodrive.firmware_bridge.host import open_error, parse_link_url
from echodrive.firmware_bridge.host.access import PortAccess, device_class, permission_advice


def _access(**changes) -> PortAccess:
    base = dict(path="/dev/serial0", device="/dev/ttyS0", owner="root", group="dialout",
                mode=0o660, user="pi", in_group=True, file_access_ok=True,
                device_class="ttyS", major=4)  # fmt: skip
    return PortAccess(**{**base, **changes})


def _refused(number: int) -> OSError:
    return OSError(number, os.strerror(number))


def test_a_user_already_in_the_group_is_never_told_to_join_it():
    cgroup = permission_advice(errno.EPERM, _access())
    assert "device cgroup" in cgroup and "DeviceAllow=char-ttyS rw" in cgroup
    assert "usermod" not in cgroup and "/dev/serial0 (-> /dev/ttyS0)" in cgroup
    usb = permission_advice(
        errno.EPERM,
        _access(path="/dev/ttyUSB0", device="/dev/ttyUSB0", device_class="ttyUSB", major=188),
    )
    assert "DeviceAllow=char-188 rw" in usb and "char-ttyUSB" not in usb
    unnamed = permission_advice(errno.EPERM, _access(device_class=None, major=166))
    assert "DeviceAllow=char-166 rw" in unnamed
    mode = permission_advice(errno.EACCES, _access(mode=0o600, file_access_ok=False))
    assert "may not read and write" in mode and "usermod" not in mode


def test_a_user_outside_the_group_is_told_which_group_to_join():
    advice = permission_advice(errno.EACCES, _access(in_group=False, file_access_ok=False))
    assert "sudo usermod -aG dialout pi" in advice and "cgroup" not in advice
    console = permission_advice(
        errno.EACCES, _access(group="tty", mode=0o620, in_group=False, file_access_ok=False)
    )
    assert "serial login console" in console and "usermod" not in console


def test_eperm_on_a_file_this_user_may_open_is_a_cgroup_denial(tmp_path):
    port = tmp_path / "ttyFAKE0"
    port.write_bytes(b"")
    if not os.access(port, os.R_OK | os.W_OK):
        pytest.skip("this user may not open its own file")
    error = str(open_error(parse_link_url(f"serial:{port}"), _refused(errno.EPERM)))
    assert f"cannot open serial:{port}" in error
    assert "device cgroup" in error and "usermod" not in error


def test_a_port_that_cannot_be_examined_gets_the_group_advice():
    error = str(open_error(parse_link_url("serial:/dev/echodrive-none"), _refused(errno.EACCES)))
    assert "usually dialout" in error


@pytest.mark.parametrize("number", [errno.ENODEV, errno.ENOENT])
def test_the_pi_uart_names_enable_uart_in_config_txt(number):
    error = str(open_error(parse_link_url("serial:/dev/serial0"), _refused(number)))
    assert "enable_uart=1 in /boot/firmware/config.txt" in error and "raspi-config" in error


def test_enodev_on_can_still_means_a_missing_interface():
    error = str(open_error(parse_link_url("can:socketcan:can0"), _refused(errno.ENODEV)))
    assert "ip link set can0 up" in error and "enable_uart" not in error


def test_device_class_is_the_longest_proc_devices_name_of_the_major(tmp_path):
    devices = tmp_path / "devices"
    devices.write_text(
        "Character devices:\n  4 /dev/vc/0\n  4 tty\n  4 ttyS\n188 ttyUSB\n204 ttyAMA\n"
        "\nBlock devices:\n  4 ttySblock\n"
    )
    assert device_class(4, "ttyS0", devices) == "ttyS"
    assert device_class(4, "tty1", devices) == "tty"
    assert device_class(204, "ttyAMA0", devices) == "ttyAMA"
    assert device_class(188, "ttyACM0", devices) is None
