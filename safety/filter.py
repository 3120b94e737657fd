"""The safety filter: pick the certificates for a mode and project the policy's twist.

``SafetyFilter.project(state, v_ref)`` solves

.. math::

    \\min_V \\|V - V_{ref}\\|^2 \\quad \\text{s.t.} \\quad
    \\text{every certificate of the mode}, \\quad |V_j| \\le V_{max,j}

exactly (:mod:`safety.solver`) and returns a frozen :class:`FilterResult`. The certificates
come from :mod:`safety.barriers`:

========================  ===============================================================
mode                      occlusion certificate per (obstacle, feature) pair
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

With ``M`` obstacles in the state every occlusion certificate is imposed once per
(obstacle, feature) pair (``M m`` of them, obstacle-major: row ``k m + i``); the
field-of-view rows depend on the features only and appear once.

``fov=True`` adds four linear field-of-view rows per feature (shifted by the noise quantile
``noise_std * Phi^-1(sigma)`` in the probabilistic modes); ``radius_model="cone"`` replaces
the paper's disc ``R / Z_o`` by the conservative view-cone radius; ``obstacle_drift=True``
adds the obstacle's own image motion carried by the state.
"""

from __future__ import annotations

import math

from dataclasses import dataclass
from time import perf_counter
from typing import Callable

import numpy as np

from safety.barriers import (
    RADIUS_MODELS,
    ImageState,
    _cbc_from_terms,
    _fov_from_L,
    _prcbc_from_terms,
    _tight_from_terms,
    barrier_terms,
    confidence_halfwidth,
    disc_confidence_radius,
    finite_float,
    fov_quantile_shift,
    fov_rows_of_features,
    fov_rows,
    robust_coefficients,
    robust_obstacle_data,
    NormSumCoefficients,
    ROBUST_NORM_EPS,
)
from safety.batch import project_batch as _project_batch
from safety.constraints import NO_BLOCK as _NO_BLOCK
from safety.constraints import HuberBlock, NormSumBlock, QuadraticBlock
from safety.exceptions import ConfigError, InputError
from safety.joint import FAMILIES, ArmState, arm_rows, block_in_y
from safety.metric import DEFAULT_IMAGE_WEIGHT, DEFAULT_METRIC, MetricMap, check_metric, image_metric
from safety._arm_kernels import joint_answer, joint_problem, robust_certificate
from safety._kernels import BAD_DATA
from safety.solver import STATUS_NAMES, check_tol, nonfinite_message
from safety.solver import project_raw as _project
from safety.solver import project_record as _project_record
from safety._metric_kernels import metric_map as _metric_map, metric_problem as _metric_problem

#: Largest ``gamma`` accepted (1/s): a barrier decay time of 0.1 ms, far faster than any
#: camera loop; beyond it the certificate data of ordinary states grow without meaning.
GAMMA_MAX = 1e4
#: Largest ``noise_std`` accepted (normalized image units): a pixel std equal to the focal
#: length, far beyond any camera. (1e300 made the tight block's ``gamma r^2`` overflow.)
NOISE_STD_MAX = 1.0
#: Largest entry of ``v_max`` accepted (m/s, rad/s).
V_MAX_MAX = 1e3
#: The spaces :class:`SafetyFilter` projects in: the camera twist, or the joint rates.
SPACES = ("camera", "joint")
# family codes of the joint-space rows (indices into safety.joint.FAMILIES)
_FAM_OF_IMAGE = np.array([FAMILIES.index("occlusion"), FAMILIES.index("fov")])
_FAM_FOV = FAMILIES.index("fov")
_FAM_ARM0 = FAMILIES.index("joint_limit")  # joint_limit, singularity, collision follow in this order
_FAM_RATE = FAMILIES.index("rate")
_NO_CODES = np.zeros(0, dtype=np.int64)
_RATE_CODES = np.full(12, _FAM_RATE, dtype=np.int64)
_NO_G = np.zeros((0, 6))
_NO_g = np.zeros(0)
_NO_M = np.zeros((0, 1, 1, 6))
_NO_BOUNDS = np.zeros(4)


@dataclass(frozen=True)
class ModeSpec:
    """One filter mode: everything that differs between modes, in one place.

    Attributes:
        name: the mode's name (a key of :data:`MODES`).
        certificate: ``(filt, state, terms) -> (G, g, block)``: the mode's own certificate
            rows ``G V >= g`` (or None) and nonlinear block (or None), before the FoV rows;
            ``terms`` is :func:`safety.barriers.barrier_terms` of the state (None when
            ``needs_terms`` is False).
        block: the :mod:`safety.constraints` class of ``block`` (None: linear rows only).
        cvxpy_form: key of the mode's cvxpy formulation in :mod:`safety.reference` (None:
            nothing to solve).
        probabilistic: the FoV rows are shifted by the noise quantile.
        needs_terms: the certificate is built from the shared barrier terms (the robust
            variant computes its own).
    """

    name: str
    certificate: Callable | None
    block: type | None
    cvxpy_form: str | None
    probabilistic: bool
    needs_terms: bool = True


def _cbc_certificate(filt, state, terms):
    G, g = _cbc_from_terms(terms, filt.gamma)
    return G, g, None


def _prcbc_certificate(filt, state, terms):
    return None, None, QuadraticBlock(*_prcbc_from_terms(terms, filt.gamma, filt.halfwidth))


