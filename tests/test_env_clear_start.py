"""``EnvConfig.clear_start``: every drawn episode starts with all lines of sight clear.

A barrier certificate keeps the safe set invariant only from a safe start. Block-v0's
jitter put about 2 % of its starts inside the sphere's shadow (found from a 200-episode
run whose one "occlusion episode" was occluded at reset, before the shield acted). The
reference for "occluded" here is a 3-D line-of-sight test written out in this file, not
the env's.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401
from occlusion_ibvs_env import SCENE_IDS
from occlusion_ibvs_env.config_tools import ConfigError
from occlusion_ibvs_env.env import START_DRAWS

SEEDS = range(300)


def _lines_of_sight_hit(env) -> bool:
    """Does any segment camera centre -> target point pass within a sphere's radius of its
    centre (world frame, the unwrapped env's state)? Independent of the env's own test."""
    u = env.unwrapped
    c = u.camera_pose[:3, 3]
    for k, sphere in enumerate(u.obstacles):
        if not u.obstacle_present[k]:
            continue
        o = np.asarray(sphere.position, float)
        for p in np.asarray(u.target_world, float):
            d = p - c
            t = np.clip(np.dot(o - c, d) / np.dot(d, d), 0.0, 1.0)
            if np.linalg.norm(c + t * d - o) < sphere.radius:
                return True
    return False


def _start_obs(sid, seeds, **kw):
    env = gym.make(sid, **kw)
    out = []
    for s in seeds:
        obs, info = env.reset(seed=s)
        out.append((obs, bool(info["occluded"].any()), _lines_of_sight_hit(env)))
    return out


def test_block_scene_draws_occluded_starts_without_the_rule_and_none_with_it():
    raw = _start_obs("OcclusionIBVS-Block-v0", SEEDS, clear_start=False)
    ruled = _start_obs("OcclusionIBVS-Block-v0", SEEDS)
    occluded = [s for s, (_, env_says, ref) in zip(SEEDS, raw, strict=True) if ref]
    assert [s for s, (_, env_says, _) in zip(SEEDS, raw, strict=True) if env_says] == occluded
    assert 1 <= len(occluded) <= 15, occluded  # about 2 % of Block's draws
    for s, (obs_raw, _, _), (obs, env_says, ref) in zip(SEEDS, raw, ruled, strict=True):
        assert not env_says and not ref, s
        same = all(np.array_equal(obs[k], obs_raw[k]) for k in obs)
        # a clear first draw is kept as it is; an occluded one is replaced
        assert same == (s not in occluded), s


@pytest.mark.parametrize("sid", SCENE_IDS)
def test_every_scene_starts_clear(sid):
    for s, (_, env_says, ref) in zip(range(40), _start_obs(sid, range(40)), strict=True):
        assert not env_says and not ref, (sid, s)


def test_a_scene_that_always_starts_occluded_is_refused_naming_the_field():
    env = gym.make("OcclusionIBVS-v0")
    u = env.unwrapped
    env.reset(seed=0)
    # a static sphere on the midpoint of feature 0's line of sight, no jitter, no start noise
    mid = 0.5 * (u.camera_pose[:3, 3] + u.target_world[0])
    kw = dict(obstacle_motion="static", obstacle_speed=0.0, obstacle_start=tuple(mid), obstacle_end=tuple(mid),
              obstacle_start_jitter=0.0, obstacle_speed_jitter=0.0, initial_joint_noise_deg=0.0)
    with pytest.raises(ConfigError, match=rf"clear_start.*{START_DRAWS} draws.*feature 0.*sphere 0"):
        gym.make("OcclusionIBVS-v0", **kw).reset(seed=0)
    on_purpose = gym.make("OcclusionIBVS-v0", clear_start=False, **kw)
    _, info = on_purpose.reset(seed=0)
    assert info["occluded"][0] and _lines_of_sight_hit(on_purpose)


def test_a_start_placed_by_reset_options_is_taken_as_given():
    env = gym.make("OcclusionIBVS-v0", initial_joint_noise_deg=0.0, obstacle_start_jitter=0.0)
    u = env.unwrapped
    env.reset(seed=0)
    mid = 0.5 * (u.camera_pose[:3, 3] + u.target_world[2])
    # nothing random is left, so a redraw could never clear it: the option must be kept
    _, info = env.reset(seed=0, options={"obstacle_start": tuple(mid), "obstacle_end": tuple(mid + 0.01)})
    assert info["occluded"][2] and _lines_of_sight_hit(env)


def test_the_vector_env_starts_from_the_same_clear_draws():
    seeds = list(range(100, 110))  # Block seed 106 starts occluded without the rule
    assert any(ref for _, _, ref in _start_obs("OcclusionIBVS-Block-v0", seeds, clear_start=False))
    single = _start_obs("OcclusionIBVS-Block-v0", seeds)
    venv = gym.make_vec("OcclusionIBVS-Block-v0", num_envs=len(seeds), vectorization_mode="vector_entry_point")
    obs, _ = venv.reset(seed=seeds)
    for i, (o, _, _) in enumerate(single):
        for k in o:
            # the equivalence tests' tolerance (tests/test_env_vector.py): last bits may differ by CPU
            np.testing.assert_allclose(obs[k][i], o[k], rtol=1e-12, atol=1e-12, err_msg=f"sub-env {i}, {k}")
