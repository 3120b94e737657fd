"""Independent cvxpy formulations of the shield problem, for tests and benchmarks only.

cvxpy and clarabel are test dependencies (``pip install .[test]``); they are imported
lazily and nothing in the shield's control path uses this module. Every mode is written
directly from its definition in :mod:`safety.barriers` as a disciplined convex program:

* ``cbc`` / FoV: linear rows;
* ``prcbc``: ``||DL V||^2 / gamma^2 + b V + c <= 0`` (``A = DL^T DL / gamma^2``);
* ``prcbc_tight``: ``g0(V) >= min_{p + q = u(V)} ||p||^2 / gamma + 2 r ||q||`` (the
  inf-convolution form of the negative Huber function);
* ``prcbc_robust``: ``q V + c0 >= sum_k alpha_k ||(M_k V + n_k, eps)||``.

Two builds are offered: :func:`solve_rebuild` constructs a fresh problem each call (what
typical research code does) and :class:`DPPProjector` builds a parametrised problem once
and only updates parameter values (cvxpy's DPP fast path).
"""

from __future__ import annotations

import numpy as np

from safety.filter import SafetyFilter
from safety.barriers import (  # noqa: I001
    ImageState,
    _cbc_from_terms,
    _prcbc_from_terms,
    barrier_terms,
    fov_rows,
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


def _cp():
    try:
        import cvxpy as cp
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("safety.reference needs cvxpy and clarabel: pip install .[test]") from e
    return cp


def _constraints(cp, V, filt: SafetyFilter, state: ImageState):
    mode = filt.mode
    cons = [V <= filt.v_max, V >= -filt.v_max]
    t = barrier_terms(state, filt.radius_model, filt.obstacle_drift)
    if mode == "cbc":
        G, g = _cbc_from_terms(t, filt.gamma)
        cons.append(G @ V >= g)
    elif mode == "prcbc":
        _, b, c = _prcbc_from_terms(t, filt.gamma, filt.halfwidth)
        for i in range(c.shape[0]):
            cons.append(cp.sum_squares(t.DL[i] @ V) / filt.gamma**2 + b[i] @ V + c[i] <= 0)
    elif mode == "prcbc_tight":
        tc = tight_coefficients(state, filt.gamma, filt.tight_radius, filt.radius_model, filt.obstacle_drift)
        for i in range(tc.c0.shape[0]):
            p = cp.Variable(2)
            qv = cp.Variable(2)
            u = tc.P[i] @ V + tc.p[i]
            cons += [p + qv == u, cp.sum_squares(p) / tc.gamma + 2.0 * tc.r * cp.norm(qv) <= tc.q[i] @ V + tc.c0[i]]
    elif mode == "prcbc_robust":
        rc = robust_coefficients(state, filt.gamma, filt.robust_radius, filt.radius_model, filt.obstacle_drift)
        for i in range(rc.c0.shape[0]):
            terms = [
                rc.alpha[i, k] * cp.norm(cp.hstack([rc.M[i, k] @ V + rc.n[i, k], np.array([rc.eps])]))
                for k in range(rc.alpha.shape[1])
            ]
            cons.append(rc.q[i] @ V + rc.c0[i] >= sum(terms))
    else:
        raise ValueError(f"no reference for mode {mode!r}")
    if filt.fov:
        G, g = fov_rows(state, filt.gamma, filt.fov_shift)
        cons.append(G @ V >= g)
    return cons


def solve_rebuild(filt: SafetyFilter, state: ImageState, v_ref, solver_opts: dict | None = None):
    """Build and solve ``min ||V - v_ref||^2`` from scratch with clarabel.

    Returns ``(V, status)``; ``V`` is None when clarabel reports no solution.
    """
    cp = _cp()
    V = cp.Variable(6)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(V - np.asarray(v_ref, float))), _constraints(cp, V, filt, state))
    opts = CLARABEL_TIGHT if solver_opts is None else solver_opts
    try:
        prob.solve(solver=cp.CLARABEL, **opts)
    except cp.error.SolverError:
        return None, "solver_error"
    if V.value is None:
        return None, prob.status
    return np.array(V.value), prob.status


class DPPProjector:
    """A parametrised (DPP) cvxpy problem for one mode and feature count, built once.

    Supported modes: ``cbc`` and ``prcbc`` (the paper's two), with ``fov=False`` and no
    drift; parameters are the certificate data and ``v_ref``.
    """

    def __init__(self, filt: SafetyFilter, num_features: int, solver_opts: dict | None = None):
        cp = _cp()
        if filt.mode not in ("cbc", "prcbc") or filt.fov or filt.obstacle_drift:
            raise ValueError("DPPProjector supports mode 'cbc' or 'prcbc' without fov or drift")
        self.cp = cp
        self.filt = filt
        m = num_features
        self.V = cp.Variable(6)
        self.v_ref = cp.Parameter(6)
        cons = [self.V <= filt.v_max, self.V >= -filt.v_max]
        if filt.mode == "cbc":
            self.G = cp.Parameter((m, 6))
            self.g = cp.Parameter(m)
            cons.append(self.G @ self.V >= self.g)
        else:
            self.DLs = [cp.Parameter((2, 6)) for _ in range(m)]
            self.b = cp.Parameter((m, 6))
            self.c = cp.Parameter(m)
            for i in range(m):
                cons.append(cp.sum_squares(self.DLs[i] @ self.V) + self.b[i] @ self.V + self.c[i] <= 0)
        self.prob = cp.Problem(cp.Minimize(cp.sum_squares(self.V - self.v_ref)), cons)
        self.opts = CLARABEL_TIGHT if solver_opts is None else solver_opts

    def solve(self, state: ImageState, v_ref):
        cp = self.cp
        f = self.filt
        t = barrier_terms(state, f.radius_model, False)
        self.v_ref.value = np.asarray(v_ref, float)
        if f.mode == "cbc":
            G, g = _cbc_from_terms(t, f.gamma)
            self.G.value = G
            self.g.value = g
        else:
            _, b, c = _prcbc_from_terms(t, f.gamma, f.halfwidth)
            for i, P in enumerate(self.DLs):
                P.value = t.DL[i] / f.gamma
            self.b.value = b
            self.c.value = c
        try:
            self.prob.solve(solver=cp.CLARABEL, **self.opts)
        except cp.error.SolverError:
            return None, "solver_error"
        if self.V.value is None:
            return None, self.prob.status
        return np.array(self.V.value), self.prob.status
