"""The projection solver and the filter: exactness against cvxpy/clarabel, KKT, edge cases."""

from __future__ import annotations

import warnings
from dataclasses import FrozenInstanceError, replace

import numpy as np
import pytest

from safety import FILTER_MODES, FilterResult, ImageState, SafetyFilter
from safety.solver import solve_qp
from safety.testing import DEFAULT_NOISE_STD, kkt_residual, random_state

VMAX = np.array([0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
SOLVED_MODES = [m for m in FILTER_MODES if m != "none"]


def _filter(mode, fov=False, radius_model="disc", drift=False, gamma=2.0):
    return SafetyFilter(
        mode=mode, confidence=0.9, gamma=gamma, noise_std=DEFAULT_NOISE_STD, v_max=VMAX,
        fov=fov, radius_model=radius_model, obstacle_drift=drift,
        metric="twist",  # the twist metric's solver; the image metric: test_safety_metric.py
    )


def _with_drift(st, rng):
    return replace(st, obstacle_image_velocity=rng.normal(size=2) * 0.05,
                   obstacle_radius_rate=float(rng.normal() * 0.01))


def _kkt_check(filt, st, v_ref, res):
    """Stationarity with non-negative multipliers on the active set, from scratch
    (:func:`safety.testing.kkt_residual`: nnls over the active rows), after checking that
    ``res.twist`` is feasible."""
    resid, fmin = kkt_residual(filt, st, v_ref, res.twist)
    assert fmin >= -1e-7, f"constraint violated by {-fmin:.2e}"
    return resid


@pytest.mark.parametrize("mode", SOLVED_MODES)
@pytest.mark.parametrize("fov", [False, True])
def test_matches_cvxpy_clarabel_and_satisfies_kkt(mode, fov):
    pytest.importorskip("cvxpy")
    from safety.reference import solve_rebuild

    rng = np.random.default_rng(100 + SOLVED_MODES.index(mode) + 10 * fov)
    filt = _filter(mode, fov=fov)
    compared = 0
    worst_err = 0.0
    worst_kkt = 0.0
    for _ in range(30):
        st = random_state(rng)
        v_ref = rng.uniform(-1.2, 1.2, 6) * VMAX
        res = filt.project(st, v_ref)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            V, status = solve_rebuild(filt, st, v_ref)
        if status == "infeasible":
            assert not res.feasible, "cvxpy proves infeasibility but the filter reports feasible"
            continue
        if not res.feasible:
            assert status != "optimal", f"filter reports infeasible, cvxpy found {V} ({status})"
            continue
        assert res.max_violation <= 1e-7
        assert np.all(np.abs(res.twist) <= VMAX + 1e-12)
        worst_kkt = max(worst_kkt, _kkt_check(filt, st, v_ref, res))
        # never worse than the conic solver's (feasible) answer
        G, g, block = filt.constraints(st)
        parts = ([G @ V - g] if G is not None else []) + ([block.values(V)] if block is not None else [])
        f_ref = np.concatenate(parts)
        if f_ref.size == 0 or f_ref.min() >= 0:
            assert np.sum((res.twist - v_ref) ** 2) <= np.sum((V - v_ref) ** 2) + 1e-10
        if status == "optimal":
            compared += 1
            worst_err = max(worst_err, float(np.abs(V - res.twist).max()))
    assert compared >= 10, f"only {compared} instances compared"
    assert worst_err <= 1e-6, f"max |V - V_cvxpy| = {worst_err:.2e}"
    assert worst_kkt <= 1e-7, f"KKT residual {worst_kkt:.2e}"


@pytest.mark.parametrize("mode", SOLVED_MODES)
def test_cone_and_drift_variants_match_cvxpy(mode):
    pytest.importorskip("cvxpy")
    from safety.reference import solve_rebuild

    rng = np.random.default_rng(200 + SOLVED_MODES.index(mode))
    filt = _filter(mode, radius_model="cone", drift=True)
    compared = 0
    for _ in range(30):
        st = _with_drift(random_state(rng), rng)
        v_ref = rng.uniform(-1.2, 1.2, 6) * VMAX
        res = filt.project(st, v_ref)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            V, status = solve_rebuild(filt, st, v_ref)
        if res.feasible and status == "optimal":
            compared += 1
            np.testing.assert_allclose(res.twist, V, atol=1e-6)
            assert res.max_violation <= 1e-7
    assert compared >= 8


@pytest.mark.parametrize("mode", SOLVED_MODES)
def test_safe_reference_is_returned_unchanged(mode):
    rng = np.random.default_rng(300)
    filt = _filter(mode)
    n = 0
    for _ in range(100):
        st = random_state(rng, near_occlusion=0.0)
        v_ref = rng.uniform(-0.05, 0.05, 6) * VMAX
        G, g, block = filt.constraints(st)
        ok = (G is None or np.all(G @ v_ref >= g)) and (block is None or block.values(v_ref).min() >= 0)
        if not ok:
            continue
        res = filt.project(st, v_ref)
        assert not res.intervened and res.feasible
        assert np.array_equal(res.twist, v_ref)
        n += 1
    assert n > 30


@pytest.mark.parametrize("mode", SOLVED_MODES)
def test_infeasible_problems_return_flagged_least_violation_twist(mode):
    """The feature sits on the obstacle centre and the box is tiny: nothing can certify."""
    st = ImageState(
        features=np.array([[0.0, 0.0], [0.2, 0.2], [-0.2, 0.2], [0.2, -0.2]]),
        depths=np.ones(4),
        obstacle_center=np.array([0.001, 0.0]),
        obstacle_depth=0.5,
        obstacle_radius=0.05,
    )
    filt = SafetyFilter(mode=mode, confidence=0.9, gamma=5.0, noise_std=DEFAULT_NOISE_STD, v_max=np.full(6, 0.01))
    v_ref = np.full(6, 0.01)
    res = filt.project(st, v_ref)
    assert isinstance(res, FilterResult)
    assert not res.feasible and res.intervened
    assert np.all(np.isfinite(res.twist)) and np.all(np.abs(res.twist) <= 0.01 + 1e-12)
    assert res.slack > 0 and res.max_violation > 0
    # least violating: no random box twist violates less
    G, g, block = filt.constraints(st)
    rng = np.random.default_rng(0)

    def worst(V):
        vals = []
        if G is not None:
            vals.append(G @ V - g)
        if block is not None:
            vals.append(block.values(V))
        return -np.concatenate(vals).min()

    others = [worst(rng.uniform(-0.01, 0.01, 6)) for _ in range(2000)]
    assert res.max_violation <= min(others) * (1 + 1e-3) + 1e-12
    assert not np.array_equal(res.twist, v_ref)


@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")  # (those states are skipped below)
@pytest.mark.parametrize("fov", [False, True])
@pytest.mark.parametrize("mode", SOLVED_MODES)
def test_infeasible_answer_reaches_the_least_violation_of_cvxpy(mode, fov):
    """Every mode's infeasible answer (random near-occlusion states, paper box): its
    violation is the least achievable one, ``t* = min_V max_j (-f_j(V))`` over the box,
    computed independently by clarabel (``safety.reference.least_violation``: every
    certificate written from its definition, relaxed by ``t``). The tolerance is clarabel's
    precision at these levels (about 1e-8 absolute, a few 1e-6 relative), far above the
    kernel's own stopping rule (1e-6 relative plus 2 tol): it catches a wrong level, a
    phase-1 point taken for the answer, a search that stops at the slack estimate when t*
    lies well below it; not the last 1e-5."""
    pytest.importorskip("cvxpy")
    from safety.reference import least_violation

    rng = np.random.default_rng(5)
    filt = SafetyFilter(mode=mode, confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD,
                        v_max=np.array([0.25, 0.25, 0.25, 0.6, 0.6, 0.6]), fov=fov, metric="twist")
    n = 0
    for _ in range(300):
        st = random_state(rng)
        v_ref = rng.uniform(-1.2, 1.2, 6) * filt.v_max
        res = filt.project(st, v_ref)
        if res.feasible:
            continue
        t_ref, status = least_violation(filt, st)
        if status != "optimal":  # ("optimal_inaccurate" at CLARABEL_TIGHT: no reference)
            continue
        assert t_ref > 0.0  # clarabel agrees that nothing in the box certifies
        assert res.max_violation <= t_ref * (1 + 2e-5) + 1e-8, (res.max_violation, t_ref, res.status)
        n += 1
        if n == 12:
            break
    assert n >= 8


def test_infeasible_linear_slack_matches_minimax_lp():
    """For CBC rows, the slack twist's violation is the LP minimum of max violation."""
    pytest.importorskip("scipy")
    from scipy.optimize import linprog

    rng = np.random.default_rng(400)
    filt = SafetyFilter(mode="cbc", confidence=0.9, gamma=8.0, v_max=np.full(6, 0.02))
    n = 0
    for _ in range(200):
        st = random_state(rng, near_occlusion=1.0)
        res = filt.project(st, rng.uniform(-0.02, 0.02, 6))
        if res.feasible:
            continue
        G, g, _ = filt.constraints(st)
        # min t s.t. G V + t >= g, |V| <= 0.02
        A = np.hstack([-G, -np.ones((G.shape[0], 1))])
        lp = linprog(np.r_[np.zeros(6), 1.0], A_ub=A, b_ub=-g, bounds=[(-0.02, 0.02)] * 6 + [(0, None)])
        assert res.max_violation <= lp.x[-1] * (1 + 1e-4) + 1e-12
        n += 1
    assert n >= 5


@pytest.mark.parametrize("mode", FILTER_MODES)
def test_nan_inputs_raise_value_error(mode):
    filt = _filter(mode)
    st = random_state(np.random.default_rng(500))
    with pytest.raises(ValueError, match="nan"):
        filt.project(st, np.array([0.0, np.nan, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="features"):
        ImageState(
            features=np.array([[np.nan, 0.0]]), depths=[1.0], obstacle_center=[0, 0], obstacle_depth=1,
            obstacle_radius=0.1
        )
    with pytest.raises(ValueError):
        filt.project(st, np.zeros(5))


def test_bad_configuration_raises():
    with pytest.raises(ValueError, match="mode"):
        SafetyFilter(mode="magic")
    with pytest.raises(ValueError, match="confidence"):
        SafetyFilter(confidence=1.0)
    with pytest.raises(ValueError, match="v_max"):
        SafetyFilter(v_max=(1, 1, 1))
    with pytest.raises(ValueError, match="radius_model"):
        SafetyFilter(radius_model="ellipse")
    filt = SafetyFilter(mode="cbc", obstacle_drift=True)
    with pytest.raises(ValueError, match="drift"):
        filt.project(random_state(np.random.default_rng(0)), np.zeros(6))


def test_paper_configuration_keywords():
    sigma, gamma, s = 0.8, 1.0, np.sqrt(10) / 800
    filt = SafetyFilter(
        mode="prcbc", confidence=sigma, gamma=gamma, noise_std=s, v_max=np.ones(6),
        fov=False, radius_model="disc", obstacle_drift=False,
    )
    from safety import confidence_halfwidth

    assert filt.halfwidth == pytest.approx(confidence_halfwidth(sigma, np.sqrt(2) * s))
    # every mode the docs name is offered, and each is served by its own block kind
    assert FILTER_MODES == ("none", "cbc", "prcbc", "prcbc_tight", "prcbc_robust")
    st = random_state(np.random.default_rng(1))
    kinds = {}
    for mode in FILTER_MODES:
        G, g, block = SafetyFilter(mode=mode, noise_std=s, fov=False).constraints(st)
        kinds[mode] = (G is not None, type(block).__name__)
    assert kinds == {
        "none": (False, "NoneType"), "cbc": (True, "NoneType"), "prcbc": (False, "QuadraticBlock"),
        "prcbc_tight": (False, "HuberBlock"), "prcbc_robust": (False, "NormSumBlock"),
    }


def test_none_mode_passes_through():
    filt = _filter("none")
    v = np.full(6, 5.0)
    res = filt.project(random_state(np.random.default_rng(1)), v)
    assert np.array_equal(res.twist, v) and not res.intervened


def test_solve_qp_matches_brute_force_active_sets():
    """Dual active set vs enumeration of every active set on small random QPs."""
    from itertools import combinations

    rng = np.random.default_rng(600)
    for _ in range(60):
        n, p = 3, 6
        Mh = rng.normal(size=(n, n))
        Hm = Mh @ Mh.T + 0.5 * np.eye(n)
        q = rng.normal(size=n)
        C = rng.normal(size=(p, n))
        b = rng.normal(size=p) - 0.5
        res = solve_qp(np.linalg.inv(Hm), q, C, b)
        best = None
        for k in range(n + 1):
            for A in combinations(range(p), k):
                A = list(A)
                K = np.block([[Hm, -C[A].T], [C[A], np.zeros((k, k))]]) if k else Hm
                rhs = np.r_[-q, b[A]]
                try:
                    sol = np.linalg.solve(K, rhs)
                except np.linalg.LinAlgError:
                    continue
                x, lam = sol[:n], sol[n:]
                if np.all(lam >= -1e-10) and np.all(C @ x - b >= -1e-10):
                    best = x
        if best is None:
            assert not res.feasible
        else:
            assert res.feasible
            np.testing.assert_allclose(res.x, best, atol=1e-9)
            lam = res.lam
            np.testing.assert_allclose(Hm @ res.x + q - C.T @ lam, 0, atol=1e-9)
            assert lam.min() >= 0 and np.all(C @ res.x - b >= -1e-9)


def test_results_are_frozen_and_finite():
    filt = _filter("prcbc_robust")
    rng = np.random.default_rng(700)
    for _ in range(50):
        res = filt.project(random_state(rng), rng.uniform(-3, 3, 6))
        assert np.all(np.isfinite(res.twist)) and np.isfinite(res.max_violation)
        assert res.solve_time_s > 0
    with pytest.raises(FrozenInstanceError):
        res.feasible = True


@pytest.mark.parametrize("mode", ["prcbc", "prcbc_tight", "prcbc_robust"])
@pytest.mark.parametrize("radius_model", ["disc", "cone"])
def test_compiled_block_evaluation_matches_numpy_blocks(mode, radius_model):
    """The solver's compiled f, grad f and Lagrangian curvature equal the numpy blocks'."""
    from safety import _kernels

    rng = np.random.default_rng(700 + SOLVED_MODES.index(mode))
    filt = _filter(mode, radius_model=radius_model, drift=True)
    for _ in range(25):
        st = _with_drift(random_state(rng), rng)
        _, _, block = filt.constraints(st)
        V = rng.uniform(-1.0, 1.0, 6) * VMAX
        lam = rng.uniform(0.0, 2.0, block.count) * (rng.random(block.count) < 0.7)
        f, J = np.empty(block.count), np.empty((block.count, 6))
        _kernels.block_eval(block.kernel, V, f, J)
        f_ref, J_ref = block.evaluate(V)
        np.testing.assert_allclose(f, f_ref, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(J, J_ref, rtol=1e-12, atol=1e-14)
        H = np.zeros((6, 6))
        _kernels.block_curvature(block.kernel, V, lam, H)
        np.testing.assert_allclose(H, block.curvature(lam), rtol=1e-10, atol=1e-12)


def test_warmup_compiles_and_solves():
    from safety.solver import project, warmup

    warmup()
    res = project(np.ones(6), -np.ones(6), np.ones(6), np.array([[1.0, 0, 0, 0, 0, 0]]), np.array([-2.0]))
    assert res.feasible and res.iterations == 0 and np.array_equal(res.twist, np.ones(6))


def test_infeasible_box_case_returns_least_violation_not_the_reference():
    """V1 >= 2 with |V| <= 1: the least-violating twist has V1 = 1 (violation 1), not the
    clipped reference (violation 2). The slack problem alone is ill-conditioned here."""
    from safety.solver import project

    res = project(np.zeros(6), -np.ones(6), np.ones(6), np.array([[1.0, 0, 0, 0, 0, 0]]), np.array([2.0]))
    assert not res.feasible
    assert res.twist[0] == pytest.approx(1.0, abs=1e-8)
    assert res.max_violation == pytest.approx(1.0, rel=1e-8)
    np.testing.assert_allclose(res.twist[1:], 0.0, atol=1e-12)


@pytest.mark.parametrize("num_features", [4, 8])
def test_infeasible_fov_slack_matches_minimax_lp(num_features):
    """CBC + FoV rows, tiny box (many nearly dependent rows): least violation = LP minimum."""
    from scipy.optimize import linprog

    vm = np.array([0.01, 0.01, 0.01, 0.05, 0.05, 0.05])
    filt = SafetyFilter(mode="cbc", fov=True, noise_std=DEFAULT_NOISE_STD, v_max=vm)
    rng = np.random.default_rng(239)  # (239, 8 features): the first state once came back as the clipped reference
    n = 0
    for _ in range(60):
        st = random_state(rng, num_features=num_features)
        res = filt.project(st, np.zeros(6))
        if res.feasible:
            continue
        G, g, _ = filt.constraints(st)
        A = np.hstack([-G, -np.ones((G.shape[0], 1))])
        lp = linprog(np.r_[np.zeros(6), 1.0], A_ub=A, b_ub=-g, bounds=[(-v, v) for v in vm] + [(0, None)])
        # the solver's stated accuracy: 1e-6 relative plus twice its tolerance (1e-10)
        assert res.max_violation <= lp.x[-1] * (1 + 1e-6) + 2.5e-10, (res.max_violation, lp.x[-1])
        assert np.all(np.abs(res.twist) <= vm + 1e-15)
        n += 1
    assert n >= 3


@pytest.mark.parametrize("mode", SOLVED_MODES)
def test_duplicated_feature_gives_the_same_answer(mode):
    """A feature listed twice duplicates its certificate rows (singular active-set systems)."""
    rng = np.random.default_rng(800 + SOLVED_MODES.index(mode))
    filt = _filter(mode, fov=True)
    compared = 0
    for _ in range(40):
        st = random_state(rng)
        v_ref = rng.uniform(-1.2, 1.2, 6) * VMAX
        once = filt.project(st, v_ref)
        dup = filt.project(
            replace(st, features=np.vstack([st.features, st.features[:1]]), depths=np.r_[st.depths, st.depths[:1]]),
            v_ref,
        )
        assert dup.feasible == once.feasible
        if once.feasible:
            np.testing.assert_allclose(dup.twist, once.twist, atol=1e-8)
            compared += 1
    assert compared >= 10


def test_noise_free_tight_mode_with_feature_at_obstacle_centre_does_not_raise():
    st = ImageState(
        features=np.array([[0.0, 0.0], [0.2, 0.2], [-0.2, 0.2], [0.2, -0.2]]),
        depths=np.ones(4), obstacle_center=np.zeros(2), obstacle_depth=0.5, obstacle_radius=0.05,
    )
    res = SafetyFilter(mode="prcbc_tight", noise_std=0.0).project(st, np.zeros(6))
    assert np.all(np.isfinite(res.twist)) and res.intervened


def test_solver_project_validates_its_inputs():
    from safety.solver import project

    G, g = np.array([[1.0, 0, 0, 0, 0, 0]]), np.array([-2.0])
    res = project([0.5] * 6, [-1] * 6, [1] * 6, G, g)  # lists and ints are converted
    assert res.feasible and np.array_equal(res.twist, np.full(6, 0.5))
    for bad in (dict(v_ref=[np.nan] + [0.0] * 5), dict(lb=np.ones(6)), dict(slack_weight=0.0), dict(v_ref=np.zeros(5))):
        kw = dict(v_ref=np.zeros(6), lb=-np.ones(6), ub=np.ones(6), G=G, g=g)
        kw.update(bad)
        with pytest.raises(ValueError):
            project(**kw)


def test_solve_qp_ignores_repeated_guess_indices():
    rng = np.random.default_rng(900)
    for _ in range(20):
        C = rng.normal(size=(6, 3))
        b = rng.normal(size=6) - 0.5
        q = rng.normal(size=3)
        ref = solve_qp(np.eye(3), q, C, b)
        guess = ref.active + ref.active
        res = solve_qp(np.eye(3), q, C, b, guess=guess)
        assert res.feasible == ref.feasible
        if ref.feasible:
            np.testing.assert_allclose(res.x, ref.x, atol=1e-10)
            assert len(set(res.active)) == len(res.active)


# ----------------------------------------------------------------------------- issue 11 §1


def _overflowing_states(st):
    """The issue's states: finite fields whose certificate data overflow."""
    return {
        "obstacle_radius=1e160": replace(st, obstacle_radius=1e160),
        "obstacle_depth=1e-160": replace(st, obstacle_depth=1e-160),
        "obstacle_depth=1e-200": replace(st, obstacle_depth=1e-200),
        "features~1e155": replace(st, features=st.features * 0.0 + 1e155),
    }


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("metric", ["twist", "image"])
@pytest.mark.parametrize("mode", SOLVED_MODES)
def test_overflowing_state_raises_input_error_never_feasible(mode, metric):
    """Was: cbc/tight/robust returned v_ref with feasible=True, prcbc raised OverflowError,
    obstacle_depth=1e-200 ZeroDivisionError."""
    from safety import InputError, ShieldError

    st = random_state(np.random.default_rng(11))
    filt = SafetyFilter(mode=mode, confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=VMAX, fov=True,
                        metric=metric)
    for label, bad in _overflowing_states(st).items():
        with pytest.raises(InputError) as info:
            filt.project(bad, np.full(6, 0.05))
        assert isinstance(info.value, ShieldError) and isinstance(info.value, ValueError)
        msg = str(info.value)
        assert ("not finite" in msg and "has" in msg) or "cannot be computed" in msg, (label, msg)
        assert "obstacle_depth" in msg and "obstacle_radius" in msg, msg  # the state's magnitudes


def test_non_finite_data_is_named_by_the_solver():
    from safety import InputError
    from safety.solver import project

    G = np.array([[1.0, 0, 0, 0, 0, 0], [0, np.inf, 0, 0, 0, 0]])
    with pytest.raises(InputError, match=r"G \(linear rows\) has 1 non-finite"):
        project(np.zeros(6), -np.ones(6), np.ones(6), G, np.zeros(2))
    with pytest.raises(InputError, match=r"g \(linear bounds\)"):
        project(np.zeros(6), -np.ones(6), np.ones(6), G[:1], np.array([np.nan]))


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(tol=float("nan")), "tol"), (dict(tol=1.0), "tol"), (dict(tol=float("inf")), "tol"),
        (dict(tol=0.0), "tol"), (dict(tol=-1e-10), "tol"), (dict(tol=2e-6), "tol"), (dict(tol="a"), "tol"),
        (dict(gamma=0.0), "gamma"), (dict(gamma=float("inf")), "gamma"), (dict(gamma=1e300), "gamma"),
        (dict(noise_std=1e300), "noise_std"), (dict(noise_std=-1e-3), "noise_std"),
        (dict(noise_std=float("nan")), "noise_std"), (dict(confidence=float("nan")), "confidence"),
        (dict(confidence=1.0 - 1e-17), "confidence"), (dict(confidence=1.0 - 1e-16, noise_std=0.01), "confidence"),
        (dict(v_max=(1e300,) * 6), "v_max"), (dict(v_max=(0.1,) * 5 + (float("nan"),)), "v_max"),
    ],
)
def test_every_numeric_setting_is_validated(kwargs, name):
    """Was: tol never validated (tol=nan hung, tol=1 gave feasible=True at violation 0.02),
    noise_std=1e300 hung in the compiled loop."""
    from safety import ConfigError

    with pytest.raises(ConfigError, match=name):
        SafetyFilter(mode="prcbc_tight", fov=True, **kwargs)


def test_largest_tolerance_still_means_feasible():
    """At tol = TOL_MAX a feasible answer violates no certificate by more than tol."""
    from safety.solver import TOL_MAX

    rng = np.random.default_rng(12)
    for mode in SOLVED_MODES:
        filt = SafetyFilter(mode=mode, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=VMAX, fov=True, tol=TOL_MAX)
        for _ in range(40):
            st = random_state(rng)
            res = filt.project(st, rng.uniform(-1.2, 1.2, 6) * VMAX)
            if not res.feasible:
                assert res.status != "optimal"
                continue
            G, g, block = filt.constraints(st)
            worst = float(np.max(g - G @ res.twist))
            if block is not None:
                worst = max(worst, float(np.max(-block.values(res.twist))))
            assert worst <= TOL_MAX * (1 + 1e-9), (mode, worst)


def test_kernel_loops_terminate_and_flag_on_nan_and_overflow():
    """The compiled loops cannot be interrupted: NaN comparisons must end them. A NaN
    tolerance (refused by the filter, passed here below it) and a tight block whose
    ``gamma r^2`` overflows (noise_std=1e300 hung before) come back flagged, in the box."""
    from safety.barriers import tight_coefficients
    from safety.constraints import HuberBlock
    from safety.filter import STATUSES
    from safety.solver import MAX_QP_TOTAL, MAX_SQP_TOTAL, project_unchecked

    rng = np.random.default_rng(13)
    filt = _filter("prcbc", fov=True)
    for _ in range(15):
        st = random_state(rng)
        v = rng.uniform(-1.2, 1.2, 6) * VMAX
        G, g, block = filt.constraints(st)
        huge = HuberBlock(tight_coefficients(st, 1e4, 1e300))
        for blk, tol in ((block, float("nan")), (huge, 1e-10)):
            res = project_unchecked(v, -VMAX, VMAX.copy(), G, g, blk, tol=tol)
            assert res.status in STATUSES and res.feasible == (res.status == "optimal")
            assert np.all(np.isfinite(res.twist)) and np.all(np.abs(res.twist) <= VMAX)
            assert res.iterations <= MAX_SQP_TOTAL and res.qp_iterations <= MAX_QP_TOTAL + MAX_SQP_TOTAL
            if tol != tol:
                assert not res.feasible  # nothing converges to a NaN tolerance


def test_solve_qp_never_claims_a_nan_row_holds():
    """Was: gi_qp returned feasible=True with a NaN bound (NaN >= thr is False, so the row
    never counted as violated); the NaN step could also drive the active count negative."""
    from safety import _kernels

    C = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    b = np.array([1.0, np.nan, 0.5])
    out = _kernels.gi_qp(np.eye(2), np.zeros(2), C, b, np.zeros(1, dtype=np.int64), 0, 100)
    assert out[4] is False or out[4] == 0
    assert out[6] == _kernels.QP_NUMERICAL
    with pytest.raises(ValueError, match="b must be finite"):
        solve_qp(np.eye(2), np.zeros(2), C, b)


def test_solver_errors_are_shield_errors():
    """ShieldError is the base of every error the solver and filter raise."""
    from safety import ConfigError, InputError, ShieldError
    from safety.solver import project

    G, g = np.array([[1.0, 0, 0, 0, 0, 0]]), np.array([-2.0])
    ok = dict(v_ref=np.zeros(6), lb=-np.ones(6), ub=np.ones(6), G=G, g=g)
    for bad, cls in ((dict(v_ref=[np.nan] * 6), InputError), (dict(lb=np.ones(6)), InputError),
                     (dict(G=np.ones((1, 5))), InputError), (dict(tol=1.0), ConfigError),
                     (dict(max_iter=0), ConfigError), (dict(slack_weight=0.0), ConfigError)):
        with pytest.raises(cls) as info:
            project(**{**ok, **bad})
        assert isinstance(info.value, ShieldError) and isinstance(info.value, ValueError)
    with pytest.raises(ShieldError):
        solve_qp(np.eye(2), np.zeros(2), np.eye(2), -np.ones(2), max_iter=0)
    with pytest.raises(ShieldError):
        SafetyFilter(mode="magic")
    st = replace(random_state(np.random.default_rng(16)), image_bounds=None)
    with pytest.raises(InputError, match="image_bounds"):  # was barriers' plain ValueError
        SafetyFilter(mode="prcbc", fov=True).project(st, np.zeros(6))


def test_status_is_reported_and_consistent_with_feasible():
    from safety.filter import STATUSES

    rng = np.random.default_rng(14)
    seen = set()
    for mode in SOLVED_MODES:
        filt = _filter(mode)
        for _ in range(40):
            res = filt.project(random_state(rng), rng.uniform(-1.2, 1.2, 6) * VMAX)
            assert res.status in STATUSES and res.feasible == (res.status == "optimal")
            assert res.as_info()["status"] == res.status
            seen.add(res.status)
    assert {"optimal", "infeasible"} <= seen


def test_a_mode_is_added_in_one_place(monkeypatch):
    """The registry is the only dispatch: a new entry gives a working filter mode and a
    cvxpy reference (here a copy of CBC under another name)."""
    from safety import filter as filter_module
    from safety import reference
    from safety.filter import MODES, ModeSpec

    assert FILTER_MODES == tuple(MODES)
    for name, spec in MODES.items():  # every solved mode has its cvxpy form
        assert (spec.cvxpy_form is None) == (name == "none")
        if spec.cvxpy_form is not None:
            assert spec.cvxpy_form in reference._FORMS
    monkeypatch.setitem(MODES, "cbc_copy", replace(MODES["cbc"], name="cbc_copy"))
    st = random_state(np.random.default_rng(15))
    v = np.full(6, 0.3)
    a = _filter("cbc").project(st, v)
    b = _filter("cbc_copy").project(st, v)
    np.testing.assert_array_equal(a.twist, b.twist)
    assert b.mode == "cbc_copy" and filter_module.MODES["cbc_copy"].certificate is MODES["cbc"].certificate
    pytest.importorskip("cvxpy")
    V, status = reference.solve_rebuild(_filter("cbc_copy"), st, v)
    if status == "optimal" and a.feasible:
        np.testing.assert_allclose(V, a.twist, atol=1e-6)
    assert isinstance(MODES["cbc_copy"], ModeSpec)


# --- Ctrl-C inside a compiled kernel ----------------------------------------------------

_SIGINT_ROUNDS = r'''
import os, signal, sys, threading, time
import numpy as np
from safety import solver
# a test run started in the background by a non-interactive shell inherits SIGINT as ignored:
# restore Python's handler (as the scripts' run_main does), or no interrupt would ever arrive
signal.signal(signal.SIGINT, signal.default_int_handler)
solver.warmup()
rng = np.random.default_rng(int(sys.argv[1]))
v = rng.normal(size=6); lb = -np.ones(6); ub = np.ones(6)
G = rng.normal(size=(8, 6)); g = rng.normal(size=8)
Hinv = np.eye(6); C = rng.normal(size=(8, 6)); b = rng.normal(size=8) - 2.0
calls = [lambda: solver.project_raw(v, lb, ub, G, g), lambda: solver.solve_qp(Hinv, v, C, b),
         lambda: solver.nonfinite_message(G, g, None)]
inside = 0
for r in range(12):
    call = calls[r % len(calls)]
    done = threading.Event()
    delay = 0.05 + 0.1 * rng.random()

    def fire():  # Ctrl-C after a random delay, again every 0.2 s until the loop has seen one
        time.sleep(delay)
        while not done.is_set():
            os.kill(os.getpid(), signal.SIGINT)
            done.wait(0.2)

    t = threading.Thread(target=fire, daemon=True)
    t.start()
    deadline = time.monotonic() + 60.0
    try:
        while True:
            call()
            if time.monotonic() > deadline:
                print("no interrupt within 60 s in round", r)
                sys.exit(2)
    except KeyboardInterrupt as e:
        inside += e.__traceback__.tb_next is not None  # raised below this frame: in the call
    except SystemError as e:
        print("SystemError", r, e)
        sys.exit(1)
    finally:
        done.set()
    while t.is_alive():  # a last interrupt may still land while the thread ends
        try:
            t.join()
            time.sleep(0.05)
        except KeyboardInterrupt:
            pass
print("ok", inside)
'''


def test_ctrl_c_during_a_kernel_call_is_a_keyboard_interrupt():
    """A SIGINT that lands while a numba kernel runs surfaces as ``KeyboardInterrupt``, not
    as numba's ``SystemError: ... returned a result with an exception set`` (which broke
    the scripts' Ctrl-C path: a traceback and exit code 1 instead of 130). Before the fix,
    about one interrupt in six landed inside a kernel and came out as SystemError, so twelve
    rounds without one are a real check. The subprocess restores Python's SIGINT handler (a
    test run started in the background inherits SIGINT as ignored, and the round then hung
    until the timeout), repeats the signal every 0.2 s until the loop has seen it, and gives
    up after 60 s per round."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", _SIGINT_ROUNDS, "0"], cwd=root, capture_output=True,
                          text=True, timeout=300, env={**__import__("os").environ, "PYTHONPATH": str(root)})
    assert proc.returncode == 0 and proc.stdout.split()[:1] == ["ok"], proc.stdout + proc.stderr[-2000:]
    assert int(proc.stdout.split()[1]) >= 6, proc.stdout  # most interrupts landed inside the calls


def test_interrupt_cause_walks_the_exception_chain():
    from safety.solver import _interrupt_cause

    inner = KeyboardInterrupt()
    mid = SystemError("a")
    mid.__context__ = inner
    outer = SystemError("b")
    outer.__cause__ = mid
    assert _interrupt_cause(outer)
    plain = SystemError("c")
    plain.__context__ = ValueError("d")
    assert not _interrupt_cause(plain)
    loop = SystemError("e")
    loop.__context__ = loop
    assert not _interrupt_cause(loop)
