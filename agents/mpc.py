"""The paper's MPC IBVS expert (§2.2), as a condensed QP solved by proxsuite.

Prediction model and cost (the paper's eqs. 4-5), with ``V(k) = D u(k)``,
``D = diag(twist_scale)`` and ``u(k)`` the normalized action:

.. math::

    e(k+1) = e(k) + \\Delta t\\, L_k V(k), \\qquad e(0) = s - s^*

    \\min_{u(0..N-1) \\in [-1, 1]^6}\\;
        \\sum_{k=1}^{N-1} e(k)^T Q e(k) + e(N)^T F e(N) + \\sum_{k=0}^{N-1} V(k)^T R V(k)

(``e(0)^T Q e(0)`` is a constant and dropped). Stacking ``E = [e(1); ...; e(N)]`` gives
``E = 1 \\otimes e(0) + B U`` with the block lower-triangular ``B_{kj} = \\Delta t L_j D``
(``j < k``), and the condensed QP over ``U = [u(0); ...; u(N-1)]``

.. math::

    \\min_U \\tfrac12 U^T H U + g^T U, \\quad
    H = 2 (B^T \\bar Q B + \\bar R), \\quad g = 2 B^T \\bar Q (1 \\otimes e(0)), \\quad
    -1 \\le U \\le 1

with ``Q_bar = blkdiag(Q, ..., Q, F)`` and ``R_bar = blkdiag(D R D, ...)``.

``linearization``:

``"frozen"`` (the paper)
    ``L_k = L(s(0), Z(0))`` for every ``k``.
``"relinearize"``
    ``L_k = L(s_nom(k), Z_nom(k))`` along a nominal trajectory, predicted from the nominal
    plan with the nonlinear point kinematics, depths included:
    ``s(k+1) = s(k) + dt L(s(k), Z(k)) V(k)``,
    ``Z(k+1) = Z(k) + dt (-v_z - Z(k) (w_x y(k) - w_y x(k)))``
    (:func:`ibvs_geometry.depth_rate`). The nominal plan starts
    as the shifted previous solution; each QP solution becomes the next nominal plan, for
    up to ``sqp_iterations`` QPs or until the plan moves less than ``sqp_tol``
    (``sqp_iterations=1`` is the real-time-iteration scheme). This is the
    linear-time-varying (LTV) fixed-point form of sequential QP: ``L_k`` is re-evaluated,
    but its derivative with respect to the state is not included.

``occlusion_constraints=True`` (beyond the paper; MPC-CBF)
    The control barrier certificate of docs/DESIGN.md §3 at every step of the horizon and
    for every (obstacle, feature) pair,
    ``G_{o,i}(k) V(k) + gamma h_{o,i}(k) + xi_{k,o,i} >= 0`` with slack ``xi >= 0``, where
    ``h_{o,i} = ||s_i - s_o||^2 - R_{n,o}^2`` and
    ``G_{o,i} = 2 Ds_{o,i}^T (L_i - L_o) - 2 R_{n,o} L_{r,o}``. The rows are ordered
    ``(k, o, i)``: at each step obstacle-major, as the shield stacks its certificates
    (row ``o n + i`` is the pair (obstacle ``o``, feature ``i``)). An obstacle slot with
    ``Z_o <= 1 mm`` (beside or behind the camera) or ``R_n <= 0`` (absent) occludes nothing:
    its rows are kept (same QP size, same warm start) but cannot bind.
    Each obstacle is assumed static in the world: its image is predicted with ``L_o V`` and
    its radius with ``L_r V`` (frozen or along the nominal, like the features). ``h(k)``
    is linearised in ``U`` around the nominal plan,
    ``h(k) ~ h^nom(k) + dt sum_{j<k} G(k, j) D (u(j) - u_nom(j))``, so the
    constraint at step ``k > 0`` sees how the earlier inputs move the features; ``G(k)``
    itself is held at the nominal. The slack enters the cost as
    ``slack_weight * sum(xi) + slack_quadratic / 2 * ||xi||^2`` (an exact penalty), so the
    QP is always feasible. At ``k = 0`` the rows are exactly the shield's CBC rows (rows with
    a norm above 1 are normalised, which keeps the half-space).
    ``radius_model`` chooses the paper's disc ``R_n = R / Z_o`` or the conservative cone
    radius of :mod:`ibvs_geometry.sphere`, both through
    :func:`ibvs_geometry.sphere_radius_terms`, the function the shield uses: a cone radius
    that is infinite (camera inside the sphere, view cone past the horizon) or above
    :data:`ibvs_geometry.CONE_RADIUS_CAP` enters as that cap with a zero rate row, so every
    row stays finite and the state reads as unsafe.

The number of features ``n`` and of obstacle slots ``M`` are read from each observation
(``features`` has ``2 n`` values, ``obstacle_depth`` ``M``); ``Q`` and ``F`` given as
numbers are expanded to ``2 n x 2 n`` then, and a diagonal or matrix weight fixes ``n`` (a
mismatching observation raises ``ValueError``). The QP has ``6 N`` inputs and, with
occlusion constraints, ``N M n`` rows and slacks.

``feature_filter_gain`` (``K``, beyond the paper; ``1`` is the paper's raw measurement)
    The features given to the QP are a constant-gain observer's estimate, not the raw
    measurement. With ``u(k-1)`` the action this controller returned last step,
    ``Z(k-1)`` the depths then and ``y(k)`` the measured features,

    .. math::

        \\hat s^-(k) = \\hat s(k-1) + \\Delta t\\, L(\\hat s(k-1), Z(k-1))\\, D u(k-1), \\qquad
        \\hat s(k) = \\hat s^-(k) + K (y(k) - \\hat s^-(k))

    (the first step of an episode, or the one after a bad observation, starts from
    ``s_hat = y``). Derivation of the noise it removes: with an exact model and white
    measurement noise ``w`` of variance ``sigma^2`` per coordinate, the estimation error
    ``eps = s_hat - s`` obeys ``eps(k) = (1 - K) eps(k-1) + K w(k)``, so
    ``E eps^2 = K / (2 - K) sigma^2`` (``K = 0.5``: a third of the raw variance). The
    prediction term makes it track a moving camera without the lag of a plain low-pass
    filter; what it does not know (a twist changed by a shield, the linearisation error of
    one step) enters as a bias ``(1 - K) / K`` times the per-step model error, which the
    next measurements wash out at the rate ``1 - K`` per step. The obstacle measurements
    are used raw.

Fallback: when the QP is not solved (proxsuite status other than ``PROXQP_SOLVED``, or a
non-finite result) the controller plays the next input of the shifted previous plan
(``fallback="previous_plan"``) and counts ``"qp_failed"``; with no previous plan left, or
``fallback="zero"``, it holds still (zero twist). A malformed observation
(:class:`agents.base.ObservationError`) takes the same fallback, counted
``"bad_observation"``, and so does a ``numpy.linalg.LinAlgError`` (``"linalg_error"``).
Any other exception is a bug and propagates.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from proxsuite import proxqp

from agents.base import Controller, validate_positive
from ibvs_geometry import (
    SPHERE_RADIUS_MODELS,
    depth_rate,
    interaction_matrix_stack,
    point_interaction_matrix,
    sphere_radius_terms,
)

LINEARIZATIONS = ("frozen", "relinearize")
FALLBACKS = ("previous_plan", "zero")
RADIUS_MODELS = SPHERE_RADIUS_MODELS
WARM_STARTS = ("previous", "shifted", "none")
#: Depth floor used only inside the *prediction* (a predicted depth can cross zero for a
#: wild nominal plan; the measured depths are validated instead).
_MIN_PREDICTED_DEPTH = 1e-3
_SLACK_UPPER = 1e20
#: Obstacle depth (m) below which the obstacle is treated as beside/behind the camera.
_MIN_OBSTACLE_DEPTH = 1e-3
#: Default observer gain on the measured features (``MPCController.feature_filter_gain``).
DEFAULT_FEATURE_FILTER_GAIN = 0.5


def _weight_matrix(name: str, value, dim: int | None) -> np.ndarray:
    """Scalar, diagonal ``(d,)`` or full symmetric PSD ``(d, d)`` weight, checked.

    With ``dim`` given, the weight is returned as a ``(dim, dim)`` matrix and ``d`` must
    equal ``dim``. With ``dim=None`` (a feature weight before the number of features is
    known) ``d`` must be even (two coordinates per feature) and the checked weight is
    returned in its given form (0-d, 1-d or 2-d), for :func:`_expand_weight` later.
    """
    W = np.asarray(value, dtype=float)
    what = f"({dim},) diagonal or a ({dim}, {dim}) matrix" if dim is not None else "diagonal or a square matrix"
    if W.ndim > 2 or (W.ndim == 2 and W.shape[0] != W.shape[1]) or not np.all(np.isfinite(W)):
        raise ValueError(f"{name} must be a number, a {what}, got {value!r}")
    if W.ndim > 0:
        d = W.shape[0]
        if (dim is not None and d != dim) or (dim is None and (d == 0 or d % 2)):
            raise ValueError(f"{name} must be a number, a {what}" + (" of even size" if dim is None else "")
                             + f", got {value!r}")
        M = np.diag(W) if W.ndim == 1 else W
        if not np.allclose(M, M.T) or np.min(np.linalg.eigvalsh(M)) < -1e-12:
            raise ValueError(f"{name} must be symmetric positive semidefinite, got {value!r}")
    elif W < 0.0:
        raise ValueError(f"{name} must be symmetric positive semidefinite, got {value!r}")
    return W if dim is None else _expand_weight(name, W, dim)


def _expand_weight(name: str, W: np.ndarray, dim: int) -> np.ndarray:
    """A weight checked by :func:`_weight_matrix` as a ``(dim, dim)`` matrix.

    Raises:
        ValueError: if a diagonal or matrix weight has another size than ``dim``.
    """
    if W.ndim == 0:
        return float(W) * np.eye(dim)
    if W.shape[0] != dim:
        raise ValueError(f"{name} has size {W.shape[0]} but the observation has {dim // 2} features "
                         f"(needs size {dim})")
    return np.diag(W) if W.ndim == 1 else W.copy()


@dataclass(frozen=True)
class MPCQP:
    """One condensed QP: ``min 1/2 z^T H z + g^T z`` s.t. ``l <= C z <= u``, ``lb <= z <= ub``.

    ``z = [U; xi]``: ``6 N`` normalized inputs, then one slack per occlusion row (none
    without occlusion constraints). ``C`` has zero rows without occlusion constraints.
    """

    H: np.ndarray
    g: np.ndarray
    C: np.ndarray
    l: np.ndarray
    u: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    n_inputs: int
    L: np.ndarray  # (N, 2n, 6) feature interaction matrices of the prediction model


@dataclass(frozen=True)
class MPCSolution:
    """Result of one control step.

    Attributes:
        found: the QP (all SQP iterations) was solved.
        plan: ``(N, 6)`` normalized input plan (the fallback plan when not found).
        predicted_features: ``(N + 1, 2 n)`` features predicted from ``plan`` with the
            last QP's model ``s(k+1) = s(k) + dt L_k V(k)`` (frozen or along the nominal).
        max_slack: largest occlusion slack (0 without occlusion constraints).
        qp_iterations: proxsuite iterations, summed over the SQP iterations.
        sqp_iterations: number of QPs solved.
        solve_time_s: wall time of building and solving all QPs.
        status: proxsuite status name of the last QP.
    """

    found: bool
    plan: np.ndarray
    predicted_features: np.ndarray
    max_slack: float
    qp_iterations: int
    sqp_iterations: int
    solve_time_s: float
    status: str


@dataclass(frozen=True)
class _Nominal:
    """Nominal trajectory and the matrices evaluated along it (k = 0..N), M obstacle slots.

    An absent slot (``present[o]`` false) is not predicted: its centre stays at the
    observed value and its radius, ``L_o`` and ``L_r`` are zero.
    """

    s: np.ndarray  # (N+1, n, 2) features
    so: np.ndarray  # (N+1, M, 2) obstacle centres
    rn: np.ndarray  # (N+1, M) obstacle image radii
    L: np.ndarray  # (N, 2n, 6) feature interaction used for step k -> k+1
    Lo: np.ndarray  # (N, M, 2, 6)
    Lr: np.ndarray  # (N, M, 6)
    present: np.ndarray  # (M,) bool: the slot is in front of the camera and gets rows


class ProxQPWorkspace:
    """A proxsuite dense QP kept across control steps (one per episode / per vectorized env).

    The first solve (or one whose dimensions changed, or after a failure) builds the solver
    with ``init`` (Ruiz preconditioner computed) and a primal warm start. Later solves call
    ``update`` with the new problem data, keeping the preconditioner, and warm-start with

    ``"previous"`` (default): proxsuite's ``WARM_START_WITH_PREVIOUS_RESULT``, the previous
        primal *and dual* solution; measured here at 2-3 iterations per closed-loop step;
    ``"shifted"``: the shifted previous plan as primal guess, duals cleared (the classic
        MPC warm start; about 10 iterations, since proxsuite 0.8's Python API takes no box
        duals);
    ``"none"``: a cold start.

    The linearisation point of the QP is the shifted previous plan in every mode. A failed
    warm-started solve is retried once from scratch within the same call.
    """

    def __init__(self, eps_abs: float, max_iter: int, mode: str = "previous") -> None:
        if mode not in WARM_STARTS:
            raise ValueError(f"warm_start must be one of {WARM_STARTS}, got {mode!r}")
        self.eps_abs, self.max_iter, self.mode = eps_abs, max_iter, mode
        self._solver = None
        self._dims: tuple[int, int] | None = None

    def _fresh(self, qp: MPCQP, n: int, n_in: int):
        solver = proxqp.dense.QP(n, 0, n_in, True)
        solver.settings.eps_abs = self.eps_abs
        solver.settings.eps_rel = 0.0
        solver.settings.max_iter = self.max_iter
        solver.settings.verbose = False
        C, l, u = (qp.C, qp.l, qp.u) if n_in else (None, None, None)
        solver.init(qp.H, qp.g, None, None, C, l, u, qp.lb, qp.ub, True)
        return solver

    def solve(self, qp: MPCQP, warm_start: np.ndarray | None = None):
        """``(z, status_name, iterations)``; ``z`` is ``None`` unless proxsuite reports SOLVED.

        A warm-started solve that fails is retried once from a freshly built solver
        (primal warm start only) before giving up; ``iterations`` counts both.
        """
        n, n_in = qp.H.shape[0], qp.C.shape[0]
        guess = None if warm_start is None else np.asarray(warm_start, dtype=float)
        if self._solver is not None and self._dims == (n, n_in):
            solver = self._solver
            C, l, u = (qp.C, qp.l, qp.u) if n_in else (None, None, None)
            solver.update(qp.H, qp.g, None, None, C, l, u, qp.lb, qp.ub, False)
            if self.mode == "previous":
                solver.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
                solver.solve()
            elif self.mode == "shifted" and guess is not None:
                solver.settings.initial_guess = proxqp.InitialGuess.WARM_START
                solver.solve(guess, None, None)
            else:
                solver.settings.initial_guess = proxqp.InitialGuess.NO_INITIAL_GUESS
                solver.solve()
            z, name, iters = self._result(solver)
            if z is not None:
                return z, name, iters
        else:
            iters = 0
        solver = self._fresh(qp, n, n_in)
        self._solver, self._dims = solver, (n, n_in)
        if guess is not None and self.mode != "none":
            solver.settings.initial_guess = proxqp.InitialGuess.WARM_START
            # Primal only: proxsuite 0.8 crashes on zero-size dual arrays with box constraints.
            solver.solve(guess, None, None)
        else:
            solver.settings.initial_guess = proxqp.InitialGuess.NO_INITIAL_GUESS
            solver.solve()
        z, name, more = self._result(solver)
        if z is None:
            self._solver = None  # rebuild from scratch next time
        return z, name, iters + more

    @staticmethod
    def _result(solver):
        res = solver.results
        status = res.info.status
        name = getattr(status, "name", str(status))
        if status != proxqp.QPSolverOutput.PROXQP_SOLVED or not np.all(np.isfinite(res.x)):
            return None, name, int(res.info.iter)
        return np.array(res.x), name, int(res.info.iter)


class MPCController(Controller):
    """Condensed-QP MPC for IBVS (module docstring), returning the first input of the plan.

    Args:
        twist_scale: ``(6,)`` ``[v_max]*3 + [w_max]*3`` (m/s, rad/s), or one number.
        dt: control period, seconds.
        horizon: ``N`` (steps).
        Q, R, F: weights on ``e`` (``2n x 2n``, ``n`` features), on ``V`` (6x6, physical
            units) and on ``e(N)``; each a number, a diagonal or a full PSD matrix.
            ``F=None`` uses ``Q``. A number fits any ``n`` (module docstring).
        linearization: ``"frozen"`` or ``"relinearize"``.
        sqp_iterations: most QPs per control step when the QP depends on the nominal
            plan (``"relinearize"`` or occlusion constraints); 1 otherwise. The default 1
            is the real-time iteration: one QP per step, linearised along the shifted
            previous plan, so the linearisation converges over the closed loop.
        sqp_tol: stop the SQP when the plan moves less than this (normalized units).
        occlusion_constraints: add the CBC rows along the horizon (MPC-CBF).
        cbf_gamma: class-K gain ``gamma`` of the certificates, 1/s.
        radius_model: ``"disc"`` (``R/Z_o``, the paper) or ``"cone"`` (conservative).
        slack_weight, slack_quadratic: linear and quadratic penalty on the slacks.
        fallback: ``"previous_plan"`` or ``"zero"`` (module docstring).
        warm_start: ``"previous"``, ``"shifted"`` or ``"none"`` (:class:`ProxQPWorkspace`).
        eps_abs: proxsuite absolute tolerance.
        max_iter: proxsuite iteration limit.
        feature_filter_gain: observer gain ``K`` in ``(0, 1]`` on the measured features
            (module docstring); ``1.0`` feeds the raw measurement to the QP (the paper).
    """

    def __init__(
        self,
        twist_scale,
        dt: float,
        horizon: int = 10,
        Q=1.0,
        R=3e-4,
        F=None,
        linearization: str = "frozen",
        sqp_iterations: int = 1,
        sqp_tol: float = 1e-3,
        occlusion_constraints: bool = False,
        cbf_gamma: float = 1.0,
        radius_model: str = "disc",
        slack_weight: float = 1e3,
        slack_quadratic: float = 1.0,
        fallback: str = "previous_plan",
        warm_start: str = "previous",
        eps_abs: float = 1e-10,
        max_iter: int = 1000,
        feature_filter_gain: float = DEFAULT_FEATURE_FILTER_GAIN,
    ) -> None:
        super().__init__(twist_scale)
        self.dt = validate_positive("dt", dt)
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        if isinstance(sqp_iterations, bool) or not isinstance(sqp_iterations, (int, np.integer)) or sqp_iterations < 1:
            raise ValueError(f"sqp_iterations must be an integer >= 1, got {sqp_iterations!r}")
        if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
            raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
        if linearization not in LINEARIZATIONS:
            raise ValueError(f"linearization must be one of {LINEARIZATIONS}, got {linearization!r}")
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
        if radius_model not in RADIUS_MODELS:
            raise ValueError(f"radius_model must be one of {RADIUS_MODELS}, got {radius_model!r}")
        self.horizon = int(horizon)
        self.Q = _weight_matrix("Q", Q, None)
        self.R = _weight_matrix("R", R, 6)
        self.F = self.Q.copy() if F is None else _weight_matrix("F", F, None)
        self.linearization = linearization
        self.sqp_iterations = int(sqp_iterations)
        self.sqp_tol = validate_positive("sqp_tol", sqp_tol)
        self.occlusion_constraints = bool(occlusion_constraints)
        self.cbf_gamma = validate_positive("cbf_gamma", cbf_gamma)
        self.radius_model = radius_model
        self.slack_weight = validate_positive("slack_weight", slack_weight)
        self.slack_quadratic = validate_positive("slack_quadratic", slack_quadratic)
        self.fallback = fallback
        if warm_start not in WARM_STARTS:
            raise ValueError(f"warm_start must be one of {WARM_STARTS}, got {warm_start!r}")
        self.warm_start = warm_start
        self.eps_abs = validate_positive("eps_abs", eps_abs)
        self.max_iter = int(max_iter)
        K = feature_filter_gain
        if isinstance(K, bool) or not isinstance(K, (int, float, np.integer, np.floating)) or not 0.0 < K <= 1.0:
            raise ValueError(f"feature_filter_gain must be a number in (0, 1], got {feature_filter_gain!r}")
        self.feature_filter_gain = float(K)
        self._estimate: tuple[np.ndarray, np.ndarray] | None = None  # (s_hat, depths) of the last step
        self._last_action: np.ndarray | None = None

        N = self.horizon
        self._D = np.diag(self.twist_scale)
        self._Qbars: dict[int, np.ndarray] = {}  # Q_bar per number of feature coordinates
        self._Rbar = np.kron(np.eye(N), self._D @ self.R @ self._D)
        self._tril = np.tril(np.ones((N, N), bool))  # [k, j]: e(k+1) depends on u(j)
        self._strict = np.tril(np.ones((N, N), bool), -1)  # [k, j]: j < k
        self._plan: np.ndarray | None = None
        self._plan_age = 0  # fallback steps taken since _plan was solved
        self._workspace = ProxQPWorkspace(self.eps_abs, self.max_iter, self.warm_start)
        self.last_solution: MPCSolution | None = None

    @classmethod
    def from_env(cls, env, **kwargs: Any) -> "MPCController":
        """Build from ``env.unwrapped.safety_context()`` (``twist_scale``, ``dt``); ``kwargs`` override."""
        ctx = cls.safety_context(env)
        kwargs.setdefault("dt", ctx["dt"])
        return cls(twist_scale=ctx["twist_scale"], **kwargs)

    # ------------------------------------------------------------------ memory
    def _reset_memory(self) -> None:
        self._plan = None
        self._plan_age = 0
        self._workspace = ProxQPWorkspace(self.eps_abs, self.max_iter, self.warm_start)
        self._estimate = None
        self._last_action = None

    def _get_memory(self):
        plan = None if self._plan is None else self._plan.copy()
        return (plan, self._plan_age, self._workspace, self._estimate, self._last_action)

    def _set_memory(self, memory) -> None:
        plan, self._plan_age, self._workspace, self._estimate, self._last_action = memory
        self._plan = None if plan is None else np.array(plan, dtype=float)

    def act(self, obs) -> np.ndarray:
        """:meth:`Controller.act`, remembering the returned action for the feature observer."""
        action = super().act(obs)
        if self.last_fallback == "bad_observation":
            self._estimate = None  # the observer missed a measurement: restart from the next one
        self._last_action = action.astype(float)
        return action

    def filter_features(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The observer's feature estimate ``s_hat(k)`` (module docstring) for this step.

        Updates the stored estimate; ``feature_filter_gain = 1`` returns the measurement.
        """
        y = obs["features"]
        prev = self._estimate
        if self.feature_filter_gain == 1.0 or prev is None or self._last_action is None or prev[0].size != y.size:
            s_hat = y.copy()
        else:
            s_prev, Z_prev = prev
            L = interaction_matrix_stack(s_prev.reshape(-1, 2), Z_prev)
            s_pred = s_prev + self.dt * L @ (self._last_action * self.twist_scale)
            s_hat = s_pred + self.feature_filter_gain * (y - s_pred)
        self._estimate = (s_hat, obs["feature_depths"].copy())
        return s_hat

    def shifted_plan(self) -> np.ndarray | None:
        """The previous plan shifted by one step (last input repeated), or ``None``."""
        if self._plan is None:
            return None
        return np.vstack([self._plan[1:], self._plan[-1:]])

    def fallback_action(self) -> np.ndarray:
        """Next input of the shifted previous plan, else zero (module docstring).

        Each fallback step shifts the stored plan once more; after ``N - 1`` consecutive
        fallbacks the plan is used up and the controller holds still.
        """
        if self.fallback == "previous_plan" and self._plan is not None and self._plan_age < self.horizon - 1:
            self._plan = self.shifted_plan()
            self._plan_age += 1
            return self._plan[0].copy()
        self._plan = None
        return np.zeros(6)

    # ------------------------------------------------------------------ model
    @property
    def _needs_nominal(self) -> bool:
        return self.linearization == "relinearize" or self.occlusion_constraints

    def _qbar(self, m2: int) -> np.ndarray:
        """``Q_bar = blkdiag(Q, ..., Q, F)`` for ``m2 = 2 n`` feature coordinates (cached)."""
        Qbar = self._Qbars.get(m2)
        if Qbar is None:
            N = self.horizon
            blocks = [_expand_weight("Q", self.Q, m2)] * (N - 1) + [_expand_weight("F", self.F, m2)]
            Qbar = np.zeros((N * m2, N * m2))
            for k, W in enumerate(blocks):
                Qbar[k * m2 : (k + 1) * m2, k * m2 : (k + 1) * m2] = W
            self._Qbars[m2] = Qbar
        return Qbar

    def _radius_and_row(self, so: np.ndarray, Zo: float, R_metric: float) -> tuple[float, np.ndarray]:
        return sphere_radius_terms(so[0], so[1], Zo, R_metric, self.radius_model)

    @staticmethod
    def present_obstacles(obs: dict[str, np.ndarray]) -> np.ndarray:
        """``(M,)`` bools: the slots that get occlusion rows, ``Z_o > 1 mm`` and ``R_n > 0``.

        Stricter than :func:`agents.base.present_obstacles` by the 1 mm depth floor (an
        obstacle touching the camera plane has no usable image).
        """
        return (obs["obstacle_depth"] > _MIN_OBSTACLE_DEPTH) & (obs["obstacle_radius"] > 0.0)

    def nominal(self, obs: dict[str, np.ndarray], plan: np.ndarray, with_obstacles: bool = True) -> _Nominal:
        """Predict features, obstacle images and radii under ``plan`` ``(N, 6)`` (normalized).

        Every present obstacle (:meth:`present_obstacles`) is predicted as a static sphere;
        an absent slot keeps its observed centre with zero radius and zero rows.
        ``with_obstacles=False`` (the MPC without occlusion rows) predicts the features only
        and reads every slot as absent.
        """
        N = self.horizon
        V = plan * self.twist_scale
        n = obs["features"].size // 2
        M = obs["obstacle_depth"].size
        present = self.present_obstacles(obs) if with_obstacles else np.zeros(M, bool)
        act = np.flatnonzero(present)
        P = act.size
        so_all = obs["obstacle_center"].reshape(M, 2)
        # One state of n + P image points: the features, then the present obstacle centres
        # (static points too), so that every interaction matrix, depth rate and step below
        # is one call for all of them.
        if P:
            pts = np.concatenate([obs["features"], so_all[act].reshape(-1)]).reshape(n + P, 2)
            depths = np.concatenate([obs["feature_depths"], obs["obstacle_depth"][act]])
        else:
            pts, depths = obs["features"].reshape(n, 2), obs["feature_depths"].copy()
        R_metric = np.abs(obs["obstacle_radius"][act]) * depths[n:]
        rn, Lr = self._radii_and_rows(pts[n:], depths[n:], R_metric)
        Lall = interaction_matrix_stack(pts, depths)  # (2 (n + P), 6)
        if self.linearization == "frozen":
            # Linear prediction with frozen matrices: cumulative sums, no loop over k.
            zero = np.zeros((1, 6))
            cum = self.dt * np.cumsum(np.vstack([zero, V]), axis=0)  # (N+1, 6)
            traj = pts[None] + (cum @ Lall.T).reshape(N + 1, n + P, 2)
            rn_p = np.empty((N + 1, P))
            for p in range(P):
                rn_p[:, p] = rn[p] + cum @ Lr[p]
            L, Lo = Lall[: 2 * n], Lall[2 * n :].reshape(P, 2, 6)
            return self._scatter(N, M, act, traj[:, :n], so_all, traj[:, n:], rn_p,
                                 np.broadcast_to(L, (N,) + L.shape), np.broadcast_to(Lo, (N, P, 2, 6)),
                                 np.broadcast_to(Lr, (N, P, 6)))
        traj = np.empty((N + 1, n + P, 2))
        rn_p = np.empty((N + 1, P))
        Ls, Lr_p = np.empty((N, 2 * (n + P), 6)), np.empty((N, P, 6))
        for k in range(N):
            if k > 0:
                Lall = point_interaction_matrix(pts[:, 0], pts[:, 1], depths).reshape(-1, 6)
                rn, Lr = self._radii_and_rows(pts[n:], depths[n:], R_metric)
            traj[k], rn_p[k], Ls[k], Lr_p[k] = pts, rn, Lall, Lr
            v = V[k]
            Z_dot = depth_rate(pts[:, 0], pts[:, 1], depths, v)
            pts = pts + self.dt * (Lall @ v).reshape(n + P, 2)
            depths = np.maximum(depths + self.dt * Z_dot, _MIN_PREDICTED_DEPTH)
        rn, _ = self._radii_and_rows(pts[n:], depths[n:], R_metric)
        traj[N], rn_p[N] = pts, rn
        return self._scatter(N, M, act, traj[:, :n], so_all, traj[:, n:], rn_p, Ls[:, : 2 * n],
                             Ls[:, 2 * n :].reshape(N, P, 2, 6), Lr_p)

    @staticmethod
    def _scatter(N, M, act, s_traj, so_all, so_p, rn_p, Ls, Lo_p, Lr_p) -> _Nominal:
        """The :class:`_Nominal` over all ``M`` slots from the present slots' predictions."""
        present = np.zeros(M, bool)
        present[act] = True
        if act.size == M:
            return _Nominal(s_traj, so_p, rn_p, Ls, Lo_p, Lr_p, present)
        so_traj = np.broadcast_to(so_all, (N + 1, M, 2)).copy()
        rn_traj, Los, Lrs = np.zeros((N + 1, M)), np.zeros((N, M, 2, 6)), np.zeros((N, M, 6))
        if act.size:
            so_traj[:, act], rn_traj[:, act], Los[:, act], Lrs[:, act] = so_p, rn_p, Lo_p, Lr_p
        return _Nominal(s_traj, so_traj, rn_traj, Ls, Los, Lrs, present)

    def _radii_and_rows(self, so: np.ndarray, Zo: np.ndarray, R_metric: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(R_n (P,), L_r (P, 6))`` of ``P`` obstacles (:meth:`_radius_and_row` each)."""
        rn, Lr = np.empty(Zo.size), np.empty((Zo.size, 6))
        for p in range(Zo.size):
            rn[p], Lr[p] = self._radius_and_row(so[p], float(Zo[p]), float(R_metric[p]))
        return rn, Lr

    def build_qp(self, obs: dict[str, np.ndarray], nominal_plan: np.ndarray | None = None) -> MPCQP:
        """The condensed QP (module docstring) for an unpacked observation.

        Args:
            obs: float arrays as returned by :func:`agents.base.unpack_observation`.
            nominal_plan: ``(N, 6)`` normalized plan to linearise around (``"relinearize"``
                and occlusion rows); ``None`` uses zeros.
        """
        N, m2 = self.horizon, obs["features"].size
        n = m2 // 2
        Qbar = self._qbar(m2)
        plan = np.zeros((N, 6)) if nominal_plan is None else np.asarray(nominal_plan, float)
        nom = self.nominal(obs, plan, with_obstacles=self.occlusion_constraints)
        e0 = obs["features"] - obs["desired_features"]
        cols = self.dt * nom.L @ self._D  # (N, 2n, 6): effect of u(j) on e(k+1), k >= j
        B = np.where(self._tril[:, :, None, None], cols[None], 0.0).transpose(0, 2, 1, 3).reshape(N * m2, N * 6)
        QB = Qbar @ B
        H = 2.0 * (B.T @ QB + self._Rbar)
        g = 2.0 * QB.T @ np.tile(e0, N)
        n_u = 6 * N
        if not self.occlusion_constraints:
            return MPCQP(H, g, np.zeros((0, n_u)), np.zeros(0), np.zeros(0), -np.ones(n_u), np.ones(n_u), n_u, nom.L)

        gamma, dt = self.cbf_gamma, self.dt
        M = nom.present.size
        n_pairs = M * n  # pair p = o n + i (obstacle-major, as the shield stacks them)
        n_xi = N * n_pairs
        if not nom.present.any():
            # Every obstacle beside or behind the camera, or absent: nothing to occlude. Keep
            # the QP's dimensions (and the warm start) with rows that cannot bind.
            C_u, lower = np.zeros((n_xi, n_u)), np.full(n_xi, -_SLACK_UPPER)
            return self._with_slack(H, g, C_u, lower, nom.L)
        # Pair-indexed arrays (N, M n, ...): for M = 1 exactly the 1-obstacle arrays.
        rn = nom.rn[:N]  # (N, M)
        if M == 1:  # the same numbers, with cheaper broadcasting
            ds = nom.s[:N] - nom.so[:N, 0, None, :]
            DL = nom.L.reshape(N, n, 2, 6) - nom.Lo[:, 0, None]
        else:
            ds = (nom.s[:N, None] - nom.so[:N, :, None, :]).reshape(N, n_pairs, 2)  # nominal Ds_{o,i}(k)
            DL = (nom.L.reshape(N, 1, n, 2, 6) - nom.Lo[:, :, None]).reshape(N, n_pairs, 2, 6)  # (N_j, M n, 2, 6)
        h = np.einsum("kia,kia->ki", ds, ds) - np.repeat(rn**2, n, axis=1)  # (N, M n)
        # G_p(k, j) = 2 Ds_p(k)^T (L_i(j) - L_o(j)) - 2 R_n,o(k) L_r,o(j), shape (k, j, p, 6)
        G = (2.0 * np.einsum("kia,jiac->kjic", ds, DL).reshape(N, N, M, n, 6)
             - 2.0 * rn[:, None, :, None, None] * nom.Lr[None, :, :, None, :]).reshape(N, N, n_pairs, 6)
        GD = G @ self._D
        # Row (k, p): G(k,k,p) D u(k) + gamma dt sum_{j<k} G(k,j,p) D u(j)
        coef = np.where(self._strict[:, :, None, None], gamma * dt * GD, 0.0)
        idx = np.arange(N)
        coef[idx, idx] = GD[idx, idx]
        C_u = coef.transpose(0, 2, 1, 3).reshape(n_xi, n_u)  # rows (k, p), cols (j, c)
        shift = dt * np.einsum("kjic,jc->ki", np.where(self._strict[:, :, None, None], GD, 0.0), plan)
        lower = (-gamma * (h - shift)).reshape(-1)
        if not nom.present.all():
            absent = np.tile(np.repeat(~nom.present, n), N)  # rows (k, o, i) of absent slots
            C_u[absent] = 0.0
            lower[absent] = -_SLACK_UPPER
        return self._with_slack(H, g, C_u, lower, nom.L)

    def _with_slack(self, H: np.ndarray, g: np.ndarray, C_u: np.ndarray, lower: np.ndarray, L: np.ndarray) -> MPCQP:
        """Append one slack per occlusion row: ``C_u U + xi >= lower``, ``xi >= 0``, penalised.

        Rows whose norm exceeds 1 are divided by it first (same half-space, better
        conditioned): an obstacle predicted close to the camera plane has ``L_r ~ R/Z_o^2``
        and would otherwise put 1e9-sized entries into the QP.
        """
        n_u, n_xi = C_u.shape[1], C_u.shape[0]
        scale = 1.0 / np.maximum(np.linalg.norm(C_u, axis=1), 1.0)
        C_u, lower = C_u * scale[:, None], np.where(lower > -_SLACK_UPPER, lower * scale, lower)
        C = np.hstack([C_u, np.eye(n_xi)])
        Hx = np.zeros((n_u + n_xi, n_u + n_xi))
        Hx[:n_u, :n_u] = H
        Hx[n_u:, n_u:] = self.slack_quadratic * np.eye(n_xi)
        gx = np.concatenate([g, self.slack_weight * np.ones(n_xi)])
        lb = np.concatenate([-np.ones(n_u), np.zeros(n_xi)])
        ub = np.concatenate([np.ones(n_u), np.full(n_xi, _SLACK_UPPER)])
        return MPCQP(Hx, gx, C, lower, np.full(n_xi, _SLACK_UPPER), lb, ub, n_u, L)

    # ------------------------------------------------------------------ solver
    def solve_qp(self, qp: MPCQP, warm_start: np.ndarray | None = None, workspace: "ProxQPWorkspace | None" = None):
        """Solve ``qp`` with proxsuite's dense backend (box constraints native).

        Args:
            qp: the problem.
            warm_start: primal guess ``z`` (used by a fresh solver, or with
                ``warm_start="shifted"``).
            workspace: a :class:`ProxQPWorkspace` to reuse (``None``: a fresh one).

        Returns:
            ``(z, status_name, iterations)``; ``z`` is ``None`` unless solved.
        """
        ws = workspace if workspace is not None else ProxQPWorkspace(self.eps_abs, self.max_iter, self.warm_start)
        return ws.solve(qp, warm_start)

    def plan(self, obs: dict[str, np.ndarray]) -> MPCSolution:
        """Solve the (sequential) QP for an unpacked observation; does not touch the memory."""
        t0 = time.perf_counter()
        N = self.horizon
        nominal = self.shifted_plan()
        if nominal is None:
            nominal = np.zeros((N, 6))
        n_qp = self.sqp_iterations if self._needs_nominal else 1
        total_iter, done, status, z = 0, 0, "PROXQP_NOT_RUN", None
        found = False
        for _ in range(n_qp):
            qp = self.build_qp(obs, nominal)
            qp_L = qp.L
            n_xi = qp.H.shape[0] - qp.n_inputs
            warm = np.concatenate([nominal.reshape(-1), np.zeros(n_xi)])
            z, status, iters = self._workspace.solve(qp, warm)
            total_iter += iters
            done += 1
            if z is None:
                found = False
                break
            found = True
            new_plan = z[: qp.n_inputs].reshape(N, 6).clip(-1.0, 1.0)
            moved = float(np.max(np.abs(new_plan - nominal)))
            nominal = new_plan
            if moved < self.sqp_tol:
                break
        max_slack = float(np.max(z[qp.n_inputs :], initial=0.0)) if found else float("nan")
        # Prediction of the returned plan with the last QP's (linear time-varying) model.
        steps = self.dt * np.einsum("kac,kc->ka", qp_L, nominal * self.twist_scale)
        predicted = obs["features"][None] + np.vstack([np.zeros((1, steps.shape[1])), np.cumsum(steps, axis=0)])
        return MPCSolution(found, nominal, predicted, max_slack, total_iter, done, time.perf_counter() - t0, status)

    def _compute(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, str | None]:
        if self.feature_filter_gain != 1.0:
            obs = {**obs, "features": self.filter_features(obs)}
        sol = self.plan(obs)
        self.last_solution = sol
        if not sol.found:
            return self.fallback_action(), "qp_failed"
        self._plan, self._plan_age = sol.plan, 0
        return sol.plan[0].copy(), None
