"""Does a sphere hit the arm in today's scenes? Count arm-collision episodes (issue 13).

    python tools/arm_collisions.py CONTROLLERS SHIELDS EPISODES [SCENES] [--space camera|joint] [--seed S] [--out PATH]

e.g. ``python tools/arm_collisions.py ibvs,mpc none 20``. For every scene (default: all of
``occlusion_ibvs_env.SCENE_IDS``), controller and shield, runs seeds ``0..EPISODES-1`` of
the evaluation's env and controller (``agents.evaluation.make_env`` / ``make_controller``;
``--space camera``: twist actions, the default; ``--space joint``: joint-rate actions behind
the joint-space shield) on seeds ``S..S+EPISODES-1`` (``--seed``, default 0) and records per
episode: the first step with ``info["collision"]`` (the episode then ends with ``failure ==
"arm_collision"`` unless an earlier failure fires), the capsule that touched, the episode's
smallest ``info["min_clearance_m"]`` and the capsule of that closest approach, the steps where
the shield's collision rows bind (``"collision" in info["safety"]["active"]``, joint space),
and how the arm yields: the largest feature error after the first goal step
(``info["is_success"]``) and the largest camera displacement from its pose at that step.
Prints one line per cell and writes the episodes as JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from agents.evaluation import EvalConfig, make_controller, make_env
from occlusion_ibvs_env import SCENE_IDS


def run_cell(scene: str, controller: str, shield: str, seeds, space: str = "camera") -> list[dict]:
    cfg = EvalConfig(episodes=len(seeds), controller=controller, shield=shield, env_id=scene, workers=1, space=space)
    out = []
    for seed in seeds:
        env = make_env(cfg)
        ctrl = make_controller(cfg, env)
        obs, info = env.reset(seed=seed)
        if hasattr(ctrl, "reset"):
            ctrl.reset()
        names = env.unwrapped.arm_state()["capsules"]["names"]
        closest, closest_capsule = info["min_clearance_m"], None
        first = touched = goal_pose = None
        steps = active = 0
        error_after_goal = moved_after_goal = 0.0
        while True:
            obs, _, terminated, truncated, info = env.step(ctrl.act(obs))
            steps += 1
            per_capsule = info["capsule_clearance_m"].min(axis=1)
            if info["min_clearance_m"] < closest or closest_capsule is None:
                closest, closest_capsule = info["min_clearance_m"], names[int(np.argmin(per_capsule))]
            if info["collision"] and first is None:
                first, touched = steps, names[int(np.argmin(per_capsule))]
            active += int("collision" in info.get("safety", {}).get("active", ()))
            camera = env.unwrapped.camera_pose[:3, 3]
            if goal_pose is None and info["is_success"]:
                goal_pose = camera.copy()
            if goal_pose is not None:
                error_after_goal = max(error_after_goal, float(info["feature_error_px"]))
                moved_after_goal = max(moved_after_goal, float(np.linalg.norm(camera - goal_pose)))
            if terminated or truncated:
                break
        out.append({"seed": seed, "steps": steps, "failure": info["failure"], "collision_step": first,
                    "collision_capsule": touched, "min_clearance_m": float(closest),
                    "closest_capsule": closest_capsule, "collision_active_steps": active,
                    "reached_goal": goal_pose is not None, "max_error_after_goal_px": error_after_goal,
                    "max_camera_move_after_goal_m": moved_after_goal})
        env.close()
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("controllers", help="comma-separated: ibvs, mpc")
    ap.add_argument("shields", help="comma-separated: none, prcbc, ...")
    ap.add_argument("episodes", type=int)
    ap.add_argument("scenes", nargs="?", default=",".join(SCENE_IDS))
    ap.add_argument("--space", default="camera", choices=("camera", "joint"))
    ap.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    ap.add_argument("--out", default="arm_collisions.json")
    args = ap.parse_args(argv)
    res = {}
    for scene in args.scenes.split(","):
        for c in args.controllers.split(","):
            for s in args.shields.split(","):
                t0 = time.time()
                eps = run_cell(scene, c, s, range(args.seed, args.seed + args.episodes), args.space)
                key = f"{scene}|{c}|{s}" + ("|joint" if args.space == "joint" else "")
                res[key] = eps
                hits = sum(e["collision_step"] is not None for e in eps)
                worst = min(eps, key=lambda e: e["min_clearance_m"])
                print(f"{key:42s} collisions {hits}/{len(eps)}  closest {worst['min_clearance_m']:+.4f} m "
                      f"({worst['closest_capsule']}, seed {worst['seed']})  median "
                      f"{np.median([e['min_clearance_m'] for e in eps]):+.4f} m  collision-active steps "
                      f"{sum(e['collision_active_steps'] for e in eps)}  after the goal: error <= "
                      f"{max(e['max_error_after_goal_px'] for e in eps):.0f} px, camera moved <= "
                      f"{max(e['max_camera_move_after_goal_m'] for e in eps):.3f} m  {time.time() - t0:.0f} s",
                      flush=True)
                Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
