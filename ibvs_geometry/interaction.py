"""Interaction matrices (image Jacobians) of points and of a sphere's normalized radius.

All rows map the camera twist ``V = [vx, vy, vz, wx, wy, wz]`` (camera frame, m/s and
rad/s) to the rate of an image quantity, for a static scene point whose camera-frame motion
is ``dP/dt = -v - w x P``.
"""

from __future__ import annotations

import numpy as np


def point_velocity_camera(points_cam: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Camera-frame velocity of static points under the camera twist: ``dP/dt = -v - w x P``."""
    points_cam = np.asarray(points_cam, dtype=float)
    twist = np.asarray(twist, dtype=float)
    return -twist[:3] - np.cross(twist[3:], points_cam)


def depth_rate(x, y, Z, twist: np.ndarray):
    """Rate of the depth of static points under the camera twist ``V = (v, w)``.

    The ``z`` row of ``dP/dt = -v - w x P`` with ``X = x Z``, ``Y = y Z``:

    .. math::  \\dot Z = -v_z - (w_x Y - w_y X) = -v_z - Z (w_x y - w_y x)

    This is the depth model of the MPC's nonlinear prediction, and the ``Z`` rate behind
    :func:`radius_interaction_row` (``d(R/Z)/dt = -R \\dot Z / Z^2``).

    Args:
        x, y: normalized coordinates (scalars or arrays of one shape).
        Z: depths in metres, broadcastable with ``x``.
        twist: ``(6,)`` camera twist ``[vx, vy, vz, wx, wy, wz]``.

    Returns:
        ``dZ/dt`` (m/s), with the broadcast shape of ``x, y, Z``.
    """
    return -twist[2] - Z * (twist[3] * y - twist[4] * x)


def point_interaction_matrix(x, y, Z) -> np.ndarray:
    """Interaction matrix of an image point (Chaumette and Hutchinson 2006, eq. 11).

    .. math::

        L(x, y, Z) = \\begin{bmatrix}
            -1/Z & 0 & x/Z & x y & -(1 + x^2) & y \\\\
            0 & -1/Z & y/Z & 1 + y^2 & -x y & -x
        \\end{bmatrix},
        \\qquad \\dot s = L V

    Args:
        x, y: normalized coordinates; scalars or arrays of one shape ``S``.
        Z: depth in metres (> 0), broadcastable to ``S``.

    Returns:
        ``(2, 6)`` for scalar inputs, else ``S + (2, 6)``.
    """
    if isinstance(x, float) and isinstance(y, float) and isinstance(Z, float):  # scalar fast path
        x, y, Z = float(x), float(y), float(Z)
        iz = 1.0 / Z
        return np.array([[-iz, 0.0, x * iz, x * y, -(1.0 + x * x), y], [0.0, -iz, y * iz, 1.0 + y * y, -x * y, -x]])
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    Z = np.asarray(Z, float)
    if not (x.shape == y.shape == Z.shape):  # (broadcasting is slow; the shield calls this per step)
        x, y, Z = np.broadcast_arrays(x, y, Z)
    inv_z = 1.0 / Z
    out = np.zeros(x.shape + (2, 6))
    out[..., 0, 0] = -inv_z
    out[..., 0, 2] = x * inv_z
    out[..., 0, 3] = x * y
    out[..., 0, 4] = -(1.0 + x * x)
    out[..., 0, 5] = y
    out[..., 1, 1] = -inv_z
    out[..., 1, 2] = y * inv_z
    out[..., 1, 3] = 1.0 + y * y
    out[..., 1, 4] = -x * y
    out[..., 1, 5] = -x
    return out


def interaction_matrix_gradients(x, y, Z) -> tuple[np.ndarray, np.ndarray]:
    """Partial derivatives of ``L(x, y, Z)`` with respect to ``x`` and ``y``.

    .. math::

        \\partial_x L = \\begin{bmatrix} 0 & 0 & 1/Z & y & -2x & 0 \\\\
                                         0 & 0 & 0 & 0 & -y & -1 \\end{bmatrix}, \\quad
        \\partial_y L = \\begin{bmatrix} 0 & 0 & 0 & x & 0 & 1 \\\\
                                         0 & 0 & 1/Z & 2y & -x & 0 \\end{bmatrix}

    so the 2x2 Jacobian of the image velocity, ``J(V) = d(L V)/d(x, y)``, has columns
    ``dLdx V`` and ``dLdy V``: it is linear in ``V``. Second derivatives of ``L V`` do not
    involve ``Z`` and third derivatives vanish (``L V`` is quadratic in ``x, y``).

    The shield's robust certificate (``safety.barriers.robust_coefficients``) builds its
    first- and second-order noise terms from these; they are tested against central
    differences of :func:`point_interaction_matrix`.

    Returns:
        ``dLdx``, ``dLdy``, each ``S + (2, 6)`` for inputs of shape ``S``.
    """
    x, y, Z = np.asarray(x, float), np.asarray(y, float), np.asarray(Z, float)
    if not x.shape == y.shape == Z.shape:  # (same-shape inputs, the shield's case, skip broadcasting)
        x, y, Z = np.broadcast_arrays(x, y, Z)
    dx = np.zeros(x.shape + (2, 6))
    dy = np.zeros(x.shape + (2, 6))
    inv_z = 1.0 / Z
    dx[..., 0, 2] = inv_z
    dx[..., 0, 3] = y
    dx[..., 0, 4] = -2.0 * x
    dx[..., 1, 4] = -y
    dx[..., 1, 5] = -1.0
    dy[..., 0, 3] = x
    dy[..., 0, 5] = 1.0
    dy[..., 1, 2] = inv_z
    dy[..., 1, 3] = 2.0 * y
    dy[..., 1, 4] = -x
    return dx, dy


def interaction_matrix_stack(features: np.ndarray, depths: np.ndarray) -> np.ndarray:
    """Stacked interaction matrix ``(2n, 6)`` of ``n`` points, rows ``[x_1, y_1, x_2, ...]``.

    Args:
        features: ``(n, 2)`` normalized coordinates.
        depths: ``(n,)`` depths in metres.
    """
    features = np.asarray(features, dtype=float)
    L = point_interaction_matrix(features[:, 0], features[:, 1], depths)
    return L.reshape(-1, 6)


def radius_interaction_row(x_o: float, y_o: float, Z_o: float, R: float) -> np.ndarray:
    """Rate row of the paper's normalized sphere radius ``R_n = R / Z_o``.

    With ``dZ_o/dt = -vz - Z_o (wx y_o - wy x_o)`` for the static sphere centre,

    .. math::

        \\dot R_n = -\\frac{R}{Z_o^2} \\dot Z_o = L_r V, \\qquad
        L_r = [0, 0, R/Z_o^2, R y_o/Z_o, -R x_o/Z_o, 0]

    Returns:
        ``(6,)`` row.
    """
    return np.array([0.0, 0.0, R / Z_o**2, R * y_o / Z_o, -R * x_o / Z_o, 0.0])
