"""The safety filter: pick the certificates for a mode and project the policy's twist.

``SafetyFilter.project(state, v_ref)`` solves

.. math::

    \\min_V \\|V - V_{ref}\\|^2 \\quad \\text{s.t.} \\quad
    \\text{every certificate of the mode}, \\quad |V_j| \\le V_{max,j}

exactly (:mod:`safety.solver`) and returns a frozen :class:`FilterResult`. The certificates
come from :mod:`safety.barriers`:

========================  ===============================================================
mode                      occlusion certificate per feature
========================  ===============================================================
``"none"``                nothing: ``v_ref`` passes through (baseline behind the same API)
``"cbc"``                 exact-measurement CBC row ``G_i V >= g_i`` (paper, eq. for CBC)
``"prcbc"``               paper's PrCBC quadratic with ``e = confidence_halfwidth(sigma,
                          sqrt(2) noise_std)``
``"prcbc_tight"``         exact robust CBC over the difference-noise disc of probability
                          ``sigma`` (negative-Huber constraint)
``"prcbc_robust"``        SOC constraint robust to both measurements' noise, including the
                          error of ``L``, ``L_r`` evaluated at the noisy measurement
========================  ===============================================================

``fov=True`` adds four linear field-of-view rows per feature (shifted by the noise quantile
``noise_std * Phi^-1(sigma)`` in the probabilistic modes); ``radius_model="cone"`` replaces
the paper's disc ``R / Z_o`` by the conservative view-cone radius; ``obstacle_drift=True``
adds the obstacle's own image motion carried by the state.
"""

from __future__ import annotations

from time import perf_counter
from dataclasses import dataclass

import numpy as np

from safety.barriers import (
    RADIUS_MODELS,
    ImageState,
    _cbc_from_terms,
    _prcbc_from_terms,
    _tight_from_terms,
    barrier_terms,
    confidence_halfwidth,
    disc_confidence_radius,
    _fov_from_L,
    fov_quantile_shift,
    fov_rows,
    robust_coefficients,
)
from safety.constraints import HuberBlock, NormSumBlock, QuadraticBlock
from safety.exceptions import ConfigError, InputError
from safety.solver import project_unchecked as _project

#: Every mode :class:`SafetyFilter` accepts.
FILTER_MODES = ("none", "cbc", "prcbc", "prcbc_tight", "prcbc_robust")

_PROBABILISTIC = ("prcbc", "prcbc_tight", "prcbc_robust")


@dataclass(frozen=True)
class FilterResult:
    """What :meth:`SafetyFilter.project` returns.

    Attributes:
        twist: ``(6,)`` the certified twist (camera frame, m/s and rad/s).
        feasible: False when no twist in the box satisfies every certificate; ``twist`` is
            then the least-violating one from the slack problem.
        intervened: True when ``twist`` differs from ``v_ref``.
        slack: worst certificate violation accepted by the slack problem (0 if feasible).
        max_violation: ``max(0, -min_j f_j(twist))`` over the mode's certificates and the
            box, in each constraint's own units (``f_j >= 0`` is the constraint).
        solve_time_s: wall time of ``project`` (building the constraints included).
        iterations: solver iterations (active-set steps, or SQP iterations).
        mode: the filter mode.
        kkt_residual: stationarity residual of the returned point (0 when not solved).
    """

    twist: np.ndarray
    feasible: bool
    intervened: bool
    slack: float
    max_violation: float
    solve_time_s: float
    iterations: int
    mode: str
    kkt_residual: float = 0.0

    def as_info(self) -> dict:
        """Plain-Python dict for ``info["safety"]``."""
        return {
            "twist": self.twist.copy(),
            "feasible": bool(self.feasible),
            "intervened": bool(self.intervened),
            "slack": float(self.slack),
            "max_violation": float(self.max_violation),
            "solve_time_s": float(self.solve_time_s),
            "iterations": int(self.iterations),
            "mode": self.mode,
            "kkt_residual": float(self.kkt_residual),
        }


