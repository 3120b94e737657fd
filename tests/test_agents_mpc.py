"""MPCController: QP against cvxpy, convergence vs IBVS, MPC-CBF rows, fallbacks, arguments."""

from __future__ import annotations

import numpy as np
import pytest

import agents.mpc
from agents import IBVSController, MPCController
from agents.base import unpack_observation
from agents.mpc import ProxQPWorkspace
from ibvs_geometry import interaction_matrix_stack

try:
    from test_agents_scene import (
        DT, POINTS_3, POINTS_5, TWIST_SCALE, FakeIBVSEnv, default_scene, run_closed_loop, scene_with_points,
    )
except ImportError:  # tests/ imported as a package
    from tests.test_agents_scene import (
        DT, POINTS_3, POINTS_5, TWIST_SCALE, FakeIBVSEnv, default_scene, run_closed_loop, scene_with_points,
    )

VARIANTS = [
    dict(linearization="frozen"),
    dict(linearization="relinearize"),
    dict(linearization="frozen", occlusion_constraints=True),
    dict(linearization="relinearize", occlusion_constraints=True),
]


def _cvxpy_frozen_plan(obs, N, Q, R, F):
    """The paper's MPC written independently: explicit states, ``e(k+1) = e(k) + dt L V(k)``."""
    cp = pytest.importorskip("cvxpy")
    d = unpack_observation(obs)
    L = interaction_matrix_stack(d["features"].reshape(-1, 2), d["feature_depths"])
    e0 = d["features"] - d["desired_features"]
    u = cp.Variable((N, 6))
    e = cp.Variable((N + 1, e0.size))
    V = cp.multiply(u, np.tile(TWIST_SCALE, (N, 1)))
    cons = [e[0] == e0, u <= 1, u >= -1]
    cost = 0
    for k in range(N):
        cons.append(e[k + 1] == e[k] + DT * (L @ V[k]))
        cost += cp.quad_form(V[k], R)
        if k >= 1:
            cost += cp.quad_form(e[k], Q)
    cost += cp.quad_form(e[N], F)
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    assert prob.status == cp.OPTIMAL
    return u.value


@pytest.mark.parametrize("variant", [0, 1])
def test_frozen_qp_matches_cvxpy(variant):
    rng = np.random.default_rng(variant)
    N = 10
    Q = np.diag(rng.uniform(0.5, 2.0, 8))
    F = np.diag(rng.uniform(2.0, 5.0, 8))
    A = rng.normal(size=(6, 6))
    R = 1e-3 * (A @ A.T / 6 + np.eye(6))
    obs = default_scene(variant).obs()
    ctrl = MPCController(TWIST_SCALE, DT, horizon=N, Q=Q, R=R, F=F)
    sol = ctrl.plan(unpack_observation(obs))
    ref = _cvxpy_frozen_plan(obs, N, Q, R, F)
    assert sol.found
    assert np.any(np.isclose(np.abs(ref), 1.0, atol=1e-6)), "the box should be active in this test"
    np.testing.assert_allclose(sol.plan, ref, atol=1e-6)
    np.testing.assert_allclose(ctrl.act(obs), ref[0].astype(np.float32), atol=1e-6)


def test_frozen_qp_matches_cvxpy_with_three_features():
    """n is read from the observation: 3 features give a 6-row error, and the same optimum as cvxpy."""
    N = 8
    obs = scene_with_points(POINTS_3).obs()
    assert obs["features"].shape == (6,)
    ctrl = MPCController(TWIST_SCALE, DT, horizon=N, Q=2.0, R=1e-3)
    sol = ctrl.plan(unpack_observation(obs))
    ref = _cvxpy_frozen_plan(obs, N, 2.0 * np.eye(6), 1e-3 * np.eye(6), 2.0 * np.eye(6))
    assert sol.found and sol.predicted_features.shape == (N + 1, 6)
    np.testing.assert_allclose(sol.plan, ref, atol=1e-6)


@pytest.mark.parametrize("points", [POINTS_3, POINTS_5], ids=["3pts", "5pts"])
@pytest.mark.parametrize("kwargs", [VARIANTS[1], VARIANTS[3]], ids=["relinearize", "relinearize-cbf"])
def test_mpc_converges_with_any_number_of_features(points, kwargs):
    ctrl = MPCController(TWIST_SCALE, DT, **kwargs)
    assert run_closed_loop(ctrl, scene_with_points(points), 300) is not None
    assert ctrl.n_fallbacks == 0


