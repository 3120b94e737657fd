"""The shield with M > 1 obstacles: one certificate per (obstacle, feature) pair.

Rows are stacked obstacle-major (row ``k m + i`` is obstacle ``k``, feature ``i``,
docs/DESIGN.md §3.8). Checked here: the stacked certificates against central finite
differences of the true barriers of a 3-D scene with several spheres (drift included),
the row order against per-pair formulas written from the definitions, the
single-obstacle form against its ``(1, 2)`` / ``(1,)`` array form (bit-identical), the
validation of mismatched obstacle fields, and every mode's projection with 3 obstacles
and 9 features against the independent cvxpy + clarabel reference.
"""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest

from ibvs_geometry import (
    point_interaction_matrix,
    point_velocity_camera,
    project_points,
    radius_interaction_row,
)
from safety import (
    FILTER_MODES,
    ImageState,
    InputError,
    SafetyFilter,
    barrier_values,
    cbc_rows,
    fov_rows,
    prcbc_coefficients,
    robust_coefficients,
    tight_coefficients,
)
from safety.barriers import StackedTerms, barrier_terms, obstacle_radius_terms
from safety.testing import DEFAULT_NOISE_STD, random_multi_state, random_state, single_obstacle_states

H = 1e-6
VMAX = np.array([0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
SOLVED_MODES = [m for m in FILTER_MODES if m != "none"]


def _scene(rng, m=9, M=3):
    """A 3-D scene in the camera frame: ``m`` target points and ``M`` spheres in front."""
    Z = rng.uniform(0.8, 2.0)
    pts = np.column_stack([rng.uniform(-0.2, 0.2, (m, 2)) * Z, Z + rng.uniform(-0.1, 0.1, m)])
    C = np.column_stack([rng.uniform(-0.1, 0.1, (M, 2)), rng.uniform(0.3, 0.6, M) * Z])
    R = rng.uniform(0.02, 0.08, M)
    return pts, C, R


def _moved(P, V, t):
    return P + t * point_velocity_camera(np.atleast_2d(P), V)


def _state_of(pts, C, R, sdot=None, rdot=None):
    return ImageState(
        features=project_points(pts), depths=pts[:, 2], obstacle_center=project_points(C),
        obstacle_depth=C[:, 2], obstacle_radius=R, obstacle_image_velocity=sdot, obstacle_radius_rate=rdot,
    )


def _drifts(C, R, u):
    """Image velocity and ``R/Z_o`` rate of spheres at ``C`` moving at ``u (M, 3)``."""
    x, y, Z = C[:, 0] / C[:, 2], C[:, 1] / C[:, 2], C[:, 2]
    sdot = np.column_stack([(u[:, 0] - x * u[:, 2]) / Z, (u[:, 1] - y * u[:, 2]) / Z])
    return sdot, -R * u[:, 2] / Z**2


# ----------------------------------------------------------------------------- maths


@pytest.mark.parametrize("radius_model", ["disc", "cone"])
@pytest.mark.parametrize("drift", [False, True], ids=["static", "drift"])
def test_stacked_cbc_rows_are_dh_dt_plus_gamma_h_for_every_pair(radius_model, drift):
    """``G V - g = dh/dt + gamma h`` for all ``M m`` pairs, ``h`` of the moved 3-D scene."""
    rng = np.random.default_rng(41)
    gamma = 1.3
    for _ in range(10):
        pts, C, R = _scene(rng)
        V = rng.normal(size=6)
        u = rng.normal(size=(3, 3)) * 0.3 if drift else np.zeros((3, 3))
        sdot, rdot = _drifts(C, R, u)
        st = _state_of(pts, C, R, sdot if drift else None, rdot if drift else None)
        G, g = cbc_rows(st, gamma, radius_model, drift=drift)
        assert G.shape == (27, 6) and g.shape == (27,)

        def h_at(t):
            return barrier_values(_state_of(_moved(pts, V, t), _moved(C, V, t) + t * u, R), radius_model)

        h = barrier_values(st, radius_model)
        dh = (h_at(H) - h_at(-H)) / (2 * H)
        np.testing.assert_allclose(G @ V - g, dh + gamma * h, rtol=1e-5, atol=1e-7)


def test_barrier_values_and_cbc_rows_are_the_pairs_in_obstacle_major_order():
    """Row ``k m + i`` is the pair (obstacle k, feature i), written from the definitions:
    ``h = ||s_i - s_k||^2 - (R_k/Z_k)^2`` and ``G = 2 Ds^T (L_i - L_k) - 2 R_n L_r,k``.
    (A stacking that reuses obstacle 0, drops an obstacle or transposes the order fails.)"""
    rng = np.random.default_rng(42)
    for _ in range(5):
        st = random_multi_state(rng, num_features=5, num_obstacles=4)
        m, M = 5, 4
        h = barrier_values(st)
        G, g = cbc_rows(st, 2.0)
        assert st.num_obstacles == M and h.shape == (M * m,) and G.shape == (M * m, 6)
        for k in range(M):
            xo, yo = st.obstacle_center[k]
            Zo, R = st.obstacle_depth[k], st.obstacle_radius[k]
            Lo = point_interaction_matrix(xo, yo, Zo)
            Lr = radius_interaction_row(xo, yo, Zo, R)
            for i in range(m):
                ds = st.features[i] - st.obstacle_center[k]
                Li = point_interaction_matrix(*st.features[i], st.depths[i])
                assert h[k * m + i] == pytest.approx(ds @ ds - (R / Zo) ** 2, rel=1e-12, abs=1e-15)
                np.testing.assert_allclose(G[k * m + i], 2 * ds @ (Li - Lo) - 2 * (R / Zo) * Lr,
                                           rtol=1e-11, atol=1e-14)
                assert g[k * m + i] == pytest.approx(-2.0 * h[k * m + i], rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("radius_model", ["disc", "cone"])
@pytest.mark.parametrize("drift", [False, True], ids=["static", "drift"])
def test_every_certificate_stacks_the_single_obstacle_ones(radius_model, drift):
    """Each coefficient array of an M-obstacle state is the obstacle-by-obstacle
    concatenation of the single-obstacle states' (bit for bit): cbc, prcbc, tight, robust,
    barrier values and the radius terms."""
    rng = np.random.default_rng(43)
    for _ in range(4):
        st = random_multi_state(rng, num_features=6, num_obstacles=3)
        if drift:
            st = replace(st, obstacle_image_velocity=rng.normal(size=(3, 2)) * 0.05,
                         obstacle_radius_rate=rng.normal(size=3) * 0.01)
        singles = single_obstacle_states(st)
        assert len(singles) == 3

        def cat(parts):
            return [np.concatenate([p[j] for p in parts]) for j in range(len(parts[0]))]

        def check(multi, per_obstacle):
            for a, b in zip(multi, per_obstacle, strict=True):
                assert np.array_equal(a, b)

        check(cbc_rows(st, 1.5, radius_model, drift), cat([cbc_rows(s, 1.5, radius_model, drift)
                                                                    for s in singles]))
        check(prcbc_coefficients(st, 1.5, 0.01, radius_model, drift),
              cat([prcbc_coefficients(s, 1.5, 0.01, radius_model, drift) for s in singles]))
        tc = tight_coefficients(st, 1.5, 0.01, radius_model, drift)
        ts = [tight_coefficients(s, 1.5, 0.01, radius_model, drift) for s in singles]
        for name in ("q", "c0", "P", "p"):
            assert np.array_equal(getattr(tc, name), np.concatenate([getattr(t, name) for t in ts])), name
        rc = robust_coefficients(st, 1.5, 0.004, radius_model, drift)
        rs = [robust_coefficients(s, 1.5, 0.004, radius_model, drift) for s in singles]
        for name in ("q", "c0", "M", "n", "alpha"):
            assert np.array_equal(getattr(rc, name), np.concatenate([getattr(r, name) for r in rs])), name
        assert np.array_equal(barrier_values(st, radius_model),
                              np.concatenate([barrier_values(s, radius_model) for s in singles]))
        R_n, L_r = obstacle_radius_terms(st, radius_model)
        for k, s in enumerate(singles):
            r, lr = obstacle_radius_terms(s, radius_model)
            assert R_n[k] == r and np.array_equal(L_r[k], lr)
        t = barrier_terms(st, radius_model, drift)
        assert isinstance(t, StackedTerms) and t.Ds.shape == (18, 2) and t.R_n.shape == (3,)
        # the FoV rows depend on the features only: once, whatever M
        assert np.array_equal(fov_rows(st, 1.5, 0.002)[0], fov_rows(singles[1], 1.5, 0.002)[0])


@pytest.mark.parametrize("drift", [False, True], ids=["static", "drift"])
def test_single_obstacle_form_is_bit_identical_to_its_array_form(drift):
    """``(2,)`` centre and floats vs ``(1, 2)`` and ``(1,)`` arrays: the same coefficients
    and the same projection in every mode."""
    rng = np.random.default_rng(44)
    for _ in range(6):
        st = random_state(rng)
        if drift:
            st = replace(st, obstacle_image_velocity=rng.normal(size=2) * 0.05,
                         obstacle_radius_rate=float(rng.normal() * 0.01))
        arr = replace(
            st, obstacle_center=st.obstacle_center[None], obstacle_depth=np.array([st.obstacle_depth]),
            obstacle_radius=np.array([st.obstacle_radius]),
            obstacle_image_velocity=st.obstacle_image_velocity[None] if drift else None,
            obstacle_radius_rate=np.array([st.obstacle_radius_rate]) if drift else None,
        )
        assert arr.num_obstacles == st.num_obstacles == 1
        for rm in ("disc", "cone"):
            for a, b in zip(cbc_rows(st, 2.0, rm, drift), cbc_rows(arr, 2.0, rm, drift), strict=True):
                assert np.array_equal(a, b)
            for a, b in zip(prcbc_coefficients(st, 2.0, 0.01, rm, drift), prcbc_coefficients(arr, 2.0, 0.01, rm, drift),
                            strict=True):
                assert np.array_equal(a, b)
            a, b = robust_coefficients(st, 2.0, 0.004, rm, drift), robust_coefficients(arr, 2.0, 0.004, rm, drift)
            assert all(np.array_equal(getattr(a, n), getattr(b, n)) for n in ("q", "c0", "M", "n", "alpha"))
            a, b = tight_coefficients(st, 2.0, 0.01, rm, drift), tight_coefficients(arr, 2.0, 0.01, rm, drift)
            assert all(np.array_equal(getattr(a, n), getattr(b, n)) for n in ("q", "c0", "P", "p"))
        for mode in FILTER_MODES:
            filt = SafetyFilter(mode=mode, noise_std=DEFAULT_NOISE_STD, v_max=VMAX, fov=True, radius_model="cone",
                                obstacle_drift=drift, gamma=2.0)
            v = rng.uniform(-1.2, 1.2, 6) * VMAX
            r1, r2 = filt.project(st, v), filt.project(arr, v)
            assert np.array_equal(r1.twist, r2.twist) and r1.status == r2.status, mode


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(obstacle_depth=np.ones(2)), r"obstacle_depth must have shape \(3,\).*got shape \(2,\)"),
        (dict(obstacle_radius=np.full(4, 0.05)), r"obstacle_radius must have shape \(3,\).*got shape \(4,\)"),
        (dict(obstacle_depth=0.5), r"obstacle_depth must have shape \(3,\).*got shape \(\)"),
        (dict(obstacle_image_velocity=np.zeros((2, 2)), obstacle_radius_rate=np.zeros(3)),
         r"obstacle_image_velocity must have shape \(3, 2\).*got shape \(2, 2\)"),
        (dict(obstacle_image_velocity=np.zeros((3, 2)), obstacle_radius_rate=np.zeros(2)),
         r"obstacle_radius_rate must have shape \(3,\).*got shape \(2,\)"),
        (dict(obstacle_depth=np.array([0.5, -0.1, 0.6])), r"obstacle_depth must be > 0"),
        (dict(obstacle_radius=np.array([0.05, 0.0, 0.05])), r"obstacle_radius must be > 0"),
        (dict(obstacle_center=np.zeros((3, 3))), r"obstacle_center must have shape \(2,\) or \(M, 2\)"),
        (dict(obstacle_center=np.zeros((0, 2))), r"obstacle_center must have shape \(2,\) or \(M, 2\)"),
        (dict(obstacle_depth=np.array([0.5, np.nan, 0.6])), r"obstacle_depth must be finite"),
    ],
)
def test_mismatched_obstacle_fields_are_rejected_naming_field_and_shapes(kwargs, match):
    base = dict(features=np.zeros((4, 2)), depths=np.ones(4), obstacle_center=np.zeros((3, 2)),
                obstacle_depth=np.full(3, 0.5), obstacle_radius=np.full(3, 0.05))
    base.update(kwargs)
    with pytest.raises(InputError, match=match):
        ImageState(**base)


