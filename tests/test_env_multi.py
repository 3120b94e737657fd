"""n features and M obstacles (issue 12): ground truth per pair, drifts, padding, failures, options.

Every check here recomputes its quantity from the world-frame scene (camera pose, target
points, sphere positions), not from the env's camera-frame arrays, so a wrong frame, a
slot mix-up or a dropped obstacle goes red.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401
from occlusion_ibvs_env import ConfigError, EnvConfig, ObstacleConfig, OcclusionIBVSEnv

from _env_helpers import ibvs_action

OBSTACLE_BOUND = 10.0


def brute_force_occluded(cam_centre, points, centre, radius, samples=4001):
    """``(occluded (n,), margin (n,))`` by sampling each segment camera -> point densely.

    ``margin`` is ``min_t ||c + t (p - c) - C|| - R`` over the samples; the sampling step
    bounds its error by half the segment length over ``samples - 1``.
    """
    t = np.linspace(0.0, 1.0, samples)[:, None]
    occ, margin = [], []
    for p in points:
        seg = cam_centre + t * (p - cam_centre)
        d = np.sqrt(((seg - centre) ** 2).sum(axis=1)).min() - radius
        occ.append(d < 0.0)
        margin.append(d)
    return np.array(occ), np.array(margin)


@pytest.mark.parametrize("sid,seed", [("OcclusionIBVS-Multi-v0", 0), ("OcclusionIBVS-Random-v0", 5)])
def test_occluded_pairs_match_a_brute_force_3d_test(sid, seed):
    """Each (feature, obstacle) pair against dense samples of the world-frame line of sight."""
    env = gym.make(sid, noise_std_px=0.0).unwrapped
    obs, info = env.reset(seed=seed)
    seen_true = seen_false = 0
    for t in range(400):
        if t % 8 == 0:
            c = env.camera_pose[:3, 3]
            resolution = np.linalg.norm(env.target_world - c, axis=1).max() / 4000
            for k, sphere in enumerate(env.obstacles):
                if not env.obstacle_present[k]:
                    assert not info["occluded_pairs"][:, k].any()
                    continue
                occ, margin = brute_force_occluded(c, env.target_world, sphere.position, sphere.radius)
                sure = np.abs(margin) > resolution
                np.testing.assert_array_equal(info["occluded_pairs"][sure, k], occ[sure], err_msg=f"t={t} k={k}")
                seen_true += int(occ[sure].sum())
                seen_false += int((~occ[sure]).sum())
            np.testing.assert_array_equal(info["occluded"], info["occluded_pairs"].any(axis=1))
        obs, _, term, _, info = env.step(ibvs_action(env, obs))
        if term:
            break
    assert seen_true > 0 and seen_false > 0  # both outcomes were checked


def _project(T, p):
    C = (p - T[:3, 3]) @ T[:3, :3]
    return C[:2] / C[2], C[2]


def test_drifts_of_each_obstacle_match_finite_differences():
    """``obstacle_image_drifts()``: central differences in time of each sphere's projected centre and
    ``R / Z`` with the camera held still and the sphere moving at its own velocity."""
    env = gym.make("OcclusionIBVS-Multi-v0").unwrapped
    obs, _ = env.reset(seed=2)
    rng = np.random.default_rng(0)
    checked = 0
    for step in range(60):
        obs, *_ = env.step(rng.uniform(-0.4, 0.4, 6).astype(np.float32))
        if step % 10:
            continue
        sdot, rdot = env.obstacle_image_drifts()
        T = env.camera_pose
        for k, sphere in enumerate(env.obstacles):
            h = 1e-6
            (s_p, Z_p), (s_m, Z_m) = (_project(T, sphere.position + sgn * h * sphere.velocity) for sgn in (1, -1))
            if min(Z_p, Z_m) <= 1e-3:
                np.testing.assert_array_equal(sdot[k], 0.0)
                continue
            np.testing.assert_allclose(sdot[k], (s_p - s_m) / (2 * h), rtol=1e-5, atol=1e-9)
            assert rdot[k] == pytest.approx((sphere.radius / Z_p - sphere.radius / Z_m) / (2 * h), rel=1e-5, abs=1e-9)
            checked += int(np.abs(sdot[k]).max() > 1e-3)
    assert checked >= 6  # the spheres really moved in the image


def test_multi_obstacle_observation_and_min_distance_from_the_world_frame():
    """Per slot centre / depth / radius and ``Dis`` (min over features AND obstacles), recomputed."""
    env = gym.make("OcclusionIBVS-Multi-v0", noise_std_px=0.0).unwrapped
    obs, info = env.reset(seed=4)
    f = env.config.focal_px
    rng = np.random.default_rng(1)
    for _ in range(80):
        obs, _, term, _, info = env.step(rng.uniform(-0.3, 0.3, 6).astype(np.float32))
        T = env.camera_pose
        feats = np.array([_project(T, p)[0] for p in env.target_world])
        dis = np.inf
        for k, sphere in enumerate(env.obstacles):
            s_o, Z = _project(T, sphere.position)
            assert obs["obstacle_depth"][k] == pytest.approx(Z, rel=1e-6)
            if Z > 1e-3:
                np.testing.assert_allclose(obs["obstacle_center"][2 * k:2 * k + 2], s_o, rtol=1e-5, atol=1e-6)
                np.testing.assert_allclose(info["true_obstacle_centers"][k], s_o, rtol=1e-12, atol=1e-12)
                assert obs["obstacle_radius"][k] == pytest.approx(sphere.radius / Z, rel=1e-6)
                dis = min(dis, f * (np.linalg.norm(feats - s_o, axis=1).min() - sphere.radius / Z))
        assert info["min_distance_px"] == pytest.approx(dis, rel=1e-9)
        if term:
            break


def test_padded_and_behind_camera_slots_read_as_the_contract_says():
    env = gym.make("OcclusionIBVS-Random-v0").unwrapped
    padded = 0
    for seed in range(12):
        obs, info = env.reset(seed=seed)
        for _ in range(3):
            obs, _, _, _, info = env.step(np.zeros(6, np.float32))
        sdot, rdot = env.obstacle_image_drifts()
        for k in np.flatnonzero(~env.obstacle_present):
            padded += 1
            np.testing.assert_array_equal(obs["obstacle_center"][2 * k:2 * k + 2], [OBSTACLE_BOUND] * 2)
            assert obs["obstacle_depth"][k] == 0.0 and obs["obstacle_radius"][k] == 0.0
            np.testing.assert_array_equal(info["true_obstacle_centers"][k], [OBSTACLE_BOUND] * 2)
            assert not info["occluded_pairs"][:, k].any()
            assert (sdot[k] == 0).all() and rdot[k] == 0.0
        assert env.obstacle_present[0]  # slot 0 is always present
    assert padded > 0
    # a slot behind the camera: far behind the start camera, static
    T0 = OcclusionIBVSEnv().robot.camera_pose(np.radians(EnvConfig().initial_joint_angles_deg))
    behind = tuple(T0[:3, 3] - 0.5 * T0[:3, 2])
    cfg = EnvConfig(initial_joint_noise_deg=0.0, obstacles=(
        ObstacleConfig(), ObstacleConfig(radius=0.02, start=behind, end=behind, motion="static")))
    env = OcclusionIBVSEnv(cfg)
    obs, info = env.reset(seed=0)
    assert obs["obstacle_depth"][1] <= 1e-3 and obs["obstacle_radius"][1] == 0.0
    np.testing.assert_array_equal(obs["obstacle_center"][2:], [OBSTACLE_BOUND] * 2)
    assert not info["occluded_pairs"][:, 1].any()
    assert (env.obstacle_image_drifts()[0][1] == 0).all()
    assert np.isfinite(info["min_distance_px"])  # obstacle 0 is in front
    only_behind = OcclusionIBVSEnv(cfg.replace(obstacles=cfg.obstacles[1:]))
    _, info = only_behind.reset(seed=0)
    assert info["min_distance_px"] == np.inf and info["true_obstacle_center"] == (OBSTACLE_BOUND, OBSTACLE_BOUND)


@pytest.mark.parametrize("slot", [0, 2])
def test_camera_inside_any_sphere_is_a_failure(slot):
    T0 = OcclusionIBVSEnv().robot.camera_pose(np.radians(EnvConfig().initial_joint_angles_deg))
    here = tuple(T0[:3, 3] + 0.01 * T0[:3, 2])
    spheres = [ObstacleConfig(), ObstacleConfig(start=(0.9, -0.3, 0.9), end=(0.9, 0.0, 0.9)),
               ObstacleConfig(start=(0.9, 0.0, 0.4), end=(0.9, -0.3, 0.4))]
    spheres[slot] = ObstacleConfig(radius=0.03, start=here, end=here, motion="static")
    env = OcclusionIBVSEnv(initial_joint_noise_deg=0.0, obstacles=tuple(spheres), clear_start=False)
    _, info = env.reset(seed=0)
    assert info["failure"] == "camera_inside_obstacle"
    assert info["occluded_pairs"][:, slot].all()
    _, _, terminated, _, info = env.step(np.zeros(6, np.float32))
    assert terminated and info["failure"] == "camera_inside_obstacle"


def test_reset_option_obstacles_sets_every_slot_and_keeps_the_count():
    env = gym.make("OcclusionIBVS-Multi-v0").unwrapped
    new = [{"radius": 0.01 * (k + 1), "start": [0.9, -0.1 * k, 0.6], "end": [0.9, -0.1 * k, 0.7], "speed": 0.1}
           for k in range(3)]
    env.reset(seed=0, options={"obstacles": new})
    for k, sphere in enumerate(env.obstacles):
        assert sphere.radius == pytest.approx(0.01 * (k + 1))
        np.testing.assert_allclose(sphere.position, new[k]["start"])
        assert sphere.speed == pytest.approx(0.1)
    assert env.config.obstacles[0].radius == 0.02  # the config is left alone
    env.reset(seed=0)
    assert env.obstacles[0].radius == 0.02
    with pytest.raises(ConfigError, match="list of 3 obstacle"):
        env.reset(options={"obstacles": new[:2]})
    with pytest.raises(ConfigError, match="obstacle_start.*obstacles list"):
        env.reset(options={"obstacle_start": [0.9, 0.0, 0.6]})
    with pytest.raises(ConfigError, match=r"ObstacleConfig.radius = -0.1"):
        env.reset(options={"obstacles": [dict(new[0], radius=-0.1)] + new[1:]})
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['colour'\]"):
        env.reset(options={"obstacles": [dict(new[0], colour="red")] + new[1:]})
    # the single-obstacle options still work on a one-obstacle config
    one = gym.make("OcclusionIBVS-v0", obstacle_start_jitter=0.0).unwrapped
    one.reset(seed=0, options={"obstacle_start": [0.9, 0.0, 0.6], "obstacle_speed": 0.07})
    np.testing.assert_allclose(one.obstacle.position, [0.9, 0.0, 0.6])
    one.reset(seed=0, options={"obstacles": [{"radius": 0.03, "start": [0.9, 0.0, 0.6], "end": [0.9, 0.1, 0.6]}]})
    assert one.obstacle.radius == 0.03


def test_single_obstacle_fields_and_a_one_item_list_give_the_same_episode():
    """``obstacles=[one]`` is the one-obstacle case written as a list: same draws, same episode."""
    a = OcclusionIBVSEnv()
    b = OcclusionIBVSEnv(obstacles=EnvConfig().obstacle_configs)
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    rng = np.random.default_rng(0)
    for _ in range(30):
        act = rng.uniform(-0.5, 0.5, 6).astype(np.float32)
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
        assert ra == rb
        for key in oa:
            np.testing.assert_array_equal(oa[key], ob[key])


@pytest.mark.parametrize("grid", [(2, 2), (2, 3), (3, 3), (4, 2)])
def test_grid_targets_set_n_and_the_desired_layout(grid):
    rows, cols = grid
    env = OcclusionIBVSEnv(target_grid=grid, noise_std_px=0.0)
    n = rows * cols
    assert env.n_features == n and env.observation_space["features"].shape == (2 * n,)
    obs, info = env.reset(seed=0)
    d = obs["desired_features"].reshape(rows, cols, 2)
    h = env.config.target_size / 2 / env.config.target_distance
    np.testing.assert_allclose(d[0, 0], [-h, -h], atol=1e-6)  # row by row from the top-left
    np.testing.assert_allclose(d[-1, -1], [h, h], atol=1e-6)
    np.testing.assert_allclose(d[:, :, 0], np.tile(np.linspace(-h, h, cols), (rows, 1)), atol=1e-6)
    np.testing.assert_allclose(d[:, :, 1], np.tile(np.linspace(-h, h, rows)[:, None], (1, cols)), atol=1e-6)
    assert info["occluded"].shape == (n,) and info["occluded_pairs"].shape == (n, 1)


def test_random_scene_is_seeded_and_its_draws_stay_in_the_documented_ranges():
    a = gym.make("OcclusionIBVS-Random-v0", scene_seed=2).unwrapped
    b = gym.make("OcclusionIBVS-Random-v0", scene_seed=2).unwrapped
    assert a.n_features == 9
    radii, speeds, counts, motions, dists = [], [], set(), set(), []
    x_min, x_max, y_min, y_max = a.config.image_bounds
    margin = 20.0 / a.config.focal_px
    for seed in range(40):
        oa, _ = a.reset(seed=seed)
        ob, _ = b.reset(seed=seed)
        for key in oa:
            np.testing.assert_array_equal(oa[key], ob[key])
        act = np.full(6, 0.1, np.float32)
        np.testing.assert_array_equal(a.step(act)[0]["features"], b.step(act)[0]["features"])
        k = int(a.obstacle_present.sum())
        assert a.obstacle_present.tolist() == [True] * k + [False] * (3 - k)
        counts.add(k)
        for sphere in a.obstacles[:k]:
            radii.append(sphere.radius)
            speeds.append(sphere.speed)
            motions.add(sphere.motion)
        d = oa["desired_features"].reshape(-1, 2)
        assert (d[:, 0] > x_min + margin).all() and (d[:, 0] < x_max - margin).all()
        assert (d[:, 1] > y_min + margin).all() and (d[:, 1] < y_max - margin).all()
        dists.append(a.desired_depths.mean())  # the grid is centred on the target origin
    assert counts == {1, 2, 3} and motions == {"pingpong", "constant"}
    assert 0.012 <= min(radii) and max(radii) <= 0.035 and max(radii) - min(radii) > 0.012
    assert 0.03 <= min(speeds) and max(speeds) <= 0.15 and max(speeds) - min(speeds) > 0.06
    assert 0.45 <= min(dists) and max(dists) <= 0.60 and max(dists) - min(dists) > 0.05
    # another seed, another episode; the desired image changes with the target pose
    o1, _ = a.reset(seed=1)
    o2, _ = a.reset(seed=2)
    assert not np.array_equal(o1["desired_features"], o2["desired_features"])


def test_random_scene_seed_picks_the_grid_and_is_checked():
    ns = [gym.make("OcclusionIBVS-Random-v0", scene_seed=s).unwrapped.n_features for s in range(3)]
    assert ns == [4, 6, 9]
    assert gym.make("OcclusionIBVS-Random-v0", scene_seed=1, target_grid=(3, 3)).unwrapped.n_features == 9
    for bad in (-1, 1.5, True, "0"):
        with pytest.raises(ConfigError, match="scene_seed"):
            gym.make("OcclusionIBVS-Random-v0", scene_seed=bad)


@pytest.mark.parametrize("sid", ["OcclusionIBVS-v0", "OcclusionIBVS-Multi-v0", "OcclusionIBVS-Random-v0"])
def test_rgb_array_draws_every_present_obstacle(sid):
    from occlusion_ibvs_env.render import RED

    env = gym.make(sid, render_mode="rgb_array").unwrapped
    env.reset(seed=3)
    cam = env.camera
    drawn, renders = set(), 0
    for t in range(400):
        inside = []
        for k, sphere in enumerate(env.obstacles):
            s_o, Z = _project(env.camera_pose, sphere.position)
            if not env.obstacle_present[k] or Z <= 1e-3:
                continue
            u, v = cam.to_pixels(s_o)
            r = cam.focal_px * sphere.radius / Z
            if r + 3 < u < cam.width - r - 3 and 3 < v < cam.height - 3:
                inside.append((k, int(u + r), int(v)))  # the disc's right-most outline point
        if any(k not in drawn for k, _, _ in inside):  # render when a sphere not yet checked is in view
            img = env.render()
            renders += 1
            assert img.shape == (cam.height, cam.width, 3) and img.dtype == np.uint8
            for k, x, y in inside:
                patch = img[y - 2:y + 3, x - 2:x + 3].reshape(-1, 3)
                assert (patch == RED).all(axis=1).any(), f"obstacle {k} outline not drawn at step {t}"
                drawn.add(k)
        env.step(np.full(6, 0.05, np.float32) if t % 2 else np.zeros(6, np.float32))
    env.close()
    assert renders > 0 and drawn == set(np.flatnonzero(env.obstacle_present).tolist())


def test_each_obstacle_centre_gets_its_own_noise_of_the_configured_std():
    """``2n + 2M`` independent draws per step: each slot's centre error has std ``sigma`` and is
    uncorrelated with the other slots' and with the features' errors."""
    sigma_px = 3.0
    env = gym.make("OcclusionIBVS-Multi-v0", noise_std_px=sigma_px).unwrapped
    for o in env.config.obstacles:
        assert o.motion == "pingpong"
    env.reset(seed=0)
    f = env.config.focal_px
    errs = []
    for _ in range(1500):
        obs, _, term, _, info = env.step(np.zeros(6, np.float32))
        centres = info["true_obstacle_centers"]
        if (obs["obstacle_radius"] == 0).any():
            continue  # a slot behind the camera has no measured centre
        e_o = (obs["obstacle_center"].reshape(-1, 2) - centres).reshape(-1) * f
        e_f = (obs["features"] - info["true_features"]) * f
        errs.append(np.concatenate([e_f, e_o]))
    E = np.array(errs)
    assert len(E) > 1000
    n = env.n_features
    obstacle_part = E[:, 2 * n:]
    np.testing.assert_allclose(obstacle_part.std(axis=0), sigma_px, rtol=0.1)
    corr = np.corrcoef(E.T)
    off = corr[~np.eye(len(corr), dtype=bool)]
    assert np.abs(off).max() < 0.12  # 1/sqrt(1000) ~ 0.03; a shared draw would give 1


def test_random_target_pose_angles_stay_in_the_documented_ranges():
    """Recover ``R = Rz(psi) Rx(tx) Ry(ty)`` and the distance from the target points in the
    desired camera frame (a grid ``X R[:, 0] + Y R[:, 1] + d e_z``) and check their ranges."""
    from occlusion_ibvs_env.scene import target_layout

    env = gym.make("OcclusionIBVS-Random-v0", scene_seed=1).unwrapped  # 2x3 grid
    template = target_layout(0.0, env.config.target_size, env.config.target_grid)[:, :2]
    psis, txs, tys = [], [], []
    for seed in range(60):
        env.reset(seed=seed)
        T = env._T_desired
        local = (env.target_world - T[:3, 3]) @ T[:3, :3]
        A = np.column_stack((template, np.ones(len(template))))
        sol, *_ = np.linalg.lstsq(A, local, rcond=None)
        r0, r1, origin = sol
        np.testing.assert_allclose(A @ sol, local, atol=1e-12)  # a rigid planar grid
        np.testing.assert_allclose([r0 @ r0, r1 @ r1, r0 @ r1], [1.0, 1.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(origin[:2], 0.0, atol=1e-12)
        assert 0.45 <= origin[2] <= 0.60
        R = np.column_stack((r0, r1, np.cross(r0, r1)))
        txs.append(np.degrees(np.arcsin(R[2, 1])))
        tys.append(np.degrees(np.arctan2(-R[2, 0], R[2, 2])))
        psis.append(np.degrees(np.arctan2(-R[0, 1], R[1, 1])))
    for angles, bound in ((psis, 25.0), (txs, 12.0), (tys, 12.0)):
        assert max(np.abs(angles)) <= bound + 1e-9
        assert max(angles) - min(angles) > bound  # really drawn over the range
