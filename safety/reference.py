"""Independent cvxpy formulations of the shield problem, for tests and benchmarks only.

cvxpy and clarabel are test dependencies (``pip install .[test]``); they are imported
lazily and nothing in the shield's control path uses this module. Every mode is written
directly from its definition in :mod:`safety.barriers` as a disciplined convex program:

* ``cbc`` / FoV: linear rows (the FoV rows and their noise-quantile shift are computed
  here from their definition, :func:`reference_fov_rows`, not taken from the filter);
* ``prcbc``: ``||DL V||^2 / gamma^2 + b V + c <= 0`` (``A = DL^T DL / gamma^2``);
* ``prcbc_tight``: ``g0(V) >= min_{p + q = u(V)} ||p||^2 / gamma + 2 r ||q||`` (the
  inf-convolution form of the negative Huber function);
* ``prcbc_robust``: ``q V + c0 >= sum_k alpha_k ||(M_k V + n_k, eps)||``.

Several obstacles: the reference never uses the stacked multi-obstacle code of
:mod:`safety.barriers`. It splits the state into one single-obstacle state per obstacle
(:func:`safety.testing.single_obstacle_states`), writes the pair constraints of each from the
single-obstacle definitions, and lists them obstacle by obstacle (the pair (obstacle ``k``,
feature ``i``) is the ``k m + i``-th constraint, the order the filter's rows claim).

Two builds are offered: :func:`solve_rebuild` constructs a fresh problem each call (what
typical research code does) and :class:`DPPProjector` builds a parametrised problem once
per filter, feature count and obstacle count and only updates parameter values (cvxpy's DPP fast path);
it covers every mode, with or without FoV rows, either radius model and obstacle drift.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from scipy.stats import norm

from ibvs_geometry import point_interaction_matrix
from safety.filter import MODES, SafetyFilter
from safety.testing import single_obstacle_states
from safety.barriers import (  # noqa: I001
    ROBUST_NORM_EPS,
    ImageState,
    _cbc_from_terms,
    _prcbc_from_terms,
    barrier_terms,
    robust_coefficients,
    tight_coefficients,
)

#: Clarabel settings for reference answers. Clarabel stops slightly inside the feasible set,
#: so its twist is accurate to about the square root of its gap tolerance; these settings
#: give about 1e-7 and are sometimes reported as "optimal_inaccurate".
CLARABEL_TIGHT = {
    "tol_gap_abs": 1e-11,
    "tol_gap_rel": 1e-11,
    "tol_feas": 1e-11,
    "tol_ktratio": 1e-9,
    "static_regularization_constant": 1e-11,
    "iterative_refinement_max_iter": 50,
    "max_iter": 400,
}


#: Modes :class:`DPPProjector` builds (every mode the filter solves: those of
#: :data:`safety.filter.MODES` with a ``cvxpy_form``).
_DPP_MODES = tuple(name for name, spec in MODES.items() if spec.cvxpy_form is not None)

#: Norm terms per feature in :func:`safety.barriers.robust_coefficients`.
_ROBUST_TERMS = 5


#: Modes whose field-of-view barriers are shifted by the noise quantile.
_SHIFTED_FOV_MODES = ("prcbc", "prcbc_tight", "prcbc_robust")


def reference_fov_shift(filt: SafetyFilter) -> float:
    """The FoV barrier shift from its definition, not from the filter's own attribute.

    ``q = s Phi^-1(sigma)`` (one coordinate's noise ``w ~ N(0, s^2)``; the true barrier
    ``x_max - x_hat + w`` is ``>= x_max - x_hat - q`` exactly when ``w >= -q``, probability
    ``Phi(q / s) = sigma``) in the probabilistic modes, 0 in ``"cbc"``.
    """
    if filt.mode not in _SHIFTED_FOV_MODES:
        return 0.0
    return float(filt.noise_std * norm.ppf(filt.confidence))


def reference_fov_rows(filt: SafetyFilter, state: ImageState) -> tuple[np.ndarray, np.ndarray]:
    """FoV certificates ``G V >= g`` written from their definition (independent of
    :func:`safety.barriers.fov_rows`): for each feature the barriers
    ``h = (x_max - x - q, x - x_min - q, y_max - y - q, y - y_min - q)`` with rates
    ``(-L_x V, L_x V, -L_y V, L_y V)`` and ``dh/dt + gamma h >= 0``."""
    q = reference_fov_shift(filt)
    x_min, x_max, y_min, y_max = state.image_bounds
    G, g = [], []
    for (x, y), Z in zip(state.features, state.depths, strict=True):
        L = point_interaction_matrix(float(x), float(y), float(Z))
        for row, h in ((-L[0], x_max - x), (L[0], x - x_min), (-L[1], y_max - y), (L[1], y - y_min)):
            G.append(row)
            g.append(-filt.gamma * (h - q))
    return np.array(G), np.array(g)


def _pairwise(fn, state: ImageState) -> list:
    """``fn(single)`` for every single-obstacle state of ``state``, in obstacle order."""
    return [fn(single) for single in single_obstacle_states(state)]


def _cp():
    try:
        import cvxpy as cp
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("safety.reference needs cvxpy and clarabel: pip install .[test]") from e
    return cp


def _rebuild_cbc(cp, V, filt: SafetyFilter, state: ImageState, shift=0.0):
    cons = []
    for single in single_obstacle_states(state):
        G, g = _cbc_from_terms(barrier_terms(single, filt.radius_model, filt.obstacle_drift), filt.gamma)
        cons.append(G @ V + shift >= g)
    return cons


def _rebuild_prcbc(cp, V, filt: SafetyFilter, state: ImageState, shift=0.0):
    cons = []
    for single in single_obstacle_states(state):
        t = barrier_terms(single, filt.radius_model, filt.obstacle_drift)
        _, b, c = _prcbc_from_terms(t, filt.gamma, filt.halfwidth)
        cons += [cp.sum_squares(t.DL[i] @ V) / filt.gamma**2 + b[i] @ V + c[i] <= shift for i in range(c.shape[0])]
    return cons


def _rebuild_tight(cp, V, filt: SafetyFilter, state: ImageState, shift=0.0):
    cons = []
    for single in single_obstacle_states(state):
        cons += _rebuild_tight_one(cp, V, filt, single, shift)
    return cons


def _rebuild_tight_one(cp, V, filt: SafetyFilter, state: ImageState, shift=0.0):
    tc = tight_coefficients(state, filt.gamma, filt.tight_radius, filt.radius_model, filt.obstacle_drift)
    cons = []
    for i in range(tc.c0.shape[0]):
        p = cp.Variable(2)
        qv = cp.Variable(2)
        u = tc.P[i] @ V + tc.p[i]
        cons += [p + qv == u, cp.sum_squares(p) / tc.gamma + 2.0 * tc.r * cp.norm(qv) <= tc.q[i] @ V + tc.c0[i] + shift]
    return cons


def _rebuild_robust(cp, V, filt: SafetyFilter, state: ImageState, shift=0.0):
    cons = []
    for single in single_obstacle_states(state):
        rc = robust_coefficients(single, filt.gamma, filt.robust_radius, filt.radius_model, filt.obstacle_drift)
        for i in range(rc.c0.shape[0]):
            terms = [
                rc.alpha[i, k] * cp.norm(cp.hstack([rc.M[i, k] @ V + rc.n[i, k], np.array([rc.eps])]))
                for k in range(rc.alpha.shape[1])
            ]
            cons.append(rc.q[i] @ V + rc.c0[i] + shift >= sum(terms))
    return cons


def _constraints(cp, V, filt: SafetyFilter, state: ImageState, shift=0.0):
    """The box and every certificate of the mode (and the FoV rows), each certificate
    ``f_j(V) >= 0`` written relaxed by ``shift`` (a number or a cvxpy expression) as
    ``f_j(V) + shift >= 0``, in the units of the filter's own constraint values (the
    violation ``max_violation`` measures); the box is never relaxed."""
    key = MODES[filt.mode].cvxpy_form
    if key is None:
        raise ValueError(f"no reference for mode {filt.mode!r}")
    cons = [V <= filt.v_max, V >= -filt.v_max] + _FORMS[key].rebuild(cp, V, filt, state, shift)
    if filt.fov:
        G, g = reference_fov_rows(filt, state)
        cons.append(G @ V + shift >= g)
    return cons


def solve_rebuild(filt: SafetyFilter, state: ImageState, v_ref, solver_opts: dict | None = None,
                  shift: float = 0.0, W=None):
    """Build and solve ``min ||V - v_ref||^2`` from scratch with clarabel; ``shift > 0``
    relaxes every certificate by it (:func:`_constraints`: the closest twist at a violation
    level, what the infeasible path's second phase returns at its level). ``W`` (a
    symmetric positive definite ``(6, 6)``) replaces the objective by ``(V - v_ref)^T W (V -
    v_ref)`` (the filter's ``metric="image"``; the caller computes ``W``, this module does
    not).

    Returns ``(V, status)``; ``V`` is None when clarabel reports no solution.
    """
    cp = _cp()
    V = cp.Variable(6)
    d = V - np.asarray(v_ref, float)
    if W is None:
        objective = cp.sum_squares(d)
    else:  # ||C d||^2 with W = C^T C (scaled to unit mean eigenvalue: the same minimiser,
        # and clarabel's tolerances then mean what they do for the identity)
        W = np.asarray(W, float)
        objective = cp.sum_squares(np.linalg.cholesky(W * (6.0 / np.trace(W))).T @ d)
    prob = cp.Problem(cp.Minimize(objective), _constraints(cp, V, filt, state, float(shift)))
    opts = CLARABEL_TIGHT if solver_opts is None else solver_opts
    try:
        prob.solve(solver=cp.CLARABEL, **opts)
    except cp.error.SolverError:
        return None, "solver_error"
    if V.value is None:
        return None, prob.status
    return np.array(V.value), prob.status


def least_violation(filt: SafetyFilter, state: ImageState, solver_opts: dict | None = None) -> tuple[float, str]:
    """The least achievable violation ``t* = min_{|V| <= v_max} max_j (-f_j(V))^+`` with
    clarabel (``min t`` s.t. every certificate relaxed by ``t``, ``t >= 0``): the level the
    infeasible path's answer must reach. Returns ``(t*, status)`` (``nan`` without a solution)."""
    cp = _cp()
    V = cp.Variable(6)
    t = cp.Variable(nonneg=True)
    prob = cp.Problem(cp.Minimize(t), _constraints(cp, V, filt, state, t))
    try:
        prob.solve(solver=cp.CLARABEL, **(CLARABEL_TIGHT if solver_opts is None else solver_opts))
    except cp.error.SolverError:
        return float("nan"), "solver_error"
    return (float("nan") if t.value is None else float(t.value)), prob.status


