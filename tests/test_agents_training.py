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
