"""The native vector env: registration, autoreset, and equality with single envs."""

import gymnasium as gym
import numpy as np
import pytest

from echodrive.errors import ConfigError, InvalidActionError
from echodrive.sim import UrbanEnv, UrbanVectorEnv


def test_make_vec_uses_the_native_vector_env():
    env = gym.make_vec("echodrive/Urban-v0", num_envs=3, vectorization_mode="vector_entry_point")
    assert isinstance(env.unwrapped, UrbanVectorEnv)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3, 7) and obs.dtype == np.float32


@pytest.mark.parametrize("num_envs", [4, 20])  # serial and prange drivers
def test_batch_equals_single_envs_over_several_episodes(num_envs):
    steps = 400
    acts = np.random.default_rng(1).integers(0, 4, size=(steps, num_envs))
    vec = UrbanVectorEnv(num_envs, autoreset_mode="same_step")
    vobs = [vec.reset(seed=100)[0]]
    vinfo = []
    for a in acts:
        o, r, te, tr, info = vec.step(a)
        vobs.append(o)
        vinfo.append((r, te, tr, info))
    vobs = np.array(vobs)
    episodes = 0
    for i in range(num_envs):
        env = UrbanEnv()
        obs = env.reset(seed=100 + i)[0]
        np.testing.assert_array_equal(obs, vobs[0, i])
        for t, a in enumerate(acts[:, i]):
            obs, r, te, tr, info = env.step(int(a))
            assert r == vinfo[t][0][i] and te == vinfo[t][1][i] and tr == vinfo[t][2][i]
            for key in ("collision", "distance_m", "progress_m", "episode_progress_m", "step"):
                assert info[key] == vinfo[t][3][key][i], key
            if te or tr:
                episodes += 1
                obs = env.reset()[0]  # same-step autoreset: the next obs starts the new episode
            np.testing.assert_array_equal(obs, vobs[t + 1, i])
    assert episodes >= num_envs  # the comparison crossed episode boundaries


def test_same_step_final_obs_and_next_step_reset():
    same = UrbanVectorEnv(2, autoreset_mode="same_step")
    nxt = UrbanVectorEnv(2, autoreset_mode="next_step")
    same.reset(seed=0)
    nxt.reset(seed=0)
    fwd = np.zeros(2, dtype=np.int64)
    for _ in range(2000):
        o1, _r1, t1, _tr1, i1 = same.step(fwd)
        o2, _r2, _t2, _tr2, _i2 = nxt.step(fwd)
        if t1.any():
            break
    k = int(np.flatnonzero(t1)[0])
    np.testing.assert_array_equal(i1["final_obs"][k], o2[k])  # final obs = next-step's last obs
    o3, r3, t3, tr3, i3 = nxt.step(fwd)  # next-step mode resets now: reward 0, not done
    assert r3[k] == 0.0 and not t3[k] and not tr3[k] and i3["step"][k] == 0
    np.testing.assert_array_equal(o3[k], o1[k])


@pytest.mark.parametrize(
    "bad",
    [
        np.array([0, 1, 2]),
        np.array([[0, 1]]),
        np.array([0.0, 1.0]),
        np.array([0, 4]),
        np.array([-1, 0]),
    ],
)
def test_bad_batch_actions(bad):
    env = UrbanVectorEnv(2)
    env.reset(seed=0)
    with pytest.raises(InvalidActionError):
        env.step(bad)


def test_reset_info_has_the_step_keys():
    _obs, info = UrbanVectorEnv(3).reset(seed=0)
    assert set(info) == {"collision", "distance_m", "progress_m", "episode_progress_m", "step"}
    assert all(len(v) == 3 and not v.any() for v in info.values())


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_envs": 0}, "num_envs"),
        ({"num_envs": 2, "autoreset_mode": "never"}, "autoreset_mode"),
    ],
)
def test_bad_vector_settings_are_config_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        UrbanVectorEnv(**kwargs)