class DPPProjector:
    """A parametrised (DPP) cvxpy problem for one filter, feature and obstacle count, built once.

    Every solved mode of :data:`safety.filter.FILTER_MODES` (``cbc``, ``prcbc``,
    ``prcbc_tight``, ``prcbc_robust``), with or without the field-of-view rows, either
    radius model and with or without obstacle drift. The problem's structure depends only
    on the mode, ``fov``, ``num_features`` and ``num_obstacles`` (one constraint per
    (obstacle, feature) pair, obstacle-major); the certificate data and ``v_ref`` are
    :class:`cvxpy.Parameter` values set by :meth:`solve` (drift and the radius model only
    change those values). Written, like :func:`_constraints`, from the definitions in
    :mod:`safety.barriers`:

    * ``cbc`` / FoV: ``G V >= g`` with ``G``, ``g`` parameters;
    * ``prcbc``: ``||P_i V||^2 + b_i V + c_i <= 0`` with ``P_i = DL_i / gamma``;
    * ``prcbc_tight``: ``p + q = P_i V + p_i``,
      ``||p||^2 / gamma + 2 r ||q|| <= q_i V + c0_i`` (``gamma``, ``r`` filter constants);
    * ``prcbc_robust``: epigraph variables ``s_ik >= ||(M_ik V + n_ik, eps)||`` and
      ``q_i V + c0_i >= sum_k alpha_ik s_ik`` with ``alpha >= 0`` a parameter (all
      ``M_ik`` stacked in one parameter, the norms one vectorised cone constraint).
      ``alpha_ik * norm(M_ik V + ...)`` with both ``alpha`` and ``M`` parameters is not DPP;
      the epigraph form is (a parameter times a variable) and is equivalent because
      ``alpha >= 0``. The other DPP form, the scaled norm
      ``||(alpha M V + alpha n, alpha eps)||`` with the products as parameters, gave
      clarabel ``NumericalError`` on 12 of 60 states of :func:`safety.testing.random_state`
      under :data:`CLARABEL_TIGHT` (its cone rows are scaled by ``alpha``, 1e-5 to 1e-2),
      the epigraph form on none; it is also how cvxpy canonicalises
      :func:`solve_rebuild`'s constant ``alpha`` times a norm.
    """

    def __init__(self, filt: SafetyFilter, num_features: int, solver_opts: dict | None = None,
                 num_obstacles: int = 1):
        cp = _cp()
        mode = filt.mode
        if mode not in _DPP_MODES:
            raise ValueError(f"DPPProjector supports modes {_DPP_MODES}, got {mode!r}")
        m = int(num_features)
        if m < 1:
            raise ValueError(f"num_features must be >= 1, got {num_features!r}")
        n_obs = int(num_obstacles)
        if n_obs < 1:
            raise ValueError(f"num_obstacles must be >= 1, got {num_obstacles!r}")
        self.cp = cp
        self.filt = filt
        self.num_features = m
        self.num_obstacles = n_obs
        self.num_pairs = n_obs * m
        self._form = _FORMS[MODES[mode].cvxpy_form]
        V = self.V = cp.Variable(6)
        self.v_ref = cp.Parameter(6)
        cons = [V <= filt.v_max, V >= -filt.v_max] + self._form.dpp_build(self, cp, V, filt, self.num_pairs)
        if filt.fov:
            self.G_fov = cp.Parameter((4 * m, 6))
            self.g_fov = cp.Parameter(4 * m)
            cons.append(self.G_fov @ V >= self.g_fov)
        self.prob = cp.Problem(cp.Minimize(cp.sum_squares(V - self.v_ref)), cons)
        self.opts = CLARABEL_TIGHT if solver_opts is None else solver_opts

    def set_parameters(self, state: ImageState, v_ref) -> None:
        """Write the certificate data of ``state`` and ``v_ref`` into the parameters."""
        f = self.filt
        m = self.num_features
        if state.num_features != m or state.num_obstacles != self.num_obstacles:
            raise ValueError(
                f"this DPPProjector was built for {m} features and {self.num_obstacles} obstacles, the state has "
                f"{state.num_features} and {state.num_obstacles}"
            )
        self.v_ref.value = np.asarray(v_ref, float).reshape(6)
        self._form.dpp_set(self, f, state)
        if f.fov:
            Gf, gf = reference_fov_rows(f, state)
            self.G_fov.value = Gf
            self.g_fov.value = gf

    def solve(self, state: ImageState, v_ref):
        """Solve at ``state``; returns ``(V, status)`` like :func:`solve_rebuild`."""
        cp = self.cp
        self.set_parameters(state, v_ref)
        try:
            self.prob.solve(solver=cp.CLARABEL, **self.opts)
        except cp.error.SolverError:
            return None, "solver_error"
        if self.V.value is None:
            return None, self.prob.status
        return np.array(self.V.value), self.prob.status


