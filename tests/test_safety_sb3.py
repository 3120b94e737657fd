"""safety.sb3.SB3VecEnv: the shielded Gymnasium vector env under stable-baselines3's VecEnv API."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import occlusion_ibvs_env  # noqa: F401
from safety import ConfigError, PrCBCSafetyWrapper
from safety.sb3 import SB3VecEnv
from safety.vector import PrCBCVectorWrapper
from safety.wrapper import EPISODE_INFO_KEYS


def _make():
    return gym.make("OcclusionIBVS-v0", max_steps=6)


def test_sb3_vec_env_steps_like_single_wrappers_with_sb3_autoreset():
    n = 2
    venv = SB3VecEnv(PrCBCVectorWrapper(SyncVectorEnv([_make] * n, autoreset_mode=AutoresetMode.SAME_STEP)))
    singles = [PrCBCSafetyWrapper(_make()) for _ in range(n)]
    venv.seed(5)
    obs = venv.reset()
    sobs = [s.reset(seed=5 + i)[0] for i, s in enumerate(singles)]
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(14):
        for i in range(n):
            for k in obs:
                assert np.array_equal(obs[k][i], sobs[i][k])
        actions = rng.uniform(-1.2, 1.2, (n, 6))
        obs, rew, done, infos = venv.step(actions)
        assert isinstance(infos, list) and len(infos) == n
        for i, s in enumerate(singles):
            o, r, te, tr, info = s.step(actions[i])
            assert rew[i] == np.float32(r) and done[i] == (te or tr)
            assert infos[i]["safety"]["status"] == info["safety"]["status"]
            assert np.abs(infos[i]["safety"]["twist"] - info["safety"]["twist"]).max() <= 1e-12
            if te or tr:
                ended += 1
                for k in o:
                    assert np.array_equal(infos[i]["terminal_observation"][k], o[k])
                assert infos[i]["TimeLimit.truncated"] == (tr and not te)
                for k in EPISODE_INFO_KEYS:
                    assert abs(infos[i][k] - info[k]) <= 1e-12
                assert "is_success" in infos[i]  # the finished episode's own info
                sobs[i] = s.reset()[0]
            else:
                sobs[i] = o
                assert "terminal_observation" not in infos[i]
    assert ended >= 2
    assert venv.env_method("safety_context")[1]["focal_px"] == singles[1].focal_px
    assert venv.get_attr("render_mode", indices=[1]) == [None]
    venv.close()


def test_sb3_vec_env_needs_same_step_autoreset():
    with pytest.raises(ConfigError, match="SAME_STEP"):
        SB3VecEnv(PrCBCVectorWrapper(SyncVectorEnv([_make])))


@pytest.mark.slow
def test_ppo_learns_a_few_steps_on_the_shielded_vector_env():
    from stable_baselines3 import PPO

    venv = SB3VecEnv(PrCBCVectorWrapper(SyncVectorEnv([_make] * 2, autoreset_mode=AutoresetMode.SAME_STEP)))
    model = PPO("MultiInputPolicy", venv, n_steps=8, batch_size=8, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=32)
    venv.close()
