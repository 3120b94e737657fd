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
from scipy.linalg.lapack import dposv, dpotrf, dpotrs, dsyev

_INF = np.inf


def _dsyev(a):
    w, v, info = dsyev(a)
    return w, v, info


@dataclass(frozen=True)
class QPResult:
    """Result of :func:`solve_qp`: ``x``, multipliers ``lam`` (one per row of ``C``),
    ``active`` row indices, ``feasible`` and the number of ``iterations``."""

    x: np.ndarray
    lam: np.ndarray
    active: tuple
    feasible: bool
    iterations: int


def solve_qp(
    Hinv: np.ndarray, q: np.ndarray, C: np.ndarray, b: np.ndarray, guess: tuple = (), max_iter: int = 100
) -> QPResult:
    """Goldfarb-Idnani dual active set for ``min 1/2 x^T H x + q^T x  s.t.  C x >= b``.

    Args:
        Hinv: ``(n, n)`` inverse of the positive-definite Hessian.
        q: ``(n,)`` linear term.
        C: ``(p, n)`` constraint normals; rows should have comparable scale.
        b: ``(p,)`` lower bounds.
        guess: a predicted active set (e.g. the previous SQP iteration's). The
            equality-constrained QP on it is solved first, ``x = x0 + H^-1 N lam`` with
            ``(N^T H^-1 N) lam = b_A - N^T x0``; if ``lam >= 0`` and every other row holds,
            that is the solution (KKT conditions), otherwise the dual method runs from
            scratch.

    Returns:
        :class:`QPResult`. When ``feasible`` is False, ``x`` is the last (optimal for the
        active subset) iterate and the problem has no solution.
    """
    x = -(Hinv @ q)
    nc, n = C.shape
    # scale-aware stopping test: violation relative to the row and the iterate
    thr = -1e-13 * (1.0 + np.abs(b))
    active: list[int] = []
    u: list[float] = []
    # B = H^-1 N (first k columns) and M = (N^T H^-1 N)^-1 (leading k x k block)
    B = np.empty((n, n))
    M = np.empty((n, n))
    k = 0
    if guess:
        A = list(guess)[:n]
        while A:
            N = C[A]
            Bg = Hinv @ N.T
            NB = N @ Bg
            _, lam_g, info = dposv(NB, b[A] - N @ x)
            if info != 0:
                break
            jmin = int(lam_g.argmin())
            if lam_g[jmin] < 0.0:
                del A[jmin]  # drop the most negative multiplier and re-solve
                continue
            xg = x + Bg @ lam_g
            s = C @ xg - b
            s[A] = 0.0
            if (s >= thr).all():
                lam = np.zeros(nc)
                lam[A] = lam_g
                return QPResult(xg, lam, tuple(A), True, 1)
            # xg is optimal on A with lam_g >= 0: a dual-feasible start for the dual method
            _, Minv, info = dposv(NB, _EYE_K[len(A)])
            if info != 0:
                break
            k = len(A)
            active = A
            u = lam_g.tolist()
            B[:, :k] = Bg
            M[:k, :k] = Minv
            x = xg
            break
    iters = 0
    big = _INF
    thr_l = thr.tolist()
    while iters < max_iter:
        s = C @ x - b
        if k:
            s[active] = big
        p = int(s.argmin())
        if s[p] >= thr_l[p]:
            break
        n_p = C[p]
        bp = float(b[p])
        up = 0.0
        while True:
            iters += 1
            Hn = Hinv @ n_p
            if k:
                Bk = B[:, :k]
                r = M[:k, :k] @ (n_p @ Bk)
                z = Hn - Bk @ r
                r_l = r.tolist()
            else:
                z = Hn
            zn = float(z @ n_p)
            t1 = big
            drop = -1
            if k:
                for j in range(k):
                    rj = r_l[j]
                    if rj > 1e-14:
                        tj = u[j] / rj
                        if tj < t1:
                            t1 = tj
                            drop = j
            if k < n and zn > 1e-10 * float(n_p @ Hn):
                t2 = (bp - float(n_p @ x)) / zn
            else:
                t2 = big
            t = t1 if t1 < t2 else t2
            if t == big:
                return QPResult(x, _full_lam(nc, active, u), tuple(active), False, iters)
            if k:
                u = [uj - t * rj for uj, rj in zip(u, r_l)]
            up += t
            if t2 != big:
                x = x + t * z
                if t2 <= t1:
                    # add p: bordered inverse of N^T H^-1 N
                    if k:
                        rz = r / zn
                        Mk = M[:k, :k]
                        Mk += r[:, None] * rz
                        M[:k, k] = -rz
                        M[k, :k] = -rz
                    M[k, k] = 1.0 / zn
                    B[:, k] = Hn
                    k += 1
                    u.append(up)
                    active.append(p)
                    break
            # drop the blocking constraint and retry p
            j = drop
            del u[j]
            del active[j]
            k -= 1
            if k:
                B[:, j:k] = B[:, j + 1 : k + 1].copy()
                # recompute (N^T H^-1 N)^-1 instead of downdating: drops are rare and
                # this keeps M exact when the active normals are nearly dependent
                M[:k, :k] = np.linalg.inv(C[active] @ B[:, :k])
    else:
        return QPResult(x, _full_lam(nc, active, u), tuple(active), False, iters)
    if not np.isfinite(x).all():
        return QPResult(x, _full_lam(nc, active, u), tuple(active), False, iters)
    return QPResult(x, _full_lam(nc, active, u), tuple(active), True, iters)


