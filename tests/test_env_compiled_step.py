"""The single env's compiled step (``EnvConfig.step_backend``) against its numpy step.

The reference is the same env class with ``step_backend="numpy"`` (numpy and LAPACK, the code
the kernel was written from), stepped with the same seeds and actions: every observation,
reward, termination, truncation and info value, and the state that the shield and the
renderer read afterwards (``arm_state``, ``obstacle_image_drifts``, the camera pose), agree
to ``1e-12`` (relative above 1) over whole episodes, with the same Python types, and the
generators stay in step (the same draws).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401
from occlusion_ibvs_env import ConfigError

TOL = 1e-12


def close(a, b):
    """``|a - b| <= 1e-12 max(1, |b|)`` elementwise; exact for bools and strings."""
    a, b = np.asarray(a), np.asarray(b)
    if b.dtype == bool or b.dtype.kind in "OUS":
        return a.shape == b.shape and np.array_equal(a, b)
    if a.shape != b.shape:
        return False
    a, b = a.astype(float), b.astype(float)
    both_inf = np.isinf(a) & np.isinf(b) & (np.sign(a) == np.sign(b))
    with np.errstate(invalid="ignore"):
        err = np.where(both_inf, 0.0, np.abs(a - b))
    return bool(np.all(err <= TOL * np.maximum(1.0, np.where(both_inf, 1.0, np.abs(b)))))


def same_value(got, want, where):
    """Same Python/numpy type, dtype and shape, values within :func:`close`."""
    assert type(got) is type(want), (where, type(got), type(want))
    if isinstance(want, np.ndarray):
        assert got.dtype == want.dtype and got.shape == want.shape, (where, got.dtype, want.dtype)
    if isinstance(want, tuple):
        assert len(got) == len(want), where
        for g, w in zip(got, want, strict=True):
            same_value(g, w, where)
        return
    assert close(got, want), (where, got, want)


def same_arm_state(got, want, where):
    for k, w in want.items():
        if isinstance(w, dict):
            same_arm_state(got[k], w, f"{where}/{k}")
        elif isinstance(w, list):
            assert got[k] == w, (where, k)
        else:
            same_value(got[k], w, f"{where}/{k}")


def pair(sid, **kw):
    fast = gym.make(sid, **kw).unwrapped
    ref = gym.make(sid, step_backend="numpy", **kw).unwrapped
    assert (fast.step_backend, ref.step_backend) == ("compiled", "numpy")
    return fast, ref


def step_both(fast, ref, action, steps, info_key, where=()):
    """Step both backends ``steps`` times with ``action``: every observation key, the reward
    and ``info[info_key]`` must agree at each step. Returns the numpy step's last
    ``(observation, info)``."""
    for t in range(steps):
        o1, r1, *_, i1 = fast.step(action)
        o0, r0, *_, i0 = ref.step(action)
        for key in o0:
            assert close(o1[key], o0[key]), (*where, t, key)
        assert close(r1, r0) and close(i1[info_key], i0[info_key]), (*where, t)
    return o0, i0


def centring_action(obs):
    """Pans towards the desired features' centroid, so that random actions on top keep the
    pattern in view for long stretches."""
    err = (obs["features"] - obs["desired_features"]).reshape(-1, 2).mean(axis=0)
    return np.array([2.0 * err[0], 2.0 * err[1], 0.0, 0.0, 0.0, 0.0])


def run_pair(sid, seed, steps, scale, kw, check_state_every=1):
    """Step both backends with the same actions; return the episode ends and failures seen."""
    fast, ref = pair(sid, **kw)
    o1, i1 = fast.reset(seed=seed)
    o0, i0 = ref.reset(seed=seed)
    rng = np.random.default_rng(seed + 1000)
    seen = {"terminated": 0, "truncated": 0, "clipped": 0, "clamped": 0, "failures": set()}
    for t in range(steps):
        # float32 actions, some outside [-1, 1] (the kernel clips and flags them)
        a = (centring_action(o0) + rng.uniform(-scale, scale, 6)).astype(np.float32)
        o1, r1, te1, tr1, i1 = fast.step(a)
        o0, r0, te0, tr0, i0 = ref.step(a)
        where = f"{sid} step {t}"
        assert set(o1) == set(o0) and set(i1) == set(i0), where
        for k in o0:
            same_value(o1[k], o0[k], f"{where} obs {k}")
        for k in i0:
            same_value(i1[k], i0[k], f"{where} info {k}")
        same_value(r1, r0, f"{where} reward")
        assert (te1, tr1) == (te0, tr0), where
        if t % check_state_every == 0:
            same_arm_state(fast.arm_state(), ref.arm_state(), where)
            for g, w in zip(fast.obstacle_image_drifts(), ref.obstacle_image_drifts(), strict=True):
                assert close(g, w), where
            assert close(fast.camera_pose, ref.camera_pose), where
        seen["clipped"] += i0["action_clipped"]
        seen["clamped"] += i0["twist_clamped"]
        if i0["failure"]:
            seen["failures"].add(i0["failure"])
        if te0 or tr0:
            seen["terminated"] += te0
            seen["truncated"] += tr0
            o1, i1 = fast.reset()
            o0, i0 = ref.reset()
            for k in o0:
                same_value(o1[k], o0[k], f"{where} reset obs {k}")
    # the same draws: the generators are in the same state at the end
    assert fast.np_random.bit_generator.state == ref.np_random.bit_generator.state
    return seen


@pytest.mark.parametrize("sid,seed,steps,scale,kw,expect", [
    # short episodes: truncations and resets
    ("OcclusionIBVS-v0", 0, 200, 0.4, {"max_steps": 60}, "truncated"),
    # strong random actions: features leave the view, twists are clipped and clamped
    ("OcclusionIBVS-v0", 11, 300, 3.0, {}, "terminated"),
    # 3 spheres, 9 features, a whole default episode
    ("OcclusionIBVS-Multi-v0", 3, 405, 0.3, {}, "truncated"),
    # padded obstacle slots and per-episode targets
    ("OcclusionIBVS-Random-v0", 5, 200, 0.8, {"max_steps": 90, "scene_seed": 2}, "truncated"),
    ("OcclusionIBVS-Pass-v0", 1, 120, 0.5, {"max_steps": 80}, "truncated"),
    ("OcclusionIBVS-Block-v0", 2, 120, 0.5, {"max_steps": 80}, "truncated"),
    ("OcclusionIBVS-Fast-v0", 4, 120, 0.5, {"max_steps": 80, "noise_std_px": 0.0}, "truncated"),
    # the scene's sphere sweeps through the arm: arm_collision ends the episodes
    ("OcclusionIBVS-Arm-v0", 7, 250, 0.05, {}, "arm_collision"),
    # success ends the episode
    ("OcclusionIBVS-v0", 6, 150, 0.05, {"terminate_on_success": True, "success_threshold_px": 100.0},
     "terminated"),
    # spheres out of the image read as absent slots
    ("OcclusionIBVS-Multi-v0", 3, 200, 0.4, {"max_steps": 120, "obstacle_out_of_view": "absent"}, "truncated"),
])
def test_compiled_step_equals_the_numpy_step_over_whole_episodes(sid, seed, steps, scale, kw, expect):
    seen = run_pair(sid, seed, steps, scale, kw, check_state_every=1 if steps <= 200 else 7)
    if expect == "arm_collision":
        assert "arm_collision" in seen["failures"], seen
    else:
        assert seen[expect] >= 1, seen
    if scale >= 3.0:
        assert seen["clipped"] > 0 and seen["clamped"] > 0, seen


def test_absent_slots_are_read_by_the_compiled_step():
    """``obstacle_out_of_view="absent"``: the compiled step hides the same slots (a case that
    does hide some: the run above must not pass by never exercising it)."""
    fast, ref = pair("OcclusionIBVS-Multi-v0", max_steps=120, obstacle_out_of_view="absent")
    fast.reset(seed=3)
    ref.reset(seed=3)
    hidden = 0
    for _ in range(120):
        o1, *_ = fast.step(np.zeros(6, np.float32))
        o0, *_ = ref.step(np.zeros(6, np.float32))
        assert close(o1["obstacle_radius"], o0["obstacle_radius"])
        hidden += int((o0["obstacle_depth"] == 0).sum())
    assert hidden > 0


def test_state_set_from_outside_is_what_the_compiled_step_advances():
    """A camera put somewhere by hand (``_q`` and ``_set_kinematics``, as agents.liveness does) and
    a sphere moved by rebinding its position: the next compiled step starts from them. (A
    ``constant`` sphere, which moves on from wherever it is; a ``pingpong`` one recomputes its
    position from its path on every step, in both steps.)"""
    fast, ref = pair("OcclusionIBVS-v0", obstacle_motion="constant")
    for env in (fast, ref):
        env.reset(seed=4)
        for _ in range(5):
            env.step(np.full(6, 0.1, np.float32))
        env._q = env._q_desired.copy()
        env._set_kinematics(env._q)
        env.obstacles[0].position = env.camera_pose[:3, 3] + env.camera_pose[:3, 2] * 0.3
    def run(steps):
        return step_both(fast, ref, np.zeros(6, np.float32), steps, "true_obstacle_centers")

    assert run(30)[1]["feature_error_px"] < 1.0  # it started at the goal
    # now only the sphere is moved (the arm is left alone): its new position is read too
    for env in (fast, ref):
        env.obstacles[0].position = env.obstacles[0].position + np.array([0.0, 0.05, 0.0])
    poked = ref.obstacles[0].position.copy()
    run(5)
    assert 0 < np.linalg.norm(ref.obstacles[0].position - poked) < 0.01  # it moved on from there


@pytest.mark.parametrize("poke", ["radius", "in_place_static", "in_place_constant", "speed", "target", "absent"])
def test_public_state_changed_between_steps_is_read_by_the_compiled_step(poke):
    """Public state changed by hand between two steps, the way a script or a wrapper would:
    a sphere resized, a parked (``static``) or drifting (``constant``) sphere moved with ``+=``
    (in place), a sphere stopped, the target points rebound, a slot marked absent. The
    compiled step must read it as the numpy step does (it once kept its own copy of the
    radius and of in-place-edited positions: a silently different episode)."""
    kw = {"in_place_static": dict(obstacle_motion="static", obstacle_speed=0.0),
          "in_place_constant": dict(obstacle_motion="constant")}.get(poke, {})
    fast, ref = pair("OcclusionIBVS-v0", **kw)
    for env in (fast, ref):
        env.reset(seed=2)
        for _ in range(4):
            env.step(np.full(6, 0.05, np.float32))
        o = env.obstacles[0]
        if poke == "radius":
            o.radius = 2.5 * o.radius
        elif poke.startswith("in_place"):
            o.position += np.array([0.0, 0.03, 0.0])
        elif poke == "speed":
            o.speed, o.velocity = 0.0, np.zeros(3)
        elif poke == "target":
            env.target_world = env.target_world + np.array([0.0, 0.02, 0.0])
        else:
            env.obstacle_present = np.zeros(env.n_obstacles, dtype=bool)
    step_both(fast, ref, np.full(6, 0.05, np.float32), 6, "min_distance_px", (poke,))


def test_step_backend_resolution_and_errors():
    assert gym.make("OcclusionIBVS-v0").unwrapped.step_backend == "compiled"
    assert gym.make("OcclusionIBVS-v0", step_backend="numpy").unwrapped.step_backend == "numpy"
    # configs the kernel does not implement run the numpy step under "auto"
    assert gym.make("OcclusionIBVS-v0", action_space="joint_velocity").unwrapped.step_backend == "numpy"
    assert gym.make("OcclusionIBVS-v0", obstacle_drift="estimated").unwrapped.step_backend == "numpy"
    with pytest.raises(ConfigError, match="step_backend = 'compiled'.*action_space") as err:
        gym.make("OcclusionIBVS-v0", action_space="joint_velocity", step_backend="compiled")
    assert err.value.field == "step_backend"
    with pytest.raises(ConfigError, match="step_backend"):
        gym.make("OcclusionIBVS-v0", step_backend="fast")


@pytest.mark.parametrize("bad", [np.array([np.nan, 0, 0, 0, 0, 0]), np.array([0, 0, np.inf, 0, 0, 0])])
def test_bad_actions_raise_in_the_compiled_step_without_moving(bad):
    env = gym.make("OcclusionIBVS-v0").unwrapped
    env.reset(seed=0)
    q = env.joint_angles
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(bad)
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        env.step(np.zeros(5))
    assert np.array_equal(env.joint_angles, q)


def test_camera_render_after_compiled_steps_matches_the_numpy_step():
    fast = gym.make("OcclusionIBVS-v0", render_mode="rgb_array").unwrapped
    ref = gym.make("OcclusionIBVS-v0", render_mode="rgb_array", step_backend="numpy").unwrapped
    for env in (fast, ref):
        env.reset(seed=2)
        for _ in range(40):
            env.step(np.array([0.3, -0.2, 0.0, 0.1, 0.0, 0.0], np.float32))
    img1, img0 = fast.render(), ref.render()
    assert img1.shape == img0.shape
    # the same frame up to a rare pixel at an edge (poses equal to 1e-12, float32 rendering)
    assert np.mean(np.any(img1 != img0, axis=-1)) < 1e-3
    fast.close()
    ref.close()


def test_reset_options_are_loaded_into_the_compiled_step():
    """A reset that places the start pose and the spheres (``reset(options=...)``, radius and motion
    included) starts the compiled step from them, episode after episode."""
    fast, ref = pair("OcclusionIBVS-Multi-v0")
    base = [dict(radius=r, start=(0.95, 0.1 - 0.1 * k, 0.6), end=(0.95, -0.3, 0.7), speed=0.05 * (k + 1),
                 motion=m) for k, (r, m) in enumerate(((0.02, "pingpong"), (0.035, "constant"), (0.03, "static")))]
    for episode, opts in enumerate(({"obstacles": base},
                                    {"obstacles": base[::-1], "initial_joint_angles_deg": (-5, 57, -215, -8, 71, 32)})):
        fast.reset(seed=episode, options=opts)
        ref.reset(seed=episode, options=opts)
        o0, _ = step_both(fast, ref, np.full(6, 0.05, np.float32), 40, "capsule_clearance_m", (episode,))
        # the options took effect: R_n Z_o is each placed sphere's radius (float32 observations)
        assert np.allclose(o0["obstacle_radius"] * o0["obstacle_depth"], [oc["radius"] for oc in opts["obstacles"]],
                           rtol=1e-5)


def _placed(sid="OcclusionIBVS-v0", seed=3, where=None):
    """Both backends reset on ``seed`` with one static sphere put at ``where(env)`` (a function of
    the reset state, which the placement does not change: the start pose is drawn first)."""
    fast, ref = pair(sid, obstacle_motion="static", obstacle_start_jitter=0.0)
    ref.reset(seed=seed)
    point = tuple(float(x) for x in where(ref))
    opts = {"obstacle_start": point, "obstacle_end": (point[0], point[1] + 0.1, point[2])}
    for env in (fast, ref):
        env.reset(seed=seed, options=opts)
    return fast, ref


def test_a_sphere_beyond_a_feature_does_not_occlude_it():
    """The occlusion test is the segment camera -> feature, not the ray: a sphere centred on the
    line of sight 10 cm *behind* feature 0 blocks the ray but not the segment."""
    def behind_feature(env):
        c, p = env.camera_pose[:3, 3], env.target_world[0]
        u = (p - c) / np.linalg.norm(p - c)
        return p + 0.10 * u

    fast, ref = _placed(where=behind_feature)
    R = ref.obstacles[0].radius
    assert 0.10 > R  # the segment stays clear, the ray would pass through the centre
    for _ in range(3):
        _, _, *_, i1 = fast.step(np.zeros(6, np.float32))
        _, _, *_, i0 = ref.step(np.zeros(6, np.float32))
        assert not i0["occluded"].any() and not i1["occluded"].any()
        assert close(i1["min_distance_px"], i0["min_distance_px"])


def test_the_camera_inside_a_sphere_off_its_centre_is_reported():
    """The camera 0.7 R from a sphere's centre is inside it: ``camera_inside_obstacle``."""
    def near_camera(env):
        T = env.camera_pose
        return T[:3, 3] - 0.7 * env.config.obstacle_radius * T[:3, 2]

    fast, ref = _placed(where=near_camera)
    _, _, te1, _, i1 = fast.step(np.zeros(6, np.float32))
    _, _, te0, _, i0 = ref.step(np.zeros(6, np.float32))
    assert i0["failure"] == i1["failure"] == "camera_inside_obstacle" and te0 and te1
