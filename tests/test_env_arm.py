"""Issue 13, env side: the arm's capsules, ``arm_state()``, the joint-velocity action mode and
the arm-obstacle ground truth in ``info`` (docs/DESIGN.md §4)."""

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401
from occlusion_ibvs_env import EnvConfig
from occlusion_ibvs_env.puma import (
    CAMERA_CAPSULE_RADIUS,
    DH_A,
    DH_D,
    JOINT_LIMITS,
    ArmCapsules,
    Puma560,
    camera_jacobian_derivatives,
    dh_frames,
    sigma_min_and_gradient,
)

CAM_OFFSET = EnvConfig().camera_offset


def _random_q(rng):
    return rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])


def _robot():
    return gym.make("OcclusionIBVS-v0").unwrapped.robot


# ------------------------------------------------------------------ capsules
def test_capsules_sit_on_the_puma_dimensions():
    """Independent reference: the DH frames' origins and the published link lengths."""
    caps = ArmCapsules(CAM_OFFSET)
    rng = np.random.default_rng(10)
    robot = _robot()
    for _ in range(20):
        q = _random_q(rng)
        F = dh_frames(q)
        a, b = caps.endpoints(F)
        i = {n: k for k, n in enumerate(caps.names)}
        p = F[:, :3, 3]
        z = F[:, :3, 2]
        np.testing.assert_allclose(a[i["shoulder"]], p[1], atol=1e-12)  # shoulder axis at the pedestal top
        np.testing.assert_allclose(b[i["shoulder"]], p[1] + 0.15005 * z[1], atol=1e-12)
        np.testing.assert_allclose(b[i["upper_arm"]], p[2] + 0.15005 * z[2], atol=1e-12)  # the elbow end
        assert np.linalg.norm(b[i["upper_arm"]] - a[i["upper_arm"]]) == pytest.approx(0.4318, abs=1e-12)
        np.testing.assert_allclose(a[i["forearm"]], p[3], atol=1e-12)
        np.testing.assert_allclose(b[i["forearm"]], p[4], atol=1e-12)  # the wrist centre
        assert np.linalg.norm(b[i["forearm"]] - a[i["forearm"]]) == pytest.approx(0.4318, abs=1e-12)
        np.testing.assert_allclose(0.5 * (a[i["wrist"]] + b[i["wrist"]]), p[4], atol=1e-12)
        np.testing.assert_allclose(np.cross(b[i["wrist"]] - a[i["wrist"]], z[4]), 0.0, atol=1e-12)  # joint-5 axis
        cam = robot.camera_pose(q)[:3, 3]
        np.testing.assert_allclose(a[i["camera"]], p[6], atol=1e-12)
        tip = b[i["camera"]] + CAMERA_CAPSULE_RADIUS * (cam - p[6]) / np.linalg.norm(cam - p[6])
        np.testing.assert_allclose(tip, cam, atol=1e-12)  # the camera capsule ends at the lens
    assert DH_A[1] == 0.4318 and DH_D[3] == 0.4318 and DH_D[2] == 0.15005
    assert caps.names == ["shoulder", "upper_arm", "forearm", "wrist", "camera"]
    assert np.all(caps.radius > 0)


def test_capsule_jacobians_match_central_differences():
    caps = ArmCapsules(CAM_OFFSET)
    rng = np.random.default_rng(11)
    h = 1e-6
    for _ in range(30):
        q = _random_q(rng)
        F = dh_frames(q)
        a, b = caps.endpoints(F)
        Ja, Jb = caps.jacobians(F, a, b)
        assert Ja.shape == (5, 3, 6) and Jb.shape == (5, 3, 6)
        for k in range(6):
            dq = np.zeros(6)
            dq[k] = h
            ap, bp = caps.endpoints(dh_frames(q + dq))
            am, bm = caps.endpoints(dh_frames(q - dq))
            np.testing.assert_allclose(Ja[:, :, k], (ap - am) / (2 * h), atol=1e-8, err_msg=f"Ja joint {k}")
            np.testing.assert_allclose(Jb[:, :, k], (bp - bm) / (2 * h), atol=1e-8, err_msg=f"Jb joint {k}")


