"""OcclusionIBVS-v0: API conformance, determinism, measurement model, validation, rendering."""

import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401  (registers the id)
from ibvs_geometry import interaction_matrix_stack
from occlusion_ibvs_env import EnvConfig, OcclusionIBVSEnv

from _env_helpers import ibvs_action

ROOT = Path(__file__).resolve().parents[1]


def make(**kw):
    return gym.make("OcclusionIBVS-v0", **kw)


def test_gymnasium_check_env():
    """The checker passes without a single warning (they would be errors here)."""
    from gymnasium.utils.env_checker import check_env

    env = make()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=True)


def test_sb3_check_env():
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(OcclusionIBVSEnv(), warn=True)


def test_spaces_and_observation_dtypes():
    env = make()
    obs, info = env.reset(seed=0)
    assert env.action_space == gym.spaces.Box(-1, 1, (6,), np.float32)
    shapes = {"features": (8,), "desired_features": (8,), "feature_depths": (4,), "obstacle_center": (2,),
              "obstacle_depth": (1,), "obstacle_radius": (1,)}
    for k, shape in shapes.items():
        assert obs[k].shape == shape and obs[k].dtype == np.float32, k
    assert env.observation_space.contains(obs)
    for key in ("true_features", "occluded", "min_distance_px", "feature_error_px", "cost", "is_success"):
        assert key in info
    # R_n is R / Z_o
    assert obs["obstacle_radius"][0] == pytest.approx(env.unwrapped.config.obstacle_radius / obs["obstacle_depth"][0],
                                                      rel=1e-6)


def test_action_twist_round_trip():
    env = make(max_linear_speed=0.2, max_angular_speed=0.5).unwrapped
    a = np.array([1, -0.5, 0.25, 1, -1, 0.1], dtype=np.float32)
    V = env.action_to_twist(a)
    np.testing.assert_allclose(V, [0.2, -0.1, 0.05, 0.5, -0.5, 0.05], rtol=1e-6)
    np.testing.assert_allclose(env.twist_to_action(V), a, rtol=1e-6)


def rollout(seed, actions, **kw):
    env = make(**kw)
    obs, _ = env.reset(seed=seed)
    traj = [obs["features"].copy()]
    infos = []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        traj.append(obs["features"].copy())
        infos.append((r, info["min_distance_px"], info["true_features"].copy()))
        if term or trunc:
            break
    return np.array(traj), infos


def test_same_seed_same_actions_identical_rollouts():
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, (60, 6)).astype(np.float32)
    t1, i1 = rollout(5, actions)
    t2, i2 = rollout(5, actions)
    t3, _ = rollout(6, actions)
    np.testing.assert_array_equal(t1, t2)
    assert [x[:2] for x in i1] == [x[:2] for x in i2]
    assert not np.array_equal(t1[: len(t3)], t3[: len(t1)])


def test_noise_statistics_match_configured_std():
    env = make(noise_std_px=3.0, obstacle_motion="static").unwrapped
    env.reset(seed=1)
    f = env.config.focal_px
    errs, obst = [], []
    a = np.zeros(6, dtype=np.float32)
    for _ in range(1250):  # 1250 steps x 8 feature coordinates = 10^4 draws
        obs, _, _, _, info = env.step(a)
        errs.append((obs["features"] - info["true_features"]) * f)
        C = env._obstacle_cams[0]
        obst.append((obs["obstacle_center"] - C[:2] / C[2]) * f)
        env._steps = 0  # stay clear of truncation; the camera does not move
    errs, obst = np.concatenate(errs), np.concatenate(obst)
    assert errs.size == 10_000
    assert abs(errs.std() - 3.0) / 3.0 < 0.05, errs.std()
    assert abs(errs.mean()) < 0.1
    assert abs(obst.std() - 3.0) / 3.0 < 0.05, obst.std()
    # float32 observations carry the noise at ~1e-5 px resolution, far below the 5% band


def test_zero_noise_means_exact_measurements():
    env = make(noise_std_px=0.0)
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(obs["features"], info["true_features"], atol=1e-6)


def test_ibvs_converges_without_obstacle_in_the_way():
    env = make(noise_std_px=0.0, obstacle_motion="static", obstacle_start=(0.6, 0.6, 0.0),
               initial_joint_noise_deg=0.0)
    obs, info = env.reset(seed=0)
    e0 = info["feature_error_px"]
    for t in range(300):  # noqa: B007 (t is reported by the assertion below)
        obs, r, term, trunc, info = env.step(ibvs_action(env, obs))
        if term:
            break
    assert info["is_success"] and info["failure"] == "", (t, info["feature_error_px"], e0)
    assert info["feature_error_px"] <= 5.0 < e0