def test_weight_matrix_of_another_size_raises_naming_it():
    """A (8, 8) Q fixes n = 4: a 3-feature observation is a set-up error, raised, not a fallback."""
    ctrl = MPCController(TWIST_SCALE, DT, Q=np.eye(8))
    ctrl.act(default_scene().obs())
    with pytest.raises(ValueError, match="Q has size 8 but the observation has 3 features"):
        ctrl.act(scene_with_points(POINTS_3).obs())
    with pytest.raises(ValueError, match="F"):
        MPCController(TWIST_SCALE, DT, F=np.ones(7))  # odd: not two coordinates per feature


def test_occlusion_qp_is_optimal_against_cvxpy():
    """The slack QP solved by proxsuite is feasible, no worse than clarabel's optimum, and close to it.

    ``H`` has eigenvalues from 1.5e-4 to 1, so 1e-9 in objective allows ~1e-5 in ``z``.
    """
    cp = pytest.importorskip("cvxpy")
    scene = default_scene()
    scene.obstacle_center = scene.features().reshape(4, 2)[0] + np.array([0.03, 0.0])
    scene.obstacle_radius = 0.025
    ctrl = MPCController(TWIST_SCALE, DT, occlusion_constraints=True)
    d = unpack_observation(scene.obs())
    qp = ctrl.build_qp(d)
    z, status, _ = ctrl.solve_qp(qp)
    assert status == "PROXQP_SOLVED"
    x = cp.Variable(qp.H.shape[0])
    prob = cp.Problem(
        cp.Minimize(0.5 * cp.quad_form(x, cp.psd_wrap(qp.H)) + qp.g @ x),
        [qp.C @ x >= qp.l, x >= qp.lb, x[: qp.n_inputs] <= 1.0],
    )
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert prob.status == cp.OPTIMAL
    def obj(v):
        return 0.5 * v @ qp.H @ v + qp.g @ v

    assert np.min(qp.C @ z - qp.l) > -1e-9
    assert np.all(z >= qp.lb - 1e-9) and np.all(z[: qp.n_inputs] <= 1 + 1e-9)
    assert obj(z) <= obj(x.value) + 1e-9
    np.testing.assert_allclose(z[: qp.n_inputs], x.value[: qp.n_inputs], atol=1e-5)
    # The certificate binds somewhere: without it the plan is different.
    free = MPCController(TWIST_SCALE, DT).plan(d).plan
    assert np.max(np.abs(free - z[: qp.n_inputs].reshape(-1, 6))) > 1e-3


# obstacle (centre, depth, normalized radius R/Z_o): an ordinary one; one whose cone radius is
# finite but above CONE_RADIUS_CAP (view cone near the horizon); one containing the camera
_OBSTACLES = {
    "ordinary": (np.array([0.05, -0.02]), 0.6, 0.04),
    "cone-past-cap": (np.array([3.0, 0.0]), 0.05, 0.8),
    "camera-inside": (np.array([0.0, 0.1]), 0.03, 1.3),
}