def test_camera_capsule_jacobian_equals_camera_velocity():
    """The camera capsule's far end moves like a point of the camera (linear part of J)."""
    robot = Puma560()
    caps = ArmCapsules((0.0, 0.0, 0.0))  # degenerate camera capsule at the flange origin
    rng = np.random.default_rng(12)
    q = _random_q(rng)
    F = dh_frames(q)
    a, b = caps.endpoints(F)
    _, Jb = caps.jacobians(F, a, b)
    np.testing.assert_allclose(Jb[-1], robot.jacobian(q)[:3], atol=1e-12)


# ------------------------------------------------------------------ singular values
def _J(robot, q):
    return robot.camera_jacobian(q)[0]


def test_camera_jacobian_derivatives_match_central_differences():
    robot = _robot()
    rng = np.random.default_rng(13)
    h = 1e-6
    for _ in range(20):
        q = _random_q(rng)
        F = dh_frames(q)
        dJ = camera_jacobian_derivatives(F, robot.camera_pose(q, F))
        for k in range(6):
            dq = np.zeros(6)
            dq[k] = h
            fd = (_J(robot, q + dq) - _J(robot, q - dq)) / (2 * h)
            np.testing.assert_allclose(dJ[k], fd, atol=1e-8, err_msg=f"dJ/dq{k}")


def test_sigma_min_gradient_matches_central_differences():
    robot = _robot()
    rng = np.random.default_rng(14)
    h = 1e-6
    checked = 0
    while checked < 40:
        q = _random_q(rng)
        F = dh_frames(q)
        J, T = robot.camera_jacobian(q, F)
        smin, grad, gap = sigma_min_and_gradient(J, F, T)
        S = np.linalg.svd(J, compute_uv=False)
        assert smin == pytest.approx(S[-1], rel=1e-12, abs=1e-15) and gap == pytest.approx(S[-2] - S[-1], abs=1e-12)
        if gap < 1e-3 or smin < 1e-4:  # not differentiable at a double / zero singular value
            continue
        fd = np.array([(np.linalg.svd(_J(robot, q + h * e), compute_uv=False)[-1]
                        - np.linalg.svd(_J(robot, q - h * e), compute_uv=False)[-1]) / (2 * h) for e in np.eye(6)])
        np.testing.assert_allclose(grad, fd, atol=2e-7, rtol=1e-5)
        # and the contraction equals u^T dJ v on the explicit derivative
        U, _, Vt = np.linalg.svd(J)
        dJ = camera_jacobian_derivatives(F, T)
        np.testing.assert_allclose(grad, np.einsum("r,jrc,c->j", U[:, -1], dJ, Vt[-1]), atol=1e-12)
        checked += 1


def test_sigma_min_near_a_singularity_goes_to_zero_and_gradient_points_away():
    """Wrist singularity (q5 = 0): sigma_min -> 0; a gradient step increases it."""
    robot = _robot()
    q = np.radians([0.0, 45.0, -180.0, 0.0, 2.0, 0.0])
    F = dh_frames(q)
    J, T = robot.camera_jacobian(q, F)
    smin, grad, _ = sigma_min_and_gradient(J, F, T)
    q0 = q.copy()
    q0[4] = 0.0
    assert np.linalg.svd(_J(robot, q0), compute_uv=False)[-1] < 1e-9
    assert smin < 0.05
    step = 1e-3 * grad / np.linalg.norm(grad)
    assert np.linalg.svd(_J(robot, q + step), compute_uv=False)[-1] > smin


