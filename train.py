"""Train PPO behind the PrCBC safety shield on OcclusionIBVS-v0.

    python train.py [--config configs/train/ppo_prcbc.yaml] [--total-timesteps N] [--n-envs K]
                    [--seed S] [--out DIR] [--overwrite] [--device cpu|cuda|auto]
                    [--residual | --no-residual] [--compare-episodes N] [--max-steps N] [--no-progress]

Writes DIR/model.zip (+ the VecNormalize statistics as .npz and the policy settings),
TensorBoard logs under DIR/tb, evaluation logs, checkpoints, the resolved config and the
command line, and DIR/comparison.md/.json against the MPC expert. Every argument, the
config and DIR are checked before anything is written; DIR must be new or empty
(``--overwrite`` replaces an earlier run folder). The logic lives in :mod:`agents.training`,
the error path (one line and exit code 2 for a user mistake) in :mod:`agents.cli`.
"""

from __future__ import annotations

import argparse
import shlex
import sys

DEFAULT_CONFIG = "configs/train/ppo_prcbc.yaml"


def build_parser() -> argparse.ArgumentParser:
    from agents.cli import config_default

    ap = argparse.ArgumentParser(prog="train.py", description="Train PPO behind the PrCBC safety shield.")

    def cfg(key):
        return f"from --config, {config_default(DEFAULT_CONFIG, key)} in {DEFAULT_CONFIG}"
    ap.add_argument("--config", default=DEFAULT_CONFIG, help="training YAML, keys of agents.training.TrainConfig "
                    "(default: %(default)s)")
    ap.add_argument("--total-timesteps", type=int, dest="total_timesteps",
                    help="environment steps to train for (default: " + cfg("total_timesteps") + ")")
    ap.add_argument("--n-envs", type=int, dest="n_envs",
                    help="parallel environments: sub-envs of the native vector env (vec_env: native) or "
                    "SubprocVecEnv workers (vec_env: subproc, when > 1); PPO's rollout is n_envs x ppo.n_steps "
                    "(default: " + cfg("n_envs") + ")")
    ap.add_argument("--seed", type=int, help="seed of PPO and the environments (default: " + cfg("seed") + ")")
    ap.add_argument("--out", default=None, help="run folder, new or empty (default: runs/train/seed<SEED>)")
    ap.add_argument("--overwrite", action="store_true",
                    help="empty an existing run folder (one holding command.txt) first (default: refuse)")
    ap.add_argument("--device", choices=("cpu", "cuda", "auto"),
                    help="torch device (default: " + cfg("device") + ")")
    ap.add_argument("--residual", dest="residual", action="store_true", default=None,
                    help="policy output added to the IBVS law (default: " + cfg("residual") + ")")
    ap.add_argument("--no-residual", dest="residual", action="store_false",
                    help="policy output is the action itself (default: residual " + cfg("residual") + ")")
    ap.add_argument("--compare-episodes", type=int, dest="compare_episodes",
                    help="seeded episodes comparing the final policy with the MPC expert, 0 to skip "
                         "(default: " + cfg("compare_episodes") + ")")
    ap.add_argument("--max-steps", type=int, dest="max_steps",
                    help="episode length in steps for training, evaluation and comparison "
                         "(default: the env config's max_steps)")
    ap.add_argument("--no-progress", action="store_true",
                    help="no progress bars (default: show them; the training bar needs 'rich')")
    return ap


def main(argv=None) -> int:
    from agents.cli import run_main

    args = build_parser().parse_args(argv)
    return run_main("train.py", lambda: _run(args, argv if argv is not None else sys.argv[1:]))


def _run(args, argv) -> int:
    from agents.cli import check_out_dir, config_errors, prepare_out_dir
    from agents.training import TrainConfig, check_device, train

    command = "python train.py " + " ".join(shlex.quote(a) for a in argv)
    with config_errors():
        cfg = TrainConfig.from_yaml(args.config, total_timesteps=args.total_timesteps, n_envs=args.n_envs,
                                    seed=args.seed, device=args.device, residual=args.residual,
                                    compare_episodes=args.compare_episodes)
        if args.max_steps is not None:
            cfg = TrainConfig(**{**cfg.to_dict(), "env_overrides": {**cfg.env_overrides,
                                                                    "max_steps": args.max_steps}})
    check_device(cfg.device)
    out = check_out_dir(args.out if args.out is not None else f"runs/train/seed{cfg.seed}", args.overwrite)
    prepare_out_dir(out, args.overwrite)
    result = train(cfg, out, command_line=command, progress_bar=not args.no_progress)
    print(f"trained {result['timesteps']} steps in {result['wall_time_s']:.0f} s "
          f"({result['steps_per_s']:.0f} steps/s overall){' (interrupted)' if result['interrupted'] else ''}; "
          f"model: {result['model']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
