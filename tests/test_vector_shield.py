"""The batched shield (safety.vector.PrCBCVectorWrapper) over the native vector env.

Reference: the same wrapper over Gymnasium's SyncVectorEnv of single envs, on the same seeds
and actions (the wrapper itself is tested against single wrappers in test_safety_vector.py).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401
from safety.vector import PrCBCVectorWrapper


def close(a, b, tol):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return bool(np.all(np.abs(a - b) <= tol * np.maximum(1.0, np.abs(b))))


@pytest.mark.parametrize("sid,kw", [("OcclusionIBVS-v0", {"max_steps": 60}),
                                    ("OcclusionIBVS-Multi-v0", {"max_steps": 50})])
def test_shield_over_the_native_env_equals_it_over_sync_vector_env(sid, kw):
    n = 3
    native = PrCBCVectorWrapper(gym.make_vec(sid, num_envs=n, vectorization_mode="vector_entry_point", **kw))
    sync = PrCBCVectorWrapper(gym.make_vec(sid, num_envs=n, vectorization_mode="sync", **kw))
    o1, _ = native.reset(seed=4)
    o2, _ = sync.reset(seed=4)
    rng = np.random.default_rng(2)
    intervened = ends = 0
    for t in range(130):
        a = rng.uniform(-1.0, 1.0, (n, 6)).astype(np.float32)
        o1, r1, te1, tr1, i1 = native.step(a)
        o2, r2, te2, tr2, i2 = sync.step(a)
        for k in o1:
            assert close(o1[k], o2[k], 1e-9), (t, k)
        assert close(r1, r2, 1e-9) and np.array_equal(te1, te2) and np.array_equal(tr1, tr2), t
        assert close(i1["safety"]["twist"], i2["safety"]["twist"], 1e-9), t
        assert np.array_equal(i1["_safety"], i2["_safety"])
        intervened += int(i1["safety"]["intervened"][i1["_safety"]].sum())
        ends += int((te1 | tr1).sum())
    assert intervened > 0 and ends >= n  # the shield acted, and episodes ended and were reset


def test_call_and_get_attr_follow_sync_vector_env():
    native = gym.make_vec("OcclusionIBVS-Multi-v0", num_envs=2, vectorization_mode="vector_entry_point")
    sync = gym.make_vec("OcclusionIBVS-Multi-v0", num_envs=2, vectorization_mode="sync")
    native.reset(seed=1)
    sync.reset(seed=1)
    a = np.full((2, 6), 0.3, dtype=np.float32)
    for _ in range(20):
        native.step(a)
        sync.step(a)
    for (s1, r1), (s2, r2) in zip(native.call("obstacle_image_drifts"), sync.call("obstacle_image_drifts"),
                                  strict=True):
        assert close(s1, s2, 1e-12) and close(r1, r2, 1e-12)
    for p1, p2 in zip(native.call("camera_pose"), sync.call("camera_pose"), strict=True):
        assert close(p1, p2, 1e-12)
    assert native.call("safety_context")[0]["focal_px"] == sync.call("safety_context")[0]["focal_px"]
    assert native.get_attr("n_features") == sync.get_attr("n_features") == (9, 9)
    with pytest.raises(AttributeError, match="obstacles"):
        native.call("obstacles")
    with pytest.raises(AttributeError, match="joint_angles"):
        native.get_attr("joint_angles")
