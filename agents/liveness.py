"""Can *any* controller hold the goal without an occlusion? A per-seed geometric cap.

Held success (:func:`agents.evaluation.liveness_metrics`) asks for a true mean feature
error of at most ``tol_px`` (5 px) at each of the last ``hold_steps`` (50) steps; an
occlusion-free episode asks that no line of sight from the camera centre to a feature
point meets a sphere (:func:`ibvs_geometry.segment_sphere_occluded`, the env's ground
truth). This module decides, per seed and per step of that window, whether both can hold
at once, for any camera pose, using only what does not depend on the controller.

**The obstacle's path does not depend on the controller.** ``OcclusionIBVSEnv.reset``
draws the start pose and every sphere's jitter from ``np_random``; ``step`` then moves each
sphere by ``MovingSphere.step(dt)`` (no action enters) and draws exactly ``2 n + 2 M``
normal samples of measurement noise per step, whatever the action. So the spheres' world
positions at step ``k`` and the whole RNG stream are functions of the seed alone
(``tests/test_liveness_cap.py`` runs the env with different action sequences and compares
both). :func:`obstacle_path` replays the path from a reset without stepping the env.

**Occlusion depends on the camera centre only.** Feature ``i`` is occluded from centre
``c`` iff ``dist(O, [c, P_i]) < R`` (sphere centre ``O``, radius ``R``, world point
``P_i``); the camera's orientation plays no part. So the question is: which camera *centres*
admit an orientation with mean error at most ``tol_px``?

**The goal pose alone does not suffice.** Moving the centre sideways by ``a`` and turning
the camera back to the target cancels the image motion to first order (translation moves a
feature by ``-a/Z``, the rotation by ``-(1 + x^2) w``; with every feature near the axis
and at one depth the two nearly cancel): on ``OcclusionIBVS-v0``'s 0.16 m target at 0.5 m,
a centre 9 cm to the side still has a pose with a mean error below 5 px
(``tolerance_centres``), while the sphere's radius is 2.5 cm. A controller may therefore
hold the goal *and* dodge a sphere that crosses the goal pose's own lines of sight, and a
step where the goal pose is occluded is not by itself a step where holding is impossible.

What is computed, per step ``k`` of the window:

* ``goal_occluded``: the goal pose's own lines of sight meet the sphere (a camera standing
  still at the goal is occluded).
* ``witness``: some candidate centre ``c`` of a grid around the goal centre, with a
  rotation that gives a true mean error at most ``tol_px`` (evaluated, not assumed), has all
  its lines of sight clear. A witness is an explicit pose: it proves the step is not a
  geometric obstruction.
* ``blocked``: a certificate that *every* pose within the tolerance is occluded: some
  feature has ``dist(O, [c*, P_i]) + r_tol < R``, where ``r_tol`` bounds ``||c - c*||`` over
  the tolerance set. This uses that ``c -> dist(O, [c, P])`` is 1-Lipschitz (the point
  ``c* + t (P - c*)`` of one segment is ``(1 - t) ||c - c*||`` from the point ``c + t (P - c)``
  of the other). ``r_tol`` is the largest distance from ``c*`` of a grid centre inside the
  tolerance plus one grid diagonal (the grid reaches beyond the tolerance set in every
  direction, checked); it is a numerical bound, not a proof, and it is large (about 9 cm),
  so ``blocked`` is rare.

A seed is ``possible`` unless some window step is ``blocked``; the count of possible seeds
is an upper bound on held, occlusion-free success of any controller (it ignores the arm's
reach and speed between steps, so it may be loose, never too low). ``still_ok`` seeds are
those whose goal pose is clear on every window step: there a camera held still at the goal
would do. ``max_dodge_m`` is the largest, over the window, of the smallest witness
displacement from the goal centre (how far a controller must move, within the tolerance).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass

import numpy as np

from ibvs_geometry import segment_sphere_occluded

#: Grid of candidate camera centres around the goal centre, in the goal camera's axes (m).
GRID_LATERAL_M = 0.12
GRID_AXIAL_M = 0.03
GRID_STEP_M = 0.005


def _rotations(rv: np.ndarray) -> np.ndarray:
    """Rodrigues on a batch: ``(K, 3)`` rotation vectors -> ``(K, 3, 3)`` matrices."""
    rv = np.asarray(rv, float).reshape(-1, 3)
    th = np.linalg.norm(rv, axis=1)
    k = rv / np.where(th > 1e-15, th, 1.0)[:, None]
    K = np.zeros((len(rv), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - K.transpose(0, 2, 1)
    s, c = np.sin(th)[:, None, None], (1.0 - np.cos(th))[:, None, None]
    return np.eye(3)[None] + s * K + c * K @ K


def mean_errors_px(points_w: np.ndarray, desired: np.ndarray, centres: np.ndarray, R_wc: np.ndarray,
                   focal_px: float) -> np.ndarray:
    """True mean feature error (px) of cameras at ``centres`` ``(K, 3)`` with orientations
    ``R_wc`` ``(K, 3, 3)``: the env's ``info["feature_error_px"]``, the mean over features of
    ``f ||s_i - s_i*||``, ``s = (X/Z, Y/Z)`` in the camera frame; ``inf`` where a point is not
    at least 1 mm in front of the camera."""
    P = np.einsum("kni,kij->knj", points_w[None] - centres[:, None], R_wc)
    ok = (P[..., 2] > 1e-3).all(axis=1)
    d = P[..., :2] / np.where(P[..., 2:3] > 1e-3, P[..., 2:3], 1.0) - desired[None]
    err = focal_px * np.sqrt((d * d).sum(-1)).mean(axis=1)
    return np.where(ok, err, np.inf)


def best_orientations(points_w, desired, centres, R_goal, iterations: int = 12):
    """An orientation per centre with a small feature error: Gauss-Newton on the squared
    residuals ``s(R) - s*`` from the goal's orientation, with the rotational columns of the
    point interaction matrix as the Jacobian (a camera-frame rotation ``w`` moves a feature
    by ``[xy, -(1 + x^2), y; 1 + y^2, -xy, -x] w``; ``R <- R exp([w]x)``).

    The error of the returned pose is evaluated exactly by :func:`mean_errors_px`, so it is
    an upper bound on the best error at that centre.
    """
    Kc = len(centres)
    R = np.broadcast_to(R_goal, (Kc, 3, 3)).copy()
    for _ in range(iterations):
        P = np.einsum("kni,kij->knj", points_w[None] - centres[:, None], R)
        x, y = P[..., 0] / P[..., 2], P[..., 1] / P[..., 2]
        r = np.stack([x - desired[None, :, 0], y - desired[None, :, 1]], axis=-1).reshape(Kc, -1)
        J = np.empty((Kc, x.shape[1], 2, 3))
        J[..., 0, 0], J[..., 0, 1], J[..., 0, 2] = x * y, -(1.0 + x * x), y
        J[..., 1, 0], J[..., 1, 1], J[..., 1, 2] = 1.0 + y * y, -x * y, -x
        J = J.reshape(Kc, -1, 3)
        w = np.linalg.solve(np.einsum("kai,kaj->kij", J, J), -np.einsum("kai,ka->ki", J, r)[..., None])[..., 0]
        R = R @ _rotations(w)
    return R


@dataclass(frozen=True)
class ToleranceSet:
    """Candidate camera centres (world, ``(K, 3)``) with a pose within ``tol_px``, their
    errors, the goal centre and ``r_tol`` (module docstring)."""

    centres: np.ndarray
    errors_px: np.ndarray
    goal_centre: np.ndarray
    r_tol: float
    tol_px: float


def tolerance_centres(points_w, desired, T_goal, focal_px, tol_px=5.0, lateral=GRID_LATERAL_M,
                      axial=GRID_AXIAL_M, step=GRID_STEP_M) -> ToleranceSet:
    """The grid centres around the goal (goal camera axes: ``+-lateral`` in x, y, ``+-axial``
    in z, spacing ``step``) that have an orientation (:func:`best_orientations`) with a mean
    error at most ``tol_px``.

    Raises:
        ValueError: if a centre inside the tolerance lies on the grid's boundary (the grid
            would not enclose the tolerance set, and ``r_tol`` would not bound it).
    """
    c0, R0 = T_goal[:3, 3], T_goal[:3, :3]
    xs = np.arange(-lateral, lateral + 1e-12, step)
    zs = np.arange(-axial, axial + 1e-12, step)
    X, Y, Z = np.meshgrid(xs, xs, zs, indexing="ij")
    local = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    centres = c0 + local @ R0.T
    R = best_orientations(points_w, desired, centres, R0)
    err = mean_errors_px(points_w, desired, centres, R, focal_px)
    inside = err <= tol_px
    edge = (np.isclose(np.abs(local[:, 0]), xs[-1]) | np.isclose(np.abs(local[:, 1]), xs[-1])
            | np.isclose(np.abs(local[:, 2]), zs[-1]))
    if np.any(inside & edge):
        hit = local[np.flatnonzero(inside & edge)[0]]
        raise ValueError(f"tolerance_centres: the {tol_px} px tolerance set reaches the grid's boundary at "
                         f"{hit.tolist()} (goal camera axes, m); enlarge lateral={lateral} / axial={axial}")
    r_tol = float(np.linalg.norm(local[inside], axis=1).max()) + step * np.sqrt(3.0)
    return ToleranceSet(centres[inside], err[inside], c0.copy(), r_tol, float(tol_px))


def obstacle_path(env, seed: int, steps: int):
    """World centres ``(steps + 1, M, 3)`` of every sphere after ``0..steps`` env steps of the
    episode reset with ``seed``, replayed on copies of the spheres (the env is reset, not
    stepped), with ``radii (M,)`` and ``present (M,)``."""
    import copy

    u = env.unwrapped
    u.reset(seed=seed)
    spheres = [copy.deepcopy(s) for s in u.obstacles]
    path = np.empty((steps + 1, len(spheres), 3))
    path[0] = [s.position for s in spheres]
    for k in range(1, steps + 1):
        for s in spheres:
            s.step(u.dt)
        path[k] = [s.position for s in spheres]
    return path, np.array([s.radius for s in spheres]), u.obstacle_present.copy()


def _segment_distance(centres: np.ndarray, points: np.ndarray, O: np.ndarray) -> np.ndarray:
    """``dist(O, [c, P_i])`` for every centre ``c`` (``(K, 3)``) and point: ``(K, n)``."""
    d = points[None, :, :] - centres[:, None, :]  # c -> P
    w = O[None, None, :] - centres[:, None, :]
    t = np.clip((d * w).sum(-1) / (d * d).sum(-1), 0.0, 1.0)
    r = t[..., None] * d - w
    return np.sqrt((r * r).sum(-1))


def certified_blocked(tol: ToleranceSet, points_w: np.ndarray, O: np.ndarray, R: float) -> bool:
    """Every camera centre within ``tol.r_tol`` of the goal centre is occluded by the sphere
    ``(O, R)``: some feature has ``dist(O, [c*, P_i]) + r_tol < R`` (module docstring)."""
    d = _segment_distance(tol.goal_centre[None], points_w, O)[0]
    return bool(np.any(d + tol.r_tol < R))


def clear_centres(tol: ToleranceSet, points_w: np.ndarray, O: np.ndarray, R: float) -> np.ndarray:
    """``(K,)`` bools: the tolerance centres whose every line of sight misses the sphere ``(O, R)``."""
    return (_segment_distance(tol.centres, points_w, O) >= R).all(axis=1)


def seed_cap(env, seed: int, tol: ToleranceSet, hold_steps: int = 50) -> dict:
    """The window's verdict for one seed (module docstring): ``possible``, ``still_ok``,
    the goal-occluded steps, the steps without a witness, the ``blocked`` steps and
    ``max_dodge_m``."""
    u = env.unwrapped
    T = int(u.config.max_steps)
    path, radii, present = obstacle_path(env, seed, T)
    window = range(max(1, T - hold_steps + 1), T + 1)
    pts = u.target_world
    c0 = tol.goal_centre
    goal_occ, no_witness, blocked = [], [], []
    dodge = 0.0
    dist_goal = np.linalg.norm(tol.centres - c0, axis=1)
    for k in window:
        clear = np.ones(len(tol.centres), bool)
        occ_goal = False
        blk = False
        for o in np.flatnonzero(present):
            O, R = path[k, o], radii[o]
            # the env's own test at the goal centre (any frame centred there: the same segments)
            if segment_sphere_occluded(pts - c0, O - c0, R).any():
                occ_goal = True
            blk = blk or certified_blocked(tol, pts, O, R)
            clear &= clear_centres(tol, pts, O, R)
        if occ_goal:
            goal_occ.append(k)
        if blk:
            blocked.append(k)
        if not clear.any():
            no_witness.append(k)
        else:
            dodge = max(dodge, float(dist_goal[clear].min()))
    return {"seed": seed, "possible": not blocked, "still_ok": not goal_occ, "witness_every_step": not no_witness,
            "goal_occluded_steps": goal_occ, "no_witness_steps": no_witness, "blocked_steps": blocked,
            "max_dodge_m": dodge}


def shield_refuses_still_goal(env_id: str, seed: int, shield: str = "prcbc_robust", hold_steps: int = 50,
                              shield_params: dict | None = None, env_config: str | None = None) -> list[int]:
    """The window steps at which ``shield`` changes a zero twist of a camera held at the goal.

    Not a geometric cap: the shield's own verdict. The env is reset with ``seed``, its camera
    parked at the goal pose (joint angles set, no RNG drawn), and stepped with zero twists;
    before each step the wrapper's filter is asked about a zero reference on the latest
    observation (its noise is the episode's: the stream does not depend on the camera), and
    its twist is *not* executed, so the camera stays at the goal. The shield's verdicts are
    on noisy measurements, so they are the episode's own draws, not an expectation. A refusal at step ``k``
    means a still camera at the goal is not in the shield's certified set then; a controller
    behind this shield must move (the drift standoff of docs/RESULTS.md section 4 or a true
    crossing), and holds the goal only if that motion stays within the tolerance.
    """
    import gymnasium as gym

    import occlusion_ibvs_env  # noqa: F401
    from safety import PrCBCSafetyWrapper

    env = PrCBCSafetyWrapper(gym.make(env_id, config=env_config), mode=shield, **(shield_params or {}))
    obs, _ = env.reset(seed=seed)
    u = env.unwrapped
    u._q = u._q_desired.copy()
    u._set_kinematics(u._q)
    # the reset observation (start pose) is used for step 1 only, far outside the window;
    # observing again here would draw noise and shift the episode's stream by one step
    T = int(u.config.max_steps)
    refused = []
    for k in range(1, T + 1):
        env._last_obs = obs
        env.action(np.zeros(6))
        if k > T - hold_steps and env._last_result.intervened:
            refused.append(k)
        obs, _, term, trunc, _ = u.step(np.zeros(6))
        if term or trunc:
            break
    env.close()
    return refused


def goal_tolerance_set(env, tol_px: float = 5.0) -> ToleranceSet:
    """:func:`tolerance_centres` of ``env``'s goal pose and target (after a reset)."""
    u = env.unwrapped
    desired = u.camera.to_camera(u._T_desired, u.target_world)
    desired = desired[:, :2] / desired[:, 2:3]
    return tolerance_centres(u.target_world, desired, u._T_desired, u.camera.focal_px, tol_px)


def cap_report(env_id: str, seeds, hold_steps: int = 50, tol_px: float = 5.0, env_config: str | None = None) -> dict:
    """:func:`seed_cap` for every seed of ``env_id`` and the totals.

    The tolerance set is computed once, after the first seed's reset; a scene that draws its
    target per reset (``OcclusionIBVS-Random-v0``) is refused.
    """
    import gymnasium as gym

    import occlusion_ibvs_env  # noqa: F401

    if "Random" in env_id:
        raise ValueError(f"cap_report: {env_id} draws its target per reset; the tolerance set is per seed there")
    env = gym.make(env_id, config=env_config)
    seeds = list(seeds)
    env.unwrapped.reset(seed=seeds[0])
    tol = goal_tolerance_set(env, tol_px)
    rows = [seed_cap(env, s, tol, hold_steps) for s in seeds]
    env.close()
    return {
        "env_id": env_id, "seeds": seeds, "hold_steps": hold_steps, "tol_px": tol_px,
        "tolerance_centres": int(len(tol.centres)), "r_tol_m": tol.r_tol,
        "possible": sum(r["possible"] for r in rows), "still_ok": sum(r["still_ok"] for r in rows),
        "witness_every_step": sum(r["witness_every_step"] for r in rows),
        "goal_occluded_seeds": [r["seed"] for r in rows if not r["still_ok"]],
        "rows": rows,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Per-seed geometric cap on held, occlusion-free success (agents.liveness).")
    p.add_argument("--env-id", default="OcclusionIBVS-v0")
    p.add_argument("--env-config", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--hold-steps", type=int, default=50)
    p.add_argument("--tol-px", type=float, default=5.0)
    p.add_argument("--shield", default=None, help="also list the window steps where this shield mode refuses a "
                   "still camera at the goal (shield_refuses_still_goal); not part of the cap")
    p.add_argument("--json", default=None, help="write the report here")
    a = p.parse_args(argv)
    rep = cap_report(a.env_id, range(a.seed, a.seed + a.episodes), a.hold_steps, a.tol_px, a.env_config)
    if a.shield:
        for r in rep["rows"]:
            r["shield_refuses_still_steps"] = shield_refuses_still_goal(a.env_id, r["seed"], a.shield, a.hold_steps,
                                                                        env_config=a.env_config)
        rep["shield"] = a.shield
        rep["shield_refuses_still_seeds"] = [r["seed"] for r in rep["rows"] if r["shield_refuses_still_steps"]]
    print(f"{a.env_id}: seeds {a.seed}-{a.seed + a.episodes - 1}, last {a.hold_steps} steps, {a.tol_px} px")
    print(f"  tolerance set: {rep['tolerance_centres']} grid centres, r_tol = {rep['r_tol_m']:.3f} m")
    print(f"  possible (no step certified blocked): {rep['possible']}/{a.episodes}")
    print(f"  a clear pose within the tolerance found on every step: {rep['witness_every_step']}/{a.episodes}")
    print(f"  goal pose clear on every step (a still camera would do): {rep['still_ok']}/{a.episodes}")
    for r in rep["rows"]:
        if not r["still_ok"] or not r["witness_every_step"]:
            g = r["goal_occluded_steps"]
            print(f"  seed {r['seed']}: goal occluded on {len(g)} steps ({g[0]}-{g[-1]}), "
                  f"no witness on {len(r['no_witness_steps'])}, blocked on {len(r['blocked_steps'])}, "
                  f"dodge {100 * r['max_dodge_m']:.1f} cm")
    if a.shield:
        refused = rep["shield_refuses_still_seeds"]
        print(f"  {a.shield} refuses a still camera at the goal on some window step in {len(refused)} seeds: "
              f"{refused}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rep, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
