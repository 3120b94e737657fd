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


# ----------------------------------------------------------------------------- evaluation, per step
def _shield_rows_per_obstacle(features, depths, centers, Z, Rn, gamma, model, drift=None):
    """One single-obstacle ImageState per obstacle, rows stacked obstacle-major."""
    from safety import ImageState, cbc_rows

    Gs, gs = [], []
    for o in range(len(Z)):
        kw = {} if drift is None else dict(obstacle_image_velocity=drift[0][o], obstacle_radius_rate=float(drift[1][o]))
        state = ImageState(features=features, depths=depths, obstacle_center=centers[o], obstacle_depth=float(Z[o]),
                           obstacle_radius=float(Rn[o] * Z[o]), **kw)
        G, g = cbc_rows(state, gamma, model, drift=drift is not None)
        Gs.append(G)
        gs.append(g)
    return np.vstack(Gs), np.concatenate(gs)


@pytest.mark.parametrize("drift", [False, True])
@pytest.mark.parametrize("model", ["disc", "cone"])
def test_true_certificate_rows_stack_every_present_pair_at_the_true_state(model, drift):
    from agents.evaluation import true_certificate_rows

    scene = nine_by_three(front=(True, False, True))
    obs = scene.obs()
    noisy = dict(obs, obstacle_center=obs["obstacle_center"] + np.float32(0.01),
                 features=obs["features"] + np.float32(0.005))
    true_centers = obs["obstacle_center"].reshape(3, 2).astype(float)
    info = {"true_features": scene.features(), "true_obstacle_centers": true_centers,
            "true_obstacle_center": tuple(true_centers[0])}
    sdot = np.array([[0.1, -0.2], [0.0, 0.0], [-0.05, 0.3]])
    rdot = np.array([0.01, 0.0, -0.02])
    env = SimpleNamespace(unwrapped=SimpleNamespace(obstacle_image_drifts=lambda: (sdot, rdot)))
    filt = SimpleNamespace(gamma=1.4, radius_model=model, obstacle_drift=drift)
    G, g = true_certificate_rows(env, noisy, info, filt)
    assert G.shape == (18, 6) and g.shape == (18,)  # 2 present obstacles x 9 features
    keep = [0, 2]
    Z, Rn = obs["obstacle_depth"].astype(float), obs["obstacle_radius"].astype(float)
    G_ref, g_ref = _shield_rows_per_obstacle(scene.features().reshape(9, 2), obs["feature_depths"].astype(float),
                                             true_centers[keep], Z[keep], Rn[keep], 1.4, model,
                                             (sdot[keep], rdot[keep]) if drift else None)
    np.testing.assert_allclose(G, G_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(g, g_ref, rtol=1e-12, atol=1e-14)
    # the measured centres would give other rows: the truth is used
    G_meas, _ = _shield_rows_per_obstacle(scene.features().reshape(9, 2), obs["feature_depths"].astype(float),
                                          noisy["obstacle_center"].reshape(3, 2)[keep].astype(float), Z[keep],
                                          Rn[keep], 1.4, model, None)
    assert np.max(np.abs(G_meas - G)) > 1e-3
    # nothing in front: no rows
    none = dict(obs, obstacle_depth=np.zeros(3, np.float32), obstacle_radius=np.zeros(3, np.float32))
    assert true_certificate_rows(env, none, info, filt) is None
    with pytest.raises(ValueError, match="2 true obstacle centres but the observation has 3"):
        true_certificate_rows(env, obs, dict(info, true_obstacle_centers=true_centers[:2]), filt)


def test_true_certificate_rows_of_a_one_obstacle_env_are_the_scalar_state_rows():
    """An env with only the one-obstacle API (obstacle_image_drift, true_obstacle_center) gives
    exactly the rows of the scalar single-obstacle ImageState (the code before issue 12)."""
    from safety import ImageState, cbc_rows

    from agents.evaluation import true_certificate_rows

    scene = nine_by_three()
    obs = scene.obs()
    one = dict(obs, obstacle_center=obs["obstacle_center"][:2], obstacle_depth=obs["obstacle_depth"][:1],
               obstacle_radius=obs["obstacle_radius"][:1])
    info = {"true_features": scene.features(),
            "true_obstacle_center": tuple(float(v) for v in obs["obstacle_center"][:2])}
    env = SimpleNamespace(unwrapped=SimpleNamespace(obstacle_image_drift=lambda: (np.array([0.1, 0.2]), 0.03)))
    filt = SimpleNamespace(gamma=2.0, radius_model="disc", obstacle_drift=True)
    G, g = true_certificate_rows(env, one, info, filt)
    Z_o, R_n = float(one["obstacle_depth"][0]), float(one["obstacle_radius"][0])
    state = ImageState(features=np.asarray(info["true_features"], float).reshape(-1, 2),
                       depths=np.asarray(one["feature_depths"], float),
                       obstacle_center=np.asarray(info["true_obstacle_center"], float), obstacle_depth=Z_o,
                       obstacle_radius=R_n * Z_o, obstacle_image_velocity=np.array([0.1, 0.2]),
                       obstacle_radius_rate=0.03)
    G_old, g_old = cbc_rows(state, 2.0, "disc", drift=True)
    np.testing.assert_array_equal(G, G_old)
    np.testing.assert_array_equal(g, g_old)


def _multi_episode(monkeypatch, controller: str, params: dict, steps: int):
    """run_episode on OcclusionIBVS-Multi-v0 behind the prcbc shield (make_env patched to the scene)."""
    import gymnasium as gym

    import agents.evaluation as ev
    import occlusion_ibvs_env  # noqa: F401
    from safety import PrCBCSafetyWrapper

    def make_env(cfg, render_mode=None):
        env = gym.make("OcclusionIBVS-Multi-v0", max_steps=cfg.max_steps)
        return PrCBCSafetyWrapper(env, mode=cfg.shield, **cfg.shield_params)

    monkeypatch.setattr(ev, "make_env", make_env)
    cfg = ev.EvalConfig(episodes=1, controller=controller, controller_params=params, shield="prcbc",
                        env_config=None, max_steps=steps)
    return ev.run_episode(cfg, 0, record=True)


@pytest.mark.parametrize("controller,params", [("ibvs", {}), ("mpc", {"occlusion_constraints": True})],
                         ids=["ibvs", "mpc-cbf"])
def test_episode_on_the_multi_scene_counts_every_pair(monkeypatch, controller, params):
    """End to end: 9 features, 3 spheres, shielded. The trace holds every obstacle; the
    certificate pairs are 9 per present obstacle and step; occlusion and Dis are the env's."""
    steps = 12
    out = _multi_episode(monkeypatch, controller, params, steps)
    row, tr = out["row"], out["trace"]
    T = row["steps"]
    assert T == steps and row["fallbacks"] == 0
    assert tr["true_features"].shape == (T + 1, 18) and tr["occluded"].shape == (T + 1, 9)
    assert tr["obstacle_center"].shape == (T + 1, 3, 2) and tr["obstacle_radius"].shape == (T + 1, 3)
    assert tr["occluded_pairs"].shape == (T + 1, 9, 3)
    np.testing.assert_array_equal(tr["occluded"], tr["occluded_pairs"].any(axis=2))
    present = (tr["obstacle_depth"] > 0) & (tr["obstacle_radius"] > 0)
    assert present[:T].sum() > 0
    assert row["cert_pairs"] == 9 * int(present[:T].sum())  # the certificate uses the obs before each step
    assert 0 <= row["cert_violations"] <= row["cert_pairs"]
    assert row["occluded_steps"] == int(tr["occluded"][1:].any(axis=1).sum())
    dis = tr["min_distance_px"][1:]
    assert row["dis_min_px"] == pytest.approx(float(dis[np.isfinite(dis)].min()))


# ----------------------------------------------------------------------------- plots
def _synthetic_trace(T=6, n=9, M=3):
    rng = np.random.default_rng(0)
    s = rng.uniform(-0.2, 0.2, (T, 2 * n))
    centers = rng.uniform(-0.2, 0.2, (T, M, 2))
    radii = np.full((T, M), 0.03)
    radii[:, 1] = 0.0  # slot 1 absent
    centers[:, 1] = 10.0
    occ = np.zeros((T, n), bool)
    occ[2, 4] = True
    return {"true_features": s, "features": s, "desired_features": np.repeat(s[-1:], T, axis=0),
            "obstacle_center": centers, "obstacle_radius": radii, "obstacle_depth": np.where(radii > 0, 0.5, 0.0),
            "min_distance_px": np.linspace(50, 5, T), "feature_error_px": np.linspace(30, 1, T), "occluded": occ,
            "occluded_pairs": np.repeat(occ[:, :, None], M, axis=2)}


CTX = {"focal_px": 800.0, "principal_point": (320.0, 240.0), "image_size": (640, 480)}


def test_image_plane_draws_nine_features_and_every_present_circle():
    import matplotlib.pyplot as plt

    from agents.plots import plot_image_plane

    tr = _synthetic_trace()
    fig, ax = plt.subplots()
    plot_image_plane(ax, tr, CTX, 3)
    circles = [p for p in ax.patches if isinstance(p, plt.Circle)]
    assert len(circles) == 2  # slots 0 and 2; the absent slot 1 is not drawn
    np.testing.assert_allclose([tuple(map(float, c.center)) for c in circles],
                               [tuple(tr["obstacle_center"][3, o] * 800.0 + (320.0, 240.0)) for o in (0, 2)])
    np.testing.assert_allclose([c.radius for c in circles], [24.0, 24.0])
    assert len(ax.lines) == 9 * 3  # per feature: trajectory, start square, desired square
    plt.close(fig)
    # a one-obstacle trace of the old layout ((T, 2) centres, (T,) radii) still reads
    old = dict(tr, obstacle_center=tr["obstacle_center"][:, 0], obstacle_radius=tr["obstacle_radius"][:, 0])
    fig, ax = plt.subplots()
    plot_image_plane(ax, old, CTX, 3)
    assert len([p for p in ax.patches if isinstance(p, plt.Circle)]) == 1
    plt.close(fig)


def test_plot_episode_writes_the_three_figures_for_nine_features(tmp_path):
    from agents.plots import plot_episode

    paths = plot_episode(_synthetic_trace(), tmp_path, CTX, early_step=2, title="9x3", dt=0.02)
    assert [p.name for p in paths] == ["trajectories.png", "min_distance.png", "feature_error.png"]
    assert all(p.stat().st_size > 1000 for p in paths)


def test_mpc_first_rows_match_the_wrappers_state_on_the_multi_scene():
    """On real OcclusionIBVS-Multi-v0 observations (noisy, float32, three spheres in front),
    the MPC-CBF's k = 0 rows are the CBC rows of the shield wrapper's own ImageState, pair by
    pair: both modules read the same slots as present and stack them the same way."""
    import gymnasium as gym

    import occlusion_ibvs_env  # noqa: F401
    from safety import PrCBCSafetyWrapper, cbc_rows

    env = PrCBCSafetyWrapper(gym.make("OcclusionIBVS-Multi-v0"), mode="cbc", obstacle_drift=False)
    try:
        obs, _ = env.reset(seed=3)
        ibvs = IBVSController.from_env(env)
        mpc = MPCController.from_env(env, occlusion_constraints=True, cbf_gamma=env.filter.gamma,
                                     radius_model=env.filter.radius_model)
        ts = np.asarray(env.unwrapped.twist_scale, float)
        checked = 0
        for _ in range(6):
            d = unpack_observation(obs)
            state = env.image_state(obs)
            qp = mpc.build_qp(d)
            M, n = d["obstacle_depth"].size, 9
            C0 = qp.C[: M * n, :6].reshape(M, n, 6)
            l0 = qp.l[: M * n].reshape(M, n)
            present = present_obstacles(obs)
            assert state is not None and state.num_obstacles == present.sum()
            G, g = cbc_rows(state, env.filter.gamma, env.filter.radius_model)
            G_s, g_s = G * ts, g
            scale = 1.0 / np.maximum(np.linalg.norm(G_s, axis=1), 1.0)
            np.testing.assert_allclose(C0[present].reshape(-1, 6), G_s * scale[:, None], rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(l0[present].reshape(-1), g_s * scale, rtol=1e-9, atol=1e-12)
            assert np.all(C0[~present] == 0.0) and np.all(l0[~present] <= -1e19)
            checked += int(present.sum())
            obs, *_ = env.step(ibvs.act(obs))
        assert checked >= 6
    finally:
        env.close()


def test_min_distance_plot_marks_occluded_and_arm_collision_steps():
    import matplotlib.pyplot as plt

    from agents.plots import plot_min_distance

    tr = _synthetic_trace()
    fig, ax = plt.subplots()
    plot_min_distance(ax, tr, 0.02)
    labels = [line.get_label() for line in ax.get_lines()]
    assert "3-D occluded" in labels and "arm collision (3-D)" not in labels   # no collision key: none
    plt.close(fig)
    tr["collision"] = np.zeros(len(tr["min_distance_px"]), bool)
    tr["collision"][[1, 4]] = True
    fig, ax = plt.subplots()
    plot_min_distance(ax, tr, 0.02)
    (crosses,) = [line for line in ax.get_lines() if line.get_label() == "arm collision (3-D)"]
    np.testing.assert_allclose(crosses.get_xdata(), [0.02, 0.08])
    np.testing.assert_allclose(crosses.get_ydata(), tr["min_distance_px"][[1, 4]])
    plt.close(fig)


def test_recorded_trace_carries_the_arm_ground_truth():
    from agents.evaluation import EvalConfig, run_episode

    tr = run_episode(EvalConfig(episodes=1, controller="ibvs", shield="none", max_steps=5, workers=1), 0,
                     record=True)["trace"]
    assert tr["collision"].shape == (6,) and tr["collision"].dtype == bool
    assert np.isfinite(tr["min_clearance_m"]).all() and (tr["min_clearance_m"] > 0).all()
