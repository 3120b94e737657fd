"""Raw environment throughput: steps per second without rendering.

    python benchmarks/bench_env.py [--steps 4000] [--repeats 7] [--env-id ID ...] [--clock wall|cpu]
                                   [--num-envs 1 16 64 256] [--vector-steps 20000] [--image-steps 200]
                                   [--only-image] [--out benchmarks/results/env.json]

Each repeat runs ``--steps`` steps with seeded random actions (resetting on episode end)
and times them with ``time.perf_counter``; the JSON holds every repeat and the median.
``results`` is ``OcclusionIBVS-v0``: raw (``env.unwrapped``, its default compiled step),
raw with ``step_backend="numpy"`` (the numpy reference step, the baseline of the same run:
``compiled_vs_numpy_step`` is their ratio) and through ``gym.make``'s checkers;
``scenes`` holds the raw rate and the mean step time (us) of every ``--env-id`` (default:
v0 and the 3-sphere, 9-feature ``OcclusionIBVS-Multi-v0``), with both steps; ``arm`` holds the raw rate of v0
in the ``joint_velocity`` action mode and the median time (us) of one ``arm_state()`` call
on v0 and Multi-v0 (the joint-space shield's per-step read of the arm; issue 13), each
beside the twist-mode step of the same run. ``--clock cpu`` times with
``time.process_time`` (this process's CPU time) instead of the wall clock: on a shared,
loaded machine it is far steadier, and it is what to compare across runs there. Quote the
median either way.

``vector`` holds the native vector env (``gym.make_vec(id, num_envs=N,
vectorization_mode="vector_entry_point")``, one process, one core) at each ``--num-envs``:
sub-env steps per second over about ``--vector-steps`` sub-env steps per repeat (the same
seeded uniform actions in ``[-1, 1]``, its own next-step autoresets included), and its ratio
to the single env's raw rate measured in the same run (``speedup_vs_single``, against the
default compiled step; ``speedup_vs_single_numpy_step`` against the numpy step; all on one
core, so these are also per-core ratios). The numba kernel is compiled (or loaded from its
cache) before the timing.

``image`` (issue 14) times ``features_from="image"`` on ``OcclusionIBVS-v0``: every step
renders the camera (PyBullet TinyRenderer) and runs the detector, PnP and the sphere's
cone fit, at 640x480 (``image_scale=1``) and at 320x240 (``image_scale=0.5``), with the
projection-mode rate of the same run as the baseline; ``--image-steps`` steps per repeat
(``0`` skips it). Each entry also splits the step into rendering and the rest
(``render_ms_median``, the median of ``camera_image()`` alone over the same number of calls: the
full frame) and, where the env has it, ``detection_render_ms_median``, the same for
``detection_image()`` (what a step renders since the windowed detection image) and
``full_frame_fallbacks``, the steps of one more seeded run whose detection image was the full
frame. ``--only-image`` times only these rows (default output ``results/env_image.json``).
"""

from __future__ import annotations

import argparse
import json
import os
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
    env.step(actions[0])  # load (or compile) the step kernel outside the timing
    env.reset(seed=seed)
    t0 = now()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (now() - t0)


def time_arm_state(env, calls: int, repeats: int, clock: str = "wall") -> list[float]:
    """Microseconds per ``env.arm_state()`` call, one value per repeat, each at a new state.

    Each repeat steps the env once (a fresh state: nothing cached from the last repeat), then
    times ``calls`` calls; the first call of a state computes the singular vectors, the rest
    the same work again (``arm_state`` caches only the per-step singular values).
    """
    now = CLOCKS[clock]
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    out = []
    for _ in range(repeats):
        env.step(rng.uniform(-0.2, 0.2, 6).astype(np.float32))
        t0 = now()
        for _ in range(calls):
            env.arm_state()
        out.append((now() - t0) / calls * 1e6)
    return out


def time_vector_steps(venv, batch_steps: int, seed: int, clock: str = "wall") -> float:
    """Sub-env steps per second of a vector env over ``batch_steps`` batched seeded random actions."""
    now = CLOCKS[clock]
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (batch_steps, venv.num_envs, 6)).astype(np.float32)
    venv.reset(seed=seed)
    venv.step(actions[0])  # compile / load the kernel outside the timing
    t0 = now()
    for a in actions:
        venv.step(a)
    return batch_steps * venv.num_envs / (now() - t0)


