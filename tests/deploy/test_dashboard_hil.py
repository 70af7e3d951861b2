"""``echodrive hil --web``: the live page on the desk, against the device emulator in real time.

The page's view follows the emulated sonar; paused, the emulated car stands
(its readings move only by the sensor's noise), driven by hand it moves; an
e-stop stops it and lands in the telemetry.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
from websockets.sync.client import connect

from echodrive.deploy.telemetry import read_telemetry
from echodrive.testing.cli import cli_env

STARTUP_S = 120.0  # [s] two shared cores; the emulator loads the simulator's kernels


def _states(ws, seconds: float) -> list[dict]:
    out, until = [], time.monotonic() + seconds
    while time.monotonic() < until:
        msg = json.loads(ws.recv(timeout=10))
        if msg["type"] == "state" and "cycle" in msg:
            out.append(msg)
    return out


def _spread_m(states: list[dict]) -> float:
    """How far the readings moved: the largest change of any sensor's reading over the span [m]."""
    ranges = np.array([[4.0 if r is None else r for r in s["cycle"]["ranges_m"]] for s in states])
    return float((ranges.max(axis=0) - ranges.min(axis=0)).max())


def test_hil_web_shows_the_emulator_and_the_page_drives_and_stops_it(synthetic_onnx, tmp_path):
    out = tmp_path / "hil"
    cmd = [sys.executable, "-m", "echodrive", "hil", "--model", str(synthetic_onnx), "--realtime",
           "--steps", "100000", "--web", "127.0.0.1:0", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=cli_env())  # fmt: skip
    try:
        url = proc.stderr.readline().strip()
        assert url.startswith("http://127.0.0.1:"), url
        host, token = url.split("/")[2], url.split("#token=")[1]
        with connect(f"ws://{host}/ws", origin=f"http://{host}", open_timeout=STARTUP_S) as ws:
            seq = iter(range(1, 10**6))

            def send(**fields):
                ws.send(json.dumps({"token": token, "seq": next(seq), **fields}))

            first = _states(ws, 1.0)
            assert first and first[-1]["link"]["connected"]
            send(type="mode", mode="paused")
            _states(ws, 0.5)
            standing = _spread_m(_states(ws, 1.5))
            send(type="mode", mode="manual")
            t0, driven = time.monotonic(), []
            while time.monotonic() - t0 < 1.5:  # spin on the spot: always free to move
                send(type="drive", left=-300, right=300)
                driven += _states(ws, 0.1)
            assert {s["cycle"]["motion"] for s in driven[3:]} == {"MANUAL"}
            moving = _spread_m(driven)
            assert moving > max(0.3, 3 * standing), (standing, moving)
            send(type="estop")
            stopped = _states(ws, 1.0)[3:]
            assert {s["cycle"]["motion"] for s in stopped} == {"STOP"}
    finally:
        proc.terminate()
        proc.wait(timeout=60)
        proc.stderr.close()
    events = read_telemetry(out / "telemetry.jsonl").runs[0].events
    assert [e["to"] for e in events if e["kind"] == "mode"] == ["paused", "manual"]
    assert any(e["kind"] == "estop" and e["latched"] for e in events)
