"""The image of a spherical obstacle, and the 3-D line-of-sight occlusion test.

Two models of the obstacle's image are offered, both as a disc of normalized radius around
the projected centre ``s_o = (x_o, y_o)``:

``"disc"`` (the paper's)
    ``R_n = R / Z_o``. Exact on the optical axis only. Off axis the true image of a sphere
    is an ellipse that reaches beyond this disc, so ``||s_i - s_o|| >= R / Z_o`` does *not*
    prove that feature ``i`` is visible.

``"cone"`` (conservative, used by the shield to match the 3-D ground truth)
    The sphere is seen inside the cone of rays from the camera centre tangent to it: axis
    along the centre ``C`` (off-axis angle ``theta``, ``tan theta = rho = ||s_o||``) and
    half-angle ``alpha`` with ``sin alpha = R / ||C||``. In the plane that holds the optical
    axis and ``C``, the cone's image spans ``[tan(theta - alpha), tan(theta + alpha)]``; the
    image is an ellipse, symmetric about that radial line, with ``s_o`` on its major axis,
    displaced from the ellipse centre towards the principal point. For a point on the major
    axis at distance ``d >= 0`` from the centre, the squared distance to the boundary point
    ``(a cos t, b sin t)`` is ``(a^2 - b^2) cos^2 t + 2 a d cos t + d^2 + b^2``: convex and
    increasing in ``cos t``, so the farthest boundary point is the far vertex. The smallest
    disc around ``s_o`` that holds the whole image therefore has radius

    .. math::

        R_c = \\tan(\\theta + \\alpha) - \\tan\\theta
            = \\frac{\\tau (1 + \\rho^2)}{1 - \\rho \\tau},
        \\qquad \\tau = \\tan\\alpha = \\frac{R}{\\sqrt{\\|C\\|^2 - R^2}},

    valid while ``theta + alpha < 90 deg`` (``rho tau < 1``). A feature outside this disc
    lies outside the cone, so its line of sight cannot meet the sphere: the model is
    conservative with respect to :func:`segment_sphere_occluded`. Note
    ``R_c = (R / Z_o) / cos(theta + alpha) >= R / Z_o``.

    ``R_c`` has a kink at ``rho = 0`` (it grows like ``tau^2 rho``). To keep its rate row
    defined we evaluate it at ``rho_eps = sqrt(rho^2 + eps^2) >= rho``; ``R_c`` increases
    with ``rho``, so the smoothed radius is still an outer bound.
"""

from __future__ import annotations

import numpy as np

from ibvs_geometry.interaction import point_interaction_matrix, radius_interaction_row

SPHERE_RADIUS_MODELS = ("disc", "cone")

#: Cone radius used when the true one is infinite (camera inside the sphere, or the view
#: cone reaching the horizon) or larger than this. 10 normalized units is far outside any
#: image, so every certificate built on it is violated: the state reads as unsafe, and no
#: ``inf``/``nan`` reaches a QP.
CONE_RADIUS_CAP = 10.0

#: Smoothing of ``rho`` in the cone model (normalized units; 1e-4 is 0.08 px at f = 800).
CONE_RHO_EPS = 1e-4


def _cone_terms(x_o: float, y_o: float, Z_o: float, R: float):
    rho2 = x_o * x_o + y_o * y_o
    t = np.sqrt(rho2 + CONE_RHO_EPS**2)
    d2 = Z_o * Z_o * (1.0 + rho2)
    gap = d2 - R * R
    if gap <= 0.0:
        return t, np.inf, d2, 0.0
    tau = R / np.sqrt(gap)
    return t, tau, d2, 1.0 - t * tau


def sphere_image_radius(x_o: float, y_o: float, Z_o: float, R: float, model: str = "disc") -> float:
    """Normalized radius of the obstacle's image disc under ``model`` (see module docstring).

    Returns ``inf`` for the cone model when the camera is inside the sphere or the tangent
    cone reaches the image plane's horizon (``theta + alpha >= 90 deg``).
    """
    if model == "disc":
        return R / Z_o
    if model == "cone":
        t, tau, _, denom = _cone_terms(x_o, y_o, Z_o, R)
        if not np.isfinite(tau) or denom <= 0.0:
            return np.inf
        return tau * (1.0 + t * t) / denom
    raise ValueError(f"unknown sphere radius model {model!r}; expected one of {SPHERE_RADIUS_MODELS}")


