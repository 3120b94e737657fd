"""The shield's maths: finite differences, derivation identities and validation."""

from __future__ import annotations

from dataclasses import FrozenInstanceError, replace

import numpy as np
import pytest
from scipy.stats import norm

from ibvs_geometry import (
    cone_radius_interaction_row,
    point_interaction_matrix,
    point_velocity_camera,
    project_points,
    radius_interaction_row,
    segment_sphere_occluded,
    sphere_image_radius,
)
from safety import (
    ImageState,
    SafetyFilter,
    cbc_rows,
    confidence_halfwidth,
    disc_confidence_radius,
    fov_rows,
    prcbc_coefficients,
    robust_coefficients,
    tight_coefficients,
)
from ibvs_geometry import interaction_matrix_gradients
from safety.barriers import barrier_terms, barrier_values, fov_quantile_shift, fov_rows_of_features
from safety.constraints import HuberBlock, NormSumBlock, QuadraticBlock
from safety.testing import random_state, true_cbc_values, with_measurement

H = 1e-6  # central-difference step (s)


def _scene(rng):
    """Random 3-D scene in the camera frame: 4 points on a target, a sphere in front."""
    Z = rng.uniform(0.8, 2.0)
    pts = np.column_stack([rng.uniform(-0.2, 0.2, (4, 2)) * Z, Z + rng.uniform(-0.1, 0.1, 4)])
    C = np.array([*rng.uniform(-0.1, 0.1, 2), rng.uniform(0.3, 0.6) * Z])
    R = rng.uniform(0.02, 0.08)
    return pts, C, R


def _moved(points, V, t):
    """Points after the camera moves with constant twist V for time t (first order is enough
    for a central difference of step H: the O(t^2) terms cancel)."""
    P = np.atleast_2d(points)
    return P + t * point_velocity_camera(P, V)


def _state_of(pts, C, R):
    s = project_points(pts)
    c = project_points(C[None])[0]
    return ImageState(features=s, depths=pts[:, 2], obstacle_center=c, obstacle_depth=C[2], obstacle_radius=R)


def test_interaction_matrices_match_finite_differences_of_projection():
    rng = np.random.default_rng(0)
    for _ in range(20):
        pts, C, R = _scene(rng)
        V = rng.normal(size=6)
        # exact motion: dP/dt = -v - w x P is linear, so integrate with a tiny step both ways
        sp = project_points(_moved(pts, V, H))
        sm = project_points(_moved(pts, V, -H))
        fd = (sp - sm) / (2 * H)
        s = project_points(pts)
        L = point_interaction_matrix(s[:, 0], s[:, 1], pts[:, 2])
        np.testing.assert_allclose(L @ V, fd, rtol=1e-6, atol=1e-8)
        # normalized radius R / Z_o against L_r
        Cp, Cm = _moved(C, V, H)[0], _moved(C, V, -H)[0]
        fd_r = (R / Cp[2] - R / Cm[2]) / (2 * H)
        c = project_points(C[None])[0]
        np.testing.assert_allclose(radius_interaction_row(c[0], c[1], C[2], R) @ V, fd_r, rtol=1e-6, atol=1e-9)


