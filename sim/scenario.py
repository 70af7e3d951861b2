"""Typed scenario settings: the world's geometry, traffic and sensor model.

Every field carries its unit; :func:`validate` names the field and the allowed
range of anything out of bounds. The default scenario, ``DEFAULT_SCENARIO``,
is ``urban``, a version of the paper's Figure 1: a ring road, a four-arm
crossing with a roundabout at its centre, vehicles on the lanes and walkers
(animals, pedestrians) moving at random.

The vehicle and walker fields keep the colours the paper's figure draws them
in (``red_*``, ``orange_*``): :func:`scenario_hash` covers the field names,
and every run folder records that hash, so renaming a field would make
every existing run refuse to resume or export.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass

from echodrive.errors import ConfigError

#: The paper's ego speed, 10 km/h (Section III-A).
EGO_SPEED_MPS = 10.0 / 3.6  # [m/s]
CONTROL_PERIOD_S = 0.1  # [s] one step of the environment
#: The scenario every command and environment uses unless told otherwise.
DEFAULT_SCENARIO = "urban"


@dataclass(frozen=True)
class ScenarioConfig:
    """All settings of one world. Geometry is centred on the origin, y up."""

    name: str = DEFAULT_SCENARIO
    # --- road network -----------------------------------------------------
    map_half_size_m: float = 40.0  # [m] outer border is the square |x|,|y| <= this
    road_width_m: float = 7.0  # [m] two lanes of 3.5 m
    roundabout_radius_m: float = 11.0  # [m] outer edge of the circulating road
    island_radius_m: float = 4.0  # [m] central island the car must go around
    arc_segment_deg: float = 5.0  # [deg] polygon step of the roundabout's outer edge
    # --- ego car (paper: constant 10 km/h while moving) ---------------------
    ego_speed_mps: float = EGO_SPEED_MPS  # [m/s]
    turn_rate_radps: float = 1.2  # [rad/s] LEFT/RIGHT yaw rate: 2.3 m turn radius at 10 km/h
    ego_radius_m: float = 1.0  # [m] car modelled as a disc, like the paper's blue circle
    control_period_s: float = CONTROL_PERIOD_S  # [s]
    spawn_clearance_m: float = 8.0  # [m] no obstacle closer than this at reset
    # --- traffic ----------------------------------------------------------
    # "idm": vehicles follow the Intelligent Driver Model and yield at merges, walkers
    # never step into anything (sim/idm.py, sim/traffic.py). "constant": vehicles keep
    # their speed through everything and walkers walk into anything (urban-hostile).
    traffic_model: str = "idm"
    num_red: int = 8  # vehicles following the lanes and the roundabout (red in Figure 1)
    red_speed_min_mps: float = 1.0  # [m/s] lowest desired speed v0 (drawn per vehicle)
    red_speed_max_mps: float = 2.5  # [m/s] highest v0: below the ego's, it cannot see behind it
    red_radius_m: float = 1.0  # [m]
    num_orange: int = 6  # walkers: animals / pedestrians moving at random (orange in Figure 1)
    orange_speed_min_mps: float = 0.5  # [m/s]
    orange_speed_max_mps: float = 1.5  # [m/s]
    orange_radius_m: float = 0.4  # [m]
    orange_turn_interval_s: float = 2.0  # [s] mean time between random heading changes
    # --- Intelligent Driver Model (Treiber, Hennecke and Helbing 2000), traffic_model "idm" --
    idm_a_max_mps2: float = 1.0  # [m/s^2] a: maximum acceleration
    idm_b_mps2: float = 1.5  # [m/s^2] b: comfortable deceleration
    idm_T_s: float = 1.5  # [s] T: desired time headway
    idm_s0_m: float = 2.0  # [m] s0: minimum gap to the obstacle ahead (standstill)
    idm_delta: float = 4.0  # delta: acceleration exponent
    idm_lookahead_m: float = 12.0  # [m] how far along its route a vehicle looks for obstacles
    path_half_width_m: float = (
        1.5  # [m] an obstacle whose disc comes this close to the route is in path
    )
    merge_zone_radius_m: float = 3.0  # [m] conflict zone around a merge; its stop line
    merge_gap_s: float = 3.0  # [s] a merging vehicle waits while traffic is this close to the zone
    walker_margin_m: float = 0.1  # [m] walkers keep this clear of the car, vehicles, each other
    # A car that has stood still this long is passed like a parked car: vehicles then yield to
    # it only if their body would come within pass_clearance_m of it, not their whole path
    # width, so a vehicle stopped for a car waiting beside its lane does not wait forever.
    pass_after_s: float = 2.0  # [s] of the car standing still
    pass_clearance_m: float = 0.05  # [m] kept between a passing vehicle and the standing car
    # --- HC-SR04 sensor model ---------------------------------------------
    beam_width_deg: float = 15.0  # [deg] full cone, sampled by rays_per_sensor rays
    rays_per_sensor: int = 5
    range_noise_std_m: float = 0.0  # [m] 1-sigma Gaussian noise on the true distance, seeded
    range_noise_frac: float = 0.0  # 1-sigma noise as a fraction of the true distance, added
    echo_dropout_prob: float = 0.0  # chance per reading of a lost echo (reads no echo)
    slot_delays: bool = False  # each reading is as old as its firing slot (sensors.py)
    oblique_echo_loss: bool = False  # smooth walls give no echo beyond oblique_cutoff_deg
    oblique_cutoff_deg: float = 45.0  # [deg] from a wall's normal, when oblique_echo_loss
    speed_of_sound_mps: float = 343.0  # [m/s] at 20 degC: echo time = 2 d / c
    # --- episode ----------------------------------------------------------
    max_steps: int = 1000  # truncation (paper's runs; the benchmark setting)
    reward_step: float = 5.0  # paper, Section III-A
    reward_crash: float = -500.0  # paper, Section III-A


_RANGES: dict[str, tuple[float, float]] = {
    "map_half_size_m": (20.0, 200.0),
    "road_width_m": (3.0, 20.0),
    "roundabout_radius_m": (3.0, 50.0),
    "island_radius_m": (0.5, 45.0),
    "arc_segment_deg": (0.5, 30.0),
    "ego_speed_mps": (0.1, 20.0),
    "turn_rate_radps": (0.05, 10.0),
    "ego_radius_m": (0.05, 3.0),
    "control_period_s": (0.001, 1.0),
    "spawn_clearance_m": (0.0, 50.0),
    "num_red": (0, 64),
    "red_speed_min_mps": (0.0, 20.0),
    "red_speed_max_mps": (0.0, 20.0),
    "red_radius_m": (0.05, 3.0),
    "num_orange": (0, 64),
    "orange_speed_min_mps": (0.0, 20.0),
    "orange_speed_max_mps": (0.0, 20.0),
    "orange_radius_m": (0.05, 3.0),
    "orange_turn_interval_s": (0.01, 1000.0),
    "idm_a_max_mps2": (0.1, 10.0),
    "idm_b_mps2": (0.1, 10.0),
    "idm_T_s": (0.0, 10.0),
    "idm_s0_m": (0.1, 20.0),
    "idm_delta": (1.0, 10.0),
    "idm_lookahead_m": (1.0, 100.0),
    "path_half_width_m": (0.05, 5.0),
    "merge_zone_radius_m": (0.5, 10.0),
    "merge_gap_s": (0.0, 30.0),
    "walker_margin_m": (0.0, 2.0),
    "pass_after_s": (0.0, 1e9),
    "pass_clearance_m": (0.0, 5.0),
    "beam_width_deg": (0.0, 60.0),
    "rays_per_sensor": (1, 31),
    "range_noise_std_m": (0.0, 1.0),
    "range_noise_frac": (0.0, 0.5),
    "echo_dropout_prob": (0.0, 1.0),
    "oblique_cutoff_deg": (0.0, 90.0),
    "speed_of_sound_mps": (300.0, 400.0),
    "max_steps": (1, 10_000_000),
    "reward_step": (-1e6, 1e6),
    "reward_crash": (-1e6, 1e6),
}


TRAFFIC_MODELS = ("idm", "constant")
_BOOLS = ("slot_delays", "oblique_echo_loss")


def validate(cfg: ScenarioConfig) -> ScenarioConfig:
    """Return ``cfg`` if every field is in range, else raise ConfigError naming it."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.name == "name":
            if not isinstance(cfg.name, str) or not cfg.name:
                raise ConfigError(
                    f"scenario field 'name' must be a non-empty string, got {cfg.name!r}"
                )
            continue
        if f.name == "traffic_model":
            if value not in TRAFFIC_MODELS:
                raise ConfigError(
                    f"scenario field 'traffic_model' must be one of {', '.join(TRAFFIC_MODELS)}, "
                    f"got {value!r}"
                )
            continue
        if f.name in _BOOLS:
            if not isinstance(value, bool):
                raise ConfigError(f"scenario field '{f.name}' must be true or false, got {value!r}")
            continue
        lo, hi = _RANGES[f.name]
        want_int = f.type in ("int", int)
        ok_type = isinstance(value, int) if want_int else isinstance(value, (int, float))
        if isinstance(value, bool) or not ok_type:
            kind = "an integer" if want_int else "a number"
            raise ConfigError(f"scenario field '{f.name}' must be {kind}, got {value!r}")
        if not (math.isfinite(value) and lo <= value <= hi):
            raise ConfigError(
                f"scenario field '{f.name}' = {value!r} is outside the allowed range [{lo}, {hi}]"
            )
    _check_geometry(cfg)
    return cfg


