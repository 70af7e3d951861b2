"""The safety shield: which actions keep the car clear of everything its sensors see.

Part of every trained policy: the behaviour policy in training, each learner's
greedy policy in evaluation, and the loaded model on the car. The policy picks
the allowed action with the highest Q-value; STOP is always allowed, since the
traffic never drives into a standing car and walkers never step into one.

A moving action ``a`` is allowed when every sensor ``i`` reads at least
``distances[a, i]`` metres. The geometric table (:func:`shield_distances`)
comes from the car's own motion: an HC-SR04 reading ``r`` says its cone is
empty out to ``r`` from the sensor, so an obstacle may sit at ``r`` along any
ray of the cone; ``distances[a, i]`` is the least ``r`` for which no such
point comes within the car's radius plus ``margin_m`` of its centre at any
time of one control period of ``a``. Straight ahead that is the step plus the margin
(0.43 m at 10 km/h with the default 0.15 m); off to the side, where the step
does not reach, it is less (0.20 m at +-75 degrees), which the single 0.25 m
stop of earlier models could not express. The margin also covers most of
what the cones miss: a walker in the gap between two cones is seen only by a
cone's edge, nearer than it reads (see :func:`shield_distances`).

:func:`stop_distances` is that older rule as a table (STOP whenever a sensor
within 60 degrees of the heading reads below ``stop_m``), so a model file
written with it still acts exactly as it did.

numpy and the layout only: on the car's path.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from echodrive.errors import ConfigError
from echodrive.layout import NUM_SENSORS, RANGE_MAX_M, SENSOR_ANGLES_DEG, Action

NUM_ACTIONS = len(Action)
#: The default margin [m] beyond contact that the geometric table keeps. Walkers
#: placed at random just off the car in the simulator were touched by 3.7% of the
#: moves a 0.05 m table allowed, 1.4% at 0.10 m and 0.1% at 0.15 m (6.9% under the
#: 0.25 m stop); MLP-SARSA trained 6,000 episodes with 0.15 m had no collision in
#: 42 km of held-out driving (0.10 m: 2 in 36 km).
DEFAULT_SHIELD_MARGIN_M = 0.15
#: The older rule's sensors: within this angle of the heading (-60 .. 60 degrees).
STOP_MAX_ANGLE_DEG = 60.0  # [deg]
STOP_SENSORS: tuple[int, ...] = tuple(
    i for i, a in enumerate(SENSOR_ANGLES_DEG) if abs(a) <= STOP_MAX_ANGLE_DEG
)
#: Points along one control period at which the car's centre is checked.
_PATH_SAMPLES = 32
#: Ray directions across one sensor's cone.
_CONE_SAMPLES = 61
#: Where the blind-gap check places obstacles: bearings within this of the heading,
#: and body-to-body gaps up to this.
_GAP_BEARING_DEG = 100.0  # [deg]
_GAP_REACH_M = 0.8  # [m]
_MOVING = (Action.FORWARD, Action.LEFT, Action.RIGHT)
#: The bit fields of a packed preference order (see :func:`pack_orders`).
_ORDER_BITS = 2


@dataclass(frozen=True)
class CarMotion:
    """What the shield needs to know of the car: its body, its actions' motion, its cones."""

    radius_m: float  # [m] the car as a disc; sensors sit on its rim
    speed_mps: float  # [m/s] of FORWARD, LEFT and RIGHT
    turn_rate_radps: float  # [rad/s] of LEFT (counter-clockwise) and RIGHT
    period_s: float  # [s] one control period
    beam_width_deg: float  # [deg] full cone of one sensor
    rays_per_sensor: int = 5  # rays across the cone that the readings are the nearest of
    #: [m] the smallest obstacle to expect (a walker), for the blind-gap check of
    #: :func:`shield_distances`; None leaves the gaps between cones unchecked.
    obstacle_radius_m: float | None = None


