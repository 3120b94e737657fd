"""The native vector env (issue 15): each sub-env equals the single env over whole episodes.

References are independent of the batched code: the single env's numpy step
(``gym.make(id, step_backend="numpy").unwrapped``, stepped one by one with the same seeds and
actions; its default compiled step is this env's kernel, ``tests/test_env_compiled_step.py``),
Gymnasium's own ``SyncVectorEnv`` for the autoreset and seeding semantics, and central finite
differences for the kinematics.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import occlusion_ibvs_env  # noqa: F401
from occlusion_ibvs_env import ConfigError, EnvConfig, OcclusionIBVSEnv, OcclusionIBVSVectorEnv
from occlusion_ibvs_env.puma import Puma560
from occlusion_ibvs_env.vector import camera_kinematics_batch, check_vector_config

TOL = 1e-12
#: The reference single env: its numpy step (the default compiled step is the kernel under test).
REF = {"step_backend": "numpy"}


def make_vec(sid, n, **kw):
    return gym.make_vec(sid, num_envs=n, vectorization_mode="vector_entry_point", **kw)


def close(a, b):
    """``|a - b| <= 1e-12 max(1, |b|)`` elementwise (pixel quantities reach hundreds); exact for bools/strings."""
    a, b = np.asarray(a), np.asarray(b)
    if b.dtype == bool or b.dtype.kind in "OUS":
        return np.array_equal(a.astype(b.dtype), b)
    a, b = a.astype(float), b.astype(float)
    both_inf = np.isinf(a) & np.isinf(b) & (np.sign(a) == np.sign(b))
    with np.errstate(invalid="ignore"):  # inf - inf where both are inf (masked out)
        err = np.where(both_inf, 0.0, np.abs(a - b))
    return bool(np.all(err <= TOL * np.maximum(1.0, np.where(both_inf, 1.0, np.abs(b)))))


def centring_actions(obs):
    """A crude law that pans towards the desired features' centroid (``xdot = -v_x / Z``), so that
    small random actions on top keep the features in view for whole episodes."""
    err = (obs["features"] - obs["desired_features"]).reshape(len(obs["features"]), -1, 2).mean(axis=1)
    a = np.zeros((len(err), 6))
    a[:, 0], a[:, 1] = 2.0 * err[:, 0], 2.0 * err[:, 1]
    return a


def run_side_by_side(sid, n, seed, steps, rng_seed, action_scale, **kw):
    """Step the vector env and ``n`` single envs with the same actions; count the ends seen."""
    venv = make_vec(sid, n, **kw)
    singles = [gym.make(sid, **{**kw, **REF}).unwrapped for _ in range(n)]
    obs, info = venv.reset(seed=seed)
    for i, env in enumerate(singles):
        o, inf = env.reset(seed=seed + i)
        check_row(obs, info, i, o, inf, "reset")
    rng = np.random.default_rng(rng_seed)
    pending = np.zeros(n, dtype=bool)
    ends = {"terminated": 0, "truncated": 0, "arm_collision": 0, "mixed_batches": 0, "absent_slots": 0}
    for t in range(steps):
        actions = (centring_actions(obs) + rng.uniform(-action_scale, action_scale, (n, 6))).astype(np.float32)
        obs, reward, term, trunc, info = venv.step(actions)
        assert venv.observation_space.contains(obs)
        ends["absent_slots"] += int((obs["obstacle_depth"] <= 0).sum())
        sdot, rdot = venv.unwrapped.obstacle_image_drifts()
        for i, env in enumerate(singles):
            if pending[i]:
                o, inf = env.reset()
                r, te, tr = 0.0, False, False
            else:
                o, r, te, tr, inf = env.step(actions[i])
            check_row(obs, info, i, o, inf, f"step {t}")
            s1, r1 = env.obstacle_image_drifts()  # the spheres' own velocities, seen from the camera
            assert close(sdot[i], s1) and close(rdot[i], r1), (t, i)
            assert close(reward[i], r), (t, i, reward[i], r)
            assert (bool(term[i]), bool(trunc[i])) == (te, tr), (t, i)
            pending[i] = te or tr
            ends["terminated"] += te
            ends["truncated"] += tr
            ends["arm_collision"] += bool(te and inf["failure"] == "arm_collision")
        ends["mixed_batches"] += bool(term.any() and not term.all())  # a sub-env ended while others ran on
    venv.close()
    return ends


def check_row(obs, info, i, o, inf, where):
    for k, v in o.items():
        assert obs[k].dtype == v.dtype, (where, k)
        assert close(obs[k][i], v), (where, i, k, obs[k][i], v)
    assert set(inf) <= set(info), set(inf) - set(info)
    for k, v in inf.items():
        assert close(info[k][i], v), (where, i, k, info[k][i], v)
        assert info["_" + k][i]


@pytest.mark.parametrize("sid,n,seed,steps,scale,kw,expect", [
    # v0, short episodes: truncations and autoresets (the noise rewinding is exercised at each)
    ("OcclusionIBVS-v0", 3, 0, 200, 0.3, {"max_steps": 60}, "truncated"),
    # v0, default 400-step episodes with strong random actions: features leave the view
    # (terminations, then the generator is rewound to the single env's position)
    ("OcclusionIBVS-v0", 2, 11, 500, 3.0, {}, "terminated"),
    # 3 spheres, 9 features, a whole default 400-step episode and the start of the next
    ("OcclusionIBVS-Multi-v0", 2, 3, 420, 0.3, {}, "truncated"),
    # padded obstacle slots and per-episode targets; 9 features for scene_seed 2
    ("OcclusionIBVS-Random-v0", 3, 5, 200, 0.8, {"max_steps": 90, "scene_seed": 2}, "truncated"),
    ("OcclusionIBVS-Pass-v0", 2, 1, 120, 0.5, {"max_steps": 80}, "truncated"),
    ("OcclusionIBVS-Block-v0", 2, 2, 120, 0.5, {"max_steps": 80}, "truncated"),
    ("OcclusionIBVS-Fast-v0", 2, 4, 120, 0.5, {"max_steps": 80, "noise_std_px": 0.0}, "truncated"),
    # the scene's own sphere (constant motion, 0.2 m/s) sweeps through the arm 2-3 s in: each sub-env
    # ends on arm_collision at its own step, then autoresets
    ("OcclusionIBVS-Arm-v0", 2, 7, 250, 0.05, {}, "arm_collision"),
    # success ends the episode
    ("OcclusionIBVS-v0", 2, 6, 200, 0.05, {"terminate_on_success": True, "success_threshold_px": 100.0},
     "terminated"),
])
def test_each_sub_env_equals_the_single_env_over_whole_episodes(sid, n, seed, steps, scale, kw, expect):
    ends = run_side_by_side(sid, n, seed, steps, rng_seed=seed + 100, action_scale=scale, **kw)
    # the run crossed the episode ends it is meant to test, each sub-env at least once
    assert ends[expect] >= n, ends


@pytest.mark.parametrize("sid,n,seed,kw", [
    ("OcclusionIBVS-v0", 3, 5, {"max_steps": 90}),
    ("OcclusionIBVS-Multi-v0", 2, 3, {"max_steps": 120}),
    ("OcclusionIBVS-Random-v0", 2, 5, {"max_steps": 90, "scene_seed": 2}),
])
def test_out_of_view_spheres_read_absent_as_in_the_single_env(sid, n, seed, kw):
    """``obstacle_out_of_view="absent"``: the same slots go absent at the same steps (and come
    back), across truncations and autoresets."""
    ends = run_side_by_side(sid, n, seed, 260, rng_seed=seed + 100, action_scale=0.4,
                            obstacle_out_of_view="absent", **kw)
    assert ends["truncated"] >= n and ends["absent_slots"] > 0, ends


def _sphere_through_the_forearm(speed=0.1, gap=0.10):
    """Config fields of a sphere that sweeps (pingpong) through the forearm's middle at the start pose.

    It starts ``gap`` m clear of the forearm capsule, on a horizontal line perpendicular to it,
    so with the start jitter each sub-env's arm is hit at a different step, well before the
    camera is reached; geometry from the single env's :meth:`arm_state` at the nominal start.
    """
    env = gym.make("OcclusionIBVS-v0").unwrapped
    st = env.arm_state()["capsules"]  # the constructor's state: the nominal initial pose
    ell = st["names"].index("forearm")
    a, b = st["a"][ell], st["b"][ell]
    mid = 0.5 * (a + b)
    perp = np.cross(b - a, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp)
    R = env.config.obstacle_radius
    start = mid + perp * (st["radius"][ell] + R + gap)
    end = mid - perp * 0.3
    return {"obstacle_start": tuple(start), "obstacle_end": tuple(end), "obstacle_speed": speed,
            "obstacle_motion": "pingpong", "obstacle_start_jitter": 0.02, "obstacle_speed_jitter": 0.3}


def test_arm_collision_terminates_a_sub_env_mid_batch_like_the_single_env():
    """A sphere swept through the forearm: ``arm_collision`` ends sub-envs at different steps, the
    others run on, the ended ones autoreset; every row (clearances, cost, failure, reward) equals
    the single env's to 1e-12."""
    kw = {"max_steps": 150, **_sphere_through_the_forearm()}
    ends = run_side_by_side("OcclusionIBVS-v0", 3, 21, 260, rng_seed=7, action_scale=0.2, **kw)
    assert ends["arm_collision"] >= 3, ends  # the collision failure happened, in the single env too
    assert ends["mixed_batches"] >= 1, ends  # some sub-env terminated while another ran on