def test_default_scene_provokes_occlusion_for_plain_ibvs():
    """Without a shield, classical IBVS (gain 0.5) gets occluded in most randomised default episodes."""
    env = make()
    occluded_episodes = 0
    for seed in range(10):
        obs, _ = env.reset(seed=seed)
        hit = False
        for _ in range(400):
            obs, r, term, trunc, info = env.step(ibvs_action(env, obs, gain=0.5))
            hit |= bool(info["occluded"].any())
            if term or trunc:
                break
        occluded_episodes += hit
    assert occluded_episodes >= 6, occluded_episodes  # "most" of 10


def test_reward_terms_sum_to_reward():
    env = make()
    obs, _ = env.reset(seed=3)
    for _ in range(20):
        obs, r, term, trunc, info = env.step(ibvs_action(env, obs))
        terms = [v for k, v in info.items() if k.startswith("reward_")]
        assert len(terms) == 6
        assert r == pytest.approx(sum(terms))


def test_feature_leaving_the_image_terminates_without_nan():
    env = make(noise_std_px=0.0)
    obs, _ = env.reset(seed=0)
    a = np.array([0, 0, 0, 0, 1.0, 0], dtype=np.float32)  # pan until the target leaves the view
    for _ in range(400):
        obs, r, term, trunc, info = env.step(a)
        assert all(np.all(np.isfinite(v)) for v in obs.values())
        assert env.observation_space.contains(obs)
        if term:
            break
    assert term and info["failure"] == "feature_out_of_view" and info["out_of_view"] and info["cost"] == 1.0


def test_truncation_at_time_limit():
    env = make(max_steps=5, noise_std_px=0.0)
    env.reset(seed=0)
    for _ in range(5):
        _, _, term, trunc, _ = env.step(np.zeros(6, dtype=np.float32))
    assert trunc and not term


@pytest.mark.parametrize("bad", [np.zeros(5), np.zeros((2, 6)), np.array([0, 0, np.nan, 0, 0, 0]),
                                 np.array([0, np.inf, 0, 0, 0, 0])])
def test_bad_actions_raise_value_error(bad):
    env = make()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(bad)


def test_out_of_range_action_is_clipped_and_flagged():
    env = make(noise_std_px=0.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([3.0, 0, 0, 0, 0, 0], dtype=np.float32))
    assert info["action_clipped"]
    np.testing.assert_allclose(info["commanded_twist"][0], env.unwrapped.config.max_linear_speed)
    _, _, _, _, info = env.step(np.array([0.5, 0, 0, 0, 0, 0], dtype=np.float32))
    assert not info["action_clipped"]


def test_executed_twist_tracks_command_and_flags_clamping():
    env = make(noise_std_px=0.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.2, -0.1, 0.1, 0.05, 0.1, -0.2], dtype=np.float32))
    assert not info["twist_clamped"]
    np.testing.assert_allclose(info["executed_twist"], info["commanded_twist"], atol=1e-3)
    slow = make(noise_std_px=0.0, joint_rate_limit=0.05)
    slow.reset(seed=0)
    _, _, _, _, info = slow.step(np.ones(6, dtype=np.float32))
    assert info["twist_clamped"]
    # uniform scaling keeps the direction of the executed twist
    c, e = info["commanded_twist"], info["executed_twist"]
    assert np.linalg.norm(e) < np.linalg.norm(c)
    assert np.dot(c, e) / (np.linalg.norm(c) * np.linalg.norm(e)) > 0.999


def test_executed_motion_matches_interaction_model():
    """One small step: the true features move as L V dt (first order)."""
    env = make(noise_std_px=0.0, obstacle_motion="static")
    obs, info0 = env.reset(seed=0)
    a = np.array([0.1, -0.1, 0.2, 0.05, -0.05, 0.1], dtype=np.float32)
    _, _, _, _, info1 = env.step(a)
    s0 = info0["true_features"].reshape(4, 2)
    L = interaction_matrix_stack(s0, obs["feature_depths"].astype(float))
    predicted = info0["true_features"] + L @ info1["executed_twist"] * env.unwrapped.dt
    np.testing.assert_allclose(info1["true_features"], predicted, atol=2e-4)


