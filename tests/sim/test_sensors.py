"""HC-SR04 quantisation, range limits, no-echo and seeded noise."""

import numpy as np
import pytest

from echodrive.layout import NO_ECHO_M, RANGE_MAX_M, RANGE_MIN_M
from echodrive.sim import UrbanEnv, get_scenario
from echodrive.sim.sensors import quantize

C = 343.0  # [m/s]


@pytest.mark.parametrize(
    ("distance_m", "reading_m"),
    [
        (1.0, 1.00),  # echo 5831 us -> 100 cm
        (0.5, 0.50),  # 2915 us -> 50 cm
        (0.2449, 0.24),  # floor, as the firmware's integer division
        (3.97, 3.99),  # 23149 us -> 399 cm: the largest valid reading
        (0.01, RANGE_MIN_M),  # blind zone reads as the minimum
        (0.0, RANGE_MIN_M),
        (3.99, NO_ECHO_M),  # 23265 us -> 401 cm: beyond range
        (RANGE_MAX_M, NO_ECHO_M),
        (np.inf, NO_ECHO_M),
    ],
)
def test_quantize_follows_the_58_us_per_cm_rule(distance_m, reading_m):
    assert np.float32(quantize(distance_m, C)) == np.float32(reading_m)


def test_quantize_is_monotone_and_on_a_centimetre_grid():
    d = np.linspace(0.0, 4.5, 4001)
    r = np.array([quantize(x, C) for x in d])
    valid = r < NO_ECHO_M
    assert np.all(np.diff(r[valid]) >= 0)
    assert np.allclose(np.round(r * 100), r * 100, atol=1e-4)
    assert r.min() == np.float32(RANGE_MIN_M) and r[valid].max() == np.float32(3.99)


def test_observations_stay_in_the_box_and_use_no_echo():
    env = UrbanEnv()
    obs, _ = env.reset(seed=5)
    seen = [obs]
    for _ in range(200):
        obs, _r, term, trunc, _ = env.step(1)
        seen.append(obs)
        if term or trunc:
            env.reset()
    seen = np.array(seen)
    assert seen.dtype == np.float32
    assert seen.min() >= RANGE_MIN_M and seen.max() <= NO_ECHO_M
    assert (seen == NO_ECHO_M).any() and (seen < 3.99 + 1e-6).any()


def test_noise_is_seeded_and_changes_readings():
    noisy = get_scenario("urban", range_noise_std_m=0.05)
    a, b, c = UrbanEnv(noisy), UrbanEnv(noisy), UrbanEnv("urban")
    oa, ob, oc = a.reset(seed=3)[0], b.reset(seed=3)[0], c.reset(seed=3)[0]
    for _ in range(20):
        oa, ob, oc = a.step(1)[0], b.step(1)[0], c.step(1)[0]
    np.testing.assert_array_equal(oa, ob)
    seen = oc < NO_ECHO_M
    assert seen.any() and not np.array_equal(oa[seen], oc[seen])


def test_sensors_see_road_borders():
    # On the empty roads only borders can echo; a car on a lane sees its road edge.
    env = UrbanEnv("empty-roads")
    obs, _ = env.reset(seed=0)
    assert (obs < NO_ECHO_M).any()