def test_cone_radius_row_matches_finite_differences():
    rng = np.random.default_rng(1)
    for _ in range(20):
        _, C, R = _scene(rng)
        V = rng.normal(size=6)

        def rc(P):
            s = P[:2] / P[2]
            return sphere_image_radius(s[0], s[1], P[2], R, "cone")

        fd = (rc(_moved(C, V, H)[0]) - rc(_moved(C, V, -H)[0])) / (2 * H)
        c = C[:2] / C[2]
        np.testing.assert_allclose(cone_radius_interaction_row(c[0], c[1], C[2], R) @ V, fd, rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("radius_model", ["disc", "cone"])
def test_cbc_rows_are_dh_dt_plus_gamma_h(radius_model):
    rng = np.random.default_rng(2)
    gamma = 1.7
    for _ in range(20):
        pts, C, R = _scene(rng)
        V = rng.normal(size=6)
        G, g = cbc_rows(_state_of(pts, C, R), gamma, radius_model)
        hp = barrier_values(_state_of(_moved(pts, V, H), _moved(C, V, H)[0], R), radius_model)
        hm = barrier_values(_state_of(_moved(pts, V, -H), _moved(C, V, -H)[0], R), radius_model)
        h = barrier_values(_state_of(pts, C, R), radius_model)
        np.testing.assert_allclose(G @ V, (hp - hm) / (2 * H), rtol=1e-5, atol=1e-8)
        np.testing.assert_allclose(g, -gamma * h, rtol=1e-12)


@pytest.mark.parametrize("radius_model", ["disc", "cone"])
def test_drift_term_matches_a_moving_obstacle(radius_model):
    """With the obstacle moving at u (camera frame), dh/dt = G V - 2 Ds^T sdot_d - 2 R Rdot_d."""
    rng = np.random.default_rng(3)
    gamma = 2.0
    for _ in range(20):
        pts, C, R = _scene(rng)
        V = rng.normal(size=6)
        u = rng.normal(size=3) * 0.3
        x, y, Z = C[0] / C[2], C[1] / C[2], C[2]
        sdot = np.array([(u[0] - x * u[2]) / Z, (u[1] - y * u[2]) / Z])
        rdot = -R * u[2] / Z**2
        st = _state_of(pts, C, R)
        st = ImageState(
            features=st.features, depths=st.depths, obstacle_center=st.obstacle_center,
            obstacle_depth=st.obstacle_depth, obstacle_radius=R,
            obstacle_image_velocity=sdot, obstacle_radius_rate=rdot,
        )
        G, g = cbc_rows(st, gamma, radius_model, drift=True)
        h = barrier_values(st, radius_model)

        def h_at(t):
            Cm = _moved(C, V, t)[0] + t * u
            return barrier_values(_state_of(_moved(pts, V, t), Cm, R), radius_model)

        dh = (h_at(H) - h_at(-H)) / (2 * H)
        # certificate value G V - g equals dh/dt + gamma h
        np.testing.assert_allclose(G @ V - g, dh + gamma * h, rtol=1e-5, atol=1e-7)


def test_fov_rows_match_finite_differences():
    rng = np.random.default_rng(4)
    gamma = 1.3
    bounds = (-0.4, 0.4, -0.3, 0.3)
    for _ in range(10):
        pts, C, R = _scene(rng)
        V = rng.normal(size=6)
        st = replace(_state_of(pts, C, R), image_bounds=bounds)
        G, g = fov_rows(st, gamma, shift=0.01)

        def hv(P):
            s = project_points(P)
            margins = [bounds[1] - s[:, 0], s[:, 0] - bounds[0], bounds[3] - s[:, 1], s[:, 1] - bounds[2]]
            return np.stack(margins, 1).ravel() - 0.01

        dh = (hv(_moved(pts, V, H)) - hv(_moved(pts, V, -H))) / (2 * H)
        np.testing.assert_allclose(G @ V, dh, rtol=1e-5, atol=1e-8)
        np.testing.assert_allclose(g, -gamma * hv(pts), rtol=1e-12)


def test_interaction_matrix_gradients_match_finite_differences():
    rng = np.random.default_rng(5)
    for _ in range(20):
        x, y, Z = rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), rng.uniform(0.3, 2)
        dx, dy = interaction_matrix_gradients(x, y, Z)
        e = 1e-6
        fdx = (point_interaction_matrix(x + e, y, Z) - point_interaction_matrix(x - e, y, Z)) / (2 * e)
        fdy = (point_interaction_matrix(x, y + e, Z) - point_interaction_matrix(x, y - e, Z)) / (2 * e)
        np.testing.assert_allclose(dx, fdx, atol=1e-8)
        np.testing.assert_allclose(dy, fdy, atol=1e-8)


def test_prcbc_coefficients_follow_design_formula():
    rng = np.random.default_rng(6)
    gamma, e = 1.5, 0.01
    st = random_state(rng)
    A, b, c = prcbc_coefficients(st, gamma, e)
    L = point_interaction_matrix(st.features[:, 0], st.features[:, 1], st.depths)
    Lo = point_interaction_matrix(*st.obstacle_center, st.obstacle_depth)
    Rn = st.obstacle_radius / st.obstacle_depth
    Lr = radius_interaction_row(*st.obstacle_center, st.obstacle_depth, st.obstacle_radius)
    for i in range(4):
        DL = L[i] - Lo
        Ds = st.features[i] - st.obstacle_center
        np.testing.assert_allclose(A[i], DL.T @ DL / gamma**2, atol=1e-15)
        np.testing.assert_allclose(b[i], -(2 / gamma) * (Ds @ DL - 2 * Rn * Lr), atol=1e-14)
        np.testing.assert_allclose(c[i], 2 * Rn**2 + 4 * e**2 - Ds @ Ds, atol=1e-15)