def test_drift_and_safety_context():
    env = make(noise_std_px=1.0)
    env.reset(seed=0)
    ctx = env.unwrapped.safety_context()
    assert ctx["focal_px"] == 800.0 and ctx["noise_std_px"] == 1.0 and ctx["image_size"] == (640, 480)
    np.testing.assert_allclose(ctx["twist_scale"], [0.25] * 3 + [0.6] * 3)
    u = env.unwrapped
    sdot, rdot = u.obstacle_image_drift()
    C0 = u._obstacle_cams[0].copy()
    u.obstacle.step(1e-4)
    u._observe(np.zeros(6), np.zeros(6), np.zeros(6), False, False)  # camera static, obstacle moved
    C1 = u._obstacle_cams[0]
    np.testing.assert_allclose(sdot, (C1[:2] / C1[2] - C0[:2] / C0[2]) / 1e-4, rtol=1e-3, atol=1e-6)
    assert rdot == pytest.approx((u.obstacle.radius / C1[2] - u.obstacle.radius / C0[2]) / 1e-4, rel=1e-3, abs=1e-9)


# ---------------------------------------------------------------------- the paper's Dis
def _dis_from_3d(u) -> float:
    """``Dis = min_i ||q_i - q_o|| - f R / Z_o`` in pixels, from the 3-D scene alone.

    Written out independently of the env and of :mod:`ibvs_geometry`: world points to the
    camera frame with the camera pose, pinhole pixels ``q = f (X/Z, Y/Z) + (px, py)``.
    """
    T = u.camera_pose
    Rwc, t = T[:3, :3], T[:3, 3]
    f, (px, py) = u.config.focal_px, u.config.principal
    Pc = [Rwc.T @ (np.asarray(P) - t) for P in u.target_world]
    Cc = Rwc.T @ (u.obstacle.position - t)
    q = [np.array([f * X / Z + px, f * Y / Z + py]) for X, Y, Z in Pc]
    q_o = np.array([f * Cc[0] / Cc[2] + px, f * Cc[1] / Cc[2] + py])
    return min(float(np.linalg.norm(qi - q_o)) for qi in q) - f * u.obstacle.radius / Cc[2]


