"""Environment demo: one episode of classical IBVS, optionally behind the PrCBC shield.

    python demo.py [--scene OcclusionIBVS-v0|...] [--shield none|prcbc|...] [--seed 0] [--early-step 60]
                   [--out runs/demo] [--overwrite]

The IBVS law runs with the library's defaults (:class:`agents.IBVSController`: gain 4/s,
saturated), the shield with the wrapper's.

Writes ``OUT/camera_early.png`` and ``OUT/camera_final.png`` (the eye-in-hand view with the
overlay), ``OUT/external.png`` (third-person view), ``OUT/command.txt``, and prints a
one-line summary. Arguments and OUT are checked before anything is written (same rules and
error path as ``train.py``/``evaluate.py``, :mod:`agents.cli`).
"""

from __future__ import annotations

import argparse
import shlex
import sys


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="demo.py",
                                 description="Roll out a scene with an IBVS law and save pictures.")
    ap.add_argument("--scene", default="OcclusionIBVS-v0",
                    help="a registered scene, one of occlusion_ibvs_env.SCENE_IDS (default: %(default)s)")
    ap.add_argument("--shield", default="none",
                    help="'none' or a safety.FILTER_MODES name, e.g. prcbc (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="reset seed of the episode (default: %(default)s)")
    ap.add_argument("--early-step", type=int, default=60, dest="early_step",
                    help="step of the camera_early.png picture, >= 1 (default: %(default)s)")
    ap.add_argument("--out", default="runs/demo", help="picture folder, new or empty (default: %(default)s)")
    ap.add_argument("--overwrite", action="store_true",
                    help="empty an existing demo folder (one holding command.txt) first (default: refuse)")
    return ap


def main(argv=None) -> int:
    from agents.cli import run_main

    args = build_parser().parse_args(argv)
    return run_main("demo.py", lambda: _run(args, argv if argv is not None else sys.argv[1:]))


def _run(args, argv) -> int:
    from agents.cli import check_out_dir, prepare_out_dir
    from agents.errors import ConfigError
    from safety import FILTER_MODES

    if args.shield not in FILTER_MODES:
        raise ConfigError(f"--shield {args.shield!r} is invalid: must be one of {list(FILTER_MODES)}")
    if args.seed < 0:
        raise ConfigError(f"--seed {args.seed} is invalid: must be an integer >= 0")
    if args.early_step < 1:
        raise ConfigError(f"--early-step {args.early_step} is invalid: must be an integer >= 1")
    from occlusion_ibvs_env import SCENE_IDS

    if args.scene not in SCENE_IDS:
        raise ConfigError(f"--scene {args.scene!r} is invalid: must be one of {list(SCENE_IDS)}")
    out = check_out_dir(args.out, args.overwrite)

    import gymnasium as gym
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import occlusion_ibvs_env  # noqa: F401
    from agents import IBVSController

    env = gym.make(args.scene, render_mode="rgb_array")
    if args.shield != "none":
        from safety import PrCBCSafetyWrapper

        env = PrCBCSafetyWrapper(env, mode=args.shield)
    prepare_out_dir(out, args.overwrite)
    (out / "command.txt").write_text("python demo.py " + " ".join(shlex.quote(a) for a in argv) + "\n")
    controller = IBVSController.from_env(env)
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
    env.close()
    print(f"steps={t + 1} converged_at_step={converged_at} final_error_px={info['feature_error_px']:.2f} "
          f"occluded_steps={occluded_steps} scene={args.scene} shield={args.shield} -> pictures in {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
