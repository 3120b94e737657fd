"""The MPC's feature observer (agents.mpc, ``feature_filter_gain``): its noise formula by
seeded Monte Carlo, its tracking of a moving camera, the paper's law at K = 1, arguments."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from agents import MPCController
from agents.mpc import DEFAULT_FEATURE_FILTER_GAIN

try:
    from test_agents_scene import DT, TWIST_SCALE, KinematicScene, camera_pose, default_scene
except ImportError:  # tests/ imported as a package
    from tests.test_agents_scene import DT, TWIST_SCALE, KinematicScene, camera_pose, default_scene

GOAL = camera_pose([0.0, 0.0, -0.5], [0.0, 0.0, 0.0])  # default_scene's desired pose
NOISE = float(np.sqrt(10.0) / 800)  # the env default 3.16 px at f = 800, normalized


def _noisy(obs, rng, s):
    obs = dict(obs)
    obs["features"] = (obs["features"] + rng.normal(0.0, s, obs["features"].size)).astype(np.float32)
    return obs


@functools.lru_cache(maxsize=None)
def _held_at_goal(K, steps=600, s=NOISE, seed=0):
    """The MPC fed noisy features at the goal: per-step estimation errors and true errors."""
    scene = KinematicScene(GOAL, GOAL)
    ctrl = MPCController(TWIST_SCALE, DT, feature_filter_gain=K)
    rng = np.random.default_rng(seed)
    est, true = [], []
    for k in range(steps):
        a = ctrl.act(_noisy(scene.obs(), rng, s))
        if k >= 50:
            if K < 1.0:
                est.append(ctrl._estimate[0] - scene.features())
            true.append(scene.features() - scene.desired_features)
        scene.step(a.astype(float) * TWIST_SCALE, DT)
    return np.array(est), np.array(true), s


@pytest.mark.parametrize("K", [0.5, 0.25])
def test_estimation_noise_is_k_over_2_minus_k(K):
    # 550 steps x 8 coordinates of an AR(1) with lag-1 correlation 1 - K: about 1500 (K = 0.5)
    # and 630 (K = 0.25) independent samples, so the variance is known to 4 % and 6 % (1 sd)
    # module docstring: eps(k) = (1 - K) eps(k-1) + K w(k), so E eps^2 = K / (2 - K) sigma^2
    # per coordinate; near the goal the one-step model is exact to second order.
    est, _, s = _held_at_goal(K)
    assert np.mean(est**2) == pytest.approx(K / (2 - K) * s**2, rel=0.15)
    # and it is white-noise-driven AR(1): lag-1 autocorrelation 1 - K
    e = est - est.mean(axis=0)
    rho = np.sum(e[1:] * e[:-1]) / np.sum(e * e)
    assert rho == pytest.approx(1 - K, abs=0.05)


def test_observer_lowers_the_true_error_at_the_goal():
    _, raw, _ = _held_at_goal(1.0)
    _, filt, _ = _held_at_goal(DEFAULT_FEATURE_FILTER_GAIN)
    # measured: the true mean-square error at the goal drops to about 0.4 of the raw loop's
    assert np.mean(filt**2) < 0.6 * np.mean(raw**2)


@pytest.mark.parametrize("variant", [0, 1])
def test_observer_tracks_a_moving_camera_without_lag(variant):
    # No noise: along the whole approach (twists saturated, features moving up to ~10 px per
    # step) the estimate stays within a fraction of a pixel of the true features; a filter
    # without the prediction term lags by (1 - K) / K times the per-step motion (several px).
    scene = default_scene(variant)
    ctrl = MPCController(TWIST_SCALE, DT, feature_filter_gain=0.5)
    worst, moved = 0.0, 0.0
    for _ in range(60):
        obs = scene.obs()
        before = scene.features()
        a = ctrl.act(obs)
        worst = max(worst, float(np.max(np.abs(ctrl._estimate[0] - before))))
        scene.step(a.astype(float) * TWIST_SCALE, DT)
        moved = max(moved, float(np.max(np.abs(scene.features() - before))))
    assert moved * 800 > 5.0  # the features really move several px per step
    assert worst * 800 < 0.1 * moved * 800


def test_gain_one_is_the_paper_law_on_the_raw_measurement():
    rng = np.random.default_rng(3)
    scene = default_scene()
    a_ctrl = MPCController(TWIST_SCALE, DT, feature_filter_gain=1.0)
    for _ in range(15):
        obs = _noisy(scene.obs(), rng, 3.0 / 800)
        fresh = MPCController(TWIST_SCALE, DT, feature_filter_gain=1.0)
        fresh._plan = a_ctrl._plan  # same warm start / linearisation point
        from agents.base import unpack_observation

        want = fresh.plan(unpack_observation(obs)).plan[0]
        got = a_ctrl.act(obs)
        np.testing.assert_allclose(got, want.astype(np.float32), atol=1e-6)
        scene.step(got.astype(float) * TWIST_SCALE, DT)


def test_reset_and_a_bad_observation_restart_the_estimate():
    rng = np.random.default_rng(1)
    scene = default_scene()
    ctrl = MPCController(TWIST_SCALE, DT)
    for _ in range(3):
        ctrl.act(_noisy(scene.obs(), rng, 3.0 / 800))
    ctrl.reset()
    obs = _noisy(scene.obs(), rng, 3.0 / 800)
    ctrl.act(obs)
    np.testing.assert_array_equal(ctrl._estimate[0], np.asarray(obs["features"], float))
    bad = dict(obs, features=np.full(8, np.nan, np.float32))
    ctrl.act(bad)
    assert ctrl.last_fallback == "bad_observation" and ctrl._estimate is None


def test_batched_predict_keeps_one_estimate_per_env():
    rng = np.random.default_rng(2)
    scenes = [default_scene(0), default_scene(1)]
    batched = MPCController(TWIST_SCALE, DT)
    singles = [MPCController(TWIST_SCALE, DT) for _ in scenes]
    for _ in range(5):
        obs = [_noisy(s.obs(), rng, 3.0 / 800) for s in scenes]
        stacked = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
        acts, _ = batched.predict(stacked)
        for i, s in enumerate(scenes):
            np.testing.assert_allclose(acts[i], singles[i].act(obs[i]), atol=1e-5)
            s.step(acts[i].astype(float) * TWIST_SCALE, DT)


@pytest.mark.parametrize("bad", [0.0, -0.1, 1.5, float("nan"), True, "0.5"])
def test_bad_filter_gain_is_refused_naming_it(bad):
    with pytest.raises(ValueError, match="feature_filter_gain"):
        MPCController(TWIST_SCALE, DT, feature_filter_gain=bad)