def cone_radius_interaction_row(x_o: float, y_o: float, Z_o: float, R: float) -> np.ndarray:
    """Rate row of the cone-model radius, ``dR_c/dt = L_c V``, for a static sphere.

    Chain rule on ``R_c(t, tau)`` with ``t = rho_eps`` and ``tau = R (D^2 - R^2)^{-1/2}``,
    ``D^2 = ||C||^2``:

    * ``dR_c/dt_ = tau (2 t (1 - t tau) + tau (1 + t^2)) / (1 - t tau)^2``,
      ``dt_/dt = (x_o xdot_o + y_o ydot_o) / t`` with ``(xdot_o, ydot_o) = L(x_o, y_o, Z_o) V``;
    * ``dR_c/dtau = (1 + t^2) / (1 - t tau)^2``, ``dtau/d(D^2) = -tau^3 / (2 R^2)``, and
      ``d(D^2)/dt = 2 C . dC/dt = -2 C . v = -2 Z_o (x_o vx + y_o vy + vz)``
      (rotation does not change the distance to the camera centre).

    Returns:
        ``(6,)`` row; all zeros when the radius is infinite (the caller must treat that
        state as unsafe).
    """
    t, tau, _, denom = _cone_terms(x_o, y_o, Z_o, R)
    if not np.isfinite(tau) or denom <= 0.0:
        return np.zeros(6)
    L_o = point_interaction_matrix(x_o, y_o, Z_o)
    dR_dt = tau * (2.0 * t * denom + tau * (1.0 + t * t)) / denom**2
    dR_dtau = (1.0 + t * t) / denom**2
    dtau_dd2 = -(tau**3) / (2.0 * R * R)
    t_row = (x_o * L_o[0] + y_o * L_o[1]) / t
    d2_row = -2.0 * Z_o * np.array([x_o, y_o, 1.0, 0.0, 0.0, 0.0])
    return dR_dt * t_row + dR_dtau * dtau_dd2 * d2_row


def sphere_radius_terms(x_o: float, y_o: float, Z_o: float, R: float, model: str = "disc") -> tuple[float, np.ndarray]:
    """``(R_n, L_r)``: the obstacle's image radius under ``model`` and its rate row, always finite.

    ``"disc"``: ``R_n = R / Z_o`` and :func:`ibvs_geometry.radius_interaction_row`.
    ``"cone"``: ``R_c`` (:func:`sphere_image_radius`) and
    :func:`cone_radius_interaction_row`; where ``R_c`` is infinite or exceeds
    :data:`CONE_RADIUS_CAP`, ``(CONE_RADIUS_CAP, 0)``: the capped radius is constant, so its
    rate row is zero. This is the one place the two models become numbers for a barrier
    (the shield's :func:`safety.barriers.obstacle_radius_terms` and the MPC-CBF both call
    it). ``Z_o > 0`` is the caller's precondition (an obstacle behind the camera has no image).

    Raises:
        ValueError: on an unknown ``model``.
    """
    if model == "disc":
        return R / Z_o, radius_interaction_row(x_o, y_o, Z_o, R)
    if model != "cone":
        raise ValueError(f"unknown sphere radius model {model!r}; expected one of {SPHERE_RADIUS_MODELS}")
    R_c = sphere_image_radius(x_o, y_o, Z_o, R, "cone")
    if not np.isfinite(R_c) or R_c > CONE_RADIUS_CAP:
        return CONE_RADIUS_CAP, np.zeros(6)
    return float(R_c), cone_radius_interaction_row(x_o, y_o, Z_o, R)


def segment_sphere_occluded(points_cam: np.ndarray, center_cam: np.ndarray, radius: float) -> np.ndarray:
    """Ground-truth occlusion: does the segment from the camera centre to each point meet the ball?

    The closest point of segment ``[0, P]`` to the centre ``C`` is ``t* P`` with
    ``t* = clip(P.C / P.P, 0, 1)``; the point is occluded when ``||t* P - C|| < R``
    (a ray that only grazes the sphere, at distance exactly ``R``, does not occlude).
    An obstacle behind the point, or behind the camera, occludes nothing.

    Args:
        points_cam: ``(n, 3)`` feature points, camera frame, metres.
        center_cam: ``(3,)`` sphere centre, camera frame.
        radius: sphere radius ``R`` in metres.

    Returns:
        ``(n,)`` bool.
    """
    P = np.asarray(points_cam, dtype=float)
    C = np.asarray(center_cam, dtype=float)
    t = np.minimum(np.maximum((P @ C) / (P * P).sum(axis=1), 0.0), 1.0)
    closest = t[:, None] * P - C
    return (closest * closest).sum(axis=1) < radius * radius


def min_feature_obstacle_distance(features: np.ndarray, obstacle_center: np.ndarray, radius_n: float) -> float:
    """The paper's ``Dis`` in normalized units: ``min_i ||s_i - s_o|| - R_n``.

    Multiply by the focal length for pixels (``||q_i - q_o|| = f ||s_i - s_o||``).
    """
    d = np.asarray(features, dtype=float) - np.asarray(obstacle_center, dtype=float)
    return float(np.sqrt(np.min(np.einsum("ij,ij->i", d, d))) - radius_n)
