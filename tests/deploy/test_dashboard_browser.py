"""The live page in a real browser (headless chromium, driven by selenium) against
``echodrive run --web`` and a device on a pty: what the person sees, and what the
device gets when they press the buttons; and against ``echodrive hil --web``, where
the page watches, drives and stops the emulated car.

The device offers a sensor frame every 50 ms, its front reading a function of
the frame's number, and keeps the time of every command it gets on the
system clock, which the browser shares: a click is timed by the page itself
(a selenium call took over 0.6 s on a loaded machine). Chromium and
chromedriver come from .ci/system-packages.sh.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from run_process import front_mm, web_runtime

from echodrive.deploy.telemetry import read_telemetry
from echodrive.layout import Motion

ESTOP_BOUND_S = 0.2  # [s] the click -> the device sees STOP
DEAD_MAN_BOUND_S = 0.5  # [s] the page closes -> the device sees STOP

webdriver = pytest.importorskip(
    "selenium.webdriver", reason="selenium: pip install 'echodrive[dev]'"
)
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
if not (CHROMIUM and CHROMEDRIVER):
    pytest.skip(
        "chromium and chromedriver: .ci/system-packages.sh installs them", allow_module_level=True
    )


def _wait(condition, timeout_s: float = 20.0, what: str = "the page"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def _browser():
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                "--window-size=1100,1000"):  # fmt: skip
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=webdriver.ChromeService(CHROMEDRIVER), options=options)


def _script_errors(driver) -> list[str]:
    return [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]


@pytest.fixture
def car(synthetic_table, tmp_path):
    """The runtime with --web on loopback against a streaming device; (url, device, process)."""
    with web_runtime(synthetic_table, tmp_path) as running:
        yield running


def _state(driver) -> dict | None:
    return driver.execute_script("return window.echodrive.state")


def test_the_page_shows_the_car_and_its_buttons_reach_the_device(car, tmp_path):
    url, device, proc = car
    driver = _browser()
    try:
        driver.get(url)
        _wait(lambda: driver.execute_script("return window.echodrive.updates") >= 5)
        # The sonar view follows the device: the front cone shows the frame's reading.
        cycle = _wait(lambda: (_state(driver) or {}).get("cycle"))
        assert round(cycle["ranges_m"][3] * 1000) == front_mm(cycle["seq"])
        assert cycle["no_echo"][6] and cycle["ranges_m"][6] is None
        assert driver.find_element("id", "link-state").text == "connected"
        assert _script_errors(driver) == []
        shot = tmp_path / "page.png"
        driver.save_screenshot(str(shot))
        _assert_not_blank(shot)

        # Manual drive: W held -> MANUAL commands with the capped forward duty.
        driver.find_element("css selector", "[data-mode=manual]").click()
        _wait(lambda: _state(driver)["controls"]["mode"] == "manual")
        t_drive = time.time()
        keys = webdriver.ActionChains(driver).key_down("w")
        keys.perform()
        manual = _wait(lambda: [c for c in device.since(t_drive) if c.action == Motion.MANUAL],
                       what="a MANUAL command")  # fmt: skip
        assert manual[0].left_permille == manual[0].right_permille == 300  # the slider's 300

        # E-stop, with W still held: the device sees STOP within 200 ms, and only STOP.
        driver.find_element("id", "estop").click()
        t_click = driver.execute_script("return window.echodrive.estopClickedAt") / 1000.0
        t_stop = _wait(lambda: device.first_after(t_click, lambda c: c.action == Motion.STOP))
        assert t_stop - t_click <= ESTOP_BOUND_S, t_stop - t_click
        time.sleep(0.5)
        assert {c.action for c in device.since(t_stop)} == {Motion.STOP}
        assert driver.find_element("id", "estop-state").text == "E-STOP LATCHED"
        keys.key_up("w").perform()

        # Cleared, the car is paused; manual again, then the page closes with W held.
        driver.find_element("id", "clear-estop").click()
        _wait(lambda: _state(driver)["controls"]["mode"] == "paused")
        driver.find_element("css selector", "[data-mode=manual]").click()
        _wait(lambda: _state(driver)["controls"]["mode"] == "manual")
        webdriver.ActionChains(driver).key_down("w").perform()
        t_again = time.time()
        _wait(lambda: device.first_after(t_again, lambda c: c.action == Motion.MANUAL))
        assert _script_errors(driver) == []
        # The page goes (a closed tab, a phone locked): when it left is the page's own clock.
        t_closed = (
            driver.execute_script("const t = Date.now(); location.href = 'about:blank'; return t;")
            / 1000.0
        )
    finally:
        driver.quit()
    t_dead = _wait(lambda: device.first_after(t_closed, lambda c: c.action == Motion.STOP))
    assert t_dead - t_closed <= DEAD_MAN_BOUND_S, t_dead - t_closed
    time.sleep(0.5)
    assert {c.action for c in device.since(t_dead)} == {Motion.STOP}

    proc.terminate()
    assert proc.wait(timeout=30) == 0
    kinds = [e["kind"] for e in read_telemetry(tmp_path / "t.jsonl").runs[0].events]
    assert kinds.count("estop") == 2 and "mode" in kinds


def test_a_page_without_the_token_watches_but_cannot_stop_or_drive(car):
    url, device, _ = car
    driver = _browser()
    try:
        driver.get(url.split("#")[0])
        _wait(lambda: driver.execute_script("return window.echodrive.updates") >= 3)
        driver.find_element("id", "estop").click()
        driver.find_element("css selector", "[data-mode=paused]").click()
        state = _wait(
            lambda: (s := _state(driver)) and s["page"]["refused"].get("bad_token") == 2 and s
        )
        assert state["controls"] == {**state["controls"], "estop": False, "mode": "policy"}
    finally:
        driver.quit()
    assert device.timed and not any(c.action == Motion.MANUAL for _, c in device.timed)


def _assert_not_blank(png: Path) -> None:
    from PIL import Image

    with Image.open(png) as img:
        colors = img.convert("RGB").getcolors(maxcolors=1 << 20)
    assert colors is None or len(colors) > 50, f"{png}: a blank page ({len(colors)} colours)"


def test_a_gamepads_left_stick_drives_in_manual_mode(car):
    """The browser's Gamepad API, with a pad whose left stick is pushed forward."""
    url, device, _ = car
    driver = _browser()
    try:
        driver.get(url)
        _wait(lambda: driver.execute_script("return window.echodrive.updates") >= 3)
        driver.execute_script(
            "navigator.getGamepads = () => [{connected: true, id: 'test pad', axes: [0, -1]}];"
        )
        driver.find_element("css selector", "[data-mode=manual]").click()
        t0 = time.time()
        manual = _wait(lambda: [c for c in device.since(t0) if c.action == Motion.MANUAL],
                       what="a MANUAL command from the stick")  # fmt: skip
        assert (manual[0].left_permille, manual[0].right_permille) == (300, 300)
        assert driver.find_element("id", "gamepad").text == "test pad"
        driver.execute_script("navigator.getGamepads = () => [];")  # the stick let go
        t1 = time.time()
        _wait(lambda: device.first_after(t1 + 0.4, lambda c: c.action == Motion.STOP))
        assert not [c for c in device.since(t1 + 0.5) if c.action == Motion.MANUAL]
    finally:
        driver.quit()


