"""Image features (issue 14): detector, PnP depths, cone fit and Kalman filter, on rendered images
with known truth (the truth is the env's 3-D state: true projections, depths, line of sight)."""

from __future__ import annotations

import math

import cv2
import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401
from ibvs_geometry import point_interaction_matrix, radius_interaction_row
from occlusion_ibvs_env.config import EnvConfig
from occlusion_ibvs_env.config_tools import ConfigError
from occlusion_ibvs_env.perception import (
    STATUS_MISSING,
    STATUS_OK,
    STATUS_SUSPECT,
    ObstacleKalman,
    camera_matrix,
    fit_sphere_cone,
    label_by_layout,
    solve_target_pose,
    target_points_camera,
)


def _static_env(**kw):
    """Image-mode v0 with a parked sphere and a deterministic start pose."""
    return gym.make("OcclusionIBVS-v0", features_from="image", obstacle_motion="static", obstacle_speed=0.0,
                    obstacle_start_jitter=0.0, obstacle_speed_jitter=0.0, initial_joint_noise_deg=0.0, **kw)


def _truth(env, info):
    u = env.unwrapped
    P = u.camera.to_camera(u.camera_pose, u.target_world)
    return info["true_features"].reshape(-1, 2), P


# ---------------------------------------------------------------------------------- detector
def test_markers_are_detected_at_the_true_projection_on_rendered_images():
    """Every marker found, labelled right, centre within 0.3 px and unbiased (< 0.1 px mean):
    the pixel-sampling convention (SAMPLE_OFFSET) is what removes a 0.5 px bias per axis."""
    env = gym.make("OcclusionIBVS-v0", features_from="image", obstacle_start=(0.95, 0.6, 0.2),
                   obstacle_end=(0.95, 0.7, 0.2))  # sphere far out of view
    errs, derr = [], []
    rng = np.random.default_rng(0)
    obs, info = env.reset(seed=11)
    for t in range(12):
        obs, _, term, trunc, info = env.step(rng.uniform(-0.5, 0.5, 6).astype(np.float32))
        true, P = _truth(env, info)
        assert info["feature_status"].tolist() == [STATUS_OK] * 4, t
        errs.append((obs["features"].reshape(-1, 2) - true) * 800.0)
        derr.append(obs["feature_depths"] - P[:, 2])
    errs, derr = np.array(errs).reshape(-1, 2), np.array(derr)
    assert np.abs(errs).max() < 0.3
    assert np.abs(errs.mean(axis=0)).max() < 0.1
    assert np.abs(derr).max() < 2e-3          # PnP depths within 2 mm
    np.testing.assert_allclose(info["true_feature_depths"], P[:, 2], rtol=0, atol=1e-12)


def _place_sphere_on_sight_line(env, feature: int, depth: float, offset: float):
    """A reset whose sphere sits on feature ``feature``'s line of sight at camera depth ``depth``,
    moved ``offset`` metres sideways (camera x) from it."""
    u = env.unwrapped
    env.reset(seed=0)
    T = u.camera_pose
    p = u.target_world[feature]
    P = u.camera.to_camera(T, p[None])[0]
    Q = P * (depth / P[2]) + np.array([offset, 0.0, 0.0])
    world = T[:3, :3] @ Q + T[:3, 3]
    return env.reset(seed=0, options={"obstacle_start": tuple(world), "obstacle_end": tuple(world + 0.01)})