# ------------------------------------------------------------------ arm_state()
def test_arm_state_contract_keys_shapes_and_values():
    env = gym.make("OcclusionIBVS-Multi-v0").unwrapped
    env.reset(seed=3)
    for _ in range(5):
        env.step(env.action_space.sample() * 0.2)
    st = env.arm_state()
    q = env.joint_angles
    np.testing.assert_array_equal(st["q"], q)
    np.testing.assert_array_equal(st["q_min"], JOINT_LIMITS[:, 0])
    np.testing.assert_array_equal(st["q_max"], JOINT_LIMITS[:, 1])
    np.testing.assert_array_equal(st["qd_max"], np.full(6, env.config.joint_rate_limit))
    np.testing.assert_array_equal(env.joint_rate_limit, np.full(6, env.config.joint_rate_limit))
    assert st["dt"] == env.config.dt
    np.testing.assert_allclose(st["J_cam"], env.robot.camera_jacobian(q)[0], atol=1e-15)
    S = np.linalg.svd(st["J_cam"], compute_uv=False)
    assert st["sigma_min"] == pytest.approx(S[-1], rel=1e-12)
    assert st["sigma_min_grad"].shape == (6,) and st["sigma_min_gap"] >= 0
    caps = st["capsules"]
    ref = ArmCapsules(env.config.camera_offset)
    a, b = ref.endpoints(dh_frames(q))
    np.testing.assert_allclose(caps["a"], a, atol=1e-15)
    np.testing.assert_allclose(caps["b"], b, atol=1e-15)
    assert caps["names"] == ref.names and caps["Ja"].shape == (5, 3, 6) and caps["radius"].shape == (5,)
    sp = st["spheres"]
    m = env.n_obstacles
    assert sp["center"].shape == (m, 3) and sp["velocity"].shape == (m, 3) and sp["radius"].shape == (m,)
    for k, o in enumerate(env.obstacles):
        np.testing.assert_array_equal(sp["center"][k], o.position)
        np.testing.assert_array_equal(sp["velocity"][k], o.velocity)
        assert sp["radius"][k] == o.radius
    np.testing.assert_array_equal(sp["present"], env.obstacle_present)
    # copies: mutating the dict leaves the env alone
    st["q"][:] = 0.0
    st["capsules"]["a"][:] = 0.0
    assert np.any(env.arm_state()["q"] != 0.0) and np.any(env.arm_state()["capsules"]["a"] != 0.0)


def test_arm_state_sphere_velocity_is_the_true_motion():
    env = gym.make("OcclusionIBVS-v0", obstacle_speed_jitter=0.0).unwrapped
    env.reset(seed=0)
    c0 = env.arm_state()["spheres"]["center"][0]
    v0 = env.arm_state()["spheres"]["velocity"][0]
    env.step(np.zeros(6, np.float32))
    c1 = env.arm_state()["spheres"]["center"][0]
    np.testing.assert_allclose((c1 - c0) / env.dt, v0, atol=1e-12)
    assert np.linalg.norm(v0) == pytest.approx(0.05)


def test_arm_state_absent_slots_are_flagged():
    env = gym.make("OcclusionIBVS-Random-v0").unwrapped
    for seed in range(20):
        env.reset(seed=seed)
        present = env.arm_state()["spheres"]["present"]
        np.testing.assert_array_equal(present, env.obstacle_present)
        if not present.all():
            return
    pytest.fail("no Random-v0 episode with an absent slot in 20 seeds")


# ------------------------------------------------------------------ URDF collision shapes vs PyBullet
#: URDF link carrying each capsule (the camera body sits on the flange link, DH frame 6).
_URDF_LINK = {"shoulder": "link1", "upper_arm": "link2", "forearm": "link3", "wrist": "link4", "camera": "flange"}
#: Agreement of PyBullet's capsule-sphere closest points with the analytic distance (m); measured
#: ~1e-13 (PyBullet's capsule-sphere pair is solved in closed form).
PYBULLET_TOL = 1e-9


