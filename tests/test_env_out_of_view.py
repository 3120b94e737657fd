"""``EnvConfig.obstacle_out_of_view="absent"``: projection mode reports a sphere that has been
out of the image for more than 10 steps as an absent slot, as image mode does; the ground
truth does not change."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401
from occlusion_ibvs_env.config_tools import ConfigError

STATIC = dict(obstacle_motion="static", obstacle_speed=0.0, obstacle_start_jitter=0.0, obstacle_speed_jitter=0.0)


def _place(env, Q):
    """Put the sphere at camera-frame point ``Q``."""
    u = env.unwrapped
    T = u.camera_pose
    u.obstacles[0].position = T[:3, :3] @ np.asarray(Q, float) + T[:3, 3]
    u._sim_dirty = True


def _run(mode, placements, seed=3):
    """Step results of a still camera while the sphere sits at ``placements[k]`` (camera
    frame) during step ``k`` (v0's sphere starts out of view at the reset)."""
    env = gym.make("OcclusionIBVS-v0", obstacle_out_of_view=mode, **STATIC)
    env.reset(seed=seed)
    out = []
    for Q in placements:
        _place(env, Q)
        out.append(env.step(np.zeros(6, np.float32)))
    env.close()
    return out


# right of the image: x / Z = 0.5, disc radius 0.025 / 0.3 = 0.083, so the disc ends at 0.417 > 0.4
OFF = (0.15, 0.0, 0.3)
# in view, below the pattern's centre
IN = (0.0, 0.05, 0.3)


def test_a_sphere_out_of_view_for_more_than_ten_steps_reads_absent_until_it_returns():
    placements = [IN] + [OFF] * 14 + [IN] * 2 + [OFF] * 3
    steps = _run("absent", placements)
    depth = np.array([o["obstacle_depth"][0] for o, *_ in steps])
    # steps 1-10 are the first 10 out-of-view observations (still reported), step 11 the 11th
    assert (depth[:11] > 0).all() and (depth[11:15] == 0).all()
    o = steps[13][0]
    np.testing.assert_array_equal(o["obstacle_center"], [10.0, 10.0])
    assert o["obstacle_radius"][0] == 0.0
    assert (depth[15:] > 0).all()   # back in view: reported at once, and the count starts again


def test_absent_changes_only_the_obstacle_slot_of_the_observation():
    placements = [OFF] * 14
    a, r = _run("absent", placements), _run("report", placements)
    for (oa, ra, ta, _, ia), (orp, rr, tr, _, ir) in zip(a, r, strict=True):
        np.testing.assert_array_equal(oa["features"], orp["features"])   # same noise stream
        np.testing.assert_array_equal(oa["feature_depths"], orp["feature_depths"])
        assert ra == rr and ta == tr
        for key in ("min_distance_px", "feature_error_px", "true_obstacle_center"):
            np.testing.assert_array_equal(ia[key], ir[key])
        np.testing.assert_array_equal(ia["occluded"], ir["occluded"])
    assert a[-1][0]["obstacle_depth"][0] == 0.0 and r[-1][0]["obstacle_depth"][0] > 0.0


def test_obstacle_out_of_view_is_validated():
    with pytest.raises(ConfigError, match="obstacle_out_of_view"):
        gym.make("OcclusionIBVS-v0", obstacle_out_of_view="hide")
    with pytest.raises(ConfigError, match="obstacle_out_of_view"):
        gym.make_vec("OcclusionIBVS-v0", num_envs=2, vectorization_mode="vector_entry_point",
                     obstacle_out_of_view="hide")


def test_a_disc_that_reaches_into_the_image_is_in_view_and_a_reset_restarts_the_count():
    """Centre off the image (x / Z = 0.45 > 0.4) but the disc (radius 0.083) reaching into it:
    reported. After a reset the count starts again (the first steps report the sphere)."""
    env = gym.make("OcclusionIBVS-v0", obstacle_out_of_view="absent", **STATIC)
    env.reset(seed=3)
    for _ in range(12):
        _place(env, OFF)
        obs = env.step(np.zeros(6, np.float32))[0]
    assert obs["obstacle_depth"][0] == 0.0
    _place(env, (0.135, 0.0, 0.3))
    assert env.step(np.zeros(6, np.float32))[0]["obstacle_depth"][0] > 0.0
    for _ in range(12):
        _place(env, OFF)
        obs = env.step(np.zeros(6, np.float32))[0]
    assert obs["obstacle_depth"][0] == 0.0
    env.reset(seed=3)
    _place(env, OFF)
    assert env.step(np.zeros(6, np.float32))[0]["obstacle_depth"][0] > 0.0
    env.close()
