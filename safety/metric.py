"""The shield's objective: which certified twist counts as closest to the reference.

The shield returns the point of the certified set nearest to the policy's twist ``V_ref``.
*Nearest* needs a metric, and the metric decides where the camera goes when the shield
acts; the certified set, and so every guarantee, does not depend on it.

``metric="twist"`` (the paper's; the default before 2026-12-22)
    ``min ||V - V_ref||^2`` in the twist's physical units (m/s and rad/s).

``metric="image"`` (the default, :data:`DEFAULT_METRIC`)
    ``min (V - V_ref)^T W (V - V_ref)`` with

    .. math::

        W = N^{-1} \\Big(I + \\frac{w}{\\bar\\ell} (L N)^T (L N)\\Big) N^{-1},
        \\qquad \\bar\\ell = \\operatorname{tr}\\big((L N)^T (L N)\\big) / 6,

    ``N = diag(v_max)`` (so ``N^-1 V`` is the twist in action units, each component
    scaled by its limit), ``L`` the ``(2n, 6)`` stacked interaction matrix of the *measured*
    features at their depths (normalized coordinates; :func:`ibvs_geometry.interaction_matrix_stack`)
    and ``w = image_weight`` (>= 0). The first term is the change of the action, the second
    the change of the features' image velocity ``L V`` it causes, relative to the mean
    image speed of one action unit ``\\bar\\ell``: a shield that must change the twist
    prefers the change that moves the features least.

Why the image metric (docs/RESULTS.md, "The shield's metric"). An occlusion certificate
of feature ``i`` and a sphere constrains the *relative* image motion of the two,
``Ds^T (sdot_i - sdot_o)``. Rotation moves a point's image independently of its depth, so
only translation separates the feature (target at ``Z ~ 0.5`` m) from the nearer sphere.
With ``metric="twist"`` the correction is along the certificate's gradient, a translation:
it moves the whole pattern with the feature (the "snow plough" of docs/RESULTS.md section
4: the pattern is pushed ahead of an approaching sphere, then held away from the goal by
the same certificate). The interaction matrix of a planar target has a weak direction, a
translation combined with the rotation that cancels its image motion at the target's
depth; along it the target's image hardly moves while the nearer sphere's moves by the
parallax ``f dx (1/Z_o - 1/Z)``. ``metric="image"`` makes that the cheap direction: the
camera dodges the sphere by parallax, keeping the pattern near where the policy wanted it.

Well-posed: ``W`` is symmetric positive definite for every ``w >= 0`` (``N^-1 (I + PSD)
N^-1``), and at ``w = 0`` the problem is ``min ||N^-1 (V - V_ref)||^2`` (action units).
A reference that is already certified is returned unchanged under any metric.

Change of variables (exact, as :mod:`safety.joint`'s): with the Cholesky factor ``W / s = C^T
C`` (``C`` upper triangular; ``s = tr(W) / 6`` scales the objective to the twist metric's
unit mean eigenvalue, which changes no minimiser but keeps the infeasible path's slack
weight and stopping tolerances at the scale they were made for) and ``y = C V``, ``(V - V_ref)^T W (V - V_ref) = s ||y -
y_ref||^2`` with ``y_ref = C V_ref``: the compiled solver's own identity-Hessian problem.
With ``T = C^-1`` every constraint ``f(V)`` becomes ``f(T y)`` of the same kind
(:func:`safety.joint.block_in_y`: linear rows ``G T``, quadratic ``T^T A T``, the tight and
robust blocks' linear maps times ``T``), so concavity and values are kept. The twist box
``|V| <= v_max`` becomes 12 *hard* rows ``T y >= -v_max``, ``-T y >= -v_max`` (never
relaxed by the infeasible path), and the solver's own box on ``y`` is the redundant
``|y_i| <= sum_j |C_ij| v_max_j`` (times ``1 + 1e-9``). The infeasible path then returns
the least-violation twist inside the box, closest to ``V_ref`` in ``W`` at that violation.
"""

from __future__ import annotations

import numpy as np

