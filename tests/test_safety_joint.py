"""Joint-space shield: the change of variables, the arm barriers' derivatives (central
differences), every mode against cvxpy + clarabel solving directly in ``qd``, the hard rate
box, the active families and bad inputs."""

from __future__ import annotations

import numpy as np
import pytest

from _arm_fixtures import (
    CAMERA,
    QD_MAX,
    RADII,
    ROBOT,
    make_arm,
    points,
    random_q,
    sigma_min,
    spheres_near_arm,
)
from safety import ArmState, ConfigError, InputError, SafetyFilter
from safety.joint import (
    JointMap,
    arm_rows,
    collision_rows,
    collision_terms,
    joint_limit_rows,
    never_binding,
    singularity_row,
)
from safety.reference import reference_arm_rows, solve_joint_rebuild
from safety.testing import DEFAULT_NOISE_STD, random_multi_state, random_state
from ibvs_geometry.capsule import segment_point_closest

MODES = ("cbc", "prcbc", "prcbc_tight", "prcbc_robust")
VMAX = np.array([0.25, 0.25, 0.25, 0.6, 0.6, 0.6])


def _filter(mode, space="joint", **kw):
    kw.setdefault("fov", True)
    kw.setdefault("metric", "twist")  # the image metric in joint space: test_safety_metric.py
    kw.setdefault("sigma_floor", 0.05)  # the opt-in singularity barrier: its row is tested here
    return SafetyFilter(mode=mode, confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=VMAX,
                        space=space, **kw)


def _objective(filt, arm, v_ref, qd):
    r = arm.J_cam @ qd - v_ref
    return float(r @ r + filt.mu * qd @ qd)


# ----------------------------------------------------------------------------- change of variables


def test_change_of_variables_is_exact_for_objective_and_every_block():
    rng = np.random.default_rng(0)
    arm = make_arm(random_q(rng))
    jm = JointMap(arm.J_cam, 4e-6, arm.qd_max)
    assert np.allclose(jm.R.T @ jm.R, arm.J_cam.T @ arm.J_cam + 4e-6 * np.eye(6), atol=1e-13)
    v_ref = rng.normal(size=6) * VMAX
    y_ref = jm.y_ref(v_ref)
    const = v_ref @ v_ref - y_ref @ y_ref
    for _ in range(5):
        qd = rng.uniform(-1, 1, 6) * QD_MAX
        y = jm.R @ qd
        direct = np.sum((arm.J_cam @ qd - v_ref) ** 2) + 4e-6 * qd @ qd
        assert np.isclose(np.sum((y - y_ref) ** 2) + const, direct, rtol=1e-10, atol=1e-12)
        assert np.allclose(jm.T @ y, arm.J_cam @ qd, atol=1e-12)
    state = random_state(rng)
    for mode in ("prcbc", "prcbc_tight", "prcbc_robust"):
        _, _, block = _filter(mode).constraints(state)
        by = jm.block(block)
        for _ in range(4):
            qd = rng.uniform(-1, 1, 6) * QD_MAX
            y = jm.R @ qd
            V = arm.J_cam @ qd
            fy, _ = by.evaluate(y)
            fv, _ = block.evaluate(V)
            assert np.allclose(fy, fv, rtol=1e-9, atol=1e-12), mode
    # the redundant y box holds for every corner of the rate box
    for _ in range(20):
        qd = rng.choice([-1.0, 1.0], 6) * QD_MAX
        assert (np.abs(jm.R @ qd) <= jm.y_bound).all()


# ----------------------------------------------------------------------------- barrier derivatives


def test_joint_limit_rows_are_dh_dt_plus_gamma_h():
    rng = np.random.default_rng(1)
    arm = make_arm(random_q(rng))
    G, g = joint_limit_rows(arm, 5.0, 0.01)
    qd = rng.normal(size=6)

    def h(q):
        return np.concatenate((q - arm.q_min - 0.01, arm.q_max - 0.01 - q))

    eps = 1e-6
    dh = (h(arm.q + eps * qd) - h(arm.q - eps * qd)) / (2 * eps)
    assert np.allclose(G @ qd, dh, atol=1e-8)
    assert np.allclose(g, -5.0 * h(arm.q))


