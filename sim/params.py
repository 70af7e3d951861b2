"""The scenario as the float64 parameter vector the compiled kernels read.

Numba kernels take plain arrays, not dataclasses, so :func:`scenario_params`
flattens a :class:`~echodrive.sim.scenario.ScenarioConfig` once per world and
the kernels index it with the ``P_*`` constants below. Vehicles (``VEH``)
follow the lane routes; walkers (``WALK``) move at random anywhere.
"""

from __future__ import annotations

import math

import numpy as np

from echodrive.layout import RANGE_MAX_M
from echodrive.sim.scenario import ScenarioConfig
from echodrive.sim.world import GRID_CELL_M

(P_EGO_R, P_DT, P_CLEAR, P_VEH_VMIN, P_VEH_VMAX, P_VEH_R, P_WALK_VMIN, P_WALK_VMAX, P_WALK_R,
 P_WALK_TURN_P, P_HALF, P_NOISE, P_SOUND, P_MAX_STEPS, P_REW_STEP, P_REW_CRASH, P_RANGE,
 P_CELL, P_LANE_ADOPT, P_IDM, P_IDM_A, P_IDM_B, P_IDM_T, P_IDM_S0, P_IDM_DELTA, P_LOOKAHEAD,
 P_PATH_HW, P_ZONE_R, P_MERGE_GAP, P_WALK_MARGIN, P_NOISE_FRAC, P_DROPOUT, P_SLOTS,
 P_OBLIQUE_COS, P_IDM_HALF_INV_SQRT_AB, P_VEH_STEP_MAX, P_PASS_AFTER, P_PASS_HW) = range(38)  # fmt: skip
NUM_PARAMS = 38
#: [m] added to the widest circle that fits on a road to get ``progress.py``'s adopt_m
LANE_ADOPT_MARGIN_M = 1.0


def scenario_params(cfg: ScenarioConfig) -> np.ndarray:
    """The float64 parameter vector the kernels read (indices ``P_*``)."""
    p = np.zeros(NUM_PARAMS)
    p[P_EGO_R], p[P_DT], p[P_CLEAR] = cfg.ego_radius_m, cfg.control_period_s, cfg.spawn_clearance_m
    p[P_VEH_VMIN], p[P_VEH_VMAX] = cfg.red_speed_min_mps, cfg.red_speed_max_mps
    p[P_VEH_R] = cfg.red_radius_m
    p[P_WALK_VMIN], p[P_WALK_VMAX] = cfg.orange_speed_min_mps, cfg.orange_speed_max_mps
    p[P_WALK_R] = cfg.orange_radius_m
    # Chance per step of a new random heading: one change per turn interval on average.
    p[P_WALK_TURN_P] = min(1.0, cfg.control_period_s / cfg.orange_turn_interval_s)
    p[P_HALF], p[P_NOISE] = cfg.map_half_size_m, cfg.range_noise_std_m
    p[P_SOUND] = cfg.speed_of_sound_mps
    p[P_MAX_STEPS], p[P_REW_STEP], p[P_REW_CRASH] = cfg.max_steps, cfg.reward_step, cfg.reward_crash
    p[P_RANGE], p[P_CELL] = RANGE_MAX_M, GRID_CELL_M
    # A circle centred on a road's centre line spans at most the road width less the car's
    # diameter; a car must make more than that in an opposite lane to adopt it.
    p[P_LANE_ADOPT] = cfg.road_width_m - 2.0 * cfg.ego_radius_m + LANE_ADOPT_MARGIN_M
    p[P_IDM] = 1.0 if cfg.traffic_model == "idm" else 0.0
    p[P_IDM_A], p[P_IDM_B], p[P_IDM_T] = cfg.idm_a_max_mps2, cfg.idm_b_mps2, cfg.idm_T_s
    p[P_IDM_S0], p[P_IDM_DELTA] = cfg.idm_s0_m, cfg.idm_delta
    p[P_IDM_HALF_INV_SQRT_AB] = 0.5 / math.sqrt(cfg.idm_a_max_mps2 * cfg.idm_b_mps2)  # [s^2/m]
    p[P_LOOKAHEAD], p[P_PATH_HW] = cfg.idm_lookahead_m, cfg.path_half_width_m
    p[P_ZONE_R], p[P_MERGE_GAP] = cfg.merge_zone_radius_m, cfg.merge_gap_s
    # [m] bounds how far two vehicles move in one step (IDM keeps v <= v0 <= the maximum,
    # 10% for the integration's overshoot): the backstop's reach beyond contact.
    p[P_VEH_STEP_MAX] = 2.2 * cfg.red_speed_max_mps * cfg.control_period_s
    p[P_WALK_MARGIN] = cfg.walker_margin_m
    # The path half-width a standing car is checked against once it has stood pass_after_s.
    p[P_PASS_AFTER] = cfg.pass_after_s
    p[P_PASS_HW] = min(cfg.red_radius_m + cfg.pass_clearance_m, cfg.path_half_width_m)
    p[P_NOISE_FRAC], p[P_DROPOUT] = cfg.range_noise_frac, cfg.echo_dropout_prob
    p[P_SLOTS] = 1.0 if cfg.slot_delays else 0.0
    # cos of the cut-off from a wall's normal; -1 (no ray is that oblique) when the model is off.
    p[P_OBLIQUE_COS] = (
        math.cos(math.radians(cfg.oblique_cutoff_deg)) if cfg.oblique_echo_loss else -1.0
    )
    return p