def test_a_covered_marker_is_missing_and_predicted_by_pnp_from_the_others():
    """Covered on the first image: missing, labels of the other three right (the PnP from three
    points without a previous pose is ambiguous: its prediction is only rough). Covered after
    a tracked image: predicted from the previous pose within 1 px, depths within 2 mm."""
    env = _static_env()
    obs, info = _place_sphere_on_sight_line(env, 0, 0.25, 0.0)
    assert info["occluded"].tolist() == [True, False, False, False]   # 3-D truth
    assert info["feature_status"][0] == STATUS_MISSING
    assert info["feature_status"][1:].tolist() == [STATUS_OK] * 3
    assert obs["feature_valid"].tolist() == [0.0, 1.0, 1.0, 1.0]
    true, P = _truth(env, info)
    np.testing.assert_allclose(obs["features"].reshape(-1, 2)[1:], true[1:], atol=0.3 / 800)
    assert np.linalg.norm(obs["features"].reshape(-1, 2)[0] - true[0]) * 800 < 40.0
    assert info["obstacle_detected"]
    # now: a clear first image, then the sphere moves onto feature 0's line of sight
    u = env.unwrapped
    target = u.obstacles[0].position.copy()
    env.reset(seed=0, options={"obstacle_start": (0.95, 0.6, 0.2), "obstacle_end": (0.95, 0.61, 0.2)})
    u.obstacles[0].position = target
    obs, _, _, _, info = env.step(np.zeros(6, np.float32))
    true, P = _truth(env, info)
    assert info["occluded"].tolist() == [True, False, False, False]
    assert info["feature_status"].tolist() == [STATUS_MISSING, STATUS_OK, STATUS_OK, STATUS_OK]
    assert np.linalg.norm(obs["features"].reshape(-1, 2)[0] - true[0]) * 800 < 1.0
    np.testing.assert_allclose(obs["feature_depths"], P[:, 2], atol=2e-3)


def test_a_partly_covered_marker_is_suspect_its_centroid_biased_and_its_report_the_pnp_one():
    env = _static_env()
    u = env.unwrapped
    env.reset(seed=0)
    P = u.camera.to_camera(u.camera_pose, u.target_world[:1])[0]
    r_img = 0.025 / 0.25 * 800.0   # sphere's image radius at depth 0.25 (px)
    # offset so that the sphere's image edge crosses the marker's centre
    offset = r_img / 800.0 * 0.25
    obs, info = _place_sphere_on_sight_line(env, 0, 0.25, offset * 1.0)
    true, _ = _truth(env, info)
    assert info["feature_status"][0] == STATUS_SUSPECT
    assert obs["feature_valid"][0] == 0.0
    assert info["feature_status"][1:].tolist() == [STATUS_OK] * 3
    del P
    assert info["feature_valid"].tolist() == [False, True, True, True]
    # the visible part of the marker is the one away from the sphere: its centroid moves away
    e = (info["feature_detected"][:2] - true[0]) * 800.0
    away = true[0] - obs["obstacle_center"]
    assert np.linalg.norm(e) > 0.5 and e @ away > 0.8 * np.linalg.norm(e) * np.linalg.norm(away)
    # the first image after reset has no earlier pose (three points alone are ambiguous): the
    # centroid is reported
    np.testing.assert_array_equal(obs["features"][:2], info["feature_detected"][:2].astype(np.float32))
    assert not np.isnan(info["feature_detected"]).any()
    # the same sphere arriving after a clean first image: the clean markers' reprojection
    world = u.obstacles[0].position.copy()
    env.reset(seed=0, options={"obstacle_start": (0.95, 0.8, 0.2), "obstacle_end": (0.95, 0.81, 0.2)})
    u.obstacles[0].position = world
    obs, _, _, _, info = env.step(np.zeros(6, np.float32))
    true, _ = _truth(env, info)
    assert info["feature_status"].tolist() == [STATUS_SUSPECT] + [STATUS_OK] * 3
    e = (info["feature_detected"][:2] - true[0]) * 800.0
    reported = np.linalg.norm(obs["features"][:2] - true[0]) * 800.0
    assert np.linalg.norm(e) > 2.0 and reported < 0.25 * np.linalg.norm(e)