def test_singularity_row_matches_central_differences_of_sigma_min():
    rng = np.random.default_rng(2)
    for _ in range(5):
        q = random_q(rng, margin=0.8)
        arm = make_arm(q)
        G, g = singularity_row(arm, 2.0, 0.05)
        qd = rng.normal(size=6)
        eps = 1e-6
        dsig = (sigma_min(q + eps * qd) - sigma_min(q - eps * qd)) / (2 * eps)
        assert np.isclose(G[0] @ qd, dsig, rtol=1e-5, atol=1e-8)
        assert np.isclose(g[0], -2.0 * (sigma_min(q) - 0.05))


def _true_surface_distance(q, c, radii_s):
    a, b = points(q)
    _, _, d = segment_point_closest(a[:, None, :], b[:, None, :], c[None, :, :])
    return d - RADII[:, None] - radii_s[None, :]


def test_collision_rows_match_central_differences_with_the_sphere_velocity():
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(6):
        q = random_q(rng)
        c, v = spheres_near_arm(rng, q, 3)
        R = np.array([0.04, 0.06, 0.05])
        arm = make_arm(q, c, v, R, present=np.array([True, False, True]))
        h, Jh, drift, pairs = collision_terms(arm, margin=0.02)
        qd = rng.normal(size=6)
        eps = 1e-6
        dp = _true_surface_distance(q + eps * qd, c + eps * v, R)
        dm = _true_surface_distance(q - eps * qd, c - eps * v, R)
        d0 = _true_surface_distance(q, c, R)
        for j, (li, k) in enumerate(pairs):
            assert k != 1  # the absent slot has no row
            assert np.isclose(h[j], d0[li, k] - 0.02, atol=1e-12)
            assert np.isclose(Jh[j] @ qd + drift[j], (dp[li, k] - dm[li, k]) / (2 * eps), rtol=1e-5, atol=1e-7)
            checked += 1
        G, g = collision_rows(arm, 3.0, 0.02)
        assert np.allclose(g, -3.0 * h - drift)
    assert checked == 6 * 4 * 2


def test_collision_rows_with_a_clamped_closest_point_match_central_differences():
    rng = np.random.default_rng(4)
    q = random_q(rng)
    a, b = points(q)
    # beyond the far end of capsule 1 (t clamped at 1) and before the start of capsule 2 (t = 0)
    c = np.array([b[1] + 0.2 * (b[1] - a[1]) / np.linalg.norm(b[1] - a[1]),
                  a[2] - 0.25 * (b[2] - a[2]) / np.linalg.norm(b[2] - a[2])])
    v = rng.normal(size=(2, 3)) * 0.2
    R = np.array([0.03, 0.03])
    arm = make_arm(q, c, v, R)
    h, Jh, drift, pairs = collision_terms(arm)
    qd = rng.normal(size=6)
    eps = 1e-6
    dp = _true_surface_distance(q + eps * qd, c + eps * v, R)
    dm = _true_surface_distance(q - eps * qd, c - eps * v, R)
    for j, (li, k) in enumerate(pairs):
        assert np.isclose(Jh[j] @ qd + drift[j], (dp[li, k] - dm[li, k]) / (2 * eps), rtol=1e-5, atol=1e-7)


def test_reference_arm_rows_agree_with_the_filter_rows():
    rng = np.random.default_rng(5)
    q = random_q(rng)
    c, v = spheres_near_arm(rng, q, 2)
    arm = make_arm(q, c, v)
    filt = _filter("cbc")
    Gr, gr = reference_arm_rows(filt, arm)
    Gj, gj = joint_limit_rows(arm, filt.joint_gamma, filt.joint_margin)
    Gs, gs = singularity_row(arm, filt.singularity_gamma, filt.sigma_floor)
    Gc, gc = collision_rows(arm, filt.collision_gamma, filt.collision_margin)
    G = np.vstack((Gj[np.r_[0:12].reshape(2, 6).T.reshape(-1)], Gs, Gc))
    g = np.concatenate((gj[np.r_[0:12].reshape(2, 6).T.reshape(-1)], gs, gc))
    assert np.allclose(Gr, G, atol=1e-7) and np.allclose(gr, g, atol=1e-7)


