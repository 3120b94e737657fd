"""PUMA 560: DH forward kinematics against PyBullet, Jacobians against finite differences."""

import numpy as np
import pytest

from occlusion_ibvs_env.camera import PinholeCamera
from occlusion_ibvs_env.config import EnvConfig
from occlusion_ibvs_env.puma import DH_A, DH_D, JOINT_LIMITS, Puma560, dh_frames, puma_urdf
from occlusion_ibvs_env.sim import BulletSim


@pytest.fixture(scope="module")
def sim():
    cfg = EnvConfig()
    s = BulletSim(puma_urdf(cfg.camera_offset, np.radians(cfg.camera_rpy_deg)))
    yield s
    s.close()


def _rz(q):
    T = np.eye(4)
    T[:2, :2] = [[np.cos(q), -np.sin(q)], [np.sin(q), np.cos(q)]]
    return T


def test_dh_table_is_corkes_puma560():
    np.testing.assert_array_equal(DH_D, [0.6718, 0, 0.15005, 0.4318, 0, 0])
    np.testing.assert_array_equal(DH_A, [0, 0.4318, 0.0203, 0, 0, 0])
    # qz: arm horizontal 'L' shape; flange at x = a2 + d4 ... computed by hand from the table
    T = Puma560().forward_kinematics(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [0.4318 + 0.0203, -0.15005, 0.6718 + 0.4318], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)


def test_pybullet_link_frames_equal_dh_frames(sim):
    rng = np.random.default_rng(0)
    cam = PinholeCamera.from_config(EnvConfig())
    worst = 0.0
    for _ in range(40):
        q = rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        sim.set_joint_angles(q)
        F = dh_frames(q)
        for i in range(1, 7):
            worst = max(worst, np.abs(sim.link_pose(f"link{i}") - F[i - 1] @ _rz(q[i - 1])).max())
        worst = max(worst, np.abs(sim.link_pose("flange") - F[6]).max())
        worst = max(worst, np.abs(sim.link_pose("camera") - F[6] @ cam.flange_to_camera).max())
    assert worst < 1e-6, f"PyBullet vs DH worst entry difference {worst:.2e}"


def _rot_vee(dR_Rt):
    return np.array([dR_Rt[2, 1], dR_Rt[0, 2], dR_Rt[1, 0]])


@pytest.mark.parametrize("seed", range(5))
def test_flange_jacobian_against_central_differences(seed):
    rng = np.random.default_rng(seed)
    robot = Puma560()
    q = rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
    J = robot.jacobian(q)
    h = 1e-6
    T = robot.forward_kinematics(q)
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        Tp, Tm = robot.forward_kinematics(q + dq), robot.forward_kinematics(q - dq)
        v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        w = _rot_vee((Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ T[:3, :3].T)
        np.testing.assert_allclose(J[:3, i], v, atol=1e-7)
        np.testing.assert_allclose(J[3:, i], w, atol=1e-7)


@pytest.mark.parametrize("seed", range(5))
def test_camera_jacobian_against_central_differences(seed):
    rng = np.random.default_rng(10 + seed)
    cam = PinholeCamera.from_config(EnvConfig())
    robot = Puma560(cam.flange_to_camera)
    q = rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
    Jc, T = robot.camera_jacobian(q)
    np.testing.assert_allclose(T, robot.camera_pose(q), atol=1e-14)
    h = 1e-6
    R = T[:3, :3]
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        Tp, Tm = robot.camera_pose(q + dq), robot.camera_pose(q - dq)
        v = R.T @ ((Tp[:3, 3] - Tm[:3, 3]) / (2 * h))
        w = R.T @ _rot_vee((Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ R.T)
        np.testing.assert_allclose(Jc[:3, i], v, atol=1e-7)
        np.testing.assert_allclose(Jc[3:, i], w, atol=1e-7)