def test_image_mode_refuses_targets_it_cannot_detect():
    with pytest.raises(ConfigError, match="features_from"):
        gym.make("OcclusionIBVS-Multi-v0", features_from="image")
    with pytest.raises(ConfigError, match="features_from"):
        EnvConfig(features_from="image", target_grid=(2, 3))
    with pytest.raises(ConfigError, match="image_scale"):
        EnvConfig(image_scale=1.5)
    with pytest.raises(ConfigError, match="depths_from"):
        EnvConfig(depths_from="lidar")


def test_image_mode_observation_and_exact_depth_option():
    env = gym.make("OcclusionIBVS-v0", features_from="image", depths_from="exact")
    obs, info = env.reset(seed=2)
    assert env.observation_space.contains(obs)
    assert "feature_valid" in obs
    np.testing.assert_allclose(obs["feature_depths"], info["true_feature_depths"].astype(np.float32))
    default = gym.make("OcclusionIBVS-v0")
    o2, _ = default.reset(seed=2)
    assert "feature_valid" not in o2 and "feature_valid" not in default.observation_space.spaces


def test_smaller_detection_image_still_measures():
    env = gym.make("OcclusionIBVS-v0", features_from="image", image_scale=0.5)
    obs, info = env.reset(seed=4)
    assert env.unwrapped.camera_image().shape == (240, 320, 3)
    true = info["true_features"].reshape(-1, 2)
    assert np.abs(obs["features"].reshape(-1, 2) - true).max() * 800 < 1.0


# ---------------------------------------------------------------------------------- PnP
_K800 = camera_matrix(800.0, (320.0, 240.0))


def _random_views(seed: int, count: int, depth: float, spread: float):
    """``count`` random poses of the default target about ``depth`` m ahead: per view
    ``(rvec, tvec, P, px)``, its camera-frame points and their pixels at f = 800 px."""
    rng = np.random.default_rng(seed)
    obj = EnvConfig().target_local_points
    for _ in range(count):
        rvec = rng.normal(0, 0.3, 3)
        tvec = np.array([0.02, -0.01, depth]) + rng.normal(0, spread, 3)
        P = target_points_camera(obj, (rvec, tvec))
        yield rvec, tvec, P, P[:, :2] / P[:, 2:3] * 800 + (320, 240)


def test_solve_target_pose_recovers_a_known_pose_from_four_and_from_three_points():
    obj, K = EnvConfig().target_local_points, _K800
    for rvec, tvec, P, px in _random_views(1, 5, 0.2, 0.02):
        pose = solve_target_pose(obj, px, K)
        np.testing.assert_allclose(target_points_camera(obj, pose)[:, 2], P[:, 2], atol=1e-7)
        guess = (rvec + 0.02, tvec + 0.005)
        pose3 = solve_target_pose(obj[:3], px[:3], K, guess)
        np.testing.assert_allclose(target_points_camera(obj, pose3)[:, 2], P[:, 2], atol=1e-4)  # LM stops at ~1e-5
    assert solve_target_pose(obj[:3], px[:3], K) is None   # three points without a guess or areas are ambiguous


def test_label_by_layout_undoes_rotation_scale_shuffle_and_rejects_the_mirror():
    layout = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float) * 0.1
    rng = np.random.default_rng(2)
    for angle in (-0.7, -0.2, 0.0, 0.4, 0.75):
        c, s = math.cos(angle), math.sin(angle)
        pts = 1.7 * layout @ np.array([[c, s], [-s, c]]) + (0.05, -0.02)
        order = rng.permutation(4)
        labels = label_by_layout(pts[order], layout)
        np.testing.assert_array_equal(labels, order)
        labels3 = label_by_layout(pts[order[:3]], layout)
        np.testing.assert_array_equal(labels3, order[:3])


# ---------------------------------------------------------------------------------- cone fit
def _tangent_rays(C, R, k=60, arc=2 * math.pi):
    """Unit rays tangent to the sphere (C, R): the cone about C with sin(alpha) = R / |C|."""
    a = C / np.linalg.norm(C)
    alpha = math.asin(R / np.linalg.norm(C))
    e1 = np.cross(a, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    t = np.linspace(0, arc, k, endpoint=False)
    return (math.cos(alpha) * a[None] + math.sin(alpha) * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2))


