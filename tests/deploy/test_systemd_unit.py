"""The service files in deploy/systemd: a car that keeps trying, sees its files and its ports.

``systemd-analyze verify`` checks the unit and its CAN drop-in as systemd
itself reads them, in a throw-away root, and ``systemd-analyze security``
rates its sandbox (.ci/system-packages.sh installs systemd, so CI never
skips them); the rest checks what a unit file cannot say wrongly without the
car noticing: the devices it may open, the watchdog and restart policy, the
sandbox's holes for serial and CAN, where the model must be, the docs it
names, and that a fresh install's command line drives.
"""

from __future__ import annotations

import contextlib
import json
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from run_process import PROC_TIMEOUT_S, PtyDevice, runtime_process

import echodrive.deploy
from echodrive.deploy.telemetry import read_telemetry

SYSTEMD = Path(echodrive.deploy.__file__).parent / "systemd"
DOCS = Path(__file__).resolve().parents[2] / "docs"
UNIT_LIBRARY = Path("/usr/lib/systemd/system")


def parse_unit(path: Path) -> dict[str, list[tuple[str, str]]]:
    """A systemd unit (or .network) file as section -> [(key, value)], continuations joined."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    text = re.sub(r"\\\n\s*", " ", path.read_text())
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), [])
            continue
        key, _, value = line.partition("=")
        current.append((key.strip(), value.strip()))
    return sections


def values(unit: dict, section: str, key: str) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


UNIT = parse_unit(SYSTEMD / "echodrive.service")


#: Character-device majors of the serial drivers that load as modules when a
#: board is plugged in (Linux's Documentation/admin-guide/devices.txt).
USB_SERIAL_MAJORS = {"ttyUSB": 188, "ttyACM": 166}


def test_the_gpio_uarts_and_usb_serial_ports_may_be_opened():
    assert values(UNIT, "Service", "DevicePolicy") == ["closed"]
    allowed = set(values(UNIT, "Service", "DeviceAllow"))
    assert {f"char-{c} rw" for c in ("ttyS", "ttyAMA")} <= allowed  # built into the Pi's kernel
    assert values(UNIT, "Service", "SupplementaryGroups") == ["dialout"]


def test_usb_serial_ports_are_allowed_by_major_so_a_board_plugged_in_after_boot_opens():
    """A name is resolved through /proc/devices when the unit starts, before usbserial or
    cdc_acm may have loaded; a number needs no driver."""
    allowed = set(values(UNIT, "Service", "DeviceAllow"))
    for name, major in USB_SERIAL_MAJORS.items():
        assert f"char-{major} rw" in allowed
        assert not any(a.startswith(f"char-{name}") for a in allowed)


def test_the_runtime_tells_systemd_it_is_ready_and_alive_and_is_restarted_when_it_hangs():
    from echodrive.firmware_bridge.host.url import MAX_SETTLE_S

    assert values(UNIT, "Service", "Type") == ["notify"]
    assert values(UNIT, "Service", "NotifyAccess") == ["main"]
    (watchdog,) = values(UNIT, "Service", "WatchdogSec")
    # Pings come every half period, each late by at most a reconnect that settles.
    assert float(watchdog) / 2 > MAX_SETTLE_S
    (start,) = values(UNIT, "Service", "TimeoutStartSec")
    assert float(start) > MAX_SETTLE_S  # the first open may settle too, before READY
    # on-failure restarts after a watchdog timeout as after a crash (systemd.service(5)).
    assert values(UNIT, "Service", "Restart") == ["on-failure"]
    assert values(UNIT, "Service", "WatchdogSignal") == []  # SIGABRT: faulthandler's stacks


def test_the_sandbox_keeps_serial_socketcan_and_the_model_folder_working():
    families = " ".join(values(UNIT, "Service", "RestrictAddressFamilies")).split()
    assert set(families) == {"AF_UNIX", "AF_CAN"}  # the journal and sd_notify; SocketCAN
    assert values(UNIT, "Service", "PrivateDevices") == []  # it would hide /dev/ttyUSB0
    assert values(UNIT, "Service", "PrivateNetwork") == []  # it would hide can0
    assert values(UNIT, "Service", "PrivateUsers") == []  # it would unmap the dialout group
    hidden = " ".join(
        values(UNIT, "Service", "InaccessiblePaths")
        + values(UNIT, "Service", "TemporaryFileSystem")
    )
    for folder in ("/opt/echodrive", "/etc/echodrive", "/var/lib/echodrive", "/dev"):
        assert folder not in hidden
    assert values(UNIT, "Service", "SystemCallErrorNumber") == ["EPERM"]  # never SIGSYS


def test_the_service_never_gives_up_and_waits_for_its_link_itself():
    assert values(UNIT, "Unit", "StartLimitIntervalSec") == ["0"]
    assert values(UNIT, "Unit", "StartLimitBurst") == []
    assert values(UNIT, "Service", "Restart") == ["on-failure"]
    assert float(values(UNIT, "Service", "RestartSec")[0]) >= 1
    (exec_start,) = values(UNIT, "Service", "ExecStart")
    assert " run --wait-for-link " in exec_start


def env_example() -> dict[str, str]:
    return dict(
        line.split("=", 1)
        for line in (SYSTEMD / "echodrive.env.example").read_text().splitlines()
        if line and not line.startswith("#")
    )


def test_every_variable_of_execstart_is_set_in_the_env_file_to_a_visible_path():
    (exec_start,) = values(UNIT, "Service", "ExecStart")
    used = set(re.findall(r"\$\{(\w+)\}", exec_start))
    env = env_example()
    defaults = dict(v.split("=", 1) for v in values(UNIT, "Service", "Environment"))
    assert used == set(env) | set(defaults)
    assert defaults == {"ECHODRIVE_CONFIG": ""}  # optional: the built-in car config
    hidden = ("/home", "/root", "/tmp", "/var/tmp", "/run/user")
    for name, value in env.items():
        if value.startswith("/"):
            assert not value.startswith(hidden), (name, value)
    assert env["ECHODRIVE_MODEL"].startswith("/opt/echodrive/models/")
    writable = values(UNIT, "Service", "ReadWritePaths")
    assert all(env[k].startswith(writable[0]) for k in ("ECHODRIVE_TELEMETRY", "ECHODRIVE_SUMMARY"))


def test_documentation_points_at_files_the_install_steps_put_there():
    urls = " ".join(values(UNIT, "Unit", "Documentation")).split()
    assert urls
    guide = (DOCS / "raspberry-pi.md").read_text()
    for url in urls:
        assert url.startswith("file:///opt/echodrive/docs/"), url
        name = url.rsplit("/", 1)[1]
        assert (DOCS / name).is_file(), name
        assert f"docs/{name}" in guide and "/opt/echodrive/docs" in guide


def test_can0_comes_up_at_boot_and_the_runtime_starts_after_it():
    network = parse_unit(SYSTEMD / "80-can0.network")
    assert values(network, "Match", "Name") == ["can0"]
    assert values(network, "CAN", "BitRate") == ["500K"]
    assert values(network, "CAN", "RestartSec")
    dropin = parse_unit(SYSTEMD / "echodrive-can0.conf")
    device = "sys-subsystem-net-devices-can0.device"
    assert device in values(dropin, "Unit", "Wants")
    assert device in " ".join(values(dropin, "Unit", "After"))


NEEDS_SYSTEMD_ANALYZE = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None or not UNIT_LIBRARY.is_dir(),
    reason="needs systemd-analyze and the system's unit library (bash .ci/system-packages.sh)",
)
SECURITY_TARGET = 4.0  # systemd-analyze's exposure, 0 (locked) .. 10 (exposed)


@NEEDS_SYSTEMD_ANALYZE
def test_systemd_analyze_rates_the_sandbox_at_most_4():
    done = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", str(SYSTEMD / "echodrive.service")],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    match = re.search(r"Overall exposure level for echodrive.service: ([\d.]+)", done.stdout)
    assert match, done.stdout + done.stderr
    assert float(match.group(1)) <= SECURITY_TARGET, done.stdout


def test_the_web_dropin_runs_the_units_command_with_the_page_and_private_ip_only():
    dropin = parse_unit(SYSTEMD / "echodrive-web.conf")
    (exec_start,) = values(UNIT, "Service", "ExecStart")
    reset, command = values(dropin, "Service", "ExecStart")
    assert reset == "" and command.split() == [*exec_start.split(), "--web", "${ECHODRIVE_WEB}"]
    (allowed,) = values(dropin, "Service", "IPAddressAllow")
    private = {"localhost", "link-local", "10.0.0.0/8", "172.16.0.0/12", "192.168.0.0/16"}
    assert set(allowed.split()) == private  # never "any": not the internet
    (families,) = values(dropin, "Service", "RestrictAddressFamilies")
    assert set(families.split()) == set(
        values(UNIT, "Service", "RestrictAddressFamilies")[0].split()
    ) | {"AF_INET"}
    assert "#ECHODRIVE_WEB=" in (SYSTEMD / "echodrive.env.example").read_text()


@NEEDS_SYSTEMD_ANALYZE
@pytest.mark.parametrize("dropin", ["echodrive-can0.conf", "echodrive-web.conf"])
def test_systemd_analyze_verify_accepts_the_unit_and_its_dropins(dropin, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(UNIT_LIBRARY, root / UNIT_LIBRARY.relative_to("/"), symlinks=True)
    units = root / "etc/systemd/system"
    (units / "echodrive.service.d").mkdir(parents=True)
    shutil.copy(SYSTEMD / "echodrive.service", units)
    shutil.copy(SYSTEMD / dropin, units / "echodrive.service.d" / dropin)
    binary = root / "opt/echodrive/venv/bin/echodrive"
    binary.parent.mkdir(parents=True)
    binary.write_text("#!/bin/sh\n")
    binary.chmod(0o755)
    done = subprocess.run(
        ["systemd-analyze", "verify", f"--root={root}", "echodrive.service"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0 and done.stderr.strip() == "", done.stderr


def execstart_argv(unit: dict, env_file: dict[str, str]) -> list[str]:
    """ExecStart's words as systemd expands them: ``${NAME}`` is one word, empty if unset;
    Environment= first, then EnvironmentFile= over it (systemd.exec(5))."""
    env = dict(v.split("=", 1) for v in values(unit, "Service", "Environment"))
    env.update(env_file)
    (exec_start,) = values(unit, "Service", "ExecStart")
    return [
        re.sub(r"\$\{(\w+)\}", lambda m: env.get(m.group(1), ""), w)
        for w in shlex.split(exec_start)
    ]


def test_a_fresh_install_with_the_shipped_env_file_drives(synthetic_table, tmp_path):
    """No car config installed (the env file leaves it unset): the built-in defaults drive."""
    env = env_example()
    assert "ECHODRIVE_CONFIG" not in env
    env.update(ECHODRIVE_MODEL=str(synthetic_table), ECHODRIVE_TELEMETRY=str(tmp_path / "t.jsonl"),
               ECHODRIVE_SUMMARY=str(tmp_path / "s.json"))  # fmt: skip
    with PtyDevice() as device:
        env["ECHODRIVE_LINK"] = f"serial:{device.path}"
        argv = execstart_argv(UNIT, env)
        assert argv[0] == "/opt/echodrive/venv/bin/echodrive"
        assert argv[argv.index("--config") + 1] == ""
        cmd = [sys.executable, "-m", "echodrive", *argv[1:], "--max-steps", "5"]
        with runtime_process(cmd, tmp_path / "run.log") as proc:
            with contextlib.suppress(AssertionError):  # if it fails, exit code and log say why
                device.drive(5, timeout_s=PROC_TIMEOUT_S)
            code = proc.wait(timeout=PROC_TIMEOUT_S)
    assert code == 0, (tmp_path / "run.log").read_text()
    assert json.loads((tmp_path / "s.json").read_text())["cycles"] == 5
    assert read_telemetry(tmp_path / "t.jsonl").runs[0].header["car_config"] is None
