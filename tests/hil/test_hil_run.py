"""``echodrive hil`` as a function: its checks, before any process starts."""

from __future__ import annotations

import pytest

from echodrive.errors import ConfigError
from echodrive.firmware_bridge.device.config import Device
from echodrive.firmware_bridge.wire import LinkKind
from echodrive.hil.cli import _hil_rows
from echodrive.hil.run import HilSpec, run_hil
from echodrive.testing.cli import run_cli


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


@pytest.mark.parametrize(
    ("faults", "named"),
    [("drop=2", "drop"), ("drop=-1", "drop"), ("bogus=1", "bogus"), ("drop", "drop")],
)
def test_hil_cli_refuses_a_bad_fault_spec_before_starting_anything(faults, named, tmp_path):
    model = tmp_path / "policy.onnx"
    model.write_bytes(b"")
    res = run_cli("hil", "--model", model, "--faults", faults, "--out", tmp_path / "hil")
    assert res.returncode == 2, res.stderr
    assert f"--faults {faults}" in res.stderr and named in res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "hil").exists()  # refused before any process or folder


def _summary(sent: int, received: int, lost: int = 0, corrupt: int = 0) -> dict:
    frames = {"sensor_sent_by_device": sent, "sensor_received_by_host": received,
              "sensor_lost": lost, "sensor_corrupt_detected": corrupt}  # fmt: skip
    return {"steps": received, "episodes": 1, "tp": 1, "fp": 0, "fn": 0, "f1": 1.0,
            "crashes": {"obstacle": 0, "border": 0}, "frames": frames,
            "watchdog_trips_host": 0, "watchdog_trips_device": 0,
            "latency_us_p50": 100.0, "latency_us_p99": 900.0}  # fmt: skip


def test_the_table_explains_frames_sent_but_not_received():
    rows = dict(_hil_rows(_summary(501, 500)))
    note = rows["  sent, not received"]
    assert note.startswith("1:") and "in flight at its exit" in note
    rows = dict(_hil_rows(_summary(510, 500, lost=7, corrupt=3)))
    assert rows["  sent, not received"] == "10: 7 seen missing in seq, 3 corrupt"
    assert "  sent, not received" not in dict(_hil_rows(_summary(500, 500)))
