"""PUMA 560 kinematics from the standard Denavit-Hartenberg table, and its URDF.

The DH table is the one of Corke's Robotics Toolbox for Python (``models.DH.Puma560``,
kinematic values of Corke & Armstrong-Helouvry 1994), with the base at the world origin and
the toolbox's pedestal ``d1 = 26.45 in = 0.67183 m`` (mounting surface to shoulder axis; an
earlier release rounded it to 0.672 m, and the MATLAB toolbox's ``mdl_puma560`` has
``d1 = 0``, the arm without its pedestal):

=====  =========  ========  ==========  =============================
joint  d (m)      a (m)     alpha       limits (deg, Wang-Chen 1991)
=====  =========  ========  ==========  =============================
1      0.67183    0         +90 deg     [-160, 160]
2      0          0.4318    0           [-45, 225]
3      0.15005    0.0203    -90 deg     [-225, 45]
4      0.4318     0         +90 deg     [-110, 170]
5      0          0         -90 deg     [-100, 100]
6      0          0         0           [-266, 266]
=====  =========  ========  ==========  =============================

The joint limits are Wang & Chen's (IEEE Trans. RA 7(4), 1991), as in the MATLAB toolbox
and the Python toolbox's earlier release. Its release with ``d1 = 26.45 in`` narrows joints
2-4 to ``[-110, 110]``, ``[-135, 135]`` and ``[-266, 266]`` deg (Wang-Chen's kept in
comments); those would exclude this project's desired pose (``q3 = -180`` deg) and the
toolbox's own nominal pose ``qn`` (``q3 = 180`` deg), so the Wang-Chen limits stay.

Link ``i`` moves frame ``i-1`` to frame ``i`` by
``A_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``; the flange is frame 6,
``T_6 = A_1 ... A_6``.

The URDF is generated from the same table (:func:`puma_urdf`). URDF applies a joint's fixed
origin *before* its rotation, whereas DH rotates first, so URDF link ``i`` is placed at
``T_{i-1} Rz(q_i)`` and joint ``i+1`` carries the origin ``Tz(d_i) Tx(a_i) Rx(alpha_i)``;
a fixed joint then adds the last link's origin to reach the flange. The tests check that
PyBullet's link frames equal these DH frames.

This module is pure numpy; the PyBullet side lives in :mod:`occlusion_ibvs_env.sim`.
"""

from __future__ import annotations

import math

import numpy as np