def _turn_rate(action: Action, motion: CarMotion) -> float:
    return {Action.LEFT: motion.turn_rate_radps, Action.RIGHT: -motion.turn_rate_radps}.get(
        action, 0.0
    )


def _path(action: Action, motion: CarMotion) -> np.ndarray:
    """``(K, 2)`` positions of the car's centre over one period of ``action``, car frame [m]."""
    t = motion.period_s * np.arange(1, _PATH_SAMPLES + 1) / _PATH_SAMPLES
    v, w = motion.speed_mps, _turn_rate(action, motion)
    if w == 0.0:
        return np.stack([v * t, np.zeros_like(t)], axis=1)
    return np.stack([v / w * np.sin(w * t), v / w * (1.0 - np.cos(w * t))], axis=1)


def _cone_table(motion: CarMotion, margin_m: float, angles_deg: Sequence[float]) -> np.ndarray:
    """Least readings [m] that keep every point the readings leave possible clear.

    A reading ``r`` of the sensor at ``p`` on the rim puts an obstacle at
    ``p + r u`` for some ray direction ``u`` of its cone. For the centre at
    ``c`` and ``d = p - c``, ``|d + r u| >= radius + margin`` holds for every
    ``r`` from the root ``r* = -d.u + sqrt((d.u)^2 - |d|^2 + (radius +
    margin)^2)`` on (the ray's line passes no nearer when the root is not
    real); the entry is the worst ``r*`` over the cone and the period's path.
    """
    keep = motion.radius_m + margin_m
    table = np.zeros((NUM_ACTIONS, len(angles_deg)), dtype=np.float64)
    half = math.radians(motion.beam_width_deg) / 2.0
    spread = np.linspace(-half, half, _CONE_SAMPLES)
    for action in _MOVING:
        path = _path(action, motion)  # (K, 2)
        for i, angle in enumerate(angles_deg):
            axis = math.radians(angle)
            rim = motion.radius_m * np.array([math.cos(axis), math.sin(axis)])
            u = np.stack([np.cos(axis + spread), np.sin(axis + spread)], axis=1)  # (J, 2)
            d = rim[None, :] - path  # (K, 2)
            du = u @ d.T  # (J, K)
            disc = du * du - (d * d).sum(axis=1)[None, :] + keep * keep
            root = np.where(disc >= 0.0, -du + np.sqrt(np.maximum(disc, 0.0)), 0.0)
            table[action, i] = max(0.0, float(root.max()))
    return table


def _disc_readings(motion: CarMotion, centres: np.ndarray, angles_deg: Sequence[float]):
    """Readings ``(P, 7)`` [m] of obstacle discs at ``centres`` ``(P, 2)`` (car frame), as the
    sensors' rays see them (``RANGE_MAX_M``: no echo)."""
    a = motion.obstacle_radius_m
    half = math.radians(motion.beam_width_deg) / 2.0
    rays = np.linspace(-half, half, motion.rays_per_sensor) if motion.rays_per_sensor > 1 else [0]
    out = np.full((len(centres), len(angles_deg)), RANGE_MAX_M)
    for i, angle in enumerate(angles_deg):
        axis = math.radians(angle)
        rim = motion.radius_m * np.array([math.cos(axis), math.sin(axis)])
        for off in rays:
            u = np.array([math.cos(axis + off), math.sin(axis + off)])
            rel = centres - rim  # (P, 2)
            along = rel @ u
            miss2 = (rel * rel).sum(axis=1) - along * along
            hit = (along > 0.0) & (miss2 < a * a)
            t = along - np.sqrt(np.maximum(a * a - miss2, 0.0))
            out[:, i] = np.where(hit & (t < out[:, i]), np.maximum(t, 0.0), out[:, i])
    return out