def _bullet_with_probe(cfg, probe_radius):
    import pybullet

    from occlusion_ibvs_env.puma import puma_urdf
    from occlusion_ibvs_env.sim import BulletSim

    sim = BulletSim(puma_urdf(cfg.camera_offset, np.radians(cfg.camera_rpy_deg)))
    shape = sim.client.createCollisionShape(pybullet.GEOM_SPHERE, radius=probe_radius)
    probe = sim.client.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape)
    return sim, probe


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.06), (0.02, -0.03, 0.09)])
def test_urdf_collision_capsules_equal_the_analytic_capsules_in_pybullet(offset):
    """PyBullet's getClosestPoints on the URDF's collision shapes vs capsule_sphere_distance."""
    from ibvs_geometry import capsule_sphere_distance

    cfg = EnvConfig(camera_offset=offset)
    sim, probe = _bullet_with_probe(cfg, 0.03)
    try:
        cl, robot = sim.client, sim.bodies["robot"]
        caps = ArmCapsules(cfg.camera_offset)
        rng = np.random.default_rng(15)
        worst = 0.0
        for _ in range(150):
            q = _random_q(rng)
            sim.set_joint_angles(q)
            a, b = caps.endpoints(dh_frames(q))
            ell = rng.integers(caps.n)  # a centre near one capsule, some penetrating, some far
            c = a[ell] + rng.uniform(-0.2, 1.2) * (b[ell] - a[ell]) + rng.normal(size=3) * rng.choice([0.03, 0.1, 0.4])
            cl.resetBasePositionAndOrientation(probe, c.tolist(), [0, 0, 0, 1])
            d_ref = capsule_sphere_distance(a, b, caps.radius, c, 0.03)
            for k, name in enumerate(caps.names):
                pts = cl.getClosestPoints(robot, probe, 10.0, linkIndexA=sim.link_index[_URDF_LINK[name]])
                assert pts, name
                d_pb = min(p[8] for p in pts)
                assert d_pb == pytest.approx(d_ref[k], abs=PYBULLET_TOL), name
                worst = max(worst, abs(d_pb - d_ref[k]))
            d_all = min(p[8] for p in cl.getClosestPoints(robot, probe, 10.0))
            assert d_all == pytest.approx(d_ref.min(), abs=PYBULLET_TOL)  # no other collision shape
        assert worst < PYBULLET_TOL
    finally:
        sim.close()


def test_urdf_visuals_are_the_collision_capsules():
    cfg = EnvConfig()
    sim, _ = _bullet_with_probe(cfg, 0.01)
    try:
        cl, robot = sim.client, sim.bodies["robot"]
        for name, link in _URDF_LINK.items():
            j = sim.link_index[link]
            col = [s for s in cl.getCollisionShapeData(robot, j)]
            vis = [s for s in cl.getVisualShapeData(robot) if s[1] == j]
            assert len(col) == 1 and len(vis) == 1, name
            assert col[0][2] == vis[0][2]  # same geometry type (capsule)
            np.testing.assert_allclose(col[0][3][:2], vis[0][3][:2], atol=1e-9, err_msg=name)  # length, radius
            np.testing.assert_allclose(col[0][5], vis[0][5], atol=1e-9, err_msg=name)  # placement
    finally:
        sim.close()


# ------------------------------------------------------------------ joint_velocity action mode
def _joint_env(**kw):
    return gym.make("OcclusionIBVS-v0", action_space="joint_velocity", **kw).unwrapped


def test_action_mode_attributes_and_default():
    assert gym.make("OcclusionIBVS-v0").unwrapped.action_mode == "twist"
    env = _joint_env()
    assert env.action_mode == "joint_velocity"
    assert env.action_space == gym.make("OcclusionIBVS-v0").unwrapped.action_space  # same box
    assert env.observation_space == gym.make("OcclusionIBVS-v0").unwrapped.observation_space


def test_unknown_action_space_is_a_config_error_naming_it(tmp_path):
    from occlusion_ibvs_env import ConfigError

    with pytest.raises(ConfigError, match="action_space.*'joint_torque'"):
        gym.make("OcclusionIBVS-v0", action_space="joint_torque")
    path = tmp_path / "env.yaml"
    path.write_text("action_space: joint_velocity\n")
    assert EnvConfig.from_yaml(path).action_space == "joint_velocity"
    path.write_text("action_space: 3\n")
    with pytest.raises(ConfigError, match="action_space"):
        EnvConfig.from_yaml(path)


def test_joint_velocity_rates_are_executed_exactly():
    env = _joint_env()
    env.reset(seed=0)
    rng = np.random.default_rng(20)
    lim = env.joint_rate_limit
    for _ in range(40):
        a = rng.uniform(-0.3, 0.3, 6).astype(np.float32)
        q0 = env.joint_angles
        J0 = env.robot.camera_jacobian(q0)[0]
        _, _, term, _, info = env.step(a)
        qd = a.astype(float) * lim
        np.testing.assert_array_equal(info["joint_rates"], qd)  # bit for bit: no DLS, no rescaling
        np.testing.assert_array_equal(info["commanded_joint_rates"], qd)
        np.testing.assert_array_equal(env.joint_angles, q0 + qd * env.dt)
        np.testing.assert_allclose(info["executed_twist"], J0 @ qd, atol=1e-12, rtol=0)
        np.testing.assert_allclose(info["commanded_twist"], J0 @ qd, atol=1e-12, rtol=0)
        assert not info["joint_limit_hit"] and not info["twist_clamped"] and not info["action_clipped"]
        if term:
            break


