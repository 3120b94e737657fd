"""Environment demo: one episode of classical IBVS, optionally behind the PrCBC shield.

    python demo.py [--shield none|prcbc|...] [--seed 0] [--out runs/demo]

Writes ``OUT/camera_early.png`` and ``OUT/camera_final.png`` (the eye-in-hand view with the
overlay), ``OUT/external.png`` (third-person view) and prints a one-line summary.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import occlusion_ibvs_env  # noqa: E402,F401
from agents import IBVSController  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description="Roll out OcclusionIBVS-v0 with an IBVS law and save pictures.")
    ap.add_argument("--shield", default="none", help="'none' or a safety.FILTER_MODES name, e.g. prcbc")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--early-step", type=int, default=60)
    ap.add_argument("--out", default="runs/demo")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    env = gym.make("OcclusionIBVS-v0", render_mode="rgb_array")
    if args.shield != "none":
        from safety import PrCBCSafetyWrapper

        env = PrCBCSafetyWrapper(env, mode=args.shield)
    controller = IBVSController.from_env(env, gain=1.0)
    obs, info = env.reset(seed=args.seed)
    occluded_steps = 0
    converged_at = None
    for t in range(env.unwrapped.config.max_steps):
        obs, reward, terminated, truncated, info = env.step(controller.act(obs))
        occluded_steps += int(info["occluded"].any())
        if info["is_success"] and converged_at is None:
            converged_at = t + 1
        if t + 1 == args.early_step:
            plt.imsave(out / "camera_early.png", env.render())
        if terminated or truncated:
            break
    plt.imsave(out / "camera_final.png", env.render())
    env.unwrapped.render_view = "external"
    plt.imsave(out / "external.png", env.render())
    print(f"steps={t + 1} converged_at_step={converged_at} final_error_px={info['feature_error_px']:.2f} "
          f"occluded_steps={occluded_steps} shield={args.shield} -> pictures in {out}/")


if __name__ == "__main__":
    main()
