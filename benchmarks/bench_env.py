"""Raw environment throughput: steps per second without rendering.

    python benchmarks/bench_env.py [--steps 4000] [--repeats 7] [--env-id ID ...] [--clock wall|cpu]
                                   [--image-steps 200] [--out benchmarks/results/env.json]

Each repeat runs ``--steps`` steps with seeded random actions (resetting on episode end)
and times them with ``time.perf_counter``; the JSON holds every repeat and the median.
``results`` is ``OcclusionIBVS-v0`` (raw and through ``gym.make``'s checkers, as before);
``scenes`` holds the raw rate and the mean step time (us) of every ``--env-id`` (default:
v0 and the 3-sphere, 9-feature ``OcclusionIBVS-Multi-v0``). ``--clock cpu`` times with
``time.process_time`` (this process's CPU time) instead of the wall clock: on a shared,
loaded machine it is far steadier, and it is what to compare across runs there. Quote the
median either way.

``image`` (issue 14) times ``features_from="image"`` on ``OcclusionIBVS-v0``: every step
renders the camera (PyBullet TinyRenderer) and runs the detector, PnP and the sphere's
cone fit, at 640x480 (``image_scale=1``) and at 320x240 (``image_scale=0.5``), with the
projection-mode rate of the same run as the baseline; ``--image-steps`` steps per repeat
(``0`` skips it). Each entry also splits the step into rendering and the rest
(``render_ms_median``, the median of ``camera_image()`` alone over the same number of calls).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import occlusion_ibvs_env  # noqa: F401


CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


def time_steps(env, steps: int, seed: int, clock: str = "wall") -> float:
    """Steps per second of ``env`` over ``steps`` seeded random actions, on ``clock``."""
    now = CLOCKS[clock]
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (steps, 6)).astype(np.float32)
    env.reset(seed=seed)
    t0 = now()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (now() - t0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--env-id", action="append", dest="env_ids", default=None,
                    help="scene id to time (repeatable; default: OcclusionIBVS-v0 and OcclusionIBVS-Multi-v0)")
    ap.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                    help="wall: time.perf_counter; cpu: time.process_time (steadier on a loaded machine)")
    ap.add_argument("--image-steps", type=int, default=200,
                    help="steps per repeat of the image-mode rows (0: skip them)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "env.json"))
    args = ap.parse_args(argv)
    env_ids = args.env_ids or ["OcclusionIBVS-v0", "OcclusionIBVS-Multi-v0"]
    results = {}
    for label, wrap in (("raw_unwrapped", False), ("gym_make_with_checkers", True)):
        env = gym.make("OcclusionIBVS-v0")
        target = env if wrap else env.unwrapped
        rates = [time_steps(target, args.steps, seed, args.clock) for seed in range(args.repeats)]
        results[label] = {"steps_per_s_median": float(np.median(rates)), "steps_per_s_all": rates}
        print(f"{label:28s} median {np.median(rates):9.0f} steps/s  (min {min(rates):.0f}, max {max(rates):.0f})")
        env.close()
    scenes = {}
    for env_id in env_ids:
        env = gym.make(env_id)
        rates = [time_steps(env.unwrapped, args.steps, seed, args.clock) for seed in range(args.repeats)]
        u = env.unwrapped
        scenes[env_id] = {"n_features": u.n_features, "n_obstacles": u.n_obstacles,
                          "steps_per_s_median": float(np.median(rates)),
                          "step_time_us_median": 1e6 / float(np.median(rates)), "steps_per_s_all": rates}
        print(f"{env_id:28s} median {np.median(rates):9.0f} steps/s  {1e6 / np.median(rates):6.1f} us/step  "
              f"(n={u.n_features}, M={u.n_obstacles})")
        env.close()
    image = {}
    if args.image_steps > 0:
        now = CLOCKS[args.clock]
        for label, kwargs in (("projection_baseline", {}), ("image_640x480", {"features_from": "image"}),
                              ("image_320x240", {"features_from": "image", "image_scale": 0.5})):
            env = gym.make("OcclusionIBVS-v0", **kwargs)
            repeats = max(3, args.repeats // 2)
            rates = [time_steps(env.unwrapped, args.image_steps, seed, args.clock) for seed in range(repeats)]
            row = {"steps_per_s_median": float(np.median(rates)), "steps_per_s_all": rates, **kwargs}
            if kwargs:
                times = []
                for _ in range(args.image_steps):
                    t0 = now()
                    env.unwrapped.camera_image()
                    times.append(now() - t0)
                row["render_ms_median"] = 1e3 * float(np.median(times))
            image[label] = row
            print(f"{label:28s} median {np.median(rates):9.1f} steps/s"
                  + (f"  (render {row['render_ms_median']:.1f} ms)" if kwargs else ""))
            env.close()
    out = {
        "benchmark": "env_steps_per_second",
        "steps_per_repeat": args.steps,
        "repeats": args.repeats,
        "clock": args.clock,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor_count": __import__("os").cpu_count(),
        "results": results,
        "scenes": scenes,
        "image": image,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