def test_the_page_watches_drives_and_stops_the_emulated_car(synthetic_onnx, tmp_path):
    """``echodrive hil --web`` in real time: in the browser, the sonar view shows the
    emulator's sweeps as the runtime received them, the keyboard spins the emulated
    car in manual mode, and the car stops when the page goes."""
    import subprocess
    import sys

    from echodrive.testing.cli import cli_env

    out = tmp_path / "hil"
    cmd = [sys.executable, "-m", "echodrive", "hil", "--model", str(synthetic_onnx), "--realtime",
           "--steps", "100000", "--web", "127.0.0.1:0", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=cli_env())  # fmt: skip
    driver = None
    try:
        url = proc.stderr.readline().strip()
        assert url.startswith("http://127.0.0.1:"), url
        driver = _browser()
        driver.get(url)
        # The emulator loads the simulator's kernels before it sweeps.
        _wait(lambda: (_state(driver) or {}).get("cycle"), timeout_s=120.0, what="a first sweep")
        seen = {}
        for _ in range(10):
            cycle = _state(driver)["cycle"]
            seen[cycle["seq"]] = cycle["ranges_m"]
            time.sleep(0.05)
        assert driver.find_element("id", "link-state").text == "connected"

        def spread(seconds: float) -> float:
            fronts, until = [], time.monotonic() + seconds
            while time.monotonic() < until:
                fronts.append([4.0 if r is None else r for r in _state(driver)["cycle"]["ranges_m"]])
                time.sleep(0.05)
            return float(np.ptp(np.array(fronts), axis=0).max())

        driver.find_element("css selector", "[data-mode=paused]").click()
        _wait(lambda: _state(driver)["controls"]["mode"] == "paused")
        standing = spread(1.5)
        driver.find_element("css selector", "[data-mode=manual]").click()
        _wait(lambda: _state(driver)["controls"]["mode"] == "manual")
        keys = webdriver.ActionChains(driver).key_down("a")  # turn left on the spot
        keys.perform()
        _wait(lambda: _state(driver)["cycle"]["motion"] == "MANUAL", what="a MANUAL command")
        spinning = spread(1.5)
        assert spinning > max(0.3, 3 * standing), (standing, spinning)
        assert _script_errors(driver) == []
        driver.execute_script("location.href = 'about:blank';")  # the page goes, A still held
        driver.quit()
        driver = None
        time.sleep(1.5)
    finally:
        if driver is not None:
            driver.quit()
        proc.terminate()
        proc.wait(timeout=60)
        proc.stderr.close()
    run = read_telemetry(out / "telemetry.jsonl").runs[0]
    # The page showed what the runtime received, sweep for sweep.
    for seq, ranges in seen.items():
        (row,) = np.flatnonzero(run.seq == seq)
        page = np.array([4.0 if r is None else r for r in ranges])
        got = np.where(np.isfinite(run.ranges_m[row]), run.ranges_m[row], 4.0)
        np.testing.assert_allclose(np.minimum(page, 4.0), np.minimum(got, 4.0), atol=1e-3)
    # Once the page was gone, the dead man turned every command into STOP.
    manual = np.flatnonzero(run.motions == Motion.MANUAL)
    assert manual.size > 5
    after = run.motions[manual[-1] + 1 :]
    assert after.size >= 5 and set(after.tolist()) == {Motion.STOP}