def _full_lam(nc, active, u):
    lam = np.zeros(nc)
    if active:
        lam[active] = u
    return lam


@dataclass(frozen=True)
class ProjectionResult:
    """Output of :func:`project` (the filter wraps it into a ``FilterResult``).

    ``multipliers`` are those of the certificate rows (linear rows first, then the
    nonlinear block), ``box_multipliers`` those of ``V >= lb`` and ``-V >= -ub``.
    """

    twist: np.ndarray
    feasible: bool
    slack: float
    iterations: int
    kkt_residual: float
    max_violation: float
    multipliers: np.ndarray
    box_multipliers: np.ndarray


_BOX6 = np.vstack((np.eye(6), -np.eye(6)))
_BOX7 = np.zeros((13, 7))
_BOX7[:6, :6] = np.eye(6)
_BOX7[6:12, :6] = -np.eye(6)
_BOX7[12, 6] = 1.0


def project(
    v_ref: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    G: np.ndarray | None,
    g: np.ndarray | None,
    block=None,
    tol: float = 1e-10,
    max_iter: int = 50,
    slack_weight: float = 1e8,
) -> ProjectionResult:
    """``min ||V - v_ref||^2  s.t.  G V >= g,  f_j(V) >= 0 (block),  lb <= V <= ub``.

    Args:
        v_ref: ``(6,)`` reference twist.
        lb, ub: ``(6,)`` box, ``lb < 0 < ub``.
        G, g: linear rows (or None).
        block: a nonlinear block of :mod:`safety.constraints` (or None).
        tol: stopping tolerance on the constraint violation (constraint units) and on the
            KKT stationarity residual.
        slack_weight: ``W`` of the slack problem.

    Returns the exact minimiser with ``feasible=True``, or, when the constraints cannot all
    hold inside the box, the slack problem's least-violating twist with ``feasible=False``
    and ``slack`` its worst violation. Never raises on a well-formed problem, never returns
    NaN.

    Fast paths (exact, not approximations): if the box-clipped reference satisfies every
    certificate it is the minimiser (the projection onto the box is separable and the
    certificates only shrink the set), returned with ``iterations=0``. For a
    :class:`~safety.constraints.QuadraticBlock` the solution with one active quadratic and
    a given set of box-fixed coordinates is found from the 1-D secular equation in its
    multiplier; it is accepted only if the full KKT conditions hold (otherwise SQP runs).
    """
    if G is not None and G.shape[0] == 0:
        G = g = None
    V0 = np.minimum(np.maximum(v_ref, lb), ub)
    f0 = J0 = None
    ok = True
    if G is not None:
        ok = bool((G @ V0 >= g).all())
    if block is not None:
        f0, J0 = block.evaluate(V0)
        if ok:
            ok = bool(f0.min() >= 0.0)
    if ok:
        d = 2.0 * (V0 - v_ref)
        box = np.concatenate((np.maximum(d, 0.0), np.maximum(-d, 0.0)))
        kl = 0 if G is None else G.shape[0]
        m = 0 if block is None else block.count
        return ProjectionResult(V0, True, 0.0, 0, 0.0, 0.0, np.zeros(kl + m), box)
    if block is None and G is not None:
        res = _linear_row(v_ref, lb, ub, G, g, V0)
        if res is not None:
            return res
    if block is not None and getattr(block, "quadratic", False):
        res = _secular(v_ref, lb, ub, G, g, block, V0, f0, tol)
        if res is not None:
            return res
    warm = {}
    res = _solve(v_ref, lb, ub, G, g, block, tol, max_iter, 0.0, V0, f0, J0, warm)
    if res is not None:
        return res
    # the slack SQP would retrace the failed solve's iterates (t stays at its lower
    # bound while the linearisations are feasible): start it where that one stopped
    res = _solve(v_ref, lb, ub, G, g, block, tol, max_iter, slack_weight, V0, f0, J0, warm)
    if warm and (res is None or not res.kkt_residual < _INF):
        # the warm start did not converge: run the slack problem cold from the clipped reference
        res = _solve(v_ref, lb, ub, G, g, block, tol, max_iter, slack_weight, V0, f0, J0)
    if res is not None:
        return res
    # The slack problem is always feasible; reaching this means SQP stalled. Return the
    # box-clipped reference flagged as infeasible with its true violation.
    V = V0
    viol = _violation(V, G, g, block)
    return ProjectionResult(V, False, viol, max_iter, np.inf, viol, np.zeros(0), np.zeros(12))