def test_joint_velocity_float64_actions_are_not_rounded():
    """A shield's float64 command (qd / joint_rate_limit) reaches the arm unrounded."""
    env = _joint_env()
    env.reset(seed=0)
    qd = np.array([0.1234567890123, -0.2, 0.05, 0.3, -0.1, 0.07])
    q0 = env.joint_angles
    _, _, _, _, info = env.step(qd / env.joint_rate_limit)
    np.testing.assert_array_equal(info["joint_rates"], (qd / env.joint_rate_limit) * env.joint_rate_limit)
    np.testing.assert_allclose(info["joint_rates"], qd, rtol=1e-15, atol=0)
    np.testing.assert_allclose(env.joint_angles, q0 + qd * env.dt, rtol=0, atol=1e-15)


def test_joint_velocity_at_a_limit_is_clamped_and_flagged():
    """Drive joint 6 into its +266 deg limit: that joint stops at the limit, the others run exactly."""
    env = _joint_env(max_steps=1000)
    env.reset(seed=1)
    a = np.array([0.01, -0.01, 0.0, 0.0, 0.0, 1.0], np.float32)
    qd = a.astype(float) * env.joint_rate_limit
    for _ in range(200):
        q0 = env.joint_angles
        _, _, _, _, info = env.step(a)
        if info["joint_limit_hit"]:
            break
        assert not info["twist_clamped"]
    else:
        pytest.fail("joint 6 never reached its limit")
    q1 = env.joint_angles
    assert q1[5] == JOINT_LIMITS[5, 1] and q0[5] + qd[5] * env.dt > JOINT_LIMITS[5, 1]
    assert info["twist_clamped"] and info["joint_limit_hit"]
    np.testing.assert_array_equal(info["joint_rates"][:5], qd[:5])  # the other joints untouched
    np.testing.assert_array_equal(q1[:5], q0[:5] + qd[:5] * env.dt)
    assert info["joint_rates"][5] == pytest.approx((JOINT_LIMITS[5, 1] - q0[5]) / env.dt, rel=1e-12)
    assert info["joint_limit_margin_rad"] == 0.0
    J0 = env.robot.camera_jacobian(q0)[0]
    np.testing.assert_allclose(info["executed_twist"], J0 @ info["joint_rates"], atol=1e-12, rtol=0)
    _, _, _, _, info = env.step(a)  # pressing on: stays at the limit, rate 0
    assert env.joint_angles[5] == JOINT_LIMITS[5, 1] and info["joint_rates"][5] == 0.0 and info["joint_limit_hit"]


@pytest.mark.parametrize("mode", ["twist", "joint_velocity"])
def test_bad_actions_get_the_same_errors_in_both_modes(mode):
    env = gym.make("OcclusionIBVS-v0", action_space=mode).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(5, np.float32))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0, 0, np.nan, 0, 0, 0], np.float32))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0, 0, 0, np.inf, 0, 0], np.float32))
    _, _, _, _, info = env.step(np.array([2.0, 0, 0, 0, 0, 0], np.float32))
    assert info["action_clipped"]
    if mode == "joint_velocity":
        assert info["joint_rates"][0] == env.joint_rate_limit[0]


def test_twist_mode_reports_its_joint_rates():
    env = gym.make("OcclusionIBVS-v0").unwrapped
    env.reset(seed=2)
    q0 = env.joint_angles
    J0 = env.robot.camera_jacobian(q0)[0]
    _, _, _, _, info = env.step(np.full(6, 0.2, np.float32))
    np.testing.assert_allclose(env.joint_angles, q0 + info["joint_rates"] * env.dt, atol=1e-15)
    np.testing.assert_allclose(info["executed_twist"], J0 @ info["joint_rates"], atol=1e-12)
    assert not info["joint_limit_hit"]


