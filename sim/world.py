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

import functools
import math
from dataclasses import dataclass

import numpy as np

from echodrive.layout import RANGE_MAX_M
from echodrive.sim.lanegrid import LANE_CELL_M, grid_cells, nearest_segments
from echodrive.sim.progress import lane_tangent_table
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
    merge_xy: np.ndarray  # (M, 2) float64 [m] where a route joins another's lane
    merge_minor: np.ndarray  # (M,) int64 the joining route, which yields there
    merge_pass_s: np.ndarray  # (R, M) float64 [m] arc length of each route at each merge, or -1
    route_merges: np.ndarray  # (R, K) int64 the merges each route joins at, -1 padded
    lane_origin: np.ndarray  # (2,) float64 [m] lower-left corner of the lane grid (lanegrid.py)
    lane_shape: np.ndarray  # (2,) int64 cells along x, y
    lane_tangent: np.ndarray  # (nx*ny, 2) float64 unit tangent of the nearest route per cell
    route_cell_segment: np.ndarray  # (R, nx*ny) int32 each route's nearest segment, -1 if far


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


_ON_LANE_M = 0.05  # [m] a point this close to a route lies on it (chords of arcs differ by mm)
_PROBE_M = 0.5  # [m] how far before and after a vertex the merge test looks


def _on_route(route: np.ndarray, p: np.ndarray) -> tuple[bool, float, np.ndarray]:
    """(on it?, arc length, unit tangent) of the point of closed ``route`` nearest to ``p``."""
    a, b = route, np.roll(route, -1, axis=0)
    e = b - a
    ll = (e * e).sum(axis=1)
    t = np.clip(((p - a) * e).sum(axis=1) / ll, 0.0, 1.0)
    d = np.hypot(*(a + t[:, None] * e - p).T)
    k = int(d.argmin())
    seg_len = np.sqrt(ll)
    s = float(seg_len[:k].sum() + t[k] * seg_len[k])
    return bool(d[k] < _ON_LANE_M), s, e[k] / seg_len[k]


def merge_points(routes: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where a route joins a lane another route was already on: ``(xy, minor, pass_s)``.

    Route r joins route q at its vertex P when P and the point just after it lie
    on q, running q's way, and the point just before it does not: the end of a
    roundabout entry, an arm's lane turning onto the ring. ``pass_s[q, m]`` is
    route q's arc length at merge m (-1 where q does not pass it); for the
    joining route it is the arc length of the vertex.
    """
    xy, minor = [], []
    for r, route in enumerate(routes):
        n = len(route)
        for k in range(n):
            p, prev, nxt = route[k], route[k - 1], route[(k + 1) % n]
            d_in = (p - prev) / np.hypot(*(p - prev))
            d_out = (nxt - p) / np.hypot(*(nxt - p))
            for q, other in enumerate(routes):
                if q == r:
                    continue
                on, _s, tangent = _on_route(other, p + _PROBE_M * d_out)
                if not on or tangent @ d_out < 0.99 or not _on_route(other, p)[0]:
                    continue
                if _on_route(other, p - _PROBE_M * d_in)[0]:
                    continue  # already on q's lane before P: a shared stretch, not a merge
                xy.append(p)
                minor.append(r)
                break
    pass_s = np.full((len(routes), len(xy)), -1.0)
    for m, p in enumerate(xy):
        for q, other in enumerate(routes):
            on, s, _t = _on_route(other, p)
            if on:
                pass_s[q, m] = s
    return (
        np.asarray(xy, dtype=np.float64).reshape(-1, 2),
        np.asarray(minor, dtype=np.int64),
        pass_s,
    )


def route_cell_segments(cfg: ScenarioConfig, routes: list[np.ndarray]) -> np.ndarray:
    """Per route and lane-grid cell, the route's segment nearest to the cell's centre.

    -1 where the route is farther than any obstacle in its path can be (the
    path half-width, the largest disc and the cell's half-diagonal): a point
    in such a cell is in no vehicle's path on that route.
    """
    _origin, _shape, q = grid_cells(cfg.map_half_size_m)
    reach = (
        cfg.path_half_width_m
        + max(cfg.ego_radius_m, cfg.red_radius_m, cfg.orange_radius_m)
        + LANE_CELL_M * math.sqrt(0.5)
        + 0.05
    )
    table = np.full((len(routes), len(q)), -1, dtype=np.int32)
    for r, route in enumerate(routes):
        which, dist = nearest_segments(q, route, np.roll(route, -1, axis=0))
        table[r] = np.where(dist < reach, which, -1)
    return table


def _route_merges(minor: np.ndarray, num_routes: int) -> np.ndarray:
    count = max([int((minor == r).sum()) for r in range(num_routes)] + [1])
    out = np.full((num_routes, count), -1, dtype=np.int64)
    for r in range(num_routes):
        ms = np.flatnonzero(minor == r)
        out[r, : len(ms)] = ms
    return out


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


@functools.lru_cache(maxsize=16)
def build_world(cfg: ScenarioConfig) -> WorldGeometry:
    """Everything static about ``cfg``'s world, as arrays for the kernels.

    Cached per scenario: every world of a scenario shares these arrays, and
    nothing writes them.
    """
    segments = border_segments(cfg)
    origin, shape, cell_start, cell_items = _build_grid(cfg, segments)
    pts, cum, start, length = [], [], [0], []
    routes = lane_routes(cfg)
    merge_xy, merge_minor, merge_pass_s = merge_points(routes)
    for route in routes:
        closed = np.vstack([route, route[:1]])
        seg_len = np.hypot(*np.diff(closed, axis=0).T)
        pts.append(closed)
        cum.append(np.concatenate([[0.0], np.cumsum(seg_len)]))
        start.append(start[-1] + len(closed))
        length.append(seg_len.sum())
    route_points, route_start = np.vstack(pts), np.asarray(start, dtype=np.int64)
    lane_origin, lane_shape, lane_tangent = lane_tangent_table(
        cfg.map_half_size_m, route_points, route_start
    )
    return WorldGeometry(
        segments=segments,
        circles=np.array([[0.0, 0.0, cfg.island_radius_m]], dtype=np.float64),
        grid_origin=origin,
        grid_shape=shape,
        cell_start=cell_start,
        cell_items=cell_items,
        route_points=route_points,
        route_cum=np.concatenate(cum),
        route_start=route_start,
        route_length=np.asarray(length, dtype=np.float64),
        merge_xy=merge_xy,
        merge_minor=merge_minor,
        merge_pass_s=merge_pass_s,
        route_merges=_route_merges(merge_minor, len(routes)),
        lane_origin=lane_origin,
        lane_shape=lane_shape,
        lane_tangent=lane_tangent,
        route_cell_segment=route_cell_segments(cfg, routes),
    )