# ----------------------------------------------------------------------------- DPP forms
# Each builds the mode's parametrised constraints on ``proj`` (a DPPProjector), one per
# (obstacle, feature) pair (``m`` below is the number of pairs), and writes their values
# from the single-obstacle states, obstacle by obstacle; see the DPPProjector docstring.


def _dpp_build_cbc(proj, cp, V, filt, m):
    proj.G = cp.Parameter((m, 6))
    proj.g = cp.Parameter(m)
    return [proj.G @ V >= proj.g]


def _dpp_set_cbc(proj, f, state):
    rows = _pairwise(lambda st: _cbc_from_terms(barrier_terms(st, f.radius_model, f.obstacle_drift), f.gamma), state)
    proj.G.value = np.concatenate([r[0] for r in rows])
    proj.g.value = np.concatenate([r[1] for r in rows])


def _dpp_build_prcbc(proj, cp, V, filt, m):
    proj.P = [cp.Parameter((2, 6)) for _ in range(m)]
    proj.b = cp.Parameter((m, 6))
    proj.c = cp.Parameter(m)
    return [cp.sum_squares(proj.P[i] @ V) + proj.b[i] @ V + proj.c[i] <= 0 for i in range(m)]


def _dpp_set_prcbc(proj, f, state):
    terms = _pairwise(lambda st: barrier_terms(st, f.radius_model, f.obstacle_drift), state)
    coeffs = [_prcbc_from_terms(t, f.gamma, f.halfwidth) for t in terms]
    DL = np.concatenate([t.DL for t in terms])
    for i in range(proj.num_pairs):
        proj.P[i].value = DL[i] / f.gamma
    proj.b.value = np.concatenate([c[1] for c in coeffs])
    proj.c.value = np.concatenate([c[2] for c in coeffs])


