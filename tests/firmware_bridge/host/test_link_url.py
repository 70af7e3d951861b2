"""Link URLs: parsing into one LinkKind, refusing bad ones, and errors when a port cannot open."""

from __future__ import annotations

import errno
import subprocess
import sys

import can
import pytest

from echodrive.errors import ConfigError, LinkError
from echodrive.firmware_bridge.host import (
    LinkKind,
    link_url_for,
    open_error,
    open_link,
    parse_link_url,
)

# -- URLs ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "kind", "interface", "channel", "baud", "bitrate", "settle_s"),
    [
        ("serial:/dev/ttyUSB0?baud=115200", LinkKind.SERIAL, None, "/dev/ttyUSB0", 115200, None, 0),
        ("serial:/dev/ttyUSB0", LinkKind.SERIAL, None, "/dev/ttyUSB0", 250000, None, 0),
        (
            "serial:/dev/ttyAMA0?baud=1000000&settle_s=2",
            LinkKind.SERIAL,
            None,
            "/dev/ttyAMA0",
            1000000,
            None,
            2.0,
        ),
        ("serial:loop://", LinkKind.SERIAL, None, "loop://", 250000, None, 0),
        (
            "can:slcan:/dev/ttyACM0",
            LinkKind.CAN_SLCAN,
            "slcan",
            "/dev/ttyACM0",
            115200,
            500000,
            0,
        ),
        (
            "can:slcan:/dev/ttyACM0?bitrate=250000&baud=921600",
            LinkKind.CAN_SLCAN,
            "slcan",
            "/dev/ttyACM0",
            921600,
            250000,
            0,
        ),
        ("can:socketcan:can0", LinkKind.CAN_SOCKETCAN, "socketcan", "can0", None, None, 0),
        ("can:virtual:bench", LinkKind.CAN_VIRTUAL, "virtual", "bench", None, None, 0),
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


@pytest.mark.parametrize("kind", list(LinkKind))
def test_link_url_for_each_kind_parses_back_to_it(kind):
    url = link_url_for(
        kind, "/dev/ttyX" if kind in (LinkKind.SERIAL, LinkKind.CAN_SLCAN) else "bus0"
    )
    parsed = parse_link_url(url)
    assert parsed.kind is kind
    assert parsed.interface == kind.can_interface


def test_the_host_side_imports_no_device_code():
    code = (
        "import sys\n"
        "import echodrive.firmware_bridge.host.serial, echodrive.firmware_bridge.host.can\n"
        "from echodrive.firmware_bridge.host import parse_link_url\n"
        "parse_link_url('can:slcan:/dev/ttyACM0')\n"
        "print(sorted(m for m in sys.modules if m.startswith('echodrive.firmware_bridge.device')))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
