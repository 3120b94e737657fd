"""The MPC's closed-loop modes at a scene's goal: how fast it returns along each image direction.

    python tools/mpc_modes.py [--env-id ID] [--R 1e-3 3e-4 1e-4] [--horizon N] [--json PATH]

Near the goal, with no active constraint and the frozen linearisation, the condensed MPC of
``agents.mpc`` is a linear feedback. With ``B`` the horizon's input-to-error map
(``e(k) = e(0) + dt L D sum_{j<k} u(j)``, ``L`` the interaction matrix at the desired features
and depths, ``D`` the twist scale) and ``E = 1 (x) I``, the cost
``sum_k e(k)^T Q e(k) + sum_k u(k)^T D R D u(k)`` (``Q = F = I``, the defaults) is minimised by
``u = -(B^T B + I (x) D R D)^{-1} B^T E e(0)``; its first block is ``u(0) = K e(0)``, and the
error evolves as ``e(k+1) = (I + dt L D K) e(k)``. Along a left singular vector of ``L``
with singular value ``s`` the error's weight against the input's goes as ``(dt s)^2``
against ``R``: a direction with small ``s`` is slow when ``R`` is not small against
``(dt s)^2``.

The script builds that map independently of ``MPCController`` (numpy only), prints the
singular values of ``L`` at the goal and, for each ``R``, the three slowest closed-loop
eigenvalue moduli and the steps each takes to halve the error. On ``OcclusionIBVS-v0`` the
two weakest directions (``s = 0.046``: a sideways translation against a rotation about the
other image axis, the classic ambiguity of a planar pattern seen head-on) halve in 86 steps
at ``R = 1e-3``, longer than the 50-step hold window, and in 27 steps at ``R = 3e-4``
(docs/RESULTS.md, "The MPC's slow mode").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import numpy as np

import occlusion_ibvs_env  # noqa: F401  (registers the ids)
from ibvs_geometry import interaction_matrix_stack


def closed_loop_modes(L: np.ndarray, dt: float, twist_scale: np.ndarray, R: float, horizon: int) -> np.ndarray:
    """Closed-loop eigenvalue moduli of the unconstrained frozen MPC at ``L``, largest first."""
    m, N = L.shape[0], horizon
    D = np.diag(twist_scale)
    B = np.zeros((N * m, N * 6))
    for k in range(N):
        for j in range(k + 1):
            B[k * m:(k + 1) * m, j * 6:(j + 1) * 6] = dt * L @ D
    E = np.tile(np.eye(m), (N, 1))
    H = B.T @ B + np.kron(np.eye(N), R * D @ D)
    K = -np.linalg.solve(H, B.T @ E)[:6]
    return np.sort(np.abs(np.linalg.eigvals(np.eye(m) + dt * L @ D @ K)))[::-1]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env-id", default="OcclusionIBVS-v0")
    p.add_argument("--R", type=float, nargs="+", default=[1e-3, 3e-4, 1e-4])
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    env = gym.make(args.env_id).unwrapped
    obs, _ = env.reset(seed=0)
    ctx = env.safety_context()
    L = interaction_matrix_stack(obs["desired_features"].astype(float).reshape(-1, 2), env.desired_depths)
    env.close()
    sv = np.linalg.svd(L, compute_uv=False)
    out = {"env_id": args.env_id, "dt": ctx["dt"], "horizon": args.horizon, "singular_values": sv.tolist(), "R": {}}
    print(f"{args.env_id}: dt = {ctx['dt']} s, singular values of L at the goal: {np.round(sv, 3)}")
    for R in args.R:
        ev = closed_loop_modes(L, ctx["dt"], np.asarray(ctx["twist_scale"], float), R, args.horizon)
        slow = ev[ev < 1.0 - 1e-12][:3]
        halve = np.log(0.5) / np.log(slow)
        out["R"][repr(R)] = {"slowest": slow.tolist(), "steps_to_halve": halve.tolist()}
        print(f"  R = {R:g}: slowest |eigenvalue| {np.round(slow, 4)}, steps to halve {np.round(halve, 1)}")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