def _dpp_build_tight(proj, cp, V, filt, m):
    gamma, r = filt.gamma, filt.tight_radius
    proj.P = [cp.Parameter((2, 6)) for _ in range(m)]
    proj.p = cp.Parameter((m, 2))
    proj.q = cp.Parameter((m, 6))
    proj.c0 = cp.Parameter(m)
    cons = []
    for i in range(m):
        pv = cp.Variable(2)
        qv = cp.Variable(2)
        cons += [
            pv + qv == proj.P[i] @ V + proj.p[i],
            cp.sum_squares(pv) / gamma + 2.0 * r * cp.norm(qv) <= proj.q[i] @ V + proj.c0[i],
        ]
    return cons


def _dpp_set_tight(proj, f, state):
    tcs = _pairwise(lambda st: tight_coefficients(st, f.gamma, f.tight_radius, f.radius_model, f.obstacle_drift),
                    state)
    P = np.concatenate([tc.P for tc in tcs])
    for i in range(proj.num_pairs):
        proj.P[i].value = P[i]
    proj.p.value = np.concatenate([tc.p for tc in tcs])
    proj.q.value = np.concatenate([tc.q for tc in tcs])
    proj.c0.value = np.concatenate([tc.c0 for tc in tcs])


def _dpp_build_robust(proj, cp, V, filt, m):
    # One stacked parameter for all m K norm arguments (rows (i, k, 0..3) of M V + n) and
    # one vectorised cone constraint: with one small Parameter per (i, k) cvxpy's first DPP
    # solve took 9 s for 32 pairs, 40 s for 48 and over 7 minutes for 80.
    K = _ROBUST_TERMS
    proj.M = cp.Parameter((m * K * 4, 6))
    proj.n = cp.Parameter(m * K * 4)
    proj.alpha = cp.Parameter((m, K), nonneg=True)
    proj.q = cp.Parameter((m, 6))
    proj.c0 = cp.Parameter(m)
    s = cp.Variable((m, K))
    z = cp.reshape(proj.M @ V + proj.n, (m * K, 4), order="C")  # row i K + k is the (i, k) argument
    eps = np.full((m * K, 1), ROBUST_NORM_EPS)
    return [
        cp.norm(cp.hstack([z, eps]), 2, axis=1) <= cp.reshape(s, (m * K,), order="C"),
        proj.q @ V + proj.c0 >= cp.sum(cp.multiply(proj.alpha, s), axis=1),
    ]


