"""Evaluate a controller behind a shield on OcclusionIBVS-v0.

    python evaluate.py [--config configs/eval/default.yaml] [--episodes N] [--seed S]
                       [--controller ibvs|mpc|ppo:PATH] [--shield none|cbc|prcbc|<variant>]
                       [--workers K] [--out DIR]
    python evaluate.py --suite paper --out DIR

Writes DIR/summary.json, DIR/episodes.csv, the plots of the first episode, the resolved
config and the command line. The logic lives in :mod:`agents.evaluation`.
"""

from __future__ import annotations

import argparse
import shlex
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Evaluate a controller behind a safety shield on OcclusionIBVS-v0.")
    ap.add_argument("--config", default=None, help="eval YAML (default: configs/eval/default.yaml)")
    ap.add_argument("--suite", default=None, help="run a named suite of configs instead (e.g. 'paper')")
    ap.add_argument("--episodes", type=int)
    ap.add_argument("--seed", type=int)
    ap.add_argument("--controller", help="ibvs | mpc | ppo:PATH")
    ap.add_argument("--shield", help="none | cbc | prcbc | a variant in safety.FILTER_MODES")
    ap.add_argument("--workers", type=int, help="processes (0 = all cores)")
    ap.add_argument("--max-steps", type=int, dest="max_steps")
    ap.add_argument("--out", default="runs/eval")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    command = "python evaluate.py " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    try:
        if args.suite is not None:
            from agents.suite import run_suite

            run_suite(args.suite, args.out, episodes=args.episodes, workers=args.workers, max_steps=args.max_steps,
                      progress=not args.no_progress, command_line=command)
            return 0
        from agents.evaluation import EvalConfig, run_evaluation

        cfg = EvalConfig.from_yaml(args.config or "configs/eval/default.yaml", episodes=args.episodes,
                                   seed=args.seed, controller=args.controller, shield=args.shield,
                                   workers=args.workers, max_steps=args.max_steps)
        summary = run_evaluation(cfg, args.out, command_line=command, progress=not args.no_progress)
    except ValueError as e:
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        return 2
    keys = ("episodes", "success_rate", "occlusion_episodes", "min_distance_px_min", "steps_to_success_mean",
            "intervention_rate", "filter_time_us_median")
    print(" ".join(f"{k}={summary[k]:.4g}" if isinstance(summary[k], float) else f"{k}={summary[k]}" for k in keys))
    print(f"wrote {args.out}/summary.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