from ibvs_geometry.interaction import interaction_matrix_stack
from safety.exceptions import ConfigError, InputError

#: The shield's objective metrics (module docstring).
METRICS = ("twist", "image")

#: Default ``metric`` of :class:`~safety.SafetyFilter` and the wrappers: ``"image"`` since
#: 2026-12-22 (docs/RESULTS.md, "The MPC's slow mode, and the image metric as the default":
#: on v0 and Pass IBVS and the MPC hold 49-50 of 50 with it, 19-50 with the twist metric; on
#: Fast, 1,200 episodes in camera and joint space, 98 occlusion episodes against 100).
DEFAULT_METRIC = "image"

#: Default ``image_weight`` of ``metric="image"`` (screened on OcclusionIBVS-v0, seeds 0-49;
#: docs/RESULTS.md, "The shield's metric").
DEFAULT_IMAGE_WEIGHT = 30.0

#: Largest accepted ``image_weight`` (the condition number of ``W`` grows with it).
IMAGE_WEIGHT_MAX = 1e6


def check_metric(metric, image_weight) -> tuple[str, float]:
    """``(metric, image_weight)`` checked; ConfigError naming the bad value."""
    if not isinstance(metric, str) or metric not in METRICS:
        raise ConfigError(f"unknown metric {metric!r}; expected one of {METRICS}")
    try:
        w = float(image_weight)
    except (TypeError, ValueError):
        w = float("nan")
    if not (np.isfinite(w) and 0.0 <= w <= IMAGE_WEIGHT_MAX):
        raise ConfigError(f"image_weight must be a finite number in [0, {IMAGE_WEIGHT_MAX:g}], got {image_weight!r}")
    return metric, w


def image_metric(features, depths, v_max, weight: float) -> np.ndarray:
    """``W`` of ``metric="image"`` (module docstring) for ``(n, 2)`` normalized features at
    ``(n,)`` depths, the twist limits ``v_max (6,)`` and ``weight = w``.

    Raises:
        InputError: if the features or depths are not finite, a depth is not positive,
            or the shapes disagree.
    """
    f = np.asarray(features, dtype=float).reshape(-1, 2)
    z = np.asarray(depths, dtype=float).reshape(-1)
    if z.shape[0] != f.shape[0] or not (np.isfinite(f).all() and np.isfinite(z).all()) or (z <= 0.0).any():
        raise InputError(f"the image metric needs finite features and positive depths, got features {f!r}, "
                         f"depths {z!r}")
    Ln = interaction_matrix_stack(f, z) * v_max  # L N
    K = Ln.T @ Ln
    scale = np.trace(K) / 6.0
    Wa = np.eye(6) + (weight / scale) * K
    inv = 1.0 / np.asarray(v_max, dtype=float)
    return inv[:, None] * Wa * inv[None, :]


class MetricMap:
    """The change of variables ``y = C V`` of one step (module docstring).

    Attributes: ``C`` (upper triangular, ``C^T C = W / s`` with ``s = tr(W) / 6``: scaling the
    objective changes no minimiser), ``T = C^-1`` (``V = T y``) and
    ``y_bound`` (the redundant box on ``y``) for the twist box ``|V| <= v_max``.
    """

    __slots__ = ("C", "T", "y_bound")

    # (the shield's per-step path computes the same with compiled loops,
    # :mod:`safety._metric_kernels`; a test keeps the two equal)

    def __init__(self, W: np.ndarray, v_max: np.ndarray):
        # W scaled to unit mean eigenvalue (the twist metric's scale): the same minimiser, and
        # the infeasible path's slack weight and stopping rule keep the meaning they have in V
        try:
            C = np.linalg.cholesky(W * (6.0 / np.trace(W))).T
        except np.linalg.LinAlgError as e:  # cannot happen for the W of image_metric
            raise InputError(f"the shield's metric W is not positive definite: {W!r}") from e
        self.C = C
        self.T = np.linalg.solve(C, np.eye(6))
        self.y_bound = (np.abs(C) @ np.asarray(v_max, dtype=float)) * (1.0 + 1e-9)