@pytest.mark.parametrize("radius_model", ["disc", "cone"])
@pytest.mark.parametrize("obstacle", list(_OBSTACLES))
def test_first_occlusion_row_is_the_shields_cbc_row(radius_model, obstacle):
    """At k = 0 the MPC-CBF row is the shield's CBC row, capped cone radius included (no inf/nan)."""
    safety = pytest.importorskip("safety.barriers")
    scene = default_scene()
    center, depth, rn = _OBSTACLES[obstacle]
    scene.obstacle_center, scene.obstacle_depth, scene.obstacle_radius = center, depth, rn
    d = unpack_observation(scene.obs())
    gamma = 1.7
    ctrl = MPCController(TWIST_SCALE, DT, occlusion_constraints=True, cbf_gamma=gamma, radius_model=radius_model)
    qp = ctrl.build_qp(d)
    for a in (qp.H, qp.g, qp.C, qp.l):
        assert np.all(np.isfinite(a))
    state = safety.ImageState(
        features=d["features"].reshape(4, 2), depths=d["feature_depths"], obstacle_center=d["obstacle_center"],
        obstacle_depth=float(d["obstacle_depth"][0]),
        obstacle_radius=float(d["obstacle_radius"][0] * d["obstacle_depth"][0]),
    )
    G, g = safety.cbc_rows(state, gamma, radius_model)
    # rows with a norm above 1 are normalised by the MPC (same half-space)
    scale = 1.0 / np.maximum(np.linalg.norm(np.hstack([G * TWIST_SCALE, np.zeros((4, 6 * (ctrl.horizon - 1)))]),
                                            axis=1), 1.0)
    np.testing.assert_allclose(qp.C[:4, :6], (G * TWIST_SCALE) * scale[:, None], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(qp.l[:4], g * scale, rtol=1e-9, atol=1e-12)
    if radius_model == "cone" and obstacle != "ordinary":
        assert np.all(qp.l[:4] > 0.0)  # capped radius: every certificate violated, the state reads unsafe


def test_occlusion_rows_are_the_gradient_of_the_predicted_barrier():
    """For the frozen model, row (k, i) on u(j < k) is gamma * dh_i(k)/du(j): check by central differences."""
    rng = np.random.default_rng(5)
    scene = default_scene()
    scene.obstacle_center = np.array([0.05, -0.02])
    scene.obstacle_radius = 0.04
    d = unpack_observation(scene.obs())
    gamma, N = 2.0, 6
    ctrl = MPCController(TWIST_SCALE, DT, horizon=N, occlusion_constraints=True, cbf_gamma=gamma)
    plan = rng.uniform(-1, 1, (N, 6))
    qp = ctrl.build_qp(d, plan)

    def h_of(p):
        nom = ctrl.nominal(d, p)
        ds = nom.s - nom.so[:, 0, None, :]  # the one obstacle slot
        return np.einsum("kia,kia->ki", ds, ds) - nom.rn[:, 0, None] ** 2

    eps = 1e-6
    k, i, j = 4, 2, 1
    for c in range(6):
        dp = np.zeros((N, 6))
        dp[j, c] = eps
        fd = (h_of(plan + dp)[k, i] - h_of(plan - dp)[k, i]) / (2 * eps)
        np.testing.assert_allclose(qp.C[k * 4 + i, j * 6 + c] / gamma, fd, rtol=1e-5, atol=1e-10)
    # And the row's constant reproduces h at the nominal: l = -gamma (h - grad . u_nom).
    row = qp.C[k * 4 + i, : 6 * N].copy()
    row[k * 6 : (k + 1) * 6] = 0.0
    np.testing.assert_allclose(-qp.l[k * 4 + i] / gamma, h_of(plan)[k, i] - row @ plan.reshape(-1) / gamma, rtol=1e-9)


@pytest.mark.parametrize("kwargs", VARIANTS, ids=lambda k: "-".join(str(v) for v in k.values()))
@pytest.mark.parametrize("variant", [0, 1])
def test_mpc_converges_at_least_as_fast_as_ibvs(kwargs, variant):
    mpc = MPCController(TWIST_SCALE, DT, **kwargs)
    mpc_steps = run_closed_loop(mpc, default_scene(variant), 300)
    assert mpc_steps is not None
    assert mpc.n_fallbacks == 0
    for gain in (1.0, 4.0):
        ibvs_steps = run_closed_loop(IBVSController(TWIST_SCALE, gain=gain), default_scene(variant), 300)
        assert ibvs_steps is not None and mpc_steps <= ibvs_steps, (mpc_steps, gain, ibvs_steps)


def _crossing_obstacle_scene():
    """A static sphere that the unconstrained MPC's feature 0 passes behind at step 6."""
    planner = MPCController(TWIST_SCALE, DT)
    scene = default_scene()
    poses = []
    for _ in range(8):
        poses.append(scene.T_wc.copy())
        scene.step(planner.act(scene.obs()) * TWIST_SCALE, DT)
    mid = poses[6]
    T_cw = np.linalg.inv(mid)
    Pc = T_cw[:3, :3] @ scene.points_w[0] + T_cw[:3, 3]
    Cw = mid[:3, :3] @ (0.25 * Pc / np.linalg.norm(Pc)) + mid[:3, 3]
    fresh = default_scene()
    fresh.place_obstacle(Cw, 0.01)
    return fresh


@pytest.mark.parametrize("linearization", ["frozen", "relinearize"])
def test_occlusion_constraints_keep_features_clear(linearization):
    h_min = {}
    for occ in (False, True):
        scene = _crossing_obstacle_scene()
        assert scene.barriers().min() > 0
        ctrl = MPCController(TWIST_SCALE, DT, linearization=linearization, occlusion_constraints=occ)
        hs = []
        for _ in range(120):
            scene.step(ctrl.act(scene.obs()) * TWIST_SCALE, DT)
            hs.append(scene.barriers().min())
        h_min[occ] = min(hs)
        assert scene.error() < 1e-3, "the goal is reachable without occlusion; both should converge"
        assert ctrl.n_fallbacks == 0
    assert h_min[False] < 0, "scene must provoke occlusion without the constraints"
    assert h_min[True] > 0


def test_solver_failure_plays_shifted_previous_plan_then_zero():
    scene = default_scene()
    ctrl = MPCController(TWIST_SCALE, DT, horizon=3)
    ctrl.act(scene.obs())
    plan = ctrl.last_solution.plan.copy()
    ctrl._workspace = ProxQPWorkspace(1e-12, 1, "none")  # one iteration, cold: cannot converge
    ctrl.max_iter, ctrl.warm_start = 1, "none"
    a1 = ctrl.act(scene.obs())
    assert ctrl.fallback_counts["qp_failed"] == 1 and ctrl.last_fallback == "qp_failed"
    np.testing.assert_allclose(a1, plan[1].astype(np.float32))
    a2 = ctrl.act(scene.obs())
    np.testing.assert_allclose(a2, plan[2].astype(np.float32))
    a3 = ctrl.act(scene.obs())  # plan used up (N - 1 = 2 fallbacks): hold still
    assert np.all(a3 == 0) and ctrl.fallback_counts["qp_failed"] == 3


@pytest.mark.parametrize("error", [ValueError("bug"), RuntimeError("bug"), ZeroDivisionError("bug"),
                                   TypeError("bug"), IndexError("bug")], ids=lambda e: type(e).__name__)
def test_a_bug_inside_the_law_raises_instead_of_a_silent_zero_twist(monkeypatch, error):
    def broken(*args, **kwargs):
        raise error

    monkeypatch.setattr(agents.mpc, "interaction_matrix_stack", broken)
    ctrl = MPCController(TWIST_SCALE, DT)
    with pytest.raises(type(error), match="bug"):
        ctrl.act(default_scene().obs())
    assert ctrl.n_fallbacks == 0


def test_linalg_error_is_a_counted_fallback(monkeypatch):
    obs = default_scene().obs()
    ctrl = MPCController(TWIST_SCALE, DT)
    ctrl.act(obs)
    nxt = ctrl.last_solution.plan[1]

    def singular(*args, **kwargs):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(agents.mpc, "interaction_matrix_stack", singular)
    a = ctrl.act(obs)
    np.testing.assert_allclose(a, nxt.astype(np.float32))  # the documented fallback: the previous plan
    assert ctrl.fallback_counts == {"linalg_error": 1} and ctrl.last_fallback == "linalg_error"
    assert "SVD did not converge" in ctrl.last_error


def test_zero_fallback_and_bad_observation():
    obs = default_scene().obs()
    ctrl = MPCController(TWIST_SCALE, DT, fallback="zero")
    ctrl.act(obs)
    bad = dict(obs, features=np.full(8, np.nan, np.float32))
    a = ctrl.act(bad)
    assert np.all(a == 0) and ctrl.fallback_counts["bad_observation"] == 1
    # With the default fallback a bad observation plays the previous plan instead.
    ctrl2 = MPCController(TWIST_SCALE, DT)
    ctrl2.act(obs)
    nxt = ctrl2.last_solution.plan[1]
    np.testing.assert_allclose(ctrl2.act(bad), nxt.astype(np.float32))


def test_warm_start_reduces_iterations():
    scene = default_scene()
    iters = {}
    for mode in ("none", "previous"):
        ctrl = MPCController(TWIST_SCALE, DT, warm_start=mode, occlusion_constraints=True)
        scene = default_scene()
        scene.obstacle_center = np.array([0.0, 0.0])
        scene.obstacle_radius = 0.02
        its = []
        for _ in range(15):
            scene.step(ctrl.act(scene.obs()) * TWIST_SCALE, DT)
            its.append(ctrl.last_solution.qp_iterations)
        iters[mode] = np.mean(its[1:])
    assert iters["previous"] < iters["none"]


@pytest.mark.parametrize(
    "kwargs,name",
    [
        (dict(dt=0.0), "dt"),
        (dict(horizon=0), "horizon"),
        (dict(horizon=2.5), "horizon"),
        (dict(Q=-np.eye(8)), "Q"),
        (dict(R=np.ones((3, 3))), "R"),
        (dict(F=np.full(8, np.nan)), "F"),
        (dict(linearization="exact"), "linearization"),
        (dict(radius_model="ellipse"), "radius_model"),
        (dict(cbf_gamma=0.0), "cbf_gamma"),
        (dict(fallback="panic"), "fallback"),
        (dict(warm_start="hot"), "warm_start"),
        (dict(sqp_iterations=0), "sqp_iterations"),
    ],
)
def test_constructor_rejects_bad_arguments(kwargs, name):
    args = dict(twist_scale=TWIST_SCALE, dt=DT)
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        MPCController(**args)


def test_from_env_reads_dt_and_twist_scale():
    ctrl = MPCController.from_env(FakeIBVSEnv(), horizon=5)
    assert ctrl.dt == DT and ctrl.horizon == 5
    np.testing.assert_array_equal(ctrl.twist_scale, TWIST_SCALE)


def test_cone_radius_model_is_more_cautious():
    scene = default_scene()
    scene.obstacle_center = np.array([0.15, 0.1])
    scene.obstacle_radius = 0.05
    d = unpack_observation(scene.obs())
    qd = MPCController(TWIST_SCALE, DT, occlusion_constraints=True, radius_model="disc").build_qp(d)
    qc = MPCController(TWIST_SCALE, DT, occlusion_constraints=True, radius_model="cone").build_qp(d)
    # l = -gamma h: a larger radius means a smaller h, a larger lower bound.
    assert np.all(qc.l[:4] > qd.l[:4])


def _weak_direction_decay(R: float, steps: int = 50) -> float:
    """``|e(steps)| / |e(0)|`` of the MPC (default weights but ``R``) in a linear model of v0's goal.

    The scene is ``e(k+1) = e(k) + dt L(s*, Z*) V(k)`` at the env's desired features and depths
    (no obstacle), started 10 px along the left singular vector of ``L`` (an image-space
    direction) with the smallest singular value: the weak direction along which the shield's image metric leaves the
    residual error after a dodge (docs/RESULTS.md, "The MPC's slow mode").
    """
    import gymnasium as gym

    import occlusion_ibvs_env  # noqa: F401

    env = gym.make("OcclusionIBVS-v0").unwrapped
    obs, _ = env.reset(seed=0)
    ctx = env.safety_context()
    s_star, Z = obs["desired_features"].astype(float), env.desired_depths.copy()
    f = env.camera.focal_px
    env.close()
    L = interaction_matrix_stack(s_star.reshape(-1, 2), Z)
    U, sv, _ = np.linalg.svd(L)
    e = U[:, np.argmin(sv)] * (10.0 / f)  # (a unit column of U)
    e0 = np.linalg.norm(e)
    mpc = MPCController(twist_scale=ctx["twist_scale"], dt=ctx["dt"], R=R)
    mpc.reset()
    for _ in range(steps):
        o = dict(obs)
        o.update(features=(s_star + e).astype(np.float32), feature_depths=Z.astype(np.float32),
                 obstacle_radius=np.zeros_like(obs["obstacle_radius"]))
        u = mpc.act(o)
        e = e + ctx["dt"] * L @ (u * ctx["twist_scale"])
    return float(np.linalg.norm(e) / e0)


def test_default_weights_return_along_the_weak_direction_within_the_hold_window():
    """The default ``R`` halves a 10 px error along v0's weakest image direction within the
    50-step hold window (``R = 1e-3``, the default before 2026-12-22, did not: its slow mode
    halves every ~86 steps, and the MPC behind the image metric held 44/50 on v0)."""
    import inspect

    default_R = inspect.signature(MPCController).parameters["R"].default
    assert _weak_direction_decay(default_R) < 0.5
    assert _weak_direction_decay(1e-3) > 0.6  # the model resolves the difference
