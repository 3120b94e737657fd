"""agents.training: the episode-statistics keys (one list) and the importable SafetyMetricsCallback."""

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from agents.training import (
    EPISODE_STATS_KEYS,
    MONITOR_KEYWORDS,
    EpisodeStatsWrapper,
    SafetyMetricsCallback,
    episode_stat_tag,
)
from safety.wrapper import EPISODE_INFO_KEYS


class _TwoStepEnv(gym.Env):
    """Occluded on the first step, successful on the second, then truncated; no shield."""

    observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        info = {"occluded": np.array([self.t == 1, False]), "is_success": self.t == 2}
        return np.zeros(1, np.float32), 0.0, False, self.t == 2, info


def test_one_list_of_episode_statistics():
    assert MONITOR_KEYWORDS == EPISODE_STATS_KEYS
    assert set(EPISODE_INFO_KEYS) <= set(EPISODE_STATS_KEYS)  # every statistic the shield reports
    assert len(set(EPISODE_STATS_KEYS)) == len(EPISODE_STATS_KEYS)
    assert episode_stat_tag("safety_intervention_rate") == "safety/intervention_rate"
    assert episode_stat_tag("episode_occluded_steps") == "safety/occluded_steps"


def test_episode_stats_wrapper_fills_every_key_without_a_shield():
    env = EpisodeStatsWrapper(_TwoStepEnv())
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(1, np.float32))
    assert not set(EPISODE_STATS_KEYS) & set(info)  # only at the episode's end
    _, _, _, trunc, info = env.step(np.zeros(1, np.float32))
    assert trunc
    assert info["episode_occluded_steps"] == 1 and info["episode_success"] == 1.0
    for key in EPISODE_STATS_KEYS:
        assert key in info, key
    assert all(info[k] == 0.0 for k in EPISODE_INFO_KEYS)


class _Logger:
    def __init__(self):
        self.values = {}

    def record_mean(self, key, value):
        self.values.setdefault(key, []).append(value)


def test_safety_metrics_callback_logs_every_statistic_of_finished_episodes():
    cb = SafetyMetricsCallback()
    logger = _Logger()
    # BaseCallback.logger is a property reading self.model.logger
    cb.model = SimpleNamespace(logger=logger)
    done_info = {k: float(i + 1) for i, k in enumerate(EPISODE_STATS_KEYS)}
    done_info["episode_occluded_steps"] = 0.0
    cb.locals = {"infos": [done_info, {"x": 1}, dict(done_info, episode_occluded_steps=3.0)],
                 "dones": [True, False, True]}
    assert cb._on_step() is True
    for key in EPISODE_STATS_KEYS:
        expected = [done_info[key], 3.0 if key == "episode_occluded_steps" else done_info[key]]
        assert logger.values[episode_stat_tag(key)] == expected, key
    assert logger.values["safety/occlusion_episode"] == [0.0, 1.0]
    # a finished episode without the statistics (no EpisodeStatsWrapper) is skipped
    logger.values.clear()
    cb.locals = {"infos": [{}], "dones": [True]}
    cb._on_step()
    assert logger.values == {}


class _CollidingEnv(_TwoStepEnv):
    """_TwoStepEnv whose arm hits an obstacle on step ``hit`` (``info["collision"]``)."""

    def __init__(self, hit: int):
        self.hit = hit

    def step(self, action):
        obs, r, te, tr, info = super().step(action)
        info["collision"] = self.t == self.hit
        return obs, r, te, tr, info


def test_episode_stats_wrapper_counts_arm_collisions():
    for hit, expected in ((1, 1), (2, 1), (0, 0)):
        env = EpisodeStatsWrapper(_CollidingEnv(hit))
        env.reset(seed=0)
        env.step(np.zeros(1, np.float32))
        *_, info = env.step(np.zeros(1, np.float32))
        assert info["episode_collision_steps"] == expected, hit
        env.reset()  # a new episode starts from zero
        env.step(np.zeros(1, np.float32))
        *_, info = env.step(np.zeros(1, np.float32))
        assert info["episode_collision_steps"] == expected
    env = EpisodeStatsWrapper(_TwoStepEnv())  # an env without the key counts none
    env.reset(seed=0)
    env.step(np.zeros(1, np.float32))
    assert env.step(np.zeros(1, np.float32))[-1]["episode_collision_steps"] == 0


class _FakeVectorEnv(gym.vector.VectorEnv):
    """Two sub-envs, episodes of 3 steps (next-step autoreset: the 4th step is the reset's),
    sub-env 0 colliding on its episodes' 2nd step, sub-env 1 on none; occluded on step 1."""

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}

    def __init__(self):
        self.num_envs = 2
        self.single_observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, 2)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, 2)

    def reset(self, *, seed=None, options=None):
        self.t = np.zeros(2, dtype=int)
        return np.zeros((2, 1), np.float32), {}

    def step(self, actions):
        self.t = np.where(self.t == 3, 0, self.t + 1)  # 0: the autoreset step
        info = {"occluded": np.array([[t == 1, False] for t in self.t]), "is_success": np.zeros(2, dtype=bool),
                "collision": np.array([self.t[0] == 2, False])}
        done = self.t == 3
        return np.zeros((2, 1), np.float32), np.zeros(2), done, np.zeros(2, dtype=bool), info