def test_single_form_rejects_array_depths_and_rates():
    with pytest.raises(InputError, match="obstacle_depth"):
        ImageState(features=np.zeros((4, 2)), depths=np.ones(4), obstacle_center=np.zeros(2),
                   obstacle_depth=np.full(3, 0.5), obstacle_radius=0.05)
    with pytest.raises(InputError, match="obstacle_radius_rate"):
        ImageState(features=np.zeros((4, 2)), depths=np.ones(4), obstacle_center=np.zeros(2),
                   obstacle_depth=0.5, obstacle_radius=0.05, obstacle_image_velocity=np.zeros(2),
                   obstacle_radius_rate=np.zeros(3))


def test_multi_state_is_immutable_and_keeps_its_form():
    st = random_multi_state(np.random.default_rng(5), num_features=4, num_obstacles=2)
    assert st.obstacle_center.shape == (2, 2) and st.obstacle_depth.shape == (2,)
    np.testing.assert_allclose(st.normalized_radius, st.obstacle_radius / st.obstacle_depth)
    for arr in (st.obstacle_center, st.obstacle_depth, st.obstacle_radius):
        with pytest.raises(ValueError):
            arr[0] = 1.0


def test_state_magnitudes_in_errors_name_the_obstacles():
    from safety.filter import _state_magnitudes

    st = random_multi_state(np.random.default_rng(6), num_features=4, num_obstacles=3)
    msg = _state_magnitudes(st)
    assert "3 obstacles" in msg and "obstacle_depth in [" in msg