def _linear_row(v_ref, lb, ub, G, g, V0, rounds: int = 4):
    """One active linear row ``a V >= g_p`` plus box-fixed coordinates, in closed form.

    With the fixed coordinates ``F`` at their bounds and ``V0`` the clipped reference,
    stationarity gives ``V = V0 + (lam / 2) a_f`` and ``a V = g_p`` gives
    ``lam = 2 (g_p - a V0) / ||a_f||^2``. The fixed set is updated primal-dual style; the
    point is returned only if every KKT condition holds (all rows to the dual method's
    threshold, free coordinates in the box, box multipliers ``>= 0``), otherwise None.
    """
    gv = G @ V0 - g
    p = int(gv.argmin())
    a = G[p]
    r = v_ref
    lo = v_ref < lb
    hi = v_ref > ub
    thr = -1e-13 * (1.0 + np.abs(g))
    for rnd in range(1, rounds + 1):
        free = ~(lo | hi)
        Vb = np.where(lo, lb, np.where(hi, ub, r))
        af = np.where(free, a, 0.0)
        nn = float(af @ af)
        if not nn > 0.0:
            return None
        lam = 2.0 * (float(g[p]) - float(a @ Vb)) / nn
        if not lam > 0.0:
            return None
        V = Vb + (0.5 * lam) * af
        gl = 2.0 * (V - r) - lam * a
        out_lo = free & (V < lb)
        out_hi = free & (V > ub)
        wrong = (lo & (gl < 0.0)) | (hi & (gl > 0.0))
        if out_lo.any() or out_hi.any() or wrong.any():
            lo = (lo & ~wrong) | out_lo
            hi = (hi & ~wrong) | out_hi
            continue
        s = G @ V - g
        if not (s >= thr).all():
            return None  # another row is violated: several active, use the dual method
        if not np.isfinite(V).all():
            return None
        mult = np.zeros(G.shape[0])
        mult[p] = lam
        kkt = float(np.abs(np.where(free, gl, 0.0)).max())
        box = np.concatenate((np.where(lo, gl, 0.0), np.where(hi, -gl, 0.0)))
        return ProjectionResult(V, True, 0.0, rnd, kkt, max(0.0, -float(s.min())), mult, box)
    return None