def test_episode_stats_vector_wrapper_counts_arm_collisions():
    from agents.training import EpisodeStatsVectorWrapper

    venv = EpisodeStatsVectorWrapper(_FakeVectorEnv())
    venv.reset(seed=0)
    ends = 0
    for step in range(1, 13):
        *_, info = venv.step(np.zeros((2, 1), np.float32))
        if step % 4 == 3:
            ends += 1
            assert list(info["episode_collision_steps"]) == [1, 0], step
            assert list(info["episode_occluded_steps"]) == [1, 1], step
            assert info["_episode_collision_steps"].all()
        else:
            assert "episode_collision_steps" not in info
    assert ends == 3  # three episodes each: the counts restart after every autoreset


def test_safety_metrics_callback_logs_collision_episodes():
    cb = SafetyMetricsCallback()
    logger = _Logger()
    cb.model = SimpleNamespace(logger=logger)
    base = {k: 0.0 for k in EPISODE_STATS_KEYS}
    cb.locals = {"infos": [dict(base, episode_collision_steps=1), base], "dones": [True, True]}
    cb._on_step()
    assert logger.values["safety/collision_episode"] == [1.0, 0.0]
    assert logger.values["safety/collision_steps"] == [1.0, 0.0]


def test_native_training_refuses_options_it_does_not_support():
    """ConfigError naming the key (not a TypeError from the vector wrapper, nor a late
    error from the vector env once training has started)."""
    import pytest

    from agents.training import TrainConfig
    from occlusion_ibvs_env import ConfigError

    for params, key in (({"space": "joint"}, "space"), ({"invalid_margin_px": 3.0}, "invalid_margin_px"),
                        ({"joint_options": {"mu": 0.1}}, "joint_options")):
        with pytest.raises(ConfigError, match=rf"shield_params\['{key}'\].*vec_env='native'") as e:
            TrainConfig(vec_env="native", shield_params=params)
        assert e.value.field == "shield_params"
        TrainConfig(vec_env="subproc", shield_params=params)  # the single wrapper takes them
    TrainConfig(vec_env="native", shield_params={"space": "camera", "confidence": 0.8})  # (a default is fine)
    for vec in ("native", "subproc"):  # a typo, or the mode twice, on either path
        with pytest.raises(ConfigError, match=r"shield_params\['confidnce'\].*not an option"):
            TrainConfig(vec_env=vec, shield_params={"confidnce": 0.9})
        with pytest.raises(ConfigError, match=r"shield_params\['mode'\]"):
            TrainConfig(vec_env=vec, shield_params={"mode": "cbc"})
    TrainConfig(vec_env="native", shield="none", shield_params={"space": "joint"})  # (no shield: unused)
    for overrides, name in (({"action_space": "joint_velocity"}, "action_space"),
                            ({"features_from": "image"}, "features_from")):
        with pytest.raises(ConfigError, match=rf"vec_env = 'native'.*EnvConfig.{name}.*vec_env='subproc'") as e:
            TrainConfig(vec_env="native", env_overrides=overrides)
        assert e.value.field == name
        TrainConfig(vec_env="subproc", env_overrides=overrides)


class _ZeroPolicy:
    """A deterministic 'model' for evaluate_policy: the residual is zero (the IBVS law acts)."""

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        assert deterministic
        return np.zeros((len(obs["features"]), 6), dtype=np.float32), None


def test_native_evaluation_runs_its_episodes_in_parallel_with_the_same_meaning():
    """make_eval_env (native): eval_episodes sub-envs, one episode each under evaluate_policy
    (the EvalCallback's loop); episode i is the first episode of seed seed + EVAL_SEED_OFFSET + i,
    exactly what a 1-sub-env eval env seeded so would run."""
    from stable_baselines3.common.evaluation import evaluate_policy

    from agents.training import EVAL_SEED_OFFSET, TrainConfig, make_eval_env, make_vec_env

    cfg = TrainConfig(vec_env="native", eval_episodes=3, seed=2, env_overrides={"max_steps": 15})
    env = make_eval_env(cfg)
    assert env.num_envs == 3
    rewards, lengths = evaluate_policy(_ZeroPolicy(), env, n_eval_episodes=3, deterministic=True,
                                       return_episode_rewards=True)
    env.close()
    assert len(rewards) == 3
    alone = []
    for i in range(3):
        one = make_vec_env(cfg, 1, cfg.seed + EVAL_SEED_OFFSET + i)
        r, n = evaluate_policy(_ZeroPolicy(), one, n_eval_episodes=1, deterministic=True, return_episode_rewards=True)
        alone.append((n[0], r[0]))
        one.close()
    got = sorted(zip(lengths, rewards, strict=True))
    assert len({r for _, r in alone}) == 3  # three different episodes
    for (n1, r1), (n2, r2) in zip(got, sorted(alone), strict=True):
        assert n1 == n2 and abs(r1 - r2) <= 1e-9 * max(1.0, abs(r2)), (got, alone)
    assert make_eval_env(TrainConfig(vec_env="subproc", eval_episodes=3)).num_envs == 1  # episodes in turn