# ----------------------------------------------------------------------------- projection vs cvxpy


def _pair_certificates(filt, st, V):
    """Every pair's certificate value at ``V`` from the single-obstacle states (>= 0 holds)."""
    out = []
    for s in single_obstacle_states(st):
        G, g, block = filt.constraints(s)
        m = s.num_features
        out.append(G[:m] @ V - g[:m] if block is None else block.values(V))
    return np.concatenate(out)


def _violation(filt, st, V):
    """Largest violation at ``V`` of the pair certificates (single-obstacle states), the
    reference's own FoV rows and the box; 0 when ``V`` is feasible."""
    from safety.reference import reference_fov_rows

    worst = max(0.0, -_pair_certificates(filt, st, V).min(), float(np.max(np.abs(V) - filt.v_max)))
    if filt.fov:
        G, g = reference_fov_rows(filt, st)
        worst = max(worst, float(-(G @ V - g).min()))
    return worst


#: (mode, features): every mode at m = 9 with M = 3; the robust one's cvxpy problems (135
#: norm cones) take about 10 s per case at m = 9, so by default it runs at m = 4 and the
#: m = 9 case is marked slow.
_PROJECTION_CASES = [
    *[(mode, 9) for mode in SOLVED_MODES if mode != "prcbc_robust"],
    ("prcbc_robust", 4),
    pytest.param("prcbc_robust", 9, marks=pytest.mark.slow),
]