def _secular(v_ref, lb, ub, G, g, block, V0, f0, tol, rounds: int = 6):
    """One active quadratic ``q_i(V) = V^T A V + b V + c = 0`` plus box-fixed coordinates.

    With ``F`` the fixed coordinates (at their bounds) and ``f`` the free ones, stationarity
    gives ``(I + lam A_ff) V_f = r_f - lam w_f``, ``w = A_fF V_F + b_f / 2``. In the
    eigenbasis ``A_ff = Q diag(s) Q^T`` (``s >= 0``), ``v_k = (rho_k - lam om_k) / (1 + lam
    s_k)`` and ``phi(lam) = q_i(V(lam)) = sum_k s_k v_k^2 + 2 om_k v_k + c'`` is convex and
    decreasing on ``lam >= 0`` (``phi' = -2 sum (s_k rho_k + om_k)^2 / (1 + lam s_k)^3``),
    so Newton from ``lam = 0`` (where ``phi > 0``) increases monotonically to the root.
    The box-fixed set is updated primal-dual style (free coordinates out of the box are
    fixed, fixed ones with a wrong-sign multiplier freed). The result is returned only if
    every KKT condition holds: all certificates and the box within ``tol``, the box
    multipliers non-negative and stationarity to ``tol``. Otherwise None (SQP takes over).
    """
    i = int(f0.argmin())
    A = block.A[i]
    bi = block.b[i]
    ci = float(block.c[i])
    r = v_ref
    lo = v_ref < lb
    hi = v_ref > ub
    for rnd in range(1, rounds + 1):
        fixed = lo | hi
        free = ~fixed
        Vfix = np.where(lo, lb, np.where(hi, ub, 0.0))
        AVf = A @ Vfix
        cp = float(Vfix @ AVf) + float(bi @ Vfix) + ci
        if fixed.any():
            if not free.any():
                return None
            Aff = A[free][:, free]
            w = AVf[free] + 0.5 * bi[free]
            rf = r[free]
        else:
            Aff = A
            w = 0.5 * bi
            rf = r
        s, Q, info = _dsyev(Aff)
        if info != 0:
            return None
        rho = (rf @ Q).tolist()
        om = (w @ Q).tolist()
        s = s.tolist()
        kap = [(sk * rk + ok) ** 2 for sk, rk, ok in zip(s, rho, om)]
        phi = cp
        for sk, rk, ok in zip(s, rho, om):
            phi += (sk * rk + 2.0 * ok) * rk
        if not phi > 0.0:
            return None  # the quadratic is not violated at the free minimiser: wrong set
        lam = 0.0
        for _ in range(60):
            dphi = 0.0
            for sk, kk in zip(s, kap):
                dk = 1.0 / (1.0 + lam * sk)
                dphi -= 2.0 * kk * dk * dk * dk
            if not dphi < 0.0:
                return None
            step = -phi / dphi
            lam += step
            if not lam < 1e12:  # unbounded multiplier: no solution on this active set
                return None
            phi = cp
            for sk, rk, ok in zip(s, rho, om):
                vk = (rk - lam * ok) / (1.0 + lam * sk)
                phi += (sk * vk + 2.0 * ok) * vk
            if phi <= 0.0 or step <= 1e-15 * lam:
                break
        else:
            return None
        vk = [(rk - lam * ok) / (1.0 + lam * sk) for sk, rk, ok in zip(s, rho, om)]
        Vf = Q @ np.array(vk)
        V = Vfix.copy()
        V[free] = Vf
        # box: free coordinates must lie inside it
        out_lo = free & (V < lb)
        out_hi = free & (V > ub)
        f, J = block.evaluate(V)
        gl = 2.0 * (V - r) - lam * J[i]  # gradient of the Lagrangian without box terms
        wrong = (lo & (gl < 0.0)) | (hi & (gl > 0.0))
        if out_lo.any() or out_hi.any() or wrong.any():
            lo = (lo & ~wrong) | out_lo
            hi = (hi & ~wrong) | out_hi
            continue
        if not np.isfinite(Vf).all():
            return None
        V = np.minimum(np.maximum(V, lb), ub)
        f, J = block.evaluate(V)
        viol = -float(f.min())
        if G is not None:
            viol = max(viol, float((g - G @ V).max()))
        if not viol <= tol:
            return None  # another certificate is violated (several active) or NaN: use SQP
        viol = max(viol, 0.0)
        gl = 2.0 * (V - r) - lam * J[i]
        kkt = float(np.abs(np.where(free, gl, 0.0)).max())
        if kkt > tol * (1.0 + float(np.abs(2.0 * (V - r)).max())):
            return None
        mult = np.zeros((0 if G is None else G.shape[0]) + block.count)
        mult[mult.shape[0] - block.count + i] = lam
        box = np.concatenate((np.where(lo, gl, 0.0), np.where(hi, -gl, 0.0)))
        return ProjectionResult(V, True, 0.0, rnd, kkt, viol, mult, box)
    return None


