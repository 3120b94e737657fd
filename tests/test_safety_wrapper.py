"""The Gymnasium wrapper: protocol, info, statistics, pickling, vector envs, and in the loop."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from safety import PrCBCSafetyWrapper
from safety.wrapper import EPISODE_INFO_KEYS

F = 800.0
#: vy > 0 moves the nearer obstacle (Z = 0.5) up twice as fast as the features (Z = 1):
#: y_i - y_o grows from -0.2 towards 0, pushing feature 0 into the obstacle.
PUSH = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0], np.float32)


class FakeIBVSEnv(gym.Env):
    """Minimal env following the wrapper's protocol: a square of features, an obstacle below.

    The obstacle centre starts 0.2 below feature 0 and drifts upwards, towards it, at
    ``obstacle_speed`` (normalized units per second); everything also moves with ``L V``.
    Ground truth ``occluded`` uses the disc test.
    """

    metadata = {"render_modes": []}

    def __init__(self, obstacle_speed=0.0, max_steps=50, obstacle_visible=True, obstacle_start=(0.1, 0.3)):
        self.observation_space = spaces.Dict(
            {
                "features": spaces.Box(-2, 2, (8,), np.float32),
                "desired_features": spaces.Box(-2, 2, (8,), np.float32),
                "feature_depths": spaces.Box(-10, 10, (4,), np.float32),
                "obstacle_center": spaces.Box(-10, 10, (2,), np.float32),
                "obstacle_depth": spaces.Box(-10, 10, (1,), np.float32),
                "obstacle_radius": spaces.Box(0, 10, (1,), np.float32),
            }
        )
        self.action_space = spaces.Box(-1, 1, (6,), np.float32)
        self.twist_scale = np.array([0.2, 0.2, 0.2, 0.5, 0.5, 0.5])
        self.dt = 0.02
        self.obstacle_speed = obstacle_speed
        self.max_steps = max_steps
        self.obstacle_visible = obstacle_visible
        self.obstacle_start = obstacle_start

    def safety_context(self):
        return {
            "focal_px": F, "principal_point": (320.0, 240.0), "image_size": (640, 480),
            "noise_std_px": 1.0, "twist_scale": self.twist_scale.copy(), "dt": self.dt,
        }

    def obstacle_image_drift(self):
        return np.array([0.0, -self.obstacle_speed]), 0.0

    def _obs(self):
        return {
            "features": self.s.astype(np.float32).ravel(),
            "desired_features": np.zeros(8, np.float32),
            "feature_depths": np.ones(4, np.float32),
            "obstacle_center": self.s_o.astype(np.float32),
            "obstacle_depth": np.array([0.5 if self.obstacle_visible else -1.0], np.float32),
            "obstacle_radius": np.array([0.08 if self.obstacle_visible else 0.0], np.float32),
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = np.array([[0.1, 0.1], [-0.1, 0.1], [-0.1, -0.1], [0.1, -0.1]])
        self.s_o = np.array(self.obstacle_start, dtype=float)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        from ibvs_geometry import point_interaction_matrix

        V = np.asarray(action, float) * self.twist_scale
        L = point_interaction_matrix(self.s[:, 0], self.s[:, 1], np.ones(4))
        Lo = point_interaction_matrix(self.s_o[0], self.s_o[1], 0.5)
        self.s = self.s + self.dt * (L @ V)
        self.s_o = self.s_o + self.dt * (Lo @ V + np.array([0.0, -self.obstacle_speed]))
        self.t += 1
        occluded = np.linalg.norm(self.s - self.s_o, axis=1) < 0.08
        if not self.obstacle_visible:
            occluded[:] = False
        return self._obs(), -1.0, False, self.t >= self.max_steps, {"occluded": occluded}


def test_wrapper_projects_and_reports():
    env = PrCBCSafetyWrapper(FakeIBVSEnv(), mode="cbc", gamma=2.0)
    env.reset(seed=0)
    obs, r, term, trunc, info = env.step(PUSH)
    s = info["safety"]
    for key in ("twist", "feasible", "intervened", "slack", "max_violation", "solve_time_s", "iterations", "mode"):
        assert key in s
    assert s["mode"] == "cbc" and s["feasible"]
    assert env.image_bounds == pytest.approx((-0.4, 0.4, -0.3, 0.3))


def test_wrapper_keeps_the_disc_clear_and_none_mode_does_not():
    # The twist metric: these fake envs keep every depth (and so the disc radius R/Z_o) fixed,
    # which the image metric, dodging partly along v_z, would exploit where the shield's model
    # says the disc shrinks; the image metric is judged on the real env's 3-D line of sight
    # (tests/test_safety_metric.py::test_wrapper_with_the_image_metric_runs_an_episode).
    rates = {}
    for mode in ("none", "cbc", "prcbc"):
        env = PrCBCSafetyWrapper(FakeIBVSEnv(max_steps=200), mode=mode, gamma=2.0, metric="twist")
        env.reset(seed=0)
        occ = 0
        for _ in range(200):
            _, _, term, trunc, info = env.step(PUSH)
            occ += bool(info["occluded"].any())
        rates[mode] = occ
    assert rates["none"] > 20, rates
    assert rates["cbc"] == 0 and rates["prcbc"] == 0, rates


def test_drift_protects_against_a_moving_obstacle():
    occ = {}
    for drift in (False, True):
        env = PrCBCSafetyWrapper(FakeIBVSEnv(obstacle_speed=0.5, max_steps=100), mode="cbc", gamma=1.0,
                                 obstacle_drift=drift)
        env.reset(seed=0)
        n = 0
        for _ in range(100):
            _, _, _, _, info = env.step(np.zeros(6, np.float32))
            n += bool(info["occluded"].any())
        occ[drift] = n
    assert occ[True] == 0 and occ[False] > 0, occ


def test_episode_statistics_and_penalty():
    env = PrCBCSafetyWrapper(FakeIBVSEnv(max_steps=30), mode="prcbc", gamma=2.0, penalty=0.5)
    env.reset(seed=0)
    rewards = []
    for _ in range(30):
        _, r, term, trunc, info = env.step(PUSH)
        rewards.append(r)
    assert trunc
    for k in EPISODE_INFO_KEYS:
        assert k in info
    assert info["safety_steps"] == 30
    assert 0 < info["safety_intervention_rate"] <= 1
    assert info["safety_mean_correction_norm"] > 0
    assert min(rewards) < -1.0  # the penalty applied on intervened steps


def test_monitor_info_keywords():
    from gymnasium.wrappers import RecordEpisodeStatistics  # noqa: F401  (gym's own monitor)

    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(PrCBCSafetyWrapper(FakeIBVSEnv(max_steps=10), mode="cbc"), info_keywords=EPISODE_INFO_KEYS)
    env.reset(seed=0)
    for _ in range(10):
        _, _, term, trunc, info = env.step(env.action_space.sample())
    assert "episode" in info and "safety_intervention_rate" in info


def test_pickle_and_subproc_vec_env():
    env = PrCBCSafetyWrapper(FakeIBVSEnv(), mode="prcbc_robust")
    env2 = pickle.loads(pickle.dumps(env))
    env2.reset(seed=1)
    env2.step(np.zeros(6, np.float32))
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import SubprocVecEnv

    venv = SubprocVecEnv([lambda: PrCBCSafetyWrapper(FakeIBVSEnv(), mode="prcbc") for _ in range(2)])
    try:
        venv.reset()
        _, _, _, infos = venv.step(np.zeros((2, 6), np.float32))
        assert all("safety" in i for i in infos)
    finally:
        venv.close()


def test_protocol_errors_are_clear():
    class NoContext(gym.Env):
        observation_space = spaces.Box(-1, 1, (1,))
        action_space = spaces.Box(-1, 1, (6,))

    with pytest.raises(ValueError, match="safety_context"):
        PrCBCSafetyWrapper(NoContext())
    with pytest.raises(ValueError, match="mode"):
        PrCBCSafetyWrapper(FakeIBVSEnv(), mode="magic")
    env = PrCBCSafetyWrapper(FakeIBVSEnv(), mode="cbc")
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step(np.array([np.nan, 0, 0, 0, 0, 0], np.float32))


@pytest.mark.parametrize(
    "bad", [0.5, np.array([0.5]), np.zeros((6, 1)), np.zeros((2, 3)), np.zeros(7), np.zeros((1, 6))],
    ids=["scalar", "(1,)", "(6,1)", "(2,3)", "(7,)", "(1,6)"],
)
def test_wrong_shaped_actions_raise_like_the_env(bad):
    """No broadcasting of a scalar or (1,) action, no reshaping of (6,1) or (2,3)."""
    env = PrCBCSafetyWrapper(FakeIBVSEnv(), mode="cbc")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(6,\)"):
        env.step(bad)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0, 0, np.inf, 0, 0, 0]))


@pytest.mark.parametrize("scale", [1e6, 1e12])
def test_out_of_range_actions_are_clipped_before_projection(scale):
    """A huge action is the clipped action: same twist, flagged, bounded correction."""
    results = {}
    for k in (1.0, scale):
        env = PrCBCSafetyWrapper(FakeIBVSEnv(max_steps=60), mode="prcbc", gamma=2.0, penalty=1.0)
        env.reset(seed=0)
        out = []
        for _ in range(60):
            _, r, _, _, info = env.step(k * PUSH)
            out.append((info["safety"]["twist"], info["safety"]["correction_norm"], r, info["safety"]["feasible"],
                        info["action_clipped"], info["safety"]["action_clipped"]))
        results[k] = out
    pairs = zip(results[1.0], results[scale], strict=True)
    for (t1, c1, r1, f1, clip1, sclip1), (t2, c2, r2, f2, clip2, sclip2) in pairs:
        assert not clip1 and not sclip1
        assert clip2 and sclip2
        np.testing.assert_array_equal(t2, t1)
        assert c2 == c1 and r2 == r1 and f2 == f1
        assert c2 <= 2.0 * np.sqrt(6.0)  # both actions lie in [-1, 1]^6


@pytest.mark.parametrize("mode", ["cbc", "prcbc", "prcbc_robust"])
def test_fov_barriers_hold_without_a_visible_obstacle(mode):
    """fov=True keeps the features in view even when no obstacle is in front."""
    right = np.array([-1.0, 0.0, 0.0, 0.0, 0.0, 0.0], np.float32)  # vx < 0: features move to +x
    env = PrCBCSafetyWrapper(FakeIBVSEnv(max_steps=200, obstacle_visible=False), mode=mode, gamma=2.0, fov=True)
    obs, _ = env.reset(seed=0)
    x_max = env.image_bounds[1]
    shift = env.filter.fov_shift
    worst = -np.inf
    n_intervened = 0
    for _ in range(200):
        obs, _, _, _, info = env.step(right)
        worst = max(worst, float(np.max(obs["features"][0::2])))
        n_intervened += info["safety"]["intervened"]
        assert info["safety"]["feasible"]
    assert worst <= x_max - shift + 1e-4, f"feature left the image: x = {worst:.4f} > {x_max - shift:.4f}"
    assert n_intervened > 0
    # without the FoV barriers the same actions push the features out
    env = PrCBCSafetyWrapper(FakeIBVSEnv(max_steps=200, obstacle_visible=False), mode=mode, gamma=2.0, fov=False)
    obs, _ = env.reset(seed=0)
    for _ in range(200):
        obs, _, _, _, info = env.step(right)
    assert np.max(obs["features"][0::2]) > x_max


class MarkerEnv(FakeIBVSEnv):
    """FakeIBVSEnv whose features are markers of radius 8 mm (an image-feature env)."""

    marker_radius_m = 0.008

    def safety_context(self):
        return {**super().safety_context(), "marker_radius_m": self.marker_radius_m}


@pytest.mark.parametrize("visible", [True, False])
def test_fov_bounds_are_inset_by_the_largest_marker_image_radius(visible):
    """With ``marker_radius_m`` in the context the FoV barriers keep every reported feature
    ``r_m / min Z`` inside the image (so the whole marker stays in view): the bounds the
    ImageState carries, and the features' excursion in the loop, on both shield paths."""
    right = np.array([-1.0, 0.0, 0.0, 0.0, 0.0, 0.0], np.float32)  # features move to +x
    env = PrCBCSafetyWrapper(MarkerEnv(max_steps=200, obstacle_visible=visible, obstacle_start=(-0.1, 0.3)),
                             mode="cbc", gamma=2.0, fov=True)
    obs, _ = env.reset(seed=0)
    inset = 0.008 / 1.0   # every depth is 1 m
    assert env.fov_bounds(obs["feature_depths"]) == pytest.approx((-0.4 + inset, 0.4 - inset, -0.3 + inset,
                                                                   0.3 - inset), abs=1e-15)
    assert env.fov_bounds(np.array([1.0, 0.5, 2.0, 1.0])) == pytest.approx(
        (-0.4 + 0.016, 0.4 - 0.016, -0.3 + 0.016, 0.3 - 0.016), abs=1e-15)   # the nearest marker sets it
    if visible:
        assert env.image_state(obs).image_bounds == pytest.approx(env.fov_bounds(obs["feature_depths"]), abs=1e-15)
    worst = -np.inf
    for _ in range(200):
        obs, _, _, _, info = env.step(right)
        worst = max(worst, float(np.max(obs["features"][0::2])))
    assert 0.4 - inset - 2e-3 < worst <= 0.4 - inset + 1e-4
    plain = PrCBCSafetyWrapper(FakeIBVSEnv(max_steps=200, obstacle_visible=visible, obstacle_start=(-0.1, 0.3)),
                               mode="cbc", gamma=2.0, fov=True)
    assert plain.marker_radius_m is None
    assert plain.fov_bounds(np.ones(4)) == plain.image_bounds


