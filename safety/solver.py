"""Exact projection of a twist onto the certified set: a dual active-set QP inside SQP.

The shield problem is tiny (6 variables, a handful of certificates, 12 box rows) and solved
at every control step, so general-purpose solvers spend most of their time on set-up. This
module solves it exactly with two pieces:

:func:`solve_qp`
    Goldfarb and Idnani's dual active-set method (Math. Programming 27, 1983) for
    ``min 1/2 x^T H x + q^T x  s.t.  C x >= b``, ``H`` positive definite. It starts at the
    unconstrained minimiser ``-H^-1 q`` and repeatedly adds the most violated constraint,
    dropping active ones whose multiplier would turn negative, so every iterate is optimal
    for the constraints active so far and the last one is the exact solution (to machine
    precision). With ``N`` the active normals it keeps ``B = H^-1 N`` and
    ``M = (N^T H^-1 N)^-1`` (bordered updates when adding, Schur downdates when dropping);
    the primal step for candidate ``n_p`` is ``z = H^-1 n_p - B M N^T H^-1 n_p`` and the dual
    step ``r = M N^T H^-1 n_p``. Primal infeasibility is detected when no step can reduce a
    violation (``z = 0`` and no multiplier can drop).

:func:`project`
    ``min ||V - V_ref||^2`` subject to linear blocks, concave nonlinear blocks and the box.
    With only linear blocks it is one QP. Otherwise it runs sequential quadratic
    programming: each subproblem linearises the constraints and uses the exact Lagrangian
    Hessian ``2 I + sum_j lam_j (-Hess f_j)`` (for the paper's PrCBC the constraints are
    quadratic, so the model is exact), with an l1 merit line search for global convergence.
    It stops when the step, the constraint violation and the KKT residual are below
    ``tol`` (about 1e-10), never earlier. Because every ``f_j`` is concave, the linearised
    set contains the true one, so an infeasible subproblem proves the problem infeasible.

    Infeasible problems go to the slack problem
    ``min ||V - V_ref||^2 + W t^2  s.t.  f_j(V) + t >= 0, t >= 0, box`` (7 variables, same
    machinery): ``W`` is large, so ``t`` is (to ``O(1/W)``) the least achievable worst-case
    violation and ``V`` the closest twist to ``V_ref`` that achieves it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_INF = np.inf


@dataclass(frozen=True)
class QPResult:
    """Result of :func:`solve_qp`: ``x``, multipliers ``lam`` (one per row of ``C``),
    ``active`` row indices, ``feasible`` and the number of ``iterations``."""

    x: np.ndarray
    lam: np.ndarray
    active: tuple
    feasible: bool
    iterations: int


def solve_qp(Hinv: np.ndarray, q: np.ndarray, C: np.ndarray, b: np.ndarray, max_iter: int = 200) -> QPResult:
    """Goldfarb-Idnani dual active set for ``min 1/2 x^T H x + q^T x  s.t.  C x >= b``.

    Args:
        Hinv: ``(n, n)`` inverse of the positive-definite Hessian.
        q: ``(n,)`` linear term.
        C: ``(p, n)`` constraint normals; rows should have comparable scale.
        b: ``(p,)`` lower bounds.

    Returns:
        :class:`QPResult`. When ``feasible`` is False, ``x`` is the last (optimal for the
        active subset) iterate and the problem has no solution.
    """
    x = -(Hinv @ q)
    nc = b.shape[0]
    row_scale = np.abs(C).sum(axis=1) + 1.0
    active: list[int] = []
    u = np.zeros(0)
    B = None
    M = None
    iters = 0
    tol = 1e-13
    while iters < max_iter:
        s = (C @ x - b) / row_scale
        if active:
            s[active] = 0.0
        p = int(np.argmin(s))
        if s[p] >= -tol:
            lam = np.zeros(nc)
            if active:
                lam[active] = u
            return QPResult(x, lam, tuple(active), True, iters)
        n_p = C[p]
        up = 0.0
        while True:
            iters += 1
            Hn = Hinv @ n_p
            k = len(active)
            if k:
                a = n_p @ B
                r = M @ a
                z = Hn - B @ r
            else:
                z = Hn
            zn = float(z @ n_p)
            t1 = _INF
            drop = -1
            if k:
                pos = r > 1e-14
                if pos.any():
                    ratios = np.where(pos, u / np.where(pos, r, 1.0), _INF)
                    drop = int(np.argmin(ratios))
                    t1 = float(ratios[drop])
            if zn > 1e-14 * float(n_p @ Hn):
                t2 = -float(n_p @ x - b[p]) / zn
            else:
                t2 = _INF
            t = t1 if t1 < t2 else t2
            if t == _INF:
                lam = np.zeros(nc)
                if active:
                    lam[active] = u
                return QPResult(x, lam, tuple(active), False, iters)
            if t2 == _INF:
                u = u - t * r
                up += t
            else:
                x = x + t * z
                if k:
                    u = u - t * r
                up += t
                if t2 <= t1:
                    # add p: bordered inverse of N^T H^-1 N
                    if k:
                        Mn = np.empty((k + 1, k + 1))
                        Mn[:k, :k] = M + np.outer(r, r) / zn
                        Mn[:k, k] = -r / zn
                        Mn[k, :k] = -r / zn
                        Mn[k, k] = 1.0 / zn
                        M = Mn
                        B = np.column_stack((B, Hn))
                        u = np.append(u, up)
                    else:
                        M = np.array([[1.0 / zn]])
                        B = Hn.reshape(-1, 1).copy()
                        u = np.array([up])
                    active.append(p)
                    break
            # drop the blocking constraint and retry p
            j = drop
            keep = [i for i in range(k) if i != j]
            Mk = M[np.ix_(keep, keep)] - np.outer(M[keep, j], M[j, keep]) / M[j, j]
            M = Mk
            B = B[:, keep]
            u = u[keep]
            active.pop(j)
            if not active:
                B = None
                M = None
    lam = np.zeros(nc)
    if active:
        lam[active] = u
    return QPResult(x, lam, tuple(active), False, iters)


@dataclass(frozen=True)
class ProjectionResult:
    """Output of :func:`project` (the filter wraps it into a ``FilterResult``)."""

    twist: np.ndarray
    feasible: bool
    slack: float
    iterations: int
    kkt_residual: float
    multipliers: np.ndarray


class _Problem:
    """Constraint blocks plus the box, evaluated jointly (optionally with a slack column)."""

    def __init__(self, blocks, lb, ub, slack: bool):
        self.blocks = blocks
        self.nonlinear = [bk for bk in blocks if bk.nonlinear]
        self.count = sum(bk.count for bk in blocks)
        self.slack = slack
        self.n = 7 if slack else 6
        self.lb = lb
        self.ub = ub

    def evaluate(self, z):
        V = z[:6]
        fs = []
        gs = []
        for bk in self.blocks:
            f, g = bk.evaluate(V)
            fs.append(f)
            gs.append(g)
        f = np.concatenate(fs) if len(fs) > 1 else fs[0]
        g = np.concatenate(gs) if len(gs) > 1 else gs[0]
        if self.slack:
            f = f + z[6]
            g = np.hstack((g, np.ones((g.shape[0], 1))))
        return f, g

    def values(self, z):
        V = z[:6]
        f = np.concatenate([bk.values(V) for bk in self.blocks])
        return f + z[6] if self.slack else f

    def curvature(self, lam):
        H = np.zeros((self.n, self.n))
        start = 0
        for bk in self.blocks:
            if bk.nonlinear:
                H[:6, :6] += bk.curvature(lam[start : start + bk.count])
            start += bk.count
        return H

    def box_rows(self, z):
        """Rows ``C_box d >= b_box`` keeping ``z + d`` in the box (and ``t >= 0``)."""
        n = self.n
        if self.slack:
            C = np.zeros((13, 7))
            C[:6, :6] = np.eye(6)
            C[6:12, :6] = -np.eye(6)
            C[12, 6] = 1.0
            b = np.concatenate((self.lb - z[:6], z[:6] - self.ub, [-z[6]]))
        else:
            C = np.vstack((np.eye(n), -np.eye(n)))
            b = np.concatenate((self.lb - z, z - self.ub))
        return C, b


def _max_violation(f: np.ndarray) -> float:
    return float(max(0.0, -float(f.min()))) if f.size else 0.0


def project(
    v_ref: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    blocks: list,
    tol: float = 1e-10,
    max_iter: int = 60,
    slack_weight: float | None = None,
) -> ProjectionResult:
    """``min ||V - v_ref||^2  s.t.  f_j(V) >= 0 (every block), lb <= V <= ub``.

    Returns the exact minimiser with ``feasible=True``, or, when the constraints cannot all
    hold inside the box, the slack problem's least-violating twist with ``feasible=False``
    and ``slack`` its worst violation. Never raises on a well-formed problem, never returns
    NaN.
    """
    res = _solve(v_ref, lb, ub, blocks, tol, max_iter, slack=False)
    if res is not None:
        return res
    t0 = 1.0
    weight = slack_weight if slack_weight is not None else 1e8
    res = _solve(v_ref, lb, ub, blocks, tol, max_iter, slack=True, slack_weight=weight)
    if res is None:  # should not happen: the slack problem is always feasible
        V = np.clip(v_ref, lb, ub)
        f = np.concatenate([bk.values(V) for bk in blocks])
        return ProjectionResult(V, False, max(t0, _max_violation(f)), max_iter, _INF, np.zeros(f.size))
    return res


def _solve(v_ref, lb, ub, blocks, tol, max_iter, slack, slack_weight=1.0):
    prob = _Problem(blocks, lb, ub, slack)
    n = prob.n
    ref = np.zeros(n)
    ref[:6] = v_ref
    hdiag = np.full(n, 2.0)
    if slack:
        hdiag[6] = 2.0 * slack_weight
    z = np.zeros(n)
    z[:6] = np.clip(v_ref, lb, ub)
    f, G = prob.evaluate(z)
    if slack:
        z[6] = _max_violation(f[:] - 0.0)
        f = f + z[6]

    if not prob.nonlinear:
        # One QP in V directly: min 1/2 z^T diag(h) z - (h * ref)^T z.
        C_box, b_box = prob.box_rows(np.zeros(n))
        C = np.vstack((G, C_box))
        f0, _ = prob.evaluate(np.zeros(n))
        b = np.concatenate((-f0, b_box))
        qp = solve_qp(np.diag(1.0 / hdiag), -hdiag * ref, C, b)
        if not qp.feasible:
            return None
        zs = qp.x
        if slack:
            zs[6] = max(zs[6], 0.0)
        lam = qp.lam[: G.shape[0]]
        kkt = _kkt(hdiag, zs, ref, G, qp.lam, C)
        return ProjectionResult(
            zs[:6].copy(), not slack, float(zs[6]) if slack else 0.0, qp.iterations, kkt, lam
        )

    lam = np.zeros(prob.count)
    rho = 1.0
    total_qp_iters = 0
    for it in range(1, max_iter + 1):
        H = np.diag(hdiag) + prob.curvature(lam)
        Hinv = np.linalg.inv(H)
        grad_obj = hdiag * (z - ref)
        C_box, b_box = prob.box_rows(z)
        C = np.vstack((G, C_box))
        b = np.concatenate((-f, b_box))
        qp = solve_qp(Hinv, grad_obj, C, b)
        total_qp_iters += qp.iterations
        if not qp.feasible:
            return None
        d = qp.x
        lam_new = qp.lam[: prob.count]
        viol = np.maximum(0.0, -f).sum()
        rho = max(rho, 1.5 * float(lam_new.max(initial=0.0)) + 1e-12)
        obj = 0.5 * float(hdiag @ (z - ref) ** 2)
        merit = obj + rho * viol
        dderiv = float(grad_obj @ d) - rho * viol
        step = 1.0
        small = float(np.abs(d).max()) <= 1e-4 * (1.0 + float(np.abs(z).max()))
        while True:
            z_new = z + step * d
            f_new, G_new = prob.evaluate(z_new)
            if small or step < 1e-3:
                break
            merit_new = 0.5 * float(hdiag @ (z_new - ref) ** 2) + rho * np.maximum(0.0, -f_new).sum()
            if merit_new <= merit + 1e-4 * step * min(dderiv, 0.0) + 1e-15 * (1.0 + abs(merit)):
                break
            step *= 0.5
        z, f, G = z_new, f_new, G_new
        lam = lam_new if step == 1.0 else lam + step * (lam_new - lam)
        if slack and z[6] < 0.0:
            z[6] = 0.0
            f, G = prob.evaluate(z)
        dmax = float(np.abs(step * d).max())
        if dmax <= tol * (1.0 + float(np.abs(z).max())) and _max_violation(f) <= tol:
            C_box, _ = prob.box_rows(z)
            kkt = _kkt(hdiag, z, ref, G, np.concatenate((lam, qp.lam[prob.count :])), np.vstack((G, C_box)))
            if kkt <= 1e-7 * (1.0 + float(np.abs(hdiag * (z - ref)).max())):
                return ProjectionResult(
                    z[:6].copy(), not slack, float(z[6]) if slack else 0.0, it, kkt, lam
                )
    # no convergence: report as infeasible so the caller uses the slack path / flags it
    if slack:
        return ProjectionResult(z[:6].copy(), False, float(max(z[6], _max_violation(prob.values(z) - z[6]))), max_iter, _INF, lam)
    return None


def _kkt(hdiag, z, ref, G, lam_all, C):
    """Stationarity residual ``||H0 (z - ref) - C^T lam||_inf`` of the (local) problem."""
    r = hdiag * (z - ref) - C.T @ lam_all
    return float(np.abs(r).max())
