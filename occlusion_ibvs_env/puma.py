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

Collision capsules (issue 13). The arm's links and the camera body are capsules (segment
``[a, b]`` swept by a ball of radius ``r``), each rigid with one DH frame and given in that
frame's coordinates (:data:`ARM_CAPSULES`); :func:`puma_urdf` writes exactly these as the
URDF links' ``<collision>`` *and* ``<visual>`` capsules, so what PyBullet sees, what is
rendered and what :func:`arm_capsules` computes are one shape:

============  =====  =================================  ===================================  =======
capsule       frame  a (frame coords, m)                b (frame coords, m)                  r (m)
============  =====  =================================  ===================================  =======
shoulder      1      ``(0, 0, 0)``                      ``(0, 0, d3)``: the shoulder offset   0.080
                                                        0.15005 along the joint-2 axis
upper_arm     2      ``(-a2, 0, d3)`` (shoulder end)    ``(0, 0, d3)`` (elbow end),           0.065
                                                        length ``a2 = 0.4318``
forearm       3      ``(0, 0, 0)`` (elbow)              ``(0, 0, d4)`` (wrist centre),        0.050
                                                        length ``d4 = 0.4318``
wrist         4      ``(0, 0, -0.05)``                  ``(0, 0, 0.05)``: along the joint-5   0.045
                                                        axis through the wrist centre
camera        6      ``(0, 0, 0)`` (flange = wrist      camera centre minus ``r`` along the   0.030
                     centre, ``d6 = 0``)                mount (ends *at* the lens)
============  =====  =================================  ===================================  =======

The upper arm and forearm lie in the plane offset by ``d3`` along the shoulder axis (the DH
model's shoulder offset; the real casting's ``+0.24 / -0.09`` m split is lumped into it), the
``a3 = 0.0203`` elbow step is covered by the radii. The radii approximate the PUMA 560's
link envelopes (shoulder housing ~16 cm, upper arm ~13 cm, forearm ~10 cm, wrist ~9 cm
across). The camera capsule's far cap ends at the camera centre, so it never enters the
camera's own image (near plane 1 cm). The pedestal (base link, the fixed column up to the
shoulder axis) has no capsule: it is fixed, so a barrier on it has no joint-rate gradient,
and no scene's obstacle comes near it.

This module is pure numpy; the PyBullet side lives in :mod:`occlusion_ibvs_env.sim`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg.lapack import dgesdd as _dgesdd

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


#: Wrist capsule half-length along the joint-5 axis (m).
_WRIST_HALF = 0.05

#: ``(name, DH frame, a, b, radius)`` of the arm's link capsules, endpoints in the frame's
#: coordinates (see the module docstring); the camera capsule follows from the camera mount
#: (:func:`camera_capsule_local`).
ARM_CAPSULES = (
    ("shoulder", 1, (0.0, 0.0, 0.0), (0.0, 0.0, float(DH_D[2])), 0.080),
    ("upper_arm", 2, (-float(DH_A[1]), 0.0, float(DH_D[2])), (0.0, 0.0, float(DH_D[2])), 0.065),
    ("forearm", 3, (0.0, 0.0, 0.0), (0.0, 0.0, float(DH_D[3])), 0.050),
    ("wrist", 4, (0.0, 0.0, -_WRIST_HALF), (0.0, 0.0, _WRIST_HALF), 0.045),
)
#: Radius of the camera body's capsule (m).
CAMERA_CAPSULE_RADIUS = 0.030


def camera_capsule_local(camera_offset) -> tuple[np.ndarray, np.ndarray]:
    """Camera capsule endpoints in the flange frame (DH frame 6): from the flange origin to
    the camera centre moved back by :data:`CAMERA_CAPSULE_RADIUS` (a point at the flange
    when the camera is closer than that)."""
    c = np.asarray(camera_offset, dtype=float)
    length = float(np.linalg.norm(c))
    r = CAMERA_CAPSULE_RADIUS
    b = c * (1.0 - r / length) if length > r else np.zeros(3)
    return np.zeros(3), b