def _tight_certificate(filt, state, terms):
    return None, None, HuberBlock(_tight_from_terms(terms, filt.gamma, filt.tight_radius))


def _robust_certificate(filt, state, terms):
    rc = robust_coefficients(state, filt.gamma, filt.robust_radius, filt.radius_model, filt.obstacle_drift)
    return None, None, NormSumBlock(rc)


#: Every mode, by name. A new mode is one entry here (plus its cvxpy form in
#: :mod:`safety.reference`, named by ``cvxpy_form``).
MODES = {
    spec.name: spec
    for spec in (
        ModeSpec("none", None, None, None, probabilistic=False, needs_terms=False),
        ModeSpec("cbc", _cbc_certificate, None, "cbc", probabilistic=False),
        ModeSpec("prcbc", _prcbc_certificate, QuadraticBlock, "prcbc", probabilistic=True),
        ModeSpec("prcbc_tight", _tight_certificate, HuberBlock, "prcbc_tight", probabilistic=True),
        ModeSpec("prcbc_robust", _robust_certificate, NormSumBlock, "prcbc_robust", probabilistic=True,
                 needs_terms=False),
    )
}

#: Every mode :class:`SafetyFilter` accepts.
FILTER_MODES = tuple(MODES)

_PROBABILISTIC = tuple(name for name, spec in MODES.items() if spec.probabilistic)

#: ``FilterResult.status`` values (see :class:`safety.solver.ProjectionResult`).
STATUSES = tuple(STATUS_NAMES.values())