@pytest.mark.parametrize("mode, m", _PROJECTION_CASES)
@pytest.mark.parametrize("fov", [False, True], ids=["nofov", "fov"])
def test_projection_with_3_obstacles_matches_cvxpy(mode, m, fov):
    """The filter's twist for M = 3 obstacles and m features (cone radius, drift) against clarabel on the
    reference's own pair constraints (built from single-obstacle states).

    The shield's twist must satisfy every pair certificate, the FoV rows and the box
    (residual <= 1e-9), have a small KKT residual, and be optimal: for any feasible ``V_c``,
    strong convexity of ``||V - v_ref||^2`` gives ``||V_s - V_c||^2 <= f(V_c) - f(V_s)``.
    Clarabel's answer, when it is feasible to 1e-10 (it stops inside the set, but an
    "optimal_inaccurate" answer to these 27-pair problems was measured 4.9e-6 outside,
    3.4e-6 below the optimum), is that ``V_c``; when clarabel says "optimal" the twists must
    also agree to 1e-6. The DPP build (once per case) must agree with the rebuild.
    """
    pytest.importorskip("cvxpy")
    from safety.reference import DPPProjector, solve_rebuild

    filt = SafetyFilter(mode=mode, confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=VMAX, fov=fov,
                        radius_model="cone", obstacle_drift=True, metric="twist")  # (image: test_safety_metric.py)
    rng = np.random.default_rng(100 + 10 * SOLVED_MODES.index(mode) + fov + 1000 * m)
    compared = intervened = tried = 0
    dpp_checked, dpp, dpp_statuses = False, None, []
    while compared < 3 and tried < 30:
        tried += 1
        st = random_multi_state(rng, num_features=m, num_obstacles=3, near_occlusion=0.3)
        st = replace(st, obstacle_image_velocity=rng.normal(size=(3, 2)) * 0.03,
                     obstacle_radius_rate=rng.normal(size=3) * 0.01)
        v_ref = rng.uniform(-1.2, 1.2, 6) * VMAX
        res = filt.project(st, v_ref)
        if not res.feasible:
            continue
        assert _violation(filt, st, res.twist) <= 1e-9
        assert res.kkt_residual <= 1e-6
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            V, status = solve_rebuild(filt, st, v_ref)
        assert status not in ("infeasible", "infeasible_inaccurate"), "the shield certified an impossible twist"
        if V is None or _violation(filt, st, V) > 1e-10:
            continue
        compared += 1
        intervened += res.intervened
        f_s, f_c = np.sum((res.twist - v_ref) ** 2), np.sum((V - v_ref) ** 2)
        assert f_s <= f_c + 1e-10
        assert np.sum((res.twist - V) ** 2) <= f_c - f_s + 1e-10
        if status == "optimal":
            np.testing.assert_allclose(res.twist, V, rtol=0, atol=1e-6)
        if not dpp_checked:  # the DPP build, until it answers once (clarabel sometimes reports
            dpp = dpp or DPPProjector(filt, m, num_obstacles=3)  # a solver error on the same problem)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                Vd, status_d = dpp.solve(st, v_ref)
            dpp_statuses.append(status_d)
            if Vd is not None and status_d in ("optimal", "optimal_inaccurate"):
                dpp_checked = True
                np.testing.assert_allclose(Vd, V, rtol=0, atol=1e-5)
    assert compared >= 3, f"only {compared} of {tried} states solved by both"
    assert dpp_checked, f"the DPP build answered none of the compared states: {dpp_statuses}"
    assert intervened >= 1, "no state needed the shield"


