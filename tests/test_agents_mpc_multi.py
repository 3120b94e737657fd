"""MPCController and MPC-CBF with n features and M obstacle slots (issue 12).

* the 4-feature, 1-obstacle case equals the code before the generalisation: every QP array
  to 1e-12 relative and the plans to 1e-5, recorded by ``tests/data/make_mpc_4x1_reference.py``
  from main d2daa2b (to 1e-12, not to the bit: the last bits depend on the CPU's SIMD
  extensions; see that file);
* with M obstacles, the rows at k = 0 are the shield's stacked CBC rows (obstacle-major),
  every row along the horizon is the gradient of the predicted barrier of its pair
  (central differences), absent slots get rows that cannot bind, and slot order does not
  matter;
* closed loops with 9 features and 3 static spheres keep every pair clear where the
  unconstrained MPC does not.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents import MPCController
from agents.base import unpack_observation

try:
    from test_agents_scene import DT, TWIST_SCALE
    from data.make_mpc_4x1_reference import CASES, QP_FIELDS, QP_RTOL, RECORDED_DEFAULTS, STEPS, qp_arrays
except ImportError:  # tests/ imported as a package
    from tests.test_agents_scene import DT, TWIST_SCALE
    from tests.data.make_mpc_4x1_reference import CASES, QP_FIELDS, QP_RTOL, RECORDED_DEFAULTS, STEPS, qp_arrays

from pathlib import Path

REFERENCE = Path(__file__).resolve().parent / "data" / "mpc_4x1_reference.npz"


@pytest.mark.parametrize("variant", [0, 1], ids=["obstacle-in-front", "obstacle-behind"])
@pytest.mark.parametrize("case", list(CASES))
def test_four_features_one_obstacle_equals_main(case, variant):
    """Every QP array built from the recorded (observation, nominal plan) of each step is the
    recorded one to 1e-12 relative (of the array's largest entry), with the same shape; the
    solved plan, from a cold solver, matches to 1e-5 (the recorded one was warm-started, and
    the solver is not bitwise reproducible: see tests/data/make_mpc_4x1_reference.py)."""
    ref = np.load(REFERENCE)
    pre = f"{case}/{variant}/"
    keys = [k[len(pre) + 4:] for k in ref.files if k.startswith(pre + "obs/")]
    assert len(keys) == 6
    for k in range(STEPS):
        obs = {key: ref[pre + "obs/" + key][k] for key in keys}
        nominal = ref[pre + "nominal"][k]
        nominal = None if np.isnan(nominal).all() else nominal
        ctrl = MPCController(TWIST_SCALE, DT, **RECORDED_DEFAULTS, **CASES[case])
        for f, got in zip(QP_FIELDS, qp_arrays(ctrl, obs, nominal), strict=True):
            assert_same_array(got, ref[f"{pre}qp/{f}/{k}"], f"step {k}: QP array {f}")
        if nominal is not None:
            # a shifted plan repeats its last input, so this previous plan shifts back to it
            ctrl._plan = np.vstack([nominal[:1], nominal[:-1]])
            np.testing.assert_array_equal(ctrl.shifted_plan(), nominal)
        sol = ctrl.plan(unpack_observation(obs))
        assert sol.found
        np.testing.assert_allclose(sol.plan, ref[pre + "plans"][k], atol=1e-5, rtol=0)


def assert_same_array(got, want, what):
    """``got`` equals ``want`` in shape, in where it is infinite (the QP's open bounds), and
    elsewhere to ``QP_RTOL`` times the largest finite magnitude of ``want``."""
    got, want = np.asarray(got, float), np.asarray(want, float)
    assert got.shape == want.shape, f"{what}: shape {got.shape} != recorded {want.shape}"
    fin = np.isfinite(want)
    np.testing.assert_array_equal(got[~fin], want[~fin], err_msg=what)
    scale = float(np.abs(want[fin]).max()) if fin.any() else 0.0
    np.testing.assert_allclose(got[fin], want[fin], rtol=0, atol=QP_RTOL * max(scale, 1e-300), err_msg=what)


def test_assert_same_array_sees_a_relative_1e_10_change():
    a = np.array([0.0, 1.0, -2.5, np.inf, 3.0])
    assert_same_array(a * (1 + 1e-14), a, "ulps")
    b = a.copy()
    b[2] *= 1 + 1e-10
    with pytest.raises(AssertionError):
        assert_same_array(b, a, "changed")
    with pytest.raises(AssertionError):
        assert_same_array(a[:4], a, "shape")


# ----------------------------------------------------------------------------- n features, M obstacles
try:
    from test_agents_scene import POINTS_9, MultiObstacleScene, camera_pose, scene_with_points
except ImportError:  # tests/ imported as a package
    from tests.test_agents_scene import POINTS_9, MultiObstacleScene, camera_pose, scene_with_points

GOAL = camera_pose([0.0, 0.0, -0.5], [0.0, 0.0, 0.0])


def crossing_spheres_scene(picks=((4, 2), (6, 6), (8, 0)), frac=0.25, radius=0.01) -> MultiObstacleScene:
    """9 features and one static sphere per ``(step, feature)`` of ``picks``: the sphere sits on
    that feature's line of sight (``frac`` of the way) at that step of the *unconstrained* MPC's
    closed loop, so the unconstrained loop passes behind all three; the start and the goal are clear."""
    ref = scene_with_points(POINTS_9)
    planner = MPCController(TWIST_SCALE, DT)
    poses = []
    for _ in range(max(p[0] for p in picks) + 1):
        poses.append(ref.T_wc.copy())
        ref.step(planner.act(ref.obs()) * TWIST_SCALE, DT)
    centers = []
    for step, i in picks:
        T = poses[step]
        T_cw = np.linalg.inv(T)
        P = T_cw[:3, :3] @ ref.points_w[i] + T_cw[:3, 3]
        centers.append(T[:3, :3] @ (frac * P / np.linalg.norm(P)) + T[:3, 3])
    start = scene_with_points(POINTS_9).T_wc
    return MultiObstacleScene(start, GOAL, POINTS_9, centers, [radius] * len(picks))


def three_sphere_obs(rng=None) -> dict:
    """One 9-feature observation with three spheres in front, each near a different feature."""
    scene = scene_with_points(POINTS_9)
    P = scene.points_cam()
    centers = []
    for i, off in zip((0, 4, 8), ([0.004, 0.0, 0.0], [-0.003, 0.002, 0.0], [0.0, -0.004, 0.0]), strict=True):
        centers.append(0.35 * P[i] + np.asarray(off))
    T = scene.T_wc
    world = [T[:3, :3] @ c + T[:3, 3] for c in centers]
    return MultiObstacleScene(T, GOAL, POINTS_9, world, [0.008, 0.01, 0.012]).obs()


def shield_rows(d: dict, gamma: float, radius_model: str):
    """The shield's CBC rows for every present obstacle, stacked obstacle-major (one ImageState
    per obstacle: independent of how the shield stacks them itself)."""
    from safety import ImageState, cbc_rows

    n, M = d["features"].size // 2, d["obstacle_depth"].size
    Gs, gs = [], []
    for o in range(M):
        Zo, rn = float(d["obstacle_depth"][o]), float(d["obstacle_radius"][o])
        state = ImageState(features=d["features"].reshape(n, 2), depths=d["feature_depths"],
                           obstacle_center=d["obstacle_center"].reshape(M, 2)[o], obstacle_depth=Zo,
                           obstacle_radius=rn * Zo)
        G, g = cbc_rows(state, gamma, radius_model)
        Gs.append(G)
        gs.append(g)
    return np.vstack(Gs), np.concatenate(gs)


@pytest.mark.parametrize("radius_model", ["disc", "cone"])
def test_first_rows_are_the_shields_stacked_cbc_rows(radius_model):
    d = unpack_observation(three_sphere_obs())
    assert d["features"].size == 18 and d["obstacle_depth"].size == 3
    gamma = 1.3
    ctrl = MPCController(TWIST_SCALE, DT, occlusion_constraints=True, cbf_gamma=gamma, radius_model=radius_model)
    qp = ctrl.build_qp(d)
    N, rows = ctrl.horizon, 27
    assert qp.C.shape == (N * rows, 6 * N + N * rows) and qp.n_inputs == 6 * N
    G, g = shield_rows(d, gamma, radius_model)
    assert np.min(g) > -1.0  # some certificate is near binding: the obstacles matter here
    scale = 1.0 / np.maximum(np.linalg.norm(G * TWIST_SCALE, axis=1), 1.0)
    np.testing.assert_allclose(qp.C[:rows, :6], (G * TWIST_SCALE) * scale[:, None], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(qp.l[:rows], g * scale, rtol=1e-9, atol=1e-12)
    assert np.all(qp.C[:rows, 6 : 6 * N] == 0.0)  # k = 0 depends on u(0) only
    # the shield's own multi-obstacle state stacks them the same way (obstacle-major)
    from safety import ImageState, cbc_rows

    state = ImageState(features=d["features"].reshape(9, 2), depths=d["feature_depths"],
                       obstacle_center=d["obstacle_center"].reshape(3, 2), obstacle_depth=d["obstacle_depth"],
                       obstacle_radius=d["obstacle_radius"] * d["obstacle_depth"])
    G_multi, g_multi = cbc_rows(state, gamma, radius_model)
    np.testing.assert_allclose(G_multi, G, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(g_multi, g, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("linearization", ["frozen", "relinearize"])
def test_every_pair_row_is_the_gradient_of_its_predicted_barrier(linearization):
    """Row (k, o, i) on u(j < k) is gamma dh_{o,i}(k)/du(j) (frozen model), and its constant
    reproduces h at the nominal, ``l = -gamma (h - grad . u_nom)``: checked for every pair by
    central differences. For the relinearized model ``G(k)`` is held at the nominal, so only
    the constant is checked (with the row's own gradient)."""
    rng = np.random.default_rng(7)
    d = unpack_observation(three_sphere_obs())
    gamma, N, n, M = 2.0, 5, 9, 3
    ctrl = MPCController(TWIST_SCALE, DT, horizon=N, occlusion_constraints=True, cbf_gamma=gamma,
                         linearization=linearization)
    plan = rng.uniform(-1, 1, (N, 6))
    qp = ctrl.build_qp(d, plan)
    assert np.all(np.linalg.norm(qp.C[:, : 6 * N], axis=1) <= 1.0)  # no row was normalised here

    def h_of(p):
        nom = ctrl.nominal(d, p)
        ds = nom.s[:, None] - nom.so[:, :, None, :]  # (N+1, M, n, 2)
        return (np.einsum("koia,koia->koi", ds, ds) - nom.rn[:, :, None] ** 2).reshape(N + 1, M * n)

    h0 = h_of(plan)
    k, eps = 3, 1e-6
    fd = np.zeros((M * n, N * 6))  # dh(k)/du for every pair
    if linearization == "frozen":
        for c in range(N * 6):
            dp = np.zeros(N * 6)
            dp[c] = eps
            fd[:, c] = (h_of(plan + dp.reshape(N, 6))[k] - h_of(plan - dp.reshape(N, 6))[k]) / (2 * eps)
    for p in range(M * n):
        r = k * M * n + p
        row = qp.C[r, : 6 * N].copy()
        row[k * 6 :] = 0.0  # u(j < k) only: the earlier inputs
        if linearization == "frozen":
            np.testing.assert_allclose(row[: k * 6] / gamma, fd[p, : k * 6], rtol=1e-5, atol=1e-10)
            assert np.all(fd[p, (k) * 6 :] == 0.0)  # u(j >= k) cannot move h(k)
        np.testing.assert_allclose(-qp.l[r] / gamma, h0[k, p] - row @ plan.reshape(-1) / gamma, rtol=1e-9,
                                   atol=1e-13)


def _obs_with_slots(obs: dict, order) -> dict:
    """``obs`` with its obstacle slots reordered/picked by ``order``; ``None`` inserts an absent
    slot as the env writes it (centre (10, 10), depth 0, radius 0)."""
    c = obs["obstacle_center"].reshape(-1, 2)
    cs, zs, rs = [], [], []
    for o in order:
        cs.append(np.array([10.0, 10.0], np.float32) if o is None else c[o])
        zs.append(np.float32(0.0) if o is None else obs["obstacle_depth"][o])
        rs.append(np.float32(0.0) if o is None else obs["obstacle_radius"][o])
    return dict(obs, obstacle_center=np.concatenate(cs), obstacle_depth=np.array(zs, np.float32),
                obstacle_radius=np.array(rs, np.float32))


def _rows(qp, N, M, n):
    """``C`` (input part) and ``l`` of the occlusion rows as (k, o, i, ...) arrays."""
    return qp.C[:, : qp.n_inputs].reshape(N, M, n, -1), qp.l.reshape(N, M, n)


@pytest.mark.parametrize("linearization", ["frozen", "relinearize"])
def test_absent_slots_cannot_bind_and_slot_order_does_not_matter(linearization):
    """An absent slot (depth 0, radius 0) gets zero rows at -1e20; behind the camera likewise.
    The present slots' rows equal those of the observation without the absent slot, a
    permutation of the slots permutes the rows, and the plan is the same."""
    obs = three_sphere_obs()
    n, N = 9, 10
    kw = dict(occlusion_constraints=True, linearization=linearization)
    d3 = unpack_observation(obs)
    nominal = np.random.default_rng(3).uniform(-0.5, 0.5, (N, 6))
    full = MPCController(TWIST_SCALE, DT, **kw).build_qp(d3, nominal)
    C3, l3 = _rows(full, N, 3, n)
    padded = unpack_observation(_obs_with_slots(obs, [2, None, 0, None]))
    qp = MPCController(TWIST_SCALE, DT, **kw).build_qp(padded, nominal)
    C, lo = _rows(qp, N, 4, n)
    for slot, o in ((0, 2), (2, 0)):
        np.testing.assert_array_equal(C[:, slot], C3[:, o])
        np.testing.assert_array_equal(lo[:, slot], l3[:, o])
    for slot in (1, 3):
        assert np.all(C[:, slot] == 0.0) and np.all(lo[:, slot] <= -1e19)
    behind = dict(_obs_with_slots(obs, [0, 1, 2]))
    behind["obstacle_depth"] = behind["obstacle_depth"].copy()
    behind["obstacle_depth"][1] = -0.3  # behind the camera, radius still positive
    Cb, lb = _rows(MPCController(TWIST_SCALE, DT, **kw).build_qp(unpack_observation(behind), nominal), N, 3, n)
    assert np.all(Cb[:, 1] == 0.0) and np.all(lb[:, 1] <= -1e19)
    np.testing.assert_array_equal(Cb[:, [0, 2]], C3[:, [0, 2]])
    plan3 = MPCController(TWIST_SCALE, DT, **kw).plan(d3).plan
    plan_perm = MPCController(TWIST_SCALE, DT, **kw).plan(unpack_observation(_obs_with_slots(obs, [1, 2, 0]))).plan
    np.testing.assert_allclose(plan_perm, plan3, atol=1e-5)


def test_no_present_obstacle_gives_the_unconstrained_plan():
    obs = _obs_with_slots(three_sphere_obs(), [None, None, None])
    d = unpack_observation(obs)
    cbf = MPCController(TWIST_SCALE, DT, occlusion_constraints=True).plan(d)
    free = MPCController(TWIST_SCALE, DT).plan(d)
    assert cbf.found and cbf.max_slack == 0.0
    np.testing.assert_allclose(cbf.plan, free.plan, atol=1e-5)


@pytest.mark.parametrize("linearization", ["frozen", "relinearize"])
def test_mpc_cbf_keeps_nine_features_clear_of_three_spheres(linearization):
    """The unconstrained MPC passes behind all three spheres (3-D line of sight); MPC-CBF keeps
    every (sphere, feature) barrier positive, never occludes, and still converges (horizon 6
    to keep the test short: 162 occlusion rows per QP)."""
    results = {}
    for occ in (False, True):
        scene = crossing_spheres_scene()
        assert np.min(scene.pair_barriers()) > 0 and not scene.occluded_pairs().any()
        ctrl = MPCController(TWIST_SCALE, DT, horizon=6, linearization=linearization, occlusion_constraints=occ)
        h_min, occluded = np.full(3, np.inf), np.zeros(3, bool)
        for _ in range(100):
            scene.step(ctrl.act(scene.obs()) * TWIST_SCALE, DT)
            h_min = np.minimum(h_min, scene.pair_barriers().min(axis=1))
            occluded |= scene.occluded_pairs().any(axis=0)
        assert ctrl.n_fallbacks == 0
        results[occ] = (h_min, occluded, scene.error())
    assert np.all(results[False][0] < 0) and results[False][1].all(), results[False]
    assert np.all(results[True][0] > 0) and not results[True][1].any(), results[True]
    assert results[False][2] < 1e-3 and results[True][2] < 1e-3
