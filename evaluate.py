"""Evaluate a controller behind a shield on OcclusionIBVS-v0.

    python evaluate.py [--config configs/eval/default.yaml] [--episodes N] [--seed S]
                       [--controller ibvs|mpc|ppo:PATH] [--trust-pickle] [--shield none|cbc|prcbc|<variant>]
                       [--workers K] [--max-steps N] [--out DIR] [--overwrite] [--no-progress]
    python evaluate.py --suite paper --out DIR

Writes DIR/summary.json, DIR/episodes.csv (row by row), the plots of the first episode,
the resolved config and the command line. Every argument, the config, the model files and
DIR are checked before anything is written; DIR must be new or empty (``--overwrite``
replaces an earlier run folder). Ctrl-C writes ``summary.json`` over the finished episodes
(``"partial": true``) and exits with code 130. The logic lives in :mod:`agents.evaluation`,
the error path in :mod:`agents.cli`.
"""

from __future__ import annotations

import argparse
import shlex
import sys

DEFAULT_CONFIG = "configs/eval/default.yaml"


def build_parser() -> argparse.ArgumentParser:
    from agents.cli import config_default

    def cfg(key):
        return f"from --config, {config_default(DEFAULT_CONFIG, key)} in {DEFAULT_CONFIG}"

    ap = argparse.ArgumentParser(prog="evaluate.py",
                                 description="Evaluate a controller behind a safety shield on OcclusionIBVS-v0.")
    ap.add_argument("--config", default=None, help=f"eval YAML, keys of agents.evaluation.EvalConfig "
                    f"(default: {DEFAULT_CONFIG})")
    ap.add_argument("--suite", default=None, help="run a named suite of configs instead: paper | study "
                    "(default: none, run --config)")
    ap.add_argument("--episodes", type=int, help="seeded episodes; with --suite, a cap per run "
                    "(default: " + cfg("episodes") + ")")
    ap.add_argument("--seed", type=int,
                    help="seed of episode 0; episode i uses seed + i (default: " + cfg("seed") + ")")
    ap.add_argument("--controller", help="ibvs | mpc | ppo:PATH (a PPO .zip) (default: " + cfg("controller") + ")")
    ap.add_argument("--trust-pickle", action="store_true", dest="trust_pickle",
                    help="allow a ppo:PATH model whose files can only be read by unpickling (legacy "
                         "_vecnormalize.pkl); unpickling runs code, so only for files you trust (default: off)")
    ap.add_argument("--shield", help="none | cbc | prcbc | a variant in safety.FILTER_MODES "
                    "(default: " + cfg("shield") + ")")
    ap.add_argument("--workers", type=int, help="processes, 0 = all cores (default: " + cfg("workers") + ")")
    ap.add_argument("--max-steps", type=int, dest="max_steps",
                    help="episode length in steps (default: the env config's max_steps)")
    ap.add_argument("--out", default="runs/eval", help="run folder, new or empty (default: %(default)s)")
    ap.add_argument("--overwrite", action="store_true",
                    help="empty an existing run folder (one holding command.txt) first (default: refuse)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar (default: show it)")
    return ap


def main(argv=None) -> int:
    from agents.cli import run_main

    args = build_parser().parse_args(argv)
    return run_main("evaluate.py", lambda: _run(args, argv if argv is not None else sys.argv[1:]))


def _run(args, argv) -> int:
    from agents.cli import check_out_dir, config_errors, prepare_out_dir
    from agents.errors import ConfigError

    command = "python evaluate.py " + " ".join(shlex.quote(a) for a in argv)
    if args.suite is not None:
        from agents.suite import SUITES, paper_configs, run_suite, study_configs

        if args.suite not in SUITES:
            raise ConfigError(f"unknown suite {args.suite!r}; available: {list(SUITES)}")
        with config_errors():  # build every config of the suite once, to validate it
            if args.suite == "paper":
                paper_configs(args.episodes, args.workers, args.max_steps)
            else:
                study_configs(args.episodes or 50, args.workers, args.max_steps)
        out = check_out_dir(args.out, args.overwrite)
        prepare_out_dir(out, args.overwrite)
        (out / "command.txt").write_text(command + "\n")  # marks the suite folder as a run folder
        run_suite(args.suite, out, episodes=args.episodes, workers=args.workers, max_steps=args.max_steps,
                  progress=not args.no_progress, command_line=command)
        return 0
    from agents.evaluation import EvalConfig, run_evaluation

    with config_errors():
        cfg = EvalConfig.from_yaml(args.config or DEFAULT_CONFIG, episodes=args.episodes, seed=args.seed,
                                   controller=args.controller, shield=args.shield, workers=args.workers,
                                   max_steps=args.max_steps)
        if args.trust_pickle:
            cfg = EvalConfig(**{**cfg.to_dict(), "controller_params": {**cfg.controller_params,
                                                                       "trust_pickle": True}})
        _check_env(cfg)
    if cfg.controller.startswith("ppo:"):
        from agents.policy import load_policy

        load_policy(cfg.controller.split(":", 1)[1], **cfg.controller_params)  # ModelFileError names the file
    out = check_out_dir(args.out, args.overwrite)
    prepare_out_dir(out, args.overwrite)
    summary = run_evaluation(cfg, out, command_line=command, progress=not args.no_progress)
    keys = ("episodes", "success_rate", "reached_rate", "occlusion_episodes", "min_distance_px_min",
            "steps_to_success_mean", "final_error_px_mean", "intervention_rate", "filter_time_us_median")
    print(" ".join(f"{k}={summary[k]:.4g}" if isinstance(summary[k], float) else f"{k}={summary[k]}" for k in keys))
    print(f"wrote {out / 'summary.json'}")
    return 0


def _check_env(cfg) -> None:
    """Validate the env config and overrides of ``cfg`` (``ValueError`` naming the field)."""
    from occlusion_ibvs_env import EnvConfig

    env_cfg = EnvConfig.from_yaml(cfg.env_config) if cfg.env_config else EnvConfig()
    overrides = dict(cfg.env_overrides)
    if cfg.max_steps is not None:
        overrides["max_steps"] = cfg.max_steps
    env_cfg.replace(**overrides)


if __name__ == "__main__":
    sys.exit(main())