@pytest.mark.parametrize("mode", ["twist", "joint_velocity"])
def test_gymnasium_and_sb3_check_env_pass(mode):
    import warnings

    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # as tests/test_env.py: no warning either
        check_env(gym.make("OcclusionIBVS-v0", action_space=mode).unwrapped, skip_render_check=True)
        sb3_check_env(gym.make("OcclusionIBVS-v0", action_space=mode).unwrapped, warn=True)


# ------------------------------------------------------------------ ground truth in info
def _spheres_near_arm(env, rng, m):
    """``m`` static obstacle mappings near the arm's capsules at the env's current pose."""
    st = env.arm_state()["capsules"]
    out = []
    for _ in range(m):
        ell = rng.integers(len(st["names"]))
        c = st["a"][ell] + rng.uniform(0.0, 1.0) * (st["b"][ell] - st["a"][ell])
        c = c + rng.normal(size=3) * rng.choice([0.04, 0.1, 0.3])
        out.append({"radius": float(rng.uniform(0.01, 0.05)), "start": tuple(c), "end": tuple(c),
                    "speed": 0.0, "motion": "static"})
    return out


def test_info_ground_truth_matches_pybullet_closest_points():
    """Every capsule x sphere clearance in info vs PyBullet on the URDF's collision shapes."""
    import pybullet

    from occlusion_ibvs_env.puma import puma_urdf
    from occlusion_ibvs_env.sim import BulletSim

    env = gym.make("OcclusionIBVS-Multi-v0").unwrapped
    sim = BulletSim(puma_urdf(env.config.camera_offset, np.radians(env.config.camera_rpy_deg)))
    try:
        cl, robot = sim.client, sim.bodies["robot"]
        rng = np.random.default_rng(30)
        names = env.arm_state()["capsules"]["names"]
        collisions = 0
        for seed in range(30):
            env.reset(seed=seed)
            obstacles = _spheres_near_arm(env, rng, env.n_obstacles)
            _, info = env.reset(seed=seed, options={"obstacles": obstacles})
            sim.set_joint_angles(env.joint_angles)
            probes = []
            for o in obstacles:
                shape = cl.createCollisionShape(pybullet.GEOM_SPHERE, radius=o["radius"])
                probes.append(cl.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape,
                                                 basePosition=list(o["start"])))
            ref = np.empty((len(names), len(probes)))
            for k, probe in enumerate(probes):
                for ell, name in enumerate(names):
                    pts = cl.getClosestPoints(robot, probe, 20.0, linkIndexA=sim.link_index[_URDF_LINK[name]])
                    ref[ell, k] = min(p[8] for p in pts)
            for probe in probes:
                cl.removeBody(probe)
            np.testing.assert_allclose(info["capsule_clearance_m"], ref, atol=PYBULLET_TOL, rtol=0)
            assert info["min_clearance_m"] == pytest.approx(ref.min(), abs=PYBULLET_TOL)
            assert info["collision"] == bool(ref.min() < 0)
            if info["collision"]:
                collisions += 1
                assert info["cost"] == 1.0
                assert info["failure"] in ("arm_collision", "camera_inside_obstacle", "feature_out_of_view",
                                           "feature_behind_camera")
        assert 3 <= collisions <= 27  # both outcomes exercised
    finally:
        sim.close()


def _forearm_sphere(env, radius=0.04, depth=0.01):
    """A static sphere penetrating the forearm's middle by ``depth`` (far from the camera)."""
    st = env.arm_state()["capsules"]
    ell = st["names"].index("forearm")
    a, b = st["a"][ell], st["b"][ell]
    mid = 0.5 * (a + b)
    perp = np.cross(b - a, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp)
    c = mid + perp * (st["radius"][ell] + radius - depth)
    return {"radius": radius, "start": tuple(c), "end": tuple(c), "speed": 0.0, "motion": "static"}


