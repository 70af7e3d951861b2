"""The HC-SR04 ultrasonic sensor model (datasheet figures, paper Section III-B).

- Seven sensors at ``echodrive.layout.SENSOR_ANGLES_DEG`` on the car's body
  (at its radius), each a 15-degree cone sampled by ``rays_per_sensor`` rays
  spread evenly across it; the reading is the nearest return of any ray.
- Sensors see obstacles and road borders alike (the paper counts border
  crashes, so the policy must see borders coming).
- Quantisation as the firmware does it: the echo pulse lasts ``2 d / c``
  (rounded to whole microseconds), and ``cm = echo_us // 58``; the reading is
  ``cm / 100`` metres. Closer than 2 cm reads 0.02 m (blind zone).
- No echo: a ping whose round trip would be 400 cm or more (``cm >= 400``)
  never comes back within range, and the firmware's ~38 ms timeout reports
  it. The simulator reports no echo as ``NO_ECHO_M`` = 4.0 m, so valid
  readings are 0.02 .. 3.99 m and 4.0 always means "no echo".

The imperfections of a real HC-SR04, each a scenario field (all off in
``urban``, all on in ``urban-hcsr04``), drawn from the environment's seeded
stream in sensor order:

- range noise: Gaussian, 1 sigma = ``range_noise_std_m`` + ``range_noise_frac``
  times the true distance, added before quantisation (echoes only);
- dropout: each reading is lost (reads no echo) with ``echo_dropout_prob``;
- firing slots (``slot_delays``): the firmware fires sensor k in slot k % 3 of
  its sweep, slots 33.3 ms apart ({0, 3, 6}, {1, 4}, {2, 5}:
  ``firmware_bridge.device.plant.FIRING_GROUPS``), and sends the sweep after
  the last slot. So a step's reading of slot g is sensed at (g + 1) / 3 of the
  step: slot 2 at its end (the state the policy acts in), slot 1 33.3 ms and
  slot 0 66.7 ms before it. The ego's pose then is exact (the same midpoint
  arc as the step), vehicles and walkers are interpolated along the step's
  straight chord. A reset senses every slot at the reset state.
- oblique incidence (``oblique_echo_loss``): a smooth wall reflects the ping
  away when a ray meets it more than ``oblique_cutoff_deg`` from its normal;
  that ray gives no echo (and sees nothing behind the wall). Walls are the
  border segments and the roundabout's island (a smooth kerb, its normal
  radial); vehicles and walkers echo at any angle.

The compiled ray caster (``cull_borders`` then ``sense``) reads environment
``i`` of the batch arrays of ``physics.BatchWorld``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from echodrive.layout import NO_ECHO_M, RANGE_MIN_M
from echodrive.sim.geometry import INF, point_segment_distance, ray_circle, ray_segment
from echodrive.sim.params import (
    P_CELL,
    P_DROPOUT,
    P_DT,
    P_EGO_R,
    P_NOISE,
    P_NOISE_FRAC,
    P_OBLIQUE_COS,
    P_RANGE,
    P_SLOTS,
    P_SOUND,
    P_VEH_R,
    P_WALK_R,
)
from echodrive.sim.rng import uniform

US_PER_CM = 58  # [us/cm] HC-SR04 datasheet conversion of echo time to distance
MAX_CM = 400  # [cm] readings at or beyond this are no-echo
MIN_CM = round(RANGE_MIN_M * 100)  # [cm] blind zone floor
FIRING_SLOTS = 3  # slots per sweep; sensor k fires in slot k % FIRING_SLOTS
_TWO_PI = 2.0 * math.pi


def ray_offsets_rad(beam_width_deg: float, rays_per_sensor: int) -> np.ndarray:
    """Angles of the rays inside one beam, relative to the sensor axis [rad]."""
    if rays_per_sensor == 1:
        return np.zeros(1)
    half = math.radians(beam_width_deg) / 2
    return np.linspace(-half, half, rays_per_sensor)


@numba.njit(cache=True, inline="always")
def quantize(distance_m, speed_of_sound_mps):
    """True distance [m] -> the reading the HC-SR04 firmware would report [m] (float32)."""
    if not (distance_m < 1e6):  # inf or nan: nothing in range
        return np.float32(NO_ECHO_M)
    d = max(distance_m, 0.0)
    echo_us = np.int64(np.round(2.0 * d / speed_of_sound_mps * 1e6))
    cm = echo_us // US_PER_CM
    if cm >= MAX_CM:
        return np.float32(NO_ECHO_M)
    if cm < MIN_CM:
        cm = MIN_CM
    return np.float32(cm / 100.0)


@numba.njit(_nrt=False, cache=True, inline="always")
def _cell(x, y, gorigin, gshape, cell):
    """Index of the culling-grid cell holding (x, y), clamped to the grid."""
    cx = min(max(int((x - gorigin[0]) / cell), 0), gshape[0] - 1)
    cy = min(max(int((y - gorigin[1]) / cell), 0), gshape[1] - 1)
    return cy * gshape[0] + cx


@numba.njit(_nrt=False, cache=True, inline="always")
def cull_borders(i, P, segs, gorigin, gshape, cstart, citems, ego, cand, moved):
    """List in cand[i] the border segments within sensing reach of car i this step.

    ``moved`` [m] is how far the car drove this step (earlier firing slots
    sense from where it was). Returns the count and the distance to the
    nearest border segment.
    """
    x, y = ego[i, 0], ego[i, 1]
    reach = P[P_RANGE] + P[P_EGO_R] + 0.05 + moved  # [m] sensors sit on the body
    c = _cell(x, y, gorigin, gshape, P[P_CELL])
    nc, dmin = 0, INF
    for n in range(cstart[c], cstart[c + 1]):
        sg = citems[n]
        d = point_segment_distance(x, y, segs[sg, 0], segs[sg, 1], segs[sg, 2], segs[sg, 3])
        dmin = min(dmin, d)
        if d < reach:
            cand[i, nc] = sg
            nc += 1
    return nc, dmin


@numba.njit(_nrt=False, cache=True, inline="always")
def _gather_near(i, xy, prev, f, radius, x, y, reach, near, m):
    """Copy to ``near[i, m:]`` the discs of ``xy[i]`` within ``reach`` of (x, y).

    Their centres [m] are taken at fraction ``f`` of the step, between
    ``prev[i]`` and ``xy[i]`` (``f`` = 1: exactly ``xy``). Returns the new
    count of discs in ``near[i]``.
    """
    lim = reach + radius
    for j in range(xy.shape[1]):
        if f >= 1.0:
            cx, cy = xy[i, j, 0], xy[i, j, 1]
        else:
            cx = prev[i, j, 0] + f * (xy[i, j, 0] - prev[i, j, 0])
            cy = prev[i, j, 1] + f * (xy[i, j, 1] - prev[i, j, 1])
        if (cx - x) ** 2 + (cy - y) ** 2 < lim * lim:
            near[i, m, 0], near[i, m, 1], near[i, m, 2] = cx, cy, radius
            m += 1
    return m


@numba.njit(_nrt=False, cache=True, inline="always")
def _beam_nearest(i, k, angles, offsets, segs, circles, x, y, ch, sh, er, cand, nc, near, m):
    """True distance [m] of sensor k's nearest return over all its rays (every surface echoes)."""
    ux = ch * angles[k, 0] - sh * angles[k, 1]  # sensor axis, rotated into the world
    uy = sh * angles[k, 0] + ch * angles[k, 1]
    sx, sy = x + er * ux, y + er * uy
    nq = offsets.shape[0]
    # The beam's outer rays bound a wedge; whatever lies wholly outside one of its
    # three half-planes (left of the left ray, right of the right ray, behind the
    # sensor) cannot be hit by any ray, so it is skipped before the ray tests.
    lx = ux * offsets[nq - 1, 0] - uy * offsets[nq - 1, 1]
    ly = uy * offsets[nq - 1, 0] + ux * offsets[nq - 1, 1]
    rx = ux * offsets[0, 0] - uy * offsets[0, 1]
    ry = uy * offsets[0, 0] + ux * offsets[0, 1]
    best = INF
    for n in range(nc):
        sg = cand[i, n]
        ax, ay = segs[sg, 0] - sx, segs[sg, 1] - sy
        bx, by = segs[sg, 2] - sx, segs[sg, 3] - sy
        # One branch for the three half-plane tests (``&``, ``|``: no short-circuit branches).
        outside = (
            ((lx * ay - ly * ax > 0.0) & (lx * by - ly * bx > 0.0))
            | ((rx * ay - ry * ax < 0.0) & (rx * by - ry * bx < 0.0))
            | ((ux * ax + uy * ay < 0.0) & (ux * bx + uy * by < 0.0))
        )
        if outside:
            continue
        for q in range(nq):
            dx = ux * offsets[q, 0] - uy * offsets[q, 1]
            dy = uy * offsets[q, 0] + ux * offsets[q, 1]
            t = ray_segment(sx, sy, dx, dy, segs[sg, 0], segs[sg, 1], segs[sg, 2], segs[sg, 3])
            best = min(best, t)
    nci = circles.shape[0]
    for n in range(nci + m):
        if n < nci:
            cx, cy, cr = circles[n, 0], circles[n, 1], circles[n, 2]
        else:
            cx, cy, cr = near[i, n - nci, 0], near[i, n - nci, 1], near[i, n - nci, 2]
        px, py = cx - sx, cy - sy
        if (lx * py - ly * px > cr) | (rx * py - ry * px < -cr) | (ux * px + uy * py < -cr):
            continue
        for q in range(nq):
            dx = ux * offsets[q, 0] - uy * offsets[q, 1]
            dy = uy * offsets[q, 0] + ux * offsets[q, 1]
            best = min(best, ray_circle(sx, sy, dx, dy, cx, cy, cr))
    return best