@pytest.mark.parametrize("seed", [0, 4])
def test_min_distance_px_is_the_papers_dis_on_the_true_scene(seed):
    """``info["min_distance_px"]`` against Dis recomputed from the camera pose and the 3-D points."""
    env = make()
    obs, info = env.reset(seed=seed)
    u = env.unwrapped
    rng = np.random.default_rng(seed)
    checked = 0
    for t in range(60):
        if t % 5 == 0 and u._obstacle_cams[0][2] > 0.05:
            assert info["min_distance_px"] == pytest.approx(_dis_from_3d(u), rel=1e-9, abs=1e-9)
            checked += 1
        obs, _, term, trunc, info = env.step(rng.uniform(-0.3, 0.3, 6).astype(np.float32))
        if term or trunc:
            break
    assert checked >= 6
    # the measured features are noisy, Dis is not: it is the ground-truth metric
    assert info["min_distance_px"] == pytest.approx(_dis_from_3d(u), rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("offset,expected", [(0.0, 128.0 * np.sqrt(2.0) - 80.0),
                                             (0.02, np.hypot(64.0, 128.0) - 80.0)])
def test_min_distance_px_hand_case(offset, expected):
    """Camera at the desired pose: the square target's corners are at ``(+-128, +-128)`` px from
    the principal point (side 0.16 m at 0.5 m, f = 800). A sphere of radius 0.025 m at depth
    0.25 m on (or 0.02 m beside) the optical axis has image radius ``800 * 0.025 / 0.25 = 80``
    px and centre ``(800 * offset / 0.25, 0)`` px; Dis is the distance to the nearest corner
    minus 80."""
    kw = dict(noise_std_px=0.0, obstacle_motion="static", obstacle_start_jitter=0.0, obstacle_speed_jitter=0.0)
    env = make(**kw)
    desired = list(env.unwrapped.config.desired_joint_angles_deg)
    env.reset(seed=0, options={"initial_joint_angles_deg": desired})
    T = env.unwrapped.camera_pose
    centre_world = T[:3, :3] @ np.array([offset, 0.0, 0.25]) + T[:3, 3]
    _, info = env.reset(seed=0, options={"initial_joint_angles_deg": desired, "obstacle_start": centre_world,
                                         "obstacle_end": centre_world})
    assert info["feature_error_px"] < 1e-4  # at the goal (float32 desired features), as assumed
    assert info["min_distance_px"] == pytest.approx(expected, abs=1e-6)


def test_counts_follow_the_target_points():
    """A 5-point target (the square plus its centre): spaces, noise, occlusion and reward follow n = 5."""
    h = 0.08
    five = [[-h, -h, 0.5], [h, -h, 0.5], [h, h, 0.5], [-h, h, 0.5], [0.0, 0.0, 0.5]]
    env = OcclusionIBVSEnv(noise_std_px=1.0, target_points=five)
    assert env.n_features == 5
    assert env.observation_space["features"].shape == (10,)
    assert env.observation_space["desired_features"].shape == (10,)
    assert env.observation_space["feature_depths"].shape == (5,)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    np.testing.assert_allclose(obs["desired_features"][8:], [0.0, 0.0], atol=1e-6)  # the centre is on the axis
    obs, r, term, trunc, info = env.step(np.zeros(6, np.float32))
    assert env.observation_space.contains(obs)
    assert info["occluded"].shape == (5,) and info["true_features"].shape == (10,)
    # the 5th (centre) feature is measured with noise, like the corners
    assert 0 < abs(obs["features"][8] - info["true_features"][8]) * env.config.focal_px < 6.0
    # one occluded feature out of 5 costs w_o / 5
    info = dict(info, n_occluded=1)
    _, terms = env._reward(np.zeros(6), info)
    assert terms["reward_occlusion"] == pytest.approx(-env.config.reward_occlusion_weight / 5)
    assert info["min_distance_px"] == pytest.approx(_dis_from_3d(env), rel=1e-9)


# ---------------------------------------------------------------------- configuration
def test_default_yaml_equals_dataclass_defaults():
    assert EnvConfig.from_yaml(ROOT / "configs/env/default.yaml") == EnvConfig()


def test_config_file_and_overrides_through_make(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("noise_std_px: 0.0\nobstacle_radius: 0.03\n")
    env = make(config=str(path), obstacle_radius=0.04)
    assert env.unwrapped.config.noise_std_px == 0.0
    assert env.unwrapped.config.obstacle_radius == 0.04


@pytest.mark.parametrize("field,value", [("obstacle_radius", -0.1), ("focal_px", 0.0), ("dt", -0.01),
                                         ("dt", float("nan")), ("max_steps", 0), ("obstacle_motion", "teleport"),
                                         ("target_size", 2.0), ("desired_joint_angles_deg", (0, 0, 0, 0, 0)),
                                         ("initial_joint_angles_deg", (0, 300, 0, 0, 0, 0))])
def test_impossible_values_raise_naming_field(field, value):
    with pytest.raises(ValueError, match=field):
        make(**{field: value})


def test_unknown_field_raises():
    with pytest.raises(ValueError, match="unknown EnvConfig field"):
        make(obstacle_raduis=0.1)


def test_initial_pose_out_of_view_raises():
    with pytest.raises(ValueError, match="initial_joint_angles_deg"):
        make(initial_joint_angles_deg=(60.0, 45.0, -180.0, 0.0, 45.0, 0.0))


def test_reset_options_and_unknown_option():
    env = make(noise_std_px=0.0)
    env.reset(seed=0, options={"obstacle_start": [0.8, 0.0, 0.6], "obstacle_speed": 0.0})
    np.testing.assert_allclose(env.unwrapped.obstacle.position, [0.8, 0.0, 0.6], atol=0.031)
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"speed": 1})


def test_reset_options_equal_start_and_end_are_refused_like_the_config():
    """Was ``ZeroDivisionError: float modulo`` in the pingpong fold at the first step."""
    p = [0.9, 0.0, 0.6]
    with pytest.raises(ValueError, match="obstacle_end"):
        make(obstacle_start=p, obstacle_end=p)  # the config refuses it ...
    env = make()
    with pytest.raises(ValueError, match=r"invalid reset option: EnvConfig.obstacle_end = \(0.9, 0.0, 0.6\) is "
                                         r"invalid: must differ from obstacle_start for a moving obstacle"):
        env.reset(seed=0, options={"obstacle_start": p, "obstacle_end": p})  # ... and so do the options
        env.step(np.zeros(6, np.float32))
    # the same options are fine for a static obstacle, and it stays put
    static = make(obstacle_motion="static", obstacle_start_jitter=0.0)
    static.reset(seed=0, options={"obstacle_start": p, "obstacle_end": p})
    static.step(np.zeros(6, np.float32))
    np.testing.assert_array_equal(static.unwrapped.obstacle.position, p)