def _dpp_set_robust(proj, f, state):
    rcs = _pairwise(lambda st: robust_coefficients(st, f.gamma, f.robust_radius, f.radius_model, f.obstacle_drift),
                    state)
    for rc in rcs:
        if rc.alpha.shape[1] != _ROBUST_TERMS:
            raise ValueError(f"expected {_ROBUST_TERMS} robust terms per feature, got {rc.alpha.shape[1]}")
        if rc.eps != ROBUST_NORM_EPS:
            raise ValueError(f"robust eps {rc.eps!r} differs from the {ROBUST_NORM_EPS!r} built in")
    proj.M.value = np.concatenate([rc.M for rc in rcs]).reshape(-1, 6)  # (P, K, 4, 6) -> rows (i, k, l)
    proj.n.value = np.concatenate([rc.n for rc in rcs]).reshape(-1)
    proj.alpha.value = np.concatenate([rc.alpha for rc in rcs])  # cvxpy rejects a negative value (nonneg=True)
    proj.q.value = np.concatenate([rc.q for rc in rcs])
    proj.c0.value = np.concatenate([rc.c0 for rc in rcs])


class _Form(NamedTuple):
    """A mode's cvxpy formulation: the rebuilt constraints, the DPP build and its update."""

    rebuild: Callable
    dpp_build: Callable
    dpp_set: Callable