def _violation(V, G, g, block) -> float:
    worst = 0.0
    if G is not None and G.shape[0]:
        worst = max(worst, float((g - G @ V).max()))
    if block is not None:
        worst = max(worst, -float(block.values(V).min()))
    return worst


def _solve(v_ref, lb, ub, G, g, block, tol, max_iter, weight, V0, f0, J0, warm=None):
    slack = weight > 0.0
    n = 7 if slack else 6
    kl = 0 if G is None else G.shape[0]
    m = 0 if block is None else block.count
    nrow = kl + m + (13 if slack else 12)
    C = np.empty((nrow, n))
    b = np.empty(nrow)
    C[kl + m :] = _BOX7 if slack else _BOX6
    if kl:
        C[:kl, :6] = G
        if slack:
            C[:kl, 6] = 1.0
    if slack and m:
        C[kl : kl + m, 6] = 1.0
    if slack:
        hdiag = np.full(7, 2.0)
        hdiag[6] = 2.0 * weight
        ref = np.zeros(7)
        ref[:6] = v_ref
    else:
        hdiag = 2.0
        ref = v_ref

    if block is None:
        # One QP in V directly: min 1/2 hdiag ||z||^2 - (hdiag ref)^T z.
        b[:kl] = g
        b[kl : kl + 6] = lb
        b[kl + 6 : kl + 12] = -ub
        if slack:
            b[kl + 12] = 0.0
            Hinv = np.diag(1.0 / hdiag)
        else:
            Hinv = _HALF_EYE6
        guess = ()
        if not slack:
            # predicted active set: the most violated row and the coordinates clipped by the box
            guess = (int((G @ V0 - g).argmin()),) + _box_guess(v_ref, lb, ub, kl)
        qp = solve_qp(Hinv, -hdiag * ref, C, b, guess)
        if not qp.feasible:
            return None
        z = qp.x
        lam = qp.lam
        r = hdiag * (z - ref) - C.T @ lam
        t = max(float(z[6]), 0.0) if slack else 0.0
        V = np.minimum(np.maximum(z[:6], lb), ub)
        viol = _violation(V, G, g, None)
        return ProjectionResult(V, not slack, t, qp.iterations, float(np.abs(r).max()), viol, lam[:kl], lam[kl : kl + 12])

    z = np.zeros(n)
    z[:6] = V0
    f, J = f0, J0
    lam_nl = np.zeros(m)
    rho = 1.0
    guess = ()
    if slack and warm:
        z[:6] = warm["V"]
        f, J = warm["f"], warm["J"]
        lam_nl = warm["lam_nl"]
        guess = warm["guess"]
    if slack:
        z[6] = max(0.0, -float(f.min()), float((g - G @ z[:6]).max()) if kl else 0.0)
    H0 = np.diag(hdiag * np.ones(n)) if slack else _TWO_EYE6
    if not slack:
        # predicted active set: the violated certificates and the coordinates clipped by the box
        guess = tuple((kl + np.flatnonzero(f < 0.0)).tolist()) + _box_guess(v_ref, lb, ub, kl + m)
    bbox = np.concatenate((lb, -ub))
    Hinv0 = np.diag(1.0 / (hdiag * np.ones(n)))
    for it in range(1, max_iter + 1):
        V = z[:6]
        C[kl : kl + m, :6] = J
        if kl:
            b[:kl] = g - G @ V
            if slack:
                b[:kl] -= z[6]
        b[kl : kl + m] = -f
        if slack:
            b[kl : kl + m] -= z[6]
        np.subtract(bbox, _BOX6 @ V, out=b[kl + m : kl + m + 12])
        if slack:
            b[-1] = -z[6]
        if lam_nl.any():
            if slack:
                H = H0.copy()
                H[:6, :6] += block.curvature(lam_nl)
            else:
                H = H0 + block.curvature(lam_nl)
            _, Hinv, info = dposv(H, _EYE[n])
            if info != 0:  # cannot happen for concave blocks; be safe rather than sorry
                return None
        else:
            Hinv = Hinv0
        grad_obj = hdiag * (z - ref)
        qp = solve_qp(Hinv, grad_obj, C, b, guess)
        if not qp.feasible:
            if warm is not None and not slack:
                warm.update(V=z[:6].copy(), f=f, J=J, lam_nl=lam_nl, rho=rho, guess=guess)
            return None
        guess = qp.active
        d = qp.x
        lam = qp.lam
        step = 1.0
        z_new = z + d
        f_new, J_new = block.evaluate(z_new[:6])
        if float(np.abs(d).max()) > 1e-4 * (1.0 + float(np.abs(z).max())):
            # l1 merit line search, only far from the solution (full steps near it)
            viol = float(np.maximum(b[: kl + m], 0.0).sum())
            rho = max(rho, 1.5 * float(lam[: kl + m].max(initial=0.0)))
            merit = 0.5 * float(np.sum(hdiag * (z - ref) ** 2)) + rho * viol
            slope = min(float(grad_obj @ d) - rho * viol, 0.0)
            while step > 1e-3:
                cv = _aug_violation_sum(z_new, f_new, G, g, slack)
                merit_new = 0.5 * float(np.sum(hdiag * (z_new - ref) ** 2)) + rho * cv
                if merit_new <= merit + 1e-4 * step * slope + 1e-14 * (1.0 + abs(merit)):
                    break
                step *= 0.5
                z_new = z + step * d
                f_new, J_new = block.evaluate(z_new[:6])
        z, f, J = z_new, f_new, J_new
        lam_nl = lam[kl : kl + m] if step == 1.0 else lam_nl + step * (lam[kl : kl + m] - lam_nl)
        # convergence: primal feasibility and stationarity at the new point
        fmin = float(f.min()) + (z[6] if slack else 0.0)
        viol = max(0.0, -fmin)
        if kl:
            glin = G @ z[:6] - g
            if slack:
                glin = glin + z[6]
            viol = max(viol, -float(glin.min()))
        if viol <= tol and step == 1.0:
            C[kl : kl + m, :6] = J
            r = hdiag * (z - ref) - C.T @ lam
            kkt = float(np.abs(r).max())
            if kkt <= tol * (1.0 + float(np.abs(grad_obj).max())):
                V = np.minimum(np.maximum(z[:6], lb), ub)
                t = max(float(z[6]), 0.0) if slack else 0.0
                viol = _violation(V, G, g, block)
                return ProjectionResult(V, not slack, t, it, kkt, viol, lam[: kl + m], lam[kl + m : kl + m + 12])
    if slack:
        V = np.minimum(np.maximum(z[:6], lb), ub)
        viol = _violation(V, G, g, block)
        return ProjectionResult(V, False, viol, max_iter, np.inf, viol, lam_nl, np.zeros(12))
    return None


def _box_guess(v_ref, lb, ub, off):
    """Row indices (offset ``off``) of the box rows the clipped reference sits on."""
    lo = np.flatnonzero(v_ref < lb)
    hi = np.flatnonzero(v_ref > ub)
    return tuple((off + lo).tolist()) + tuple((off + 6 + hi).tolist())


def _aug_violation_sum(z, f, G, g, slack):
    t = z[6] if slack else 0.0
    total = float(np.maximum(-(f + t), 0.0).sum())
    if G is not None and G.shape[0]:
        total += float(np.maximum(g - G @ z[:6] - t, 0.0).sum())
    return total


_EYE = {6: np.eye(6), 7: np.eye(7)}
_EYE_K = [np.eye(k) for k in range(8)]
_HALF_EYE6 = 0.5 * np.eye(6)
_TWO_EYE6 = 2.0 * np.eye(6)