@pytest.mark.parametrize("C", [(0.0, 0.0, 0.3), (0.12, -0.08, 0.25), (0.3, 0.2, 0.4)])
def test_cone_fit_is_exact_for_an_off_axis_sphere_and_from_a_partial_arc(C):
    C = np.array(C)
    R = 0.025
    np.testing.assert_allclose(fit_sphere_cone(_tangent_rays(C, R), R), C, atol=1e-10)
    np.testing.assert_allclose(fit_sphere_cone(_tangent_rays(C, R, arc=math.pi / 2), R), C, atol=1e-8)
    # a naive circle through the image points misplaces an off-axis sphere's centre
    rays = _tangent_rays(C, R)
    img = rays[:, :2] / rays[:, 2:3]
    if np.linalg.norm(C[:2]) > 0:
        assert np.linalg.norm(img.mean(axis=0) - C[:2] / C[2]) > 1e-4


def test_rendered_sphere_centre_and_depth_from_its_silhouette():
    env = _static_env()
    obs, info = _place_sphere_on_sight_line(env, 2, 0.3, 0.06)
    u = env.unwrapped
    C = u._obstacle_cams[0]
    assert info["obstacle_detected"]
    np.testing.assert_allclose(obs["obstacle_center"], C[:2] / C[2], atol=0.3 / 800)
    assert abs(obs["obstacle_depth"][0] - C[2]) < 3e-3
    np.testing.assert_allclose(info["true_obstacle_depths"], [C[2]], atol=1e-12)


# ---------------------------------------------------------------------------------- Kalman filter
def _simulate(kf, drift, twist, steps, rng, std, dt=0.02, R=0.025, q_drift=0.0):
    """Exact kinematics of a sphere with own image drift under a camera twist; noisy measurements.

    The drift follows the filter's random walk with intensity ``q_drift`` (0: constant).
    Returns the NEES of the drift states per step."""
    z = np.array([0.05, -0.03, R / 0.4])
    drift = np.array(drift, dtype=float)
    nees = []
    for _ in range(steps):
        # midpoint step of the true motion (independent of the filter's one-step Euler form)
        B = np.vstack((point_interaction_matrix(z[0], z[1], R / z[2]), radius_interaction_row(z[0], z[1], R / z[2], R)))
        zm = z + 0.5 * dt * (B @ twist + drift)
        Bm = np.vstack((point_interaction_matrix(zm[0], zm[1], R / zm[2]),
                        radius_interaction_row(zm[0], zm[1], R / zm[2], R)))
        z = z + dt * (Bm @ twist + drift)
        kf.step(z + rng.normal(0, std, 3), twist, dt)
        e = kf.x[3:] - drift
        nees.append(e @ np.linalg.solve(kf.P[3:, 3:], e))
        drift = drift + rng.normal(0, q_drift * math.sqrt(dt), 3)
    return np.array(nees), drift


TWIST = np.array([0.02, -0.01, 0.03, 0.05, -0.03, 0.1])


def test_kalman_drift_estimate_removes_the_camera_motion():
    """Seeded Monte Carlo, constant drift, moving camera: the estimate converges to the
    sphere's own image motion. The camera's part ``B V`` is the filter's input: without it
    the estimate is off by ~0.06 in ``y`` (checked by hand)."""
    std = 0.3 / 800
    drift = np.array([0.12, -0.05, 0.004])
    errs = []
    for seed in range(30):
        kf = ObstacleKalman(0.025, std, q_drift=0.02, q_state=1e-4)
        _simulate(kf, drift, TWIST, 100, np.random.default_rng(seed), std)
        errs.append(kf.x[3:] - drift)
    errs = np.array(errs)
    assert np.abs(errs.mean(axis=0)).max() < 0.002
    assert np.sqrt((errs**2).mean(axis=0)).max() < 0.006


