"""Evaluate a controller behind a shield on a registered scene (OcclusionIBVS-v0 by default).

    python evaluate.py [--config configs/eval/default.yaml] [--episodes N] [--seed S]
                       [--controller ibvs|mpc|ppo:PATH] [--trust-pickle] [--shield none|cbc|prcbc|<variant>]
                       [--workers K] [--max-steps N] [--out DIR] [--overwrite] [--no-progress]
    python evaluate.py --suite paper|study|benchmark --out DIR [--backend local|ray [--address ADDR]]
    python evaluate.py --suite benchmark [--quick] [--resume] --out DIR
    python evaluate.py --suite arm [--scenes v0,Block,Fast,Multi,Arm] [--episodes N] --out DIR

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
from pathlib import Path

DEFAULT_CONFIG = "configs/eval/default.yaml"


def build_parser() -> argparse.ArgumentParser:
    from agents.cli import config_default

    def cfg(key):
        return f"from --config, {config_default(DEFAULT_CONFIG, key)} in {DEFAULT_CONFIG}"

    ap = argparse.ArgumentParser(prog="evaluate.py",
                                 description="Evaluate a controller behind a safety shield on a registered scene "
                                 "(OcclusionIBVS-v0), or run a suite of evaluations (--suite).")
    ap.add_argument("--config", default=None, help=f"eval YAML, keys of agents.evaluation.EvalConfig "
                    f"(default: {DEFAULT_CONFIG})")
    ap.add_argument("--suite", default=None, help="run a named suite of configs instead: paper | study | "
                    "benchmark (the leaderboard, agents.benchmark) | any suite registered in agents.suite.SUITES "
                    "(default: none, run --config)")
    ap.add_argument("--quick", action="store_true", help="with --suite benchmark: 2 full-length episodes per cell, "
                    "for CI-sized checks and the cost estimate (default: 50)")
    ap.add_argument("--resume", action="store_true", help="with --suite benchmark: keep the cells already "
                    "finished in --out (a run folder of an earlier, interrupted run) and run the rest (default: off)")
    ap.add_argument("--backend", default=None, help="with --suite: where the episodes run, local (process pool) "
                    "| ray (pip install -e '.[cluster]') (default: local)")
    ap.add_argument("--address", default=None, help="with --backend ray: a running Ray cluster's address, e.g. "
                    "auto or ray://HEAD:10001 (default: start a local Ray instance)")
    ap.add_argument("--scenes", default=None, help="with --suite arm: a comma-separated subset of its scenes, "
                    "full ids or short names (v0, Block, Fast, Multi, Arm) (default: all of them)")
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
        return _run_suite(args, command)
    for flag, given in (("--quick", args.quick), ("--resume", args.resume), ("--backend", args.backend),
                        ("--address", args.address), ("--scenes", args.scenes)):
        if given:
            raise ConfigError(f"{flag} is only used with --suite")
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


def _run_suite(args, command: str) -> int:
    """``--suite``: validate every config of the suite and the folder, then run it."""
    from agents.cli import RUN_MARKER, check_out_dir, config_errors, prepare_out_dir
    from agents.errors import ConfigError, OutputDirError
    from agents.suite import get_suite

    suite = get_suite(args.suite)
    options = {k: v for k, v in (("quick", args.quick), ("resume", args.resume), ("backend", args.backend),
                                 ("address", args.address), ("scenes", args.scenes)) if v}
    suite.check_options(options)
    if args.address is not None and args.backend != "ray":
        raise ConfigError("--address is only used with --backend ray")
    if args.resume and args.overwrite:
        raise ConfigError("--resume keeps the finished cells in --out and --overwrite deletes them: give one")
    with config_errors():  # build every config of the suite once, to validate it
        suite.validate(args.episodes, args.workers, args.max_steps, **options)
    if args.resume:  # a non-empty folder must be a run folder of these scripts; nothing in it is removed
        path = Path(args.out).expanduser()
        if path.is_dir() and any(path.iterdir()) and not (path / RUN_MARKER).is_file():
            raise OutputDirError(f"--resume needs a run folder of evaluate.py: {args.out!r} holds no {RUN_MARKER}")
        out = check_out_dir(args.out, overwrite=path.is_dir() and any(path.iterdir()))
    else:
        out = check_out_dir(args.out, args.overwrite)
        prepare_out_dir(out, args.overwrite)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "command.txt", "a") as fh:  # marks the suite folder as a run folder; --resume appends
        fh.write(command + "\n")
    suite.run(out, episodes=args.episodes, workers=args.workers, max_steps=args.max_steps,
              progress=not args.no_progress, command_line=command, **options)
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