def _time_arm_rows(arm: dict, args) -> None:
    """The ``arm`` rows: v0 in the joint-velocity action mode and ``arm_state()`` on v0 and Multi-v0."""
    env = gym.make("OcclusionIBVS-v0", action_space="joint_velocity")
    rates = [time_steps(env.unwrapped, args.steps, seed, args.clock) for seed in range(args.repeats)]
    arm["OcclusionIBVS-v0 joint_velocity"] = {"steps_per_s_median": float(np.median(rates)),
                                              "step_time_us_median": 1e6 / float(np.median(rates)),
                                              "steps_per_s_all": rates}
    print(f"{'v0 joint_velocity':28s} median {np.median(rates):9.0f} steps/s  {1e6 / np.median(rates):6.1f} us/step")
    env.close()
    for env_id in ("OcclusionIBVS-v0", "OcclusionIBVS-Multi-v0"):
        times = time_arm_state(gym.make(env_id).unwrapped, args.steps, args.repeats, args.clock)
        arm[f"{env_id} arm_state"] = {"arm_state_us_median": float(np.median(times)), "arm_state_us_all": times}
        print(f"{env_id + ' arm_state()':28s} median {np.median(times):6.1f} us/call")


def _median_ms(render, calls: int, now) -> float:
    """Median milliseconds of ``render()`` over ``calls`` calls at the env's current state."""
    times = []
    for _ in range(calls):
        t0 = now()
        render()
        times.append(now() - t0)
    return 1e3 * float(np.median(times))