BAD_RESET_OPTIONS = [
    ({"obstacle_start": [float("nan"), 0.0, 0.6]},
     r"EnvConfig.obstacle_start = \(nan, 0.0, 0.6\) is invalid: must be 3 finite numbers"),
    ({"obstacle_end": [0.9, 0.0, float("inf")]}, "obstacle_end .* must be 3 finite numbers"),
    ({"obstacle_start": [0.9, 0.0]},
     r"obstacle_start = \[0.9, 0.0\] is invalid: must be a list of 3 numbers \(got 2 items\)"),
    ({"obstacle_end": "0.9, 0, 0.6"}, "obstacle_end .* must be a list of 3 numbers, got str"),
    ({"obstacle_speed": float("nan")}, "obstacle_speed = nan is invalid: must be a finite number >= 0"),
    ({"obstacle_speed": -0.1}, "obstacle_speed = -0.1 is invalid"),
    ({"obstacle_speed": "fast"}, "obstacle_speed = 'fast' is invalid: must be a number, got str"),
    ({"initial_joint_angles_deg": [0.0] * 5}, "initial_joint_angles_deg .* must be 6 finite numbers"),
    ({"initial_joint_angles_deg": [0.0, 300.0, 0.0, 0.0, 0.0, 0.0]}, "outside the PUMA 560 joint limits"),
    ({"initial_joint_angles_deg": [60.0, 45.0, -180.0, 0.0, 45.0, 0.0]}, "puts target features out of view"),
    ({"obstacle_radius": 0.1}, r"unknown reset option\(s\) \['obstacle_radius'\]"),
    ([("obstacle_speed", 0.1)], "reset options must be a mapping"),
]


@pytest.mark.parametrize("options,message", BAD_RESET_OPTIONS, ids=[str(o) for o, _ in BAD_RESET_OPTIONS])
def test_bad_reset_options_raise_config_error_naming_them(options, message):
    from occlusion_ibvs_env import ConfigError

    env = make()
    with pytest.raises(ConfigError, match=message):
        env.reset(seed=0, options=options)
    obs, _ = env.reset(seed=0)  # the env is still usable afterwards
    assert env.observation_space.contains(obs)


def test_reset_options_accept_arrays_and_leave_the_config_alone():
    env = make(noise_std_px=0.0, obstacle_start_jitter=0.0, obstacle_speed_jitter=0.0, initial_joint_noise_deg=0.0)
    q0 = np.array([-6.0, 58.0, -216.0, -8.0, 72.0, 33.0])
    env.reset(seed=0, options={"initial_joint_angles_deg": q0, "obstacle_start": np.array([0.9, 0.1, 0.6]),
                               "obstacle_speed": np.float32(0.1)})
    u = env.unwrapped
    np.testing.assert_allclose(u.joint_angles, np.radians(q0))
    np.testing.assert_array_equal(u.obstacle.position, [0.9, 0.1, 0.6])
    assert u.obstacle.speed == pytest.approx(0.1)
    assert u.config == EnvConfig(noise_std_px=0.0, obstacle_start_jitter=0.0, obstacle_speed_jitter=0.0,
                                 initial_joint_noise_deg=0.0)


@pytest.mark.parametrize("kwargs,message", [
    ({"start": [0.9, 0.0, 0.6], "end": [0.9, 0.0, 0.6], "motion": "pingpong"}, "equals its start"),
    ({"start": [0.9, 0.0, 0.6], "end": [0.9, 0.0, 0.6], "motion": "constant"}, "equals its start"),
    ({"start": [0.9, 0.0], "end": [0.9, 0.0, 0.6], "motion": "pingpong"}, "obstacle_start = .* 3 finite numbers"),
    ({"start": [0.9, 0.0, 0.6], "end": [0.9, np.nan, 0.6], "motion": "pingpong"}, "obstacle_end = .* 3 finite"),
    ({"start": [0.9, 0.0, 0.6], "end": [0.9, 0.1, 0.6], "motion": "orbit"}, "motion = 'orbit'"),
    ({"start": [0.9, 0.0, 0.6], "end": [0.9, 0.1, 0.6], "motion": "pingpong", "speed": -1.0}, "speed = -1.0"),
    ({"start": [0.9, 0.0, 0.6], "end": [0.9, 0.1, 0.6], "motion": "pingpong", "radius": 0.0}, "radius = 0.0"),
])
def test_moving_sphere_refuses_what_it_cannot_move(kwargs, message):
    from occlusion_ibvs_env.scene import MovingSphere

    args = {"radius": 0.025, "speed": 0.05, **kwargs}
    with pytest.raises(ValueError, match=message):
        sphere = MovingSphere(**args)
        sphere.step(0.02)


