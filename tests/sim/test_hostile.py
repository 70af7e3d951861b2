"""urban-hostile is exactly the first release's urban: the same trajectories, bit for bit."""

import hashlib

import numpy as np

from echodrive.sim import UrbanEnv, UrbanVectorEnv, get_scenario

#: trajectory_digest("urban") of the first release (commit 3f3fe95, before IDM traffic).
FIRST_RELEASE_URBAN = "d835ce523a825afa6dc379804a2fff13f5e12b6088018ee8e57b4433d084c87d"


def trajectory_digest(scenario: str) -> str:
    """SHA-256 over observations, rewards, flags, collision codes and odometers of scripted
    drives: six single envs (random actions, STOP in place of FORWARD in every other one) and
    a 20-env batch (random actions), episodes autoresetting."""
    h = hashlib.sha256()
    acts = np.random.default_rng(11).integers(0, 4, size=(600, 6))
    for i in range(6):
        env = UrbanEnv(scenario)
        obs, _ = env.reset(seed=500 + i)
        h.update(obs.tobytes())
        for a in acts[:, i]:
            obs, r, te, tr, info = env.step(int(a) if i % 2 else 1 if a == 0 else int(a))
            h.update(obs.tobytes())
            row = [r, te, tr, int(info["collision"]), info["distance_m"], info["step"]]
            h.update(np.array(row).tobytes())
            if te or tr:
                obs, _ = env.reset()
                h.update(obs.tobytes())
    vec = UrbanVectorEnv(20, scenario, autoreset_mode="same_step")
    obs, _ = vec.reset(seed=900)
    h.update(obs.tobytes())
    for a in np.random.default_rng(12).integers(0, 4, size=(300, 20)):
        obs, r, te, tr, info = vec.step(a)
        for x in (obs, r, te, tr, info["collision"], info["distance_m"], info["step"]):
            h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()


def test_urban_hostile_reproduces_the_first_release_trajectories():
    assert trajectory_digest("urban-hostile") == FIRST_RELEASE_URBAN


def test_urban_is_not_the_first_release_any_more():
    assert trajectory_digest("urban") != FIRST_RELEASE_URBAN


def test_the_two_differ_only_in_the_traffic_model():
    a, b = get_scenario("urban"), get_scenario("urban-hostile")
    assert a.traffic_model == "idm" and b.traffic_model == "constant"
    assert {k: v for k, v in vars(a).items() if k not in ("name", "traffic_model")} == {
        k: v for k, v in vars(b).items() if k not in ("name", "traffic_model")
    }
