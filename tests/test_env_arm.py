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