@pytest.mark.parametrize("bad", [0.0, -0.01, float("nan"), "8 mm"])
def test_a_bad_marker_radius_is_a_config_error(bad):
    env = MarkerEnv()
    env.marker_radius_m = bad
    with pytest.raises(ValueError, match="marker_radius_m"):
        PrCBCSafetyWrapper(env, mode="cbc")


def test_nan_obstacle_is_not_read_as_no_obstacle():
    class NaNObstacle(FakeIBVSEnv):
        def _obs(self):
            obs = super()._obs()
            obs["obstacle_depth"] = np.array([np.nan], np.float32)
            return obs

    env = PrCBCSafetyWrapper(NaNObstacle(), mode="cbc")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="obstacle_depth"):
        env.step(np.zeros(6, np.float32))


def test_kkt_residual_is_never_infinite():
    """Infeasible steps report a finite residual or NaN ("not applicable"), never inf."""
    # obstacle centred on feature 0 and a steep gain: the certificate cannot hold in the box
    env = PrCBCSafetyWrapper(FakeIBVSEnv(max_steps=20, obstacle_start=(0.1, 0.1)), mode="prcbc_robust", gamma=50.0)
    env.reset(seed=0)
    n_infeasible = 0
    for _ in range(20):
        _, _, _, _, info = env.step(np.zeros(6, np.float32))
        kkt = info["safety"]["kkt_residual"]
        n_infeasible += not info["safety"]["feasible"]
        assert not np.isinf(kkt), kkt
        if info["safety"]["feasible"]:
            assert np.isfinite(kkt)
    assert n_infeasible > 0


