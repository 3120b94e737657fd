"""PUMA 560: DH forward kinematics against PyBullet, Jacobians against finite differences."""

import math

import numpy as np
import pytest

from occlusion_ibvs_env.camera import PinholeCamera
from occlusion_ibvs_env.config import EnvConfig
from occlusion_ibvs_env.puma import DH_A, DH_ALPHA, DH_D, JOINT_LIMITS, Puma560, dh_frames, puma_urdf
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


# Robotics Toolbox for Python, ``models.DH.Puma560``: d1 = 26.45 inch (the pedestal), the
# other lengths in metres, alpha exactly +-pi/2; joint limits of Wang & Chen (1991), in degrees.
TOOLBOX_D = (26.45 * 0.0254, 0.0, 0.15005, 0.4318, 0.0, 0.0)
TOOLBOX_A = (0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0)
TOOLBOX_ALPHA = (math.pi / 2, 0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, 0.0)
TOOLBOX_QLIM_DEG = ((-160, 160), (-45, 225), (-225, 45), (-110, 170), (-100, 100), (-266, 266))


def _elementary(kind: str, v: float) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(v), math.sin(v)
    if kind == "Rz":
        T[:2, :2] = [[c, -s], [s, c]]
    elif kind == "Rx":
        T[1:3, 1:3] = [[c, -s], [s, c]]
    else:
        T["xyz".index(kind[1]), 3] = v
    return T


def _toolbox_fkine(q) -> np.ndarray:
    """Flange pose from the toolbox's table, as a product of elementary transforms.

    Written apart from :mod:`occlusion_ibvs_env.puma` (which uses the closed form of each
    link): ``T = prod_i Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``.
    """
    T = np.eye(4)
    for qi, d, a, alpha in zip(q, TOOLBOX_D, TOOLBOX_A, TOOLBOX_ALPHA, strict=True):
        T = T @ _elementary("Rz", qi) @ _elementary("Tz", d) @ _elementary("Tx", a) @ _elementary("Rx", alpha)
    return T


def test_dh_table_is_the_robotics_toolbox_puma560_to_all_digits():
    assert DH_D[0] == 0.67183 and abs(DH_D[0] - 26.45 * 0.0254) < 1e-15  # 26.45 in, not 0.6718
    np.testing.assert_allclose(DH_D, TOOLBOX_D, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(DH_A, TOOLBOX_A)
    np.testing.assert_array_equal(DH_ALPHA, TOOLBOX_ALPHA)
    np.testing.assert_array_equal(JOINT_LIMITS, np.array(TOOLBOX_QLIM_DEG) * (math.pi / 180))


@pytest.mark.parametrize("name,q,position,rotation", [
    # qz, the 'L' pose: x = a2 + a3, y = -d3, z = d1 + d4
    ("qz", (0, 0, 0, 0, 0, 0), (0.4318 + 0.0203, -0.15005, 0.67183 + 0.4318), np.eye(3)),
    # qr, arm up: x = a3, y = -d3, z = d1 + a2 + d4
    ("qr", (0, math.pi / 2, -math.pi / 2, 0, 0, 0), (0.0203, -0.15005, 0.67183 + 0.4318 + 0.4318), np.eye(3)),
    # qs, stretched along x: x = a2 + d4, y = -d3, z = d1 - a3; flange z along world x
    ("qs", (0, 0, -math.pi / 2, 0, 0, 0), (0.4318 + 0.4318, -0.15005, 0.67183 - 0.0203),
     [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
])
def test_forward_kinematics_at_the_toolbox_poses_by_hand(name, q, position, rotation):
    T = Puma560().forward_kinematics(np.array(q, float))
    np.testing.assert_allclose(T[:3, 3], position, rtol=0, atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], rotation, rtol=0, atol=1e-12)


def test_forward_kinematics_equals_the_toolbox_table_product():
    # qn, the toolbox's nominal pose: its documented fkine(qn) translation is (0.5963, -0.1501, -0.0144)
    # without the pedestal (MATLAB's mdl_puma560), so z = -0.0144 + d1 here
    qn = np.array([0, math.pi / 4, math.pi, 0, math.pi / 4, 0])
    T = Puma560().forward_kinematics(qn)
    np.testing.assert_allclose(T[:3, 3], (0.5963, -0.1501, -0.0144 + 0.67183), rtol=0, atol=6e-5)
    np.testing.assert_allclose(T[:3, :3], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)
    rng = np.random.default_rng(3)
    for q in [qn, *rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1], (20, 6))]:
        np.testing.assert_allclose(Puma560().forward_kinematics(q), _toolbox_fkine(q), rtol=0, atol=1e-14)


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