def test_dpp_projector_checks_the_obstacle_count():
    pytest.importorskip("cvxpy")
    from safety.reference import DPPProjector

    filt = SafetyFilter(mode="cbc", v_max=VMAX)
    dpp = DPPProjector(filt, 4, num_obstacles=2)
    with pytest.raises(ValueError, match="obstacles"):
        dpp.solve(random_multi_state(np.random.default_rng(0), num_features=4, num_obstacles=3), np.zeros(6))
    with pytest.raises(ValueError, match="num_obstacles"):
        DPPProjector(filt, 4, num_obstacles=0)


# ----------------------------------------------------------------------------- fuzz


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_fuzz_multi_obstacle_never_falsely_feasible():
    """Random M-obstacle states (M in 2..5, m in 1..9), some with one obstacle's depth,
    radius or centre scaled by 10^(+-200), one feature on an obstacle's centre, or two
    obstacles at the same place: every filter configuration returns a finite twist in the
    box or an InputError (only for the scaled states), and a feasible result satisfies every
    recomputed pair certificate (tests/test_safety_fuzz.py's check)."""
    from safety.filter import STATUSES
    from test_safety_fuzz import recomputed_violation

    rng = np.random.default_rng(20261216)
    filters = [SafetyFilter(mode=mode, confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=VMAX, fov=fov,
                            radius_model=rm, obstacle_drift=True)
               for mode in SOLVED_MODES for fov in (False, True) for rm in ("disc", "cone")]
    calls = raised = feasible = 0
    for _ in range(40):
        M = int(rng.integers(2, 6))
        st = random_multi_state(rng, num_features=int(rng.integers(1, 10)), num_obstacles=M)
        st = replace(st, obstacle_image_velocity=rng.normal(size=(M, 2)) * 0.05,
                     obstacle_radius_rate=rng.normal(size=M) * 0.01)
        family = rng.choice(["ordinary", "scaled", "at_centre", "coincident"])
        k = int(rng.integers(M))
        if family == "scaled":
            name = str(rng.choice(["obstacle_depth", "obstacle_radius", "obstacle_center"]))
            arr = np.array(getattr(st, name))
            arr[k] = arr[k] * 10.0 ** rng.uniform(-200, 200)
            st = replace(st, **{name: arr})
        elif family == "at_centre":
            c = np.array(st.obstacle_center)
            c[k] = st.features[int(rng.integers(st.num_features))]
            st = replace(st, obstacle_center=c)
        elif family == "coincident":
            c, z, r = (np.array(a) for a in (st.obstacle_center, st.obstacle_depth, st.obstacle_radius))
            c[k - 1], z[k - 1], r[k - 1] = c[k], z[k], r[k]
            st = replace(st, obstacle_center=c, obstacle_depth=z, obstacle_radius=r)
        v_ref = rng.uniform(-1.5, 1.5, 6) * VMAX
        for filt in filters:
            try:
                res = filt.project(st, v_ref)
            except InputError:
                assert family == "scaled"
                raised += 1
                continue
            calls += 1
            ctx = f"{filt!r}, family {family}, state {st}"
            assert res.twist.shape == (6,) and np.isfinite(res.twist).all() and np.all(np.abs(res.twist) <= VMAX), ctx
            assert res.status in STATUSES and res.feasible == (res.status == "optimal"), ctx
            if res.feasible:
                feasible += 1
                viol, allowed = recomputed_violation(filt, st, res.twist)
                assert viol <= allowed, f"feasible=True but violation {viol:.3e}: {ctx}"
    assert calls + raised == 40 * len(filters) and calls > 400 and feasible > 100, (calls, raised, feasible)