def test_compiled_arm_rows_and_joint_map_equal_the_numpy_definitions():
    rng = np.random.default_rng(6)
    for trial in range(8):
        q = random_q(rng, margin=0.6)
        c, v = spheres_near_arm(rng, q, 3, clearance=(0.0, 0.6))
        q_max = np.full(6, 4.0)
        q_max[trial % 6] = q[trial % 6] + 0.05  # one joint near its limit: its row is kept
        arm = make_arm(q, c, v, present=np.array([True, trial % 2 == 0, True]), q_max=q_max)
        Gj, gj = joint_limit_rows(arm, 5.0, 0.01)
        Gs, gs = singularity_row(arm, 2.0, 0.05)
        Gc, gc = collision_rows(arm, 3.0, 0.02)
        G = np.vstack((Gj, Gs, Gc))
        g = np.concatenate((gj, gs, gc))
        fam = np.array([0] * 12 + [1] + [2] * len(gc))
        keep = ~never_binding(G, g, arm.qd_max)
        assert keep.sum() < len(g)  # some rows are dropped ...
        Gk, gk, fk = arm_rows(arm, 5.0, 0.01, 0.05, 2.0, 3.0, 0.02)
        assert np.allclose(Gk, G[keep], atol=1e-14) and np.allclose(gk, g[keep], atol=1e-14)
        assert np.array_equal(fk, fam[keep])
        # ... and exactly those that hold at every corner of the rate box
        corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * 6)).reshape(6, -1).T * arm.qd_max
        assert ((corners @ G[~keep].T) >= g[~keep]).all()
        assert ((corners @ G[keep].T) < g[keep]).any(axis=0).all()
        jm = JointMap(arm.J_cam, 4e-6, arm.qd_max)
        H = arm.J_cam.T @ arm.J_cam + 4e-6 * np.eye(6)
        assert np.allclose(jm.R, np.linalg.cholesky(H).T, atol=1e-12) and np.allclose(jm.Rinv @ jm.R, np.eye(6))
    assert arm_rows(arm, 5.0, 0.01, None, 2.0, 3.0, 0.02)[2].tolist().count(1) == 0


# ----------------------------------------------------------------------------- solver vs cvxpy


def _states(rng, n_obs):
    if n_obs == 1:
        return random_state(rng)
    return random_multi_state(rng, num_features=9, num_obstacles=n_obs, near_occlusion=0.3)


def _check_against_cvxpy(filt, state, arm, v_ref, fov_features=None):
    res = filt.project_joint(state, arm, v_ref, fov_features=fov_features)
    qd_ref, status = solve_joint_rebuild(filt, state, arm, v_ref, fov_features=fov_features)
    assert res.joint_rates is not None and np.all(np.abs(res.joint_rates) <= arm.qd_max)
    assert np.allclose(res.twist, arm.J_cam @ res.joint_rates, atol=1e-12)
    if qd_ref is None:
        if status == "infeasible":  # clarabel proves infeasibility: ours must be flagged
            assert not res.feasible and res.max_violation > 0, (filt.mode, res.status)
            return res, "infeasible"
        return res, None  # (a clarabel failure says nothing)
    assert res.feasible, (filt.mode, res.status, status)
    f_ours, f_ref = _objective(filt, arm, v_ref, res.joint_rates), _objective(filt, arm, v_ref, qd_ref)
    # optimality: ours is no worse than clarabel's (which stops ~1e-7 inside the set)
    assert f_ours <= f_ref + 1e-6 * (1 + f_ref), (filt.mode, f_ours, f_ref)
    assert np.allclose(res.joint_rates, qd_ref, atol=2e-4 * (1 + np.abs(qd_ref).max())), (filt.mode, res.joint_rates,
                                                                                       qd_ref)
    return res, qd_ref


_CVXPY_CASES = [(mode, 1) for mode in MODES + ("none",)] + [
    # 9 features x 3 obstacles: the nonlinear modes' cvxpy problems take 5-15 s here
    pytest.param(mode, 3, marks=pytest.mark.slow) if mode in ("prcbc", "prcbc_tight", "prcbc_robust") else (mode, 3)
    for mode in MODES + ("none",)
]


