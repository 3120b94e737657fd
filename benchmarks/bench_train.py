"""PPO training throughput (env steps per second) with and without the shield.

    python benchmarks/bench_train.py [--timesteps 8192] [--repeats 3] [--out benchmarks/results/train.json]

Each repeat trains a fresh PPO (the default ``configs/train/ppo_prcbc.yaml`` settings,
2 ``SubprocVecEnv`` workers) for ``--timesteps`` steps, once with ``shield="none"`` and once
with the default PrCBC shield, and times ``model.learn``. Medians are reported, with the
shielded/unshielded ratio from the same run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def time_learn(shield: str, timesteps: int, seed: int) -> float:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from agents.training import TrainConfig, make_vec_env

    cfg = TrainConfig.from_yaml(Path(__file__).resolve().parents[1] / "configs/train/ppo_prcbc.yaml",
                                shield=shield, seed=seed)
    if shield == "none":
        cfg = TrainConfig(**{**cfg.to_dict(), "shield_params": {}})
    torch.set_num_threads(1)
    venv = VecNormalize(make_vec_env(cfg, cfg.n_envs, seed), gamma=cfg.ppo_params()["gamma"])
    params = cfg.ppo_params()
    policy_kwargs = {"log_std_init": params.pop("log_std_init"), "net_arch": list(params.pop("net_arch"))}
    model = PPO("MultiInputPolicy", venv, seed=seed, device="cpu", policy_kwargs=policy_kwargs, **params)
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    rate = model.num_timesteps / (time.perf_counter() - t0)
    venv.close()
    return rate


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=8192)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "train.json"))
    args = ap.parse_args(argv)
    rates = {"none": [], "prcbc": []}
    for r in range(args.repeats):
        for shield in rates:
            rates[shield].append(time_learn(shield, args.timesteps, seed=r))
            print(f"repeat {r} shield={shield:6s} {rates[shield][-1]:7.0f} steps/s", flush=True)
    med = {k: float(np.median(v)) for k, v in rates.items()}
    out = {"benchmark": "ppo_train_steps_per_second", "timesteps": args.timesteps, "repeats": args.repeats,
           "n_envs": 2, "steps_per_s_median": med, "steps_per_s_all": rates,
           "shielded_over_unshielded": med["prcbc"] / med["none"]}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"median: none {med['none']:.0f} steps/s, prcbc {med['prcbc']:.0f} steps/s "
          f"(ratio {out['shielded_over_unshielded']:.2f}); wrote {args.out}")


if __name__ == "__main__":
    main()