#: cvxpy formulations by the ``cvxpy_form`` key of :data:`safety.filter.MODES`.
_FORMS = {
    "cbc": _Form(_rebuild_cbc, _dpp_build_cbc, _dpp_set_cbc),
    "prcbc": _Form(_rebuild_prcbc, _dpp_build_prcbc, _dpp_set_prcbc),
    "prcbc_tight": _Form(_rebuild_tight, _dpp_build_tight, _dpp_set_tight),
    "prcbc_robust": _Form(_rebuild_robust, _dpp_build_robust, _dpp_set_robust),
}


# ----------------------------------------------------------------------------- joint space


def reference_closest(a, b, c) -> tuple[float, np.ndarray]:
    """Closest point of the segment ``[a, b]`` to ``c`` by bounded scalar minimisation of
    ``||a + t (b - a) - c||^2`` over ``t in [0, 1]`` (scipy; independent of the closed form
    in :mod:`ibvs_geometry.capsule`): ``(t, p)``."""
    from scipy.optimize import minimize_scalar

    a, b, c = (np.asarray(x, float) for x in (a, b, c))
    u = b - a
    if not u @ u > 0.0:
        return 0.0, a.copy()
    res = minimize_scalar(lambda t: float(np.sum((a + t * u - c) ** 2)), bounds=(0.0, 1.0), method="bounded",
                          options={"xatol": 1e-13})
    t = float(res.x)
    # the bounded method stops inside (0, 1); snap to an end that is at least as close
    for end in (0.0, 1.0):
        if np.sum((a + end * u - c) ** 2) <= np.sum((a + t * u - c) ** 2):
            t = end
    return t, a + t * u


