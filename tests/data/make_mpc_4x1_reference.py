"""Record the MPC's 4-feature, 1-obstacle outputs (run once on the code before issue 12).

Writes ``mpc_4x1_reference.npz`` beside this file: for each case of :data:`CASES`, along an
8-step closed loop on the kinematic test scene, the observation and the nominal plan of each
step, every QP array (``H, g, C, l, u, lb, ub``) that ``build_qp(observation, nominal)``
returns (``qp/<field>/<step>``), and the solved plan.
``tests/test_agents_mpc_multi.py`` rebuilds the QPs from the recorded inputs and demands
agreement to 1e-12 relative (:data:`QP_RTOL`). Not to the bit: the last bits of numpy's
trigonometric and reduction kernels depend on the SIMD extensions of the CPU it runs on
(AVX-512 or AVX2), so a digest recorded on one machine fails on another although nothing
changed; any change of a formula moves the arrays by far more than 1e-12. (The QP
*solution* is not reproducible to the bit: proxsuite returns plans that differ by ~1e-13
between two identical calls, so a closed loop drifts; the test compares the plans to 1e-5
instead: a cold and a warm solve of one QP differ by up to ~1.5e-6 in a plan entry at
eps_abs = 1e-9.)

Run with the *old* code first on the path, from a checkout of the recording commit with
this file copied into its ``tests/data/`` (so that its ``tests/test_agents_scene.py`` is used)::

    git worktree add /tmp/d2 d2daa2b && cp tests/data/make_mpc_4x1_reference.py /tmp/d2/tests/data/
    PYTHONPATH=/tmp/d2 python /tmp/d2/tests/data/make_mpc_4x1_reference.py && mv /tmp/d2/tests/data/*.npz tests/data/

The shipped file was recorded so, from main d2daa2b (the code before issue 12).
"""

from __future__ import annotations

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
#: The recording commit's defaults, passed explicitly since the defaults changed (2026-12-22:
#: ``R`` 1e-3 -> 3e-4 and ``eps_abs`` 1e-9 -> 1e-10, docs/RESULTS.md "The MPC's slow mode"),
#: so the recorded arrays stay the reference of the same problem.
RECORDED_DEFAULTS = dict(R=1e-3, eps_abs=1e-9)
QP_FIELDS = ("H", "g", "C", "l", "u", "lb", "ub")
STEPS = 8
#: Relative agreement demanded of every rebuilt QP array (module docstring).
QP_RTOL = 1e-12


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


def qp_arrays(ctrl, obs: dict, nominal) -> list[np.ndarray]:
    """Every array of ``ctrl.build_qp(unpack_observation(obs), nominal)``, in :data:`QP_FIELDS` order."""
    qp = ctrl.build_qp(unpack_observation(obs), nominal)
    return [np.array(getattr(qp, f), dtype=float) for f in QP_FIELDS]


def record(kwargs: dict, variant: int) -> dict[str, np.ndarray]:
    """The closed loop's ``obs/<key>`` (STEPS, ...) float32, ``nominal`` (STEPS, N, 6) (NaN
    where the controller had no previous plan), ``plans`` (STEPS, N, 6) and ``qp/<field>/<step>``."""
    scene = scene_for(variant)
    ctrl = MPCController(TWIST_SCALE, DT, **RECORDED_DEFAULTS, **kwargs)
    out: dict[str, list] = {"nominal": [], "plans": []}
    for k in range(STEPS):
        obs = scene.obs()
        for key, value in obs.items():
            out.setdefault(f"obs/{key}", []).append(value)
        nominal = ctrl.shifted_plan()
        for f, arr in zip(QP_FIELDS, qp_arrays(ctrl, obs, nominal), strict=True):
            out[f"qp/{f}/{k}"] = arr
        out["nominal"].append(np.full((ctrl.horizon, 6), np.nan) if nominal is None else nominal)
        a = ctrl.act(obs)
        out["plans"].append(ctrl.last_solution.plan.copy())
        scene.step(a.astype(float) * TWIST_SCALE, DT)
    return {k: np.array(v) if isinstance(v, list) else v for k, v in out.items()}


def main():
    out = {}
    for name, kwargs in CASES.items():
        for variant in (0, 1):
            for key, value in record(kwargs, variant).items():
                out[f"{name}/{variant}/{key}"] = value
    with open(HERE / "mpc_4x1_reference.npz", "wb") as fh:
        np.savez_compressed(fh, **out)


if __name__ == "__main__":
    main()
