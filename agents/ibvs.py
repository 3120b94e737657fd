"""Classical image-based visual servoing (Chaumette and Hutchinson 2006; the paper's eq. 3).

.. math::

    V = -\\lambda(\\|e\\|_\\infty)\\, \\hat L_s^{+} e, \\qquad e = s - s^*

with ``s`` the stacked normalized feature coordinates ``[x1, y1, ..., xn, yn]`` (``n``
read from the observation; the env's target has 4) and
``V = [vx, vy, vz, wx, wy, wz]`` the camera twist (camera frame, m/s and rad/s). The
interaction-matrix estimate ``L_s_hat`` follows ViSP's three choices
(``vpServo::CURRENT / DESIRED / MEAN``):

``"current"``  ``L(s, Z)`` at the measured features and depths;
``"desired"``  ``L(s*, Z*)`` at the desired features, with ``desired_depths`` ``Z*``
               (when not given, the current depths are used);
``"mean"``     ``(L(s, Z) + L(s*, Z*)) / 2``.

The interaction matrix comes from :func:`ibvs_geometry.interaction_matrix_stack`, the
single copy shared with the env and the shield.

Default gain
------------
The twist is saturated *along its direction* (:func:`agents.base.saturate_twist`), so a
large ``lambda`` does not make the first motion violent: far from the goal the camera
moves at the speed limit along the IBVS direction, and the error decays as
``exp(-lambda t)`` only once the twist is inside the box. The default ``lambda = 4/s``
(time constant 0.25 s) replaced 0.5/s (2 s), with which the error from the default start
needed most of an episode, so that behind a shield the task had not finished when the
obstacle arrived and could not come back in time once it had left (docs/RESULTS.md §4:
behind ``prcbc_robust`` on ``OcclusionIBVS-v0``, held success 0/50 at 0.5/s). Its noise
cost is small: with the measured ``s_hat = s + w``, the linearised loop
``e(k+1) = (1 - lambda dt) e(k) - lambda dt w(k)`` has a stationary error variance of
``lambda dt / (2 - lambda dt)`` times that of ``w`` in the 6 directions that ``L`` reaches
(``L L^+`` projects onto them; ``tests/test_liveness.py`` checks this by Monte Carlo):
0.042 at ``dt = 0.02``, a standard deviation of 0.65 px per coordinate for the env's
3.2 px noise, against the 5 px success threshold.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agents.base import Controller, saturate_twist, twist_to_action, validate_positive
from ibvs_geometry import interaction_matrix_stack

INTERACTION_CHOICES = ("current", "desired", "mean")
#: Default ``lambda`` (1/s) of :class:`IBVSController` (module docstring, "Default gain").
DEFAULT_GAIN = 4.0
SINGULAR_FALLBACKS = ("damped", "zero")


class AdaptiveGain:
    """ViSP's adaptive gain (``vpAdaptiveGain``), a function of ``x = ||e||_inf``.

    .. math::

        \\lambda(x) = (\\lambda_0 - \\lambda_\\infty)
            \\exp\\left(-\\frac{\\lambda'_0\\, x}{\\lambda_0 - \\lambda_\\infty}\\right)
            + \\lambda_\\infty

    so ``lambda(0) = gain_at_zero``, ``lambda(inf) = gain_at_infinity`` and
    ``lambda'(0) = -slope_at_zero``: a high gain near convergence (fast final
    approach), a low one far away (no violent first motion).

    Raises:
        ValueError: unless ``gain_at_zero > gain_at_infinity > 0`` and ``slope_at_zero > 0``.
    """

    def __init__(self, gain_at_zero: float, gain_at_infinity: float, slope_at_zero: float) -> None:
        self.gain_at_zero = validate_positive("gain_at_zero", gain_at_zero)
        self.gain_at_infinity = validate_positive("gain_at_infinity", gain_at_infinity)
        self.slope_at_zero = validate_positive("slope_at_zero", slope_at_zero)
        if not self.gain_at_zero > self.gain_at_infinity:
            raise ValueError(
                f"gain_at_zero ({gain_at_zero!r}) must exceed gain_at_infinity ({gain_at_infinity!r})"
            )

    def __call__(self, x: float) -> float:
        a = self.gain_at_zero - self.gain_at_infinity
        return float(a * np.exp(-self.slope_at_zero * x / a) + self.gain_at_infinity)

    def __repr__(self) -> str:
        return f"AdaptiveGain({self.gain_at_zero}, {self.gain_at_infinity}, {self.slope_at_zero})"


class IBVSController(Controller):
    """``V = -lambda L_s^+ e``, saturated along its direction, returned as a normalized action.

    Args:
        twist_scale: ``(6,)`` ``[v_max]*3 + [w_max]*3`` (m/s, rad/s), or one number.
        gain: ``lambda`` (1/s), a positive number, or an :class:`AdaptiveGain`. The default
            :data:`DEFAULT_GAIN` (4/s) is chosen for liveness behind a shield (module
            docstring, "Default gain").
        interaction: ``"current"``, ``"desired"`` or ``"mean"`` (module docstring).
        desired_depths: ``(n,)`` depths ``Z*`` at the goal, metres, one per feature;
            ``None`` uses the current depths in ``L(s*, Z*)``. An observation with another
            number of features raises ``ValueError`` (a set-up error, not a fallback).
        rcond: ``L_s_hat`` counts as singular when ``sigma_min / sigma_max < rcond``.
        singular_fallback: what a singular ``L_s_hat`` does (counted under
            ``"singular_interaction"``):
            ``"damped"``: damped least squares
            ``V = -lambda L^T (L L^T + damping^2 I)^{-1} e``, bounded near singularities;
            ``"zero"``: zero twist.
        damping: ``damping`` of the damped pseudo-inverse (dimensionless, like ``L``'s rows).

    A non-finite or malformed observation returns the zero action and is counted under
    ``"bad_observation"``; a ``LinAlgError`` of the SVD or the damped solve, under
    ``"linalg_error"`` (:mod:`agents.base`). Other exceptions are bugs and propagate.
    """

    def __init__(
        self,
        twist_scale,
        gain: float | AdaptiveGain = DEFAULT_GAIN,
        interaction: str = "current",
        desired_depths=None,
        rcond: float = 1e-6,
        singular_fallback: str = "damped",
        damping: float = 1e-2,
    ) -> None:
        super().__init__(twist_scale)
        if isinstance(gain, AdaptiveGain):
            self.gain = gain
        else:
            self.gain = validate_positive("gain", gain)
        if interaction not in INTERACTION_CHOICES:
            raise ValueError(f"interaction must be one of {INTERACTION_CHOICES}, got {interaction!r}")
        if singular_fallback not in SINGULAR_FALLBACKS:
            raise ValueError(f"singular_fallback must be one of {SINGULAR_FALLBACKS}, got {singular_fallback!r}")
        self.interaction = interaction
        self.singular_fallback = singular_fallback
        self.rcond = validate_positive("rcond", rcond)
        self.damping = validate_positive("damping", damping)
        if desired_depths is None:
            self.desired_depths = None
        else:
            zd = np.asarray(desired_depths, dtype=float).reshape(-1)
            if zd.size == 0 or not np.all(np.isfinite(zd)) or np.any(zd <= 0.0):
                raise ValueError(f"desired_depths must be positive finite depths (one per feature), "
                                 f"got {desired_depths!r}")
            self.desired_depths = zd

    @classmethod
    def from_env(cls, env, **kwargs: Any) -> "IBVSController":
        """Build from ``env.unwrapped.safety_context()["twist_scale"]``; ``kwargs`` go to ``__init__``."""
        ctx = cls.safety_context(env)
        return cls(twist_scale=ctx["twist_scale"], **kwargs)

    def current_gain(self, error: np.ndarray) -> float:
        """``lambda(||e||_inf)`` (constant unless the gain is adaptive)."""
        if isinstance(self.gain, AdaptiveGain):
            return self.gain(float(np.max(np.abs(error))))
        return self.gain

    def interaction_estimate(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """``L_s_hat`` ``(2n, 6)`` under the configured choice, for an unpacked observation.

        Raises:
            ValueError: if ``desired_depths`` has another length than the observation's
                number of features.
        """
        s = obs["features"].reshape(-1, 2)
        z = obs["feature_depths"]
        if self.interaction == "current":
            return interaction_matrix_stack(s, z)
        zd = z if self.desired_depths is None else self.desired_depths
        if zd.size != s.shape[0]:
            raise ValueError(f"desired_depths has {zd.size} depths but the observation has {s.shape[0]} features")
        L_des = interaction_matrix_stack(obs["desired_features"].reshape(-1, 2), zd)
        if self.interaction == "desired":
            return L_des
        return 0.5 * (interaction_matrix_stack(s, z) + L_des)

    def twist(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, str | None]:
        """Saturated twist ``V`` (physical units) and the fallback reason (``None`` if none)."""
        e = obs["features"] - obs["desired_features"]
        L = self.interaction_estimate(obs)
        lam = self.current_gain(e)
        sv = np.linalg.svd(L, compute_uv=False)
        reason = None
        if not np.all(np.isfinite(sv)) or sv[0] <= 0.0 or sv[-1] / sv[0] < self.rcond:
            reason = "singular_interaction"
            if self.singular_fallback == "zero" or not np.all(np.isfinite(L)):
                return np.zeros(6), reason
            V = -lam * L.T @ np.linalg.solve(L @ L.T + self.damping**2 * np.eye(L.shape[0]), e)
        else:
            V = -lam * np.linalg.pinv(L) @ e
        return saturate_twist(V, self.twist_scale), reason

    def _compute(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, str | None]:
        V, reason = self.twist(obs)
        return twist_to_action(V, self.twist_scale), reason