def test_arm_info_keys_shapes_and_dtypes_match_the_single_env():
    n = 2
    venv = make_vec("OcclusionIBVS-Multi-v0", n)
    env = gym.make("OcclusionIBVS-Multi-v0", **REF).unwrapped
    _, info = venv.reset(seed=0)
    _, inf = env.reset(seed=0)
    for k in ("collision", "min_clearance_m", "capsule_clearance_m", "joint_limit_margin_rad",
              "jacobian_sigma_min", "joint_limit_hit", "joint_rates", "commanded_joint_rates"):
        for where, got in (("reset", info), ("step", venv.step(np.zeros((n, 6), np.float32))[4])):
            v = np.asarray(inf[k])
            assert got[k].shape == (n, *v.shape), (where, k, got[k].shape, v.shape)
            assert got[k].dtype == (bool if v.dtype == bool else v.dtype), (where, k, got[k].dtype)
            assert got["_" + k].all(), (where, k)
    assert info["capsule_clearance_m"].shape == (n, 5, env.n_obstacles)
    venv.close()


def test_camera_inside_obstacle_is_reported_before_arm_collision_in_the_step():
    """A static sphere on the camera also touches the camera capsule: the step reports the earlier
    failure, ``camera_inside_obstacle``, with ``collision`` set, as the single env does."""
    n = 2
    venv = make_vec("OcclusionIBVS-v0", n, obstacle_start_jitter=0.0)
    env = gym.make("OcclusionIBVS-v0", obstacle_start_jitter=0.0, **REF).unwrapped
    env.reset(seed=0)
    opts = {"obstacle_start": tuple(env.camera_pose[:3, 3]), "obstacle_end": (9.0, 9.0, 9.0), "obstacle_speed": 0.0}
    venv.reset(seed=0, options=opts)
    env.reset(seed=0, options=opts)
    obs, r, term, trunc, info = venv.step(np.zeros((n, 6), np.float32))
    o, r0, te, tr, inf = env.step(np.zeros(6, np.float32))
    assert inf["collision"] and inf["failure"] == "camera_inside_obstacle"
    check_row(obs, info, 0, o, inf, "step")
    assert close(r[0], r0) and term[0] and not trunc[0]
    venv.close()