def reference_arm_rows(filt: SafetyFilter, arm) -> tuple[np.ndarray, np.ndarray]:
    """Every arm barrier ``G qd >= g`` of the joint-space problem, from the definitions
    (docs/SHIELD.md, "Joint space"), with no row dropped: per joint ``qd_i >= -gamma_q (q_i
    - q_min_i - margin)`` and ``-qd_i >= -gamma_q (q_max_i - margin - q_i)``; the singularity
    row ``grad sigma_min . qd >= -gamma_s (sigma_min - floor)``; per capsule ``l`` and
    present sphere ``k``, with the closest point ``p = a + t (b - a)`` found by
    :func:`reference_closest`, ``n = (c - p)/||c - p||``, ``h = ||c - p|| - r_l - R_k -
    margin``: ``-n^T ((1 - t) Ja + t Jb) qd >= -gamma_c h - n . c_dot``."""
    G, g = [], []
    for i in range(6):
        e = np.zeros(6)
        e[i] = 1.0
        G += [e, -e]
        g += [-filt.joint_gamma * (arm.q[i] - arm.q_min[i] - filt.joint_margin),
              -filt.joint_gamma * (arm.q_max[i] - filt.joint_margin - arm.q[i])]
    if filt.sigma_floor is not None:
        G.append(np.asarray(arm.sigma_min_grad, float))
        g.append(-filt.singularity_gamma * (arm.sigma_min - filt.sigma_floor))
    for li in range(arm.capsule_a.shape[0]):
        for k in range(arm.sphere_center.shape[0]):
            if not arm.sphere_present[k]:
                continue
            c = arm.sphere_center[k]
            t, p = reference_closest(arm.capsule_a[li], arm.capsule_b[li], c)
            d = float(np.linalg.norm(c - p))
            n = (c - p) / d
            Jp = (1.0 - t) * arm.capsule_Ja[li] + t * arm.capsule_Jb[li]
            h = d - arm.capsule_radius[li] - arm.sphere_radius[k] - filt.collision_margin
            G.append(-(n @ Jp))
            g.append(-filt.collision_gamma * h - n @ arm.sphere_velocity[k])
    return np.array(G), np.array(g)


def solve_joint_rebuild(filt: SafetyFilter, state: ImageState | None, arm, v_ref, fov_features=None,
                        solver_opts: dict | None = None, W=None):
    """The joint-space problem solved directly in ``qd`` with clarabel (no change of variables):
    ``min ||J qd - v_ref||^2 + mu ||qd||^2`` s.t. the mode's image certificates written on the
    expression ``V = J qd`` (the same per-mode forms as :func:`solve_rebuild`), the FoV rows
    of :func:`reference_fov_rows`, :func:`reference_arm_rows` and ``|qd| <= qd_max``. Mode
    ``"none"``: the rate box only. ``W`` (symmetric positive definite, computed by the
    caller) makes the objective ``||C (J qd - v_ref)||^2 + mu ||qd||^2`` with ``C^T C = W /
    s``, ``s = tr(W) / 6`` (the filter's ``metric="image"``). Returns ``(qd, status)``
    (``qd`` None without a solution).
    """
    cp = _cp()
    qd = cp.Variable(6)
    J = np.asarray(arm.J_cam, float)
    V = J @ qd
    cons = [qd <= arm.qd_max, qd >= -arm.qd_max]
    key = MODES[filt.mode].cvxpy_form
    if key is not None:
        if state is not None:
            cons += _FORMS[key].rebuild(cp, V, filt, state)
            if filt.fov:
                G, g = reference_fov_rows(filt, state)
                cons.append(G @ V >= g)
        elif filt.fov and fov_features is not None:
            features, depths, bounds = fov_features
            fake = ImageState(features=np.asarray(features, float), depths=np.asarray(depths, float),
                              obstacle_center=np.zeros(2), obstacle_depth=1.0, obstacle_radius=0.01,
                              image_bounds=tuple(bounds))
            G, g = reference_fov_rows(filt, fake)
            cons.append(G @ V >= g)
        Ga, ga = reference_arm_rows(filt, arm)
        cons.append(Ga @ qd >= ga)
    v_ref = np.asarray(v_ref, float)
    Cw = np.eye(6) if W is None else np.linalg.cholesky(np.asarray(W, float) * (6.0 / np.trace(W))).T
    prob = cp.Problem(cp.Minimize(cp.sum_squares(Cw @ (V - v_ref)) + filt.mu * cp.sum_squares(qd)), cons)
    opts = CLARABEL_TIGHT if solver_opts is None else solver_opts
    try:
        prob.solve(solver=cp.CLARABEL, **opts)
    except cp.error.SolverError:
        return None, "solver_error"
    if qd.value is None:
        return None, prob.status
    return np.array(qd.value), prob.status
