"""Shared vision geometry: projection, interaction rows, sphere image and 3-D occlusion."""

import numpy as np
import pytest

from ibvs_geometry import (
    cone_radius_interaction_row,
    interaction_matrix_stack,
    min_feature_obstacle_distance,
    normalized_to_pixels,
    pixels_to_normalized,
    point_interaction_matrix,
    point_velocity_camera,
    project_points,
    radius_interaction_row,
    segment_sphere_occluded,
    sphere_image_radius,
)


def test_projection_matches_hand_computation():
    P = np.array([[0.1, -0.05, 0.5], [0.0, 0.0, 2.0], [-0.3, 0.2, 1.0]])
    s = project_points(P)
    np.testing.assert_allclose(s, [[0.2, -0.1], [0.0, 0.0], [-0.3, 0.2]], atol=1e-15)
    q = normalized_to_pixels(s, 800.0, (320.0, 240.0))
    np.testing.assert_allclose(q, [[480.0, 160.0], [320.0, 240.0], [80.0, 400.0]], atol=1e-12)
    np.testing.assert_allclose(pixels_to_normalized(q, 800.0, (320.0, 240.0)), s, atol=1e-15)


def test_projection_rejects_points_behind_camera():
    with pytest.raises(ValueError, match="Z <= 0"):
        project_points(np.array([[0.0, 0.0, -1.0]]))


def _rotation_exp(w):
    th = np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K


def _move_points(P, V, h):
    """Exact camera-frame coordinates after the camera moves by the constant twist V for time h.

    A camera displaced by the rigid motion exp(h [v; w]) sees a static point at
    R^T (P - t); for the central difference we only need first order in h, so the
    displacement is taken as rotation exp(h w) and translation h v.
    """
    R = _rotation_exp(h * V[3:])
    t = h * V[:3]
    return (P - t) @ R


@pytest.mark.parametrize("seed", range(5))
def test_point_interaction_matrix_against_central_differences(seed):
    rng = np.random.default_rng(seed)
    P = np.column_stack((rng.uniform(-0.4, 0.4, 6), rng.uniform(-0.3, 0.3, 6), rng.uniform(0.3, 1.5, 6)))
    V = rng.normal(size=6)
    h = 1e-6
    fd = (project_points(_move_points(P, V, h)) - project_points(_move_points(P, V, -h))) / (2 * h)
    s = project_points(P)
    L = point_interaction_matrix(s[:, 0], s[:, 1], P[:, 2])
    np.testing.assert_allclose(L @ V, fd, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(interaction_matrix_stack(s, P[:, 2]) @ V, fd.reshape(-1), rtol=1e-6, atol=1e-8)
    # and the velocity field itself: dP/dt = -v - w x P
    fdP = (_move_points(P, V, h) - _move_points(P, V, -h)) / (2 * h)
    np.testing.assert_allclose(point_velocity_camera(P, V), fdP, rtol=1e-6, atol=1e-8)


def test_scalar_interaction_matrix_shape_and_values():
    L = point_interaction_matrix(0.1, -0.2, 0.5)
    assert L.shape == (2, 6)
    np.testing.assert_allclose(L[0], [-2.0, 0.0, 0.2, -0.02, -1.01, -0.2])
    np.testing.assert_allclose(L[1], [0.0, -2.0, -0.4, 1.04, 0.02, -0.1])


@pytest.mark.parametrize("model", ["disc", "cone"])
@pytest.mark.parametrize("seed", range(4))
def test_radius_rows_against_central_differences(model, seed):
    rng = np.random.default_rng(100 + seed)
    C = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.3, 0.9)])
    R = 0.04
    V = rng.normal(size=6)
    h = 1e-6

    def radius(Cm):
        return sphere_image_radius(Cm[0] / Cm[2], Cm[1] / Cm[2], Cm[2], R, model)

    Cp, Cm = _move_points(C[None], V, h)[0], _move_points(C[None], V, -h)[0]
    fd = (radius(Cp) - radius(Cm)) / (2 * h)
    x, y, Z = C[0] / C[2], C[1] / C[2], C[2]
    row = radius_interaction_row(x, y, Z, R) if model == "disc" else cone_radius_interaction_row(x, y, Z, R)
    np.testing.assert_allclose(row @ V, fd, rtol=1e-5, atol=1e-8)