# ---------------------------------------------------------------------- the real env
def _occlusion_rate(mode, steps, seed=0, **kw):
    pytest.importorskip("occlusion_ibvs_env")
    import occlusion_ibvs_env  # noqa: F401  (registers the id)

    env = PrCBCSafetyWrapper(gym.make("OcclusionIBVS-v0"), mode=mode, **kw)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    occ = infeasible = 0
    for _ in range(steps):
        _, _, term, trunc, info = env.step(rng.uniform(-1, 1, 6).astype(np.float32))
        occ += bool(np.any(info["occluded"]))
        infeasible += int(not info["safety"]["feasible"])
        if term or trunc:
            env.reset()
    env.close()
    return occ / steps, infeasible


@pytest.mark.parametrize(
    "mode, kw",
    [
        ("prcbc", {}),  # the wrapper's defaults: gamma 3, cone radius, obstacle drift, FoV barriers
        ("prcbc_robust", {}),
    ],
)
def test_random_policy_in_the_loop(mode, kw):
    steps = 2000
    unshielded, _ = _occlusion_rate("none", steps)
    shielded, infeasible = _occlusion_rate(mode, steps, **kw)
    paper, _ = _occlusion_rate("prcbc", steps, gamma=3.0, fov=False, radius_model="disc", obstacle_drift=False)
    print(
        f"\n{mode} {kw}: occluded steps {100 * shielded:.2f}% (infeasible {infeasible}), "
        f"unshielded {100 * unshielded:.2f}%, paper-exact PrCBC (disc, no drift) {100 * paper:.2f}%"
    )
    assert shielded < 0.01, f"shielded occlusion rate {shielded:.4f} (unshielded {unshielded:.4f})"
    assert shielded <= unshielded / 5, f"shielded {shielded:.4f} not far below unshielded {unshielded:.4f}"