def test_sigma_min6_equals_lapack_including_near_singular_matrices():
    """The kernel's Jacobi ``sigma_min`` against numpy's SVD (LAPACK, independent): random matrices,
    nearly rank-deficient ones, and J_cam at and near the PUMA's wrist singularity (q5 = 0)."""
    from occlusion_ibvs_env._vector_kernels import sigma_min6

    rng = np.random.default_rng(3)
    mats = list(rng.normal(size=(200, 6, 6)))
    for eps in (1e-3, 1e-6, 1e-9, 0.0):
        M = rng.normal(size=(6, 6))
        M[:, 5] = M[:, 4] * (1.0 + eps) + eps * M[:, 3]
        mats.append(M)
    env = OcclusionIBVSEnv()
    q = np.tile(np.radians(env.config.initial_joint_angles_deg), (4, 1))
    q[:, 4] = (0.0, 1e-4, 1e-2, 0.3)
    J, _ = camera_kinematics_batch(q, env.camera.flange_to_camera)
    mats += list(J)
    scratch = np.empty((6, 6))
    for M in mats:
        ref = np.linalg.svd(M, compute_uv=False)[-1]
        got = sigma_min6(np.ascontiguousarray(M), scratch)
        assert abs(got - ref) <= 1e-13 * max(1.0, np.abs(M).max()), (got, ref)
    assert np.linalg.svd(J[0], compute_uv=False)[-1] < 1e-10  # the wrist singularity was reached


