"""The registered scenes (issue 12): checkers, shapes, YAML restatements, and v0 unchanged."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401
from occlusion_ibvs_env import SCENE_IDS, EnvConfig
from occlusion_ibvs_env.scenes import SCENE_ENTRY_POINTS

ROOT = Path(__file__).resolve().parents[1]
#: scene id -> (n features, M obstacle slots)
SHAPES = {
    "OcclusionIBVS-v0": (4, 1),
    "OcclusionIBVS-Pass-v0": (4, 1),
    "OcclusionIBVS-Block-v0": (4, 1),
    "OcclusionIBVS-Fast-v0": (4, 1),
    "OcclusionIBVS-Multi-v0": (9, 3),
    "OcclusionIBVS-Random-v0": (9, 3),  # scene_seed 0 draws the 3x3 grid
}
YAML = {"OcclusionIBVS-Pass-v0": "pass", "OcclusionIBVS-Block-v0": "block", "OcclusionIBVS-Fast-v0": "fast",
        "OcclusionIBVS-Multi-v0": "multi", "OcclusionIBVS-Random-v0": "random"}


def test_scene_ids_are_registered_in_order():
    assert SCENE_IDS == ("OcclusionIBVS-v0", "OcclusionIBVS-Pass-v0", "OcclusionIBVS-Block-v0",
                         "OcclusionIBVS-Fast-v0", "OcclusionIBVS-Multi-v0", "OcclusionIBVS-Random-v0")
    for sid in SCENE_IDS:
        assert gym.spec(sid).entry_point == SCENE_ENTRY_POINTS[sid]


@pytest.mark.parametrize("sid", SCENE_IDS)
def test_every_scene_passes_both_env_checkers(sid):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(sid)
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=True)
    env.close()


@pytest.mark.parametrize("sid", SCENE_IDS)
def test_observation_and_info_shapes_per_scene(sid):
    n, m = SHAPES[sid]
    env = gym.make(sid)
    u = env.unwrapped
    assert (u.n_features, u.n_obstacles) == (n, m)
    obs, info = env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs, _, _, _, info = env.step(rng.uniform(-0.3, 0.3, 6).astype(np.float32))
        assert env.observation_space.contains(obs)
        assert {k: v.shape for k, v in obs.items()} == {
            "features": (2 * n,), "desired_features": (2 * n,), "feature_depths": (n,),
            "obstacle_center": (2 * m,), "obstacle_depth": (m,), "obstacle_radius": (m,)}
        assert info["occluded"].shape == (n,) and info["occluded_pairs"].shape == (n, m)
        assert np.array_equal(info["occluded"], info["occluded_pairs"].any(axis=1))
        assert info["true_obstacle_centers"].shape == (m, 2)
        assert info["true_obstacle_center"] == tuple(info["true_obstacle_centers"][0])
        sdot, rdot = u.obstacle_image_drifts()
        assert sdot.shape == (m, 2) and rdot.shape == (m,)
    if m > 1:
        with pytest.raises(ValueError, match="obstacle_image_drifts"):
            u.obstacle_image_drift()
    env.close()


@pytest.mark.parametrize("sid", list(YAML))
def test_scene_yaml_restates_the_scene_overrides(sid):
    cls = gym.spec(sid).entry_point.split(":")[1]
    scene = getattr(occlusion_ibvs_env.scenes, cls)
    assert EnvConfig.from_yaml(ROOT / "configs" / "env" / f"{YAML[sid]}.yaml") == scene.default_config()
    assert scene.default_config() != EnvConfig()


def test_v0_rollouts_are_bit_identical_to_main_before_issue_12():
    """Seeded rollouts recorded on main (d2daa2b) before the multi-obstacle change: every observation,
    reward, Dis, occlusion flag, obstacle centre and drift is equal, bit for bit."""
    ref = json.loads((ROOT / "tests" / "data" / "v0_rollouts_main.json").read_text())
    for seed, rec in ref.items():
        env = gym.make("OcclusionIBVS-v0").unwrapped
        rng = np.random.default_rng(100 + int(seed))
        obs, info = env.reset(seed=int(seed))
        r = 0.0
        for t in range(len(rec["obs"])):
            if t > 0:
                obs, r, _, _, info = env.step(rng.uniform(-0.3, 0.3, 6).astype(np.float32))
            assert {k: v.astype(float).tolist() for k, v in obs.items()} == rec["obs"][t], (seed, t)
            assert r == rec["reward"][t]
            dis = info["min_distance_px"]
            assert (dis if np.isfinite(dis) else None) == rec["min_distance_px"][t]
            assert info["occluded"].astype(int).tolist() == rec["occluded"][t]
            assert list(info["true_obstacle_center"]) == rec["true_obstacle_center"][t]
            sdot, rdot = env.obstacle_image_drift()
            assert sdot.tolist() + [rdot] == rec["drift"][t]
        env.close()