def test_cone_radius_is_exact_on_axis_and_larger_off_axis():
    R, Z = 0.05, 0.5
    # on the axis the cone's image is the circle of radius tan(alpha); the rho smoothing
    # (CONE_RHO_EPS = 1e-4) inflates it by a relative 1e-5
    tan_alpha = R / np.sqrt(Z**2 - R**2)
    on_axis = sphere_image_radius(0.0, 0.0, Z, R, "cone")
    assert tan_alpha <= on_axis <= tan_alpha * (1 + 2e-5)
    assert sphere_image_radius(0.3, 0.1, Z, R, "cone") > sphere_image_radius(0.3, 0.1, Z, R, "disc")
    assert sphere_image_radius(0.0, 0.0, 0.04, R, "cone") == np.inf  # camera inside the sphere
    with pytest.raises(ValueError, match="unknown sphere radius model"):
        sphere_image_radius(0.0, 0.0, Z, R, "ellipse")


def test_cone_disc_is_conservative_and_paper_disc_is_not():
    """Monte Carlo: outside the cone disc no feature is occluded in 3-D; the paper's disc misses some."""
    rng = np.random.default_rng(7)
    n = 20000
    R = 0.05
    C = np.column_stack((rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n), rng.uniform(0.2, 0.8, n)))
    # features behind the sphere, in random directions
    P = np.column_stack((rng.uniform(-0.6, 0.6, n), rng.uniform(-0.6, 0.6, n), rng.uniform(0.9, 1.5, n)))
    missed_cone = missed_disc = 0
    for Ci, Pi in zip(C, P, strict=True):
        occ = segment_sphere_occluded(Pi[None], Ci, R)[0]
        s, so = Pi[:2] / Pi[2], Ci[:2] / Ci[2]
        d = np.linalg.norm(s - so)
        if occ and d >= sphere_image_radius(so[0], so[1], Ci[2], R, "cone"):
            missed_cone += 1
        if occ and d >= R / Ci[2]:
            missed_disc += 1
    assert missed_cone == 0
    assert missed_disc > 0, "expected the paper's disc R/Z_o to miss some off-axis occlusions"


def test_segment_sphere_occlusion_hand_cases():
    R = 0.05
    feature = np.array([[0.0, 0.0, 1.0]])
    # in front, on the line of sight
    assert segment_sphere_occluded(feature, np.array([0.0, 0.0, 0.5]), R)[0]
    # off to the side
    assert not segment_sphere_occluded(feature, np.array([0.2, 0.0, 0.5]), R)[0]
    # behind the target: the segment stops at the feature
    assert not segment_sphere_occluded(feature, np.array([0.0, 0.0, 1.2]), R)[0]
    # behind the camera
    assert not segment_sphere_occluded(feature, np.array([0.0, 0.0, -0.3]), R)[0]
    # grazing: the line of sight passes at exactly R (not occluded) or just inside (occluded)
    assert not segment_sphere_occluded(feature, np.array([R, 0.0, 0.5]), R)[0]
    assert segment_sphere_occluded(feature, np.array([R - 1e-6, 0.0, 0.5]), R)[0]
    # the sphere contains the feature point itself
    assert segment_sphere_occluded(feature, np.array([0.0, 0.03, 1.02]), R)[0]


def test_min_feature_obstacle_distance():
    s = np.array([[0.1, 0.0], [0.0, 0.3]])
    assert min_feature_obstacle_distance(s, np.array([0.0, 0.0]), 0.05) == pytest.approx(0.05)
    # off-centre obstacle (hand numbers): distances 0.5 and sqrt(0.2^2 + 0.15^2) = 0.25 from (0.1, 0.2)
    s = np.array([[0.1, -0.3], [-0.1, 0.35]])
    assert min_feature_obstacle_distance(s, np.array([0.1, 0.2]), 0.05) == pytest.approx(0.2)


