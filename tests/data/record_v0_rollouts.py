"""Record seeded v0 rollouts for ``tests/test_env_scenes.py::test_v0_rollouts_equal_main_before_issue_12``.

Run on main at d2daa2b (before issue 12) to produce ``v0_rollouts_main.json``:

    PYTHONPATH=$PWD python tests/data/record_v0_rollouts.py tests/data/v0_rollouts_main.json
"""

import json
import sys

import gymnasium as gym
import numpy as np

import occlusion_ibvs_env  # noqa: F401


def record(seed: int, steps: int = 60) -> dict:
    env = gym.make("OcclusionIBVS-v0").unwrapped
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(100 + seed)
    rec = {"obs": [], "reward": [], "min_distance_px": [], "occluded": [], "true_obstacle_center": [], "drift": []}

    def push(o, i, r):
        rec["obs"].append({k: v.astype(float).tolist() for k, v in o.items()})
        rec["reward"].append(r)
        rec["min_distance_px"].append(i["min_distance_px"] if np.isfinite(i["min_distance_px"]) else None)
        rec["occluded"].append(i["occluded"].astype(int).tolist())
        rec["true_obstacle_center"].append(list(i["true_obstacle_center"]))
        sd, rd = env.obstacle_image_drift()
        rec["drift"].append(sd.tolist() + [rd])

    push(obs, info, 0.0)
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(rng.uniform(-0.3, 0.3, 6).astype(np.float32))
        push(obs, info, r)
        if term or trunc:
            break
    return rec


if __name__ == "__main__":
    json.dump({str(s): record(s) for s in (0, 3)}, open(sys.argv[1], "w"))
