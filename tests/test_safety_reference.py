"""safety.reference: the parametrised (DPP) cvxpy problem agrees with the per-call rebuild."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest

from safety import FILTER_MODES, SafetyFilter
from safety.testing import DEFAULT_NOISE_STD, random_state

pytest.importorskip("cvxpy")
pytest.importorskip("clarabel")

from safety.reference import CLARABEL_TIGHT, DPPProjector, solve_rebuild  # noqa: E402

VMAX = np.array([0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
SOLVED_MODES = [m for m in FILTER_MODES if m != "none"]
#: Each case draws states until ``WANT`` of them are solved to "optimal" by both builds
#: (clarabel reports about half of these near-occlusion states "optimal_inaccurate" under
#: CLARABEL_TIGHT), giving up after ``MAX_STATES``.
WANT = 3
MAX_STATES = 30


def _filter(mode, fov=False, radius_model="disc", drift=False):
    return SafetyFilter(
        mode=mode, confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=VMAX,
        fov=fov, radius_model=radius_model, obstacle_drift=drift,
        metric="twist",  # the twist metric's solver; the image metric: test_safety_metric.py
    )


def _with_drift(st, rng):
    return replace(st, obstacle_image_velocity=rng.normal(size=2) * 0.05,
                   obstacle_radius_rate=float(rng.normal() * 0.01))


@pytest.mark.parametrize("mode", SOLVED_MODES)
@pytest.mark.parametrize("fov", [False, True], ids=["nofov", "fov"])
@pytest.mark.parametrize(
    "radius_model, drift", [("disc", False), ("disc", True), ("cone", False), ("cone", True)],
    ids=["disc", "disc-drift", "cone", "cone-drift"],
)
def test_dpp_matches_rebuild(mode, fov, radius_model, drift):
    filt = _filter(mode, fov=fov, radius_model=radius_model, drift=drift)
    dpp = DPPProjector(filt, 4)
    assert dpp.prob.is_dpp()
    seed = 1000 + 100 * SOLVED_MODES.index(mode) + 10 * fov + 2 * (radius_model == "cone") + drift
    rng = np.random.default_rng(seed)
    compared = tried = 0
    while compared < WANT and tried < MAX_STATES:
        tried += 1
        st = random_state(rng)
        if drift:
            st = _with_drift(st, rng)
        v_ref = rng.uniform(-1.2, 1.2, 6) * VMAX
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            V, status = solve_rebuild(filt, st, v_ref)
            Vd, status_d = dpp.solve(st, v_ref)  # the same problem object, re-parametrised
        # a proof of infeasibility from one build must not meet an optimum of the other
        assert {status, status_d} != {"optimal", "infeasible"}, (status, status_d)
        if status == "optimal" and status_d == "optimal":
            compared += 1
            np.testing.assert_allclose(Vd, V, rtol=0, atol=1e-6)
    assert compared >= WANT, f"only {compared} of {tried} states solved to 'optimal' by both builds"


def test_dpp_other_feature_count_and_errors():
    filt = _filter("prcbc_robust", fov=True)
    dpp = DPPProjector(filt, 3)
    assert dpp.prob.is_dpp()
    rng = np.random.default_rng(7)
    compared = tried = 0
    while compared < 2 and tried < MAX_STATES:
        tried += 1
        st = random_state(rng, num_features=3)
        v_ref = rng.uniform(-1.2, 1.2, 6) * VMAX
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            V, status = solve_rebuild(filt, st, v_ref)
            Vd, status_d = dpp.solve(st, v_ref)
        if status == "optimal" and status_d == "optimal":
            compared += 1
            np.testing.assert_allclose(Vd, V, rtol=0, atol=1e-6)
    assert compared >= 2, f"only {compared} of {tried} states solved to 'optimal' by both builds"
    with pytest.raises(ValueError, match="features"):
        dpp.solve(random_state(rng, num_features=4), np.zeros(6))
    with pytest.raises(ValueError, match="modes"):
        DPPProjector(_filter("none"), 4)


@pytest.mark.parametrize("mode", ["cbc", "prcbc", "prcbc_robust"])
def test_filter_matches_reference_with_active_fov_rows(mode):
    """The filter's FoV rows and noise-quantile shift against the reference's own ones.

    A feature is put 0.002 inside the right image edge (within the shift band
    ``s Phi^-1(0.9) = 0.005``) and the reference twist pushes it out: the FoV rows are
    active, so a wrong shift (or sign) moves the solution far beyond the tolerance.
    """
    from safety.reference import reference_fov_shift

    filt = _filter(mode, fov=True)
    assert reference_fov_shift(filt) == pytest.approx(filt.fov_shift, rel=1e-12, abs=1e-18)
    rng = np.random.default_rng(31)
    compared = tried = 0
    while compared < 3 and tried < MAX_STATES:
        tried += 1
        st = random_state(rng, near_occlusion=0.0)
        f = st.features.copy()
        k = int(np.argmax(f[:, 0]))
        f[:, 0] += (st.image_bounds[1] - 0.002) - f[k, 0]
        st = replace(st, features=f)
        v_ref = np.array([-0.5, 0.0, 0.0, 0.0, 0.0, 0.0]) + rng.normal(size=6) * 0.05  # vx < 0: image moves to +x
        res = filt.project(st, v_ref)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            V, status = solve_rebuild(filt, st, v_ref)
        if status == "optimal" and res.feasible:
            compared += 1
            assert res.intervened
            np.testing.assert_allclose(res.twist, V, rtol=0, atol=1e-6)
    assert compared >= 3, f"only {compared} of {tried} states solved by both"


def test_tight_block_inside_the_huber_kink_matches_clarabel_and_numpy():
    """The negative Huber function's quadratic piece (``||u|| < gamma r``), which random
    near-occlusion states rarely reach at the solution: a synthetic tight block whose
    ``u(V)`` stays inside the kink on the whole box. The projection must match clarabel, and
    the compiled block's values, gradients and curvature the numpy block's."""
    import cvxpy as cp

    from safety import _kernels
    from safety.barriers import TightCoefficients
    from safety.constraints import HuberBlock
    from safety.solver import project

    rng = np.random.default_rng(41)
    gamma, r = 1.5, 10.0  # ||u|| <= ||P|| ||V|| + ||p|| < 6 < gamma r on the unit box
    lb, ub = -np.ones(6), np.ones(6)
    n_checked = 0
    for _ in range(10):
        m = 3
        P = rng.normal(size=(m, 2, 6)) * 0.3
        p = rng.normal(size=(m, 2)) * 0.2
        q = rng.normal(size=(m, 6))
        c0 = rng.uniform(0.05, 0.3, m)
        tc = TightCoefficients(q=q, c0=c0, P=P, p=p, gamma=gamma, r=r)
        blk = HuberBlock(tc)
        v_ref = rng.uniform(-1, 1, 6)
        res = project(v_ref, lb, ub, None, None, blk)
        V = cp.Variable(6)
        cons = [V >= lb, V <= ub] + [cp.sum_squares(P[i] @ V + p[i]) / gamma <= q[i] @ V + c0[i] for i in range(m)]
        prob = cp.Problem(cp.Minimize(cp.sum_squares(V - v_ref)), cons)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            prob.solve(solver=cp.CLARABEL, **CLARABEL_TIGHT)
        if prob.status != "optimal":
            continue
        assert res.feasible
        np.testing.assert_allclose(res.twist, V.value, rtol=0, atol=1e-6)
        # compiled block against the numpy block, inside the kink
        for _ in range(3):
            W = rng.uniform(-1, 1, 6)
            assert np.all(np.linalg.norm(P @ W + p, axis=1) < gamma * r)
            f = np.empty(m)
            J = np.empty((m, 6))
            _kernels.block_eval(blk.kernel, W, f, J)
            f_np, J_np = blk.evaluate(W)
            np.testing.assert_allclose(f, f_np, rtol=1e-13, atol=1e-14)
            np.testing.assert_allclose(J, J_np, rtol=1e-13, atol=1e-14)
            lam = rng.uniform(0.1, 1.0, m)
            H = np.zeros((6, 6))
            _kernels.block_curvature(blk.kernel, W, lam, H)
            # -Hess of g0 + psi inside the kink is 2 P^T P / gamma, per feature
            H_ref = sum(lam[i] * 2.0 * P[i].T @ P[i] / gamma for i in range(m))
            np.testing.assert_allclose(H, H_ref, rtol=1e-12, atol=1e-14)
        n_checked += 1
    assert n_checked >= 5, n_checked
