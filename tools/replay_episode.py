"""Replay evaluation episodes step by step and show what led to the first occluded step or failure.

    python tools/replay_episode.py SCENE CONTROLLER SEEDS [--space camera|joint] [--shield MODE]
        [--joint-options JSON] [--env-overrides JSON] [--before K] [--json PATH]

e.g. ``python tools/replay_episode.py Block mpc 106`` or ``python tools/replay_episode.py Fast
ibvs 0-19 --space joint``. ``SCENE`` is a short name (``v0``, ``Pass``, ``Block``, ``Fast``,
``Multi``, ``Random``, ``Arm``) or a full id; ``SEEDS`` a comma list with ``a-b`` ranges.
Each episode runs exactly as in ``evaluate.py`` (``agents.evaluation.make_env`` /
``make_controller``, seed ``s``, the shield's defaults plus ``--joint-options``). Per
episode it prints the step count, the occluded and infeasible steps and the failure; for
an episode with an occluded step or a failure it prints the ``--before`` steps before the
first of them and two after, each with: ``Dis`` *before* the step (the state the shield
saw) and after it, the occluded features (3-D truth), whether the shield problem was
feasible, the families in play (joint space), the smallest margin of the shield's own
certificate rows evaluated at the *true* state with the executed twist
(:func:`agents.evaluation.true_certificate_rows`; negative = violated), the solver's
slack, and ``sigma_min`` of the camera Jacobian.

This is how the one "occlusion episode" of Block-v0 at 200 episodes (seed 106) was found
to be occluded at reset, before the shield acted (docs/RESULTS.md, issue 13).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from agents.arm_suite import _short
from agents.evaluation import EvalConfig, make_controller, make_env, true_certificate_rows
from occlusion_ibvs_env import SCENE_IDS


def scene_id(name: str) -> str:
    """A registered id from a short name (``v0``, ``Block``; case-insensitive) or a full id."""
    by_name = {s.lower(): s for s in SCENE_IDS} | {_short(s).lower(): s for s in SCENE_IDS}
    if name.lower() not in by_name:
        raise ValueError(f"unknown scene {name!r}; choose from {sorted(by_name)}")
    return by_name[name.lower()]


def parse_seeds(text: str) -> list[int]:
    """``"3,5-7"`` -> ``[3, 5, 6, 7]``; raises ``ValueError`` naming a bad part."""
    seeds = []
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"bad seed {part!r} in {text!r}: expected N or A-B")
        seeds.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    return seeds


def replay(cfg: EvalConfig, seed: int) -> list[dict]:
    """One episode of ``cfg`` at ``seed``: one record per step (see the module docstring)."""
    env = make_env(cfg)
    controller = make_controller(cfg, env)
    obs, info = env.reset(seed=seed)
    if hasattr(controller, "reset"):
        controller.reset()
    shield = getattr(env, "filter", None) if cfg.shield != "none" else None
    steps = []
    for k in range(10**6):
        action = controller.act(obs)
        rows = true_certificate_rows(env, obs, info, shield) if shield is not None else None
        dis_before = float(info["min_distance_px"])
        obs, _, terminated, truncated, info = env.step(action)
        s = info.get("safety", {})
        margin = float(np.min(rows[0] @ np.asarray(s["twist"]) - rows[1])) if rows is not None else float("nan")
        steps.append({
            "step": k, "dis_before_px": round(dis_before, 3), "dis_after_px": round(float(info["min_distance_px"]), 3),
            "occluded": np.flatnonzero(info["occluded"]).tolist(), "feasible": bool(s.get("feasible", True)),
            "active": list(s.get("active", ())), "true_cert_margin": round(margin, 6),
            "slack": round(float(s.get("slack", 0.0)), 6), "sigma_min": round(float(info["jacobian_sigma_min"]), 4),
            "failure": info["failure"],
        })
        if terminated or truncated:
            break
    env.close()
    return steps


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("controller", help="ibvs | mpc | ppo:PATH")
    ap.add_argument("seeds", help="e.g. 106 or 0-19 or 2,8")
    ap.add_argument("--space", default="camera", choices=("camera", "joint"))
    ap.add_argument("--shield", default="prcbc_robust")
    ap.add_argument("--joint-options", default="{}", help='JSON, e.g. \'{"sigma_floor": null}\'')
    ap.add_argument("--env-overrides", default="{}", help='JSON EnvConfig fields, e.g. \'{"clear_start": false}\'')
    ap.add_argument("--before", type=int, default=8, help="steps shown before the first event (default 8)")
    ap.add_argument("--json", help="write every step of every episode here")
    args = ap.parse_args(argv)
    scene = scene_id(args.scene)
    joint_options = json.loads(args.joint_options)
    params = {"joint_options": joint_options} if joint_options else {}
    env_overrides = json.loads(args.env_overrides)
    out = {}
    for seed in parse_seeds(args.seeds):
        cfg = EvalConfig(episodes=1, seed=seed, controller=args.controller, shield=args.shield, env_id=scene,
                         space=args.space, shield_params=params, env_overrides=env_overrides)
        steps = replay(cfg, seed)
        out[seed] = steps
        occ = [r["step"] for r in steps if r["occluded"]]
        infeasible = sum(not r["feasible"] for r in steps)
        print(f"seed {seed}: {len(steps)} steps, {len(occ)} occluded, {infeasible} infeasible, "
              f"failure {steps[-1]['failure']!r}", flush=True)
        if occ or steps[-1]["failure"]:
            k0 = occ[0] if occ else len(steps) - 1
            for r in steps[max(0, k0 - args.before):k0 + 3]:
                print("   ", r, flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