def shield_distances(
    motion: CarMotion, margin_m: float, angles_deg: Sequence[float] = SENSOR_ANGLES_DEG
) -> np.ndarray:
    """The geometric table: float32 ``(4, 7)`` least readings [m] that allow each action.

    The cone rule (:func:`_cone_table`) holds for whatever a cone sees. Seven
    15-degree cones leave 15-degree gaps (around +-15 and +-45 degrees), and a
    walker in one is seen only by a neighbouring cone's edge, up to a few
    tenths of a metre nearer than that cone reads. With
    ``motion.obstacle_radius_m`` set, discs of that radius are also placed all
    around the front of the car; for every one that one period of an action
    would bring within ``margin_m`` of the body, and nearer than it was,
    although its readings pass the table, the entry that blocks it with the
    smallest raise is raised just past its reading (then each row is made
    mirror-symmetric by the larger entry). That table lets nothing of that size
    be touched, at the price of keeping about 0.76 m clear ahead. STOP's row is 0.
    """
    table = _cone_table(motion, margin_m, angles_deg)
    if motion.obstacle_radius_m is None:
        return table.astype(np.float32)
    bearings = np.radians(np.arange(-_GAP_BEARING_DEG, _GAP_BEARING_DEG + 0.5, 1.0))
    gaps = np.arange(0.0, _GAP_REACH_M + 1e-9, 0.01)
    b, g = np.meshgrid(bearings, gaps, indexing="ij")
    reach = motion.radius_m + motion.obstacle_radius_m + g.reshape(-1)
    centres = np.stack([reach * np.cos(b.reshape(-1)), reach * np.sin(b.reshape(-1))], axis=1)
    readings = _disc_readings(motion, centres, angles_deg).astype(np.float32)
    contact = motion.radius_m + motion.obstacle_radius_m + margin_m
    for action in _MOVING:
        path = _path(action, motion)
        near = np.hypot(centres[:, None, 0] - path[None, :, 0],
                        centres[:, None, 1] - path[None, :, 1]).min(axis=1)  # fmt: skip
        # Hazards: the action brings the disc within the margin, and nearer than it was.
        hazard = (near < contact) & (near < reach - 1e-9)
        row = table[action].astype(np.float32)
        for k in np.flatnonzero(hazard):
            seen = readings[k] < RANGE_MAX_M
            if (readings[k] < row).any() or not seen.any():
                continue  # already blocked, or seen by no ray: no table can block it
            raise_by = np.where(seen, readings[k] - row, np.inf)
            i = int(raise_by.argmin())  # the smallest raise that blocks it
            row[i] = np.nextafter(readings[k, i], np.float32(RANGE_MAX_M))
        table[action] = row
    table[Action.FORWARD] = np.maximum(table[Action.FORWARD], table[Action.FORWARD][::-1])
    left = np.maximum(table[Action.LEFT], table[Action.RIGHT][::-1])
    table[Action.LEFT], table[Action.RIGHT] = left, left[::-1]
    return table.astype(np.float32)


def stop_distances(stop_m: float) -> np.ndarray:
    """The older rule as a table: every moving action needs ``stop_m`` on ``STOP_SENSORS``."""
    table = np.zeros((NUM_ACTIONS, NUM_SENSORS), dtype=np.float32)
    if stop_m > 0.0:
        for action in (Action.FORWARD, Action.LEFT, Action.RIGHT):
            table[action, list(STOP_SENSORS)] = np.float32(stop_m)
    return table


def check_distances(value: object, source: str) -> np.ndarray:
    """``value`` as a float32 ``(4, 7)`` table, or ConfigError naming ``source``.

    Entries are metres in ``[0, RANGE_MAX_M)``, STOP's row all 0 (STOP is
    always allowed).
    """
    try:
        table = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{source}: shield distances must be a 4 x 7 table of metres") from None
    if table.shape != (NUM_ACTIONS, NUM_SENSORS):
        raise ConfigError(
            f"{source}: shield distances must be a {NUM_ACTIONS} x {NUM_SENSORS} table, "
            f"got shape {table.shape}"
        )
    if not np.isfinite(table).all() or table.min() < 0.0 or table.max() >= RANGE_MAX_M:
        raise ConfigError(f"{source}: shield distances must be metres in [0, {RANGE_MAX_M:g})")
    if table[Action.STOP].any():
        raise ConfigError(f"{source}: shield distances must allow STOP everywhere (row of zeros)")
    return table.astype(np.float32)


