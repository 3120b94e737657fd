"""Image features behind the shield: the validity-mask rule, the estimated drift, PPO on image observations."""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401
from agents.policy import ObservationSpaceError, PPOPolicy
from safety import InputError, PrCBCSafetyWrapper
from safety.barriers import barrier_values

sys.path.insert(0, str(Path(__file__).parent))
from test_agents_policy_layout import _FakeModel, _obs  # noqa: E402


def _near_occlusion_obs(valid):
    """A v0 observation with the obstacle disc 12 px right of feature 0 (projection env, exact)."""
    env = gym.make("OcclusionIBVS-v0", noise_std_px=0.0)
    obs, _ = env.reset(seed=0)
    obs = dict(obs)
    s0 = obs["features"][:2].astype(float)
    obs["obstacle_center"] = (s0 + np.array([12.0 / 800 + obs["obstacle_radius"][0], 0.0])).astype(np.float32)
    obs["feature_valid"] = np.asarray(valid, dtype=np.float32)
    return env, obs


def test_invalid_feature_is_moved_margin_towards_the_obstacle_and_valid_ones_stay():
    env, obs = _near_occlusion_obs([0, 1, 1, 1])
    w = PrCBCSafetyWrapper(env, mode="prcbc_robust", invalid_margin_px=8.0)
    state = w.image_state(obs)
    f = obs["features"].reshape(-1, 2).astype(float)
    c = obs["obstacle_center"].astype(float)
    moved = state.features[0] - f[0]
    towards = (c - f[0]) / np.linalg.norm(c - f[0])
    np.testing.assert_allclose(moved, 8.0 / 800 * towards, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(state.features[1:], f[1:])
    # closer than the margin: at most onto the centre
    w2 = PrCBCSafetyWrapper(env, mode="prcbc_robust", invalid_margin_px=500.0)
    np.testing.assert_allclose(w2.image_state(obs).features[0], c, atol=1e-15)
    # all valid, or no mask: unchanged
    obs_ok = dict(obs, feature_valid=np.ones(4, np.float32))
    np.testing.assert_array_equal(w.image_state(obs_ok).features, f)
    del obs_ok["feature_valid"]
    np.testing.assert_array_equal(w.image_state(obs_ok).features, f)


def test_the_rule_lowers_the_barrier_and_makes_the_shield_push_harder():
    """With feature 0 invalid the barrier of pair (obstacle, feature 0) is lower by the
    margin's worth, and the shield corrects a twist that drives feature 0 at the sphere more."""
    env, obs = _near_occlusion_obs([0, 1, 1, 1])
    w = PrCBCSafetyWrapper(env, mode="prcbc_robust", invalid_margin_px=8.0, fov=False)
    bad, good = w.image_state(obs), w.image_state(dict(obs, feature_valid=np.ones(4, np.float32)))
    hb, hg = barrier_values(bad, "disc"), barrier_values(good, "disc")
    assert hb[0] < hg[0] and np.allclose(hb[1:], hg[1:])
    d, r = np.linalg.norm(good.features[0] - good.obstacle_center), bad.obstacle_radius / bad.obstacle_depth
    np.testing.assert_allclose(hb[0], (d - 8.0 / 800) ** 2 - r**2, rtol=1e-9)
    v_ref = np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0])  # camera right: the nearer sphere sweeps left onto s_0
    rb, rg = w.filter.project(bad, v_ref), w.filter.project(good, v_ref)
    assert rb.intervened and not rg.intervened
    assert np.linalg.norm(rb.twist - v_ref) > 0.01


def test_malformed_mask_is_an_input_error():
    env, obs = _near_occlusion_obs([0, 1, 1])
    w = PrCBCSafetyWrapper(env, mode="prcbc_robust")
    with pytest.raises(InputError, match="feature_valid"):
        w.image_state(obs)
    obs["feature_valid"] = np.array([np.nan, 1, 1, 1], np.float32)
    with pytest.raises(InputError, match="feature_valid"):
        w.image_state(obs)
    with pytest.raises(ValueError, match="invalid_margin_px"):
        PrCBCSafetyWrapper(env, invalid_margin_px=-1.0)


def test_image_env_behind_the_shield_uses_the_estimated_drift_and_counts_invalid_features():
    env = PrCBCSafetyWrapper(gym.make("OcclusionIBVS-v0", features_from="image", image_scale=0.5),
                             mode="prcbc_robust")
    assert env.filter.obstacle_drift
    obs, info = env.reset(seed=1)
    u = env.unwrapped
    for _ in range(3):
        obs, _, _, _, info = env.step(np.zeros(6, np.float32))
        assert "n_invalid_features" in info["safety"]
    sdot, _ = u.obstacle_image_drifts()
    est, _ = u.obstacle_drift_estimates()
    np.testing.assert_array_equal(sdot[0], est[0, :2])