# ----------------------------------------------------------------------------- M obstacle slots


class FakeMultiEnv(gym.Env):
    """The protocol with ``n = 9`` features and ``M = 3`` obstacle slots (multi.md).

    Slot 0 starts 0.2 below feature 0 (the push moves it in), slot 1 sits left of the
    target, slot ``absent_slot`` (default 2) is absent (``absent_depth``, radius 0, centre
    (10, 10)) unless ``all_present``.
    Each obstacle drifts upwards at its own speed; ``obstacle_image_drifts()`` reports it.
    Ground truth ``occluded_pairs (n, M)`` uses the disc test.
    """

    metadata = {"render_modes": []}
    M = 3

    def __init__(self, max_steps=50, all_present=False, speeds=(0.0, 0.2, 0.0), visible=True, absent_slot=2,
                 absent_depth=0.0):
        n, M = 9, self.M
        self.observation_space = spaces.Dict(
            {
                "features": spaces.Box(-2, 2, (2 * n,), np.float32),
                "desired_features": spaces.Box(-2, 2, (2 * n,), np.float32),
                "feature_depths": spaces.Box(-10, 10, (n,), np.float32),
                "obstacle_center": spaces.Box(-10, 10, (2 * M,), np.float32),
                "obstacle_depth": spaces.Box(-10, 10, (M,), np.float32),
                "obstacle_radius": spaces.Box(0, 10, (M,), np.float32),
            }
        )
        self.action_space = spaces.Box(-1, 1, (6,), np.float32)
        self.twist_scale = np.array([0.2, 0.2, 0.2, 0.5, 0.5, 0.5])
        self.dt = 0.02
        self.max_steps = max_steps
        self.present = np.full(M, visible)
        self.present[absent_slot] = all_present and visible
        self.absent_depth = absent_depth  # an absent slot reads radius 0 and this depth
        self.speeds = np.array(speeds, float)
        self.Z_o = np.array([0.5, 0.6, 0.7])
        self.R_n = np.array([0.08, 0.06, 0.05])

    def safety_context(self):
        return {
            "focal_px": F, "principal_point": (320.0, 240.0), "image_size": (640, 480),
            "noise_std_px": 1.0, "twist_scale": self.twist_scale.copy(), "dt": self.dt,
        }

    def obstacle_image_drifts(self):
        sdot = np.zeros((self.M, 2))
        sdot[:, 1] = -self.speeds
        sdot[~self.present] = 0.0
        return sdot, np.zeros(self.M)

    def _obs(self):
        c = np.where(self.present[:, None], self.s_o, 10.0)
        return {
            "features": self.s.astype(np.float32).ravel(),
            "desired_features": np.zeros(18, np.float32),
            "feature_depths": np.ones(9, np.float32),
            "obstacle_center": c.astype(np.float32).ravel(),
            "obstacle_depth": np.where(self.present, self.Z_o, self.absent_depth).astype(np.float32),
            "obstacle_radius": np.where(self.present, self.R_n, 0.0).astype(np.float32),
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        g = np.array([-0.1, 0.0, 0.1])
        self.s = np.array([[x, y] for y in g[::-1] for x in g[::-1]])  # feature 0 at (0.1, 0.1)
        self.s_o = np.array([[0.1, 0.3], [-0.25, 0.0], [0.0, -0.2]])
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        from ibvs_geometry import point_interaction_matrix

        V = np.asarray(action, float) * self.twist_scale
        L = point_interaction_matrix(self.s[:, 0], self.s[:, 1], np.ones(9))
        Lo = point_interaction_matrix(self.s_o[:, 0], self.s_o[:, 1], self.Z_o)
        self.s = self.s + self.dt * (L @ V)
        self.s_o = self.s_o + self.dt * (Lo @ V - self.speeds[:, None] * np.array([0.0, 1.0]))
        self.t += 1
        d = np.linalg.norm(self.s[:, None, :] - self.s_o[None], axis=2)  # (n, M)
        pairs = (d < self.R_n[None]) & self.present[None]
        return self._obs(), -1.0, False, self.t >= self.max_steps, {"occluded_pairs": pairs,
                                                                   "occluded": pairs.any(1)}


def test_multi_slot_observation_gives_the_present_obstacles_in_slot_order():
    from safety import SafetyFilter

    base = FakeMultiEnv(speeds=(0.1, 0.2, 0.3))
    env = PrCBCSafetyWrapper(base, mode="cbc", gamma=2.0)
    obs, _ = env.reset(seed=0)
    st = env.image_state(obs)
    assert st.num_obstacles == 2 and st.num_features == 9  # slot 2 is absent
    np.testing.assert_allclose(st.obstacle_center, obs["obstacle_center"].reshape(3, 2)[:2])
    np.testing.assert_allclose(st.obstacle_depth, [0.5, 0.6], rtol=1e-6)
    np.testing.assert_allclose(st.obstacle_radius, [0.08 * 0.5, 0.06 * 0.6], rtol=1e-6)  # metric R = R_n Z_o
    np.testing.assert_allclose(st.obstacle_image_velocity, [[0.0, -0.1], [0.0, -0.2]])
    # the wrapper's step is the filter's projection of that state
    filt = SafetyFilter(mode="cbc", gamma=2.0, noise_std=1.0 / F, v_max=base.twist_scale, fov=True,
                        radius_model="cone", obstacle_drift=True)
    _, _, _, _, info = env.step(PUSH)
    np.testing.assert_array_equal(info["safety"]["twist"], filt.project(st, PUSH * base.twist_scale).twist)
    # all three present: three obstacles, the third's drift too
    env3 = PrCBCSafetyWrapper(FakeMultiEnv(all_present=True, speeds=(0.1, 0.2, 0.3)), mode="cbc")
    st3 = env3.image_state(env3.reset(seed=0)[0])
    assert st3.num_obstacles == 3
    np.testing.assert_allclose(st3.obstacle_image_velocity[2], [0.0, -0.3])
    # the middle slot absent, with a positive depth but radius 0: skipped, slots 0 and 2 kept
    env_m = PrCBCSafetyWrapper(FakeMultiEnv(absent_slot=1, absent_depth=0.7, speeds=(0.1, 0.2, 0.3)), mode="cbc")
    obs_m, _ = env_m.reset(seed=0)
    st_m = env_m.image_state(obs_m)
    assert st_m.num_obstacles == 2
    np.testing.assert_allclose(st_m.obstacle_center, obs_m["obstacle_center"].reshape(3, 2)[[0, 2]])
    np.testing.assert_allclose(st_m.obstacle_image_velocity, [[0.0, -0.1], [0.0, -0.3]])


def test_multi_slot_shield_keeps_every_disc_clear_and_none_does_not():
    occ = {}
    for mode in ("none", "cbc", "prcbc_robust"):
        env = PrCBCSafetyWrapper(FakeMultiEnv(max_steps=150, all_present=True), mode=mode, gamma=2.0,
                                 metric="twist")  # (fixed depths: test_wrapper_keeps_the_disc_clear...)
        env.reset(seed=0)
        pairs = np.zeros((9, 3), bool)
        for _ in range(150):
            _, _, _, trunc, info = env.step(PUSH)
            pairs |= info["occluded_pairs"]
        occ[mode] = pairs
    assert occ["none"][0, 0], "the push must bring feature 0 into obstacle 0 without a shield"
    assert not occ["cbc"].any() and not occ["prcbc_robust"].any(), occ


def test_no_present_slot_takes_the_fov_only_path():
    env = PrCBCSafetyWrapper(FakeMultiEnv(visible=False), mode="prcbc", gamma=2.0, fov=True)
    obs, _ = env.reset(seed=0)
    assert env.image_state(obs) is None
    _, _, _, _, info = env.step(np.array([1.0, 0, 0, 0, 0, 0], np.float32))
    assert info["safety"]["mode"] == "prcbc"
    env2 = PrCBCSafetyWrapper(FakeMultiEnv(visible=False), mode="prcbc", fov=False)
    env2.reset(seed=0)
    a = np.array([0.3, 0.1, 0, 0, 0, 0.2], np.float32)
    _, _, _, _, info = env2.step(a)
    assert not info["safety"]["intervened"]
    np.testing.assert_allclose(info["safety"]["twist"], a * env2.twist_scale)


def test_multi_slot_protocol_errors_name_the_sizes():
    from safety import InputError

    env = PrCBCSafetyWrapper(FakeMultiEnv(), mode="cbc")
    obs, _ = env.reset(seed=0)
    bad = dict(obs, obstacle_center=obs["obstacle_center"][:4])
    with pytest.raises(InputError, match=r"obstacle_center has 4 entries \(expected 2M\), obstacle_depth 3"):
        env.image_state(bad)
    bad = dict(obs, obstacle_radius=obs["obstacle_radius"][:2])
    with pytest.raises(InputError, match="obstacle_radius 2"):
        env.image_state(bad)

    class WrongDrifts(FakeMultiEnv):
        def obstacle_image_drifts(self):
            return np.zeros((2, 2)), np.zeros(2)

    env = PrCBCSafetyWrapper(WrongDrifts(), mode="cbc")
    obs, _ = env.reset(seed=0)
    with pytest.raises(InputError, match=r"obstacle_image_drifts\(\) must return"):
        env.image_state(obs)

    class OnlySingleDrift(FakeMultiEnv):
        def __getattribute__(self, name):
            if name == "obstacle_image_drifts":  # hide the M-slot method
                raise AttributeError(name)
            return super().__getattribute__(name)

        def obstacle_image_drift(self):
            return np.zeros(2), 0.0

    env = PrCBCSafetyWrapper(OnlySingleDrift(), mode="cbc")
    obs, _ = env.reset(seed=0)
    with pytest.raises(InputError, match="single-obstacle obstacle_image_drift"):
        env.image_state(obs)


def test_single_slot_env_with_the_m_slot_drift_method_is_unchanged():
    """An M = 1 env that provides obstacle_image_drifts() gives the same state as the old
    obstacle_image_drift() (the single-obstacle form)."""

    class Both(FakeIBVSEnv):
        def obstacle_image_drifts(self):
            sdot, rdot = self.obstacle_image_drift()
            return sdot[None], np.array([rdot])

    e_old = PrCBCSafetyWrapper(FakeIBVSEnv(obstacle_speed=0.3), mode="cbc")
    e_new = PrCBCSafetyWrapper(Both(obstacle_speed=0.3), mode="cbc")
    s_old = e_old.image_state(e_old.reset(seed=0)[0])
    s_new = e_new.image_state(e_new.reset(seed=0)[0])
    assert s_new.obstacle_center.shape == (2,) and isinstance(s_new.obstacle_depth, float)
    for name in ("obstacle_center", "obstacle_depth", "obstacle_radius", "obstacle_image_velocity",
                 "obstacle_radius_rate"):
        assert np.array_equal(getattr(s_old, name), getattr(s_new, name)), name
