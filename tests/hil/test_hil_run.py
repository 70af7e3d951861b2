"""``echodrive hil`` as a function: its checks, before any process starts."""

from __future__ import annotations

import pytest

from echodrive.errors import ConfigError
from echodrive.firmware_bridge.device.config import Device
from echodrive.firmware_bridge.wire import LinkKind
from echodrive.hil.run import HilSpec, run_hil


@pytest.mark.parametrize("kind", [LinkKind.CAN_VIRTUAL, LinkKind.CAN_SOCKETCAN])
def test_hil_refuses_a_link_kind_two_processes_cannot_share(kind, tmp_path):
    model = tmp_path / "policy.onnx"
    model.write_bytes(b"")
    with pytest.raises(ConfigError, match="over a pty"):
        run_hil(HilSpec(model=model, link_kind=kind), tmp_path / "hil")


def test_hil_refuses_a_missing_model_and_no_steps(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        run_hil(HilSpec(model=tmp_path / "missing.onnx"), tmp_path)
    (tmp_path / "m.onnx").write_bytes(b"")
    with pytest.raises(ConfigError, match="--steps"):
        run_hil(HilSpec(model=tmp_path / "m.onnx", steps=0), tmp_path)


@pytest.mark.parametrize(
    ("kind", "faults"), [(LinkKind.CAN_SLCAN, None), (LinkKind.SERIAL, "drop=0.01")]
)
def test_hil_refuses_what_the_firmware_device_cannot_do(kind, faults, tmp_path):
    model = tmp_path / "policy.onnx"
    model.write_bytes(b"")
    spec = HilSpec(model=model, link_kind=kind, faults=faults, device=Device.FIRMWARE)
    with pytest.raises(ConfigError, match="--device firmware"):
        run_hil(spec, tmp_path / "hil")
