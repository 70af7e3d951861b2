"""`echodrive sim --screenshot` through the real CLI, and its bad-input exits."""

from pathlib import Path

import numpy as np
import pygame
import pytest

from echodrive.sim.render import BORDER, EGO, ROAD
from echodrive.testing.cli import run_cli


def test_screenshot_shows_road_borders_and_car(tmp_path):
    out = tmp_path / "shot.png"
    res = run_cli(
        "sim", "--screenshot", str(out), "--steps", "20", "--policy", "rule", "--seed", "2"
    )
    assert res.returncode == 0, res.stderr
    assert out.stat().st_size > 1000
    px = np.transpose(pygame.surfarray.array3d(pygame.image.load(str(out))), (1, 0, 2)).reshape(
        -1, 3
    )
    for colour, least in ((ROAD, 10_000), (BORDER, 1_000), (EGO, 20)):
        assert (px == colour).all(axis=1).sum() >= least, colour
    assert not list(tmp_path.glob(".*tmp*"))


def test_bad_scenario_exits_2_without_traceback(tmp_path):
    res = run_cli("sim", "--scenario", "moon", "--screenshot", str(tmp_path / "x.png"))
    assert res.returncode == 2
    assert "unknown scenario 'moon'" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "x.png").exists()


def test_bad_policy_is_an_argparse_error():
    res = run_cli("sim", "--policy", "psychic", "--screenshot", "/tmp/never.png")
    assert res.returncode == 2 and "Traceback" not in res.stderr


NO_DISPLAY = {"DISPLAY": "", "WAYLAND_DISPLAY": "", "SDL_VIDEODRIVER": ""}


def test_window_without_a_display_says_so_and_points_at_screenshot():
    res = run_cli("sim", "--policy", "rule", "--seed", "3", env=NO_DISPLAY, timeout=120)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    line = res.stderr.strip().splitlines()[-1]
    assert "no display to open a window on" in line
    assert "echodrive sim --policy rule --seed 3 --steps 100 --screenshot FILE.png" in line


def test_window_on_a_display_that_cannot_be_opened_exits_2_instead_of_running_unseen():
    env = {**NO_DISPLAY, "DISPLAY": ":31999"}  # no X server listens there
    res = run_cli("sim", env=env, timeout=120)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    line = res.stderr.strip().splitlines()[-1]
    assert line.startswith("echodrive: error: ")
    assert "echodrive sim --policy rule --steps 100 --screenshot FILE.png" in line


def test_screenshot_of_an_exported_model_drives_with_it(tmp_path):
    from echodrive.testing.models import train_and_export

    model = train_and_export(tmp_path, "q-learning", 5) / "qtable.npz"
    out = tmp_path / "q.png"
    res = run_cli("sim", "--model", model, "--screenshot", out, "--steps", "5")
    assert res.returncode == 0, res.stderr
    assert out.stat().st_size > 1000


def test_model_and_policy_together_are_refused(tmp_path):
    res = run_cli(
        "sim", "--model", tmp_path, "--policy", "rule", "--screenshot", tmp_path / "x.png"
    )
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "not both" in res.stderr


def test_missing_model_is_named(tmp_path):
    res = run_cli("sim", "--model", tmp_path / "nope.onnx", "--screenshot", tmp_path / "x.png")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert f"{tmp_path / 'nope.onnx'}: no such run folder or model file" in res.stderr


def _file_in_the_way(tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("not a folder\n")
    return notes / "x.png", f"{notes} is a file, not a folder"


@pytest.mark.parametrize(
    "case",
    [
        _file_in_the_way,
        lambda tmp: (Path("/proc/x.png"), "cannot write in /proc"),
        lambda tmp: (tmp, "is a folder, not a file name"),
    ],
    ids=["file-in-the-way", "unwritable-folder", "a-folder"],
)
def test_unwritable_screenshot_path_exits_2_naming_it(tmp_path, case):
    target, reason = case(tmp_path)
    res = run_cli("sim", "--screenshot", target, "--steps", "1", timeout=120)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    message = res.stderr.strip()
    assert "\n" not in message
    assert message.startswith(f"echodrive: error: --screenshot {target}: ")
    assert reason in message
