"""IBVSController: convergence on the kinematic scene, gain, saturation, fallbacks, arguments."""

from __future__ import annotations

import numpy as np
import pytest

import agents.ibvs
from agents import AdaptiveGain, IBVSController, saturate_twist
from agents.base import unpack_observation
from ibvs_geometry import interaction_matrix_stack

try:
    from test_agents_scene import (
        DT, POINTS_3, POINTS_5, TWIST_SCALE, FakeIBVSEnv, default_scene, run_closed_loop, scene_with_points,
    )
except ImportError:  # tests/ imported as a package
    from tests.test_agents_scene import (
        DT, POINTS_3, POINTS_5, TWIST_SCALE, FakeIBVSEnv, default_scene, run_closed_loop, scene_with_points,
    )

MAX_STEPS = 200  # 10 s at dt = 0.05; lambda = 1 reaches 1e-3 in about 120 steps


@pytest.mark.parametrize("interaction", ["current", "desired", "mean"])
@pytest.mark.parametrize("variant", [0, 1])
def test_ibvs_converges_noise_free(interaction, variant):
    scene = default_scene(variant)
    ctrl = IBVSController(TWIST_SCALE, gain=1.0, interaction=interaction, desired_depths=scene.desired_depths)
    steps = run_closed_loop(ctrl, scene, MAX_STEPS, tol=1e-3)
    assert steps is not None, f"{interaction}: error {scene.error():.2e} after {MAX_STEPS} steps"
    assert ctrl.n_fallbacks == 0
    # Converged to the goal pose, not merely to a local image minimum.
    np.testing.assert_allclose(scene.depths(), scene.desired_depths, atol=5e-3)


@pytest.mark.parametrize("points", [POINTS_3, POINTS_5], ids=["3pts", "5pts"])
@pytest.mark.parametrize("interaction", ["current", "mean"])
def test_ibvs_converges_with_any_number_of_features(points, interaction):
    """n is read from the observation (3 points: 6 x 6 L, 5 points: 10 x 6 L)."""
    scene = scene_with_points(points)
    ctrl = IBVSController(TWIST_SCALE, gain=1.0, interaction=interaction, desired_depths=scene.desired_depths)
    assert ctrl.interaction_estimate(unpack_observation(scene.obs())).shape == (2 * len(points), 6)
    assert run_closed_loop(ctrl, scene, MAX_STEPS, tol=1e-3) is not None
    assert ctrl.n_fallbacks == 0


def test_desired_depths_of_another_length_raise():
    """Four desired depths with a 5-point observation is a set-up error: raised, not a fallback."""
    ctrl = IBVSController(TWIST_SCALE, interaction="desired", desired_depths=[0.5] * 4)
    with pytest.raises(ValueError, match="desired_depths has 4 depths but the observation has 5 features"):
        ctrl.act(scene_with_points(POINTS_5).obs())


@pytest.mark.parametrize("error", [ValueError("bug"), RuntimeError("bug"), ZeroDivisionError("bug"),
                                   TypeError("bug"), IndexError("bug")], ids=lambda e: type(e).__name__)
def test_a_bug_inside_the_law_raises_instead_of_a_silent_zero_twist(monkeypatch, error):
    def broken(*args, **kwargs):
        raise error

    monkeypatch.setattr(agents.ibvs, "interaction_matrix_stack", broken)
    ctrl = IBVSController(TWIST_SCALE)
    with pytest.raises(type(error), match="bug"):
        ctrl.act(default_scene().obs())
    assert ctrl.n_fallbacks == 0


def test_linalg_error_gives_zero_action_and_counts(monkeypatch):
    def no_svd(*args, **kwargs):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(agents.ibvs.np.linalg, "svd", no_svd)
    ctrl = IBVSController(TWIST_SCALE)
    a = ctrl.act(default_scene().obs())
    assert np.all(a == 0) and ctrl.fallback_counts == {"linalg_error": 1}
    assert "SVD did not converge" in ctrl.last_error


def test_ibvs_first_step_is_minus_lambda_pinv_e():
    scene = default_scene()
    ctrl = IBVSController(TWIST_SCALE * 100, gain=0.7)  # huge limits: no saturation
    obs = scene.obs()
    d = unpack_observation(obs)
    L = interaction_matrix_stack(d["features"].reshape(4, 2), d["feature_depths"])
    V = -0.7 * np.linalg.pinv(L) @ (d["features"] - d["desired_features"])
    np.testing.assert_allclose(ctrl.act(obs) * (TWIST_SCALE * 100), V, rtol=1e-5, atol=1e-7)


def test_interaction_choices_differ_and_mean_is_average():
    scene = default_scene()
    d = unpack_observation(scene.obs())
    Ls = {k: IBVSController(TWIST_SCALE, interaction=k, desired_depths=scene.desired_depths).interaction_estimate(d)
          for k in ("current", "desired", "mean")}
    assert not np.allclose(Ls["current"], Ls["desired"])
    np.testing.assert_allclose(Ls["mean"], 0.5 * (Ls["current"] + Ls["desired"]))
    Lstar = interaction_matrix_stack(scene.desired_features.reshape(4, 2), scene.desired_depths)
    np.testing.assert_allclose(Ls["desired"], Lstar, rtol=1e-6)


