"""The car config: defaults, the example file, trim/inversion and every bad field."""

from __future__ import annotations

from pathlib import Path

import pytest

from echodrive.deploy.carconfig import CarConfig, MotorConfig, load_car_config
from echodrive.errors import ConfigError
from echodrive.layout import DEFAULT_DUTY_PERMILLE, SENSOR_ANGLES_DEG, Action, sensor_layout

EXAMPLE = Path(__file__).resolve().parents[2] / "deploy" / "car.example.toml"


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "car.toml"
    path.write_text(text)
    return path


def test_no_file_gives_the_emulator_calibrated_defaults():
    cfg = load_car_config(None)
    assert cfg.wire_duty_permille == DEFAULT_DUTY_PERMILLE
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
        ("[duty_permille]\nreverse = [-500, -500]\n", "duty_permille.reverse"),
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