def test_moving_sphere_pingpong_fold():
    """Arc length ``s`` folds onto ``[0, L]`` with period ``2 L``: out and back, velocity flipped."""
    from occlusion_ibvs_env.scene import MovingSphere

    sphere = MovingSphere(0.02, [0.0, 0.0, 0.0], [0.3, 0.4, 0.0], 0.1, "pingpong")  # L = 0.5 m, 5 s each way
    sphere.step(2.0)
    np.testing.assert_allclose(sphere.position, [0.12, 0.16, 0.0])
    np.testing.assert_allclose(sphere.velocity, [0.06, 0.08, 0.0])
    sphere.step(5.0)  # s = 0.7: 0.2 m back from the end
    np.testing.assert_allclose(sphere.position, [0.18, 0.24, 0.0])
    np.testing.assert_allclose(sphere.velocity, [-0.06, -0.08, 0.0])
    sphere.step(4.0)  # s = 1.1: one period (1.0) plus 0.1 out
    np.testing.assert_allclose(sphere.position, [0.06, 0.08, 0.0], atol=1e-12)


# ---------------------------------------------------------------------- rendering
def test_render_rgb_array_shows_the_obstacle():
    env = make(render_mode="rgb_array", noise_std_px=0.0, obstacle_motion="static",
               obstacle_start=(0.85, -0.15, 0.63), initial_joint_noise_deg=0.0, obstacle_start_jitter=0.0)
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    u = env.unwrapped
    C = u._obstacle_cams[0]
    cx, cy = u.camera.to_pixels(C[:2] / C[2])
    r = u.camera.focal_px * u.obstacle.radius / C[2]
    patch = img[int(cy - r / 3): int(cy + r / 3), int(cx - r / 3): int(cx + r / 3)].astype(int)
    # the obstacle sphere is red in PyBullet's image: red channel dominates inside its disc
    assert patch.size > 0
    assert np.mean(patch[..., 0] - patch[..., 1]) > 60, patch.mean(axis=(0, 1))
    # and away from the obstacle and the feature marks, the board is light grey, darker than
    # the white background in the image corner
    q = u.camera.to_pixels(env.unwrapped._last["true_features"].reshape(-1, 2))
    bx, by = 0.5 * (q[0] + q[1])  # midway between two target corners: on the board
    assert np.hypot(bx - cx, by - cy) > r + 20 and np.min(np.hypot(*(q - [bx, by]).T)) > 20
    board = img[int(by) - 2: int(by) + 3, int(bx) - 2: int(bx) + 3].reshape(-1, 3).astype(int)
    assert np.all(board.max(axis=1) - board.min(axis=1) <= 10), board  # grey: R = G = B
    assert np.all((board >= 120) & (board <= 230)), board  # light, but not white
    assert np.all(img[5, 5].astype(int) - board.mean(axis=0) > 20), (img[5, 5], board.mean(axis=0))
    ext = gym.make("OcclusionIBVS-v0", render_mode="rgb_array", render_view="external")
    ext.reset(seed=0)
    view = ext.render()
    assert view.shape == (360, 480, 3) and view.std() > 5


# ---------------------------------------------------------------------- vectorisation
def test_sync_vector_env_rollout():
    venv = gym.vector.SyncVectorEnv([lambda: make() for _ in range(3)])
    obs, _ = venv.reset(seed=[0, 1, 2])
    assert obs["features"].shape == (3, 8)
    for _ in range(10):
        obs, r, term, trunc, info = venv.step(np.zeros((3, 6), dtype=np.float32))
    assert r.shape == (3,)
    venv.close()


def test_sb3_subproc_vec_env_rollout():
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    # "module:id" makes gym.make import the package inside each spawned worker
    venv = make_vec_env("occlusion_ibvs_env:OcclusionIBVS-v0", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv,
                        vec_env_kwargs={"start_method": "spawn"})
    obs = venv.reset()
    assert obs["features"].shape == (2, 8)
    for _ in range(10):
        obs, r, done, infos = venv.step(np.zeros((2, 6), dtype=np.float32))
    assert len(infos) == 2 and "occluded" in infos[0]
    venv.close()
