"""Opening the car's link: waiting for a port that is not there yet, can0 down, refusals explained.

``echodrive run --wait-for-link`` (the service) retries a link that fails to
open with the reconnect backoff, as for a port that vanished while driving;
without it the failure exits 2. A SocketCAN interface that is missing or down
counts as not there yet. A refused port says whether the device cgroup, the
group or the serial console refused it.
"""

from __future__ import annotations

import errno
import os
import threading

import pytest
import serial
from runtime_fakes import FAST, FAST_CAR, FakePolicy, FakePort, frame

from echodrive.deploy import linkcheck
from echodrive.deploy.linkcheck import is_transient, open_car_link
from echodrive.deploy.runtime import ControlLoop, RunLimits, StopReason
from echodrive.deploy.telemetry import TelemetryWriter, read_telemetry
from echodrive.errors import LinkError
from echodrive.firmware_bridge.host import access


def _loop(port, tel=None) -> ControlLoop:
    return ControlLoop(FakePolicy(), "can:socketcan:can0", FAST_CAR, port, telemetry=tel)


def test_a_link_that_fails_to_open_is_waited_for_with_backoff_then_driven(tmp_path):
    port = FakePort([frame(1), frame(2), frame(3)], fail_first=4)
    with TelemetryWriter(tmp_path / "t.jsonl", {"model": "m"}) as tel:
        loop = _loop(port, tel)
        loop.open(wait=True)
        try:
            reason = loop.run(threading.Event(), RunLimits(max_steps=3))
        finally:
            loop.close()
    assert reason is StopReason.MAX_STEPS and loop.stats.cycles == 3
    assert [ok for _, ok in port.opens] == [False] * 4 + [True]
    gaps = [b[0] - a[0] for a, b in zip(port.opens, port.opens[1:], strict=False)]
    # 10, 20, 40, 40 ms with the FAST timing: doubling up to the cap.
    for gap, want in zip(gaps, (0.01, 0.02, 0.04, 0.04), strict=True):
        assert want * 0.9 <= gap <= want + 0.1, gaps
    (wait,) = loop.reconnector.history
    assert wait.reason.startswith("at start:") and wait.attempts == 4
    assert wait.duration_s is not None and wait.duration_s >= 0.1
    kinds = [e["kind"] for e in read_telemetry(tmp_path / "t.jsonl").runs[0].events]
    assert kinds[:2] == ["link_wait", "reconnected"]


def test_a_link_that_never_opens_is_retried_until_the_run_ends():
    port = FakePort(fail_first=10**6)
    loop = _loop(port)
    loop.open(wait=True)
    reason = loop.run(threading.Event(), RunLimits(duration_s=0.5))
    loop.close()
    assert reason is StopReason.DURATION and loop.stats.cycles == 0
    assert 5 <= len(port.opens) <= 0.5 / FAST.reconnect_backoff_max_s + 5
    assert loop.reconnector.history[0].duration_s is None
    assert port.sent == []  # nothing was ever commanded


def test_without_waiting_or_for_a_refusal_the_open_error_is_raised():
    with pytest.raises(LinkError):
        _loop(FakePort(fail_first=1)).open()
    with pytest.raises(LinkError):  # permission does not fix itself: exit 2 even when waiting
        _loop(FakePort(fail_first=1, open_errno=errno.EACCES)).open(wait=True)


def _fake_sysfs(tmp_path, name: str, flags: str | None):
    net = tmp_path / "net"
    (net / name).mkdir(parents=True)
    if flags is not None:
        (net / name / "flags").write_text(flags + "\n")
    return net