def test_kalman_covariance_is_consistent_when_the_drift_is_its_random_walk():
    """Mean NEES of the 3 drift states over 40 seeds x 50 late steps is 3 +- 20 %."""
    std = 0.3 / 800
    nees = []
    for seed in range(40):
        kf = ObstacleKalman(0.025, std, q_drift=0.1, q_state=1e-6)
        ne, _ = _simulate(kf, [0.1, -0.05, 0.0], TWIST, 100, np.random.default_rng(100 + seed), std, q_drift=0.1)
        nees.append(ne[-50:])
    assert 2.4 < np.mean(nees) < 3.6


def test_kalman_without_measurements_only_predicts_and_its_covariance_grows():
    kf = ObstacleKalman(0.025, 1e-3)
    assert kf.drift[0].tolist() == [0.0, 0.0] and not kf.initialised
    kf.step(np.array([0.0, 0.0, 0.06]), np.zeros(6), 0.02)
    P0 = kf.drift_covariance
    for _ in range(5):
        kf.step(None, np.zeros(6), 0.02)
    assert np.all(np.diag(kf.drift_covariance) > np.diag(P0))
    with pytest.raises(ValueError, match="meas_std"):
        ObstacleKalman(0.025, float("nan"))


def test_estimated_drift_in_projection_mode_is_the_filter_not_the_simulator():
    env = gym.make("OcclusionIBVS-v0", obstacle_drift="estimated")
    u = env.unwrapped
    obs, info = env.reset(seed=5)
    for _ in range(60):
        obs, _, _, _, info = env.step(np.zeros(6, np.float32))
    sdot, rdot = u.obstacle_image_drifts()
    est, cov = u.obstacle_drift_estimates()
    np.testing.assert_allclose(sdot[0], est[0, :2])
    true = info["true_obstacle_drifts"][0]
    assert not np.allclose(sdot[0], true[:2], atol=1e-9)
    # static camera: the filter's drift is the sphere's image velocity, within a few sigma
    assert np.all(np.abs(est[0, :2] - true[:2]) < 4 * np.sqrt(np.diag(cov[0])[:2]) + 0.01)
    with pytest.raises(ValueError, match="obstacle_drift"):
        gym.make("OcclusionIBVS-v0").unwrapped.obstacle_drift_estimates()


def test_camera_image_is_the_detectors_input():
    env = gym.make("OcclusionIBVS-v0", features_from="image")
    env.reset(seed=0)
    img = env.unwrapped.camera_image()
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    assert (gray < 64).sum() > 200   # the four dark markers are in the picture


def test_an_unseen_sphere_is_an_absent_slot_and_a_lost_one_coasts_then_drops():
    env = _static_env(image_scale=0.5)
    u = env.unwrapped
    obs, info = env.reset(seed=0, options={"obstacle_start": (0.95, 0.6, 0.2), "obstacle_end": (0.95, 0.61, 0.2)})
    assert not info["obstacle_detected"]
    assert obs["obstacle_depth"][0] == 0.0 and obs["obstacle_radius"][0] == 0.0   # skipped by every consumer
    # in view: measured; then moved out of view: the filter's prediction for 9 more steps, then absent
    _, info = _place_sphere_on_sight_line(env, 2, 0.3, 0.06)
    assert info["obstacle_detected"]
    seen = env.step(np.zeros(6, np.float32))[0]
    u.obstacles[0].position = np.array([0.95, 0.6, 0.2])
    depths = []
    for _ in range(12):
        obs, _, _, _, info = env.step(np.zeros(6, np.float32))
        assert not info["obstacle_detected"]
        depths.append(float(obs["obstacle_depth"][0]))
    assert all(abs(d - seen["obstacle_depth"][0]) < 0.01 for d in depths[:9])   # coasting, static estimate
    assert depths[-1] == 0.0