#: ``d1`` is the toolbox's pedestal height, 26.45 in = 0.67183 m exactly.
DH_D = np.array([0.67183, 0.0, 0.15005, 0.4318, 0.0, 0.0])
DH_A = np.array([0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([math.pi / 2, 0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, 0.0])
JOINT_LIMITS = np.radians([[-160.0, 160.0], [-45.0, 225.0], [-225.0, 45.0],
                           [-110.0, 170.0], [-100.0, 100.0], [-266.0, 266.0]])
N_JOINTS = 6


_COS_ALPHA = np.cos(DH_ALPHA)
_SIN_ALPHA = np.sin(DH_ALPHA)


def link_transforms(q: np.ndarray) -> np.ndarray:
    """``A_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`` for all six links, ``(6, 4, 4)``.

    Closed form: ``[[c, -s ca, s sa, a c], [s, c ca, -c sa, a s], [0, sa, ca, d], [0, 0, 0, 1]]``.
    """
    c, s = np.cos(q), np.sin(q)
    A = np.zeros((N_JOINTS, 4, 4))
    A[:, 0, 0] = c
    A[:, 0, 1] = -s * _COS_ALPHA
    A[:, 0, 2] = s * _SIN_ALPHA
    A[:, 0, 3] = DH_A * c
    A[:, 1, 0] = s
    A[:, 1, 1] = c * _COS_ALPHA
    A[:, 1, 2] = -c * _SIN_ALPHA
    A[:, 1, 3] = DH_A * s
    A[:, 2, 1] = _SIN_ALPHA
    A[:, 2, 2] = _COS_ALPHA
    A[:, 2, 3] = DH_D
    A[:, 3, 3] = 1.0
    return A


def dh_frames(q: np.ndarray) -> np.ndarray:
    """World poses of DH frames ``0..6`` as a ``(7, 4, 4)`` array (frame 6 is the flange)."""
    A = link_transforms(np.asarray(q, dtype=float))
    frames = np.empty((N_JOINTS + 1, 4, 4))
    frames[0] = np.eye(4)
    frames[1] = A[0]
    for i in range(1, N_JOINTS):
        np.matmul(frames[i], A[i], out=frames[i + 1])
    return frames


def _cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of ``(n, 3)`` arrays (``np.cross`` is slow for small inputs)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


class Puma560:
    """Kinematics of the PUMA 560: forward kinematics, geometric Jacobian and limits.

    Args:
        flange_to_camera: ``(4, 4)`` fixed pose of the camera in the flange frame.
    """

    joint_limits = JOINT_LIMITS

    def __init__(self, flange_to_camera: np.ndarray | None = None):
        self.flange_to_camera = np.eye(4) if flange_to_camera is None else np.asarray(flange_to_camera, float)

    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """World pose ``(4, 4)`` of the flange (DH frame 6) at joint angles ``q`` (rad)."""
        return dh_frames(np.asarray(q, dtype=float))[-1]

    def jacobian(self, q: np.ndarray, frames: np.ndarray | None = None) -> np.ndarray:
        """Geometric Jacobian ``(6, 6)`` of the flange origin, in the world frame.

        ``[v; w] = J(q) dq/dt`` with column ``i``: ``[z_{i-1} x (p_6 - p_{i-1}); z_{i-1}]``,
        ``v`` the linear velocity of the flange origin and ``w`` the angular velocity, both
        in world coordinates.
        """
        if frames is None:
            frames = dh_frames(np.asarray(q, dtype=float))
        z = frames[:-1, :3, 2]
        p = frames[:-1, :3, 3]
        J = np.empty((6, N_JOINTS))
        J[:3] = _cross_rows(z, frames[-1, :3, 3] - p).T
        J[3:] = z.T
        return J

    def camera_pose(self, q: np.ndarray, frames: np.ndarray | None = None) -> np.ndarray:
        """World pose ``(4, 4)`` of the camera."""
        if frames is None:
            frames = dh_frames(np.asarray(q, dtype=float))
        return frames[-1] @ self.flange_to_camera

    def camera_jacobian(self, q: np.ndarray, frames: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Jacobian ``(6, 6)`` from joint rates to the camera twist *in the camera frame*.

        The camera origin moves as ``v_c = sum_i z_{i-1} x (p_c - p_{i-1}) dq_i/dt`` (the
        flange formula with the camera origin as the point); both parts are then expressed
        in the camera frame, ``[R^T v_c; R^T w]`` with ``R`` the camera rotation.

        Returns:
            ``(J_cam, T_world_camera)``.
        """
        if frames is None:
            frames = dh_frames(np.asarray(q, dtype=float))
        T_c = frames[-1] @ self.flange_to_camera
        z = frames[:-1, :3, 2]
        R = T_c[:3, :3]
        J = np.empty((6, N_JOINTS))
        J[:3] = (_cross_rows(z, T_c[:3, 3] - frames[:-1, :3, 3]) @ R).T
        J[3:] = (z @ R).T
        return J, T_c


def puma_urdf(camera_offset: np.ndarray, camera_rpy: np.ndarray = (0.0, 0.0, 0.0)) -> str:
    """URDF text of the PUMA 560 generated from the DH table, with a camera link.

    Links are simple capsules/boxes for rendering only (the env steps kinematically, so
    inertias are nominal). Joint ``i`` sits on link ``i-1`` with origin
    ``Tz(d_{i-1}) Tx(a_{i-1}) Rx(alpha_{i-1})`` (identity for joint 1) and rotates about
    its local ``z``; see the module docstring.

    Args:
        camera_offset: ``(3,)`` camera position in the flange frame (m).
        camera_rpy: ``(3,)`` URDF roll-pitch-yaw (rad) of the camera in the flange frame,
            ``R = Rz(yaw) Ry(pitch) Rx(roll)``.
    """

    def origin(i: int) -> str:
        if i < 0:
            return '<origin xyz="0 0 0" rpy="0 0 0"/>'
        return f'<origin xyz="{DH_A[i]:.6f} 0 {DH_D[i]:.6f}" rpy="{DH_ALPHA[i]:.12f} 0 0"/>'

    def visual(i: int) -> str:
        # A cylinder from the joint axis along the next link's offset, for the picture only.
        length = max(float(np.hypot(DH_A[i], DH_D[i])), 0.06)
        if DH_A[i] > DH_D[i]:
            geom_origin = f'<origin xyz="{DH_A[i] / 2:.5f} 0 {DH_D[i]:.5f}" rpy="0 1.5707963 0"/>'
        else:
            geom_origin = f'<origin xyz="{DH_A[i]:.5f} 0 {DH_D[i] / 2:.5f}" rpy="0 0 0"/>'
        colour = "0.75 0.75 0.78 1" if i % 2 == 0 else "0.35 0.45 0.65 1"
        return (f'<visual>{geom_origin}<geometry><cylinder radius="0.045" length="{length:.5f}"/></geometry>'
                f'<material name="m{i}"><color rgba="{colour}"/></material></visual>')

    inertial = ('<inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="1.0"/>'
                '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>')
    parts = ['<?xml version="1.0"?>', '<robot name="puma560">',
             f'<link name="base">{inertial}<visual><origin xyz="0 0 0.25" rpy="0 0 0"/>'
             '<geometry><cylinder radius="0.08" length="0.5"/></geometry>'
             '<material name="base"><color rgba="0.3 0.3 0.3 1"/></material></visual></link>']
    parent = "base"
    for i in range(N_JOINTS):
        lo, hi = JOINT_LIMITS[i]
        parts.append(f'<link name="link{i + 1}">{inertial}{visual(i)}</link>')
        parts.append(f'<joint name="joint{i + 1}" type="revolute"><parent link="{parent}"/>'
                     f'<child link="link{i + 1}"/>{origin(i - 1)}<axis xyz="0 0 1"/>'
                     f'<limit lower="{lo:.8f}" upper="{hi:.8f}" effort="100" velocity="10"/></joint>')
        parent = f"link{i + 1}"
    cx, cy, cz = (float(v) for v in camera_offset)
    rr, rp, ry = (float(v) for v in camera_rpy)
    parts.append(f'<link name="flange">{inertial}</link>')
    parts.append(f'<joint name="flange_joint" type="fixed"><parent link="link6"/><child link="flange"/>'
                 f'{origin(N_JOINTS - 1)}</joint>')
    parts.append(f'<link name="camera">{inertial}<visual><origin xyz="0 0 {-cz / 2:.5f}" rpy="0 0 0"/>'
                 f'<geometry><box size="0.05 0.05 {max(cz, 0.02):.5f}"/></geometry>'
                 '<material name="cam"><color rgba="0.1 0.1 0.1 1"/></material></visual></link>')
    parts.append(f'<joint name="camera_joint" type="fixed"><parent link="flange"/><child link="camera"/>'
                 f'<origin xyz="{cx:.6f} {cy:.6f} {cz:.6f}" rpy="{rr:.12f} {rp:.12f} {ry:.12f}"/></joint>')
    parts.append("</robot>")
    return "\n".join(parts)
