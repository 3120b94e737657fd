"""Guards between the pieces that were built side by side (issue 13's joint space, issue 14's
image features, issue 15's batched and vector shields): a shield must refuse a combination whose
certificates would not describe the executed action, instead of passing it through unflagged.

* the camera-space wrapper on a ``joint_velocity`` env (it would execute the certified twist
  as joint rates), and the vector wrapper on such sub-envs;
* the vector wrapper on image-feature sub-envs (it does not apply the invalid-feature rule);
* a joint-space ``SafetyFilter`` asked for a camera-space projection;
* image mode's first frame without a PnP pose: finite, positive depths (the goal pose's), so
  the first ``step`` gets a valid shield state.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401
from occlusion_ibvs_env.perception import ImagePerception
from safety import ConfigError, PrCBCSafetyWrapper, SafetyFilter
from safety.testing import random_state
from safety.vector import PrCBCVectorWrapper


def test_camera_space_wrapper_refuses_a_joint_velocity_env():
    env = gym.make("OcclusionIBVS-v0", action_space="joint_velocity")
    with pytest.raises(ConfigError, match="action_mode='joint_velocity'"):
        PrCBCSafetyWrapper(env, mode="prcbc")
    PrCBCSafetyWrapper(env, mode="prcbc", space="joint")  # the right pairing is accepted
    env.close()


def test_vector_wrapper_refuses_joint_velocity_sub_envs():
    venv = gym.vector.SyncVectorEnv([lambda: gym.make("OcclusionIBVS-v0", action_space="joint_velocity")] * 2)
    with pytest.raises(ConfigError, match="certifies twists"):
        PrCBCVectorWrapper(venv, mode="prcbc")
    venv.close()


def test_vector_wrapper_refuses_image_feature_sub_envs():
    venv = gym.vector.SyncVectorEnv([lambda: gym.make("OcclusionIBVS-v0", features_from="image",
                                                      image_scale=0.25)] * 2)
    with pytest.raises(ConfigError, match="feature_valid"):
        PrCBCVectorWrapper(venv, mode="prcbc_robust")
    venv.close()


@pytest.mark.parametrize("call", ["project", "project_batch", "project_fov_only"])
def test_joint_space_filter_refuses_camera_space_calls(call):
    filt = SafetyFilter(mode="prcbc", space="joint")
    st = random_state(np.random.default_rng(0))
    v = np.zeros(6)
    args = {"project": (st, v), "project_batch": ([st], v[None]),
            "project_fov_only": (st.features, st.depths, st.image_bounds, v)}[call]
    with pytest.raises(ConfigError, match="project_joint"):
        getattr(filt, call)(*args)


def test_first_image_without_a_pose_gets_the_goal_depths():
    pts = np.array([[-0.08, -0.08, 0.5], [0.08, -0.08, 0.5], [0.08, 0.08, 0.55], [-0.08, 0.08, 0.45]])
    desired = pts[:, :2] / pts[:, 2:]
    per = ImagePerception(pts, desired, 400.0, (160.0, 120.0), 0.025)
    m = per.measure(np.full((240, 320, 3), 255, dtype=np.uint8))  # nothing detected
    assert not m.pnp_ok and not m.valid.any()
    np.testing.assert_array_equal(m.depths, pts[:, 2])
