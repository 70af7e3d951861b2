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
- Optional Gaussian noise (``range_noise_std_m``) on the true distance, drawn
  from the environment's seeded generator, before quantisation.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from echodrive.layout import NO_ECHO_M, RANGE_MIN_M

US_PER_CM = 58  # [us/cm] HC-SR04 datasheet conversion of echo time to distance
MAX_CM = 400  # [cm] readings at or beyond this are no-echo
MIN_CM = round(RANGE_MIN_M * 100)  # [cm] blind zone floor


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