@numba.njit(_nrt=False, cache=True, inline="always")
def _beam_oblique(i, k, cos_cut, angles, offsets, segs, circles, x, y, ch, sh, er, cand, nc, near,
                  m):  # fmt: skip
    """Like ``_beam_nearest``, but a ray whose first hit is a wall met more than the cut-off
    from its normal (``|cos| < cos_cut``) gives no echo."""
    ux = ch * angles[k, 0] - sh * angles[k, 1]
    uy = sh * angles[k, 0] + ch * angles[k, 1]
    sx, sy = x + er * ux, y + er * uy
    best = INF
    nci = circles.shape[0]
    for q in range(offsets.shape[0]):
        dx = ux * offsets[q, 0] - uy * offsets[q, 1]
        dy = uy * offsets[q, 0] + ux * offsets[q, 1]
        wall, wall_cos = INF, 1.0
        for n in range(nc):
            sg = cand[i, n]
            x1, y1, x2, y2 = segs[sg, 0], segs[sg, 1], segs[sg, 2], segs[sg, 3]
            t = ray_segment(sx, sy, dx, dy, x1, y1, x2, y2)
            if t < wall:
                ex, ey = x2 - x1, y2 - y1
                wall, wall_cos = t, abs(dx * ey - dy * ex) / math.sqrt(ex * ex + ey * ey)
        for n in range(nci):  # the island: a smooth wall with a radial normal
            t = ray_circle(sx, sy, dx, dy, circles[n, 0], circles[n, 1], circles[n, 2])
            if t < wall:
                hx, hy = sx + t * dx - circles[n, 0], sy + t * dy - circles[n, 1]
                hn = math.sqrt(hx * hx + hy * hy)
                wall, wall_cos = t, (abs(dx * hx + dy * hy) / hn if hn > 0.0 else 1.0)
        ray = INF if wall_cos < cos_cut else wall
        for n in range(m):
            ray = min(ray, ray_circle(sx, sy, dx, dy, near[i, n, 0], near[i, n, 1], near[i, n, 2]))
        best = min(best, ray)
    return best


