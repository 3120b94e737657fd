"""agents.liveness: the per-seed geometric cap on held, occlusion-free success.

The references are the env itself (its spheres, its RNG, its ``info["occluded"]`` with the
camera parked at the goal) and ibvs_geometry's projection and occlusion test, not the
module's own distance and error functions."""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401
from agents.liveness import (
    _segment_distance,
    best_orientations,
    certified_blocked,
    clear_centres,
    goal_tolerance_set,
    obstacle_path,
    seed_cap,
)
from ibvs_geometry import project_points, segment_sphere_occluded


def _env(env_id="OcclusionIBVS-v0", **kw):
    return gym.make(env_id, **kw).unwrapped


@functools.lru_cache(maxsize=None)
def _tol(env_id="OcclusionIBVS-v0"):
    env = _env(env_id)
    env.reset(seed=0)
    return goal_tolerance_set(env)


def _true_error_px(env, centre, R_wc):
    """The env's own error definition with its camera helpers: mean_i f ||s_i - s_i*||."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_wc, centre
    s = project_points(env.camera.to_camera(T, env.target_world))
    d = (s - env._desired_flat.reshape(-1, 2)) * env.camera.focal_px
    return float(np.sqrt((d**2).sum(axis=1)).mean())


@pytest.mark.parametrize("env_id", ["OcclusionIBVS-v0", "OcclusionIBVS-Pass-v0"])
def test_obstacle_path_and_rng_do_not_depend_on_the_actions(env_id):
    runs = []
    for policy in ("still", "random", "saturated"):
        env = _env(env_id)
        env.reset(seed=7)
        act_rng = np.random.default_rng(123)
        path = []
        for _ in range(120):
            a = {"still": np.zeros(6), "random": act_rng.uniform(-0.1, 0.1, 6),
                 "saturated": np.array([0.05, -0.05, 0.05, 0.02, 0.02, -0.02])}[policy]
            _, _, term, _, _ = env.step(a)
            path.append(np.array([s.position for s in env.obstacles]))
            if term:
                break
        runs.append((np.array(path), env.np_random.bit_generator.state["state"]))
    n = min(len(p) for p, _ in runs)
    assert n >= 60
    for p, _ in runs[1:]:
        np.testing.assert_array_equal(p[:n], runs[0][0][:n])
    # the RNG stream after the same number of steps is the same whatever the actions
    assert runs[0][1] == runs[1][1]
    # and the replay (reset, no env step) is the env's own path
    env = _env(env_id)
    replay, radii, present = obstacle_path(env, 7, n)
    np.testing.assert_array_equal(replay[1:], runs[0][0][:n])
    assert present.all() and radii[0] == env.obstacles[0].radius


def test_segment_distance_is_1_lipschitz_in_the_camera_centre():
    # the blocked certificate's premise: |d(O, [c, P]) - d(O, [c*, P])| <= ||c - c*||
    rng = np.random.default_rng(0)
    c0, P, O = rng.normal(size=(3, 3))
    c = c0 + rng.normal(scale=0.3, size=(2000, 3))
    d = _segment_distance(c, P[None], O)[:, 0]
    d0 = _segment_distance(c0[None], P[None], O)[0, 0]
    assert np.all(np.abs(d - d0) <= np.linalg.norm(c - c0, axis=1) + 1e-12)
    # and it is the env's occlusion test: d < R exactly when segment_sphere_occluded
    for R in (0.1, 0.5, 1.0):
        occ = np.array([segment_sphere_occluded((P - ci)[None], O - ci, R)[0] for ci in c[:300]])
        np.testing.assert_array_equal(occ, d[:300] < R)


def test_best_orientation_matches_an_independent_least_squares():
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    env = _env()
    env.reset(seed=0)
    T = env._T_desired
    desired = env._desired_flat.reshape(-1, 2)
    rng = np.random.default_rng(1)
    centres = T[:3, 3] + rng.uniform(-0.08, 0.08, (5, 3)) @ T[:3, :3].T
    R = best_orientations(env.target_world, desired, centres, T[:3, :3])
    for c, Rc in zip(centres, R, strict=True):
        def res(v, c=c):
            Rw = T[:3, :3] @ Rotation.from_rotvec(v).as_matrix()
            P = (env.target_world - c) @ Rw
            return (P[:, :2] / P[:, 2:3] - desired).ravel()
        ref = least_squares(res, np.zeros(3), xtol=1e-14, ftol=1e-14, gtol=1e-14)
        R_ref = T[:3, :3] @ Rotation.from_rotvec(ref.x).as_matrix()
        np.testing.assert_allclose(Rc, R_ref, atol=1e-7)


def test_the_goal_pose_alone_does_not_bound_the_tolerance_set():
    env = _env()
    env.reset(seed=0)
    tol = _tol()
    far = np.argmax(np.linalg.norm(tol.centres - tol.goal_centre, axis=1))
    c = tol.centres[far]
    assert np.linalg.norm(c - tol.goal_centre) > 0.08  # 3 sphere radii away from the goal centre
    R = best_orientations(env.target_world, env._desired_flat.reshape(-1, 2), c[None], env._T_desired[:3, :3])[0]
    assert _true_error_px(env, c, R) <= 5.0
    assert tol.errors_px.max() <= 5.0
    # every kept centre's error, recomputed with the env's camera helpers, is within the tolerance
    for i in np.random.default_rng(0).choice(len(tol.centres), 20, replace=False):
        Ri = best_orientations(env.target_world, env._desired_flat.reshape(-1, 2), tol.centres[i][None],
                               env._T_desired[:3, :3])[0]
        assert _true_error_px(env, tol.centres[i], Ri) == pytest.approx(tol.errors_px[i], abs=1e-4)


@pytest.mark.parametrize("seed", [20, 3])
def test_goal_occluded_steps_are_the_envs_own_with_the_camera_parked_at_the_goal(seed):
    env = _env()
    rep = seed_cap(env, seed, _tol())
    env = _env()
    env.reset(seed=seed)
    env._q = env._q_desired.copy()
    env._set_kinematics(env._q)
    occluded = []
    for k in range(1, env.config.max_steps + 1):
        _, _, term, trunc, info = env.step(np.zeros(6))
        assert info["feature_error_px"] < 1e-3  # the desired features are stored as float32
        if k > env.config.max_steps - 50 and info["occluded"].any():
            occluded.append(k)
        if term or trunc:
            break
    assert rep["goal_occluded_steps"] == occluded
    assert (seed == 20) == bool(occluded)  # seed 20: the sphere crosses the goal's lines of sight late


def test_a_witness_is_a_real_pose_within_the_tolerance_with_every_line_of_sight_clear():
    env = _env()
    tol = _tol()
    rep = seed_cap(env, 20, tol)
    k = rep["goal_occluded_steps"][len(rep["goal_occluded_steps"]) // 2]
    path, radii, _ = obstacle_path(env, 20, k)
    O, R = path[k, 0], radii[0]
    clear = clear_centres(tol, env.target_world, O, R)
    assert rep["witness_every_step"] and clear.any()
    i = np.flatnonzero(clear)[np.argmin(np.linalg.norm(tol.centres[clear] - tol.goal_centre, axis=1))]
    c = tol.centres[i]
    Rw = best_orientations(env.target_world, env._desired_flat.reshape(-1, 2), c[None], env._T_desired[:3, :3])[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rw, c
    assert _true_error_px(env, c, Rw) <= 5.0
    assert not segment_sphere_occluded(env.camera.to_camera(T, env.target_world), env.camera.to_camera(T, O[None])[0],
                                       R).any()
    T0 = env._T_desired
    assert segment_sphere_occluded(env.camera.to_camera(T0, env.target_world), env.camera.to_camera(T0, O[None])[0],
                                   R).any()


def test_blocked_certificate_fires_for_a_sphere_on_a_line_of_sight_larger_than_the_tolerance():
    # a synthetic sphere of radius r_tol + 1 cm centred on the goal's line of sight to feature 0:
    # the certificate says every pose within the tolerance is occluded; check that by brute force
    env = _env()
    tol = _tol()
    P0 = env.target_world[0]
    O = tol.goal_centre + 0.5 * (P0 - tol.goal_centre)
    R = tol.r_tol + 0.01
    assert certified_blocked(tol, env.target_world, O, R)
    assert not clear_centres(tol, env.target_world, O, R).any()
    assert all(segment_sphere_occluded((env.target_world - c)[None, 0], O - c, R)[0] for c in tol.centres)
    # a 1 cm sphere there occludes the goal pose, is not certified, and some centre sees past it
    R2 = 0.01
    assert segment_sphere_occluded((env.target_world - tol.goal_centre)[None, 0], O - tol.goal_centre, R2)[0]
    assert not certified_blocked(tol, env.target_world, O, R2)
    assert clear_centres(tol, env.target_world, O, R2).any()
    assert not all(segment_sphere_occluded((env.target_world - c)[None, 0], O - c, R2)[0] for c in tol.centres)


@pytest.mark.slow
def test_the_shield_refuses_a_still_camera_where_the_goal_is_truly_occluded():
    # seed 20: the goal pose is 3-D occluded on 13 window steps; the robust shield, which
    # keeps the cone radius plus a noise margin, must refuse the zero twist on each of them
    from agents.liveness import shield_refuses_still_goal

    env = _env()
    occluded = seed_cap(env, 20, _tol())["goal_occluded_steps"]
    refused = shield_refuses_still_goal("OcclusionIBVS-v0", 20, "prcbc_robust")
    assert occluded and set(occluded) <= set(refused)
    # seed 1: nothing near the goal's lines of sight late in the episode, no refusal
    assert seed_cap(env, 1, _tol())["still_ok"] and shield_refuses_still_goal("OcclusionIBVS-v0", 1) == []
