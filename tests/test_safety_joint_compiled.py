"""The joint-space shield's compiled per-step path against its numpy definitions.

``project_joint`` builds the ``prcbc_robust`` certificate with
:func:`safety._arm_kernels.robust_certificate` and the problem on ``y = R qd`` with
:func:`safety._arm_kernels.joint_problem`; :meth:`SafetyFilter.joint_constraints`,
:func:`safety.barriers.robust_coefficients` and :class:`safety.joint.JointMap` are the
documented definitions. The data must agree to rounding, and the answers of the two paths
to 1e-12 wherever the problem is feasible (an infeasible problem's least-violation answer
is not determined to that precision: on the definitions themselves, moving ``v_ref`` by
one ulp moves it by up to ~1e-3; see docs/RESULTS.md, "Joint-space shield speed").
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from _arm_fixtures import make_arm, random_q, spheres_near_arm
from safety import ImageState, InputError, SafetyFilter
from safety._arm_kernels import joint_problem, robust_certificate
from safety.barriers import fov_rows, robust_coefficients, robust_obstacle_data
from safety.joint import JointMap
from safety.solver import STATUS_NAMES
from safety.solver import project_raw
from safety.testing import DEFAULT_NOISE_STD, random_multi_state, random_state

VMAX = np.array([0.25, 0.25, 0.25, 0.6, 0.6, 0.6])


def _filter(mode="prcbc_robust", **kw):
    kw.setdefault("sigma_floor", 0.05)  # the opt-in singularity barrier: its compiled row is tested here
    kw.setdefault("fov", True)
    kw.setdefault("metric", "twist")  # the image metric in joint space: test_safety_metric.py
    return SafetyFilter(mode=mode, confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=VMAX,
                        space="joint", **kw)


def _with_drift(rng, st: ImageState) -> ImageState:
    if np.ndim(st.obstacle_center) == 1:
        return dataclasses.replace(st, obstacle_image_velocity=rng.normal(0, 0.05, 2),
                                   obstacle_radius_rate=float(rng.normal(0, 0.02)))
    M = st.num_obstacles
    return dataclasses.replace(st, obstacle_image_velocity=rng.normal(0, 0.05, (M, 2)),
                               obstacle_radius_rate=rng.normal(0, 0.02, M))


def _states(rng):
    """Single and multi-obstacle states; the last two have a cone radius beyond the cap (the
    camera inside the sphere) for one obstacle, and one near the cap."""
    out = [random_state(rng) for _ in range(6)] + [random_multi_state(rng, 9, 3) for _ in range(3)]
    f = np.array([[0.05, 0.02], [-0.05, 0.02], [-0.05, -0.03], [0.05, -0.03]])
    out.append(ImageState(features=f, depths=np.full(4, 1.5), obstacle_center=np.array([0.0, 0.01]),
                          obstacle_depth=0.5, obstacle_radius=0.6, image_bounds=(-0.5, 0.5, -0.4, 0.4)))
    out.append(ImageState(features=f, depths=np.full(4, 1.5), obstacle_center=np.array([[0.0, 0.01], [0.3, 0.1]]),
                          obstacle_depth=np.array([0.5, 0.9]), obstacle_radius=np.array([0.6, 0.05]),
                          image_bounds=(-0.5, 0.5, -0.4, 0.4)))
    return out


def _compiled(filt, st):
    Rn, Lr, a0, l0, gradR, JLr, general = robust_obstacle_data(st, filt.radius_model, filt.obstacle_drift)
    r1 = filt.robust_radius
    return robust_certificate(st._points, st._point_depths, st.num_features, Rn, Lr, a0, l0, gradR, JLr, general,
                              filt.gamma, r1, r1 * r1, r1**3, filt.fov, np.array(st.image_bounds), filt.fov_shift)


@pytest.mark.parametrize("radius_model", ["disc", "cone"])
@pytest.mark.parametrize("drift", [False, True])
def test_compiled_robust_certificate_equals_robust_coefficients(radius_model, drift):
    rng = np.random.default_rng(31 + 2 * drift + (radius_model == "cone"))
    filt = _filter(radius_model=radius_model, obstacle_drift=drift)
    for st in _states(rng):
        st = _with_drift(rng, st) if drift else st
        rc = robust_coefficients(st, filt.gamma, filt.robust_radius, radius_model, drift)
        G, g = fov_rows(st, filt.gamma, filt.fov_shift)
        q, c0, M, n, alpha, Gf, gf = _compiled(filt, st)
        for name, want, got in (("q", rc.q, q), ("c0", rc.c0, c0), ("M", rc.M, M), ("n", rc.n, n),
                                ("alpha", rc.alpha, alpha), ("G_fov", G, Gf), ("g_fov", g, gf)):
            assert got.shape == want.shape, name
            # rounding only: numpy's BLAS products fuse a multiply-add where the kernel does not
            np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15 * (1.0 + np.abs(want).max()), err_msg=name)


def test_capped_cone_obstacles_take_the_capped_terms():
    from safety.barriers import CONE_RADIUS_CAP

    st = _states(np.random.default_rng(0))[-1]
    Rn, Lr, a0, l0, gradR, JLr, general = robust_obstacle_data(_with_drift(np.random.default_rng(1), st), "cone",
                                                                True)
    assert Rn[0] == CONE_RADIUS_CAP and not Lr[0].any() and l0[0] == 0.0 and not gradR[0].any()
    assert not JLr[0].any() and not general[0] and a0[0].any()  # the drift of a capped obstacle is kept
    assert Rn[1] < CONE_RADIUS_CAP and Lr[1].any() and general[1]


def test_joint_problem_equals_the_joint_map_definitions():
    rng = np.random.default_rng(32)
    for _ in range(6):
        q = random_q(rng, margin=0.6)
        arm = make_arm(q, *spheres_near_arm(rng, q, 2))
        filt = _filter()
        st = random_state(rng)
        G_v, g_v, block, G_q, g_q, _ = filt.joint_constraints(st, arm)
        G_v, g_v = np.ascontiguousarray(G_v), np.ascontiguousarray(g_v)
        v = rng.normal(size=6) * VMAX
        jm = JointMap(arm.J_cam, filt.mu, arm.qd_max)
        Rinv, T, yb, ok, Gy, gy, y_ref, q_y, M_y = joint_problem(arm.J_cam, filt.mu, arm.qd_max, v, G_v, g_v, G_q,
                                                                 g_q, block.q, block.M)
        G_rate, g_rate = jm.rate_rows()
        want = np.vstack((G_v @ jm.T, G_q @ jm.Rinv, G_rate))
        by = jm.block(block)
        assert ok
        for name, a, b in (("Rinv", Rinv, jm.Rinv), ("T", T, jm.T), ("y_bound", yb, jm.y_bound), ("Gy", Gy, want),
                           ("y_ref", y_ref, jm.y_ref(v)), ("q_y", q_y, by.q), ("M_y", M_y, by.M)):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-14 * (1.0 + np.abs(b).max()), err_msg=name)
        assert np.array_equal(gy, np.concatenate((g_v, g_q, g_rate)))


def _reference_answer(filt, st, arm, v):
    """The joint-space step solved on the documented definitions (the pre-compiled path)."""
    G_v, g_v, block, G_q, g_q, _ = filt.joint_constraints(st, arm)
    jm = JointMap(arm.J_cam, filt.mu, arm.qd_max)
    G_rate, g_rate = jm.rate_rows()
    Gy = np.ascontiguousarray(np.vstack([p for p in (None if G_v is None else G_v @ jm.T, G_q @ jm.Rinv, G_rate)
                                         if p is not None]))
    gy = np.ascontiguousarray(np.concatenate([p for p in (g_v, g_q, g_rate) if p is not None]))
    ub = jm.y_bound
    y, feasible, *_, code, _ = project_raw(jm.y_ref(v), -ub, ub, Gy, gy, jm.block(block), filt.tol, nhard=12)
    return np.clip(jm.Rinv @ y, -arm.qd_max, arm.qd_max), bool(feasible), STATUS_NAMES[code]


@pytest.mark.parametrize("kw", [dict(), dict(radius_model="cone", obstacle_drift=True), dict(fov=False)])
def test_project_joint_answers_equal_the_definitions(kw):
    rng = np.random.default_rng(33)
    filt = _filter(**kw)
    n_optimal = 0
    for j in range(24):
        q = random_q(rng)
        arm = make_arm(q, *spheres_near_arm(rng, q, 2, clearance=(0.0, 0.1)))
        st = random_multi_state(rng, 4, 2) if j % 3 == 0 else random_state(rng)
        st = _with_drift(rng, st) if filt.obstacle_drift else st
        d = rng.normal(size=6)
        v = rng.uniform(0.3, 3.0) * VMAX * d / np.linalg.norm(d)
        res = filt.project_joint(st, arm, v)
        qd, feasible, status = _reference_answer(filt, st, arm, v)
        assert res.feasible == feasible
        if status == "optimal":
            n_optimal += 1
            assert res.status == "optimal"
            np.testing.assert_allclose(res.joint_rates, qd, rtol=0, atol=1e-12)
    assert n_optimal >= 10


def test_overflowing_states_raise_input_error_naming_the_data():
    """The compiled path raises where the numpy path raises, with the same messages: an
    exception in the radius arithmetic (Z_o^2 underflows), or non-finite certificate data
    (found by the solver kernel, named by ``nonfinite_message``)."""
    base = random_state(np.random.default_rng(34))
    arm = make_arm(random_q(np.random.default_rng(35)))
    tiny = dataclasses.replace(base, obstacle_depth=1e-200, obstacle_radius=1e-201)
    with pytest.raises(InputError, match="cannot be computed at this state .float division by zero"):
        _filter().project_joint(tiny, arm, np.zeros(6))
    # the cone model caps that radius: a flagged infeasible step, as in the numpy path
    assert not _filter(radius_model="cone").project_joint(tiny, arm, np.zeros(6)).feasible
    for st, where in ((dataclasses.replace(base, features=base.features * 1e160), "G .linear rows"),
                      (dataclasses.replace(base, obstacle_center=np.array([1e200, 0.0])), "q .linear term")):
        with pytest.raises(InputError, match=f"certificate data are not finite: {where}"):
            _filter().project_joint(st, arm, np.zeros(6))


def test_joint_answer_reports_violated_rows_of_an_infeasible_answer():
    """Families come from positive multipliers and, for an infeasible answer only, from rows
    violated by more than tol (rows: image, arm, 12 rate rows, then the block's)."""
    from safety._arm_kernels import joint_answer
    from safety.constraints import NO_BLOCK, NormSumBlock
    from safety.barriers import NormSumCoefficients
    from safety.joint import FAMILIES

    rng = np.random.default_rng(36)
    J = rng.normal(size=(6, 6))
    Rinv = np.triu(rng.normal(size=(6, 6))) + 3 * np.eye(6)
    y = rng.normal(size=6)
    Gy = rng.normal(size=(2 + 2 + 12, 6))
    gy = Gy @ y - 1.0  # every row holds by 1 ...
    codes_v, codes_q = np.array([0, 1]), np.array([1, 2])  # occlusion, fov | singularity, collision
    qd_max = np.full(6, 1e3)
    mult = np.zeros(16)

    def active(feasible, gy, mult, blk=NO_BLOCK):
        qd, twist, present, same = joint_answer(y, y, Rinv, J, qd_max, mult, codes_v, codes_q, 2, 5, feasible, Gy,
                                                gy, 1e-10, *blk)
        np.testing.assert_allclose(qd, Rinv @ y, rtol=1e-14)
        np.testing.assert_allclose(twist, J @ qd, rtol=1e-13, atol=1e-13)
        assert same
        return tuple(f for f, on in zip(FAMILIES, present, strict=True) if on)

    assert active(False, gy, mult) == ()
    g2 = gy.copy()
    g2[1] += 2.0  # ... but the FoV row (violated by 1) ...
    g2[3] += 2.0  # ... and the collision row
    assert active(False, g2, mult) == ("fov", "collision")
    assert active(True, g2, mult) == ()  # a feasible answer reports multipliers only
    m2 = mult.copy()
    m2[2] = 1e-3  # the singularity row's multiplier
    m2[10] = 1e-3  # a rate row's
    assert active(True, g2, m2) == ("singularity", "rate")
    # the block's rows: f(y) = q y + c0 - alpha ||M y + n||_eps, violated when c0 is very negative
    coeffs = NormSumCoefficients(q=np.zeros((1, 6)), c0=np.array([-5.0]), M=np.zeros((1, 1, 4, 6)),
                                 n=np.zeros((1, 1, 4)), alpha=np.ones((1, 1)), eps=1e-6)
    blk = NormSumBlock(coeffs).kernel
    assert active(False, gy, np.zeros(17), blk) == ("occlusion",)
    assert active(True, gy, np.zeros(17), blk) == ()