def test_cone_radius_smoothing_keeps_the_axis_rate_defined():
    """rho is smoothed to sqrt(rho^2 + eps^2): on the axis R_c is strictly inflated and its
    rate row finite (it would divide by rho = 0), equal to central differences."""
    from ibvs_geometry.sphere import CONE_RHO_EPS

    R, Z = 0.05, 0.5
    tau = R / np.sqrt(Z**2 - R**2)
    on_axis = sphere_image_radius(0.0, 0.0, Z, R, "cone")
    t = CONE_RHO_EPS
    assert on_axis == pytest.approx(tau * (1 + t * t) / (1 - t * tau), rel=1e-14)
    assert on_axis > tau
    row = cone_radius_interaction_row(0.0, 0.0, Z, R)
    assert np.all(np.isfinite(row))
    V = np.array([0.1, -0.2, 0.3, 0.2, -0.1, 0.4])
    C = np.array([0.0, 0.0, Z])
    h = 1e-7
    Cp, Cm = _move_points(C[None], V, h)[0], _move_points(C[None], V, -h)[0]
    fd = (sphere_image_radius(Cp[0] / Cp[2], Cp[1] / Cp[2], Cp[2], R, "cone")
          - sphere_image_radius(Cm[0] / Cm[2], Cm[1] / Cm[2], Cm[2], R, "cone")) / (2 * h)
    np.testing.assert_allclose(row @ V, fd, rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("seed", range(3))
def test_depth_rate_against_central_differences_and_velocity_field(seed):
    """``dZ/dt = -vz - Z (wx y - wy x)``: the z row of ``dP/dt = -v - w x P``, and the FD of Z."""
    from ibvs_geometry import depth_rate

    rng = np.random.default_rng(200 + seed)
    P = np.column_stack((rng.uniform(-0.4, 0.4, 5), rng.uniform(-0.3, 0.3, 5), rng.uniform(0.3, 1.5, 5)))
    V = rng.normal(size=6)
    s = project_points(P)
    rate = depth_rate(s[:, 0], s[:, 1], P[:, 2], V)
    h = 1e-6
    fd = (_move_points(P, V, h)[:, 2] - _move_points(P, V, -h)[:, 2]) / (2 * h)
    np.testing.assert_allclose(rate, fd, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(rate, point_velocity_camera(P, V)[:, 2], rtol=1e-12, atol=1e-14)
    # scalar call, as the MPC makes for the obstacle centre
    assert depth_rate(float(s[0, 0]), float(s[0, 1]), float(P[0, 2]), V) == pytest.approx(rate[0], rel=1e-12)
    # hand case: pure vz moves every depth by -vz; a roll about x with y = 0.5, Z = 2 gives -Z y wx
    assert depth_rate(0.1, 0.5, 2.0, np.array([0, 0, 0.3, 0, 0, 0.0])) == pytest.approx(-0.3)
    assert depth_rate(0.1, 0.5, 2.0, np.array([0, 0, 0, 0.4, 0, 0.0])) == pytest.approx(-2.0 * 0.5 * 0.4)
    assert depth_rate(0.1, 0.5, 2.0, np.array([0, 0, 0, 0, 0.4, 0.0])) == pytest.approx(2.0 * 0.1 * 0.4)


def test_sphere_radius_terms_models_and_cap():
    """Disc and cone terms are the underlying functions; an infinite or huge cone radius is capped."""
    from ibvs_geometry import CONE_RADIUS_CAP, sphere_radius_terms

    x, y, Z, R = 0.2, -0.1, 0.5, 0.04
    rn, row = sphere_radius_terms(x, y, Z, R, "disc")
    assert rn == R / Z
    np.testing.assert_array_equal(row, radius_interaction_row(x, y, Z, R))
    rc, row_c = sphere_radius_terms(x, y, Z, R, "cone")
    assert rc == sphere_image_radius(x, y, Z, R, "cone") and R / Z < rc < CONE_RADIUS_CAP
    np.testing.assert_array_equal(row_c, cone_radius_interaction_row(x, y, Z, R))
    # camera inside the sphere (||C|| < R): infinite cone radius -> the cap, zero rate row
    assert sphere_image_radius(0.0, 0.0, 0.03, R, "cone") == np.inf
    rc, row_c = sphere_radius_terms(0.0, 0.0, 0.03, R, "cone")
    assert rc == CONE_RADIUS_CAP and np.all(row_c == 0.0)
    # finite but beyond the cap (view cone close to the horizon): the cap as well
    x_h, Z_h = 3.0, 0.05
    big = sphere_image_radius(x_h, 0.0, Z_h, R, "cone")
    assert CONE_RADIUS_CAP < big < np.inf
    rc, row_c = sphere_radius_terms(x_h, 0.0, Z_h, R, "cone")
    assert rc == CONE_RADIUS_CAP and np.all(row_c == 0.0)
    with pytest.raises(ValueError, match="ellipse"):
        sphere_radius_terms(x, y, Z, R, "ellipse")