def test_a_projection_trained_policy_ignores_feature_valid_but_not_other_layouts():
    model = _FakeModel()
    policy = PPOPolicy(model)
    obs = dict(_obs(4, 1), feature_valid=np.ones(4, np.float32))
    assert policy.predict(obs)[0].shape == (6,)
    env = gym.make("OcclusionIBVS-v0", features_from="image", image_scale=0.5)
    policy.check_observation_space(env.observation_space)   # no error
    with pytest.raises(ObservationSpaceError):
        policy.predict(dict(_obs(9, 3), feature_valid=np.ones(9, np.float32)))


def test_evaluation_in_image_mode_checks_certificates_at_the_3d_truth(tmp_path):
    """run_evaluation through image features; true_certificate_rows reads the true depths,
    obstacle depth/radius and drift from info, not the observation's estimates."""
    from agents.evaluation import EvalConfig, run_evaluation, true_certificate_rows

    cfg = EvalConfig(episodes=1, controller="ibvs", shield="prcbc_robust", env_id="OcclusionIBVS-v0", workers=1,
                     max_steps=15, env_overrides={"features_from": "image", "image_scale": 0.5},
                     shield_params={"confidence": 0.9, "noise_std": 0.3 / 800})
    s = run_evaluation(cfg, tmp_path, progress=False, plots=False)
    assert s["episodes"] == 1 and s["total_steps"] == 15
    env = PrCBCSafetyWrapper(gym.make("OcclusionIBVS-v0", features_from="image", image_scale=0.5),
                             mode="prcbc_robust")
    obs, info = env.reset(seed=0)
    G, g = true_certificate_rows(env, obs, info, env.filter)
    fake = dict(obs, feature_depths=obs["feature_depths"] * 2, obstacle_depth=obs["obstacle_depth"] * 2)
    G2, g2 = true_certificate_rows(env, fake, info, env.filter)
    np.testing.assert_array_equal(G, G2)   # the observation's (estimated) depths are not used
    np.testing.assert_array_equal(g, g2)


@pytest.mark.slow
def test_train_py_runs_in_image_mode(tmp_path):
    import subprocess

    root = Path(__file__).resolve().parents[1]
    cfg = tmp_path / "train.yaml"
    cfg.write_text("total_timesteps: 128\nn_envs: 1\nenv_overrides: {features_from: image, image_scale: 0.25}\n"
                   "shield: prcbc_robust\nshield_params: {confidence: 0.9, noise_std: 0.0003}\n"
                   "ppo: {n_steps: 64, batch_size: 32, n_epochs: 1}\neval_freq: 1000000\ncompare_episodes: 1\n"
                   "compare_workers: 1\n")
    r = subprocess.run([sys.executable, "train.py", "--config", str(cfg), "--max-steps", "30", "--out",
                        str(tmp_path / "out"), "--no-progress"], cwd=root, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "out" / "model.zip").is_file()


def test_image_env_names_its_marker_radius_and_the_shield_insets_the_fov_bounds():
    """Image features are markers: the context carries their radius, and the wrapper's FoV
    bounds keep every marker wholly in view (``r_m / min Z`` inside the image); projection
    features are points, and their bounds are the image's."""
    from occlusion_ibvs_env.perception import MARKER_RADIUS

    img = PrCBCSafetyWrapper(gym.make("OcclusionIBVS-v0", features_from="image", image_scale=0.5),
                             mode="prcbc_robust")
    proj = PrCBCSafetyWrapper(gym.make("OcclusionIBVS-v0"), mode="prcbc_robust")
    assert img.unwrapped.safety_context()["marker_radius_m"] == MARKER_RADIUS
    assert "marker_radius_m" not in proj.unwrapped.safety_context()
    obs, _ = img.reset(seed=0)
    inset = MARKER_RADIUS / float(np.min(obs["feature_depths"]))
    b = img.image_bounds
    assert img.fov_bounds(obs["feature_depths"]) == pytest.approx(
        (b[0] + inset, b[1] - inset, b[2] + inset, b[3] - inset), abs=1e-12)
    obs, _ = proj.reset(seed=0)
    assert proj.image_state(obs).image_bounds == proj.image_bounds