def _check_geometry(cfg: ScenarioConfig) -> None:
    half_road = cfg.road_width_m / 2
    inner = cfg.map_half_size_m - cfg.road_width_m
    if cfg.island_radius_m + 2 * cfg.ego_radius_m >= cfg.roundabout_radius_m:
        raise ConfigError(
            "scenario field 'island_radius_m' leaves no room for the car in the roundabout: "
            f"needs island_radius_m + 2 * ego_radius_m < roundabout_radius_m ({cfg.roundabout_radius_m})"
        )
    if cfg.roundabout_radius_m <= half_road or cfg.roundabout_radius_m >= inner - 1.0:
        raise ConfigError(
            f"scenario field 'roundabout_radius_m' must lie in ({half_road}, {inner - 1.0}) "
            "so the roundabout sits between the arms and the ring road"
        )
    if cfg.red_speed_min_mps > cfg.red_speed_max_mps:
        raise ConfigError("scenario field 'red_speed_min_mps' must not exceed 'red_speed_max_mps'")
    if cfg.orange_speed_min_mps > cfg.orange_speed_max_mps:
        raise ConfigError(
            "scenario field 'orange_speed_min_mps' must not exceed 'orange_speed_max_mps'"
        )
    if cfg.path_half_width_m < cfg.red_radius_m:
        raise ConfigError(
            "scenario field 'path_half_width_m' must be at least 'red_radius_m': a vehicle must "
            "see everything it could touch"
        )
    v = cfg.red_speed_max_mps
    need = (
        cfg.idm_s0_m
        + v * cfg.idm_T_s
        + v * v / (2 * math.sqrt(cfg.idm_a_max_mps2 * cfg.idm_b_mps2))
    )
    if cfg.idm_lookahead_m < need:
        raise ConfigError(
            f"scenario field 'idm_lookahead_m' = {cfg.idm_lookahead_m} is shorter than the IDM's "
            f"desired gap to a stopped obstacle at red_speed_max_mps ({need:.2f} m)"
        )
    if 2 * cfg.ego_radius_m >= cfg.road_width_m / 2:
        raise ConfigError(
            "scenario field 'ego_radius_m' is too large for a lane of half the road width"
        )


