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


def _single_stack(sid, seed, kw, residual):
    from agents.training import EpisodeStatsWrapper, ResidualIBVSWrapper

    env = gym.make(sid, **kw)
    if residual:
        env = ResidualIBVSWrapper(env, 0.5, {"gain": 1.0})
    env = EpisodeStatsWrapper(env)
    env.reset(seed=seed)
    return env


@pytest.mark.parametrize("residual", [False, True])
def test_residual_and_episode_stats_vector_wrappers_equal_the_single_wrappers(residual):
    from agents.training import EPISODE_STATS_KEYS, EpisodeStatsVectorWrapper, ResidualIBVSVectorWrapper

    sid, n, kw = "OcclusionIBVS-Block-v0", 2, {"max_steps": 70}
    venv = gym.make_vec(sid, num_envs=n, vectorization_mode="vector_entry_point", **kw)
    if residual:
        venv = ResidualIBVSVectorWrapper(venv, 0.5, {"gain": 1.0})
    venv = EpisodeStatsVectorWrapper(venv)
    venv.reset(seed=8)
    singles = [_single_stack(sid, 8 + i, kw, residual) for i in range(n)]
    rng = np.random.default_rng(4)
    pending = np.zeros(n, dtype=bool)
    finished = occluded_total = 0
    for t in range(150):
        a = rng.uniform(-0.2, 0.2, (n, 6)).astype(np.float32)
        obs, r, te, tr, info = venv.step(a)
        for i, env in enumerate(singles):
            if pending[i]:
                o, inf = env.reset()
                r1, te1, tr1 = 0.0, False, False
            else:
                o, r1, te1, tr1, inf = env.step(a[i])
            assert close(obs["features"][i], o["features"]) and close(r[i], r1), (t, i)
            if te1 or tr1:
                finished += 1
                for key in EPISODE_STATS_KEYS:
                    assert info["_" + key][i] and close(info[key][i], inf[key]), (t, i, key)
                occluded_total += inf["episode_occluded_steps"]
            elif "_episode_success" in info:
                assert not info["_episode_success"][i]
            pending[i] = te1 or tr1
    assert finished >= 2 * n
    if residual:  # the IBVS law drives the approach through the parked sphere's lines of sight
        assert occluded_total > 0


def test_native_training_stack_is_an_sb3_vec_env_with_the_monitor_keywords():
    from agents.training import MONITOR_KEYWORDS, TrainConfig, make_vec_env

    cfg = TrainConfig(n_envs=2, vec_env="native", env_overrides={"max_steps": 20})
    venv = make_vec_env(cfg, 2, seed=0)
    obs = venv.reset()
    assert obs["features"].shape == (2, 8)
    seen = 0
    for _ in range(45):
        obs, rewards, dones, infos = venv.step(np.zeros((2, 6), dtype=np.float32))
        for i in np.flatnonzero(dones):
            seen += 1
            assert infos[i]["episode"]["l"] == 20
            assert all(k in infos[i] for k in MONITOR_KEYWORDS)
            assert infos[i]["safety_steps"] == 20  # the batched shield's episode statistics
    assert seen == 4
    venv.close()


def test_train_config_vec_env_choices():
    from agents.training import TrainConfig
    from occlusion_ibvs_env import ConfigError

    assert TrainConfig().vec_env == "subproc"
    with pytest.raises(ConfigError, match="vec_env"):
        TrainConfig(vec_env="ray")


def test_batched_ibvs_law_equals_the_controller_row_by_row():
    """ResidualIBVSVectorWrapper.base_actions vs IBVSController.act, incl. a NaN row and a singular row."""
    from agents.training import ResidualIBVSVectorWrapper

    n = 6
    venv = ResidualIBVSVectorWrapper(gym.make_vec("OcclusionIBVS-Multi-v0", num_envs=n,
                                                  vectorization_mode="vector_entry_point"), 0.5, {"gain": 1.0})
    obs, _ = venv.reset(seed=2)
    obs = {k: v.copy() for k, v in obs.items()}
    obs["features"][1, 3] = np.nan                     # bad observation: the zero fallback
    obs["features"][2] = np.tile(obs["features"][2, :2], 9)  # all points at one place: L singular
    obs["features"][3] *= 3.0                           # a large error: the twist saturates
    got = venv.base_actions(obs)
    for i in range(n):
        ref = venv.base.act({k: v[i] for k, v in obs.items()})
        assert np.array_equal(got[i], ref), (i, got[i], ref)
    assert venv.base.fallback_counts["bad_observation"] == 2 and venv.base.fallback_counts["singular_interaction"] == 2
    assert np.abs(got[3]).max() == pytest.approx(1.0)


def test_shipped_policy_acts_the_same_on_the_native_training_stack():
    """models/ppo_prcbc.zip (trained on the one-env-per-worker stack) in closed loop on the native
    stack (vector env -> batched shield -> batched IBVS residual) and on the single-env stack
    (DummyVecEnv of make_train_env, the evaluation's layers), same seeds: same observations,
    actions, rewards and dones over 130 steps, across an episode end, with SMALL_BATCH
    sub-envs: the batched shield's stacked-state path, which the default training takes. So the shipped policy
    evaluates identically in the new pipeline and need not be retrained for it."""
    import signal
    from pathlib import Path

    from agents.policy import load_policy
    from agents.training import TrainConfig, _EnvFactory, make_vec_env

    root = Path(__file__).resolve().parents[1]
    policy = load_policy(root / "models" / "ppo_prcbc.zip")
    cfg = TrainConfig.from_yaml(root / "configs" / "train" / "ppo_prcbc.yaml", env_overrides={"max_steps": 90})
    from safety.batch import SMALL_BATCH

    n, seed = SMALL_BATCH, 321  # (the stacked-state shield path of the default 8 sub-envs)
    native = make_vec_env(cfg, n, seed, native=True)
    handler = signal.getsignal(signal.SIGINT)  # (_EnvFactory ignores SIGINT, for SubprocVecEnv workers)
    try:
        single = DummyVecEnv([_EnvFactory(cfg, i, None) for i in range(n)])
    finally:
        signal.signal(signal.SIGINT, handler)
    single.seed(seed)
    o_nat, o_one = native.reset(), single.reset()
    dones_seen = 0
    for t in range(130):
        assert_obs_equal(o_nat, o_one, t)
        a_nat, _ = policy.model.predict(policy.normalizer.normalize_obs(o_nat), deterministic=True)
        a_one, _ = policy.model.predict(policy.normalizer.normalize_obs(o_one), deterministic=True)
        np.testing.assert_allclose(a_nat, a_one, rtol=0, atol=1e-6, err_msg=f"step {t}")
        assert np.abs(a_nat).max() > 1e-3  # the policy acts
        o_nat, r_nat, d_nat, _ = native.step(a_nat)
        o_one, r_one, d_one, _ = single.step(a_one)
        assert close(r_nat, r_one) and np.array_equal(d_nat, d_one), t
        dones_seen += int(d_nat.sum())
    assert dones_seen == n  # every sub-env crossed one episode end (90 steps)
    native.close()
    single.close()
