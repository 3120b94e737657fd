"""Time of one training-time evaluation on the native path: one sub-env vs ``make_eval_env``.

    python benchmarks/bench_eval_native.py [--repeats 3]

An untrained PPO policy (the default ``configs/train/ppo_prcbc.yaml`` settings,
``vec_env: native``) is evaluated as ``EvalCallback`` does (``evaluate_policy``,
``eval_episodes`` deterministic episodes, VecNormalize in eval mode) on a native env of one
sub-env (the episodes in turn, as before) and on :func:`agents.training.make_eval_env`'s
env (one sub-env per episode, stepped together); the repeats alternate, medians printed.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import VecNormalize

    from agents.training import EVAL_SEED_OFFSET, TrainConfig, make_eval_env, make_vec_env

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = TrainConfig.from_yaml(ROOT / "configs/train/ppo_prcbc.yaml")
    cfg = TrainConfig(**{**cfg.to_dict(), "vec_env": "native"})
    params = cfg.ppo_params()
    pk = {"log_std_init": params.pop("log_std_init"), "net_arch": list(params.pop("net_arch"))}
    model = PPO("MultiInputPolicy", VecNormalize(make_vec_env(cfg, 2, 0)), seed=0, device="cpu", policy_kwargs=pk,
                **params)
    envs = {"one sub-env": make_vec_env(cfg, 1, cfg.seed + EVAL_SEED_OFFSET), "make_eval_env": make_eval_env(cfg)}
    envs = {k: VecNormalize(v, norm_reward=False, training=False) for k, v in envs.items()}
    times: dict[str, list[float]] = {k: [] for k in envs}
    for r in range(args.repeats):
        for k, env in envs.items():
            t0 = time.perf_counter()
            rewards, lengths = evaluate_policy(model, env, n_eval_episodes=cfg.eval_episodes, deterministic=True,
                                               return_episode_rewards=True)
            times[k].append(time.perf_counter() - t0)
            print(f"repeat {r} {k:14s} {times[k][-1]:6.2f} s, {len(rewards)} episodes, {sum(lengths)} steps",
                  flush=True)
    for k, v in times.items():
        print(f"{k:14s} median {statistics.median(v):.2f} s")


if __name__ == "__main__":
    main()
