"""agents.vec_env: the SB3 adapter over the native vector env equals DummyVecEnv over single envs.

The reference is stable-baselines3's own ``DummyVecEnv`` of ``gym.make`` single envs, seeded
through SB3's ``seed()``: same observations, rewards, dones, ``TimeLimit.truncated``,
``terminal_observation`` and infos, step by step across episode ends (truncations and
failures).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

import occlusion_ibvs_env  # noqa: F401
from agents.vec_env import GymnasiumVectorEnvAdapter


def close(a, b):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return bool(np.all(np.abs(a - b) <= 1e-12 * np.maximum(1.0, np.abs(b))))


def assert_obs_equal(o1, o2, where):
    assert set(o1) == set(o2)
    for k in o1:
        assert o1[k].dtype == o2[k].dtype, (where, k)
        assert close(o1[k], o2[k]), (where, k)


@pytest.mark.parametrize("sid,kw,scale,expect,at_least", [
    ("OcclusionIBVS-v0", {"max_steps": 40}, 0.3, "truncated", 3),
    ("OcclusionIBVS-v0", {}, 3.0, "terminated", 1),
    ("OcclusionIBVS-Multi-v0", {"max_steps": 30}, 0.3, "truncated", 3),
])
def test_adapter_equals_dummy_vec_env_of_single_envs(sid, kw, scale, expect, at_least):
    n = 3
    ours = GymnasiumVectorEnvAdapter(gym.make_vec(sid, num_envs=n, vectorization_mode="vector_entry_point", **kw))
    ref = DummyVecEnv([lambda: gym.make(sid, **kw) for _ in range(n)])
    assert ours.observation_space == ref.observation_space and ours.action_space == ref.action_space
    ours.seed(21)
    ref.seed(21)
    assert_obs_equal(ours.reset(), ref.reset(), "reset")
    for i in range(n):
        assert close(ours.reset_infos[i]["feature_error_px"], ref.reset_infos[i]["feature_error_px"])
    rng = np.random.default_rng(1)
    ends = {"terminated": 0, "truncated": 0}
    for t in range(130):
        a = rng.uniform(-scale, scale, (n, 6)).astype(np.float32)
        ours.step_async(a)
        ref.step_async(a)
        o1, r1, d1, i1 = ours.step_wait()
        o2, r2, d2, i2 = ref.step_wait()
        assert_obs_equal(o1, o2, t)
        assert r1.dtype == r2.dtype == np.float32 and close(r1, r2), t
        assert d1.dtype == d2.dtype and np.array_equal(d1, d2), t
        for i in range(n):
            assert i1[i]["TimeLimit.truncated"] == i2[i]["TimeLimit.truncated"], (t, i)
            assert ("terminal_observation" in i1[i]) == ("terminal_observation" in i2[i]) == bool(d2[i])
            if d2[i]:
                ref_final = i2[i]["terminal_observation"]
                assert_obs_equal(i1[i]["terminal_observation"], ref_final, (t, i, "final"))
                ends["truncated" if i2[i]["TimeLimit.truncated"] else "terminated"] += 1
                assert close(ours.reset_infos[i]["feature_error_px"], ref.reset_infos[i]["feature_error_px"])
            for k in ("feature_error_px", "min_distance_px", "reward_progress", "occluded_pairs", "twist_clamped"):
                assert close(i1[i][k], i2[i][k]), (t, i, k)
            assert i1[i]["failure"] == i2[i]["failure"]
    assert ends[expect] >= at_least, ends
    ours.close()
    ref.close()


def test_info_keys_limit_the_per_env_dicts_and_seeds_are_used_once():
    venv = gym.make_vec("OcclusionIBVS-v0", num_envs=2, vectorization_mode="vector_entry_point")
    ours = GymnasiumVectorEnvAdapter(venv, info_keys=("occluded", "is_success"))
    ours.seed(3)
    first = ours.reset()
    ours.step_async(np.zeros((2, 6), dtype=np.float32))
    _, _, _, infos = ours.step_wait()
    assert set(infos[0]) == {"occluded", "is_success", "TimeLimit.truncated"}
    again = ours.reset()  # no seed this time: a new draw
    assert not np.array_equal(first["features"], again["features"])
    ours.seed(3)
    assert np.array_equal(ours.reset()["features"], first["features"])
    assert ours.env_is_wrapped(gym.Wrapper) == [False, False]
    assert len(ours.get_attr("n_features")) == 2


def test_adapter_refuses_a_same_step_autoreset_env():
    venv = gym.make_vec("OcclusionIBVS-v0", num_envs=2, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})
    with pytest.raises(ValueError, match="next-step"):
        GymnasiumVectorEnvAdapter(venv)
