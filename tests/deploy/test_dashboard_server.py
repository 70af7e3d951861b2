"""The live page's server: the page itself, the state stream, and who may control the car.

A websocket from another origin, or to a loopback server under another host
name, is refused at the handshake; a control message without the token is
refused on loopback and off it; 10,000 bad messages change nothing and the
server goes on.
"""

from __future__ import annotations

import json
import random
import select
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request

import pytest
from run_process import PROC_TIMEOUT_S, PtyDevice, assert_refused, web_runtime
from runtime_fakes import FakePolicy, frame
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from echodrive.deploy.dashboard.controls import Controls, Mode
from echodrive.deploy.dashboard.live import LiveState
from echodrive.deploy.dashboard.server import DashboardServer, parse_web_address
from echodrive.deploy.telemetry import read_telemetry
from echodrive.errors import ConfigError
from echodrive.firmware_bridge.fields import NO_ECHO_BIT
from echodrive.firmware_bridge.messages import SensorStatus
from echodrive.layout import Motion
from echodrive.testing.cli import cli_env

TOKEN = "a-token-of-twenty-chars"


class ShieldedPolicy(FakePolicy):
    def allowed(self, ranges) -> list[bool]:
        return [ranges[3] > 1.0, True, True, True]


@pytest.fixture
def server(request):
    host = getattr(request, "param", "127.0.0.1")
    live = LiveState(Controls(400), ShieldedPolicy(), {"model": "m.onnx", "algorithm": "fake"})
    live.observe(frame(3, near_mm=800), 2, 2, (300, 700), 120, [0.8] * 7)
    with DashboardServer(live, host, 0, TOKEN) as srv:
        yield srv


def _ws(srv, origin: str | None = "same", host: str | None = None):
    """A websocket to the server, as a browser at ``host`` (the Host it asks for) would open it."""
    host = host or f"127.0.0.1:{srv.port}"
    origin = f"http://{host}" if origin == "same" else origin
    sock = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
    return connect(f"ws://{host}/ws", sock=sock, origin=origin, open_timeout=10)


def _messages(ws, kind: str, n: int) -> list[dict]:
    out = []
    while len(out) < n:
        msg = json.loads(ws.recv(timeout=10))
        if msg["type"] == kind:
            out.append(msg)
    return out


def test_the_page_is_served_from_the_package_with_no_outside_source(server):
    base = f"http://127.0.0.1:{server.port}"
    with urllib.request.urlopen(base + "/", timeout=10) as resp:
        html = resp.read().decode()
        assert resp.headers["Content-Security-Policy"].startswith("default-src 'self'")
    assert '<script src="/app.js">' in html and "http" not in html.replace("http-equiv", "")
    for path in ("/app.js", "/style.css"):
        with urllib.request.urlopen(base + path, timeout=10) as resp:
            assert resp.status == 200 and b"https://" not in resp.read()
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(base + "/../deploy/cli.py", timeout=10)
    assert info.value.code == 404


def test_the_state_streams_with_the_cycle_and_the_controls(server):
    with _ws(server) as ws:
        about = json.loads(ws.recv(timeout=10))
        assert about["type"] == "about" and about["model"] == "m.onnx"
        assert about["angles_deg"][0] == -75.0
        t0 = time.monotonic()
        states = _messages(ws, "state", 5)
        assert time.monotonic() - t0 < 5.0
    cycle = states[-1]["cycle"]
    assert cycle["ranges_m"][3] == 0.8 and cycle["ranges_m"][6] is None
    assert cycle["no_echo"] == [False] * 6 + [True] and cycle["motion"] == "LEFT"
    assert cycle["allowed"] == [False, True, True, True]
    assert states[-1]["controls"]["mode"] == "policy"
    assert states[-1]["latency_us"]["p99"] == 120.0


@pytest.mark.parametrize(
    ("origin", "host"),
    [
        ("http://evil.example", None),  # another site open in the same browser
        (None, None),  # no Origin: not a browser page of ours
        ("http://evil.example:80", "evil.example:80"),  # a DNS name rebound to 127.0.0.1
    ],
)
def test_a_websocket_from_elsewhere_is_refused_at_the_handshake(server, origin, host):
    with pytest.raises(InvalidStatus) as info, _ws(server, origin=origin, host=host):
        pass
    assert info.value.response.status_code == 403
    assert sum(server.refused.values()) == 1


