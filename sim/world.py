"""Static geometry of a scenario: road borders, the roundabout island, lane routes.

The ``urban`` layout (paper, Figure 1): a square ring road, two straight roads
crossing the middle, and a roundabout where they meet. Everything that is not
road is a block; the road borders are the blocks' edges, the outer square and
the island circle. Red vehicles follow closed lane routes (right-hand traffic,
lanes a quarter road width off the road centre line; the roundabout circulates
counter-clockwise).

Borders are straight segments; the roundabout's outer edge is a polygon of
``arc_segment_deg`` chords with its vertices on the circle. A uniform grid
lists, per cell, the segments a car in that cell could touch or see, so the
ray caster only looks at a handful of segments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from echodrive.layout import RANGE_MAX_M
from echodrive.sim.scenario import ScenarioConfig

GRID_CELL_M = 2.0  # [m] side of one culling cell


@dataclass(frozen=True)
class WorldGeometry:
    """Arrays the physics kernels read; built once per scenario."""

    segments: np.ndarray  # (S, 4) float64 x1, y1, x2, y2 [m]
    circles: np.ndarray  # (C, 3) float64 cx, cy, r [m] (the island)
    grid_origin: np.ndarray  # (2,) float64 [m] lower-left corner of the grid
    grid_shape: np.ndarray  # (2,) int64 cells along x, y
    cell_start: np.ndarray  # (nx*ny + 1,) int64 CSR offsets into cell_items
    cell_items: np.ndarray  # (K,) int64 segment indices
    route_points: np.ndarray  # (P, 2) float64 [m] concatenated closed polylines
    route_cum: np.ndarray  # (P,) float64 [m] arc length at each point within its route
    route_start: np.ndarray  # (R + 1,) int64 offsets of each route's points
    route_length: np.ndarray  # (R,) float64 [m]


def _arc(radius: float, a0: float, a1: float, step_deg: float) -> list[tuple[float, float]]:
    n = max(1, math.ceil(abs(math.degrees(a1 - a0)) / step_deg))
    return [
        (radius * math.cos(a0 + (a1 - a0) * k / n), radius * math.sin(a0 + (a1 - a0) * k / n))
        for k in range(n + 1)
    ]


def _polyline_segments(
    points: list[tuple[float, float]], closed: bool
) -> list[tuple[float, float, float, float]]:
    pts = [*points, points[0]] if closed else points
    return [(*pts[k], *pts[k + 1]) for k in range(len(pts) - 1)]


def block_polygons(cfg: ScenarioConfig) -> list[np.ndarray]:
    """The four blocks between the ring, the arms and the roundabout, as closed polygons."""
    b = cfg.map_half_size_m - cfg.road_width_m
    h = cfg.road_width_m / 2
    r = cfg.roundabout_radius_m
    xa = math.sqrt(r * r - h * h)
    # North-east block; the others are its mirror images.
    arc = _arc(r, math.atan2(h, xa), math.atan2(xa, h), cfg.arc_segment_deg)
    block = [(h, b), (b, b), (b, h), *arc]
    return [
        np.asarray([(sx * x, sy * y) for x, y in block], dtype=np.float64)
        for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))
    ]


def border_segments(cfg: ScenarioConfig) -> np.ndarray:
    """Road borders as segments: the outer square plus every block's edges."""
    a = cfg.map_half_size_m
    segs = _polyline_segments([(-a, -a), (a, -a), (a, a), (-a, a)], closed=True)
    for poly in block_polygons(cfg):
        segs += _polyline_segments([tuple(p) for p in poly], closed=True)
    return np.asarray(segs, dtype=np.float64)


def lane_routes(cfg: ScenarioConfig) -> list[np.ndarray]:
    """Closed routes (P, 2), each traversed in point order, for red vehicles and ego spawns."""
    a = cfg.map_half_size_m
    w = cfg.road_width_m
    lane = w / 4  # [m] lane centre offset from the road centre line
    outer = a - lane  # counter-clockwise ring lane
    inner = a - w + lane  # clockwise ring lane
    ccw = [(outer, -outer), (outer, outer), (-outer, outer), (-outer, -outer)]
    cw = [(inner, -inner), (-inner, -inner), (-inner, inner), (inner, inner)]
    rl = (cfg.roundabout_radius_m + cfg.island_radius_m) / 2  # circulating lane radius
    yr = math.sqrt(rl * rl - lane * lane)
    through = [
        (lane, -inner),
        *_arc(rl, math.atan2(-yr, lane), math.atan2(yr, lane), cfg.arc_segment_deg),
        (lane, inner),
        (inner, inner),
        (inner, -inner),
    ]
    routes = [np.asarray(ccw), np.asarray(cw)]
    for k in range(4):  # the through route from each arm: rotations by 90 degrees
        c, s = round(math.cos(k * math.pi / 2)), round(math.sin(k * math.pi / 2))
        routes.append(np.asarray([(c * x - s * y, s * x + c * y) for x, y in through]))
    return [np.asarray(r, dtype=np.float64) for r in routes]


def _point_segment_distance(px: float, py: float, seg: np.ndarray) -> float:
    x1, y1, x2, y2 = seg
    dx, dy = x2 - x1, y2 - y1
    t = ((px - x1) * dx + (py - y1) * dy) / (dx * dx + dy * dy)
    t = min(1.0, max(0.0, t))
    return math.hypot(px - (x1 + t * dx), py - (y1 + t * dy))


def _build_grid(cfg: ScenarioConfig, segments: np.ndarray):
    reach = RANGE_MAX_M + 2 * cfg.ego_radius_m + 0.5  # [m] farthest a sensor ray can touch
    lo = -cfg.map_half_size_m - GRID_CELL_M
    n = math.ceil((2 * cfg.map_half_size_m + 2 * GRID_CELL_M) / GRID_CELL_M)
    half_diag = GRID_CELL_M * math.sqrt(0.5)
    starts, items = [0], []
    for iy in range(n):
        for ix in range(n):
            cx, cy = lo + (ix + 0.5) * GRID_CELL_M, lo + (iy + 0.5) * GRID_CELL_M
            for k, seg in enumerate(segments):
                if _point_segment_distance(cx, cy, seg) <= half_diag + reach:
                    items.append(k)
            starts.append(len(items))
    return (
        np.array([lo, lo], dtype=np.float64),
        np.array([n, n], dtype=np.int64),
        np.asarray(starts, dtype=np.int64),
        np.asarray(items, dtype=np.int64),
    )


def build_world(cfg: ScenarioConfig) -> WorldGeometry:
    """Everything static about ``cfg``'s world, as arrays for the kernels."""
    segments = border_segments(cfg)
    origin, shape, cell_start, cell_items = _build_grid(cfg, segments)
    pts, cum, start, length = [], [], [0], []
    for route in lane_routes(cfg):
        closed = np.vstack([route, route[:1]])
        seg_len = np.hypot(*np.diff(closed, axis=0).T)
        pts.append(closed)
        cum.append(np.concatenate([[0.0], np.cumsum(seg_len)]))
        start.append(start[-1] + len(closed))
        length.append(seg_len.sum())
    return WorldGeometry(
        segments=segments,
        circles=np.array([[0.0, 0.0, cfg.island_radius_m]], dtype=np.float64),
        grid_origin=origin,
        grid_shape=shape,
        cell_start=cell_start,
        cell_items=cell_items,
        route_points=np.vstack(pts),
        route_cum=np.concatenate(cum),
        route_start=np.asarray(start, dtype=np.int64),
        route_length=np.asarray(length, dtype=np.float64),
    )