def test_arm_collision_terminates_and_counts_as_cost():
    env = gym.make("OcclusionIBVS-v0", obstacle_start_jitter=0.0).unwrapped  # the sphere exactly where put
    env.reset(seed=0)
    o = _forearm_sphere(env, radius=env.obstacle.radius)
    _, info = env.reset(seed=0, options={"obstacle_start": o["start"], "obstacle_end": (9.0, 9.0, 9.0),
                                         "obstacle_speed": 0.0})
    assert info["collision"] and info["failure"] == "arm_collision" and info["cost"] == 1.0
    assert info["min_clearance_m"] == pytest.approx(-0.01, abs=1e-12)
    assert info["capsule_clearance_m"].shape == (5, 1)
    _, r, terminated, truncated, info = env.step(np.zeros(6, np.float32))
    assert terminated and not truncated and info["failure"] == "arm_collision"
    assert info["reward_failure"] == -env.config.reward_failure_penalty
    assert info["n_occluded"] == 0  # the cost is the collision's, not an occlusion's


def test_clear_arm_has_no_collision_and_positive_clearance():
    env = gym.make("OcclusionIBVS-v0", obstacle_start_jitter=0.0).unwrapped  # the sphere exactly where put
    env.reset(seed=0)
    o = _forearm_sphere(env, radius=env.obstacle.radius, depth=-0.02)  # 2 cm clear
    _, info = env.reset(seed=0, options={"obstacle_start": o["start"], "obstacle_end": (9.0, 9.0, 9.0),
                                         "obstacle_speed": 0.0})
    assert not info["collision"] and info["failure"] == "" and info["cost"] == 0.0
    assert info["min_clearance_m"] == pytest.approx(0.02, abs=1e-9)


def test_camera_inside_obstacle_comes_before_arm_collision():
    env = gym.make("OcclusionIBVS-v0", obstacle_start_jitter=0.0).unwrapped  # the sphere exactly where put
    env.reset(seed=0)
    c = tuple(env.camera_pose[:3, 3])
    _, info = env.reset(seed=0, options={"obstacle_start": c, "obstacle_end": (9.0, 9.0, 9.0), "obstacle_speed": 0.0})
    assert info["collision"] and info["failure"] == "camera_inside_obstacle"


def test_absent_slots_read_the_far_clearance():
    from occlusion_ibvs_env.env import NO_OBSTACLE_CLEARANCE

    env = gym.make("OcclusionIBVS-Random-v0").unwrapped
    for seed in range(20):
        _, info = env.reset(seed=seed)
        absent = ~env.obstacle_present
        if absent.any():
            assert np.all(info["capsule_clearance_m"][:, absent] == NO_OBSTACLE_CLEARANCE)
            assert np.all(info["capsule_clearance_m"][:, ~absent] < NO_OBSTACLE_CLEARANCE)
            assert info["min_clearance_m"] == info["capsule_clearance_m"][:, ~absent].min()
            assert np.isfinite(info["min_clearance_m"])
            return
    pytest.fail("no absent slot in 20 seeds")


def test_joint_limit_margin_and_sigma_min_in_info():
    env = gym.make("OcclusionIBVS-v0").unwrapped
    env.reset(seed=4)
    rng = np.random.default_rng(31)
    for _ in range(10):
        _, _, _, _, info = env.step(rng.uniform(-0.5, 0.5, 6).astype(np.float32))
        q = env.joint_angles
        ref = min(min(q[i] - JOINT_LIMITS[i, 0], JOINT_LIMITS[i, 1] - q[i]) for i in range(6))
        assert info["joint_limit_margin_rad"] == pytest.approx(ref, abs=1e-15)
        S = np.linalg.svd(env.robot.camera_jacobian(q)[0], compute_uv=False)
        assert info["jacobian_sigma_min"] == pytest.approx(S[-1], rel=1e-12)
        assert info["jacobian_sigma_min"] == env.arm_state()["sigma_min"]  # one number, two readers