@pytest.mark.parametrize("mode, n_obs", _CVXPY_CASES)
def test_every_mode_matches_cvxpy_in_joint_space(mode, n_obs):
    rng = np.random.default_rng(100 + MODES.__len__() * n_obs + len(mode))
    n_cases = 4 if n_obs == 1 else 5
    solved = 0
    fov = n_obs == 1  # (the random 9x3 states with FoV rows are mostly infeasible: few optimal checks)
    for _ in range(n_cases):
        state = _states(rng, n_obs)
        q = random_q(rng)
        c, v = spheres_near_arm(rng, q, 2, clearance=(0.02, 0.1))
        arm = make_arm(q, c, v)
        for scale in (1.0, 6.0):
            d = rng.normal(size=6)
            v_ref = scale * VMAX * d / np.linalg.norm(d)
            _, ref = _check_against_cvxpy(_filter(mode, fov=fov), state, arm, v_ref)
            solved += ref is not None
    # compared: optimal points, and proofs of infeasibility (clarabel fails on some random 9x3 states)
    assert solved >= (4 if n_obs == 1 else 2)


def test_fov_only_and_no_obstacle_paths_match_cvxpy():
    rng = np.random.default_rng(7)
    st = random_state(rng)
    q = random_q(rng)
    arm = make_arm(q, *spheres_near_arm(rng, q, 1, clearance=(0.0, 0.02)))
    fov = (st.features, st.depths, (-0.5, 0.5, -0.4, 0.4))
    for mode in ("cbc", "prcbc_robust"):
        d = rng.normal(size=6)
        _check_against_cvxpy(_filter(mode), None, arm, 5 * VMAX * d / np.linalg.norm(d), fov_features=fov)


def test_mode_none_is_damped_least_squares_inside_the_rate_box_and_clipped_outside():
    rng = np.random.default_rng(8)
    arm = make_arm(random_q(rng))
    filt = _filter("none")
    v_small = 0.1 * VMAX
    res = filt.project_joint(None, arm, v_small)
    J = arm.J_cam
    dls = np.linalg.solve(J.T @ J + filt.mu * np.eye(6), J.T @ v_small)
    assert np.allclose(res.joint_rates, dls, atol=1e-12) and res.active == ()
    # the env's own twist-mode map (J^T (J J^T + lambda^2)^-1 V, lambda = 0.002) is the same
    env_map = J.T @ np.linalg.solve(J @ J.T + 0.002**2 * np.eye(6), v_small)
    assert np.allclose(res.joint_rates, env_map, atol=1e-10)
    big = 40 * VMAX
    res = filt.project_joint(None, arm, big)
    assert "rate" in res.active and np.abs(res.joint_rates).max() == pytest.approx(2.0)
    _check_against_cvxpy(filt, None, arm, big)


# ----------------------------------------------------------------------------- hard box, infeasible, active


def _violation(filt, state, arm, qd):
    """Worst violation at ``qd`` of every constraint: image rows and block on ``J qd``, the
    unpruned reference arm rows, the rate box."""
    G, g, block = filt.constraints(state)
    V = arm.J_cam @ qd
    worst = [0.0]
    if G is not None:
        worst.append(float(np.max(g - G @ V)))
    if block is not None:
        worst.append(float(np.max(-block.values(V))))
    Ga, ga = reference_arm_rows(filt, arm)
    worst.append(float(np.max(ga - Ga @ qd)))
    worst.append(float(np.max(np.abs(qd) - arm.qd_max)))
    return max(worst)



def test_infeasible_problems_keep_the_rate_box_and_are_flagged_not_raised():
    rng = np.random.default_rng(9)
    filt = _filter("prcbc_robust", collision_gamma=50.0)
    n_infeasible = 0
    for _ in range(6):
        q = random_q(rng)
        a, b = points(q)
        # a fast sphere already inside the camera capsule, coming closer: cannot be escaped
        c = np.array([0.5 * (a[3] + b[3]) + np.array([0.0, 0.0, 0.01])])
        v = np.array([[0.0, 0.0, -3.0]])
        arm = make_arm(q, c, v, np.array([0.1]))
        st = random_state(rng)
        res = filt.project_joint(st, arm, rng.normal(size=6) * VMAX)
        assert np.all(np.abs(res.joint_rates) <= QD_MAX)
        assert np.allclose(res.twist, arm.J_cam @ res.joint_rates, atol=1e-12)
        if not res.feasible:
            n_infeasible += 1
            assert res.status in ("infeasible", "iteration_limit", "numerical") and res.max_violation > 0
            assert "collision" in res.active
            # the reported violation is the violation of the returned rates (recomputed from the
            # unpruned reference rows): the solver's answer itself was inside the rate box
            assert np.isclose(res.max_violation, _violation(filt, st, arm, res.joint_rates), rtol=1e-6, atol=1e-9)
    assert n_infeasible >= 5


