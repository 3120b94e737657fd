"""Issue 14, speed: the windowed detection image against the full frame on seeded episodes.

    python tools/windowed_check.py [--episodes 6] [--steps 150] [--env-id OcclusionIBVS-v0 ...]
                                   [--image-scale 1.0] [--out benchmarks/results/perception/windowed_check.json]

Each episode (reset seed ``k``, seeded uniform random actions, the scene's own sphere motion)
runs twice in lockstep: one env measures :meth:`detection_image` (the step's default), a twin
measures :meth:`camera_image` (the full frame) in its place. Per step it records the pixels
where the two images' dark or red masks differ (on the first env's state, both images
rendered), whether the step used windows or fell back to the full frame, and the difference
of the two envs' observations (features and obstacle slot in 640x480 pixels, validity flags,
PnP depths). Writes one summary JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import occlusion_ibvs_env  # noqa: E402,F401
from occlusion_ibvs_env.perception import marker_mask, obstacle_mask  # noqa: E402


def run(env_id: str, episodes: int, steps: int, scale: float) -> dict:
    env = gym.make(env_id, features_from="image", image_scale=scale)
    twin = gym.make(env_id, features_from="image", image_scale=scale)
    twin.unwrapped.detection_image = twin.unwrapped.camera_image   # the full frame, measured the same way
    u = env.unwrapped
    f = u.config.focal_px
    frames = windowed = frames_differing = mask_pixels = 0
    feat, obst, depth = [], [], []
    flag_changes = 0
    for k in range(episodes):
        rng = np.random.default_rng(k)
        o1, _ = env.reset(seed=k)
        o2, _ = twin.reset(seed=k)
        for _ in range(steps):
            a = rng.uniform(-1, 1, 6).astype(np.float32)
            o1, _, t1, tr1, _ = env.step(a)
            o2, _, t2, tr2, _ = twin.step(a)
            full, det = u.camera_image(), u.detection_image()
            d = int((marker_mask(full) != marker_mask(det)).sum() + (obstacle_mask(full) != obstacle_mask(det)).sum())
            frames += 1
            windowed += u._window_plan() is not None
            mask_pixels += d
            frames_differing += d > 0
            feat.append(float(np.abs(o1["features"] - o2["features"]).max()) * f)
            obst.append(float(np.abs(np.concatenate((o1["obstacle_center"] - o2["obstacle_center"],
                                                      o1["obstacle_radius"] - o2["obstacle_radius"]))).max()) * f)
            depth.append(float(np.abs(o1["feature_depths"] - o2["feature_depths"]).max()))
            flag_changes += int((o1["feature_valid"] != o2["feature_valid"]).sum())
            if t1 or tr1 or t2 or tr2:
                break
    env.close()
    twin.close()
    feat, obst, depth = np.array(feat), np.array(obst), np.array(depth)
    return {"env_id": env_id, "image_scale": scale, "episodes": episodes, "frames": frames,
            "windowed_frames": windowed, "frames_with_mask_differences": frames_differing,
            "differing_mask_pixels": mask_pixels,
            "steps_with_any_observation_difference": int(((feat > 0) | (obst > 0) | (depth > 0)).sum()),
            "feature_difference_px_max": float(feat.max()), "obstacle_difference_px_max": float(obst.max()),
            "depth_difference_m_max": float(depth.max()), "validity_flag_changes": flag_changes}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--env-id", action="append", dest="env_ids", default=None)
    ap.add_argument("--image-scale", type=float, default=1.0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "perception" / "windowed_check.json"))
    args = ap.parse_args(argv)
    rows = [run(e, args.episodes, args.steps, args.image_scale) for e in (args.env_ids or ["OcclusionIBVS-v0"])]
    for r in rows:
        print(json.dumps(r))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(rows, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