def test_joint_velocity_action_space_is_refused_with_a_clear_error():
    with pytest.raises(ConfigError, match="action_space"):
        make_vec("OcclusionIBVS-v0", 2, action_space="joint_velocity")


def test_matches_gymnasium_sync_vector_env_autoreset_and_seeding():
    """Gymnasium's own SyncVectorEnv over single envs: same seeds -> same batches, resets included."""
    n, kw = 3, {"max_steps": 25}
    ours = make_vec("OcclusionIBVS-Multi-v0", n, **kw)
    sync = gym.make_vec("OcclusionIBVS-Multi-v0", num_envs=n, vectorization_mode="sync", **kw)
    assert ours.metadata["autoreset_mode"] == sync.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    o1, i1 = ours.reset(seed=42)
    o2, i2 = sync.reset(seed=42)
    rng = np.random.default_rng(0)
    dones = 0
    for t in range(80):
        for k in o2:
            assert close(o1[k], o2[k]), (t, k)
        for k in ("feature_error_px", "occluded_pairs", "min_distance_px", "failure"):
            assert close(i1[k], np.stack(list(i2[k])) if i2[k].dtype == object and k != "failure" else i2[k]), (t, k)
        a = rng.uniform(-0.4, 0.4, (n, 6)).astype(np.float32)
        o1, r1, te1, tr1, i1 = ours.step(a)
        o2, r2, te2, tr2, i2 = sync.step(a)
        assert close(r1, r2) and np.array_equal(te1, te2) and np.array_equal(tr1, tr2), t
        dones += int((te1 | tr1).sum())
    assert dones >= n  # the 25-step episodes were reset (next step) at least once each
    ours.close()
    sync.close()


def test_next_step_autoreset_ignores_the_action_and_returns_the_reset():
    venv = make_vec("OcclusionIBVS-v0", 2, max_steps=5)
    single = gym.make("OcclusionIBVS-v0", max_steps=5, **REF).unwrapped
    venv.reset(seed=9)
    single.reset(seed=9)
    a = np.full((2, 6), 0.2, dtype=np.float32)
    for _ in range(5):
        _, _, term, trunc, _ = venv.step(a)
        single.step(a[0])
    assert trunc.all() and not term.any()
    a_nan = a.copy()
    a_nan[:] = np.nan  # the resetting sub-envs' actions are not used (not even checked)
    obs, reward, term, trunc, info = venv.step(a_nan)
    o, inf = single.reset()
    assert np.array_equal(reward, [0.0, 0.0]) and not term.any() and not trunc.any()
    assert close(obs["features"][0], o["features"]) and close(info["feature_error_px"][0], inf["feature_error_px"])
    assert info["reward_error"][0] == 0.0  # the reset's info (reward terms zero)
    assert "final_obs" not in info and "final_info" not in info


def test_partial_reset_with_reset_mask():
    venv = make_vec("OcclusionIBVS-v0", 3)
    singles = [gym.make("OcclusionIBVS-v0", **REF).unwrapped for _ in range(3)]
    venv.reset(seed=1)
    for i, e in enumerate(singles):
        e.reset(seed=1 + i)
    a = np.full((3, 6), 0.1, dtype=np.float32)
    for _ in range(7):
        obs_before, *_ = venv.step(a)
        for i, e in enumerate(singles):
            e.step(a[i])
    mask = np.array([False, True, False])
    obs, info = venv.reset(options={"reset_mask": mask})
    assert np.array_equal(info["_feature_error_px"], mask)
    o1, _ = singles[1].reset()
    assert close(obs["features"][1], o1["features"])
    assert np.array_equal(obs["features"][0], obs_before["features"][0])
    obs, *_ = venv.step(a)
    for i, e in enumerate(singles):
        o, *_ = e.step(a[i])
        assert close(obs["features"][i], o["features"]), i


