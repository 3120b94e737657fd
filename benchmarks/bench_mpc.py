"""Median solve time of :class:`agents.MPCController` (N = 10 by default), written to JSON.

Two measurements per configuration, on seeded random kinematic scenes (a 0.2 m square
target, camera 0.6-0.8 m away, random offsets and rotations, obstacles placed near the
features so the occlusion rows matter). ``--scene 4x1`` (default): the square's 4 corners
and one sphere; ``--scene 9x3``: a 3 x 3 grid on the square (9 features) and three spheres,
each near the line of sight of another random feature (the QP then has 9 x 3 = 27 occlusion
rows per horizon step instead of 4). The 4x1 scenes are drawn exactly as before issue 12.

``closed_loop``
    the time of each ``act`` call along closed-loop episodes (the real use: warm start
    from the previous step, persistent proxsuite workspace). ``qp_s`` is the QP build +
    solve time (``MPCSolution.solve_time_s``); ``act_s`` adds observation parsing.
``cold``
    one ``act`` on a fresh controller per random state: the first step of an episode.

Usage::

    python benchmarks/bench_mpc.py [--scene 4x1|9x3] [--horizon 10] [--episodes 10] [--steps 40]
                                   [--seed 0] [--out benchmarks/results/mpc.json (mpc_9x3.json)]

The machine matters: the JSON records the platform and the CPU count.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents import MPCController  # noqa: E402
from ibvs_geometry import project_points  # noqa: E402

TWIST_SCALE = np.array([0.25, 0.25, 0.25, 0.6, 0.6, 0.6])
DT = 0.05
TARGET = np.array([[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]])
GRID_9 = np.array([[x, y, 0.0] for y in (-0.1, 0.0, 0.1) for x in (-0.1, 0.0, 0.1)])
#: scene name -> (target points, number of spheres)
SCENES = {"4x1": (TARGET, 1), "9x3": (GRID_9, 3)}

CONFIGS = {
    "frozen": dict(linearization="frozen"),
    "relinearize": dict(linearization="relinearize"),
    "relinearize_sqp3": dict(linearization="relinearize", sqp_iterations=3),
    "frozen_occlusion": dict(linearization="frozen", occlusion_constraints=True),
    "relinearize_occlusion": dict(linearization="relinearize", occlusion_constraints=True),
}


def _hat(V):
    v, w = V[:3], V[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    M[:3, 3] = v
    return M


def _pose(pos, rotvec):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = pos
    return T


class Scene:
    """Static target and static spherical obstacles seen by a free camera (exact SE(3) motion)."""

    def __init__(self, rng: np.random.Generator, scene: str = "4x1"):
        self.points, n_obstacles = SCENES[scene]
        self.T = _pose([*rng.uniform(-0.1, 0.1, 2), -rng.uniform(0.6, 0.8)], rng.uniform(-0.3, 0.3, 3))
        T_des = _pose([0, 0, -0.5], [0, 0, 0])
        self.s_des = self._view(T_des)[0]
        # Each obstacle on the line of sight of a random feature, 0.2-0.3 m from the start
        # camera, shifted sideways so it starts clear of the feature.
        self.obs_w = []
        for _ in range(n_obstacles):
            i = rng.integers(len(self.points))
            P = self._cam(self.T)[i]
            C = P / np.linalg.norm(P) * rng.uniform(0.2, 0.3) + np.r_[rng.normal(0, 0.02, 2), 0.0]
            self.obs_w.append(self.T[:3, :3] @ C + self.T[:3, 3])
        self.R = 0.01

    def _cam(self, T):
        Tcw = np.linalg.inv(T)
        return self.points @ Tcw[:3, :3].T + Tcw[:3, 3]

    def _view(self, T):
        P = self._cam(T)
        return project_points(P).reshape(-1), P[:, 2]

    def obs(self):
        s, z = self._view(self.T)
        Tcw = np.linalg.inv(self.T)
        C = np.array([Tcw[:3, :3] @ c + Tcw[:3, 3] for c in self.obs_w])
        return {
            "features": s.astype(np.float32),
            "desired_features": self.s_des.astype(np.float32),
            "feature_depths": z.astype(np.float32),
            "obstacle_center": (C[:, :2] / C[:, 2:]).reshape(-1).astype(np.float32),
            "obstacle_depth": C[:, 2].astype(np.float32),
            "obstacle_radius": (self.R / C[:, 2]).astype(np.float32),
        }

    def step(self, action):
        self.T = self.T @ expm(DT * _hat(action.astype(float) * TWIST_SCALE))


def _stats(x):
    x = np.asarray(x)
    return {"median_us": float(np.median(x) * 1e6), "p90_us": float(np.percentile(x, 90) * 1e6),
            "max_us": float(np.max(x) * 1e6), "n": int(x.size)}


def bench(name, kwargs, horizon, episodes, steps, seed, scene="4x1"):
    qp_t, act_t, cold_t, fallbacks, iters = [], [], [], 0, []
    for ep in range(episodes):
        world = Scene(np.random.default_rng([seed, ep]), scene)
        ctrl = MPCController(TWIST_SCALE, DT, horizon=horizon, **kwargs)
        for k in range(steps):
            o = world.obs()
            t0 = time.perf_counter()
            a = ctrl.act(o)
            dt = time.perf_counter() - t0
            if k > 0:  # step 0 is the cold start, counted below
                act_t.append(dt)
                if ctrl.last_solution is not None:
                    qp_t.append(ctrl.last_solution.solve_time_s)
                    iters.append(ctrl.last_solution.qp_iterations)
            world.step(a)
        fallbacks += ctrl.n_fallbacks
    for ep in range(episodes * 5):
        world = Scene(np.random.default_rng([seed, 1000 + ep]), scene)
        ctrl = MPCController(TWIST_SCALE, DT, horizon=horizon, **kwargs)
        o = world.obs()
        t0 = time.perf_counter()
        ctrl.act(o)
        cold_t.append(time.perf_counter() - t0)
        fallbacks += ctrl.n_fallbacks
    return {
        "kwargs": kwargs,
        "closed_loop": {"qp_s": _stats(qp_t), "act_s": _stats(act_t), "qp_iterations_median": float(np.median(iters))},
        "cold": {"act_s": _stats(cold_t)},
        "fallbacks": int(fallbacks),
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="4x1", choices=list(SCENES))
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--configs", nargs="*", default=list(CONFIGS), choices=list(CONFIGS))
    p.add_argument("--out", type=Path, default=None,
                   help="default benchmarks/results/mpc.json (4x1) or mpc_<scene>.json")
    args = p.parse_args(argv)
    if args.out is None:
        name = "mpc.json" if args.scene == "4x1" else f"mpc_{args.scene}.json"
        args.out = Path(__file__).resolve().parent / "results" / name
    results = {}
    for name in args.configs:
        bench(name, CONFIGS[name], args.horizon, 1, 3, args.seed, args.scene)  # warm up imports and caches
        results[name] = bench(name, CONFIGS[name], args.horizon, args.episodes, args.steps, args.seed, args.scene)
        r = results[name]
        print(f"{name:24s} closed-loop median qp {r['closed_loop']['qp_s']['median_us']:8.1f} us, "
              f"act {r['closed_loop']['act_s']['median_us']:8.1f} us; cold act "
              f"{r['cold']['act_s']['median_us']:8.1f} us; fallbacks {r['fallbacks']}")
    out = {
        "scene": args.scene, "horizon": args.horizon, "dt": DT, "episodes": args.episodes, "steps": args.steps,
        "seed": args.seed,
        "command": " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:])),
        "platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count(),
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
