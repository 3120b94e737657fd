"""PPO training throughput (env steps per second) with and without the shield.

    python benchmarks/bench_train.py [--timesteps 8192] [--repeats 3] [--vec-env subproc native]
                                     [--native-n-envs 2 16] [--out benchmarks/results/train.json]

Each repeat trains a fresh PPO (the ``configs/train/ppo_prcbc.yaml`` settings, on
``SUBPROC_WORKERS`` = 2 ``SubprocVecEnv`` workers with ``n_steps`` 1024: the stack that was the
default before the native vector env) for ``--timesteps`` steps, once with ``shield="none"`` and once
with the default PrCBC shield, and times ``model.learn``. Medians are reported, with the
shielded/unshielded ratio from the same run. ``--vec-env native`` adds cells trained on the
native vector env behind the batched shield (``TrainConfig.vec_env = "native"``, one
process) at each ``--native-n-envs``, keyed ``native<N>:<shield>``, with ``n_steps = 2048 // N``
(the default config's rollout of 2048 steps, so every cell collects and updates on
the same number of steps); the ``subproc`` cells keep their keys (``none``, ``prcbc``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

#: ``SubprocVecEnv`` workers of the ``subproc`` cells (the default config's n_envs is the native env's).
SUBPROC_WORKERS = 2


def time_learn(shield: str, timesteps: int, seed: int, vec_env: str = "subproc", n_envs: int | None = None) -> float:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from agents.training import TrainConfig, make_vec_env

    cfg = TrainConfig.from_yaml(Path(__file__).resolve().parents[1] / "configs/train/ppo_prcbc.yaml",
                                shield=shield, seed=seed)
    if vec_env == "subproc" and not n_envs:
        n_envs = SUBPROC_WORKERS
    if n_envs:  # the default config's rollout (n_envs x n_steps = 2048 steps) split over n_envs sub-envs
        rollout = cfg.n_envs * cfg.ppo_params()["n_steps"]
        d = cfg.to_dict()
        cfg = TrainConfig(**{**d, "n_envs": n_envs, "ppo": {**d["ppo"], "n_steps": rollout // n_envs}})
    cfg = TrainConfig(**{**cfg.to_dict(), "vec_env": vec_env})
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
    ap.add_argument("--vec-env", nargs="+", choices=("subproc", "native"), default=["subproc"])
    ap.add_argument("--native-n-envs", type=int, nargs="+", default=[2, 16])
    ap.add_argument("--shields", nargs="+", default=["none", "prcbc"])
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "train.json"))
    args = ap.parse_args(argv)
    cells = {}
    for shield in args.shields:
        if "subproc" in args.vec_env:
            cells[shield] = ("subproc", None, shield)
        if "native" in args.vec_env:
            for n in args.native_n_envs:
                cells[f"native{n}:{shield}"] = ("native", n, shield)
    rates = {k: [] for k in cells}
    for r in range(args.repeats):
        for key, (vec_env, n, shield) in cells.items():
            rates[key].append(time_learn(shield, args.timesteps, seed=r, vec_env=vec_env, n_envs=n))
            print(f"repeat {r} {key:16s} {rates[key][-1]:7.0f} steps/s", flush=True)
    med = {k: float(np.median(v)) for k, v in rates.items()}
    out = {"benchmark": "ppo_train_steps_per_second", "timesteps": args.timesteps, "repeats": args.repeats,
           "n_envs": SUBPROC_WORKERS, "native_n_envs": args.native_n_envs, "steps_per_s_median": med,
           "steps_per_s_all": rates}
    if "none" in med and "prcbc" in med:
        out["shielded_over_unshielded"] = med["prcbc"] / med["none"]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print("median: " + ", ".join(f"{k} {v:.0f} steps/s" for k, v in med.items()) + f"; wrote {args.out}")


if __name__ == "__main__":
    main()
