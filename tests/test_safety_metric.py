"""The shield's image metric (``metric="image"``, :mod:`safety.metric`): its weight matrix
against an independent finite-difference definition, its answers against clarabel with
that independent matrix, and the unchanged certified set."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401  (registers the scenes)
from safety import FILTER_MODES, ImageState, PrCBCSafetyWrapper, SafetyFilter
from safety.exceptions import ConfigError, InputError
from safety.metric import DEFAULT_IMAGE_WEIGHT, DEFAULT_METRIC, image_metric
from safety.testing import DEFAULT_NOISE_STD, kkt_residual, random_state

VMAX = np.array([0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
SOLVED_MODES = [m for m in FILTER_MODES if m != "none"]


def _image_velocities_fd(features, depths, V, h=1e-6):
    """``(2n,)`` image velocity of static points under the camera twist ``V`` (camera
    frame), by central differences of the pinhole projection of the moved 3-D points:
    ``P = (x Z, y Z, Z)``, ``dP/dt = -v - w x P``. (Independent of the interaction matrix.)"""
    out = []
    v, w = np.asarray(V[:3]), np.asarray(V[3:])
    for (x, y), Z in zip(np.asarray(features).reshape(-1, 2), np.asarray(depths).reshape(-1), strict=True):
        P = np.array([x * Z, y * Z, Z])
        Pd = -v - np.cross(w, P)
        plus, minus = P + h * Pd, P - h * Pd
        out += [(plus[0] / plus[2] - minus[0] / minus[2]) / (2 * h),
                (plus[1] / plus[2] - minus[1] / minus[2]) / (2 * h)]
    return np.array(out)


def _reference_W(features, depths, v_max, weight):
    """``W`` from the metric's definition: ``d^T W d = ||d / v_max||^2 + (w / lbar) ||sdot(d)||^2``,
    ``lbar`` the mean over the six unit actions of the squared image speed."""
    S = np.column_stack([_image_velocities_fd(features, depths, np.eye(6)[k]) for k in range(6)])
    lbar = np.mean([np.sum(_image_velocities_fd(features, depths, v_max[k] * np.eye(6)[k]) ** 2) for k in range(6)])
    return np.diag(1.0 / v_max**2) + (weight / lbar) * S.T @ S


def _filter(mode, fov=True, weight=30.0, **kw):
    return SafetyFilter(mode=mode, confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=VMAX, fov=fov,
                        metric="image", image_weight=weight, **kw)


@pytest.mark.parametrize("weight", [0.0, 1.0, 30.0])
def test_image_metric_matches_its_finite_difference_definition(weight):
    rng = np.random.default_rng(1)
    for _ in range(5):
        st = random_state(rng, num_features=int(rng.integers(4, 10)))
        W = image_metric(st.features, st.depths, VMAX, weight)
        W_ref = _reference_W(st.features, st.depths, VMAX, weight)
        np.testing.assert_allclose(W, W_ref, rtol=1e-7, atol=1e-7 * np.abs(W_ref).max())
        assert np.allclose(W, W.T) and np.linalg.eigvalsh(W).min() > 0


def test_compiled_metric_map_equals_the_documented_numpy_one():
    """safety._metric_kernels.metric_map (the shield's per-step path) against
    safety.metric.image_metric + MetricMap (the documented arithmetic), and its refusal of
    bad data."""
    from safety._metric_kernels import metric_map

    rng = np.random.default_rng(4)
    filt = SafetyFilter(metric="image", v_max=VMAX)
    for _ in range(20):
        st = random_state(rng, num_features=int(rng.integers(4, 10)))
        mm = filt.metric_map(st.features, st.depths)
        C, T, yb, ok = metric_map(np.ascontiguousarray(st.features), np.ascontiguousarray(st.depths), VMAX, 30.0)
        assert ok
        for a, b in ((C, mm.C), (T, mm.T), (yb, mm.y_bound)):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * np.abs(b).max())
    F = np.ascontiguousarray(st.features)
    for bad_F, bad_Z in ((np.where(np.arange(F.size).reshape(F.shape) == 0, np.nan, F), st.depths),
                         (F, np.where(np.arange(len(st.depths)) == 1, -0.1, st.depths))):
        assert not metric_map(np.ascontiguousarray(bad_F), np.ascontiguousarray(bad_Z), VMAX, 30.0)[3]
    with pytest.raises(InputError, match="image metric cannot be computed"):
        filt._metric_factor(bad_F, bad_Z)


@pytest.mark.parametrize("weight", [0.0, 30.0])
@pytest.mark.parametrize("fov", [False, True])
@pytest.mark.parametrize("mode", SOLVED_MODES)
def test_image_metric_answer_matches_clarabel_with_the_reference_metric(mode, fov, weight):
    pytest.importorskip("cvxpy")
    from safety.reference import solve_rebuild

    rng = np.random.default_rng(40 + SOLVED_MODES.index(mode) + 7 * fov + int(weight))
    filt = _filter(mode, fov=fov, weight=weight)
    compared = 0
    for _ in range(80):
        st = random_state(rng)
        v_ref = rng.uniform(-1.0, 1.0, 6) * VMAX
        res = filt.project(st, v_ref)
        W = _reference_W(st.features, st.depths, VMAX, weight)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            V, status = solve_rebuild(filt, st, v_ref, W=W)
        if status == "infeasible":
            assert not res.feasible
            continue
        if not res.feasible or status != "optimal":
            continue
        assert res.max_violation <= 1e-7 and np.all(np.abs(res.twist) <= VMAX + 1e-12)
        d, d_ref = res.twist - v_ref, V - v_ref
        scale = 1.0 + d_ref @ W @ d_ref
        assert d @ W @ d <= d_ref @ W @ d_ref + 1e-7 * scale  # never worse than clarabel
        np.testing.assert_allclose(res.twist, V, atol=2e-6 * VMAX.max())
        resid, fmin = kkt_residual(filt, st, v_ref, res.twist, W)
        assert fmin >= -1e-7 and resid <= 1e-6
        compared += res.intervened
    assert compared >= 8, f"only {compared} intervening instances compared"


@pytest.mark.parametrize("mode", SOLVED_MODES)
def test_the_metric_changes_the_answer_not_the_certified_set(mode):
    """Both metrics' answers satisfy the same certificates; each is the better of the two in
    its own metric; infeasibility and the least violation do not depend on the metric."""
    pytest.importorskip("cvxpy")
    from safety.reference import least_violation

    rng = np.random.default_rng(70 + SOLVED_MODES.index(mode))
    differ = infeasible = 0
    excess = []
    for k in range(80):
        box = VMAX if k % 2 else 0.2 * VMAX  # (the small box makes some problems infeasible)
        img = SafetyFilter(mode=mode, confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=box, fov=True,
                           metric="image")
        tw = SafetyFilter(mode=mode, confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=box, fov=True,
                          metric="twist")
        st = random_state(rng)
        v_ref = rng.uniform(-1.0, 1.0, 6) * box
        a, b = img.project(st, v_ref), tw.project(st, v_ref)
        assert a.feasible == b.feasible
        if not a.feasible:
            infeasible += 1
            assert np.all(np.abs(a.twist) <= box + 1e-12)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                t_ref, status = least_violation(tw, st)
            if status == "optimal":  # the least violation of the set, whatever the metric
                # (measured on 36 full-box infeasible states: median excess 3e-8 relative, worst
                # 4.2e-2; the twist metric's worst there 1.6e-4; docs/SHIELD.md)
                assert a.max_violation <= t_ref * (1 + 5e-2) + 1e-8, (a.max_violation, t_ref, a.status)
                excess.append(a.max_violation / t_ref - 1.0)
            continue
        for res in (a, b):  # (the image filter's own certificates, checked at both answers)
            G, g, block = img.constraints(st)
            vals = [G @ res.twist - g] + ([block.values(res.twist)] if block is not None else [])
            assert np.concatenate(vals).min() >= -1e-8
        W = image_metric(st.features, st.depths, VMAX, img.image_weight)
        da, db = a.twist - v_ref, b.twist - v_ref
        assert da @ W @ da <= db @ W @ db * (1 + 1e-7) + 1e-12
        assert da @ da >= db @ db * (1 - 1e-7) - 1e-12
        differ += bool(np.abs(a.twist - b.twist).max() > 1e-6)
    assert differ >= 10 and infeasible >= 1, (differ, infeasible)
    assert excess and np.median(excess) <= 1e-5, excess


def test_a_certified_reference_is_returned_unchanged():
    rng = np.random.default_rng(3)
    filt = _filter("prcbc_robust")
    n = 0
    for _ in range(100):
        st = random_state(rng, near_occlusion=0.0)
        v_ref = rng.uniform(-0.05, 0.05, 6) * VMAX
        G, g, block = filt.constraints(st)
        if not (np.all(G @ v_ref >= g) and block.values(v_ref).min() >= 0):
            continue
        res = filt.project(st, v_ref)
        assert not res.intervened and res.feasible and np.array_equal(res.twist, v_ref)
        n += 1
    assert n > 20


def test_the_image_metric_dodges_by_parallax():
    """The mechanism (docs/RESULTS.md, "The shield's metric"): a sphere at 0.27 m closing on
    one feature of a square target at 0.5 m, the reference still. The twist metric's answer
    moves the whole pattern; the image metric's moves it at most a fifth as much, for the
    same certificate."""
    f = np.array([[-0.16, -0.16], [0.16, -0.16], [0.16, 0.16], [-0.16, 0.16]])
    st = ImageState(features=f, depths=np.full(4, 0.5), obstacle_center=np.array([0.16 - 0.13, 0.16]),
                    obstacle_depth=0.27, obstacle_radius=0.025, obstacle_image_velocity=np.array([0.3, 0.0]),
                    obstacle_radius_rate=0.0)
    kw = dict(mode="prcbc_robust", confidence=0.9, gamma=3.0, noise_std=DEFAULT_NOISE_STD, v_max=VMAX,
              obstacle_drift=True)
    tw = SafetyFilter(**kw, metric="twist").project(st, np.zeros(6))
    img = SafetyFilter(**kw, metric="image").project(st, np.zeros(6))
    assert tw.intervened and img.intervened and tw.feasible and img.feasible
    motion = [np.linalg.norm(_image_velocities_fd(f, np.full(4, 0.5), r.twist)) for r in (tw, img)]
    assert motion[1] <= 0.2 * motion[0], motion


def test_fov_only_projection_with_the_image_metric():
    rng = np.random.default_rng(9)
    img, tw = _filter("prcbc_robust"), SafetyFilter(mode="prcbc_robust", noise_std=DEFAULT_NOISE_STD, v_max=VMAX,
                                                     confidence=0.9, gamma=2.0, fov=True, metric="twist")
    hits = 0
    for _ in range(40):
        st = random_state(rng)
        bounds = st.image_bounds
        f = np.clip(st.features, bounds[0] + 0.01, bounds[1] - 0.01) if np.ndim(bounds) == 1 else st.features
        v_ref = rng.uniform(-1, 1, 6) * VMAX
        a = img.project_fov_only(f, st.depths, bounds, v_ref)
        b = tw.project_fov_only(f, st.depths, bounds, v_ref)
        if not (a.feasible and b.feasible):
            continue
        W = image_metric(f, st.depths, VMAX, img.image_weight)
        da, db = a.twist - v_ref, b.twist - v_ref
        assert da @ W @ da <= db @ W @ db * (1 + 1e-7) + 1e-12
        hits += a.intervened
    assert hits >= 3


@pytest.mark.parametrize("mode", SOLVED_MODES + ["none"])
def test_joint_space_image_metric_matches_clarabel(mode):
    """``||C (J qd - V_ref)||^2 + mu ||qd||^2`` (``C^T C = W / s``) with every certificate on
    ``V = J qd``: against clarabel solving directly in ``qd`` with the independent ``W``."""
    pytest.importorskip("cvxpy")
    from _arm_fixtures import make_arm, random_q, spheres_near_arm

    from safety.reference import solve_joint_rebuild

    rng = np.random.default_rng(90 + len(mode))
    vmax = np.array([0.25, 0.25, 0.25, 0.6, 0.6, 0.6])
    filt = SafetyFilter(mode=mode, confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=vmax, fov=True,
                        space="joint", metric="image")
    solved = 0
    for _ in range(6):
        st = random_state(rng)
        q = random_q(rng)
        arm = make_arm(q, *spheres_near_arm(rng, q, 2, clearance=(0.02, 0.1)))
        W = None if mode == "none" else _reference_W(st.features, st.depths, vmax, filt.image_weight)
        for scale in (1.0, 6.0):
            d = rng.normal(size=6)
            v_ref = scale * vmax * d / np.linalg.norm(d)
            res = filt.project_joint(st, arm, v_ref)
            assert np.allclose(res.twist, arm.J_cam @ res.joint_rates, atol=1e-12)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                qd_ref, status = solve_joint_rebuild(filt, st, arm, v_ref, W=W)
            if qd_ref is None:
                if status == "infeasible":
                    assert not res.feasible
                continue
            assert res.feasible, (res.status, status)
            Cw = np.eye(6) if W is None else np.linalg.cholesky(W * (6.0 / np.trace(W))).T

            def obj(qd):
                r = Cw @ (arm.J_cam @ qd - v_ref)
                return float(r @ r + filt.mu * qd @ qd)

            assert obj(res.joint_rates) <= obj(qd_ref) + 1e-6 * (1 + obj(qd_ref))
            assert np.allclose(res.joint_rates, qd_ref, atol=2e-4 * (1 + np.abs(qd_ref).max()))
            solved += 1
    assert solved >= 4, solved


@pytest.mark.parametrize("fov", [False, True])
@pytest.mark.parametrize("mode", SOLVED_MODES)
def test_batched_image_metric_equals_the_single_projection(mode, fov):
    """project_batch / project_problems with metric="image": one kernel call, each problem
    in its own y = C V, bit-identical to the single project (feasible and infeasible, one
    and three obstacles, field-of-view-only problems, a bad problem flagged)."""
    from safety.batch import FovOnly, project_problems
    from safety.testing import random_multi_state

    rng = np.random.default_rng(11 + SOLVED_MODES.index(mode) + 5 * fov)
    filt = SafetyFilter(mode=mode, confidence=0.9, gamma=3.0, noise_std=DEFAULT_NOISE_STD, v_max=0.2 * VMAX, fov=fov,
                        metric="image")
    states = [random_state(rng) if k % 3 else random_multi_state(rng, num_features=9, num_obstacles=3)
              for k in range(30)]
    V = rng.uniform(-1, 1, (30, 6)) * filt.v_max
    res = filt.project_batch(states, V)
    for j, st in enumerate(states):
        one = filt.project(st, V[j])
        assert np.array_equal(res.twists[j], one.twist), (j, one.status, res.status[j])
        assert (res.feasible[j], res.intervened[j], res.status[j]) == (one.feasible, one.intervened, one.status)
    assert (~res.feasible).sum() >= 3 and res.feasible.sum() >= 3
    if fov:  # field-of-view-only problems and a pass-through, mixed in
        st = states[1]
        problems = [FovOnly(st.features, st.depths, st.image_bounds), None, states[2]]
        out = project_problems(filt, problems, V[:3])
        one = filt.project_fov_only(st.features, st.depths, st.image_bounds, V[0])
        assert np.array_equal(out.twists[0], one.twist) and np.array_equal(out.twists[1], V[1])
        assert np.array_equal(out.twists[2], filt.project(states[2], V[2]).twist)
    bad = states[:3] + [states[0]]
    Vb = V[:4].copy()
    Vb[3, 0] = np.nan
    out = filt.project_batch(bad, Vb)
    assert out.bad_data[3] and not out.bad_data[:3].any()


def test_bad_metric_settings_raise_config_errors():
    with pytest.raises(ConfigError, match="metric"):
        SafetyFilter(metric="euclid")
    for w in (-1.0, float("nan"), float("inf"), "x"):
        with pytest.raises(ConfigError, match="image_weight"):
            SafetyFilter(metric="image", image_weight=w)
    assert "metric='image'" in repr(SafetyFilter(metric="image"))
    assert "metric='twist'" in repr(SafetyFilter(metric="twist"))


def test_the_image_metric_is_the_default():
    """Since 2026-12-22 (docs/RESULTS.md, "The MPC's slow mode, and the image metric as the default")."""
    assert DEFAULT_METRIC == "image"
    assert SafetyFilter().metric == "image" and SafetyFilter().image_weight == DEFAULT_IMAGE_WEIGHT
    assert PrCBCSafetyWrapper(gym.make("OcclusionIBVS-v0")).filter.metric == "image"


def test_wrapper_with_the_image_metric_runs_an_episode():
    env = PrCBCSafetyWrapper(gym.make("OcclusionIBVS-v0"), mode="prcbc_robust", metric="image")
    assert env.filter.metric == "image"
    obs, _ = env.reset(seed=2)
    intervened = 0
    for _ in range(120):
        obs, _, term, trunc, info = env.step(np.array([1.0, -1.0, 0.0, 0.0, 0.0, 0.5]))
        intervened += info["safety"]["intervened"]
        assert not info["occluded"].any()  # the 3-D line of sight of every feature
        assert env.action_space.contains(np.asarray(info["safety"]["twist"] / env.twist_scale, np.float32).clip(-1, 1))
        if term or trunc:
            break
    assert intervened > 0
    env.close()
    with pytest.raises(ConfigError, match="metric"):
        PrCBCSafetyWrapper(gym.make("OcclusionIBVS-v0"), metric="pixels")