class SafetyFilter:
    """Project a reference twist onto the certified set of a mode (see module docstring).

    Args:
        mode: one of :data:`FILTER_MODES`.
        confidence: ``sigma`` in (0, 1), the per-feature, per-step probability of the
            probabilistic modes (ignored by ``"cbc"`` and ``"none"``).
        gamma: class-K gain (1/s), > 0.
        noise_std: standard deviation of one normalized measurement (pixel std / f), the
            same for the features and the obstacle centre, >= 0.
        v_max: ``(6,)`` positive bounds ``|V_j| <= v_max_j`` (m/s, rad/s).
        fov: add the field-of-view barriers (needs ``state.image_bounds``).
        radius_model: ``"disc"`` (paper, ``R / Z_o``) or ``"cone"`` (conservative).
        obstacle_drift: include the obstacle's own image motion (needs the state's drift).
        tol: solver tolerance on step, violation and KKT residual.

    The paper-exact configuration is
    ``SafetyFilter(mode="prcbc", confidence=sigma, gamma=gamma, noise_std=s, v_max=v,
    fov=False, radius_model="disc", obstacle_drift=False)`` (or ``mode="cbc"``).
    """

    def __init__(
        self,
        mode: str = "prcbc",
        confidence: float = 0.9,
        gamma: float = 1.0,
        noise_std: float = 0.0,
        v_max=(0.1, 0.1, 0.1, 0.5, 0.5, 0.5),
        fov: bool = False,
        radius_model: str = "disc",
        obstacle_drift: bool = False,
        tol: float = 1e-10,
    ):
        if mode not in FILTER_MODES:
            raise ConfigError(f"unknown mode {mode!r}; expected one of {FILTER_MODES}")
        confidence = float(confidence)
        if not 0.0 < confidence < 1.0:
            raise ConfigError(f"confidence must lie in (0, 1), got {confidence!r}")
        gamma = float(gamma)
        if not np.isfinite(gamma) or gamma <= 0.0:
            raise ConfigError(f"gamma must be finite and > 0, got {gamma!r}")
        noise_std = float(noise_std)
        if not np.isfinite(noise_std) or noise_std < 0.0:
            raise ConfigError(f"noise_std must be finite and >= 0, got {noise_std!r}")
        v_max = np.array(v_max, dtype=float)
        if v_max.shape != (6,) or not np.all(np.isfinite(v_max)) or np.any(v_max <= 0.0):
            raise ConfigError(f"v_max must be 6 finite positive values, got {v_max!r}")
        if radius_model not in RADIUS_MODELS:
            raise ConfigError(f"unknown radius_model {radius_model!r}; expected one of {RADIUS_MODELS}")
        self.mode = mode
        self.confidence = confidence
        self.gamma = gamma
        self.noise_std = noise_std
        self.v_max = v_max
        self.fov = bool(fov)
        self.radius_model = radius_model
        self.obstacle_drift = bool(obstacle_drift)
        self.tol = float(tol)
        self._lb = -v_max
        self._ub = v_max.copy()
        s_w = np.sqrt(2.0) * noise_std
        #: PrCBC box half-width ``e`` for the difference noise (paper).
        self.halfwidth = confidence_halfwidth(confidence, s_w)
        #: Tight variant's disc radius for the difference noise.
        self.tight_radius = disc_confidence_radius(confidence, s_w)
        #: Robust variant's per-measurement disc radius (both discs hold w.p. ``sigma``).
        self.robust_radius = disc_confidence_radius(np.sqrt(confidence), noise_std)
        self.fov_shift = fov_quantile_shift(confidence, noise_std) if mode in _PROBABILISTIC else 0.0

    def __repr__(self) -> str:
        return (
            f"SafetyFilter(mode={self.mode!r}, confidence={self.confidence}, gamma={self.gamma}, "
            f"noise_std={self.noise_std}, v_max={tuple(self.v_max)}, fov={self.fov}, "
            f"radius_model={self.radius_model!r}, obstacle_drift={self.obstacle_drift})"
        )

    def constraints(self, state: ImageState):
        """The mode's certificates at ``state``: ``(G, g, block)``.

        ``G V >= g`` are the linear rows (CBC and/or field of view; ``None`` if there are
        none) and ``block`` the nonlinear certificate of :mod:`safety.constraints`
        (``None`` for ``"cbc"``).
        """
        mode = self.mode
        if mode == "none":
            return None, None, None
        G = g = block = None
        if mode != "prcbc_robust":  # robust_coefficients computes its own terms
            terms = barrier_terms(state, self.radius_model, self.obstacle_drift)
        if mode == "cbc":
            G, g = _cbc_from_terms(terms, self.gamma)
        elif mode == "prcbc":
            block = QuadraticBlock(*_prcbc_from_terms(terms, self.gamma, self.halfwidth))
        elif mode == "prcbc_tight":
            block = HuberBlock(_tight_from_terms(terms, self.gamma, self.tight_radius))
        else:
            block = NormSumBlock(
                robust_coefficients(state, self.gamma, self.robust_radius, self.radius_model, self.obstacle_drift)
            )
        if self.fov:
            if mode == "prcbc_robust":
                Gf, gf = fov_rows(state, self.gamma, self.fov_shift)
            else:  # reuse the features' interaction matrices
                Gf, gf = _fov_from_L(state, terms.L, self.gamma, self.fov_shift)
            if G is None:
                G, g = Gf, gf
            else:
                G, g = np.vstack((G, Gf)), np.concatenate((g, gf))
        return G, g, block

    def project(self, state: ImageState, v_ref) -> FilterResult:
        """Return the certified twist closest to ``v_ref`` (see :class:`FilterResult`).

        A ``v_ref`` that already satisfies every certificate and the box is returned
        unchanged (``intervened=False``). An infeasible problem is not an error: the result
        then has ``feasible=False`` and the slack problem's least-violating twist.

        Raises:
            InputError: (a ``ValueError``) if ``v_ref`` is not 6 finite numbers,
                ``state`` is not an :class:`ImageState`, or drift is requested and the
                state carries none.
        """
        t0 = perf_counter()
        v = np.array(v_ref, dtype=float)
        if v.shape != (6,):
            v = v.reshape(-1)
            if v.shape != (6,):
                raise InputError(f"v_ref must have 6 entries, got shape {np.shape(v_ref)}: {v_ref!r}")
        if not np.isfinite(v).all():
            raise InputError(f"v_ref must be finite, got {v_ref!r}")
        if type(state) is not ImageState and not isinstance(state, ImageState):
            raise InputError(f"state must be an ImageState, got {type(state).__name__}")
        if self.obstacle_drift and not state.has_drift:
            raise InputError("obstacle_drift=True but the ImageState carries no obstacle drift")
        if self.mode == "none":
            return FilterResult(v, True, False, 0.0, 0.0, perf_counter() - t0, 0, "none")
        G, g, block = self.constraints(state)
        ub = self._ub
        # The solver checks the box-clipped reference first (exact fast path, no
        # iterations): a safe ``v_ref`` comes back unchanged with ``iterations == 0``.
        res = _project(v, self._lb, ub, G, g, block, tol=self.tol)
        if res.iterations == 0 and res.feasible and np.array_equal(res.twist, v):
            return FilterResult(v, True, False, 0.0, 0.0, perf_counter() - t0, 0, self.mode)
        twist = res.twist
        feasible = res.feasible
        if not np.isfinite(twist).all():  # defensive: never hand NaN to a robot, and say so
            twist = np.clip(np.nan_to_num(twist), self._lb, ub)
            feasible = False
        return FilterResult(
            twist=twist,
            feasible=feasible,
            intervened=True,
            slack=res.slack,
            max_violation=res.max_violation,
            solve_time_s=perf_counter() - t0,
            iterations=res.iterations,
            mode=self.mode,
            kkt_residual=res.kkt_residual,
        )