def _full_frame_steps(env, steps: int, seed: int = 0) -> int:
    """Steps of a seeded random run whose detection image fell back to the full frame."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    n = 0
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 6).astype(np.float32))
        n += env._window_plan() is None
        if term or trunc:
            env.reset()
    return n


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--env-id", action="append", dest="env_ids", default=None,
                    help="scene id to time (repeatable; default: OcclusionIBVS-v0 and OcclusionIBVS-Multi-v0)")
    ap.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                    help="wall: time.perf_counter; cpu: time.process_time (steadier on a loaded machine)")
    ap.add_argument("--num-envs", type=int, nargs="+", default=[1, 16, 64, 256],
                    help="vector env sizes to time (default: %(default)s)")
    ap.add_argument("--vector-steps", type=int, default=20000,
                    help="sub-env steps per vector repeat, about (default: %(default)s)")
    ap.add_argument("--vector-env-id", default="OcclusionIBVS-v0", help="scene of the vector timings")
    ap.add_argument("--image-steps", type=int, default=200,
                    help="steps per repeat of the image-mode rows (0: skip them)")
    ap.add_argument("--only-image", action="store_true", help="time only the image-mode rows")
    ap.add_argument("--out", default=None, help="output JSON (default results/env.json, with --only-image "
                                                "results/env_image.json)")
    args = ap.parse_args(argv)
    if args.out is None:
        args.out = str(Path(__file__).parent / "results" / ("env_image.json" if args.only_image else "env.json"))
    if args.only_image:
        args.env_ids, args.num_envs, args.steps = [], [], 0
    env_ids = args.env_ids if args.env_ids is not None else ["OcclusionIBVS-v0", "OcclusionIBVS-Multi-v0"]
    load_start = os.getloadavg()
    results = {}
    # the default single env (its compiled step), the numpy reference step, and gym.make's wrappers
    raw_rows = () if args.only_image else (("raw_unwrapped", False, {}),
                                           ("raw_unwrapped_numpy_step", False, {"step_backend": "numpy"}),
                                           ("gym_make_with_checkers", True, {}))
    for label, wrap, kwargs in raw_rows:
        env = gym.make("OcclusionIBVS-v0", **kwargs)
        target = env if wrap else env.unwrapped
        rates = [time_steps(target, args.steps, seed, args.clock) for seed in range(args.repeats)]
        results[label] = {"steps_per_s_median": float(np.median(rates)), "step_backend": env.unwrapped.step_backend,
                          "steps_per_s_all": rates}
        print(f"{label:28s} median {np.median(rates):9.0f} steps/s  (min {min(rates):.0f}, max {max(rates):.0f}; "
              f"{env.unwrapped.step_backend} step)")
        env.close()
    if results:
        results["compiled_vs_numpy_step"] = (results["raw_unwrapped"]["steps_per_s_median"]
                                             / results["raw_unwrapped_numpy_step"]["steps_per_s_median"])
        print(f"{'compiled / numpy step':28s} {results['compiled_vs_numpy_step']:9.2f}x")
    scenes = {}
    for env_id in env_ids:
        row = {}
        for key, kwargs in (("", {}), ("numpy_step_", {"step_backend": "numpy"})):
            env = gym.make(env_id, **kwargs)
            rates = [time_steps(env.unwrapped, args.steps, seed, args.clock) for seed in range(args.repeats)]
            u = env.unwrapped
            row.update({"n_features": u.n_features, "n_obstacles": u.n_obstacles,
                        f"{key}steps_per_s_median": float(np.median(rates)),
                        f"{key}step_time_us_median": 1e6 / float(np.median(rates)), f"{key}steps_per_s_all": rates})
            print(f"{env_id + (' (numpy step)' if key else ''):28s} median {np.median(rates):9.0f} steps/s  "
                  f"{1e6 / np.median(rates):6.1f} us/step  (n={u.n_features}, M={u.n_obstacles})")
            env.close()
        scenes[env_id] = row
    arm = {}
    if not args.only_image:
        _time_arm_rows(arm, args)

    single = results["raw_unwrapped"]["steps_per_s_median"] if results else None
    single_numpy = results["raw_unwrapped_numpy_step"]["steps_per_s_median"] if results else None
    vector = {}
    for n in args.num_envs:
        venv = gym.make_vec(args.vector_env_id, num_envs=n, vectorization_mode="vector_entry_point")
        batch_steps = max(args.vector_steps // n, 20)
        rates = [time_vector_steps(venv, batch_steps, seed, args.clock) for seed in range(args.repeats)]
        med = float(np.median(rates))
        vector[str(n)] = {"num_envs": n, "batch_steps_per_repeat": batch_steps, "steps_per_s_median": med,
                          "step_time_us_per_sub_env_median": 1e6 / med, "speedup_vs_single": med / single,
                          "speedup_vs_single_numpy_step": med / single_numpy, "steps_per_s_all": rates}
        print(f"vector N={n:<4d} {args.vector_env_id:18s} median {med:9.0f} steps/s  {1e6 / med:6.2f} us/sub-env "
              f"step  ({med / single:5.1f}x the single env)")
        venv.close()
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
                u = env.unwrapped
                row["render_ms_median"] = _median_ms(u.camera_image, args.image_steps, now)
                if hasattr(u, "detection_image"):
                    row["detection_render_ms_median"] = _median_ms(u.detection_image, args.image_steps, now)
                    row["full_frame_fallbacks"] = _full_frame_steps(u, args.image_steps)
            image[label] = row
            print(f"{label:28s} median {np.median(rates):9.1f} steps/s"
                  + (f"  (full frame {row['render_ms_median']:.1f} ms" if kwargs else "")
                  + (f", detection image {row['detection_render_ms_median']:.1f} ms, full-frame fallbacks "
                     f"{row['full_frame_fallbacks']}/{args.image_steps}" if "full_frame_fallbacks" in row else "")
                  + (")" if kwargs else ""))
            env.close()
    out = {
        "benchmark": "env_steps_per_second",
        "steps_per_repeat": args.steps,
        "repeats": args.repeats,
        "clock": args.clock,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor_count": os.cpu_count(),
        "load_average_1_5_15_min": {"start": list(load_start), "end": list(os.getloadavg())},
        "package": str(Path(occlusion_ibvs_env.__file__).parent),
        "results": results,
        "scenes": scenes,
        "arm": arm,
        "vector_env_id": args.vector_env_id,
        "vector": vector,
        "image": image,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