def test_saturation_keeps_direction_and_bounds():
    rng = np.random.default_rng(3)
    for _ in range(20):
        V = rng.normal(size=6)
        W = saturate_twist(V, TWIST_SCALE)
        assert np.all(np.abs(W) <= TWIST_SCALE * (1 + 1e-12))
        assert np.isclose(np.max(np.abs(W) / TWIST_SCALE), min(1.0, np.max(np.abs(V) / TWIST_SCALE)))
        np.testing.assert_allclose(np.cross(W[:3], V[:3]), 0.0, atol=1e-12)
        assert W @ V > 0
    # The controller's action keeps the law's direction even when saturated.
    scene = default_scene()
    ctrl = IBVSController(TWIST_SCALE, gain=50.0)
    a = ctrl.act(scene.obs()).astype(float)
    V_unsat = IBVSController(TWIST_SCALE * 1e6, gain=50.0).act(scene.obs()).astype(float) * TWIST_SCALE * 1e6
    assert np.isclose(np.max(np.abs(a)), 1.0, atol=1e-6)
    cos = (a * TWIST_SCALE) @ V_unsat / np.linalg.norm(a * TWIST_SCALE) / np.linalg.norm(V_unsat)
    assert cos > 1 - 1e-6


def test_adaptive_gain_matches_visp_form():
    g = AdaptiveGain(4.0, 0.4, 30.0)
    assert np.isclose(g(0.0), 4.0)
    assert np.isclose(g(1e6), 0.4)
    h = 1e-7
    assert np.isclose((g(h) - g(0.0)) / h, -30.0, rtol=1e-4)
    assert g(0.01) > g(0.1) > g(1.0)


def test_adaptive_gain_converges_faster_near_goal_than_its_far_gain():
    fast = run_closed_loop(IBVSController(TWIST_SCALE, gain=AdaptiveGain(4.0, 0.5, 20.0)), default_scene(), 400)
    slow = run_closed_loop(IBVSController(TWIST_SCALE, gain=0.5), default_scene(), 400)
    assert fast is not None and slow is not None and fast < slow


@pytest.mark.parametrize("fallback", ["damped", "zero"])
def test_singular_interaction_falls_back_and_counts(fallback):
    obs = default_scene().obs()
    obs["features"] = np.tile(np.array([0.1, -0.05], np.float32), 4)  # 4 coincident points: rank 2
    ctrl = IBVSController(TWIST_SCALE, singular_fallback=fallback)
    a = ctrl.act(obs)
    assert a.shape == (6,) and a.dtype == np.float32 and np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1)
    assert ctrl.fallback_counts["singular_interaction"] == 1
    assert ctrl.last_fallback == "singular_interaction"
    if fallback == "zero":
        assert np.all(a == 0)
    else:
        assert np.any(a != 0)


@pytest.mark.parametrize("key,value", [("features", np.nan), ("feature_depths", -1.0), ("obstacle_depth", np.inf)])
def test_bad_observation_gives_zero_action_and_counts(key, value):
    obs = default_scene().obs()
    obs[key] = obs[key].copy()
    obs[key][0] = value
    ctrl = IBVSController(TWIST_SCALE)
    a = ctrl.act(obs)
    assert np.all(a == 0) and a.dtype == np.float32
    assert ctrl.fallback_counts["bad_observation"] == 1
    assert key in ctrl.last_error


@pytest.mark.parametrize(
    "kwargs,name",
    [
        (dict(gain=-1.0), "gain"),
        (dict(gain=float("nan")), "gain"),
        (dict(interaction="middle"), "interaction"),
        (dict(singular_fallback="explode"), "singular_fallback"),
        (dict(desired_depths=[1.0, 1.0, 0.0, 1.0]), "desired_depths"),
        (dict(twist_scale=[1, 1, 1, 1, 1, -1]), "twist_scale"),
    ],
)
def test_constructor_rejects_bad_arguments(kwargs, name):
    args = dict(twist_scale=TWIST_SCALE)
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        IBVSController(**args)


def test_adaptive_gain_rejects_inverted_gains():
    with pytest.raises(ValueError, match="gain_at_zero"):
        AdaptiveGain(0.5, 1.0, 1.0)


def test_from_env_reads_safety_context():
    env = FakeIBVSEnv()
    ctrl = IBVSController.from_env(env, gain=2.0)
    np.testing.assert_array_equal(ctrl.twist_scale, TWIST_SCALE)
    assert ctrl.gain == 2.0
    with pytest.raises(ValueError, match="safety_context"):
        IBVSController.from_env(object())
    assert DT > 0
