"""Arm-state fixtures for the joint-space shield tests, from the env's PUMA 560 kinematics.

Built here from ``occlusion_ibvs_env.puma`` (tests may import the env; ``safety`` may not),
independently of the env's own ``arm_state()``: capsules between consecutive DH frame
origins (links 2-6, the base link cannot reach an obstacle) plus the camera body (flange
to camera origin), their endpoint Jacobians by the geometric formula
``z_{j-1} x (p - p_{j-1})`` for the joints before the point, and ``sigma_min`` with a
central-difference gradient (the env provides an analytic one).
"""

from __future__ import annotations

import numpy as np

from occlusion_ibvs_env.puma import JOINT_LIMITS, Puma560, dh_frames
from safety import ArmState

CAMERA = np.eye(4)
CAMERA[:3, 3] = [0.0, 0.0, 0.08]
ROBOT = Puma560(CAMERA)
DT = 0.02
QD_MAX = np.full(6, 2.0)
#: (start frame, end frame) of each link capsule; -1 is the camera origin.
SEGMENTS = ((1, 2), (2, 3), (3, 4), (6, -1))  # frames 4-6 share the wrist centre
RADII = np.array([0.06, 0.05, 0.05, 0.035])


def sigma_min(q) -> float:
    J, _ = ROBOT.camera_jacobian(np.asarray(q, float))
    return float(np.linalg.svd(J, compute_uv=False)[-1])


def sigma_min_grad_fd(q, h=1e-6) -> np.ndarray:
    g = np.empty(6)
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        g[k] = (sigma_min(q + e) - sigma_min(q - e)) / (2 * h)
    return g


def points(q) -> tuple[np.ndarray, np.ndarray]:
    """Capsule endpoints ``(a (L, 3), b (L, 3))`` at ``q``."""
    F = dh_frames(np.asarray(q, float))
    cam = (F[-1] @ CAMERA)[:3, 3]
    pt = [F[i][:3, 3] if i >= 0 else cam for i in range(7)] + [cam]
    a = np.array([pt[s] for s, _ in SEGMENTS])
    b = np.array([pt[e] if e >= 0 else cam for _, e in SEGMENTS])
    return a, b


def point_jacobian(F, p, upto) -> np.ndarray:
    """World linear-velocity Jacobian of a point ``p`` moved by joints ``1..upto``."""
    J = np.zeros((3, 6))
    for j in range(upto):
        z, o = F[j][:3, 2], F[j][:3, 3]
        J[:, j] = np.cross(z, p - o)
    return J


def capsule_jacobians(q) -> tuple[np.ndarray, np.ndarray]:
    F = dh_frames(np.asarray(q, float))
    a, b = points(q)
    Ja = np.array([point_jacobian(F, a[i], s) for i, (s, _) in enumerate(SEGMENTS)])
    Jb = np.array([point_jacobian(F, b[i], 6 if e < 0 else e) for i, (_, e) in enumerate(SEGMENTS)])
    return Ja, Jb


def random_q(rng, margin=0.3) -> np.ndarray:
    """Joint angles near the env's working pose (well inside the limits)."""
    q0 = np.radians([0.0, 45.0, -180.0, 0.0, 45.0, 0.0])
    q = q0 + rng.uniform(-margin, margin, 6)
    return np.clip(q, JOINT_LIMITS[:, 0] + 0.05, JOINT_LIMITS[:, 1] - 0.05)


def make_arm(q, centers=None, velocities=None, radii=None, present=None, q_min=None, q_max=None,
             qd_max=QD_MAX) -> ArmState:
    q = np.asarray(q, float)
    J, _ = ROBOT.camera_jacobian(q)
    a, b = points(q)
    Ja, Jb = capsule_jacobians(q)
    centers = np.zeros((0, 3)) if centers is None else np.atleast_2d(np.asarray(centers, float))
    M = centers.shape[0]
    velocities = np.zeros((M, 3)) if velocities is None else np.atleast_2d(np.asarray(velocities, float))
    radii = np.full(M, 0.05) if radii is None else np.asarray(radii, float).reshape(M)
    present = np.ones(M, dtype=bool) if present is None else np.asarray(present, dtype=bool)
    return ArmState(
        q=q, q_min=JOINT_LIMITS[:, 0] if q_min is None else q_min, q_max=JOINT_LIMITS[:, 1] if q_max is None else q_max,
        qd_max=qd_max, dt=DT, J_cam=J, sigma_min=sigma_min(q), sigma_min_grad=sigma_min_grad_fd(q),
        capsule_a=a, capsule_b=b, capsule_radius=RADII, capsule_Ja=Ja, capsule_Jb=Jb,
        sphere_center=centers, sphere_velocity=velocities, sphere_radius=radii, sphere_present=present,
        capsule_names=("upper_arm", "offset", "forearm", "camera"),
    )


def spheres_near_arm(rng, q, M, clearance=(0.03, 0.15), speed=0.3):
    """``M`` spheres each near a random capsule (surface distance in ``clearance``), moving
    at ``speed`` in a random direction."""
    a, b = points(q)
    centers, vel = [], []
    for _ in range(M):
        i = rng.integers(len(SEGMENTS))
        t = rng.uniform(0.1, 0.9)
        p = a[i] + t * (b[i] - a[i])
        u = b[i] - a[i]
        d = rng.normal(size=3)
        d -= u * (d @ u) / (u @ u)
        d /= np.linalg.norm(d)
        dist = RADII[i] + 0.05 + rng.uniform(*clearance)
        centers.append(p + dist * d)
        v = rng.normal(size=3)
        vel.append(speed * v / np.linalg.norm(v))
    return np.array(centers), np.array(vel)
