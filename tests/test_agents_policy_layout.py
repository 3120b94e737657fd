"""A PPO model used on another observation layout (n features, M obstacles) fails clearly.

The shipped 4-feature, 1-obstacle model on OcclusionIBVS-Multi-v0's 9 features and 3 spheres
raises agents.policy.ObservationSpaceError (a UserError) naming both layouts, at the env check
and at the first predict, instead of a broadcasting error inside the normalizer or torch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agents.errors import UserError
from agents.policy import ObservationSpaceError, PPOPolicy, describe_layout, load_policy, observation_shapes

MODEL = Path(__file__).resolve().parents[1] / "models" / "ppo_prcbc.zip"


def _obs(n: int, m: int, batch: int | None = None) -> dict:
    def arr(k):
        return np.zeros(k if batch is None else (batch, k), np.float32) + 0.1

    return {"features": arr(2 * n), "desired_features": arr(2 * n), "feature_depths": arr(n) + 0.5,
            "obstacle_center": arr(2 * m), "obstacle_depth": arr(m) + 0.4, "obstacle_radius": arr(m)}


class _FakeModel:
    """Records predict calls; its observation space is the 4 x 1 layout."""

    def __init__(self):
        from gymnasium import spaces

        def box(k):
            return spaces.Box(-10.0, 10.0, (k,), np.float32)

        self.observation_space = spaces.Dict({"features": box(8), "desired_features": box(8),
                                              "feature_depths": box(4), "obstacle_center": box(2),
                                              "obstacle_depth": box(1), "obstacle_radius": box(1)})
        self.calls = 0

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        self.calls += 1
        lead = np.shape(obs["features"])[:-1]
        return np.zeros(lead + (6,), np.float32), state


def test_layout_text_names_features_and_obstacles():
    text = describe_layout(observation_shapes(_obs(9, 3)))
    assert "features: (18,)" in text and "obstacle_center: (6,)" in text and "(9 features, 3 obstacle slots)" in text
    assert "(4 features, 1 obstacle slot)" in describe_layout(observation_shapes(_obs(4, 1)))


def test_mismatching_observation_raises_before_the_model_runs():
    model = _FakeModel()
    policy = PPOPolicy(model, name="PPO model 'x.zip'")
    assert policy.predict(_obs(4, 1))[0].shape == (6,)
    assert policy.predict(_obs(4, 1, batch=3))[0].shape == (3, 6)  # a batched observation of the same layout
    with pytest.raises(ObservationSpaceError) as err:
        policy.predict(_obs(9, 3))
    msg = str(err.value)
    assert "x.zip" in msg and "features: (8,)" in msg and "features: (18,)" in msg
    assert "(4 features, 1 obstacle slot)" in msg and "(9 features, 3 obstacle slots)" in msg
    assert isinstance(err.value, UserError) and isinstance(err.value, ValueError)
    with pytest.raises(ObservationSpaceError, match=r"obstacle_depth: \(3,\)"):
        policy.predict(_obs(4, 3))  # same n, other M
    assert model.calls == 2


@pytest.mark.skipif(not MODEL.is_file(), reason="shipped model not present")
def test_shipped_model_on_the_multi_scene_fails_at_load_check_and_first_use():
    import gymnasium as gym

    import occlusion_ibvs_env  # noqa: F401

    policy = load_policy(MODEL)
    env = gym.make("OcclusionIBVS-Multi-v0")
    try:
        with pytest.raises(ObservationSpaceError, match=r"ppo_prcbc\.zip.*\(4 features, 1 obstacle slot\).*"
                                                        r"this env.*\(9 features, 3 obstacle slots\)"):
            policy.check_observation_space(env.observation_space)
        obs, _ = env.reset(seed=0)
        with pytest.raises(ObservationSpaceError, match=r"features: \(18,\)"):
            policy.predict(obs)
        v0 = gym.make("OcclusionIBVS-v0")
        policy.check_observation_space(v0.observation_space)  # its own layout: no error
        obs0, _ = v0.reset(seed=0)
        assert policy.predict(obs0)[0].shape == (6,)
        v0.close()
    finally:
        env.close()