# ------------------------------------------------------------------ suspect markers near the sphere
#: a 0.16 m square target in its own frame (z = 0) and in the camera frame: turned 0.3 rad
#: about the camera's y axis, 0.5 m ahead
_OBJ = np.array([[-0.08, -0.08, 0.0], [0.08, -0.08, 0.0], [0.08, 0.08, 0.0], [-0.08, 0.08, 0.0]])
_ROT = np.array([[math.cos(0.3), 0.0, math.sin(0.3)], [0.0, 1.0, 0.0], [-math.sin(0.3), 0.0, math.cos(0.3)]])
_PTS = _OBJ @ _ROT.T + np.array([0.0, 0.0, 0.5])
_F, _PP = 400.0, np.array([160.0, 120.0])


def _synthetic_image(sphere=None, pts=_PTS):
    """320x240 grey image with the four markers of ``_PTS`` (radius ``f r_m / Z`` px, drawn at
    the sample convention's pixel positions) and optionally a red disc ``(centre_px, radius_px)``
    drawn over them (the sphere in front)."""
    from occlusion_ibvs_env.perception import MARKER_RADIUS, SAMPLE_OFFSET

    img = np.full((240, 320, 3), 128, dtype=np.uint8)
    rows, cols = np.mgrid[0:240, 0:320]
    u, v = cols + SAMPLE_OFFSET[0], rows + SAMPLE_OFFSET[1]
    for P in pts:
        c = _F * P[:2] / P[2] + _PP
        img[(u - c[0]) ** 2 + (v - c[1]) ** 2 <= (_F * MARKER_RADIUS / P[2]) ** 2] = 0
    if sphere is not None:
        (cx, cy), r = sphere
        img[(u - cx) ** 2 + (v - cy) ** 2 <= r**2] = (220, 20, 20)
    return img


def _perception_after_a_clean_image():
    from occlusion_ibvs_env.perception import ImagePerception

    per = ImagePerception(_OBJ, _PTS[:, :2] / _PTS[:, 2:], _F, _PP, 0.025)
    first = per.measure(_synthetic_image())
    assert first.valid.all() and first.pnp_ok
    return per


def _cover_marker0(fraction_of_radius=0.6):
    """A red disc of radius 30 px whose edge lies ``fraction_of_radius`` marker radii past
    marker 0's centre (so most of marker 0 is covered), approaching from the left."""
    from occlusion_ibvs_env.perception import MARKER_RADIUS

    c0 = _F * _PTS[0, :2] / _PTS[0, 2] + _PP
    rho = _F * MARKER_RADIUS / _PTS[0, 2]
    R = 30.0
    return (c0[0] - R + fraction_of_radius * rho, c0[1]), R


def test_a_suspect_marker_touching_the_sphere_reads_its_pnp_reprojection():
    """Its centroid is biased away from the sphere by several px; with three clean markers the
    reported feature is their pose's reprojection (1.1 px off here: three points amplify the
    clean centroids' 0.1-0.2 px pixelation), the centroid stays in ``detected``, and the status
    stays suspect (the shield's rule still applies)."""
    per = _perception_after_a_clean_image()
    m = per.measure(_synthetic_image(_cover_marker0()))
    true0 = _PTS[0, :2] / _PTS[0, 2]
    assert m.status.tolist() == [STATUS_SUSPECT, STATUS_OK, STATUS_OK, STATUS_OK]
    centroid_err = (m.detected[0] - true0) * _F
    assert centroid_err[0] > 4.0 and abs(centroid_err[1]) < 0.5   # pushed right, away from the sphere
    reported = np.linalg.norm((m.features[0] - true0) * _F)
    assert reported < 1.5 and reported < 0.3 * np.linalg.norm(centroid_err)
    np.testing.assert_allclose(m.features[0], m.predicted[0], atol=1e-15)
    np.testing.assert_array_equal(m.features[1:], m.detected[1:])   # clean ones: their centroids


