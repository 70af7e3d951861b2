"""The on-car import budget: what runs on the car never loads the desk's packages.

The car's bare install has numpy, pyserial, python-can, onnxruntime and
cantools only. Every module on the runtime path, the wire codecs, the host's
links and the command modules of car-side commands must import (and do their
first work) without torch, onnx, pygame, gymnasium, numba or ray. Each case
runs in a fresh interpreter, so one import cannot hide another.
"""

from __future__ import annotations

import pytest

from echodrive.testing.imports import heavy_modules_after

CAR_MODULES = (
    "echodrive",
    "echodrive.cli",
    "echodrive.layout",
    "echodrive.atomic",
    "echodrive.errors",
    "echodrive.deploy.cli",
    "echodrive.deploy.runtime",
    "echodrive.deploy.safety",
    "echodrive.deploy.stats",
    "echodrive.deploy.telemetry",
    "echodrive.deploy.carconfig",
    "echodrive.deploy.policy",
    "echodrive.deploy.model_format",
    "echodrive.deploy.discretize",
    "echodrive.deploy.linkcheck",
    "echodrive.deploy.telemetry_report",
    "echodrive.deploy.telemetry_sinks",
    "echodrive.deploy.telemetry_mcap",
    "echodrive.deploy.telemetry_mcap_reader",
    "echodrive.deploy.mcap_messages",
    "echodrive.deploy.dashboard",
    "echodrive.deploy.dashboard.controls",
    "echodrive.deploy.dashboard.protocol",
    "echodrive.deploy.dashboard.live",
    "echodrive.deploy.dashboard.server",
    "echodrive.firmware_bridge.messages",
    "echodrive.firmware_bridge.fields",
    "echodrive.firmware_bridge.wire",
    "echodrive.firmware_bridge.codec.serial_codec",
    "echodrive.firmware_bridge.codec.serial_decoder",
    "echodrive.firmware_bridge.codec.can_codec",
    "echodrive.firmware_bridge.codec.slcan",
    "echodrive.firmware_bridge.host",
    "echodrive.firmware_bridge.host.serial",
    "echodrive.firmware_bridge.host.can",
    "echodrive.firmware_bridge.device.slcan_adapter",
)

#: First work a car does with some modules, beyond importing them.
FIRST_WORK = {
    "echodrive.firmware_bridge.host": "m.parse_link_url('can:slcan:/dev/ttyACM0')",
    "echodrive.firmware_bridge.codec.can_codec": "m.load_database()",
}


@pytest.mark.parametrize("module", CAR_MODULES)
def test_car_module_imports_nothing_heavy(module: str) -> None:
    code = f"import importlib\nm = importlib.import_module({module!r})\n"
    code += FIRST_WORK.get(module, "")
    assert heavy_modules_after(code) == []


def test_car_command_parsers_import_nothing_heavy() -> None:
    code = (
        "from echodrive.cli import build_parser\n"
        "for command in ('run', 'telemetry', 'emulate', 'hil'):\n"
        "    build_parser(command)\n"
    )
    assert heavy_modules_after(code) == []


def test_mcap_and_websockets_are_imported_only_when_asked_for(tmp_path) -> None:
    """The ``mcap`` and ``web`` extras are optional on the car: the runtime, the page's
    modules and a JSON-lines summary never load them."""
    import subprocess
    import sys

    jsonl = tmp_path / "t.jsonl"
    jsonl.write_text('{"type":"header","format":"echodrive-telemetry","version":1}\n')
    code = (
        "import sys\n"
        "import echodrive.deploy.runtime, echodrive.deploy.cli\n"
        "import echodrive.deploy.dashboard.server, echodrive.deploy.dashboard.live\n"
        "from echodrive.deploy.telemetry_mcap_reader import read_any_telemetry\n"
        f"read_any_telemetry({str(jsonl)!r})\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('mcap', 'mcap_ros2', 'websockets')))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"
