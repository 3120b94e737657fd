"""Does a sphere hit the arm in today's scenes? Count arm-collision episodes (issue 13).

    python tools/arm_collisions.py CONTROLLERS SHIELDS EPISODES [SCENES] [--out PATH]

e.g. ``python tools/arm_collisions.py ibvs,mpc none 20``. For every scene (default: all of
``occlusion_ibvs_env.SCENE_IDS``), controller and shield, runs seeds ``0..EPISODES-1`` of
the evaluation's env and controller (``agents.evaluation.make_env`` / ``make_controller``,
twist actions) and records per episode: the first step with ``info["collision"]`` (the
episode then ends with ``failure == "arm_collision"`` unless an earlier failure fires), the
capsule that touched, the episode's smallest ``info["min_clearance_m"]`` and the capsule
of that closest approach. Prints one line per cell and writes the episodes as JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from agents.evaluation import EvalConfig, make_controller, make_env
from occlusion_ibvs_env import SCENE_IDS


def run_cell(scene: str, controller: str, shield: str, seeds) -> list[dict]:
    cfg = EvalConfig(episodes=len(seeds), controller=controller, shield=shield, env_id=scene, workers=1)
    out = []
    for seed in seeds:
        env = make_env(cfg)
        ctrl = make_controller(cfg, env)
        obs, info = env.reset(seed=seed)
        if hasattr(ctrl, "reset"):
            ctrl.reset()
        names = env.unwrapped.arm_state()["capsules"]["names"]
        closest, closest_capsule = info["min_clearance_m"], None
        first = touched = None
        steps = 0
        while True:
            obs, _, terminated, truncated, info = env.step(ctrl.act(obs))
            steps += 1
            per_capsule = info["capsule_clearance_m"].min(axis=1)
            if info["min_clearance_m"] < closest or closest_capsule is None:
                closest, closest_capsule = info["min_clearance_m"], names[int(np.argmin(per_capsule))]
            if info["collision"] and first is None:
                first, touched = steps, names[int(np.argmin(per_capsule))]
            if terminated or truncated:
                break
        out.append({"seed": seed, "steps": steps, "failure": info["failure"], "collision_step": first,
                    "collision_capsule": touched, "min_clearance_m": float(closest),
                    "closest_capsule": closest_capsule})
        env.close()
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("controllers", help="comma-separated: ibvs, mpc")
    ap.add_argument("shields", help="comma-separated: none, prcbc, ...")
    ap.add_argument("episodes", type=int)
    ap.add_argument("scenes", nargs="?", default=",".join(SCENE_IDS))
    ap.add_argument("--out", default="arm_collisions.json")
    args = ap.parse_args(argv)
    res = {}
    for scene in args.scenes.split(","):
        for c in args.controllers.split(","):
            for s in args.shields.split(","):
                t0 = time.time()
                eps = run_cell(scene, c, s, range(args.episodes))
                key = f"{scene}|{c}|{s}"
                res[key] = eps
                hits = sum(e["collision_step"] is not None for e in eps)
                worst = min(eps, key=lambda e: e["min_clearance_m"])
                print(f"{key:42s} collisions {hits}/{len(eps)}  closest {worst['min_clearance_m']:+.4f} m "
                      f"({worst['closest_capsule']}, seed {worst['seed']})  median "
                      f"{np.median([e['min_clearance_m'] for e in eps]):+.4f} m  {time.time() - t0:.0f} s", flush=True)
                Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