@numba.njit(_nrt=False, cache=True, inline="always")
def _reading(i, P, best, rng):
    """The reading [m] (float32) the firmware reports for a true distance: noise, dropout, cm."""
    if best < INF and (P[P_NOISE] > 0.0 or P[P_NOISE_FRAC] > 0.0):
        u1 = max(uniform(rng, i), 1e-300)
        u2 = uniform(rng, i)
        sigma = P[P_NOISE] + P[P_NOISE_FRAC] * best
        best += sigma * math.sqrt(-2.0 * math.log(u1)) * math.cos(_TWO_PI * u2)
    if P[P_DROPOUT] > 0.0 and uniform(rng, i) < P[P_DROPOUT]:
        return np.float32(NO_ECHO_M)
    return quantize(best, P[P_SOUND])


@numba.njit(_nrt=False, cache=True, inline="always")
def sense(i, P, angles, offsets, segs, circles, ego, ego_prev, vehicle_xy, vehicle_prev, walkers,
          walker_prev, rng, cand, nc, near, out):  # fmt: skip
    """Write the seven quantised HC-SR04 readings of environment i into out[i].

    ``angles`` and ``offsets`` hold (cos, sin) of the sensor axes relative to
    the heading and of the ray offsets inside a beam; ``cand[i, :nc]`` are the
    border segments in reach (from ``cull_borders``); ``near[i]`` is scratch
    space. ``ego_prev[i]`` is the step's start pose and twist (x, y, heading,
    v, omega) and ``vehicle_prev``, ``walker_prev`` the obstacles' start
    positions, which earlier firing slots sense from.
    """
    er = P[P_EGO_R]
    reach = P[P_RANGE] + er + 0.05  # [m]
    cos_cut = P[P_OBLIQUE_COS]
    slots = FIRING_SLOTS if P[P_SLOTS] > 0.0 else 1
    for g in range(slots):
        f = (g + 1.0) / slots  # fraction of the step at which slot g fires
        if f >= 1.0:
            x, y, h = ego[i, 0], ego[i, 1], ego[i, 2]
        else:  # the step's midpoint arc, driven for f of the period
            x0, y0, h0, v, w = (
                ego_prev[i, 0],
                ego_prev[i, 1],
                ego_prev[i, 2],
                ego_prev[i, 3],
                ego_prev[i, 4],
            )
            ft = f * P[P_DT]
            x = x0 + v * ft * math.cos(h0 + 0.5 * w * ft)
            y = y0 + v * ft * math.sin(h0 + 0.5 * w * ft)
            h = h0 + w * ft
        # Obstacles that any ray could reach at that moment.
        m = _gather_near(i, vehicle_xy, vehicle_prev, f, P[P_VEH_R], x, y, reach, near, 0)
        m = _gather_near(i, walkers, walker_prev, f, P[P_WALK_R], x, y, reach, near, m)
        ch, sh = math.cos(h), math.sin(h)
        for k in range(g, angles.shape[0], slots):
            if cos_cut > -1.0:
                best = _beam_oblique(i, k, cos_cut, angles, offsets, segs, circles, x, y, ch, sh, er,
                                     cand, nc, near, m)  # fmt: skip
            else:
                best = _beam_nearest(i, k, angles, offsets, segs, circles, x, y, ch, sh, er, cand,
                                     nc, near, m)  # fmt: skip
            out[i, k] = _reading(i, P, best, rng)