def check_margin_m(value: object, name: str = "shield_margin_m") -> float:
    """``value`` as a float if it is a valid margin in ``[0, 1]`` [m], else ConfigError."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or not 0.0 <= value <= 1.0:
        raise ConfigError(f"{name} must be a number of metres in [0, 1], got {value!r}")
    return float(value)


def allowed_actions(ranges_m: np.ndarray, distances: np.ndarray) -> np.ndarray:
    """bool ``(N, 4)``: which actions the shield allows for readings ``(N, 7)`` [m].

    Compared in float32, as the car's loaded policy reads ranges.
    """
    r = np.asarray(ranges_m, dtype=np.float32)
    return (r[:, None, :] >= distances[None, :, :]).all(axis=2)


def allowed_one(reading_m: Sequence[float], rows: Sequence[Sequence[float]]) -> list[bool]:
    """:func:`allowed_actions` for one reading, on Python floats (the car's per-cycle path).

    ``rows`` is the table as nested lists of float32 values (``table.tolist()``),
    so the comparisons are float32's.
    """
    return [all(r >= d for r, d in zip(reading_m, row, strict=True)) for row in rows]


def shielded_greedy(q_values: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """int64 ``(N,)``: the allowed action of highest Q (ties to the lowest action id)."""
    q = np.where(allowed, np.asarray(q_values, dtype=np.float64), -np.inf)
    return q.argmax(axis=1).astype(np.int64)


def shielded_explore(
    greedy: np.ndarray, allowed: np.ndarray, epsilon: float, rng: np.random.Generator
) -> np.ndarray:
    """Each greedy action replaced, with probability ``epsilon``, by a uniform allowed one."""
    actions = np.asarray(greedy, dtype=np.int64).copy()
    if epsilon > 0.0:
        explore = np.flatnonzero(rng.random(actions.shape[0]) < epsilon)
        if explore.size:
            weights = rng.random((explore.size, NUM_ACTIONS)) * allowed[explore]
            actions[explore] = weights.argmax(axis=1)  # STOP is always allowed: weight > 0
    return actions


def pack_orders(q_values: np.ndarray) -> np.ndarray:
    """uint8 ``(S,)``: each row's actions by falling Q (ties to the lowest id), 2 bits each.

    Bits 0-1 hold the best action, 2-3 the next, and so on, so the first
    allowed action in the order is :func:`shielded_greedy`'s, and a
    microcontroller needs one byte per state for it.
    """
    q = np.asarray(q_values, dtype=np.float64)
    order = np.argsort(-q, axis=1, kind="stable")
    packed = np.zeros(q.shape[0], dtype=np.int64)
    for k in range(NUM_ACTIONS):
        packed |= order[:, k].astype(np.int64) << (_ORDER_BITS * k)
    return packed.astype(np.uint8)


def unpack_orders(packed: np.ndarray) -> np.ndarray:
    """int64 ``(S, 4)`` action ids of :func:`pack_orders`' bytes."""
    p = np.asarray(packed, dtype=np.int64)
    return np.stack([(p >> (_ORDER_BITS * k)) & 3 for k in range(NUM_ACTIONS)], axis=1)


def valid_orders(packed: np.ndarray) -> bool:
    """Whether every byte is a permutation of the four actions."""
    orders = np.sort(unpack_orders(packed), axis=1)
    return bool((orders == np.arange(NUM_ACTIONS)).all())


def first_allowed(orders: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """int64 ``(N,)``: the first allowed action of each ``(N, 4)`` preference order."""
    ok = np.take_along_axis(allowed, orders, axis=1)
    return orders[np.arange(orders.shape[0]), ok.argmax(axis=1)]