@pytest.mark.parametrize("server", ["127.0.0.1", "0.0.0.0"], indirect=True)
def test_control_needs_the_token_on_loopback_and_off_it(server):
    controls = server.live.controls
    with _ws(server) as ws:
        ws.send(json.dumps({"seq": 1, "type": "mode", "mode": "manual"}))
        ws.send(json.dumps({"token": "guess", "seq": 2, "type": "mode", "mode": "manual"}))
        ws.send(json.dumps({"token": TOKEN, "seq": 3, "type": "mode", "mode": "paused"}))
        _wait(lambda: controls.mode == Mode.PAUSED)
    assert server.refused["bad_token"] == 2 and server.accepted == 1
    assert server.loopback == (server.host == "127.0.0.1")


def _wait(condition, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def _bad_messages(rng: random.Random, n: int):
    """Garbage, oversized, wrong-token, out-of-order and ill-typed control messages."""
    good = {"token": TOKEN, "type": "drive", "left": 300, "right": 300}
    for i in range(n):
        kind = i % 8
        if kind == 0:
            yield bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200)))
        elif kind == 1:
            yield "".join(chr(rng.randrange(32, 0x2FFF)) for _ in range(rng.randrange(1, 100)))
        elif kind == 2:
            yield json.dumps({**good, "seq": 10**6, "pad": "x" * 600})
        elif kind == 3:
            yield json.dumps({**good, "seq": 10**6 + i, "token": TOKEN[:-1] + "?"})
        elif kind == 4:
            yield json.dumps({**good, "seq": rng.randrange(-5, 1)})  # never above the last
        elif kind == 5:
            yield json.dumps(
                {**good, "seq": 10**6 + i, "left": rng.choice([1001, -2000, 1.5, "9", None, True])}
            )
        elif kind == 6:
            yield json.dumps(
                {**good, "seq": 10**6 + i, "type": rng.choice(["go", "", 7, None, ["estop"]])}
            )
        else:
            yield json.dumps(rng.choice([[], 3, "estop", None, {"type": "estop"}]))


def test_ten_thousand_bad_messages_send_no_command_and_the_server_goes_on(server):
    controls = server.live.controls
    with _ws(server) as ws:
        ws.send(json.dumps({"token": TOKEN, "seq": 0, "type": "mode", "mode": "manual"}))
        _wait(lambda: controls.mode == Mode.MANUAL)
        controls.take_events()
        for message in _bad_messages(random.Random(7), 10_000):
            ws.send(message)
            assert controls.command(int(Motion.FORWARD), 500, 500) == (int(Motion.STOP), 0, 0)
        _wait(lambda: sum(server.refused.values()) == 10_000, timeout_s=60)
        assert controls.take_events() == [] and not controls.estop
        assert controls.state()["drive"] is None
        ws.send(json.dumps({"token": TOKEN, "seq": 10**7, "type": "estop"}))  # still listening
        _wait(lambda: controls.estop)
        assert _messages(ws, "state", 1)[0]["page"]["refused"]["bad_token"] > 0


def test_a_bad_address_or_a_port_in_use_is_a_config_error(server):
    for text in ("http", "8080x", "host:99999"):
        with pytest.raises(ConfigError, match="--web"):
            parse_web_address(text)
    assert parse_web_address("8080") == ("127.0.0.1", 8080)
    assert parse_web_address("0.0.0.0:80") == ("0.0.0.0", 80)
    live = server.live
    with pytest.raises(ConfigError, match=str(server.port)):
        DashboardServer(live, "127.0.0.1", server.port, TOKEN).start()


# -- echodrive run --web, as a process ----------------------------------------------------


