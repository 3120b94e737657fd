"""Small helpers shared by the env tests."""

from __future__ import annotations

import numpy as np

from ibvs_geometry import interaction_matrix_stack


def ibvs_action(env, obs, gain=1.0):
    """The classical IBVS law ``V = -gain L^+ (s - s*)`` on the observation, as an action in
    ``[-1, 1]^6`` (scaled down, not clipped, when a component exceeds 1)."""
    s = obs["features"].reshape(-1, 2)
    L = interaction_matrix_stack(s, obs["feature_depths"])
    V = -gain * np.linalg.pinv(L) @ (obs["features"] - obs["desired_features"])
    a = env.unwrapped.twist_to_action(V)
    return a / max(1.0, float(np.abs(a).max()))
