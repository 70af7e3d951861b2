"""The car config: defaults, the example file, trim/inversion and every bad field."""

from __future__ import annotations

from pathlib import Path

import pytest

from echodrive.deploy.carconfig import CarConfig, MotorConfig, load_car_config
from echodrive.deploy.recovery_config import RecoveryConfig
from echodrive.errors import ConfigError
from echodrive.layout import (
    DEFAULT_MOTION_DUTY_PERMILLE,
    SENSOR_ANGLES_DEG,
    Action,
    Motion,
    sensor_layout,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "deploy" / "car.example.toml"


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "car.toml"
    path.write_text(text)
    return path


def test_no_file_gives_the_emulator_calibrated_defaults():
    cfg = load_car_config(None)
    assert cfg.wire_duty_permille == DEFAULT_MOTION_DUTY_PERMILLE
    assert cfg.recovery and cfg.recovery_settings == ()
    assert cfg.sensor_angles_deg == SENSOR_ANGLES_DEG
    assert cfg.timing.watchdog_timeout_s == pytest.approx(0.2)
    assert cfg.expected_layout() == sensor_layout()


def test_example_file_loads_and_equals_the_defaults():
    assert load_car_config(EXAMPLE) == CarConfig(name="example-car")


def test_trim_and_inversion_change_the_wire_duty_only(tmp_path):
    path = _write(
        tmp_path,
        """
[motors.left]
trim = 0.9
inverted = true
[motors.right]
trim = 1.2
[duty_permille]
forward = [600, 600]
""",
    )
    cfg = load_car_config(path)
    assert cfg.duty_permille[Action.FORWARD] == (600, 600)
    assert cfg.wire_duty_permille[Action.FORWARD] == (-540, 720)
    assert cfg.wire_duty_permille[Action.STOP] == (0, 0)
    assert cfg.wire_duty_permille[Action.LEFT] == (-270, 840)


def test_manoeuvre_duties_and_recovery_settings_come_from_the_file(tmp_path):
    path = _write(
        tmp_path,
        """
[motors.right]
inverted = true
[duty_permille]
spin_left = [-300, 300]
reverse = [-150, -150]
[recovery]
clear_m = 1.2
idle_s = 5
""",
    )
    cfg = load_car_config(path)
    assert cfg.duty_permille[Motion.SPIN_LEFT] == (-300, 300)
    assert cfg.wire_duty_permille[Motion.SPIN_LEFT] == (-300, -300)
    assert cfg.wire_duty_permille[Motion.REVERSE] == (-150, 150)
    assert cfg.wire_duty_permille[Motion.SPIN_RIGHT] == (200, 200)  # default, inverted right
    brought = RecoveryConfig(radius_m=1.0, period_s=0.1, spin_rate_radps=1.2, reverse_speed_mps=0.5)
    mine = cfg.recovery_config(brought)
    assert (mine.clear_m, mine.idle_s, mine.blocked_s) == (1.2, 5.0, brought.blocked_s)
    off = load_car_config(_write(tmp_path, "[recovery]\nenabled = false\n"))
    assert off.recovery is False


def test_four_duty_pairs_take_the_manoeuvres_defaults():
    cfg = CarConfig(duty_permille=((600, 600), (0, 0), (300, 700), (700, 300)))
    assert cfg.duty_permille[len(Action) :] == DEFAULT_MOTION_DUTY_PERMILLE[len(Action) :]


def test_trimmed_duty_is_clipped_to_full_scale():
    cfg = CarConfig(
        duty_permille=((900, 900), (0, 0), (300, 700), (700, 300)),
        left=MotorConfig(trim=1.5),
    )
    assert cfg.wire_duty_permille[Action.FORWARD] == (1000, 900)


def test_sensor_angles_feed_the_expected_model_layout(tmp_path):
    angles = [-80, -60, -30, 0, 30, 60, 80]
    cfg = load_car_config(_write(tmp_path, f"[sensors]\nangles_deg = {angles}\n"))
    assert cfg.expected_layout()["sensor_angles_deg"] == [float(a) for a in angles]


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ("[motors.left]\ntrim = 3.0\n", "motors.left.trim"),
        ("[motors.left]\ntrim = 'x'\n", "motors.left.trim"),
        ("[motors.right]\ninverted = 1\n", "motors.right.inverted"),
        ("[motors.right]\ninvert = true\n", "motors.right.invert"),
        ("[duty_permille]\nforward = [500]\n", "duty_permille.forward"),
        ("[duty_permille]\nforward = [500, 1001]\n", "duty_permille.forward"),
        ("[duty_permille]\nforward = [500.5, 500]\n", "duty_permille.forward"),
        ("[duty_permille]\nstop = [10, 10]\n", "duty_permille.stop"),
        ("[duty_permille]\nmanual = [100, 100]\n", "duty_permille.manual"),
        ("[duty_permille]\nreverse = [-1001, -500]\n", "duty_permille.reverse"),
        ("[recovery]\nenabled = 1\n", "recovery.enabled"),
        ("[recovery]\nclear_m = -1.0\n", "recovery.clear_m"),
        ("[recovery]\nclear_m = 'far'\n", "recovery.clear_m"),
        ("[recovery]\nradius_m = 2.0\n", "recovery.radius_m"),
        ("[runtime]\nwatchdog_timeout_s = 0\n", "runtime.watchdog_timeout_s"),
        ("[runtime]\nwatchdog_timeout_s = nan\n", "runtime.watchdog_timeout_s"),
        ("[runtime]\nwatchdog_ms = 200\n", "runtime.watchdog_ms"),
        (
            "[runtime]\nreconnect_backoff_initial_s = 0.5\nreconnect_backoff_max_s = 0.1\n",
            "reconnect_backoff_max_s",
        ),
        ("[sensors]\nangles_deg = [0, 30]\n", "sensors.angles_deg"),
        ("[sensors]\nangles_deg = [0, 0, 0, 0, 0, 0, 'a']\n", "sensors.angles_deg[6]"),
        ("[car]\nname = 7\n", "car.name"),
        ("[web]\ntoken = 'short'\n", "web.token"),
        ("[web]\ntoken = 12345678901234567\n", "web.token"),
        ("[web]\npassword = 'x'\n", "web.password"),
        ("car = 3\n", "car"),
        ("[wheels]\n", "wheels"),
        ("[motors\n", "not valid TOML"),
    ],
)
def test_bad_field_is_a_config_error_naming_file_and_field(tmp_path, text, names):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_car_config(path)
    assert str(path) in str(info.value)
    assert names in str(info.value)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_car_config(tmp_path / "nope.toml")