def test_run_with_web_obeys_the_page_and_logs_its_changes(synthetic_table, tmp_path):
    with web_runtime(synthetic_table, tmp_path) as (url, device, proc):
        host = url.split("/")[2]
        token = url.split("#token=")[1]
        with connect(f"ws://{host}/ws", origin=f"http://{host}", open_timeout=10) as ws:
            about = json.loads(ws.recv(timeout=10))
            assert (about["model"], about["algorithm"]) == ("qtable.npz", "sarsa")
            ws.send(json.dumps({"token": token, "seq": 1, "type": "mode", "mode": "manual"}))
            t0 = time.time()
            for seq in range(2, 12):  # one second of driving, a command every 100 ms
                ws.send(json.dumps({"token": token, "seq": seq, "type": "drive", "left": 900,
                                    "right": -100}))  # fmt: skip
                time.sleep(0.1)
            manual = [c for c in device.since(t0) if c.action == Motion.MANUAL]
            assert manual and {(c.left_permille, c.right_permille) for c in manual} == {(400, -100)}
            ws.send(json.dumps({"token": token, "seq": 12, "type": "estop"}))
            t1 = time.time()
            _wait(lambda: device.first_after(t1, lambda c: c.action == Motion.STOP))
            time.sleep(0.3)
            assert {c.action for c in device.since(t1 + 0.1)} == {Motion.STOP}
        proc.terminate()
        assert proc.wait(timeout=30) == 0
    events = read_telemetry(tmp_path / "t.jsonl").runs[0].events
    changes = [
        (e["kind"], e.get("to", e.get("latched"))) for e in events if e["kind"] in ("mode", "estop")
    ]
    assert changes == [("mode", "manual"), ("estop", True)]


BLOCK_WEBSOCKETS = (
    "import sys, importlib.abc\n"
    "class Block(importlib.abc.MetaPathFinder):\n"
    "    def find_spec(self, name, path=None, target=None):\n"
    "        if name.split('.')[0] == 'websockets':\n"
    "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
    "sys.meta_path.insert(0, Block())\n"
    "from echodrive.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


@pytest.mark.parametrize(
    ("web", "blocked", "needle"),
    [("8080", True, "pip install 'echodrive[web]'"), ("127.0.0.1:http", False, "--web")],
)
def test_run_refuses_web_without_the_extra_or_with_a_bad_address(
    web, blocked, needle, synthetic_table
):
    with PtyDevice() as device:
        start = (
            [sys.executable, "-c", BLOCK_WEBSOCKETS]
            if blocked
            else [sys.executable, "-m", "echodrive"]
        )
        out = subprocess.run(
            [*start, "run", "--model", str(synthetic_table), "--link", f"serial:{device.path}", "--web", web],
            capture_output=True, text=True, timeout=PROC_TIMEOUT_S, env=cli_env(),
        )  # fmt: skip
        ready, _, _ = select.select([device.master], [], [], 0)
    assert_refused(out, needle)
    assert not ready


def test_the_token_comes_from_the_environment_then_the_car_config_then_fresh(monkeypatch):
    from echodrive.deploy.dashboard import TOKEN_ENV, page_token

    monkeypatch.delenv(TOKEN_ENV, raising=False)
    fresh = {page_token() for _ in range(3)}
    assert len(fresh) == 3 and all(len(t) >= 16 for t in fresh)
    assert page_token("from-the-car-config") == "from-the-car-config"
    monkeypatch.setenv(TOKEN_ENV, "from-the-environment")
    assert page_token("from-the-car-config") == "from-the-environment"
    monkeypatch.setenv(TOKEN_ENV, "short")
    with pytest.raises(ConfigError, match=TOKEN_ENV):
        page_token()


def test_a_refused_frame_shows_its_faulty_sensor_and_no_decision():
    """A frame the loop refuses (a stuck sensor) is shown as it came, marked, not acted on."""
    live = LiveState(Controls(400), ShieldedPolicy(), {"model": "m", "algorithm": "fake"})
    status = [0, 0, int(SensorStatus.STUCK), 0, 0, 0, NO_ECHO_BIT]
    live.observe(frame(9, status=status), None, None, (0, 0), 0, None)
    cycle = live.snapshot()["cycle"]
    assert cycle["faulty"] == [False, False, True, False, False, False, False]
    assert cycle["no_echo"][6] and not cycle["acted_on"]
    assert (cycle["action"], cycle["motion"], cycle["allowed"]) == (None, None, None)
    assert live.snapshot()["latency_us"] is None  # a refused frame has no cycle latency