def test_a_reprojection_farther_than_the_marker_radius_is_believed_only_that_far(monkeypatch):
    """The true centre lies within ``rho = r_m / Z`` of the centroid of any visible part of the
    marker; a (wrong) reprojection farther away moves the report exactly ``rho`` towards it."""
    import occlusion_ibvs_env.perception as perception
    from occlusion_ibvs_env.perception import MARKER_RADIUS

    per = _perception_after_a_clean_image()
    real = perception.target_points_camera
    shift = np.array([0.0, 0.05, 0.0])   # 0.05 * Z normalized: 20 px down at Z = 0.5, far beyond rho

    monkeypatch.setattr(perception, "target_points_camera", lambda pts, pose: real(pts, pose) + shift * real(
        pts, pose)[:, 2:3])
    m = per.measure(_synthetic_image(_cover_marker0()))
    assert m.status[0] == STATUS_SUSPECT
    d = m.predicted[0] - m.detected[0]
    rho = MARKER_RADIUS / m.depths[0]
    assert np.linalg.norm(d) > 2 * rho
    np.testing.assert_allclose(m.features[0], m.detected[0] + rho * d / np.linalg.norm(d), rtol=0, atol=1e-12)


def test_a_suspect_marker_at_the_image_border_keeps_its_centroid():
    """Cut by the border, not touching the sphere: the three-point reprojection is not used
    (the detector study found it worse than the centroid there)."""
    from occlusion_ibvs_env.perception import ImagePerception

    c, s = math.cos(0.35), math.sin(0.35)
    turned = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ _ROT
    centred = _OBJ @ turned.T + [0.0, 0.0, 0.5]
    per = ImagePerception(_OBJ, centred[:, :2] / 0.5, _F, _PP, 0.025)
    for dx in np.linspace(0.0, -0.106, 23):   # the target slides left, 4 px per image
        pts = centred + [dx, 0.0, 0.0]
        img = _synthetic_image(pts=pts)
        m = per.measure(img)
    assert (img[:, 0] == 0).any()   # marker 3, the leftmost, is cut by the left border
    assert m.status.tolist() == [STATUS_OK, STATUS_OK, STATUS_OK, STATUS_SUSPECT] and m.pnp_ok
    np.testing.assert_array_equal(m.features[3], m.detected[3])
    assert np.linalg.norm(m.predicted[3] - m.detected[3]) > 1e-4   # a reprojection that was not used


# ------------------------------------------------------------------ three markers, no previous pose
def test_marker_image_area_matches_a_sphere_image_counted_by_line_of_sight():
    """Independent reference: the pixels whose rays pass within the sphere (angle to the centre
    below ``asin(r / |P|)``), counted on a 0.1 px grid, against ``pi (f r / Z)^2 / cos(alpha)``,
    on and off the axis (1/cos(alpha) = 1.09 at the largest offset)."""
    from occlusion_ibvs_env.perception import marker_image_areas

    f, r = 400.0, 0.008
    for P in ([0.0, 0.0, 0.5], [0.12, 0.0, 0.4], [-0.1, 0.15, 0.45]):
        P = np.array(P)
        c = f * P[:2] / P[2]
        half = 3.0 * f * r / P[2]
        u, v = np.meshgrid(np.arange(c[0] - half, c[0] + half, 0.1), np.arange(c[1] - half, c[1] + half, 0.1))
        rays = np.stack([u / f, v / f, np.ones_like(u)], axis=-1)
        cosang = rays @ P / (np.linalg.norm(rays, axis=-1) * np.linalg.norm(P))
        counted = np.count_nonzero(cosang > math.cos(math.asin(r / np.linalg.norm(P)))) * 0.01
        assert marker_image_areas(P[None], f, r)[0] == pytest.approx(counted, rel=0.004)