def test_prcbc_identity_with_cbc_including_drift():
    """At e = 0 the PrCBC quadratic equals K(V) - CBC(V)/gamma, K = R^2 + 2 R l/gamma + ||a||^2/gamma^2."""
    rng = np.random.default_rng(7)
    gamma = 0.8
    for _ in range(10):
        st0 = random_state(rng)
        st = replace(st0, obstacle_image_velocity=rng.normal(size=2) * 0.1, obstacle_radius_rate=0.02)
        A, b, c = prcbc_coefficients(st, gamma, 0.0, drift=True)
        G, g = cbc_rows(st, gamma, drift=True)
        t = barrier_terms(st, drift=True)
        for _ in range(5):
            V = rng.normal(size=6)
            a = t.DL @ V + t.a0
            ell = t.L_r @ V + t.l0
            K = t.R_n**2 + 2 * t.R_n * ell / gamma + np.einsum("mk,mk->m", a, a) / gamma**2
            Q = np.einsum("i,mij,j->m", V, A, V) + b @ V + c
            np.testing.assert_allclose(Q, K - (G @ V - g) / gamma, atol=1e-12)


def test_confidence_sets_have_their_probability():
    rng = np.random.default_rng(8)
    std, sigma = 0.004, 0.9
    w = rng.normal(0, std, size=(400_000, 2))
    e = confidence_halfwidth(sigma, std)
    assert e == pytest.approx(std * norm.ppf((1 + np.sqrt(sigma)) / 2))
    p_box = np.mean(np.all(np.abs(w) <= e, axis=1))
    r = disc_confidence_radius(sigma, std)
    p_disc = np.mean(np.linalg.norm(w, axis=1) <= r)
    assert abs(p_box - sigma) < 3e-3, p_box
    assert abs(p_disc - sigma) < 3e-3, p_disc


def test_tight_constraint_is_the_minimum_over_the_noise_disc():
    """phi(V) = min_{||w||<=r} CBC(V, w) with L at the estimate; checked on a fine grid."""
    rng = np.random.default_rng(9)
    gamma, r = 1.2, 0.02
    ang = np.linspace(0, 2 * np.pi, 721)
    rad = np.linspace(0, r, 201)
    W = (rad[:, None, None] * np.stack([np.cos(ang), np.sin(ang)], -1)[None]).reshape(-1, 2)
    for _ in range(10):
        st = random_state(rng)
        blk = HuberBlock(tight_coefficients(st, gamma, r))
        for _ in range(4):
            V = rng.normal(size=6) * 0.5
            vals = true_cbc_values(st, V, np.repeat(W[:, None, :], 4, 1), np.zeros_like(W), gamma, "estimate")
            phi = blk.values(V)
            assert np.all(phi <= vals.min(axis=0) + 1e-12)
            np.testing.assert_allclose(phi, vals.min(axis=0), atol=1e-6 * (1 + np.abs(phi).max()))


@pytest.mark.parametrize("block_kind", ["prcbc", "tight", "robust"])
def test_block_gradients_and_curvature_match_finite_differences(block_kind):
    rng = np.random.default_rng(10)
    for _ in range(10):
        st = random_state(rng)
        if block_kind == "prcbc":
            blk = QuadraticBlock(*prcbc_coefficients(st, 1.5, 0.01))
        elif block_kind == "tight":
            blk = HuberBlock(tight_coefficients(st, 1.5, 0.01))
        else:
            blk = NormSumBlock(robust_coefficients(st, 1.5, 0.01))
        V = rng.normal(size=6) * 0.3
        f, J = blk.evaluate(V)
        e = 1e-6
        fd = np.stack([(blk.values(V + e * d) - blk.values(V - e * d)) / (2 * e) for d in np.eye(6)], 1)
        np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-7)
        lam = rng.uniform(0, 1, size=4)
        Hc = blk.curvature(lam)
        fd_h = np.stack(
            [-(lam @ (blk.evaluate(V + e * d)[1] - blk.evaluate(V - e * d)[1])) / (2 * e) for d in np.eye(6)], 1
        )
        blk.evaluate(V)
        np.testing.assert_allclose(Hc, fd_h, rtol=1e-4, atol=1e-6)
        assert np.linalg.eigvalsh(0.5 * (Hc + Hc.T)).min() >= -1e-10  # concave constraints


def test_robust_gradients_are_the_true_cbc_state_gradients():
    """g_i and g_o (the first two norm terms) are dC/ds_i and dC/ds_o of the true CBC."""
    rng = np.random.default_rng(11)
    gamma = 1.4
    for _ in range(10):
        st = random_state(rng)
        rc = robust_coefficients(st, gamma, 0.01)
        V = rng.normal(size=6) * 0.4
        e = 1e-6
        for i in range(4):
            g_i = rc.M[i, 0, :2] @ V + rc.n[i, 0, :2]
            g_o = rc.M[i, 1, :2] @ V + rc.n[i, 1, :2]
            fd_i = np.zeros(2)
            fd_o = np.zeros(2)
            for k in range(2):
                w = np.zeros((1, 4, 2))
                w[0, i, k] = e
                wo = np.zeros((1, 2))
                # true state = s_hat - w, so dC/ds = -(C(w=+e) - C(w=-e)) / 2e
                fd_i[k] = -(true_cbc_values(st, V, w, wo, gamma)[0, i]
                            - true_cbc_values(st, V, -w, wo, gamma)[0, i]) / (2 * e)
                wo2 = np.zeros((1, 2))
                wo2[0, k] = e
                z = np.zeros((1, 4, 2))
                fd_o[k] = -(true_cbc_values(st, V, z, wo2, gamma)[0, i]
                            - true_cbc_values(st, V, z, -wo2, gamma)[0, i]) / (2 * e)
            np.testing.assert_allclose(g_i, fd_i, rtol=1e-5, atol=1e-7)
            np.testing.assert_allclose(g_o, fd_o, rtol=1e-5, atol=1e-7)