def test_joint_limit_barrier_binds_and_is_reported():
    rng = np.random.default_rng(10)
    q = random_q(rng)
    q_max = np.full(6, 10.0)
    q_max[1] = q[1] + 0.02  # joint 2 just below its (tightened) limit
    arm = make_arm(q, q_min=np.full(6, -10.0), q_max=q_max)
    filt = _filter("none")
    # a twist whose least-squares rates drive joint 2 up fast
    qd_push = np.zeros(6)
    qd_push[1] = 1.5
    v_ref = arm.J_cam @ qd_push
    res = _filter("cbc").project_joint(None, arm, v_ref)
    assert "joint_limit" in res.active
    # gamma (q_max - margin - q) = 5 * 0.01
    assert res.joint_rates[1] <= 5.0 * 0.01 + 1e-9
    assert filt.project_joint(None, arm, v_ref).joint_rates[1] == pytest.approx(1.5, rel=1e-4)
    _check_against_cvxpy(_filter("cbc"), None, arm, v_ref)


def test_singularity_and_collision_families_are_reported_when_they_bind():
    rng = np.random.default_rng(11)
    q = random_q(rng)
    arm = make_arm(q)
    # a floor just below sigma_min and a reference along -grad: the barrier must bind
    filt = _filter("cbc", sigma_floor=arm.sigma_min - 1e-3)
    qd_bad = -arm.sigma_min_grad / np.linalg.norm(arm.sigma_min_grad)
    res = filt.project_joint(None, arm, arm.J_cam @ qd_bad)
    assert "singularity" in res.active and res.feasible
    assert arm.sigma_min_grad @ res.joint_rates >= -2.0 * 1e-3 - 1e-9
    c, v = spheres_near_arm(rng, q, 1, clearance=(0.0, 0.01))
    arm = make_arm(q, c, v * 0)
    h, Jh, _, _ = collision_terms(arm, 0.02)
    j = int(np.argmin(h))
    qd_in = -Jh[j] / np.linalg.norm(Jh[j]) * 2.0  # drives the closest pair together
    res = _filter("cbc").project_joint(None, arm, arm.J_cam @ qd_in)
    assert "collision" in res.active
    _check_against_cvxpy(_filter("cbc"), None, arm, arm.J_cam @ qd_in)


def test_the_singularity_barrier_is_opt_in():
    """``SafetyFilter``'s default ``sigma_floor`` is None (no singularity row: docs/RESULTS.md, "The
    singularity barrier's default"); ``sigma_floor=0.05`` puts the row in, and it then binds
    where the default lets the reference drive ``sigma_min`` below the floor."""
    rng = np.random.default_rng(11)
    arm = make_arm(random_q(rng))
    qd_bad = -arm.sigma_min_grad / np.linalg.norm(arm.sigma_min_grad)
    v_ref = arm.J_cam @ qd_bad
    kw = dict(confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=VMAX, space="joint")
    default = SafetyFilter(mode="cbc", **kw)
    assert default.sigma_floor is None
    res = default.project_joint(None, arm, v_ref)
    assert "singularity" not in res.active
    assert arm.sigma_min_grad @ res.joint_rates < -2.0 * (arm.sigma_min - (arm.sigma_min - 1e-3)) - 1e-6
    opt_in = SafetyFilter(mode="cbc", sigma_floor=arm.sigma_min - 1e-3, **kw)
    assert "singularity" in opt_in.project_joint(None, arm, v_ref).active


# ----------------------------------------------------------------------------- bad inputs