def test_spaces_metadata_and_registration():
    for sid in occlusion_ibvs_env.SCENE_IDS:
        venv = make_vec(sid, 4)
        single = gym.make(sid).unwrapped
        assert isinstance(venv.unwrapped, OcclusionIBVSVectorEnv)
        assert venv.num_envs == 4
        assert venv.single_observation_space == single.observation_space
        assert venv.single_action_space == single.action_space
        assert venv.action_space.shape == (4, 6)
        assert type(single) is venv.unwrapped.env_class
        obs, info = venv.reset(seed=0)
        assert venv.observation_space.contains(obs)
        obs, *_ = venv.step(venv.action_space.sample())
        assert venv.observation_space.contains(obs)
        venv.close()


def test_noise_of_an_episode_drawn_at_once_is_the_per_step_stream():
    """The claim the noise buffer rests on: one (T, d) draw equals T draws of d."""
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    block = a.normal(0.0, 0.004, (50, 10))
    rows = np.array([b.normal(0.0, 0.004, 10) for _ in range(50)])
    assert np.array_equal(block, rows)
    assert a.normal() == b.normal()


def test_batched_kinematics_equal_the_single_arm_and_finite_differences():
    rng = np.random.default_rng(0)
    flange = OcclusionIBVSEnv().camera.flange_to_camera
    robot = Puma560(flange)
    q = rng.uniform(-2.0, 2.0, (5, 6))
    J, T = camera_kinematics_batch(q, flange)
    h = 1e-6
    for i in range(5):
        J1, T1 = robot.camera_jacobian(q[i])
        assert np.allclose(J[i], J1, rtol=0, atol=1e-13) and np.allclose(T[i], T1, rtol=0, atol=1e-13)
        R = T[i][:3, :3]
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = h
            _, Tp = camera_kinematics_batch(q[i:i + 1] + dq, flange)
            _, Tm = camera_kinematics_batch(q[i:i + 1] - dq, flange)
            v = R.T @ (Tp[0][:3, 3] - Tm[0][:3, 3]) / (2 * h)
            W = R.T @ (Tp[0][:3, :3] - Tm[0][:3, :3]) / (2 * h)  # skew(w) in the camera frame
            w = np.array([W[2, 1], W[0, 2], W[1, 0]])
            assert np.allclose(J[i][:3, j], v, atol=1e-7) and np.allclose(J[i][3:, j], w, atol=1e-7), (i, j)


def test_bad_actions_and_settings_raise_clear_errors():
    venv = make_vec("OcclusionIBVS-v0", 2)
    with pytest.raises(RuntimeError, match="before reset"):
        venv.step(np.zeros((2, 6)))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2, 6\)"):
        venv.step(np.zeros(6))
    bad = np.zeros((2, 6))
    bad[1, 3] = np.inf
    with pytest.raises(ValueError, match=r"actions\[1\]"):
        venv.step(bad)
    with pytest.raises(ValueError, match="num_envs"):
        venv.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="reset_mask"):
        venv.reset(options={"reset_mask": np.zeros(2, dtype=bool)})
    with pytest.raises(ConfigError, match="num_envs"):
        make_vec("OcclusionIBVS-v0", 0)
    with pytest.raises(ConfigError, match="render_mode"):
        make_vec("OcclusionIBVS-v0", 2, render_mode="rgb_array")
    with pytest.raises(ConfigError, match="noise_std_px"):
        make_vec("OcclusionIBVS-v0", 2, noise_std_px=-1.0)  # the single env's own checks


def test_configs_and_scenes_it_does_not_implement_are_refused():
    Extended = dataclasses.make_dataclass("Extended", [("action_space", str, dataclasses.field(default="twist"))],
                                          bases=(EnvConfig,), frozen=True)
    check_vector_config(Extended(), OcclusionIBVSEnv)  # the default of a new field is fine
    with pytest.raises(ConfigError, match="action_space.*joint_velocity"):
        check_vector_config(Extended(action_space="joint_velocity"), OcclusionIBVSEnv)

    class OwnStep(OcclusionIBVSEnv):
        def step(self, action):
            return super().step(action)

    with pytest.raises(ConfigError, match="OwnStep.step"):
        OcclusionIBVSVectorEnv(2, env_class=OwnStep)