@pytest.mark.parametrize(
    ("flags", "needles", "number"),
    [
        (None, ("no network interface can7", "mcp2515"), errno.ENODEV),
        (
            "0x1002",
            ("can7 exists but is down", "ip link set can7 up", "80-can0.network"),
            errno.ENETDOWN,
        ),
    ],
)
def test_socketcan_missing_or_down_is_a_transient_link_error(tmp_path, flags, needles, number):
    net = _fake_sysfs(tmp_path, "other", None)
    if flags is not None:
        net = _fake_sysfs(tmp_path / "x", "can7", flags)
    with pytest.raises(LinkError) as info:
        open_car_link("can:socketcan:can7", sys_net=net)
    for needle in needles:
        assert needle in str(info.value)
    assert linkcheck.errno_of(info.value) == number and is_transient(info.value)


def test_socketcan_that_is_up_is_opened(tmp_path, monkeypatch):
    net = _fake_sysfs(tmp_path, "can0", "0x40c1")
    opened = []
    monkeypatch.setattr(linkcheck, "open_link", lambda url: opened.append(url.text) or "link")
    assert open_car_link("can:socketcan:can0", sys_net=net) == "link"
    assert opened == ["can:socketcan:can0"]


def test_a_port_refused_by_the_device_cgroup_is_explained_and_waited_for(tmp_path, monkeypatch):
    """Root (CI) passes every file-permission check, so EPERM can only be the cgroup's."""
    port = tmp_path / "ttyFAKE0"
    port.write_bytes(b"")
    if not access.port_access(str(port)).file_access_ok:
        pytest.skip("this user may not open its own file")

    def refuse(*args, **kwargs):
        raise OSError(errno.EPERM, os.strerror(errno.EPERM))

    monkeypatch.setattr(serial, "serial_for_url", refuse)
    with pytest.raises(LinkError) as info:
        open_car_link(f"serial:{port}")
    assert str(info.value).startswith(f"cannot open serial:{port}: EPERM: ")
    assert "device cgroup" in str(info.value) and "usermod" not in str(info.value)
    # A unit naming the class resolved it before a late driver loaded: a reload cures it.
    assert "before the driver was loaded" in str(info.value) and "DeviceAllow=char-" in str(
        info.value
    )
    assert linkcheck.errno_of(info.value) == errno.EPERM
    assert is_transient(info.value, f"serial:{port}")  # --wait-for-link retries it
    assert not is_transient(info.value)  # ... and without the port to examine, it does not


def test_a_refusal_by_the_device_cgroup_is_retried_by_wait_for_link_until_it_opens(
    tmp_path, monkeypatch
):
    """systemctl daemon-reload re-resolves the unit's DeviceAllow=: the next attempt opens."""
    port = tmp_path / "ttyUSB0"
    port.write_bytes(b"")
    url = f"serial:{port}"
    fake = FakePort([frame(1), frame(2)], fail_first=3, open_errno=errno.EPERM)
    loop = ControlLoop(FakePolicy(), url, FAST_CAR, fake)
    with pytest.raises(LinkError):
        loop.open()  # by hand, without --wait-for-link: exit 2
    fake = FakePort([frame(1), frame(2)], fail_first=3, open_errno=errno.EPERM)
    loop = ControlLoop(FakePolicy(), url, FAST_CAR, fake)
    loop.open(wait=True)
    try:
        assert loop.run(threading.Event(), RunLimits(max_steps=2)) is StopReason.MAX_STEPS
    finally:
        loop.close()
    assert [ok for _, ok in fake.opens] == [False] * 3 + [True]
    (wait,) = loop.reconnector.history
    assert wait.reason.startswith("at start:") and wait.duration_s is not None


def test_the_car_reads_a_ports_device_class_from_proc_devices(tmp_path):
    """The class the cgroup advice names (``DeviceAllow=char-ttyS``) for the Pi's UARTs."""
    devices = tmp_path / "devices"
    devices.write_text("Character devices:\n  4 tty\n  4 ttyS\n204 ttyAMA\n")
    assert access.device_class(4, "ttyS0", devices) == "ttyS"
    assert access.device_class(204, "ttyAMA0", devices) == "ttyAMA"