def test_robust_bound_holds_for_every_noise_in_the_discs():
    """C_true(V; s_hat - w) >= robust f(V) for all ||w_i||, ||w_o|| <= r1 (disc model, rigorous)."""
    rng = np.random.default_rng(12)
    gamma, r1 = 1.0, 0.012  # r1 about 3x the default noise radius: stresses the remainder
    worst = np.inf
    for _ in range(40):
        st = random_state(rng)
        blk = NormSumBlock(robust_coefficients(st, gamma, r1))
        for _ in range(3):
            V = rng.normal(size=6) * np.array([0.5, 0.5, 0.5, 1, 1, 1])
            f = blk.values(V)
            n = 3000
            a_i = rng.uniform(0, 2 * np.pi, (n, 4))
            a_o = rng.uniform(0, 2 * np.pi, n)
            rad_i = r1 * np.sqrt(rng.uniform(0, 1, (n, 4)))
            rad_i[: n // 2] = r1  # half on the boundary, where the worst case lies
            w_i = rad_i[..., None] * np.stack([np.cos(a_i), np.sin(a_i)], -1)
            w_o = r1 * np.stack([np.cos(a_o), np.sin(a_o)], -1)
            C = true_cbc_values(st, V, w_i, w_o, gamma)
            gap = (C - f[None]).min()
            worst = min(worst, gap)
    assert worst >= -1e-12, f"robust bound violated by {worst:.3e}"


def test_cone_model_is_conservative_and_disc_is_not():
    """3-D truth: ||Ds|| >= R_c never occluded; the disc R/Z_o has counterexamples."""
    rng = np.random.default_rng(13)
    n_disc_fail = 0
    n_cone_fail = 0
    n_cone_checked = 0
    for _ in range(20000):
        C = np.array([*rng.uniform(-0.5, 0.5, 2), rng.uniform(0.3, 1.5)])
        R = rng.uniform(0.03, 0.15)
        if np.linalg.norm(C) <= R * 1.05:
            continue
        c = C[:2] / C[2]
        R_c = sphere_image_radius(c[0], c[1], C[2], R, "cone")
        R_d = R / C[2]
        d = rng.uniform(0.8, 1.5) * R_c if np.isfinite(R_c) else 1.0
        phi = rng.uniform(0, 2 * np.pi)
        s = c + d * np.array([np.cos(phi), np.sin(phi)])
        Zp = C[2] + rng.uniform(0.05, 1.0)  # the feature is behind the obstacle centre
        P = np.array([s[0] * Zp, s[1] * Zp, Zp])
        occ = segment_sphere_occluded(P[None], C, R)[0]
        if np.isfinite(R_c) and d >= R_c:
            n_cone_checked += 1
            n_cone_fail += int(occ)
        if d >= R_d and occ:
            n_disc_fail += 1
    assert n_cone_checked > 5000
    assert n_cone_fail == 0, f"cone model missed {n_cone_fail} occlusions"
    assert n_disc_fail > 0, "expected the disc model to miss some off-axis occlusions"


@pytest.mark.parametrize(
    "field, value",
    [
        ("features", np.full((4, 2), np.nan)),
        ("features", np.zeros((4, 3))),
        ("depths", np.array([1.0, 1.0, -1.0, 1.0])),
        ("depths", np.ones(3)),
        ("obstacle_center", np.array([0.0, np.inf])),
        ("obstacle_depth", 0.0),
        ("obstacle_radius", np.nan),
        ("image_bounds", (0.4, -0.4, -0.3, 0.3)),
        ("obstacle_image_velocity", np.array([np.nan, 0.0])),
    ],
)
def test_image_state_rejects_bad_values_naming_the_field(field, value):
    kw = dict(
        features=np.zeros((4, 2)) + 0.1,
        depths=np.ones(4),
        obstacle_center=np.zeros(2),
        obstacle_depth=0.5,
        obstacle_radius=0.02,
    )
    kw[field] = value
    if field == "obstacle_image_velocity":
        kw["obstacle_radius_rate"] = 0.0
    with pytest.raises(ValueError, match=field):
        ImageState(**kw)


def test_image_state_is_immutable():
    st = random_state(np.random.default_rng(14))
    with pytest.raises(FrozenInstanceError):
        st.obstacle_depth = 3.0
    with pytest.raises(ValueError):
        st.features[0, 0] = 1.0
    st2 = with_measurement(st, st.features + 0.01, st.obstacle_center)
    assert not np.allclose(st2.features, st.features)


# ------------------------------------------------------- robust remainder, piece by piece
def _jacobian_and_hessians(x, y, Z, V):
    """J = d(L V)/d(x, y) (2, 2) and the Hessians (2, 2, 2) of the two rows of L V, by
    central differences of point_interaction_matrix (exact: L V is quadratic in x, y)."""
    e, h = 1e-3, 1e-2

    def LV(a, b):
        return point_interaction_matrix(a, b, Z) @ V

    J = np.column_stack([(LV(x + e, y) - LV(x - e, y)) / (2 * e), (LV(x, y + e) - LV(x, y - e)) / (2 * e)])
    Hxx = (LV(x + h, y) - 2 * LV(x, y) + LV(x - h, y)) / h**2
    Hyy = (LV(x, y + h) - 2 * LV(x, y) + LV(x, y - h)) / h**2
    Hxy = (LV(x + h, y + h) - LV(x + h, y - h) - LV(x - h, y + h) + LV(x - h, y - h)) / (4 * h * h)
    return J, np.array([[[Hxx[k], Hxy[k]], [Hxy[k], Hyy[k]]] for k in range(2)])


def _disc_grid(r1, n=48):
    """Noise pairs (w_i, w_o): n x n angles on the circles of radius r1 and r1/2."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ai, ao = np.meshgrid(a, a, indexing="ij")
    wi, wo = [], []
    for ri in (r1, 0.5 * r1):
        for ro in (r1, 0.5 * r1):
            wi.append(ri * np.stack([np.cos(ai), np.sin(ai)], -1).reshape(-1, 2))
            wo.append(ro * np.stack([np.cos(ao), np.sin(ao)], -1).reshape(-1, 2))
    return np.concatenate(wi), np.concatenate(wo)


def test_robust_remainder_terms_bound_their_pieces_and_are_tight():
    """Each second-order term of robust_coefficients bounds its piece of the exact CBC.

    With ``d = w_o - w_i`` and ``q(w) = (w^T H1 w, w^T H2 w)`` the exact disc-model CBC at
    the true state ``s_hat - w`` is (checked here to 1e-12 against true_cbc_values)

        C = C_hat + first order + gamma ||d||^2 + P2 + Pk,
        P2 = 2 d^T (-J_i w_i + J_o w_o),
        Pk = Ds_hat^T (q(w_i) - q(w_o)) + d^T (q(w_i) - q(w_o)),

    and the norm terms 2-3 (``4 r1^2 ||J||_F``) must bound ``max |P2|``, term 4
    (``sqrt(6) ||(wx, wy)|| (2 r1^2 ||Ds_hat|| + 4 r1^3)``) ``max |Pk|`` over the two discs
    (brute force on a grid). Tightness: the worst ratio of P2 reaches 0.8 of its bound
    (pure rotations with a feature near the obstacle), so halving ``alpha[:, 2]`` or
    ``alpha[:, 3]`` breaks rigour; term 4 is loose by exactly sqrt(6) in its leading part
    (the spread of ``Ds^T q(w)`` over the circle is ``2 ||(wx, wy)|| ||Ds|| r1^2``), and
    the ratio must reach 0.38: a doubled term fails.
    """
    rng = np.random.default_rng(21)
    gamma, r1 = 1.3, 0.01
    W_i, W_o = _disc_grid(r1)
    d = W_o - W_i
    ratio23, ratio4 = [], []
    for _ in range(12):
        st = random_state(rng)
        rc = robust_coefficients(st, gamma, r1)
        x_o, y_o = st.obstacle_center
        Z_o, R = st.obstacle_depth, st.obstacle_radius
        Lo = point_interaction_matrix(x_o, y_o, Z_o)
        twists = [rng.normal(size=6) * np.array([0.5, 0.5, 0.5, 1, 1, 1]) for _ in range(2)]
        twists += [np.array([0, 0, 0, 1.0, 0, 0]), np.array([0, 0, 0, 0, -1.0, 0])]
        for V in twists:
            Jo, Ho = _jacobian_and_hessians(x_o, y_o, Z_o, V)
            Lr0 = radius_interaction_row(x_o, y_o, Z_o, R)
            dLr = np.array([(radius_interaction_row(x_o - w[0], y_o - w[1], Z_o, R) - Lr0) @ V for w in W_o])
            C_hat = true_cbc_values(st, V, np.zeros((1, 4, 2)), np.zeros((1, 2)), gamma)[0]
            for i in range(st.num_features):
                x, y = st.features[i]
                Ji, Hi = _jacobian_and_hessians(x, y, st.depths[i], V)
                Dh = st.features[i] - st.obstacle_center
                jw = -W_i @ Ji.T + W_o @ Jo.T
                P2 = 2 * np.einsum("nk,nk->n", d, jw)
                dq = np.einsum("na,kab,nb->nk", W_i, Hi, W_i) - np.einsum("na,kab,nb->nk", W_o, Ho, W_o)
                Pk = dq @ Dh + np.einsum("nk,nk->n", d, dq)
                # the decomposition is exact (so the pieces below are the true ones)
                wi = np.zeros((len(W_i), 4, 2))
                wi[:, i] = W_i
                C = true_cbc_values(st, V, wi, W_o, gamma)[:, i]
                a_hat = (point_interaction_matrix(x, y, st.depths[i]) - Lo) @ V
                first = 2 * d @ a_hat + 2 * jw @ Dh + 2 * gamma * d @ Dh - 2 * (R / Z_o) * dLr
                rest = C - (C_hat[i] + first + gamma * np.einsum("nk,nk->n", d, d) + P2 + Pk)
                assert np.abs(rest).max() < 1e-11, np.abs(rest).max()
                b = rc.alpha[i] * np.sqrt(((rc.M[i] @ V + rc.n[i]) ** 2).sum(-1) + rc.eps**2)
                ratio23.append(np.abs(P2).max() / (b[2] + b[3]))
                ratio4.append(np.abs(Pk).max() / b[4])
    assert max(ratio23) <= 1.0, f"J terms do not bound the second-order cross term: ratio {max(ratio23):.3f}"
    assert max(ratio4) <= 1.0, f"(wx, wy) term does not bound the curvature terms: ratio {max(ratio4):.3f}"
    assert max(ratio23) >= 0.8, f"J terms looser than derived: best ratio {max(ratio23):.3f}"
    assert max(ratio4) >= 0.38, f"(wx, wy) term looser than sqrt(6) x exact: best ratio {max(ratio4):.3f}"


def test_fov_quantile_shift_has_its_probability():
    """q = std Phi^-1(sigma) (hand value) and Pr(shifted measured barrier <= true one) = sigma."""
    std = 0.004
    q = fov_quantile_shift(0.9, std)
    assert q == pytest.approx(std * 1.2815515655446004, rel=1e-12)
    assert fov_quantile_shift(0.5, std) == pytest.approx(0.0, abs=1e-18)
    rng = np.random.default_rng(22)
    x_true = 0.35
    x_hat = x_true + rng.normal(0.0, std, 400_000)  # measurement = truth + noise
    x_max = 0.4
    holds = (x_max - x_hat - q) <= (x_max - x_true)  # measured, shifted barrier is the smaller
    assert abs(holds.mean() - 0.9) < 3e-3, holds.mean()
    # the same shift on the lower bound: x - x_min - q
    holds_lo = (x_hat - (-0.4) - q) <= (x_true - (-0.4))
    assert abs(holds_lo.mean() - 0.9) < 3e-3, holds_lo.mean()
    with pytest.raises(ValueError, match="sigma"):
        fov_quantile_shift(1.0, std)
    with pytest.raises(ValueError, match="std"):
        fov_quantile_shift(0.9, -1.0)


def test_filter_uses_the_quantile_shift_in_probabilistic_modes_only():
    for mode, expected in (("cbc", 0.0), ("prcbc", 0.004 * norm.ppf(0.8)), ("prcbc_robust", 0.004 * norm.ppf(0.8))):
        f = SafetyFilter(mode=mode, confidence=0.8, noise_std=0.004, fov=True)
        assert f.fov_shift == pytest.approx(expected, rel=1e-12, abs=1e-18)


def test_fov_rows_of_features_equal_fov_rows():
    st = replace(random_state(np.random.default_rng(23)), image_bounds=(-0.4, 0.4, -0.3, 0.3))
    G, g = fov_rows(st, 1.7, 0.003)
    G2, g2 = fov_rows_of_features(st.features, st.depths, st.image_bounds, 1.7, 0.003)
    np.testing.assert_array_equal(G, G2)
    np.testing.assert_array_equal(g, g2)
    with pytest.raises(ValueError, match="depths"):
        fov_rows_of_features(st.features, -st.depths, st.image_bounds, 1.7)
    with pytest.raises(ValueError, match="image_bounds"):
        fov_rows_of_features(st.features, st.depths, (0.4, -0.4, -0.3, 0.3), 1.7)


def test_barrier_errors_are_shield_errors():
    from safety.exceptions import ConfigError, InputError

    st = random_state(np.random.default_rng(24))
    with pytest.raises(ConfigError, match="gamma"):
        cbc_rows(st, -1.0)
    with pytest.raises(ConfigError, match="radius_model"):
        cbc_rows(st, 1.0, radius_model="ellipse")
    with pytest.raises(InputError, match="drift"):
        cbc_rows(st, 1.0, drift=True)
    with pytest.raises(InputError, match="image_bounds"):
        fov_rows(replace(st, image_bounds=None), 1.0)
    with pytest.raises(InputError, match="features"):
        ImageState(features=[["a", "b"]], depths=[1.0], obstacle_center=[0, 0], obstacle_depth=1, obstacle_radius=0.1)
    with pytest.raises(ConfigError, match="r1"):
        robust_coefficients(st, 1.0, float("nan"))


def _cap_state(x_o, Z_o, R, drift=True):
    f = np.array([[0.05, 0.02], [-0.05, 0.02], [-0.05, -0.03], [0.05, -0.03]])
    kw = dict(features=f, depths=np.full(4, 1.5), obstacle_center=np.array([x_o, 0.01]), obstacle_depth=Z_o,
              obstacle_radius=R)
    if drift:
        kw.update(obstacle_image_velocity=np.array([0.03, -0.02]), obstacle_radius_rate=0.01)
    return ImageState(**kw)


def _check_capped(st, gamma=1.5):
    from safety.barriers import CONE_RADIUS_CAP

    t = barrier_terms(st, "cone", drift=True)
    assert t.radius_capped and t.R_n == CONE_RADIUS_CAP and not t.L_r.any() and t.l0 == 0.0
    Ds = st.features - st.obstacle_center
    h = (Ds**2).sum(1) - CONE_RADIUS_CAP**2
    np.testing.assert_allclose(t.h, h, rtol=1e-15)
    G, g = cbc_rows(st, gamma, "cone", drift=True)
    # CBC with the constant cap: G = 2 Ds^T DL, g = -gamma h - 2 Ds^T a0 with a0 = -sdot
    np.testing.assert_allclose(g, -gamma * h + 2.0 * Ds @ st.obstacle_image_velocity, rtol=1e-14)
    np.testing.assert_allclose(G, 2.0 * np.einsum("mk,mkj->mj", Ds, t.DL), rtol=1e-14, atol=1e-17)
    filt = SafetyFilter(mode="cbc", gamma=gamma, radius_model="cone", obstacle_drift=True)
    assert not filt.project(st, np.zeros(6)).feasible


def test_cone_radius_beyond_the_cap_gives_flagged_capped_terms():
    """Camera inside the sphere: R_c = inf, replaced by the cap (rate 0), flagged, infeasible."""
    _check_capped(_cap_state(0.0, 0.5, 0.6))


def test_cone_radius_cap_reached_at_a_difference_point_is_flagged():
    """R_c just below the cap, but the central difference of its drift rate crosses it."""
    from safety.barriers import _CONE_FD_STEP, CONE_RADIUS_CAP

    Z_o, R = 0.5, 0.45  # R < Z_o: R_c is finite everywhere and grows past the cap off axis

    def rc(x):
        return sphere_image_radius(x, 0.01, Z_o, R, "cone")

    lo, hi = 0.0, 2.0  # rc(lo) < cap < rc(hi) (inf beyond the horizon)
    assert rc(lo) < CONE_RADIUS_CAP and not rc(hi) <= CONE_RADIUS_CAP
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if rc(mid) <= CONE_RADIUS_CAP else (lo, mid)
    x_o = lo - 0.25 * _CONE_FD_STEP
    assert rc(x_o) <= CONE_RADIUS_CAP < rc(x_o + _CONE_FD_STEP)
    st = _cap_state(x_o, Z_o, R)
    assert not barrier_terms(st, "cone", drift=False).radius_capped  # at the state it is below the cap
    _check_capped(st)
    # the robust variant's radius gradients cross it too: same capped certificate
    gamma = 1.5
    rc_ = robust_coefficients(replace(st, obstacle_image_velocity=None, obstacle_radius_rate=None), gamma, 0.01, "cone")
    Ds = st.features - st.obstacle_center
    np.testing.assert_allclose(rc_.c0, gamma * ((Ds**2).sum(1) - CONE_RADIUS_CAP**2), rtol=1e-14)
    np.testing.assert_allclose(rc_.n[:, 1, :2], -2.0 * gamma * Ds, rtol=1e-14)


@pytest.mark.parametrize("drift", [False, True])
def test_robust_gradients_with_the_cone_radius_match_finite_differences(drift):
    """g_i, g_o of the cone model: dC/ds of C(V; s_i, s_o) = 2 Ds^T (DL(s) V + a0)
    - 2 R_c(s_o) (L_c(s_o) V + l0) + gamma (||Ds||^2 - R_c(s_o)^2), written here from
    ibvs_geometry (a0, l0 held at the measurement, as in the derivation)."""
    rng = np.random.default_rng(25)
    gamma = 1.2
    for _ in range(8):
        st = random_state(rng)
        if drift:
            st = replace(st, obstacle_image_velocity=rng.normal(size=2) * 0.05, obstacle_radius_rate=0.02)
        t = barrier_terms(st, "cone", drift)
        rc = robust_coefficients(st, gamma, 0.01, "cone", drift)
        Z_o, R = st.obstacle_depth, st.obstacle_radius

        def C(V, s_i, s_o, Z_i):
            Rc = sphere_image_radius(s_o[0], s_o[1], Z_o, R, "cone")
            Lc = cone_radius_interaction_row(s_o[0], s_o[1], Z_o, R)
            Ds = s_i - s_o
            DL = point_interaction_matrix(s_i[0], s_i[1], Z_i) - point_interaction_matrix(s_o[0], s_o[1], Z_o)
            a = DL @ V + t.a0
            return 2 * Ds @ a - 2 * Rc * (Lc @ V + t.l0) + gamma * (Ds @ Ds - Rc**2)

        e = 1e-6
        for _ in range(2):
            V = rng.normal(size=6) * 0.4
            for i in range(st.num_features):
                s_i, s_o, Z_i = st.features[i], st.obstacle_center, st.depths[i]
                fd_i = np.array([(C(V, s_i + e * d, s_o, Z_i) - C(V, s_i - e * d, s_o, Z_i)) / (2 * e)
                                 for d in np.eye(2)])
                fd_o = np.array([(C(V, s_i, s_o + e * d, Z_i) - C(V, s_i, s_o - e * d, Z_i)) / (2 * e)
                                 for d in np.eye(2)])
                np.testing.assert_allclose(rc.M[i, 0, :2] @ V + rc.n[i, 0, :2], fd_i, rtol=1e-5, atol=1e-7)
                np.testing.assert_allclose(rc.M[i, 1, :2] @ V + rc.n[i, 1, :2], fd_o, rtol=1e-5, atol=1e-7)


def test_robust_coefficients_follow_design_formula():
    """The five norm terms are, as documented, r1 ||g_i||, r1 ||g_o||, 4 r1^2 ||J_i(V)||_F,
    4 r1^2 ||J_o(V)||_F and sqrt(6) (2 r1^2 ||Ds_hat|| + 4 r1^3) ||(wx, wy)||, with J from
    central differences of point_interaction_matrix (exact: L is quadratic in x, y). The
    rigour of the sum is tested above; this pins each factor (a halved one that happened to
    stay a valid bound would pass the rigour test)."""
    rng = np.random.default_rng(26)
    gamma, r1 = 1.1, 0.007
    e = 1e-3
    for _ in range(10):
        st = random_state(rng)
        rc = robust_coefficients(st, gamma, r1)
        for _ in range(3):
            V = rng.normal(size=6)

            def J(x, y, Z):
                return np.column_stack([
                    (point_interaction_matrix(x + e, y, Z) - point_interaction_matrix(x - e, y, Z)) @ V / (2 * e),
                    (point_interaction_matrix(x, y + e, Z) - point_interaction_matrix(x, y - e, Z)) @ V / (2 * e),
                ])

            Jo = np.linalg.norm(J(*st.obstacle_center, st.obstacle_depth))
            for i in range(st.num_features):
                Ji = np.linalg.norm(J(*st.features[i], st.depths[i]))
                Ds = np.linalg.norm(st.features[i] - st.obstacle_center)
                norms = np.linalg.norm(rc.M[i] @ V + rc.n[i], axis=1)
                terms = rc.alpha[i] * norms
                np.testing.assert_allclose(rc.alpha[i, :2], [r1, r1], rtol=1e-15)
                np.testing.assert_allclose(terms[2], 4 * r1**2 * Ji, rtol=1e-8)
                np.testing.assert_allclose(terms[3], 4 * r1**2 * Jo, rtol=1e-8)
                np.testing.assert_allclose(
                    terms[4], np.sqrt(6) * (2 * r1**2 * Ds + 4 * r1**3) * np.hypot(V[3], V[4]), rtol=1e-12
                )
        assert rc.eps == pytest.approx(1e-6)
