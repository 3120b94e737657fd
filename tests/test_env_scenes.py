"""The registered scenes (issue 12): checkers, shapes, YAML restatements, and v0 unchanged."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401
from occlusion_ibvs_env import SCENE_IDS, EnvConfig
from occlusion_ibvs_env.scenes import SCENE_ENTRY_POINTS

ROOT = Path(__file__).resolve().parents[1]
#: scene id -> (n features, M obstacle slots)
SHAPES = {
    "OcclusionIBVS-v0": (4, 1),
    "OcclusionIBVS-Pass-v0": (4, 1),
    "OcclusionIBVS-Block-v0": (4, 1),
    "OcclusionIBVS-Fast-v0": (4, 1),
    "OcclusionIBVS-Multi-v0": (9, 3),
    "OcclusionIBVS-Random-v0": (4, 3),  # scene_seed 0: the 2x2 grid
    "OcclusionIBVS-Arm-v0": (4, 1),
}
YAML = {"OcclusionIBVS-Pass-v0": "pass", "OcclusionIBVS-Block-v0": "block", "OcclusionIBVS-Fast-v0": "fast",
        "OcclusionIBVS-Multi-v0": "multi", "OcclusionIBVS-Random-v0": "random", "OcclusionIBVS-Arm-v0": "arm"}


def test_scene_ids_are_registered_in_order():
    assert SCENE_IDS == ("OcclusionIBVS-v0", "OcclusionIBVS-Pass-v0", "OcclusionIBVS-Block-v0",
                         "OcclusionIBVS-Fast-v0", "OcclusionIBVS-Multi-v0", "OcclusionIBVS-Random-v0",
                         "OcclusionIBVS-Arm-v0")
    for sid in SCENE_IDS:
        assert gym.spec(sid).entry_point == SCENE_ENTRY_POINTS[sid]


@pytest.mark.parametrize("sid", SCENE_IDS)
def test_every_scene_passes_both_env_checkers(sid):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(sid)
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=True)
    env.close()


@pytest.mark.parametrize("sid", SCENE_IDS)
def test_observation_and_info_shapes_per_scene(sid):
    n, m = SHAPES[sid]
    env = gym.make(sid)
    u = env.unwrapped
    assert (u.n_features, u.n_obstacles) == (n, m)
    obs, info = env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs, _, _, _, info = env.step(rng.uniform(-0.3, 0.3, 6).astype(np.float32))
        assert env.observation_space.contains(obs)
        assert {k: v.shape for k, v in obs.items()} == {
            "features": (2 * n,), "desired_features": (2 * n,), "feature_depths": (n,),
            "obstacle_center": (2 * m,), "obstacle_depth": (m,), "obstacle_radius": (m,)}
        assert info["occluded"].shape == (n,) and info["occluded_pairs"].shape == (n, m)
        assert np.array_equal(info["occluded"], info["occluded_pairs"].any(axis=1))
        assert info["true_obstacle_centers"].shape == (m, 2)
        assert info["true_obstacle_center"] == tuple(info["true_obstacle_centers"][0])
        sdot, rdot = u.obstacle_image_drifts()
        assert sdot.shape == (m, 2) and rdot.shape == (m,)
    if m > 1:
        with pytest.raises(ValueError, match="obstacle_image_drifts"):
            u.obstacle_image_drift()
    env.close()


@pytest.mark.parametrize("sid", list(YAML))
def test_scene_yaml_restates_the_scene_overrides(sid):
    cls = gym.spec(sid).entry_point.split(":")[1]
    scene = getattr(occlusion_ibvs_env.scenes, cls)
    assert EnvConfig.from_yaml(ROOT / "configs" / "env" / f"{YAML[sid]}.yaml") == scene.default_config()
    assert scene.default_config() != EnvConfig()


def test_v0_rollouts_equal_main_before_issue_12():
    """Seeded rollouts recorded on main (d2daa2b) before the multi-obstacle change: every
    observation, reward, Dis, occlusion flag, obstacle centre and drift is equal: the flags
    exactly, the float64 values to 1e-12 relative, the float32 observation to 2 of its ulps.
    Not to the bit: the last bits of numpy's trigonometric kernels depend on the CPU's SIMD
    extensions (the file was recorded on an AVX-512 machine; an AVX2 one differs by an ulp),
    while any change of a formula moves these values by far more."""
    ref = json.loads((ROOT / "tests" / "data" / "v0_rollouts_main.json").read_text())

    def close(got, want, rtol, what):
        np.testing.assert_allclose(np.asarray(got, float), np.asarray(want, float), rtol=rtol, atol=1e-14,
                                   err_msg=str(what))

    for seed, rec in ref.items():
        env = gym.make("OcclusionIBVS-v0").unwrapped
        rng = np.random.default_rng(100 + int(seed))
        obs, info = env.reset(seed=int(seed))
        r = 0.0
        for t in range(len(rec["obs"])):
            if t > 0:
                obs, r, _, _, info = env.step(rng.uniform(-0.3, 0.3, 6).astype(np.float32))
            assert sorted(obs) == sorted(rec["obs"][t]), (seed, t)
            for k, v in obs.items():
                close(v.astype(float), rec["obs"][t][k], 2.0**-22, (seed, t, k))
            close(r, rec["reward"][t], 1e-12, (seed, t, "reward"))
            dis = info["min_distance_px"]
            want = rec["min_distance_px"][t]
            assert np.isfinite(dis) == (want is not None), (seed, t)
            if want is not None:
                close(dis, want, 1e-12, (seed, t, "Dis"))
            assert info["occluded"].astype(int).tolist() == rec["occluded"][t]
            close(info["true_obstacle_center"], rec["true_obstacle_center"][t], 1e-12, (seed, t, "centre"))
            sdot, rdot = env.obstacle_image_drift()
            close(sdot.tolist() + [rdot], rec["drift"][t], 1e-12, (seed, t, "drift"))
        env.close()


def _goal_pose_occlusion(sid, seed):
    """Steps at which the goal pose (held still, exact measurements) has an occluded feature."""
    env = gym.make(sid, noise_std_px=0.0).unwrapped
    goal = list(env.config.desired_joint_angles_deg)
    env.reset(seed=seed, options={"initial_joint_angles_deg": goal})
    steps = []
    for t in range(env.config.max_steps):
        _, _, term, _, info = env.step(np.zeros(6, np.float32))
        assert not term, info["failure"]
        if info["occluded"].any():
            steps.append(t)
    return steps, env.config.max_steps


def test_pass_scene_crosses_the_goal_lines_of_sight_once_and_leaves_the_goal_free():
    """Pass: the goal pose is occluded during the crossing for most seeds (here: all of 12), only
    inside one window that ends before 7 s, and free over the last 100 steps for every seed."""
    crossed = 0
    for seed in range(12):
        steps, total = _goal_pose_occlusion("OcclusionIBVS-Pass-v0", seed)
        crossed += bool(steps)
        assert not steps or max(steps) < 350  # gone after 7 s of 15
        assert all(t < total - 100 for t in steps)
    assert crossed >= 10


def test_block_scene_goal_and_start_are_free_and_the_sphere_is_static():
    for seed in range(8):
        steps, _ = _goal_pose_occlusion("OcclusionIBVS-Block-v0", seed)
        assert steps == []
        env = gym.make("OcclusionIBVS-Block-v0").unwrapped
        _, info = env.reset(seed=seed)
        assert not info["occluded"].any()
        p0 = env.obstacle.position.copy()
        env.step(np.ones(6, np.float32) * 0.2)
        np.testing.assert_array_equal(env.obstacle.position, p0)


def test_fast_and_multi_scenes_are_what_their_docstrings_say():
    fast = gym.make("OcclusionIBVS-Fast-v0").unwrapped
    speeds = []
    for seed in range(20):
        fast.reset(seed=seed)
        speeds.append(fast.obstacle.speed)
    assert 3 * 0.05 <= min(speeds) and max(speeds) <= 5 * 0.05
    multi = gym.make("OcclusionIBVS-Multi-v0").unwrapped
    assert multi.n_features == 9 and multi.n_obstacles == 3
    assert len({o.radius for o in multi.obstacles}) == 3


def _plain_ibvs_runs(sid, seeds):
    from ibvs_geometry import interaction_matrix_stack

    occluded, held = 0, 0
    for seed in range(seeds):
        env = gym.make(sid).unwrapped
        obs, _ = env.reset(seed=seed)
        hit, errs = False, []
        for _ in range(env.config.max_steps):
            s = obs["features"].reshape(-1, 2)
            L = interaction_matrix_stack(s, obs["feature_depths"])
            a = env.twist_to_action(-np.linalg.pinv(L) @ (obs["features"] - obs["desired_features"]))
            obs, _, term, _, info = env.step(a / max(1.0, float(np.abs(a).max())))
            hit |= bool(info["occluded"].any())
            errs.append(info["feature_error_px"])
            assert not term, info["failure"]
        occluded += hit
        held += max(errs[-50:]) <= 5.0
    return occluded, held


@pytest.mark.slow
@pytest.mark.parametrize("sid", ["OcclusionIBVS-Pass-v0", "OcclusionIBVS-Block-v0"])
def test_plain_ibvs_is_occluded_on_the_way_and_can_still_hold_the_goal(sid):
    """Unshielded IBVS: the scene's obstacle occludes its approach (or the goal) in most seeds, and
    held success stays possible once it has gone (Pass) / around it (Block). Measured: 10/10, 10/10."""
    occluded, held = _plain_ibvs_runs(sid, 10)
    assert occluded >= 8 and held >= 8


@pytest.mark.parametrize("sid", SCENE_IDS)
def test_rgb_array_works_for_every_scene(sid):
    env = gym.make(sid, render_mode="rgb_array")
    env.reset(seed=0)
    u = env.unwrapped
    for _ in range(2):
        img = env.render()
        assert img.shape == (u.camera.height, u.camera.width, 3) and img.dtype == np.uint8
        assert img.std() > 0  # not a blank frame
        env.step(np.zeros(6, np.float32))
    env.reset(seed=1)  # a new episode (Random: new target, new spheres) renders too
    assert env.render().shape == img.shape
    ext = u.render_external()
    assert ext.shape == (u.config.render_height, u.config.render_width, 3)
    env.close()


def _arm_scene_episode(space: str, seed: int) -> tuple[float, bool, int]:
    """IBVS behind ``prcbc_robust`` in ``space`` on the Arm scene (the evaluation's env and
    controller): ``(smallest arm-sphere clearance, collision, steps with a collision row binding)``."""
    from agents.evaluation import EvalConfig, run_episode

    cfg = EvalConfig(episodes=1, controller="ibvs", shield="prcbc_robust", env_id="OcclusionIBVS-Arm-v0",
                     space=space, seed=seed)
    row = run_episode(cfg, 0)["row"]
    return row["min_clearance_m"], row["arm_collision"], row["collision_active_steps"]


def test_arm_scene_sphere_reaches_the_arm_of_a_camera_space_shielded_episode():
    """The scene cannot silently become harmless: behind the camera-space shield (which has no
    collision barrier and does not see the sphere, behind its image plane) the sphere comes within
    a few cm of a capsule; measured: it hits the forearm at about step 110-160 (seeds 0-19).
    The sphere starts 0.6 m to the side, so the start pose itself is clear."""
    env = gym.make("OcclusionIBVS-Arm-v0").unwrapped
    _, info = env.reset(seed=3)
    assert info["min_clearance_m"] > 0.3
    depth = (np.linalg.inv(env.camera_pose) @ np.append(env.obstacle.position, 1.0))[2]
    assert env.obstacle.motion == "constant" and depth < env.obstacle.radius  # out of view, behind
    clearance, _, active = _arm_scene_episode("camera", 3)
    assert clearance < 0.03
    assert active == 0  # camera space has no collision family


def test_arm_scene_joint_space_shield_yields_with_its_collision_barriers():
    """The same episode behind the joint-space shield: a collision row binds on some steps and
    the arm never touches the sphere (clearance >= 0; the barrier's margin is 2 cm, measured
    about 2.1 cm closest). Fails if the barriers are dropped (the arm then hits it as above)."""
    clearance, collision, active = _arm_scene_episode("joint", 3)
    assert not collision and clearance > 0.0
    assert active > 0
