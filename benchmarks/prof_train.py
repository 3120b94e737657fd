"""Where PPO training's time goes: one profiled ``model.learn`` and its breakdown.

    python benchmarks/prof_train.py [N] [STEPS] [--vec-env native|subproc] [--no-profile [--repeats 3]]
                                    [--top 0]

Builds the training stack of ``configs/train/ppo_prcbc.yaml`` (VecNormalize, PPO
``MultiInputPolicy``, one torch thread) with ``n_envs = N`` (default 16) and
``n_steps = 2048 // N`` (the default config's rollout of 2048 steps), warms it up with one
rollout (compiles, caches), then times ``model.learn(STEPS)`` (default 16384) under
cProfile and prints steps/s and the breakdown (cumulative seconds of the functions named):

* rollout env: the native vector env's ``step`` (the compiled env kernel and its arrays);
* shield build: ``PrCBCVectorWrapper.step`` less the env step and the solve (observation
  to problems, certificate data, packing, results, infos);
* shield solve: the compiled batched kernel ``project_many``;
* IBVS base actions: ``ResidualIBVSVectorWrapper.base_actions``;
* policy forward: the policy's ``forward`` during the rollouts;
* PPO update: ``PPO.train``;
* other: the rest of ``learn`` (VecNormalize, VecMonitor, the SB3 adapter, rollout buffer).

cProfile adds a per-call cost that weighs on Python-heavy code; ``--no-profile`` times the
same run without it (steps/s only; ``--repeats R``: R timed learns in turn, and their
median). Run it from the repository root with ``PYTHONPATH`` at the checkout to measure
(the breakdown needs the native stack; ``--vec-env subproc`` gives steps/s and the top
functions only).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def build(n_envs: int, vec_env: str):
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from agents.training import TrainConfig, make_vec_env

    cfg = TrainConfig.from_yaml(ROOT / "configs/train/ppo_prcbc.yaml")
    rollout = cfg.n_envs * cfg.ppo_params()["n_steps"]
    d = cfg.to_dict()
    d.update(vec_env=vec_env, n_envs=n_envs, ppo={**d["ppo"], "n_steps": rollout // n_envs})
    cfg = TrainConfig(**d)
    torch.set_num_threads(1)
    venv = VecNormalize(make_vec_env(cfg, cfg.n_envs, 0), gamma=cfg.ppo_params()["gamma"])
    params = cfg.ppo_params()
    pk = {"log_std_init": params.pop("log_std_init"), "net_arch": list(params.pop("net_arch"))}
    return PPO("MultiInputPolicy", venv, seed=0, device="cpu", policy_kwargs=pk, **params), venv


def _cum(stats: pstats.Stats, func) -> float:
    """Cumulative seconds of ``func`` (a Python function) in ``stats`` (0 if never called)."""
    code = func.__code__
    key = (code.co_filename, code.co_firstlineno, code.co_name)
    entry = stats.stats.get(key)
    return 0.0 if entry is None else float(entry[3])


def breakdown(stats: pstats.Stats, total: float) -> dict[str, float]:
    from stable_baselines3 import PPO
    from stable_baselines3.common.policies import ActorCriticPolicy

    from agents.training import ResidualIBVSVectorWrapper
    from occlusion_ibvs_env.vector import OcclusionIBVSVectorEnv
    from safety.vector import PrCBCVectorWrapper

    env = _cum(stats, OcclusionIBVSVectorEnv.step)
    shield = _cum(stats, PrCBCVectorWrapper.step)
    # (the numba dispatcher safety._batch_kernels.project_many has no __code__: found by name)
    solve = sum(v[3] for k, v in stats.stats.items() if k[2] == "project_many")
    out = {
        "rollout env": env,
        "shield build": shield - env - solve,
        "shield solve": solve,
        "IBVS base actions": _cum(stats, ResidualIBVSVectorWrapper.base_actions),
        "policy forward": _cum(stats, ActorCriticPolicy.forward),
        "PPO update": _cum(stats, PPO.train),
    }
    out["other"] = total - sum(out.values())
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("n_envs", nargs="?", type=int, default=16)
    ap.add_argument("steps", nargs="?", type=int, default=16384)
    ap.add_argument("--vec-env", choices=("native", "subproc"), default="native")
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--repeats", type=int, default=1, help="timed learns with --no-profile (median reported)")
    ap.add_argument("--top", type=int, default=0, help="also print the top functions by cumulative time")
    args = ap.parse_args(argv)
    model, venv = build(args.n_envs, args.vec_env)
    model.learn(total_timesteps=2048)  # warm-up: compiles and caches, not timed
    if args.no_profile:
        rates = []
        for r in range(args.repeats):
            t0 = time.perf_counter()
            model.learn(total_timesteps=args.steps, reset_num_timesteps=False)
            rates.append(args.steps / (time.perf_counter() - t0))
            print(f"N={args.n_envs} n_steps={model.n_steps} repeat {r}: {rates[-1]:.0f} steps/s (no profiler)",
                  flush=True)
        venv.close()
        print(f"N={args.n_envs} median {statistics.median(rates):.0f} steps/s over {len(rates)} (no profiler)")
        return
    pr = cProfile.Profile()
    t0 = time.perf_counter()
    pr.enable()
    model.learn(total_timesteps=args.steps, reset_num_timesteps=False)
    pr.disable()
    dt = time.perf_counter() - t0
    venv.close()
    print(f"N={args.n_envs} n_steps={model.n_steps} {args.steps} steps in {dt:.1f}s -> {args.steps / dt:.0f} steps/s"
          " (under cProfile)")
    stats = pstats.Stats(pr)
    if args.vec_env == "native":
        for name, sec in breakdown(stats, dt).items():
            print(f"  {name:18s} {sec:6.2f} s  {100 * sec / dt:5.1f} %")
    if args.top:
        stats.sort_stats("cumulative").print_stats(args.top)


if __name__ == "__main__":
    main()