def test_bad_arm_state_fields_are_named():
    rng = np.random.default_rng(12)
    arm = make_arm(random_q(rng), *spheres_near_arm(rng, random_q(rng), 1))
    good = {k: getattr(arm, k) for k in ArmState.__dataclass_fields__}
    bad_values = {
        "q": np.full(6, np.nan), "J_cam": np.zeros((6, 5)), "qd_max": -np.ones(6), "dt": 0.0,
        "capsule_Ja": np.zeros((2, 3, 6)), "sphere_velocity": np.full((1, 3), np.inf),
        "sphere_present": np.array([1]), "sigma_min_grad": np.zeros(5), "capsule_radius": -np.ones(4),
    }
    for name, val in bad_values.items():
        with pytest.raises(InputError, match=name):
            ArmState(**{**good, name: val})
    with pytest.raises(InputError, match="q_min"):
        ArmState(**{**good, "q_min": good["q_max"]})


def test_from_context_reads_the_contract_dict_and_names_missing_keys():
    rng = np.random.default_rng(13)
    q = random_q(rng)
    arm = make_arm(q, *spheres_near_arm(rng, q, 2))
    d = {"q": arm.q, "q_min": arm.q_min, "q_max": arm.q_max, "qd_max": arm.qd_max, "dt": arm.dt,
         "J_cam": arm.J_cam, "sigma_min": arm.sigma_min, "sigma_min_grad": arm.sigma_min_grad,
         "capsules": {"names": list(arm.capsule_names), "a": arm.capsule_a, "b": arm.capsule_b,
                      "radius": arm.capsule_radius, "Ja": arm.capsule_Ja, "Jb": arm.capsule_Jb},
         "spheres": {"center": arm.sphere_center, "velocity": arm.sphere_velocity, "radius": arm.sphere_radius,
                     "present": arm.sphere_present}}
    back = ArmState.from_context(d)
    assert back.capsule_names == arm.capsule_names and np.array_equal(back.capsule_Jb, arm.capsule_Jb)
    with pytest.raises(InputError, match="sigma_min_grad"):
        ArmState.from_context({k: v for k, v in d.items() if k != "sigma_min_grad"})
    with pytest.raises(InputError, match="velocity"):
        ArmState.from_context({**d, "spheres": {k: v for k, v in d["spheres"].items() if k != "velocity"}})


def test_project_joint_bad_inputs_and_settings():
    rng = np.random.default_rng(14)
    arm = make_arm(random_q(rng))
    filt = _filter("prcbc_robust")
    with pytest.raises(InputError, match="v_ref"):
        filt.project_joint(None, arm, [0.0] * 5)
    with pytest.raises(InputError, match="v_ref"):
        filt.project_joint(None, arm, [np.nan] * 6)
    with pytest.raises(InputError, match="ArmState"):
        filt.project_joint(None, {"q": 0}, np.zeros(6))
    with pytest.raises(InputError, match="ImageState"):
        filt.project_joint("state", arm, np.zeros(6))
    with pytest.raises(ConfigError, match="joint_gamma"):
        _filter("cbc", joint_gamma=60.0).project_joint(None, arm, np.zeros(6))
    for kw, name in (({"space": "task"}, "space"), ({"mu": 0.0}, "mu"), ({"collision_margin": -1}, "collision_margin"),
                     ({"sigma_floor": np.nan}, "sigma_floor"), ({"singularity_gamma": 0}, "singularity_gamma")):
        with pytest.raises(ConfigError, match=name):
            _filter("cbc", **kw)


def test_camera_space_results_are_unchanged_by_the_joint_options():
    rng = np.random.default_rng(15)
    st = random_state(rng)
    v = rng.normal(size=6) * VMAX * 3
    a = _filter("prcbc_robust", space="camera").project(st, v)
    b = SafetyFilter(mode="prcbc_robust", confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=VMAX,
                     fov=True, metric="twist").project(st, v)
    assert np.array_equal(a.twist, b.twist) and a.joint_rates is None and "joint_rates" not in a.as_info()


def test_fixture_kinematics_match_the_env_camera():
    # the fixture's last capsule ends at the camera origin of Puma560.camera_pose
    rng = np.random.default_rng(16)
    q = random_q(rng)
    assert np.allclose(points(q)[1][-1], ROBOT.camera_pose(q)[:3, 3]) and CAMERA[2, 3] > 0