@dataclass(frozen=True)
class FilterResult:
    """What :meth:`SafetyFilter.project` returns.

    Attributes:
        twist: ``(6,)`` the certified twist (camera frame, m/s and rad/s), always finite
            and inside the box.
        feasible: False when no twist in the box satisfies every certificate (or the solver
            could not show one does); ``twist`` is then the least-violating one found. True
            only if ``max_violation <= tol``.
        intervened: True when ``twist`` differs from ``v_ref``.
        slack: worst certificate violation accepted by the slack problem (0 if feasible).
        max_violation: ``max(0, -min_j f_j(twist))`` over the mode's certificates and the
            box, in each constraint's own units (``f_j >= 0`` is the constraint).
        solve_time_s: wall time of ``project`` (building the constraints included).
        iterations: solver iterations (active-set steps, or SQP iterations).
        mode: the filter mode.
        kkt_residual: stationarity residual of the returned point (0 when not solved; may be
            inf when no KKT point exists, which :meth:`as_info` reports as NaN).
        status: why the result is what it is: ``"optimal"`` (feasible), ``"infeasible"``
            (least-violation twist), ``"iteration_limit"``, ``"numerical"`` or
            ``"fallback"`` (see :class:`safety.solver.ProjectionResult`).
        qp_iterations: active-set steps over every QP of the projection.
        joint_rates: ``(6,)`` the certified joint rates ``qd`` (rad/s) in joint space
            (:meth:`SafetyFilter.project_joint`; then ``twist == J_cam @ joint_rates``);
            None in camera space.
        active: in joint space, the families (of :data:`safety.joint.FAMILIES`:
            ``"occlusion"``, ``"fov"``, ``"joint_limit"``, ``"singularity"``,
            ``"collision"``, ``"rate"``) with a row that is active (positive multiplier)
            or violated at the returned point; empty in camera space.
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
    status: str = "optimal"
    qp_iterations: int = 0
    joint_rates: np.ndarray | None = None
    active: tuple = ()

    def as_info(self) -> dict:
        """Plain-Python dict for ``info["safety"]`` (in joint space with ``joint_rates`` and
        ``active`` too; the camera-space dict is unchanged)."""
        info = {
            "twist": self.twist.copy(),
            "feasible": bool(self.feasible),
            "intervened": bool(self.intervened),
            "slack": float(self.slack),
            "max_violation": float(self.max_violation),
            "solve_time_s": float(self.solve_time_s),
            "iterations": int(self.iterations),
            "mode": self.mode,
            # NaN = "not applicable" (no KKT point, e.g. an infeasible step): loggers never see inf
            "kkt_residual": float(self.kkt_residual) if math.isfinite(self.kkt_residual) else math.nan,
            "status": self.status,
            "qp_iterations": int(self.qp_iterations),
        }
        if self.joint_rates is not None:
            info["joint_rates"] = self.joint_rates.copy()
            info["active"] = tuple(self.active)
        return info


class SafetyFilter:
    """Project a reference twist onto the certified set of a mode (see module docstring).

    Args:
        mode: one of :data:`FILTER_MODES`.
        confidence: ``sigma`` in (0, 1), the per-pair (obstacle, feature), per-step
            probability of the probabilistic modes (ignored by ``"cbc"`` and ``"none"``); the noise quantiles
            it implies must be finite (``sigma`` too close to 1 is refused).
        gamma: class-K gain (1/s), in ``(0, GAMMA_MAX]``.
        noise_std: standard deviation of one normalized measurement (pixel std / f), the
            same for the features and the obstacle centre, in ``[0, NOISE_STD_MAX]``.
        v_max: ``(6,)`` bounds ``|V_j| <= v_max_j`` (m/s, rad/s), in ``(0, V_MAX_MAX]``.
        fov: add the field-of-view barriers (needs ``state.image_bounds``).
        radius_model: ``"disc"`` (paper, ``R / Z_o``) or ``"cone"`` (conservative).
        obstacle_drift: include the obstacle's own image motion (needs the state's drift).
        tol: solver tolerance on step, violation and KKT residual, in
            ``[safety.solver.TOL_MIN, safety.solver.TOL_MAX]`` = ``[1e-14, 1e-6]``:
            a ``feasible`` result violates no certificate by more than ``tol``.
        metric: the objective, ``"image"`` (``min (V - V_ref)^T W (V - V_ref)``, ``W``
            weighting the change of the features' image velocity; :mod:`safety.metric`; the
            default, :data:`safety.metric.DEFAULT_METRIC`) or ``"twist"`` (``min ||V -
            V_ref||^2``, the paper's; the default before 2026-12-22). The certified set, and
            every guarantee, is the same for both; only which of its twists is returned
            changes. In joint space the objective becomes ``||C (J qd - V_ref)||^2 + mu
            ||qd||^2`` with ``C^T C`` the metric (:mod:`safety.metric`); :meth:`project_batch`
            solves it in one kernel call too.
        image_weight: ``w >= 0`` of ``metric="image"`` (default
            :data:`safety.metric.DEFAULT_IMAGE_WEIGHT`).

        space: ``"camera"`` (:meth:`project`: the twist is the variable) or ``"joint"``
            (:meth:`project_joint`: joint rates ``qd``, ``V = J_cam qd``; see
            :mod:`safety.joint` for the problem, its change of variables and the barriers).
            The joint-space arguments below are used in joint space only:
        mu: ``> 0``, the joint-rate regularisation of ``||J qd - V_ref||^2 + mu ||qd||^2``
            (default ``4e-6``, the env's damped-least-squares ``lambda^2``; see
            :mod:`safety.joint`, "Choice of mu").
        joint_gamma: class-K gain (1/s) of the joint-position barriers; ``joint_gamma * dt
            <= 1`` (checked per step against the arm's ``dt``) keeps them in the sampled loop.
        joint_margin: rad kept from each joint limit, ``>= 0``.
        sigma_floor: the singularity barrier keeps ``sigma_min(J_cam) >= sigma_floor``
            (``>= 0``); None (the default) leaves it out. It is opt-in because, measured on
            the arm suite's five scenes at 200 episodes (docs/RESULTS.md, "The singularity
            barrier's default"), ``0.05`` never changed an outcome on v0, Block or Arm and
            cost occlusion episodes on Fast and Multi: in joint space the arm executes
            ``qd`` exactly, so nearing a singularity breaks no certificate.
        singularity_gamma: its class-K gain (1/s).
        collision_margin: m kept between every capsule and every sphere, ``>= 0``.
        collision_gamma: class-K gain (1/s) of the collision barriers.

    Raises:
        ConfigError: (a ``ValueError``) naming the first argument out of range.

    The paper-exact configuration is
    ``SafetyFilter(mode="prcbc", confidence=sigma, gamma=gamma, noise_std=s, v_max=v,
    fov=False, radius_model="disc", obstacle_drift=False, metric="twist")`` (or
    ``mode="cbc"``). The default ``mode`` is ``"prcbc_robust"`` (``"prcbc"`` before
    2026-12-22; :class:`~safety.PrCBCSafetyWrapper`).
    """

    def __init__(
        self,
        mode: str = "prcbc_robust",
        confidence: float = 0.9,
        gamma: float = 1.0,
        noise_std: float = 0.0,
        v_max=(0.1, 0.1, 0.1, 0.5, 0.5, 0.5),
        fov: bool = False,
        radius_model: str = "disc",
        obstacle_drift: bool = False,
        tol: float = 1e-10,
        space: str = "camera",
        mu: float = 4e-6,
        joint_gamma: float = 5.0,
        joint_margin: float = 0.01,
        sigma_floor: float | None = None,
        singularity_gamma: float = 2.0,
        collision_margin: float = 0.02,
        collision_gamma: float = 3.0,
        metric: str = DEFAULT_METRIC,
        image_weight: float = DEFAULT_IMAGE_WEIGHT,
    ):
        if not isinstance(mode, str) or mode not in MODES:
            raise ConfigError(f"unknown mode {mode!r}; expected one of {FILTER_MODES}")
        confidence = finite_float("confidence", confidence)
        if not 0.0 < confidence < 1.0:
            raise ConfigError(f"confidence must lie in (0, 1), got {confidence!r}")
        gamma = finite_float("gamma", gamma)
        if not 0.0 < gamma <= GAMMA_MAX:
            raise ConfigError(f"gamma must be finite and in (0, {GAMMA_MAX}], got {gamma!r}")
        noise_std = finite_float("noise_std", noise_std)
        if not 0.0 <= noise_std <= NOISE_STD_MAX:
            raise ConfigError(f"noise_std must be finite and in [0, {NOISE_STD_MAX}], got {noise_std!r}")
        try:
            v_max = np.array(v_max, dtype=float)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"v_max must be 6 finite positive values, got {v_max!r}") from e
        if v_max.shape != (6,) or not np.all(np.isfinite(v_max)) or np.any(v_max <= 0.0) or np.any(v_max > V_MAX_MAX):
            raise ConfigError(f"v_max must be 6 finite values in (0, {V_MAX_MAX}], got {v_max!r}")
        if radius_model not in RADIUS_MODELS:
            raise ConfigError(f"unknown radius_model {radius_model!r}; expected one of {RADIUS_MODELS}")
        mu, sigma_floor = _check_joint_settings(space, mu, joint_gamma, singularity_gamma, collision_gamma,
                                                joint_margin, collision_margin, sigma_floor)
        self.metric, self.image_weight = check_metric(metric, image_weight)
        self.space = space
        self.mu = float(mu)
        self.joint_gamma = float(joint_gamma)
        self.joint_margin = float(joint_margin)
        self.sigma_floor = sigma_floor
        self.singularity_gamma = float(singularity_gamma)
        self.collision_margin = float(collision_margin)
        self.collision_gamma = float(collision_gamma)
        self.mode = mode
        self.spec = MODES[mode]
        self.confidence = confidence
        self.gamma = gamma
        self.noise_std = noise_std
        self.v_max = v_max
        self.fov = bool(fov)
        self.radius_model = radius_model
        self.obstacle_drift = bool(obstacle_drift)
        self.tol = check_tol(tol)
        self._lb = -v_max
        self._ub = v_max.copy()
        s_w = np.sqrt(2.0) * noise_std
        #: PrCBC box half-width ``e`` for the difference noise (paper).
        self.halfwidth = confidence_halfwidth(confidence, s_w)
        #: Tight variant's disc radius for the difference noise.
        self.tight_radius = disc_confidence_radius(confidence, s_w)
        #: Robust variant's per-measurement disc radius (both discs hold w.p. ``sigma``).
        self.robust_radius = disc_confidence_radius(np.sqrt(confidence), noise_std)
        self.fov_shift = fov_quantile_shift(confidence, noise_std) if self.spec.probabilistic else 0.0
        # the compiled robust certificate's constants, computed as robust_coefficients does
        r1 = float(self.robust_radius)
        self._r1, self._r1_2, self._r1_3 = r1, r1 * r1, r1**3
        self._robust_eps_y = float(np.sqrt(ROBUST_NORM_EPS**2))  # (block_in_y's eps of the y-space block)
        for name in ("halfwidth", "tight_radius", "robust_radius", "fov_shift"):
            if not np.isfinite(getattr(self, name)):
                raise ConfigError(
                    f"confidence={confidence!r} with noise_std={noise_std!r} gives a non-finite {name} "
                    f"({getattr(self, name)!r}); use a confidence further from 1"
                )

    def __repr__(self) -> str:
        return (
            f"SafetyFilter(mode={self.mode!r}, confidence={self.confidence}, gamma={self.gamma}, "
            f"noise_std={self.noise_std}, v_max={tuple(self.v_max)}, fov={self.fov}, "
            f"radius_model={self.radius_model!r}, obstacle_drift={self.obstacle_drift}, tol={self.tol}"
            + (", metric='twist'" if self.metric == "twist"
               else f", metric={self.metric!r}, image_weight={self.image_weight}")
            + (")" if self.space == "camera" else
               f", space='joint', mu={self.mu}, joint_gamma={self.joint_gamma}, joint_margin={self.joint_margin}, "
               f"sigma_floor={self.sigma_floor}, singularity_gamma={self.singularity_gamma}, "
               f"collision_margin={self.collision_margin}, collision_gamma={self.collision_gamma})")
        )

    def constraints(self, state: ImageState):
        """The mode's certificates at ``state``: ``(G, g, block)``.

        ``G V >= g`` are the linear rows (CBC and/or field of view; ``None`` if there are
        none) and ``block`` the nonlinear certificate of :mod:`safety.constraints`
        (``None`` for ``"cbc"``).

        Raises:
            InputError: if the state's magnitudes overflow the certificate arithmetic
                (e.g. ``obstacle_depth=1e-200``), naming the state's extreme values.
        """
        spec = self.spec
        if spec.certificate is None:
            return None, None, None
        try:
            terms = barrier_terms(state, self.radius_model, self.obstacle_drift) if spec.needs_terms else None
            G, g, block = spec.certificate(self, state, terms)
            if self.fov:
                if terms is None:
                    Gf, gf = fov_rows(state, self.gamma, self.fov_shift)
                else:  # reuse the features' interaction matrices
                    Gf, gf = _fov_from_L(state, terms.L, self.gamma, self.fov_shift)
                if G is None:
                    G, g = Gf, gf
                else:
                    G, g = np.vstack((G, Gf)), np.concatenate((g, gf))
        except (OverflowError, ZeroDivisionError, FloatingPointError) as e:
            raise self._certificate_error(state, e) from e
        return G, g, block

    def project(self, state: ImageState, v_ref) -> FilterResult:
        """Return the certified twist closest to ``v_ref`` (see :class:`FilterResult`).

        A ``v_ref`` that already satisfies every certificate and the box is returned
        unchanged (``intervened=False``). An infeasible problem is not an error: the result
        then has ``feasible=False`` and the slack problem's least-violating twist.

        Raises:
            InputError: (a ``ValueError``) if ``v_ref`` is not 6 finite numbers,
                ``state`` is not an :class:`ImageState`, drift or FoV rows are requested
                and the state carries no drift or image bounds, or the certificate data at
                ``state`` are not finite
                (the message names the array and the state's extreme values).
        """
        if self.space != "camera":
            raise ConfigError(f"project() solves the camera-space problem; this filter has space={self.space!r}: "
                              "call project_joint()")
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
        if self.fov and state.image_bounds is None and self.spec.certificate is not None:
            raise InputError("fov=True but the ImageState carries no image_bounds")
        if self.spec.certificate is None:
            return FilterResult(v, True, False, 0.0, 0.0, perf_counter() - t0, 0, "none")
        G, g, block = self.constraints(state)
        if self.metric == "image":
            return self._solve_metric(v, G, g, block, state.features, state.depths, t0,
                                      lambda: _state_magnitudes(state))
        return self._solve(v, G, g, block, t0, lambda: _state_magnitudes(state))

    def project_batch(self, states, v_refs):
        """``project(states[j], v_refs[j])`` for ``N`` problems in one compiled call.

        Returns a :class:`safety.batch.BatchResult` (arrays, row ``j`` for problem ``j``,
        equal to the single :meth:`project`'s answer to rounding), with a per-problem
        ``bad_data`` flag instead of an exception for a problem with non-finite data; see
        :mod:`safety.batch` for layouts and what raises for the whole batch.
        """
        if self.space != "camera":
            raise ConfigError(f"project_batch() solves the camera-space problem; this filter has space={self.space!r}: "
                              "call project_joint()")
        return _project_batch(self, states, v_refs)

    def project_fov_only(self, features, depths, image_bounds, v_ref) -> FilterResult:
        """Project ``v_ref`` onto the field-of-view certificates and the box alone.

        For a scene with no obstacle in front (nothing to occlude): the FoV rows involve
        only the features, their depths and the image bounds, with this filter's
        ``gamma`` and noise shift (:func:`safety.barriers.fov_rows_of_features`). Same
        result contract as :meth:`project`.

        Raises:
            InputError: on bad features, depths or bounds, or a ``v_ref`` that is not 6
                finite numbers.
        """
        if self.space != "camera":
            raise ConfigError(f"project_fov_only() solves the camera-space problem; this filter has "
                              f"space={self.space!r}: call project_joint()")
        t0 = perf_counter()
        v = np.array(v_ref, dtype=float)
        if v.shape != (6,) or not np.isfinite(v).all():
            raise InputError(f"v_ref must be 6 finite numbers, got {v_ref!r}")
        G, g = fov_rows_of_features(features, depths, image_bounds, self.gamma, self.fov_shift)
        if self.metric == "image":
            return self._solve_metric(v, G, g, None, features, depths, t0,
                                      lambda: f"{len(g) // 4} features, no obstacle")
        return self._solve(v, G, g, None, t0, lambda: f"{len(g) // 4} features, no obstacle")

    def _solve(self, v, G, g, block, t0, describe) -> FilterResult:
        """The compiled projection of ``v`` and its :class:`FilterResult` (``describe()``
        names the state in the error for non-finite data)."""
        ub = self._ub
        # The solver checks the box-clipped reference first (exact fast path, no
        # iterations): a safe ``v_ref`` comes back unchanged with ``iterations == 0``.
        twist, feasible, slack, iters, kkt, viol, _, _, code, qp_iters = _project(v, self._lb, ub, G, g, block,
                                                                                 self.tol)
        if code == BAD_DATA:
            raise InputError(f"{nonfinite_message(G, g, block)} (mode {self.mode!r}; {describe()})")
        if iters == 0 and feasible and (twist == v).all():
            return FilterResult(v, True, False, 0.0, 0.0, perf_counter() - t0, 0, self.mode)
        status = STATUS_NAMES[code]
        if not np.isfinite(twist).all():  # defensive: never hand NaN to a robot, and say so
            twist = np.clip(np.nan_to_num(twist), self._lb, ub)
            feasible = False
            status = "numerical"
        # (the kernel's scalars are already Python bool, float and int)
        return FilterResult(twist, feasible, True, slack, viol, perf_counter() - t0, iters, self.mode, kkt, status,
                            qp_iters)

    def metric_map(self, features, depths) -> MetricMap:
        """The change of variables of ``metric="image"`` at these (measured) features and
        depths (:mod:`safety.metric`)."""
        return MetricMap(image_metric(features, depths, self.v_max, self.image_weight), self.v_max)

    def _metric_factor(self, features, depths, describe=None):
        """``(C, T, y_bound)`` of ``metric="image"`` by the compiled kernel (the arithmetic of
        :meth:`metric_map`, :func:`safety._metric_kernels.metric_map`).

        Raises:
            InputError: if a feature or depth is not finite, a depth is not positive, or the
                metric overflows (features so large that ``L^T L`` is not finite).
        """
        F = np.ascontiguousarray(features, dtype=np.float64).reshape(-1, 2)
        Z = np.ascontiguousarray(depths, dtype=np.float64).reshape(-1)
        if Z.shape[0] != F.shape[0]:
            raise InputError(f"the image metric needs one depth per feature, got {F.shape[0]} features and "
                             f"{Z.shape[0]} depths")
        C, T, yb, ok = _metric_map(F, Z, self.v_max, self.image_weight)
        if not ok:
            where = "" if describe is None else f" ({describe()})"
            raise InputError(f"the image metric cannot be computed (it needs finite features, positive depths "
                             f"and an interaction matrix that does not overflow), got features {F!r}, depths {Z!r}"
                             f"{where}")
        return C, T, yb

    def _solve_metric(self, v, G, g, block, features, depths, t0, describe) -> FilterResult:
        """:meth:`_solve` for ``metric="image"``: the same problem in ``y = C V`` (the data
        mapped by :func:`safety._metric_kernels.metric_problem`)."""
        C, T, yb = self._metric_factor(features, depths, describe)
        kb = _NO_BLOCK if block is None else block.kernel
        Gc, gc = (_NO_G, _NO_g) if G is None else (np.ascontiguousarray(G, dtype=np.float64),
                                                   np.ascontiguousarray(g, dtype=np.float64))
        y_ref, Gy, gy, A2, q2, P2 = _metric_problem(v, Gc, gc, T, C, self.v_max, kb.A, kb.q, kb.P.reshape(-1, 6))
        rec = kb._replace(A=A2, q=q2, P=P2.reshape(kb.P.shape))
        y, feasible, slack, iters, kkt, viol, _, _, code, qp_iters = _project_record(
            y_ref, -yb, yb, Gy, gy, rec, self.tol, nhard=12)
        if code == BAD_DATA:
            raise InputError(f"{nonfinite_message(G, g, block)} (mode {self.mode!r}, image metric; {describe()})")
        if iters == 0 and feasible and (y == y_ref).all():
            return FilterResult(v, True, False, 0.0, 0.0, perf_counter() - t0, 0, self.mode)
        status = STATUS_NAMES[code]
        twist = np.clip(T @ y, self._lb, self._ub)  # (rounding only: the hard rows hold)
        if not np.isfinite(twist).all():  # defensive: never hand NaN to a robot, and say so
            twist = np.clip(np.nan_to_num(twist), self._lb, self._ub)
            feasible = False
            status = "numerical"
        return FilterResult(twist, bool(feasible), True, float(slack), float(viol), perf_counter() - t0, int(iters),
                            self.mode, float(kkt), status, int(qp_iters))

    # ------------------------------------------------------------------ joint space
    def joint_constraints(self, state: ImageState | None, arm: ArmState, fov_features=None):
        """Every constraint of the joint-space problem at ``(state, arm)``, on ``qd``.

        Returns ``(G_v, g_v, block, G_q, g_q, families)``: the image certificates of the
        mode on the twist (``G_v V >= g_v`` and the nonlinear ``block``, both of
        :meth:`constraints`; FoV rows only from ``fov_features = (features, depths,
        image_bounds)`` when ``state`` is None), the arm barriers ``G_q qd >= g_q`` (joint
        limits, singularity, collision; rows that cannot bind in the rate box dropped, see
        :func:`safety.joint.never_binding`), and the family code (index into
        :data:`safety.joint.FAMILIES`) of every row of
        ``G_v`` then ``G_q``. Mode ``"none"`` has none of them (the rate box only).

        These are the documented (numpy) definitions; :meth:`project_joint` builds the
        ``prcbc_robust`` certificate with a compiled kernel that computes the same data
        (``tests/test_safety_joint_compiled.py`` checks both the data and the answers).
        """
        G_v, g_v, block, fam_v = self._joint_image_rows(state, fov_features)
        if self.spec.certificate is None:
            return G_v, g_v, block, np.zeros((0, 6)), np.zeros(0), fam_v
        G_q, g_q, codes = self._arm_rows(arm)
        return G_v, g_v, block, G_q, g_q, np.concatenate((fam_v, codes + _FAM_ARM0))

    def _joint_image_rows(self, state: ImageState | None, fov_features):
        """``(G_v, g_v, block, family codes of G_v)`` of :meth:`joint_constraints` (numpy)."""
        if self.spec.certificate is None:
            return None, None, None, _NO_CODES
        if state is not None:
            G_v, g_v, block = self.constraints(state)
            n_fov = 4 * state.num_features if self.fov else 0
            n_lin = 0 if G_v is None else G_v.shape[0]
            return G_v, g_v, block, np.repeat(_FAM_OF_IMAGE, (n_lin - n_fov, n_fov))
        if self.fov and fov_features is not None:
            features, depths, bounds = fov_features
            G_v, g_v = fov_rows_of_features(features, depths, bounds, self.gamma, self.fov_shift)
            return G_v, g_v, None, np.full(G_v.shape[0], _FAM_FOV)
        return None, None, None, _NO_CODES

    def _arm_rows(self, arm: ArmState):
        return arm_rows(arm, self.joint_gamma, self.joint_margin, self.sigma_floor, self.singularity_gamma,
                        self.collision_gamma, self.collision_margin)

    def _robust_compiled(self, state: ImageState):
        """``prcbc_robust``'s certificate at ``state`` by the compiled kernel
        (:func:`safety._arm_kernels.robust_certificate`): ``(G_fov, g_fov, (q, c0, M, n,
        alpha))``, the data of :meth:`constraints` (FoV rows, if ``fov``, and the
        :class:`~safety.barriers.NormSumCoefficients`) to rounding."""
        try:
            Rn, Lr, a0, l0, gradR, JLr, general = robust_obstacle_data(state, self.radius_model,
                                                                       self.obstacle_drift)
        except (OverflowError, ZeroDivisionError, FloatingPointError) as e:
            raise self._certificate_error(state, e) from e
        bounds = _NO_BOUNDS if state.image_bounds is None else np.array(state.image_bounds)
        q, c0, M, n, alpha, G_f, g_f = robust_certificate(
            state._points, state._point_depths, state.num_features, Rn, Lr, a0, l0, gradR, JLr, general,
            self.gamma, self._r1, self._r1_2, self._r1_3, self.fov, bounds, self.fov_shift)
        return G_f, g_f, (q, c0, M, n, alpha)

    def _certificate_error(self, state: ImageState, e: Exception) -> InputError:
        return InputError(
            f"the certificate data of mode {self.mode!r} cannot be computed at this state ({e}): "
            f"{_state_magnitudes(state)}"
        )

    def project_joint(self, state: ImageState | None, arm: ArmState, v_ref, fov_features=None,
                      features=None) -> FilterResult:
        """Certified joint rates for the reference twist ``v_ref`` (see :mod:`safety.joint`).

        Solves ``min ||J qd - v_ref||^2 + mu ||qd||^2`` (``J = arm.J_cam``) subject to every
        image certificate of the mode on ``V = J qd`` (from ``state``; None when no
        obstacle is in front, then only the FoV rows of ``fov_features = (features,
        depths, image_bounds)`` if ``fov``), the joint-limit, singularity and collision
        barriers, and the hard rate box ``|qd| <= arm.qd_max``. Mode ``"none"``: the rate
        box only. The result's ``joint_rates`` are inside the rate box on every return,
        ``twist = J @ joint_rates``; an infeasible problem is a flagged result
        (``feasible=False``, the least-violation rates inside the box), never an error;
        ``active`` names the families that bind.

        The per-step arithmetic is compiled (:mod:`safety._arm_kernels`): the arm rows, the
        change of variables with the rows and the reference on ``y``
        (:func:`~safety._arm_kernels.joint_problem`) and, for ``prcbc_robust`` with an image
        state, the certificate itself; the other modes' certificates come from
        :meth:`constraints`. The problem is the one :meth:`joint_constraints` and
        :class:`~safety.joint.JointMap` define.

        With ``metric="image"`` the objective is ``||C (J qd - v_ref)||^2 + mu ||qd||^2``
        (``C^T C = W / s``, :class:`~safety.metric.MetricMap`), solved as the twist metric's
        problem with ``J' = C J``, ``v_ref' = C v_ref`` and every image constraint written
        on ``V = C^-1 V'`` (exact). ``W`` comes from the features of ``state``, else of
        ``fov_features``, else ``features = (features, depths)``; with none of them (or mode
        ``"none"``) the twist metric is used.

        Raises:
            InputError: on a ``v_ref`` that is not 6 finite numbers, an ``arm`` that is not
                an :class:`~safety.joint.ArmState`, a ``state`` that is neither None nor an
                :class:`ImageState`, a state lacking the drift or bounds the filter needs,
                or non-finite certificate data (as :meth:`project`).
            ConfigError: if ``joint_gamma * arm.dt > 1`` (the joint-limit barrier would not
                hold in the sampled loop).
        """
        t0 = perf_counter()
        v = self._joint_inputs(state, arm, v_ref)
        robust = None
        if state is not None and self.spec.block is NormSumBlock:
            G_v, g_v, robust = self._robust_compiled(state)
            block = None
            fam_v = np.full(G_v.shape[0], _FAM_FOV, dtype=np.int64)
        else:
            G_v, g_v, block, fam_v = self._joint_image_rows(state, fov_features)
            if G_v is None:
                G_v, g_v = _NO_G, _NO_g
        if self.spec.certificate is None:
            G_q, g_q, codes = _NO_G, _NO_g, _NO_CODES
        else:
            G_q, g_q, codes = self._arm_rows(arm)
        Bq, BM = (_NO_G, _NO_M) if robust is None else (robust[0], robust[2])
        J_obj, v_obj = arm.J_cam, v
        mm = self._joint_metric(state, fov_features, features)
        if mm is not None:  # V' = C V: the objective's twist; the constraints on V = T_c V'
            Cc, Tc = mm
            J_obj, v_obj = Cc @ arm.J_cam, Cc @ v
            G_v = G_v @ Tc if G_v.shape[0] else G_v
            block = block_in_y(block, Tc)
            if robust is not None:
                Bq, BM = Bq @ Tc, BM @ Tc
        Rinv, T, ub, ok, Gy, gy, y_ref, q_y, M_y = joint_problem(
            J_obj, self.mu, arm.qd_max, v_obj, np.ascontiguousarray(G_v, dtype=np.float64),
            np.ascontiguousarray(g_v, dtype=np.float64), G_q, g_q, np.ascontiguousarray(Bq),
            np.ascontiguousarray(BM))
        if not ok:  # cannot happen for mu > 0 and finite J
            raise InputError(f"J^T J + mu I is not positive definite (mu={self.mu!r}, J={arm.J_cam!r})")
        if robust is None:
            block_y = block_in_y(block, T)
        else:
            block_y = NormSumBlock(NormSumCoefficients(q=q_y, c0=robust[1], M=M_y, n=robust[3], alpha=robust[4],
                                                       eps=self._robust_eps_y))
        y, feasible, slack, iters, kkt, viol, mult, _, code, qp_iters = _project(
            y_ref, -ub, ub, Gy, gy, block_y, self.tol, nhard=12)
        if code == BAD_DATA:
            raise InputError(f"{nonfinite_message(Gy, gy, block_y)} (mode {self.mode!r}, joint space; "
                             f"{'no image state' if state is None else _state_magnitudes(state)})")
        status = STATUS_NAMES[code]
        if not np.isfinite(y).all():  # defensive: never hand NaN to a robot, and say so
            y = np.zeros(6)
            feasible = False
            status = "numerical"
        qd, twist, present, unchanged = joint_answer(
            y, y_ref, Rinv, arm.J_cam, arm.qd_max, mult, fam_v, codes, _FAM_ARM0, _FAM_RATE, feasible, Gy, gy,
            self.tol, *(_NO_BLOCK if block_y is None else block_y.kernel))
        active = tuple(f for f, on in zip(FAMILIES, present.tolist(), strict=True) if on)
        return FilterResult(twist, bool(feasible), bool(iters > 0 or not unchanged), float(slack), float(viol),
                            perf_counter() - t0, int(iters), self.mode, float(kkt), status, int(qp_iters),
                            joint_rates=qd, active=active)

    def _joint_metric(self, state, fov_features, features):
        """``(C, T)`` of the image metric for :meth:`project_joint` (None: the twist metric)."""
        if self.metric != "image" or self.spec.certificate is None:
            return None
        for src in ((state.features, state.depths) if state is not None else None, fov_features, features):
            if src is not None:
                C, T, _ = self._metric_factor(src[0], src[1])
                return C, T
        return None

    def _joint_inputs(self, state, arm, v_ref) -> np.ndarray:
        """``v_ref`` as a float array after :meth:`project_joint`'s input checks (its Raises)."""
        v = np.array(v_ref, dtype=float)
        if v.shape != (6,):
            raise InputError(f"v_ref must have 6 entries, got shape {np.shape(v_ref)}: {v_ref!r}")
        if not np.isfinite(v).all():
            raise InputError(f"v_ref must be finite, got {v_ref!r}")
        if not isinstance(arm, ArmState):
            raise InputError(f"arm must be a safety.ArmState, got {type(arm).__name__}")
        if state is not None:
            if not isinstance(state, ImageState):
                raise InputError(f"state must be an ImageState or None, got {type(state).__name__}")
            if self.spec.certificate is not None:
                if self.obstacle_drift and not state.has_drift:
                    raise InputError("obstacle_drift=True but the ImageState carries no obstacle drift")
                if self.fov and state.image_bounds is None:
                    raise InputError("fov=True but the ImageState carries no image_bounds")
        if self.joint_gamma * arm.dt > 1.0:
            raise ConfigError(
                f"joint_gamma * dt = {self.joint_gamma} * {arm.dt} > 1: the joint-limit barrier would not hold "
                f"between samples; use joint_gamma <= {1.0 / arm.dt:g}"
            )
        return v


def _check_joint_settings(space, mu, joint_gamma, singularity_gamma, collision_gamma, joint_margin,
                          collision_margin, sigma_floor):
    """The joint-space settings checked (ConfigError naming the first bad one): ``(mu, sigma_floor)``."""
    if space not in SPACES:
        raise ConfigError(f"unknown space {space!r}; expected one of {SPACES}")
    mu = finite_float("mu", mu)
    if not 0.0 < mu <= 1e2:
        raise ConfigError(f"mu must be finite and in (0, 100], got {mu!r}")
    for name, val in (("joint_gamma", joint_gamma), ("singularity_gamma", singularity_gamma),
                      ("collision_gamma", collision_gamma)):
        val = finite_float(name, val)
        if not 0.0 < val <= GAMMA_MAX:
            raise ConfigError(f"{name} must be finite and in (0, {GAMMA_MAX}], got {val!r}")
    for name, val in (("joint_margin", joint_margin), ("collision_margin", collision_margin)):
        val = finite_float(name, val)
        if not 0.0 <= val <= 1.0:
            raise ConfigError(f"{name} must be finite and in [0, 1], got {val!r}")
    if sigma_floor is not None:
        sigma_floor = finite_float("sigma_floor", sigma_floor)
        if not 0.0 <= sigma_floor <= 1e2:
            raise ConfigError(f"sigma_floor must be finite and in [0, 100] (or None), got {sigma_floor!r}")
    return mu, sigma_floor


def _state_magnitudes(state: ImageState) -> str:
    """The state's extreme values, for error messages."""
    if state.num_obstacles == 1 and np.ndim(state.obstacle_center) == 1:
        obstacles = (f"obstacle_depth = {state.obstacle_depth:.3g}, "
                     f"obstacle_radius = {state.obstacle_radius:.3g}")
    else:
        Z_o, R = np.asarray(state.obstacle_depth), np.asarray(state.obstacle_radius)
        obstacles = (f"{state.num_obstacles} obstacles, obstacle_depth in [{Z_o.min():.3g}, {Z_o.max():.3g}], "
                     f"obstacle_radius in [{R.min():.3g}, {R.max():.3g}]")
    return (
        f"max |features| = {np.abs(state.features).max():.3g}, depths in [{state.depths.min():.3g}, "
        f"{state.depths.max():.3g}], {obstacles}, "
        f"max |obstacle_center| = {np.abs(state.obstacle_center).max():.3g}"
    )
