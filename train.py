"""Train PPO behind the PrCBC safety shield on OcclusionIBVS-v0.

    python train.py [--config configs/train/ppo_prcbc.yaml] [--total-timesteps N] [--n-envs K]
                    [--seed S] [--out DIR] [--device cpu|cuda] [--residual | --no-residual]

Writes DIR/model.zip (+ VecNormalize statistics and policy settings), TensorBoard logs
under DIR/tb, evaluation logs, checkpoints, the resolved config and the command line, and
DIR/comparison.md/.json against the MPC expert. The logic lives in :mod:`agents.training`.
"""

from __future__ import annotations

import argparse
import shlex
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Train PPO behind the PrCBC safety shield.")
    ap.add_argument("--config", default="configs/train/ppo_prcbc.yaml")
    ap.add_argument("--total-timesteps", type=int, dest="total_timesteps")
    ap.add_argument("--n-envs", type=int, dest="n_envs")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--out", default=None, help="run folder (default: runs/train/seed<S>)")
    ap.add_argument("--device", choices=("cpu", "cuda", "auto"))
    ap.add_argument("--residual", dest="residual", action="store_true", default=None)
    ap.add_argument("--no-residual", dest="residual", action="store_false")
    ap.add_argument("--compare-episodes", type=int, dest="compare_episodes")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    command = "python train.py " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    try:
        from agents.training import TrainConfig, train

        cfg = TrainConfig.from_yaml(args.config, total_timesteps=args.total_timesteps, n_envs=args.n_envs,
                                    seed=args.seed, device=args.device, residual=args.residual,
                                    compare_episodes=args.compare_episodes)
        out = args.out or f"runs/train/seed{cfg.seed}"
        result = train(cfg, out, command_line=command, progress_bar=not args.no_progress)
    except ValueError as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    print(f"trained {result['timesteps']} steps in {result['wall_time_s']:.0f} s "
          f"({result['steps_per_s']:.0f} steps/s){' (interrupted)' if result['interrupted'] else ''}; "
          f"model: {result['model']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