class ArmCapsules:
    """The arm's capsules at a joint configuration, with the endpoints' Jacobians.

    Built once per camera mount; :meth:`endpoints` and :meth:`jacobians` take the DH frames
    (:func:`dh_frames`). Capsule ``l`` is rigid with DH frame ``k_l``, which joints
    ``1..k_l`` move, so the world linear velocity of an endpoint ``x`` is
    ``sum_{i < k_l} z_i x (x - p_i) dq_{i+1}/dt`` (``z_i``, ``p_i`` the axis and origin of
    frame ``i``; joint ``i + 1`` turns about ``z_i``): column ``i`` of ``Ja`` is
    ``z_i x (a - p_i)`` for ``i < k_l`` and zero beyond.

    These numpy methods are the reference; the env runs the same formulas as compiled loops
    (:mod:`occlusion_ibvs_env._arm_kernels`, tested equal to them).

    Args:
        camera_offset: ``(3,)`` camera position in the flange frame (m).
    """

    def __init__(self, camera_offset):
        cam_a, cam_b = camera_capsule_local(camera_offset)
        self.names = [c[0] for c in ARM_CAPSULES] + ["camera"]
        self.frame_index = np.array([c[1] for c in ARM_CAPSULES] + [N_JOINTS])
        self.local_a = np.array([c[2] for c in ARM_CAPSULES] + [cam_a], dtype=float)
        self.local_b = np.array([c[3] for c in ARM_CAPSULES] + [cam_b], dtype=float)
        self.radius = np.array([c[4] for c in ARM_CAPSULES] + [CAMERA_CAPSULE_RADIUS])
        L = len(self.names)
        # joint i moves capsule l iff i < frame_index[l]: (L, 6) mask, doubled for the a/b stack
        self._mask = (np.arange(N_JOINTS)[None, :] < self.frame_index[:, None]).astype(float)
        self._mask2 = np.concatenate((self._mask, self._mask))[:, None, :]
        self._local = np.concatenate((self.local_a, self.local_b))  # (2L, 3)
        self._fidx = np.concatenate((self.frame_index, self.frame_index))
        self.n = L

    def endpoints(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World endpoints ``(a (L, 3), b (L, 3))``."""
        F = frames[self._fidx]
        P = (F[:, :3, :3] @ self._local[:, :, None])[:, :, 0] + F[:, :3, 3]
        return P[: self.n], P[self.n:]

    def jacobians(self, frames: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(Ja (L, 3, 6), Jb (L, 3, 6))``: ``a_dot = Ja @ qd`` in the world frame.

        ``z_i x (x - p_i) = z_i x x - z_i x p_i``, written with outer products over the
        points ``x`` and the joints ``i``.
        """
        z = frames[:N_JOINTS, :3, 2]  # (6, 3)
        zp = _cross_rows(z, frames[:N_JOINTS, :3, 3])
        X = np.concatenate((a, b))  # (2L, 3)
        out = np.empty((len(X), 3, N_JOINTS))
        mo = np.multiply.outer
        out[:, 0] = mo(X[:, 2], z[:, 1]) - mo(X[:, 1], z[:, 2]) - zp[:, 0]
        out[:, 1] = mo(X[:, 0], z[:, 2]) - mo(X[:, 2], z[:, 0]) - zp[:, 1]
        out[:, 2] = mo(X[:, 1], z[:, 0]) - mo(X[:, 0], z[:, 1]) - zp[:, 2]
        out *= self._mask2
        return out[: self.n], out[self.n:]


def _cross_b(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis with broadcasting, written out (faster than ``np.cross``)."""
    a, b = np.broadcast_arrays(a, b)
    out = np.empty(a.shape)
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def camera_jacobian_derivatives(frames: np.ndarray, T_c: np.ndarray) -> np.ndarray:
    """``dJ_cam / dq_j`` for ``j = 0..5``, ``(6, 6, 6)`` indexed ``[j, row, column]``.

    Derivation. With ``z_i``, ``p_i`` the axis and origin of DH frame ``i`` (joint ``i + 1``
    turns about ``z_i``), ``p_c``, ``R`` the camera position and rotation, the world
    columns are ``V_i = z_i x (p_c - p_i)`` and ``z_i``, and ``J_cam[:, i] = [R^T V_i; R^T z_i]``.
    Joint ``j`` rotates every frame after it rigidly about ``z_j`` through ``p_j``:
    ``dz_i/dq_j = z_j x z_i`` and ``dp_i/dq_j = z_j x (p_i - p_j)`` for ``i > j`` (zero
    otherwise), ``dp_c/dq_j = z_j x (p_c - p_j) = V_j`` and ``dR/dq_j = [z_j]_x R`` for every
    ``j``, so ``d(R^T x)/dq_j = R^T (dx/dq_j - z_j x x)``.

    * ``i > j``: ``V_i`` and ``z_i`` turn rigidly with the camera (``dV_i = z_j x V_i``,
      ``dz_i = z_j x z_i``): the camera-frame column does not change, derivative 0.
    * ``i <= j``: ``z_i`` is fixed and ``d(p_c - p_i) = V_j``, so
      ``d/dq_j J_cam[:, i] = [R^T (z_i x V_j - z_j x V_i); R^T (z_i x z_j)]``.
    """
    z = frames[:N_JOINTS, :3, 2]
    p = frames[:N_JOINTS, :3, 3]
    R = T_c[:3, :3]
    V = _cross_b(z, T_c[:3, 3] - p)  # (6, 3) world linear columns
    # index [j, i]: z_i x V_j - z_j x V_i and z_i x z_j
    dv = _cross_b(z[None, :, :], V[:, None, :]) - _cross_b(z[:, None, :], V[None, :, :])
    dw = _cross_b(z[None, :, :], z[:, None, :])
    keep = (np.arange(N_JOINTS)[None, :] <= np.arange(N_JOINTS)[:, None])[..., None]  # i <= j
    dv, dw = dv * keep, dw * keep
    out = np.empty((N_JOINTS, 6, N_JOINTS))
    out[:, :3, :] = np.einsum("ab,jia->jbi", R, dv)  # R^T x for each (j, i)
    out[:, 3:, :] = np.einsum("ab,jia->jbi", R, dw)
    return out


def sigma_min_and_gradient(J_cam: np.ndarray, frames: np.ndarray, T_c: np.ndarray,
                           svd: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                           ) -> tuple[float, np.ndarray, float]:
    """Smallest singular value of ``J_cam``, its gradient ``d sigma_min / dq`` and the gap.

    ``d sigma_min / dq_j = u^T (dJ_cam/dq_j) v`` with ``u``, ``v`` the left/right singular
    vectors of ``sigma_min`` (their common sign cancels) and ``dJ_cam/dq_j`` of
    :func:`camera_jacobian_derivatives`, contracted without forming it: with the world
    vectors ``U_v = R u[:3]``, ``U_w = R u[3:]`` and the triple product
    ``U . (x x y) = y . (U x x)``,

    ``u^T dJ_j v = sum_{i <= j} v_i (V_j . A_i - V_i . A_j + z_j . B_i)``,
    ``A_i = U_v x z_i``, ``B_i = U_w x z_i``.

    Where ``sigma_min`` is simple (``gap = sigma_5 - sigma_6 > 0``) this is the exact
    gradient (first-order perturbation of a simple singular value). Where the two smallest
    are (nearly) equal, ``sigma_min`` is not differentiable there: the vector returned is
    the gradient of the branch whose singular vectors LAPACK returned (one element of the
    generalized gradient), and it may jump between nearby configurations; the gap is
    returned so a consumer can tell (treat a gap below ~1e-6 as such a point). The same
    holds at ``sigma_min = 0``.

    Args:
        svd: ``(U, S, Vt)`` of ``J_cam`` if already computed.

    Returns:
        ``(sigma_min, grad (6,), gap)``.
    """
    U, S, Vt = _svd(J_cam) if svd is None else svd
    u, v = U[:, -1], Vt[-1]
    z = frames[:N_JOINTS, :3, 2]
    V = _cross_rows(z, T_c[:3, 3] - frames[:N_JOINTS, :3, 3])
    R = T_c[:3, :3]
    Uv, Uw = R @ u[:3], R @ u[3:]
    # A_i = Uv x z_i = S(Uv) z_i, so V_j . A_i = (V S(Uv) z^T)[j, i]; likewise z_j . B_i
    Sv = np.array([[0.0, -Uv[2], Uv[1]], [Uv[2], 0.0, -Uv[0]], [-Uv[1], Uv[0], 0.0]])
    Sw = np.array([[0.0, -Uw[2], Uw[1]], [Uw[2], 0.0, -Uw[0]], [-Uw[1], Uw[0], 0.0]])
    zt = z.T
    M = V @ Sv @ zt  # M[j, i] = V_j . A_i
    G = M - M.T + z @ Sw @ zt  # G[j, i], used for i <= j
    G *= _LOWER
    grad = G @ v
    return float(S[-1]), grad, float(S[-2] - S[-1])


_LOWER = np.tril(np.ones((N_JOINTS, N_JOINTS)))


def _svd(J: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(U, S, Vt)`` by LAPACK's ``dgesdd`` (``np.linalg.svd``'s routine, without its overhead)."""
    U, S, Vt, info = _dgesdd(J)
    if info != 0:  # pragma: no cover - dgesdd does not fail on finite 6x6 input
        return np.linalg.svd(J)
    return U, S, Vt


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

    Links 1-4 and the flange carry the capsules of :data:`ARM_CAPSULES` and the camera body
    (:func:`camera_capsule_local`) as identical ``<visual>`` and ``<collision>`` shapes
    (the env steps kinematically, so inertias are nominal); links 5 and 6 have none (the
    wrist capsule covers them), the base keeps its visual pedestal. Joint ``i`` sits on link ``i-1`` with origin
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

    def capsule_xml(a, b, radius: float, colour: str, tag: str) -> str:
        # a URDF capsule is centred on its origin, along its local z, ``length`` between the
        # two cap centres; roll-pitch (yaw 0) turns z onto the unit direction (dx, dy, dz):
        # Ry(p) Rx(r) z = (cos r sin p, -sin r, cos r cos p).
        a, b = np.asarray(a, float), np.asarray(b, float)
        mid, d = 0.5 * (a + b), b - a
        length = float(np.linalg.norm(d))
        u = d / length if length > 0 else np.array([0.0, 0.0, 1.0])
        roll, pitch = math.atan2(-u[1], math.hypot(u[0], u[2])), math.atan2(u[0], u[2])
        geom = (f'<origin xyz="{mid[0]:.9f} {mid[1]:.9f} {mid[2]:.9f}" rpy="{roll:.12f} {pitch:.12f} 0"/>'
                f'<geometry><capsule radius="{radius:.6f}" length="{length:.9f}"/></geometry>')
        if tag == "visual":
            mat = "m" + colour.replace(" ", "_")
            return f'<visual>{geom}<material name="{mat}"><color rgba="{colour}"/></material></visual>'
        return f'<collision>{geom}</collision>'

    def link_shapes(frame: int, to_link: np.ndarray, colour: str) -> str:
        # capsules rigid with DH frame ``frame``, written in the URDF link's coordinates
        out = []
        caps = [c for c in ARM_CAPSULES if c[1] == frame]
        if frame == N_JOINTS:
            cam_a, cam_b = camera_capsule_local(camera_offset)
            caps.append(("camera", frame, cam_a, cam_b, CAMERA_CAPSULE_RADIUS))
        for _, _, a, b, r in caps:
            a_l = to_link[:3, :3] @ np.asarray(a, float) + to_link[:3, 3]
            b_l = to_link[:3, :3] @ np.asarray(b, float) + to_link[:3, 3]
            out.append(capsule_xml(a_l, b_l, r, colour, "visual") + capsule_xml(a_l, b_l, r, colour, "collision"))
        return "".join(out)

    def dh_offset(i: int) -> np.ndarray:
        # DH frame i+1 in URDF link i+1's coordinates: Tz(d) Tx(a) Rx(alpha)
        ca, sa = math.cos(DH_ALPHA[i]), math.sin(DH_ALPHA[i])
        return np.array([[1.0, 0, 0, DH_A[i]], [0, ca, -sa, 0], [0, sa, ca, DH_D[i]], [0, 0, 0, 1]])

    inertial = ('<inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="1.0"/>'
                '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>')
    parts = ['<?xml version="1.0"?>', '<robot name="puma560">',
             f'<link name="base">{inertial}<visual><origin xyz="0 0 0.25" rpy="0 0 0"/>'
             '<geometry><cylinder radius="0.08" length="0.5"/></geometry>'
             '<material name="base"><color rgba="0.3 0.3 0.3 1"/></material></visual></link>']
    parent = "base"
    for i in range(N_JOINTS):
        lo, hi = JOINT_LIMITS[i]
        colour = "0.75 0.75 0.78 1" if i % 2 == 0 else "0.35 0.45 0.65 1"
        parts.append(f'<link name="link{i + 1}">{inertial}{link_shapes(i + 1, dh_offset(i), colour)}</link>')
        parts.append(f'<joint name="joint{i + 1}" type="revolute"><parent link="{parent}"/>'
                     f'<child link="link{i + 1}"/>{origin(i - 1)}<axis xyz="0 0 1"/>'
                     f'<limit lower="{lo:.8f}" upper="{hi:.8f}" effort="100" velocity="10"/></joint>')
        parent = f"link{i + 1}"
    cx, cy, cz = (float(v) for v in camera_offset)
    rr, rp, ry = (float(v) for v in camera_rpy)
    # the flange link's frame is DH frame 6 (link 6 plus the fixed origin below): the camera body
    parts.append(f'<link name="flange">{inertial}{link_shapes(N_JOINTS, np.eye(4), "0.1 0.1 0.1 1")}</link>')
    parts.append(f'<joint name="flange_joint" type="fixed"><parent link="link6"/><child link="flange"/>'
                 f'{origin(N_JOINTS - 1)}</joint>')
    parts.append(f'<link name="camera">{inertial}</link>')
    parts.append(f'<joint name="camera_joint" type="fixed"><parent link="flange"/><child link="camera"/>'
                 f'<origin xyz="{cx:.6f} {cy:.6f} {cz:.6f}" rpy="{rr:.12f} {rp:.12f} {ry:.12f}"/></joint>')
    parts.append("</robot>")
    return "\n".join(parts)