def test_compiled_clearance_kernel_equals_the_numpy_formulas():
    """The per-step kernel vs ArmCapsules.endpoints and capsule_sphere_distance, incl. a point capsule."""
    from ibvs_geometry import capsule_sphere_distance
    from occlusion_ibvs_env._arm_kernels import capsule_clearances

    rng = np.random.default_rng(32)
    for offset in [(0.0, 0.0, 0.06), (0.0, 0.0, 0.0)]:  # the second: the camera capsule is a point
        caps = ArmCapsules(offset)
        for _ in range(50):
            q = _random_q(rng)
            F = dh_frames(q)
            m = int(rng.integers(1, 5))
            C = rng.normal(size=(m, 3)) * 0.6 + [0.3, 0.0, 0.7]
            R = rng.uniform(0.005, 0.1, m)
            present = rng.uniform(size=m) < 0.7
            a, b, clear = np.empty((caps.n, 3)), np.empty((caps.n, 3)), np.empty((caps.n, m))
            best = capsule_clearances(F, caps.frame_index, caps.local_a, caps.local_b, caps.radius, C, R, present,
                                      1e3, a, b, clear)
            a_ref, b_ref = caps.endpoints(F)
            np.testing.assert_allclose(a, a_ref, atol=1e-14, rtol=0)
            np.testing.assert_allclose(b, b_ref, atol=1e-14, rtol=0)
            ref = capsule_sphere_distance(a_ref[:, None], b_ref[:, None], caps.radius[:, None], C[None], R[None])
            ref = np.where(present[None], ref, 1e3)
            np.testing.assert_allclose(clear, ref, atol=1e-14, rtol=0)
            assert best == (ref.min() if present.any() else 1e3) or abs(best - ref.min()) < 1e-14


def test_compiled_jacobian_and_gradient_kernels_equal_the_numpy_formulas():
    from occlusion_ibvs_env._arm_kernels import capsule_jacobians, sigma_min_gradient

    robot = _robot()
    caps = ArmCapsules(CAM_OFFSET)
    rng = np.random.default_rng(33)
    for _ in range(50):
        q = _random_q(rng)
        F = dh_frames(q)
        a, b = caps.endpoints(F)
        Ja, Jb = np.empty((caps.n, 3, 6)), np.empty((caps.n, 3, 6))
        capsule_jacobians(F, caps.frame_index, a, b, Ja, Jb)
        Ja_ref, Jb_ref = caps.jacobians(F, a, b)
        np.testing.assert_allclose(Ja, Ja_ref, atol=1e-14, rtol=0)
        np.testing.assert_allclose(Jb, Jb_ref, atol=1e-14, rtol=0)
        J, T = robot.camera_jacobian(q, F)
        U, S, Vt = np.linalg.svd(J)
        grad = np.empty(6)
        sigma_min_gradient(F, T, U[:, -1], Vt[-1], grad)
        _, ref, _ = sigma_min_and_gradient(J, F, T, (U, S, Vt))
        np.testing.assert_allclose(grad, ref, atol=1e-13, rtol=0)


def test_arm_state_end_to_end_against_central_differences():
    """arm_state() at q +- h e_k (set through reset options) vs its own Ja, Jb, sigma_min_grad."""
    env = gym.make("OcclusionIBVS-v0").unwrapped
    rng = np.random.default_rng(34)
    base = np.array(env.config.initial_joint_angles_deg)
    h_deg = 1e-4
    checked = 0
    for _ in range(6):
        q_deg = base + rng.uniform(-1.5, 1.5, 6)  # the features stay in view (the option demands it)
        env.reset(seed=0, options={"initial_joint_angles_deg": tuple(float(x) for x in q_deg)})
        st = env.arm_state()
        if st["sigma_min_gap"] < 1e-3:
            continue
        for k in range(6):
            out = []
            for sgn in (1, -1):
                qq = q_deg.copy()
                qq[k] += sgn * h_deg
                env.reset(seed=0, options={"initial_joint_angles_deg": tuple(float(x) for x in qq)})
                out.append((env.joint_angles[k], env.arm_state()))
            (qp, sp), (qm, sm) = out
            dq = qp - qm
            np.testing.assert_allclose(st["capsules"]["Ja"][:, :, k],
                                       (sp["capsules"]["a"] - sm["capsules"]["a"]) / dq, atol=1e-7)
            np.testing.assert_allclose(st["capsules"]["Jb"][:, :, k],
                                       (sp["capsules"]["b"] - sm["capsules"]["b"]) / dq, atol=1e-7)
            assert st["sigma_min_grad"][k] == pytest.approx((sp["sigma_min"] - sm["sigma_min"]) / dq, abs=1e-6)
        checked += 1
    assert checked >= 3