#: HC-SR04 imperfections of ``urban-hcsr04``: 1 cm + 0.5% of range noise (1 sigma), 2% lost
#: echoes, readings as old as their firing slot, no echo from walls met beyond 45 degrees.
HCSR04_SENSOR = {
    "range_noise_std_m": 0.01,
    "range_noise_frac": 0.005,
    "echo_dropout_prob": 0.02,
    "slot_delays": True,
    "oblique_echo_loss": True,
    "oblique_cutoff_deg": 45.0,
}

SCENARIOS: dict[str, ScenarioConfig] = {
    DEFAULT_SCENARIO: ScenarioConfig(),
    # Stress test: the traffic of the first release, which neither brakes nor yields:
    # vehicles drive through the car and each other, walkers walk into anything.
    "urban-hostile": ScenarioConfig(name="urban-hostile", traffic_model="constant"),
    # urban with the sensor a real car has (see HCSR04_SENSOR).
    "urban-hcsr04": ScenarioConfig(name="urban-hcsr04", **HCSR04_SENSOR),
    # Static world for debugging the sensor model and the learners' plumbing.
    "empty-roads": ScenarioConfig(name="empty-roads", num_red=0, num_orange=0),
}


def get_scenario(scenario: str | ScenarioConfig = DEFAULT_SCENARIO, **overrides) -> ScenarioConfig:
    """Look up a named scenario (or take a config), apply overrides, validate."""
    if isinstance(scenario, ScenarioConfig):
        cfg = scenario
    else:
        if scenario not in SCENARIOS:
            raise ConfigError(
                f"unknown scenario {scenario!r}; known: {', '.join(sorted(SCENARIOS))}"
            )
        cfg = SCENARIOS[scenario]
    if overrides:
        names = {f.name for f in dataclasses.fields(ScenarioConfig)}
        for key in overrides:
            if key not in names:
                raise ConfigError(f"unknown scenario field {key!r}")
        cfg = dataclasses.replace(cfg, **overrides)
    return validate(cfg)


def scenario_hash(cfg: ScenarioConfig) -> str:
    """Hex SHA-256 of the canonical JSON of every field: names a world exactly."""
    blob = json.dumps(dataclasses.asdict(cfg), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()
