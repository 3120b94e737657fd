"""Issue 14, speed: where one image-mode step's time goes (render, detection, PnP, filter, the rest).

    python tools/profile_image_step.py [--steps 300] [--image-scale 1.0] [--seed 0]

Runs ``--steps`` seeded random steps of ``OcclusionIBVS-v0`` with ``features_from="image"``
(resetting on episode end) with timers (``time.process_time``, this process's CPU time) around
the render the step makes (``detection_image()``, or ``camera_image()`` on code without it),
the obstacle mask, the marker components (their dark mask, also shown alone, included), the
sphere's cone fit, the PnP and the obstacle filter;
prints the median and mean milliseconds per step of each and of the whole step ("the rest"
is the step less the parts). Works on the code before the windowed render too (run it with
that tree's ``tools/`` path or ``PYTHONPATH``).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import gymnasium as gym
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import occlusion_ibvs_env  # noqa: E402,F401
from occlusion_ibvs_env import perception  # noqa: E402

now = time.process_time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--image-scale", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    spent = defaultdict(float)

    def timed(name, fn):
        @functools.wraps(fn)
        def wrapper(*a, **k):
            t0 = now()
            try:
                return fn(*a, **k)
            finally:
                spent[name] += now() - t0
        return wrapper

    for name, part in (("obstacle_mask", "obstacle mask"), ("marker_mask", "marker mask"),
                       ("detect_blobs", "marker components (with the marker mask)"),
                       ("measure_sphere", "sphere cone fit"), ("solve_target_pose", "PnP")):
        setattr(perception, name, timed(part, getattr(perception, name)))
    perception.ObstacleKalman.step = timed("obstacle filter", perception.ObstacleKalman.step)
    env = gym.make("OcclusionIBVS-v0", features_from="image", image_scale=args.image_scale)
    u = env.unwrapped
    render_name = "detection_image" if hasattr(u, "detection_image") else "camera_image"
    setattr(u, render_name, timed("render", getattr(u, render_name)))
    rng = np.random.default_rng(args.seed)
    env.reset(seed=args.seed)
    per_step = defaultdict(list)
    for _ in range(args.steps):
        spent.clear()
        t0 = now()
        _, _, term, trunc, _ = u.step(rng.uniform(-1, 1, 6).astype(np.float32))
        total = now() - t0
        for name, value in spent.items():
            per_step[name].append(value)
        # the marker mask is computed inside the marker components: counted once
        per_step["the rest"].append(total - sum(v for k, v in spent.items() if k != "marker mask"))
        per_step["step"].append(total)
        if term or trunc:
            env.reset()
    out = {k: {"median_ms": 1e3 * float(np.median(v)), "mean_ms": 1e3 * float(np.mean(v))} for k, v in per_step.items()}
    out["render_call"] = render_name
    out["package"] = str(Path(occlusion_ibvs_env.__file__).parent)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
