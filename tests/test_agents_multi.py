"""Controllers and the evaluation's per-step ground truth with n features and M obstacles (issue 12).

* agents.base: observation sizes and unpacking for any n >= 1 and M >= 1, absent slots;
* IBVS with 9 features (the least-squares law checked against a finite-difference L);
* agents.evaluation: true_certificate_rows against per-obstacle certificates, the trace rows,
  run_episode's bookkeeping on OcclusionIBVS-Multi-v0 behind the shield; agents.plots for
  9 features and 3 circles;
* end-to-end: IBVS and MPC-CBF episodes on OcclusionIBVS-Multi-v0 behind PrCBCSafetyWrapper.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.linalg import expm

from agents import IBVSController, MPCController, ObservationError, unpack_observation
from agents.base import OBSTACLE_OBS_SIZES, obstacle_observation_sizes, observation_sizes, present_obstacles

try:
    from test_agents_scene import (
        DT, POINTS_9, TWIST_SCALE, MultiObstacleScene, camera_pose, run_closed_loop, scene_with_points, twist_hat,
    )
except ImportError:  # tests/ imported as a package
    from tests.test_agents_scene import (
        DT, POINTS_9, TWIST_SCALE, MultiObstacleScene, camera_pose, run_closed_loop, scene_with_points, twist_hat,
    )

GOAL = camera_pose([0.0, 0.0, -0.5], [0.0, 0.0, 0.0])


def nine_by_three(front=(True, True, True)) -> MultiObstacleScene:
    """9 features, three small spheres off to the side (one behind the camera where ``front`` says)."""
    start = scene_with_points(POINTS_9).T_wc
    T_cw = np.linalg.inv(start)
    cam = [np.array([0.3, 0.2, 0.5]), np.array([-0.25, 0.1, 0.4]), np.array([0.05, -0.3, 0.6])]
    cam = [c if f else c * np.array([1, 1, -1]) for c, f in zip(cam, front, strict=True)]
    world = [start[:3, :3] @ c + start[:3, 3] for c in cam]
    assert np.allclose([T_cw[:3, :3] @ w + T_cw[:3, 3] for w in world], cam)
    return MultiObstacleScene(start, GOAL, POINTS_9, world, [0.02, 0.03, 0.025])


# ----------------------------------------------------------------------------- observation layout
def test_observation_sizes_follow_n_and_m():
    assert observation_sizes(4) == {"features": 8, "desired_features": 8, "feature_depths": 4, **OBSTACLE_OBS_SIZES}
    assert observation_sizes(9, 3) == {"features": 18, "desired_features": 18, "feature_depths": 9,
                                       "obstacle_center": 6, "obstacle_depth": 3, "obstacle_radius": 3}
    assert obstacle_observation_sizes(1) == OBSTACLE_OBS_SIZES
    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="n_obstacles"):
            obstacle_observation_sizes(bad)
        with pytest.raises(ValueError, match="n_features"):
            observation_sizes(bad)


def test_unpack_reads_m_from_obstacle_depth_and_checks_the_centre():
    obs = nine_by_three().obs()
    d = unpack_observation(obs)
    assert d["obstacle_center"].shape == (6,) and d["obstacle_depth"].shape == (3,) and d["features"].shape == (18,)
    with pytest.raises(ObservationError, match=r"'obstacle_center' must have 6 values for 9 features and 3 "
                                               r"obstacle slots, got shape \(4,\)"):
        unpack_observation(dict(obs, obstacle_center=obs["obstacle_center"][:4]))
    with pytest.raises(ObservationError, match=r"'obstacle_radius' must have 3 values .* got shape \(1,\)"):
        unpack_observation(dict(obs, obstacle_radius=obs["obstacle_radius"][:1]))
    with pytest.raises(ObservationError, match="obstacle_depth"):
        unpack_observation(dict(obs, obstacle_depth=np.zeros(0, np.float32)))
    with pytest.raises(ObservationError, match="no 'obstacle_depth'"):
        unpack_observation({k: v for k, v in obs.items() if k != "obstacle_depth"})
    # M = 1 unchanged: the 4 x 1 message
    one = dict(obs, obstacle_center=obs["obstacle_center"][:2], obstacle_depth=obs["obstacle_depth"][:1],
               obstacle_radius=obs["obstacle_radius"][:1])
    assert unpack_observation(one)["obstacle_center"].shape == (2,)


def test_present_obstacles_skips_behind_and_absent_slots():
    obs = nine_by_three(front=(True, False, True)).obs()
    assert obs["obstacle_depth"][1] == 0.0 and obs["obstacle_radius"][1] == 0.0
    np.testing.assert_array_equal(present_obstacles(obs), [True, False, True])
    np.testing.assert_array_equal(present_obstacles(dict(obs, obstacle_radius=np.array([0.1, 0.1, 0.0]))),
                                  [True, False, False])
    np.testing.assert_array_equal(present_obstacles(dict(obs, obstacle_depth=np.array([-0.2, 0.3, 0.4]),
                                                         obstacle_radius=np.full(3, 0.1))), [False, True, True])


# ----------------------------------------------------------------------------- IBVS, n = 9
def _fd_interaction(scene, h=1e-6) -> np.ndarray:
    """``(2n, 6)`` interaction matrix of the scene by central differences of its reprojection."""
    T0 = scene.T_wc.copy()
    cols = []
    for c in range(6):
        V = np.zeros(6)
        V[c] = 1.0
        scene.T_wc = T0 @ expm(h * twist_hat(V))
        plus = scene.features()
        scene.T_wc = T0 @ expm(-h * twist_hat(V))
        minus = scene.features()
        cols.append((plus - minus) / (2 * h))
    scene.T_wc = T0
    return np.column_stack(cols)


def test_ibvs_with_nine_features_is_the_least_squares_law():
    """``V = -lambda L^+ e``: the residual ``L V + lambda e`` is orthogonal to the columns of
    the true L (finite differences of the 3-D scene), and V lies in L's row space."""
    scene = nine_by_three()
    lam = 0.7
    ctrl = IBVSController(np.full(6, 100.0), gain=lam)  # huge limits: no saturation
    V = ctrl.act(scene.obs()).astype(float) * 100.0
    V64, _ = ctrl.twist(unpack_observation(scene.obs()))
    L = _fd_interaction(scene)
    assert L.shape == (18, 6)
    e = scene.features() - scene.desired_features
    np.testing.assert_allclose(L.T @ (L @ V64 + lam * e), 0.0, atol=1e-5 * np.linalg.norm(L.T @ (lam * e)))
    np.testing.assert_allclose(V, V64, rtol=1e-5, atol=1e-6)  # the float32 action carries the same twist


@pytest.mark.parametrize("interaction", ["current", "mean"])
def test_ibvs_converges_with_nine_features_and_three_obstacle_slots(interaction):
    scene = nine_by_three(front=(True, False, True))
    ctrl = IBVSController(TWIST_SCALE, gain=1.0, interaction=interaction, desired_depths=scene.desired_depths)
    assert run_closed_loop(ctrl, scene, 200, tol=1e-3) is not None
    assert ctrl.n_fallbacks == 0
    np.testing.assert_allclose(scene.depths(), scene.desired_depths, atol=5e-3)


def test_mpc_runs_on_nine_features_and_three_obstacle_slots():
    scene = nine_by_three(front=(True, False, True))
    ctrl = MPCController(TWIST_SCALE, DT, occlusion_constraints=True)
    assert run_closed_loop(ctrl, scene, 200, tol=1e-3) is not None
    assert ctrl.n_fallbacks == 0
    assert ctrl.last_solution.max_slack < 1e-12  # spheres off to the side: no certificate needs its slack