def test_p3p_candidates_include_the_true_pose_and_areas_choose_it():
    """Three points without a guess: up to four exact poses; the markers' areas pick the true
    one (here from the exact predicted areas, so the choice must reproduce the pose)."""
    from occlusion_ibvs_env.perception import marker_image_areas, p3p_candidates

    obj, K = EnvConfig().target_local_points, _K800
    for _, _, P, px in _random_views(3, 6, 0.3, 0.03):
        cands = p3p_candidates(obj[:3], px[:3], K)
        depth_err = [np.abs(target_points_camera(obj, c)[:, 2] - P[:, 2]).max() for c in cands]
        assert min(depth_err) < 1e-6
        pose = solve_target_pose(obj[:3], px[:3], K, areas=marker_image_areas(P[:3], 800.0))
        np.testing.assert_allclose(target_points_camera(obj, pose)[:, 2], P[:, 2], atol=1e-6)


@pytest.mark.parametrize("angle", [0.0, 0.15, 0.3, 0.5])
@pytest.mark.parametrize("cover", [0.6, 0.9])
def test_first_image_with_three_clean_markers_has_the_true_depths_and_tracking_survives(angle, cover):
    """A sphere covers most of marker 0 (suspect at 0.6, missing at 0.9) on the first image
    after reset: the pose of the other three is the true one (P3P chosen by their areas, not an
    arbitrary one of its four poses, which put the depths 6-22 cm off), and on the next, clean
    image every marker is ok, at its true depth."""
    from occlusion_ibvs_env.perception import MARKER_RADIUS, ImagePerception

    rot = np.array([[math.cos(angle), 0.0, math.sin(angle)], [0.0, 1.0, 0.0],
                    [-math.sin(angle), 0.0, math.cos(angle)]])
    pts = _OBJ @ rot.T + [0.0, 0.0, 0.5]
    per = ImagePerception(_OBJ, pts[:, :2] / pts[:, 2:], _F, _PP, 0.025)
    c0 = _F * pts[0, :2] / pts[0, 2] + _PP
    R = 30.0
    first = per.measure(_synthetic_image(((c0[0] - R + cover * _F * MARKER_RADIUS / pts[0, 2], c0[1]), R), pts=pts))
    assert first.status[0] != STATUS_OK and (first.status[1:] == STATUS_OK).all()
    assert first.pnp_points == 3 and first.pnp_ok
    np.testing.assert_allclose(first.depths, pts[:, 2], atol=0.005)
    clean = per.measure(_synthetic_image(pts=pts))
    assert (clean.status == STATUS_OK).all()
    np.testing.assert_allclose(clean.depths, pts[:, 2], atol=0.002)


def test_first_image_with_two_clean_markers_uses_their_areas_only():
    """Marker 0 covered, marker 1 half covered (suspect, used for the pose: only two are
    clean): the suspect's cut area is left out of the choice, a pose is found, and the clean
    markers' depths are within 2 cm (two areas and a biased centroid do not always pick the
    true one of P3P's poses; the suspect and missing markers get the shield's invalid rule)."""
    from occlusion_ibvs_env.perception import ImagePerception

    for angle in (0.0, 0.15, 0.3, 0.5):
        rot = np.array([[math.cos(angle), 0.0, math.sin(angle)], [0.0, 1.0, 0.0],
                        [-math.sin(angle), 0.0, math.cos(angle)]])
        pts = _OBJ @ rot.T + [0.0, 0.0, 0.5]
        c = _F * pts[:, :2] / pts[:, 2:] + _PP
        centre = np.array([c[0, 0] + 40.0, c[0, 1] - 100.0])   # above the image, edge through marker 1
        per = ImagePerception(_OBJ, pts[:, :2] / pts[:, 2:], _F, _PP, 0.025)
        m = per.measure(_synthetic_image((centre, np.linalg.norm(c[1] - centre)), pts=pts))
        assert m.status.tolist() == [STATUS_MISSING, STATUS_SUSPECT, STATUS_OK, STATUS_OK]
        assert m.pnp_ok and m.pnp_points == 3
        np.testing.assert_allclose(m.depths[2:], pts[2:, 2], atol=0.02)
