"""Record the MPC's 4-feature, 1-obstacle outputs (run once on the code before issue 12).

Writes ``mpc_4x1_reference.npz`` beside this file: for each case of :data:`CASES`, the plans of
an 8-step closed loop on the kinematic test scene, and the SHA-256 of the bytes of every QP array
(``H, g, C, l, u, lb, ub``) built at each step. ``tests/test_agents_mpc_multi.py`` rebuilds them
and demands equality to the bit.

    PYTHONPATH=$PWD python tests/data/make_mpc_4x1_reference.py
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from agents import MPCController  # noqa: E402
from agents.base import unpack_observation  # noqa: E402
from test_agents_scene import DT, TWIST_SCALE, default_scene  # noqa: E402

CASES = {
    "frozen": dict(linearization="frozen"),
    "relinearize": dict(linearization="relinearize"),
    "frozen_cbf": dict(linearization="frozen", occlusion_constraints=True),
    "relinearize_cbf_sqp3": dict(linearization="relinearize", occlusion_constraints=True, sqp_iterations=3),
    "relinearize_cbf_cone": dict(linearization="relinearize", occlusion_constraints=True, radius_model="cone"),
    "frozen_cbf_cone": dict(linearization="frozen", occlusion_constraints=True, radius_model="cone", cbf_gamma=2.5),
}
QP_FIELDS = ("H", "g", "C", "l", "u", "lb", "ub")
STEPS = 8


def scene_for(step_variant: int):
    """A scene whose static obstacle sits near feature 0's line of sight (variant 0) or one
    whose obstacle is behind the camera for the whole loop (variant 1)."""
    scene = default_scene(step_variant)
    if step_variant == 0:
        T = scene.T_wc
        P = scene.points_cam()[0]
        C_cam = 0.3 * P / np.linalg.norm(P) + np.array([0.012, -0.004, 0.0])
        scene.place_obstacle(T[:3, :3] @ C_cam + T[:3, 3], 0.01)
    else:
        scene.obstacle_center = np.array([0.2, -0.1])
        scene.obstacle_depth = -0.2
        scene.obstacle_radius = 0.05
    return scene


def digest(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    return hashlib.sha256(a.dtype.str.encode() + str(a.shape).encode() + a.tobytes()).hexdigest()


def record(kwargs: dict, variant: int):
    """``(plans (STEPS, N, 6), actions (STEPS, 6) float32, digests [STEPS][len(QP_FIELDS)])``."""
    scene = scene_for(variant)
    ctrl = MPCController(TWIST_SCALE, DT, **kwargs)
    plans, actions, digests = [], [], []
    for _ in range(STEPS):
        obs = scene.obs()
        d = unpack_observation(obs)
        nominal = ctrl.shifted_plan()
        qp = ctrl.build_qp(d, nominal)
        digests.append([digest(getattr(qp, f)) for f in QP_FIELDS])
        a = ctrl.act(obs)
        plans.append(ctrl.last_solution.plan.copy())
        actions.append(a)
        scene.step(a.astype(float) * TWIST_SCALE, DT)
    return np.array(plans), np.array(actions), np.array(digests)


def main():
    out = {}
    for name, kwargs in CASES.items():
        for variant in (0, 1):
            plans, actions, digests = record(kwargs, variant)
            out[f"{name}/{variant}/plans"] = plans
            out[f"{name}/{variant}/actions"] = actions
            out[f"{name}/{variant}/digests"] = digests
    with open(HERE / "mpc_4x1_reference.npz", "wb") as fh:
        np.savez_compressed(fh, **out)


if __name__ == "__main__":
    main()
