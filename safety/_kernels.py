"""Compiled kernels of :mod:`safety.solver` (numba, ``nopython``; compiled once, cached on disk).

The algorithms are documented in :mod:`safety.solver`; this module is their loop-level
implementation. The shield problem has 6 (7 with the slack) variables and a few dozen
rows, so an interpreted implementation spends nearly all its time in Python and numpy call
overhead (about 100 us per SQP iteration, measured); compiled, one SQP iteration takes a
few microseconds. Every dense operation is written as explicit loops over these tiny
dimensions, and the only factorisation needed, of small symmetric positive-definite
matrices, is a hand-written Cholesky.

Nonlinear blocks reach the kernels as one typed record, :class:`KernelBlock` (built by
:mod:`safety.constraints`), every field with one meaning for every kind. Each constraint is

.. math::  f_i(V) = q_i V + c_i + \\phi_i(V) \\ge 0, \\qquad \\phi_i \\text{ concave},

=================  ===========================================  ===========================
kind               ``phi_i(V)``                                 fields used
=================  ===========================================  ===========================
``NONE`` (-1)      no block                                     --
``QUADRATIC`` (0)  ``-V^T A_i V`` (paper's PrCBC)               ``A``
``HUBER`` (1)      ``psi(P_i V + p_i)``, negative Huber with    ``P (m,1,2,6)``,
                   threshold ``gamma r`` (tight PrCBC)          ``p (m,1,2)``, ``gamma``,
                                                                ``radius``
``NORM_SUM`` (2)   ``-sum_k alpha_ik sqrt(||P_ik V + p_ik||^2   ``P (m,K,4,6)``,
                   + eps2)`` (robust PrCBC)                     ``p (m,K,4)``, ``alpha``,
                                                                ``eps2``
=================  ===========================================  ===========================

Unused arrays are empty with the same number of dimensions, so every kind shares one
compiled version. Every loop has a hard cap (the kernels cannot be interrupted, so the caps
are the only guarantee that a call returns), and every test that decides "feasible",
"converged" or "solved" is written so that a NaN fails it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

_BIG = np.inf

# block kinds (KernelBlock.kind)
NONE = -1
QUADRATIC = 0
HUBER = 1
NORM_SUM = 2


class KernelBlock(NamedTuple):
    """The nonlinear certificate block as the kernels read it (see the module table).

    ``f_i(V) = q_i V + c_i + phi_i(V)``; ``kind`` picks ``phi``. Shapes: ``A (m, 6, 6)``,
    ``q (m, 6)``, ``c (m,)``, ``P (m, K, d, 6)``, ``p (m, K, d)``, ``alpha (m, K)``; the
    scalars ``gamma`` (class-K gain, Huber threshold ``gamma * radius``), ``radius`` (noise
    disc radius ``r``) and ``eps2`` (squared smoothing of the norms).
    """

    kind: int
    A: np.ndarray
    q: np.ndarray
    c: np.ndarray
    P: np.ndarray
    p: np.ndarray
    alpha: np.ndarray
    gamma: float
    radius: float
    eps2: float


# status codes of _sqp
CONVERGED = 0
QP_INFEASIBLE = 1
MAX_ITER = 2
NUMERICAL = 3

# status codes of gi_qp
QP_OPTIMAL = 0
QP_INFEASIBLE_SET = 1
QP_ITERATION_LIMIT = 2
QP_NUMERICAL = 3
QP_INACCURATE = 4  # nearly dependent rows: a failed factorisation or final row check, not NaN

# status codes of project (names in safety.solver.STATUS_NAMES)
OPTIMAL = 0  #: feasible: the exact projection (or the reference itself)
INFEASIBLE = 1  #: no twist satisfies every certificate; least-violation twist
ITERATION_LIMIT = 2  #: a solve reached its cap; best twist found, flagged
NUMERICAL_FAILURE = 3  #: non-finite values or a failed factorisation; best twist found, flagged
FALLBACK = 4  #: no candidate had a finite violation; the zero twist (clipped to the box)
BAD_DATA = 5  #: the constraint data are not finite (the caller raises InputError)

# work accounting shared by every solve of one projection (an int64 array ``wk``)
WK_SQP = 0  #: SQP iterations used
WK_QP = 1  #: active-set iterations used
WK_SQP_CAP = 2  #: SQP iterations allowed per projection
WK_QP_CAP = 3  #: active-set iterations allowed per projection
WK_FLAGS = 4  #: bit 1: a cap was reached; bit 2: a numerical failure
FLAG_CAP = 1
FLAG_NUMERICAL = 2
#: SQP iterations of the infeasible path's near probe (:func:`_phase2`).
_NEAR_ITER = 10

#: Work budget of one projection, over every solve it needs (first solve, slack problem,
#: relaxed solves of phase 2): SQP iterations and active-set steps. The kernels cannot be
#: interrupted, so this is what bounds the time of one call whatever the input. The largest
#: totals measured on 400 random states per mode were 1176 and 1255 (robust; docs/SHIELD.md).
MAX_SQP_TOTAL = 1500
MAX_QP_TOTAL = 6000

@njit(cache=True, error_model="numpy")
def _cholesky(a, k):
    """In-place lower Cholesky factor of ``a[:k, :k]``; False if not (numerically) positive
    definite, i.e. a pivot falls below ``1e-12`` of its diagonal entry (dependent rows)."""
    for j in range(k):
        d0 = a[j, j]
        s = d0
        for p in range(j):
            s -= a[j, p] * a[j, p]
        if not s > 1e-12 * abs(d0):  # relative: a pivot that is only roundoff means singular
            return False
        d = np.sqrt(s)
        a[j, j] = d
        for i in range(j + 1, k):
            s = a[i, j]
            for p in range(j):
                s -= a[i, p] * a[j, p]
            a[i, j] = s / d
    return True


@njit(cache=True, error_model="numpy")
def _chol_solve(L, k, x):
    """Solve ``L L^T x = rhs`` in place (``x`` holds ``rhs``)."""
    for i in range(k):
        s = x[i]
        for p in range(i):
            s -= L[i, p] * x[p]
        x[i] = s / L[i, i]
    for i in range(k - 1, -1, -1):
        s = x[i]
        for p in range(i + 1, k):
            s -= L[p, i] * x[p]
        x[i] = s / L[i, i]


@njit(cache=True, error_model="numpy")
def _spd_inverse(a, k, out):
    """``out[:k, :k] = a[:k, :k]^-1`` for symmetric positive-definite ``a`` (``a`` is kept)."""
    L = np.empty((k, k))
    for i in range(k):
        for j in range(k):
            L[i, j] = a[i, j]
    if not _cholesky(L, k):
        return False
    e = np.empty(k)
    for j in range(k):
        for i in range(k):
            e[i] = 0.0
        e[j] = 1.0
        _chol_solve(L, k, e)
        for i in range(k):
            out[i, j] = e[i]
    return True


@njit(cache=True, error_model="numpy")
def _residual(C, b, row, x):
    """``C[row] x - b[row]`` (``>= 0`` where the row holds)."""
    acc = -b[row]
    for i in range(x.shape[0]):
        acc += C[row, i] * x[i]
    return acc


@njit(cache=True, error_model="numpy")
def _gram(C, A, k, B, NB):
    """``NB[:k, :k] = N B[:, :k]`` with ``N`` the rows ``A[:k]`` of ``C``."""
    for a in range(k):
        ra = A[a]
        for c in range(k):
            acc = 0.0
            for i in range(B.shape[0]):
                acc += C[ra, i] * B[i, c]
            NB[a, c] = acc


@njit(cache=True, error_model="numpy")
def gi_qp(Hinv, q, C, b, guess, nguess, max_iter):
    """Goldfarb-Idnani dual active set for ``min 1/2 x^T H x + q^T x  s.t.  C x >= b``.

    Returns ``(x, lam, active, nactive, feasible, iterations, status)``; ``active[:nactive]``
    are the active row indices in the order they were added, ``status`` one of
    ``QP_OPTIMAL``, ``QP_INFEASIBLE_SET`` (no step can reduce a violation: a proof),
    ``QP_ITERATION_LIMIT`` (``max_iter`` active-set steps, counted in the inner
    add/drop loop too), ``QP_NUMERICAL`` (a NaN step or residual) and ``QP_INACCURATE``
    (nearly dependent active normals: the factorisation after a drop or the final check of
    every row failed, rounding with finite numbers). Only ``QP_OPTIMAL`` is feasible.
    See :func:`safety.solver.solve_qp`.
    """
    nc, n = C.shape
    x0 = np.zeros(n)  # the unconstrained minimiser -H^-1 q
    for i in range(n):
        s = 0.0
        for j in range(n):
            s -= Hinv[i, j] * q[j]
        x0[i] = s
    x = x0.copy()
    thr = np.empty(nc)
    for i in range(nc):
        thr[i] = -1e-13 * (1.0 + abs(b[i]))
    active = np.zeros(n, dtype=np.int64)
    u = np.zeros(n)
    B = np.zeros((n, n))  # H^-1 N, first k columns
    M = np.zeros((n, n))  # (N^T H^-1 N)^-1, leading k x k block
    lam = np.zeros(nc)
    k = 0
    s = np.empty(nc)
    Hn = np.empty(n)
    z = np.empty(n)
    r = np.empty(n)
    nb = np.empty(n)
    if not _finite(x0):
        return x, lam, active, 0, False, 0, QP_NUMERICAL
    if nguess > 0:
        A = np.empty(n, dtype=np.int64)
        ka = min(nguess, n)
        for j in range(ka):
            A[j] = guess[j]
        Bg = np.empty((n, n))
        NB = np.empty((n, n))
        xg = np.empty(n)
        lg = np.empty(n)
        while ka > 0:  # (ka decreases every pass: at most n passes)
            if not _eq_qp(Hinv, x, C, b, A, ka, xg, lg, Bg, NB):
                break
            if not (_finite(xg) and _finite(lg[:ka])):
                break  # solve from scratch instead
            jmin = 0
            for j in range(1, ka):
                if lg[j] < lg[jmin]:
                    jmin = j
            if lg[jmin] < 0.0:
                for j in range(jmin, ka - 1):
                    A[j] = A[j + 1]
                ka -= 1
                continue
            ok = True
            exact = True  # the active rows hold as equalities (not so if NB is ill-conditioned)
            for row in range(nc):
                isact = False
                for j in range(ka):
                    if A[j] == row:
                        isact = True
                        break
                acc = _residual(C, b, row, xg)
                if isact:
                    if not abs(acc) <= 1e-9 * (1.0 + abs(b[row])):
                        exact = False
                elif not acc >= thr[row]:
                    ok = False
            if not exact:
                break  # solve from scratch instead
            if ok:
                for j in range(ka):
                    lam[A[j]] = lg[j]
                    active[j] = A[j]
                return xg, lam, active, ka, True, 1, QP_OPTIMAL
            # optimal on A with lam >= 0: a dual-feasible start for the dual method
            if not _spd_inverse(NB, ka, M):
                break
            k = ka
            for j in range(ka):
                active[j] = A[j]
                u[j] = lg[j]
                for i in range(n):
                    B[i, j] = Bg[i, j]
            for i in range(n):
                x[i] = xg[i]
            break
    iters = 0
    while True:
        if iters >= max_iter:
            for j in range(k):
                lam[active[j]] = u[j]
            return x, lam, active, k, False, iters, QP_ITERATION_LIMIT
        nan = False
        for row in range(nc):
            s[row] = _residual(C, b, row, x)
            nan |= s[row] != s[row]
        if nan:  # x or the data are not finite
            return x, lam, active, k, False, iters, QP_NUMERICAL
        for j in range(k):
            s[active[j]] = _BIG
        p = 0
        for row in range(1, nc):
            if s[row] < s[p]:
                p = row
        if s[p] >= thr[p]:
            break
        bp = b[p]
        up = 0.0
        while True:
            if iters >= max_iter:  # the add/drop loop counts against the cap too
                for j in range(k):
                    lam[active[j]] = u[j]
                return x, lam, active, k, False, iters, QP_ITERATION_LIMIT
            iters += 1
            for i in range(n):
                acc = 0.0
                for l in range(n):
                    acc += Hinv[i, l] * C[p, l]
                Hn[i] = acc
            if k > 0:
                for j in range(k):
                    acc = 0.0
                    for i in range(n):
                        acc += C[p, i] * B[i, j]
                    nb[j] = acc
                for j in range(k):
                    acc = 0.0
                    for l in range(k):
                        acc += M[j, l] * nb[l]
                    r[j] = acc
                for i in range(n):
                    acc = Hn[i]
                    for j in range(k):
                        acc -= B[i, j] * r[j]
                    z[i] = acc
            else:
                for i in range(n):
                    z[i] = Hn[i]
            zn = 0.0
            nHn = 0.0
            nx = 0.0
            for i in range(n):
                zn += z[i] * C[p, i]
                nHn += C[p, i] * Hn[i]
                nx += C[p, i] * x[i]
            t1 = _BIG
            drop = -1
            for j in range(k):
                if r[j] > 1e-14:
                    tj = u[j] / r[j]
                    if tj < t1:
                        t1 = tj
                        drop = j
            if k < n and zn > 1e-10 * nHn:
                t2 = (bp - nx) / zn
            else:
                t2 = _BIG
            t = t1 if t1 < t2 else t2
            if t != t:  # NaN step: never take it (it would also corrupt the active set)
                for j in range(k):
                    lam[active[j]] = u[j]
                return x, lam, active, k, False, iters, QP_NUMERICAL
            if t == _BIG:
                for j in range(k):
                    lam[active[j]] = u[j]
                return x, lam, active, k, False, iters, QP_INFEASIBLE_SET
            for j in range(k):
                u[j] -= t * r[j]
            up += t
            if t2 != _BIG:
                for i in range(n):
                    x[i] += t * z[i]
                if t2 <= t1:
                    # add p: bordered inverse of N^T H^-1 N
                    for a in range(k):
                        ra = r[a] / zn
                        for c in range(k):
                            M[c, a] += r[c] * ra
                        M[a, k] = -ra
                        M[k, a] = -ra
                    M[k, k] = 1.0 / zn
                    for i in range(n):
                        B[i, k] = Hn[i]
                    u[k] = up
                    active[k] = p
                    k += 1
                    break
            # drop the blocking constraint and retry p (t = t1 < t2 here, so drop >= 0)
            j = drop
            for l in range(j, k - 1):
                u[l] = u[l + 1]
                active[l] = active[l + 1]
                for i in range(n):
                    B[i, l] = B[i, l + 1]
            k -= 1
            if k > 0:
                # recompute (N^T H^-1 N)^-1 rather than downdate: drops are rare, and this
                # keeps M exact when the active normals are nearly dependent
                NB = np.empty((k, k))
                _gram(C, active, k, B, NB)
                if not _spd_inverse(NB, k, M):  # nearly dependent normals (finite: NaN is caught above)
                    for l in range(k):
                        lam[active[l]] = u[l]
                    return x, lam, active, k, False, iters, QP_INACCURATE
    if k > 0:
        # Polish: the bordered updates of M lose accuracy when the active normals are
        # nearly dependent (multipliers ~1e6 in slack problems), so re-solve the
        # equality-constrained QP on the final active set from scratch, keep it if its
        # multipliers are non-negative, and then verify every row.
        xp = np.empty(n)
        lp = np.empty(n)
        if _eq_qp(Hinv, x0, C, b, active, k, xp, lp, np.empty((n, n)), np.empty((n, n))):
            ok = _finite(xp)
            for j in range(k):
                if not lp[j] >= 0.0:
                    ok = False
            if ok:
                for i in range(n):
                    x[i] = xp[i]
                for j in range(k):
                    u[j] = lp[j]
    for j in range(k):
        lam[active[j]] = u[j]
    if not _finite(x):
        return x, lam, active, k, False, iters, QP_NUMERICAL
    for row in range(nc):
        acc = -b[row]
        mag = 1.0 + abs(b[row])
        for i in range(n):
            acc += C[row, i] * x[i]
            mag += abs(C[row, i] * x[i])
        if not acc >= -1e-9 * mag:
            return x, lam, active, k, False, iters, QP_INACCURATE  # never claim success
    return x, lam, active, k, True, iters, QP_OPTIMAL


@njit(cache=True, error_model="numpy")
def _eq_qp(Hinv, x0, C, b, A, ka, x_out, lam_out, Bg, NB):
    """Equality-constrained QP on rows ``A[:ka]``: ``x = x0 + H^-1 N lam``,
    ``(N H^-1 N^T) lam = b_A - N x0``. Also leaves ``Bg[:, :ka] = H^-1 N^T`` and
    ``NB[:ka, :ka] = N H^-1 N^T``. False if ``N H^-1 N^T`` is not positive definite."""
    n = x0.shape[0]
    for j in range(ka):
        row = A[j]
        for i in range(n):
            acc = 0.0
            for l in range(n):
                acc += Hinv[i, l] * C[row, l]
            Bg[i, j] = acc
    _gram(C, A, ka, Bg, NB)
    Lf = np.empty((ka, ka))
    for a in range(ka):
        for c in range(ka):
            Lf[a, c] = NB[a, c]
        lam_out[a] = -_residual(C, b, A[a], x0)
    if not _cholesky(Lf, ka):
        return False
    _chol_solve(Lf, ka, lam_out)
    for i in range(n):
        acc = x0[i]
        for j in range(ka):
            acc += Bg[i, j] * lam_out[j]
        x_out[i] = acc
    return True


# ----------------------------------------------------------------------------- blocks


@njit(cache=True, error_model="numpy")
def _affine(P4, p3, i, kk, V, zv):
    """``zv = P4[i, kk] V + p3[i, kk]``; returns ``||zv||^2``."""
    n2 = 0.0
    for l in range(P4.shape[2]):
        acc = p3[i, kk, l]
        for a in range(6):
            acc += P4[i, kk, l, a] * V[a]
        zv[l] = acc
        n2 += acc * acc
    return n2


@njit(cache=True, error_model="numpy")
def block_count(blk):
    """Number of constraints ``m`` of the block (0 for ``NONE``)."""
    return blk.c.shape[0] if blk.kind >= 0 else 0


@njit(cache=True, error_model="numpy")
def block_eval(blk, V, f, J):
    """``f[i] = f_i(V)`` and ``J[i] = grad f_i(V)`` for the block (see the module table)."""
    m = block_count(blk)
    kind = blk.kind
    q = blk.q
    for i in range(m):  # the affine part q_i V + c_i, common to every kind
        val = blk.c[i]
        for a in range(6):
            val += q[i, a] * V[a]
            J[i, a] = q[i, a]
        f[i] = val
    if kind == QUADRATIC:  # phi = -V^T A V, grad phi = -2 A V
        A3 = blk.A
        for i in range(m):
            val = 0.0
            for a in range(6):
                av = 0.0
                for c in range(6):
                    av += A3[i, a, c] * V[c]
                val += av * V[a]
                J[i, a] -= 2.0 * av
            f[i] -= val
    elif kind == HUBER:
        P4 = blk.P
        gam = blk.gamma
        rr = blk.radius
        if rr == 0.0:  # no noise: psi = 0, the plain CBC
            return
        thr = gam * rr
        uv = np.empty(2)
        for i in range(m):
            nu = np.sqrt(_affine(P4, blk.p, i, 0, V, uv))
            if nu >= thr:
                psi = gam * rr * rr - 2.0 * rr * nu
                sc = -2.0 * rr / nu
            else:
                psi = -(nu * nu) / gam
                sc = -2.0 / gam
            f[i] += psi
            for a in range(6):
                J[i, a] += sc * (P4[i, 0, 0, a] * uv[0] + P4[i, 0, 1, a] * uv[1])
    elif kind == NORM_SUM:
        P4 = blk.P
        al = blk.alpha
        K = P4.shape[1]
        d = P4.shape[2]
        eps2 = blk.eps2
        zv = np.empty(d)
        for i in range(m):
            val = 0.0
            for kk in range(K):
                nz = np.sqrt(eps2 + _affine(P4, blk.p, i, kk, V, zv))
                val += al[i, kk] * nz
                w = al[i, kk] / nz
                for l in range(d):
                    wz = w * zv[l]
                    for a in range(6):
                        J[i, a] -= wz * P4[i, kk, l, a]
            f[i] -= val


@njit(cache=True, error_model="numpy")
def block_curvature(blk, V, lam, H):
    """``H[:6, :6] += sum_i lam_i (-Hess f_i(V))`` (positive semi-definite)."""
    m = lam.shape[0]
    kind = blk.kind
    if kind == QUADRATIC:
        A3 = blk.A
        for i in range(m):
            li = lam[i]
            if li > 0.0:
                for a in range(6):
                    for c in range(6):
                        H[a, c] += 2.0 * li * A3[i, a, c]
    elif kind == HUBER:
        P4 = blk.P
        gam = blk.gamma
        rr = blk.radius
        thr = gam * rr
        uv = np.empty(2)
        for i in range(m):
            li = lam[i]
            if not li > 0.0 or rr == 0.0:  # (rr = 0: psi = 0, no curvature)
                continue
            nu = np.sqrt(_affine(P4, blk.p, i, 0, V, uv))
            u0 = uv[0]
            u1 = uv[1]
            if nu >= thr:
                sc = 2.0 * rr / nu
                h0 = u0 / nu
                h1 = u1 / nu
                W00 = sc * (1.0 - h0 * h0)
                W01 = -sc * h0 * h1
                W11 = sc * (1.0 - h1 * h1)
            else:
                W00 = 2.0 / gam
                W01 = 0.0
                W11 = 2.0 / gam
            for a in range(6):
                pa0 = P4[i, 0, 0, a]
                pa1 = P4[i, 0, 1, a]
                wa0 = li * (W00 * pa0 + W01 * pa1)
                wa1 = li * (W01 * pa0 + W11 * pa1)
                for c in range(6):
                    H[a, c] += wa0 * P4[i, 0, 0, c] + wa1 * P4[i, 0, 1, c]
    elif kind == NORM_SUM:
        P4 = blk.P
        al = blk.alpha
        K = P4.shape[1]
        d = P4.shape[2]
        eps2 = blk.eps2
        zv = np.empty(d)
        mz = np.empty(6)
        for i in range(m):
            li = lam[i]
            if not li > 0.0:
                continue
            for kk in range(K):
                nz2 = eps2 + _affine(P4, blk.p, i, kk, V, zv)
                nz = np.sqrt(nz2)
                w = li * al[i, kk] / nz
                w3 = w / nz2
                for a in range(6):
                    acc = 0.0
                    for l in range(d):
                        acc += P4[i, kk, l, a] * zv[l]
                    mz[a] = acc
                for a in range(6):
                    for c in range(6):
                        acc = 0.0
                        for l in range(d):
                            acc += P4[i, kk, l, a] * P4[i, kk, l, c]
                        H[a, c] += w * acc - w3 * mz[a] * mz[c]


@njit(cache=True, error_model="numpy")
def _finite_sum(a):
    """True if every entry of the flat array ``a`` is finite (``x * 0`` is 0 for finite
    ``x``, NaN for inf and NaN; four accumulators keep the loop short)."""
    n = a.shape[0]
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    s3 = 0.0
    i = 0
    while i + 4 <= n:
        s0 += a[i] * 0.0
        s1 += a[i + 1] * 0.0
        s2 += a[i + 2] * 0.0
        s3 += a[i + 3] * 0.0
        i += 4
    while i < n:
        s0 += a[i] * 0.0
        i += 1
    return s0 + s1 + s2 + s3 == 0.0


@njit(cache=True, error_model="numpy")
def data_finite(G, g, blk):
    """Index of the first non-finite constraint array, or -1 if every entry is finite.

    0: ``G``, 1: ``g``, 2: ``A``, 3: ``q``, 4: ``c``, 5: ``P``, 6: ``p``, 7: ``alpha``,
    8: the scalars ``gamma``, ``radius``, ``eps2`` (names in ``safety.solver``)."""
    if not _finite_sum(G.ravel()):
        return 0
    if not _finite_sum(g):
        return 1
    if blk.kind < 0:
        return -1
    if not _finite_sum(blk.A.ravel()):
        return 2
    if not _finite_sum(blk.q.ravel()):
        return 3
    if not _finite_sum(blk.c):
        return 4
    if not _finite_sum(blk.P.ravel()):
        return 5
    if not _finite_sum(blk.p.ravel()):
        return 6
    if not _finite_sum(blk.alpha.ravel()):
        return 7
    if not (np.isfinite(blk.gamma) and np.isfinite(blk.radius) and np.isfinite(blk.eps2)):
        return 8
    return -1


# ----------------------------------------------------------------------------- projection


@njit(cache=True, error_model="numpy")
def _violation(V, G, g, blk):
    """``max(0, worst certificate violation)`` at ``V``; ``inf`` if any value is not finite
    (NaN, or an overflow whose sign says nothing), so a point whose constraints cannot be
    evaluated is never taken for a feasible one."""
    worst = 0.0
    for i in range(G.shape[0]):
        acc = g[i]
        for a in range(6):
            acc -= G[i, a] * V[a]
        if not acc <= worst:
            worst = acc if acc == acc else _BIG
        elif not acc > -_BIG:
            worst = _BIG
    m = block_count(blk)
    if m > 0:
        f = np.empty(m)
        J = np.empty((m, 6))
        block_eval(blk, V, f, J)
        for i in range(m):
            if not np.isfinite(f[i]):
                worst = _BIG
            elif -f[i] > worst:
                worst = -f[i]
    return worst


@njit(cache=True, error_model="numpy")
def _rows(kl, m, slack, G, ks):
    """Constraint matrix of the (slack) subproblem with the linear and box rows filled in
    (the slack variable enters the first ``ks`` linear rows only: the others are hard)."""
    n = 7 if slack else 6
    nrow = kl + m + (13 if slack else 12)
    C = np.zeros((nrow, n))
    for i in range(kl):
        for a in range(6):
            C[i, a] = G[i, a]
        if slack and i < ks:
            C[i, 6] = 1.0
    if slack:
        for i in range(m):
            C[kl + i, 6] = 1.0
    o = kl + m
    for a in range(6):
        C[o + a, a] = 1.0
        C[o + 6 + a, a] = -1.0
    if slack:
        C[o + 12, 6] = 1.0
    return C


@njit(cache=True, error_model="numpy")
def _box_guess(v_ref, lb, ub, off, guess, ng):
    for a in range(6):
        if v_ref[a] < lb[a]:
            guess[ng] = off + a
            ng += 1
    for a in range(6):
        if v_ref[a] > ub[a]:
            guess[ng] = off + 6 + a
            ng += 1
    return ng


@njit(cache=True, error_model="numpy")
def _qp_budget(wk, max_qp):
    """Active-set steps the next QP may take: ``max_qp``, or what the projection has left."""
    left = wk[WK_QP_CAP] - wk[WK_QP]
    if left < 0:
        left = 0
    return min(max_qp, left)


@njit(cache=True, error_model="numpy")
def _account_qp(wk, iters, qstatus):
    """Count a QP's steps and flag why it failed (cap or numerical)."""
    wk[WK_QP] += iters
    if qstatus == QP_ITERATION_LIMIT:
        wk[WK_FLAGS] |= FLAG_CAP
    elif qstatus == QP_NUMERICAL:
        wk[WK_FLAGS] |= FLAG_NUMERICAL


@njit(cache=True, error_model="numpy")
def linear_qp(v_ref, lb, ub, G, g, V0, slack, weight, max_qp, wk, ks):
    """The linear-rows-only projection (one QP; with the slack variable when ``slack``,
    entering the first ``ks`` rows).

    Returns ``(feasible, z, lam, kkt, iterations)``.
    """
    kl = G.shape[0]
    n = 7 if slack else 6
    C = _rows(kl, 0, slack, G, ks)
    nrow = C.shape[0]
    b = np.zeros(nrow)
    for i in range(kl):
        b[i] = g[i]
    for a in range(6):
        b[kl + a] = lb[a]
        b[kl + 6 + a] = -ub[a]
    hdiag = np.full(n, 2.0)
    if slack:
        hdiag[6] = 2.0 * weight
    Hinv = np.zeros((n, n))
    q = np.zeros(n)
    for a in range(n):
        Hinv[a, a] = 1.0 / hdiag[a]
    for a in range(6):
        q[a] = -2.0 * v_ref[a]
    guess = np.zeros(n + 12, dtype=np.int64)
    ng = 0
    if not slack and kl > 0:
        # predicted active set: the most violated row and the coordinates clipped by the box
        p = 0
        worst = _BIG
        for i in range(kl):
            acc = -g[i]
            for a in range(6):
                acc += G[i, a] * V0[a]
            if acc < worst:
                worst = acc
                p = i
        guess[0] = p
        ng = _box_guess(v_ref, lb, ub, kl, guess, 1)
    x, lam, act, nact, feas, iters, qstatus = gi_qp(Hinv, q, C, b, guess, ng, _qp_budget(wk, max_qp))
    _account_qp(wk, iters, qstatus)
    kkt = 0.0
    for a in range(n):
        ref = v_ref[a] if a < 6 else 0.0
        acc = hdiag[a] * (x[a] - ref)
        for i in range(nrow):
            acc -= C[i, a] * lam[i]
        if not abs(acc) <= kkt:
            kkt = abs(acc) if acc == acc else _BIG
    return feas, x, lam, kkt, iters


@njit(cache=True, error_model="numpy")
def _aug_violation_sum(z, f, G, g, slack, ks):
    t = z[6] if slack else 0.0
    total = 0.0
    for i in range(f.shape[0]):
        v = -(f[i] + t)
        if v > 0.0:
            total += v
    for i in range(G.shape[0]):
        acc = g[i] - t if i < ks else g[i]
        for a in range(6):
            acc -= G[i, a] * z[a]
        if acc > 0.0:
            total += acc
    return total


@njit(cache=True, error_model="numpy")
def sqp(v_ref, lb, ub, G, g, blk, tol, max_iter, weight, z_start, lam_start, guess_start, n_guess_start, max_qp,
        shift, wk, ks):
    """SQP with the exact Lagrangian Hessian and an l1 merit line search (see solver.py).

    ``weight > 0`` solves the slack problem (7 variables). ``shift >= 0`` relaxes every
    certificate to ``f_j(V) + shift >= 0`` (the second phase of the infeasible path). Only
    the block and the first ``ks`` linear rows are certificates (relaxed by the slack and the
    shift); the remaining linear rows are hard (joint-rate rows in joint space).
    ``z_start[:6]`` is the starting twist; ``lam_start`` the starting nonlinear multipliers;
    ``guess_start[:n_guess_start]`` a predicted active set (when ``n_guess_start < 0``: the
    violated rows plus the clipped box coordinates, or none for the slack problem). Stops
    after ``max_iter`` iterations or when the projection's budget ``wk`` is spent
    (``MAX_ITER``, flagged in ``wk``); a failed QP subproblem returns ``QP_INFEASIBLE``
    (a proof of infeasibility only if the QP itself proved it; ``wk`` flags the others).

    Returns ``(status, z, lam, iterations, kkt, guess, n_guess, lam_nl)``; ``z``, ``lam_nl``
    and ``guess`` are the last iterate's when ``status != CONVERGED`` (the slack problem's
    warm start after a failed solve).
    """
    slack = weight > 0.0
    n = 7 if slack else 6
    kl = G.shape[0]
    m = block_count(blk)
    g = _shift_soft(g, shift, ks)
    C = _rows(kl, m, slack, G, ks)
    nrow = C.shape[0]
    b = np.empty(nrow)
    hdiag = np.full(n, 2.0)
    ref = np.zeros(n)
    for a in range(6):
        ref[a] = v_ref[a]
    if slack:
        hdiag[6] = 2.0 * weight
    z = np.zeros(n)
    for a in range(6):
        z[a] = z_start[a]
    f = np.empty(m)
    J = np.empty((m, 6))
    block_eval(blk, z, f, J)
    for i in range(m):
        f[i] += shift
    lam_nl = lam_start.copy()
    guess = np.zeros(nrow, dtype=np.int64)
    ng = 0
    if n_guess_start >= 0:
        ng = min(n_guess_start, nrow)
        for j in range(ng):
            guess[j] = guess_start[j]
    elif not slack:
        for i in range(m):
            if f[i] < 0.0:
                guess[ng] = kl + i
                ng += 1
        ng = _box_guess(v_ref, lb, ub, kl + m, guess, ng)
    if slack:
        t0 = 0.0
        for i in range(m):
            if -f[i] > t0:
                t0 = -f[i]
        for i in range(ks):
            acc = g[i]
            for a in range(6):
                acc -= G[i, a] * z[a]
            if acc > t0:
                t0 = acc
        z[6] = t0
    H = np.zeros((n, n))
    Hinv = np.zeros((n, n))
    grad = np.empty(n)
    z_new = np.empty(n)
    f_new = np.empty(m)
    J_new = np.empty((m, 6))
    rho = 1.0
    lam = np.zeros(nrow)
    kkt = _BIG
    for it in range(1, max_iter + 1):
        if wk[WK_SQP] >= wk[WK_SQP_CAP]:
            wk[WK_FLAGS] |= FLAG_CAP
            return MAX_ITER, z, lam, it - 1, _BIG, guess, ng, lam_nl
        wk[WK_SQP] += 1
        t = z[6] if slack else 0.0
        for i in range(m):
            for a in range(6):
                C[kl + i, a] = J[i, a]
        for i in range(kl):
            acc = g[i] - t if i < ks else g[i]
            for a in range(6):
                acc -= G[i, a] * z[a]
            b[i] = acc
        for i in range(m):
            b[kl + i] = -f[i] - t
        o = kl + m
        for a in range(6):
            b[o + a] = lb[a] - z[a]
            b[o + 6 + a] = z[a] - ub[a]
        if slack:
            b[o + 12] = -t
        if not (_finite(b) and _finite(J.ravel())):  # the linearisation cannot be evaluated here
            wk[WK_FLAGS] |= FLAG_NUMERICAL
            return NUMERICAL, z, lam, it, _BIG, guess, ng, lam_nl
        anyl = False
        for i in range(m):
            if lam_nl[i] != 0.0:
                anyl = True
                break
        for a in range(n):
            for c in range(n):
                H[a, c] = 0.0
                Hinv[a, c] = 0.0
            H[a, a] = hdiag[a]
        if anyl:
            block_curvature(blk, z, lam_nl, H)
            if not _spd_inverse(H, n, Hinv):  # cannot happen for concave blocks (but NaN/inf can)
                wk[WK_FLAGS] |= FLAG_NUMERICAL
                return NUMERICAL, z, lam, it, _BIG, guess, ng, lam_nl
        else:
            for a in range(n):
                Hinv[a, a] = 1.0 / hdiag[a]
        gmax = 0.0
        for a in range(n):
            grad[a] = hdiag[a] * (z[a] - ref[a])
            if abs(grad[a]) > gmax:
                gmax = abs(grad[a])
        d, lam, act, nact, feas, qit, qstatus = gi_qp(Hinv, grad, C, b, guess, ng, _qp_budget(wk, max_qp))
        _account_qp(wk, qit, qstatus)
        if not feas:
            return QP_INFEASIBLE, z, lam, it, _BIG, guess, ng, lam_nl
        ng = nact
        for j in range(nact):
            guess[j] = act[j]
        step = 1.0
        dmax = 0.0
        zmax = 0.0
        for a in range(n):
            z_new[a] = z[a] + d[a]
            if abs(d[a]) > dmax:
                dmax = abs(d[a])
            if abs(z[a]) > zmax:
                zmax = abs(z[a])
        block_eval(blk, z_new, f_new, J_new)
        for i in range(m):
            f_new[i] += shift
        if dmax > 1e-4 * (1.0 + zmax):
            # l1 merit line search, only far from the solution (full steps near it);
            # at most 10 halvings (step > 1e-3)
            viol = 0.0
            lmax = 0.0
            for i in range(kl + m):
                if b[i] > 0.0:
                    viol += b[i]
                if lam[i] > lmax:
                    lmax = lam[i]
            if 1.5 * lmax > rho:
                rho = 1.5 * lmax
            obj = 0.0
            slope = 0.0
            for a in range(n):
                obj += 0.5 * hdiag[a] * (z[a] - ref[a]) ** 2
                slope += grad[a] * d[a]
            merit = obj + rho * viol
            slope = min(slope - rho * viol, 0.0)
            while step > 1e-3:
                cv = _aug_violation_sum(z_new, f_new, G, g, slack, ks)
                obj_new = 0.0
                for a in range(n):
                    obj_new += 0.5 * hdiag[a] * (z_new[a] - ref[a]) ** 2
                if obj_new + rho * cv <= merit + 1e-4 * step * slope + 1e-14 * (1.0 + abs(merit)):
                    break
                step *= 0.5
                for a in range(n):
                    z_new[a] = z[a] + step * d[a]
                block_eval(blk, z_new, f_new, J_new)
                for i in range(m):
                    f_new[i] += shift
        for a in range(n):
            z[a] = z_new[a]
        for i in range(m):
            f[i] = f_new[i]
            for a in range(6):
                J[i, a] = J_new[i, a]
            if step == 1.0:
                lam_nl[i] = lam[kl + i]
            else:
                lam_nl[i] += step * (lam[kl + i] - lam_nl[i])
        # convergence: primal feasibility and stationarity at the new point (NaN-safe:
        # a NaN value makes viol or kkt infinite, never small)
        t = z[6] if slack else 0.0
        viol = 0.0
        for i in range(m):
            v = -(f[i] + t)
            if not np.isfinite(v):  # NaN or overflow: not evaluable, never "converged"
                viol = _BIG
            elif v > viol:
                viol = v
        for i in range(kl):
            acc = g[i] - t if i < ks else g[i]
            for a in range(6):
                acc -= G[i, a] * z[a]
            if not np.isfinite(acc):
                viol = _BIG
            elif acc > viol:
                viol = acc
        if viol <= tol and step == 1.0:
            for i in range(m):
                for a in range(6):
                    C[kl + i, a] = J[i, a]
            kkt = 0.0
            gmax = 0.0
            for a in range(n):
                ga = hdiag[a] * (z[a] - ref[a])
                if abs(grad[a]) > gmax:
                    gmax = abs(grad[a])
                acc = ga
                for i in range(nrow):
                    acc -= C[i, a] * lam[i]
                if not abs(acc) <= kkt:
                    kkt = abs(acc) if acc == acc else _BIG
            if kkt <= tol * (1.0 + gmax):
                return CONVERGED, z, lam, it, kkt, guess, ng, lam_nl
    return MAX_ITER, z, lam, max_iter, _BIG, guess, ng, lam_nl


@njit(cache=True, error_model="numpy")
def _fallback(lb, ub):
    """The zero twist (stop), clipped to the box: what is returned when no candidate's
    violation can be evaluated (docs/SHIELD.md, "Limits")."""
    V = np.zeros(6)
    return _clip(V, lb, ub)


@njit(cache=True, error_model="numpy")
def _start_candidate(V0, lb, ub, G, g, blk, ks, tol):
    """The less violating of the clipped reference ``V0`` and the fallback twist, with its
    violation: where the infeasible path starts (so it is never worse than either). A
    ``V0`` that breaks a hard row (index ``>= ks``) is never a candidate (the fallback
    satisfies the hard rows of joint space: they are the rate box, which holds at 0)."""
    viol0 = _violation(V0, G, g, blk)
    Vf = _fallback(lb, ub)
    violf = _violation(Vf, G, g, blk)
    if violf < viol0 or not _hard_ok(V0, G, g, ks, tol):
        return Vf, violf
    return V0.copy(), viol0


@njit(cache=True, error_model="numpy")
def _hard_ok(V, G, g, ks, tol):
    """Whether ``V`` satisfies the hard rows ``G[ks:] V >= g[ks:]`` to ``tol`` (NaN fails)."""
    for i in range(ks, G.shape[0]):
        acc = -g[i]
        for a in range(6):
            acc += G[i, a] * V[a]
        if not acc >= -tol:
            return False
    return True


@njit(cache=True, error_model="numpy")
def _shift_soft(g, shift, ks):
    """``g`` with its first ``ks`` entries (the soft rows) lowered by ``shift`` (a copy)."""
    out = g.copy()
    for i in range(ks):
        out[i] -= shift
    return out


@njit(cache=True, error_model="numpy")
def _final_status(wk):
    if wk[WK_FLAGS] & FLAG_NUMERICAL:
        return NUMERICAL_FAILURE
    if wk[WK_FLAGS] & FLAG_CAP:
        return ITERATION_LIMIT
    return INFEASIBLE


@njit(cache=True, error_model="numpy")
def project(v_ref, lb, ub, G, g, kind, A, q, c, P, p, alpha, gamma, radius, eps2, tol, max_iter, weight, nhard):
    """:func:`project_block` with the :class:`KernelBlock` given field by field, in the
    record's order (``*record``; arrays and scalars cross the Python/numba boundary through
    the dispatcher's fast path, a tuple through its slow generic one, ~5 us), and the
    budget :data:`MAX_SQP_TOTAL` / :data:`MAX_QP_TOTAL`. The last ``nhard`` rows of ``G`` are
    hard (see :func:`project_block`)."""
    blk = KernelBlock(kind, A, q, c, P, p, alpha, gamma, radius, eps2)
    return project_block(v_ref, lb, ub, G, g, blk, tol, max_iter, weight, MAX_SQP_TOTAL, MAX_QP_TOTAL, nhard)


@njit(cache=True, error_model="numpy")
def project_block(v_ref, lb, ub, G, g, blk, tol, max_iter, weight, max_sqp_total, max_qp_total, nhard=0):
    """``min ||V - v_ref||^2`` under the linear rows, the block and the box.

    The last ``nhard`` linear rows are *hard*: like the box, the infeasible path never
    relaxes them (no slack, no shift), and no candidate that breaks them is returned. They
    must be satisfiable together with the box at ``V = 0`` (the fallback); the joint-space
    filter's rate rows are (:mod:`safety.joint`). ``nhard = 0`` is the camera-space problem,
    computed exactly as before.

    Returns ``(V, feasible, slack, iterations, kkt, max_violation, multipliers (kl+m),
    box_multipliers (12), status, qp_iterations)``; see :func:`safety.solver.project` for
    the semantics. ``feasible`` is True only if the returned twist's violation, recomputed
    (NaN-safe) at the clipped twist, is ``<= tol``. Every solve of the call draws on one
    budget of ``max_sqp_total`` SQP and ``max_qp_total`` active-set iterations.
    """
    kl = G.shape[0]
    ks = kl - nhard
    m = block_count(blk)
    max_qp = 100
    wk = np.zeros(5, dtype=np.int64)
    wk[WK_SQP_CAP] = max_sqp_total
    wk[WK_QP_CAP] = max_qp_total
    V0 = np.empty(6)
    for a in range(6):
        V0[a] = min(max(v_ref[a], lb[a]), ub[a])
    # Every constraint value at the clipped reference: the fast-path test, and the data
    # check. A non-finite coefficient that a constraint uses always makes its value at V0
    # non-finite (inf * 0 is NaN, inf * x is inf), so only then is the data scanned
    # (data_finite names the array); finite values from finite data that overflow leave
    # the data check clean and go to the NaN-safe solve.
    ok = True
    bad = not (np.isfinite(blk.gamma) and np.isfinite(blk.radius) and np.isfinite(blk.eps2))
    for i in range(kl):
        acc = -g[i]
        for a in range(6):
            acc += G[i, a] * V0[a]
        if not (acc >= 0.0 and acc < _BIG):  # (an overflowing +inf is not "satisfied")
            ok = False
            bad |= not np.isfinite(acc)
    if m > 0:
        f0 = np.empty(m)
        J0 = np.empty((m, 6))
        block_eval(blk, V0, f0, J0)
        for i in range(m):
            if not (f0[i] >= 0.0 and f0[i] < _BIG):
                ok = False
                bad |= not np.isfinite(f0[i])
    if bad and data_finite(G, g, blk) >= 0:
        return (_fallback(lb, ub), False, _BIG, 0, _BIG, _BIG, np.zeros(kl + m), np.zeros(12), BAD_DATA, 0)
    if ok:
        box = np.zeros(12)
        for a in range(6):
            d = 2.0 * (V0[a] - v_ref[a])
            if d > 0.0:
                box[a] = d
            else:
                box[6 + a] = -d
        return V0, True, 0.0, 0, 0.0, 0.0, np.zeros(kl + m), box, OPTIMAL, 0
    no_guess = np.zeros(1, dtype=np.int64)
    if m == 0:
        feas, z, lam, kkt, total = linear_qp(v_ref, lb, ub, G, g, V0, False, weight, max_qp, wk, ks)
        if feas:
            V = _clip(z, lb, ub)
            viol = _violation(V, G, g, blk)
            if viol <= tol:
                return (V, True, 0.0, total, kkt, viol, lam[:kl].copy(), lam[kl:kl + 12].copy(), OPTIMAL,
                        wk[WK_QP])
        V1, viol1 = _start_candidate(V0, lb, ub, G, g, blk, ks, tol)
        # phase 1: the slack QP (its x is used even if the final check rejects it: that
        # problem is always feasible, a rejection is rounding in its ill-conditioned rows)
        feas, z, lam, kkt, iters = linear_qp(v_ref, lb, ub, G, g, V0, True, weight, max_qp, wk, ks)
        total += iters
        t1 = viol1
        if _finite(z):
            Vs = _clip(z, lb, ub)
            vs = _violation(Vs, G, g, blk)
            if vs < viol1 and _hard_ok(Vs, G, g, ks, tol):
                V1, viol1 = Vs, vs
            t1 = max(z[6], 0.0)
        lam_out = lam[:kl].copy()
        box_out = lam[kl:kl + 12].copy()
        return _finish(v_ref, lb, ub, G, g, blk, tol, max_iter, weight, max_qp, V1, t1, viol1, total, lam_out,
                       box_out, wk, ks)
    status, z, lam, iters, kkt, guess, ng, lam_nl = sqp(
        v_ref, lb, ub, G, g, blk, tol, max_iter, 0.0, V0, np.zeros(m), no_guess, -1, max_qp, 0.0, wk, ks)
    total = iters
    if status == CONVERGED:
        V = _clip(z, lb, ub)
        viol = _violation(V, G, g, blk)
        if viol <= tol:
            return (V, True, 0.0, total, kkt, viol, lam[:kl + m].copy(), lam[kl + m:kl + m + 12].copy(), OPTIMAL,
                    wk[WK_QP])
        status = NUMERICAL  # converged to tol but not after clipping: treat as a failed solve
    # phase 1: the slack problem; V1 is the least violating of the twists it visits, the
    # clipped reference and the fallback, t1 its estimate of the least achievable violation
    V1, viol1 = _start_candidate(V0, lb, ub, G, g, blk, ks, tol)
    t1 = viol1
    lam_out = np.zeros(kl + m)
    box_out = np.zeros(12)
    for attempt in range(2):
        if attempt == 0:
            if status != QP_INFEASIBLE:
                continue
            # the slack SQP would retrace the failed solve's iterates (t stays at its lower
            # bound while the linearisations are feasible): start it where that one stopped
            status, z, lam, iters, kkt, guess, ng, lam_nl = sqp(
                v_ref, lb, ub, G, g, blk, tol, max_iter, weight, z, lam_nl, guess, ng, max_qp, 0.0, wk, ks)
        else:
            status, z, lam, iters, kkt, guess, ng, lam_nl = sqp(
                v_ref, lb, ub, G, g, blk, tol, max_iter, weight, V0, np.zeros(m), no_guess, -1, max_qp, 0.0, wk,
                ks)
        total += iters
        if _finite(z):
            Vs = _clip(z, lb, ub)
            vs = _violation(Vs, G, g, blk)
            if vs < viol1 and _hard_ok(Vs, G, g, ks, tol):
                V1, viol1 = Vs, vs
                lam_out = lam[:kl + m].copy()
                box_out = lam[kl + m:kl + m + 12].copy()
            if status == CONVERGED:
                t1 = max(z[6], 0.0)
                break
            t1 = min(t1, max(z[6], 0.0))
    return _finish(v_ref, lb, ub, G, g, blk, tol, max_iter, weight, max_qp, V1, t1, viol1, total, lam_out, box_out,
                   wk, ks)


@njit(cache=True, error_model="numpy")
def _finish(v_ref, lb, ub, G, g, blk, tol, max_iter, weight, max_qp, V1, t1, viol1, total, lam_out, box_out, wk,
            ks):
    """Phase 2 and the flagged result of the infeasible path (see :func:`project`)."""
    if not viol1 < _BIG:  # no candidate could be evaluated: the documented fallback
        wk[WK_FLAGS] |= FLAG_NUMERICAL
        return (_fallback(lb, ub), False, _BIG, total, _BIG, _BIG, lam_out, box_out, FALLBACK, wk[WK_QP])
    # The reason reported is phase 2's: phase 1 only estimates t* and its solves may stop
    # short by design, but a relaxed solve that stopped short (cap, NaN) may have been
    # taken for an infeasible level, so the answer is then not certified least-violating.
    wk[WK_FLAGS] = 0
    ok, V, lam, box, kkt, iters, shift = _phase2(v_ref, lb, ub, G, g, blk, tol, max_iter, weight, max_qp, V1, t1,
                                               viol1, wk, ks)
    total += iters
    if ok:
        viol = _violation(V, G, g, blk)
        if not viol < _BIG:  # (cannot happen for a converged relaxed solve)
            return V1, False, viol1, total, _BIG, viol1, lam_out, box_out, NUMERICAL_FAILURE, wk[WK_QP]
        # a relaxation within the tolerance is a solution of the original problem
        if viol <= tol and shift <= tol:
            return V, True, viol, total, kkt, viol, lam, box, OPTIMAL, wk[WK_QP]
        return V, False, viol, total, kkt, viol, lam, box, _final_status(wk), wk[WK_QP]
    status = _final_status(wk)
    if status == INFEASIBLE:  # no relaxed solve converged, not even at the achievable level
        status = ITERATION_LIMIT  # viol1: they stopped at their own SQP cap (max_iter)
    return V1, False, viol1, total, _BIG, viol1, lam_out, box_out, status, wk[WK_QP]


@njit(cache=True, error_model="numpy")
def _relaxed(v_ref, lb, ub, G, g, blk, tol, max_iter, weight, max_qp, V1, shift, wk, ks):
    """The problem with every certificate relaxed to ``f_j + shift >= 0``, from ``V1``.

    Returns ``(converged, V, multipliers, box_multipliers, kkt, iterations)``."""
    kl = G.shape[0]
    m = block_count(blk)
    if m == 0:
        feas, z, lam, kkt, iters = linear_qp(v_ref, lb, ub, G, _shift_soft(g, shift, ks), V1, False, weight, max_qp,
                                             wk, ks)
        return feas, _clip(z, lb, ub), lam[:kl].copy(), lam[kl:kl + 12].copy(), kkt, iters
    status, z, lam, iters, kkt, guess, ng, lam_nl = sqp(
        v_ref, lb, ub, G, g, blk, tol, max_iter, 0.0,
        V1, np.zeros(m), np.zeros(1, dtype=np.int64), -1, max_qp, shift, wk, ks)
    return status == CONVERGED, _clip(z, lb, ub), lam[:kl + m].copy(), lam[kl + m:kl + m + 12].copy(), kkt, iters


@njit(cache=True, error_model="numpy")
def _near_level(hi, tol):
    """The near probe's level: just inside one stopping tolerance (``1e-6 hi + tol``) below ``hi``."""
    return hi - 0.999 * (1e-6 * hi + tol)


@njit(cache=True, error_model="numpy")
def _phase2(v_ref, lb, ub, G, g, blk, tol, max_iter, weight, max_qp, V1, t1, viol1, wk, ks):
    """Second phase of the infeasible path: the closest twist to ``v_ref`` whose violation is
    the least achievable one, ``t*``, to ``1e-6`` relative plus ``2 tol``.

    The relaxed problem (:func:`_relaxed`, every certificate ``f_j + s >= 0``) is well
    conditioned and feasible exactly when ``s >= t*``. ``viol1`` (the violation of the
    phase-1 twist ``V1``) is always achievable; the slack problem's ``t1`` estimates ``t*``
    (it can miss it either way: rounding in its ill-conditioned rows, or an unconverged
    solve; it overshoots by ``O(1/W)``). So: solve at ``t1``; if that works, probe one
    stopping tolerance below it (a failure there ends the search: the usual case), then at
    the convexity bound (see the code); then bisect ``s`` between the largest level that
    failed and the smallest that worked (``viol1`` if nothing else did), at most 40 halvings
    and never past the projection's budget ``wk``.

    Returns ``(ok, V, multipliers, box_multipliers, kkt, iterations, shift)``; ``ok`` is
    False (and ``V = V1``) only if no relaxed problem could be solved.
    """
    total = 0
    lo = 0.0
    found = False
    hi = 0.0
    bV = V1
    blam = np.zeros(G.shape[0] + block_count(blk))
    bbox = np.zeros(12)
    bkkt = _BIG
    if t1 < viol1:
        s = t1 * (1.0 + 1e-9) + tol
        ok, V, lam, box, kkt, iters = _relaxed(v_ref, lb, ub, G, g, blk, tol, max_iter, weight, max_qp, V1, s, wk, ks)
        total += iters
        if ok:
            found = True
            hi = s
            bV, blam, bbox, bkkt = V, lam, box, kkt
            # Near probe: one step of the stopping tolerance below hi. The slack problem's t1
            # is almost always t* to within that tolerance (measured on the benchmark's
            # infeasible problems), and then this one failed solve closes the bracket, where
            # the bisection below would spend 10-20 failed solves climbing to hi from the
            # convexity bound. It starts at hi's solution with a short SQP budget
            # (_NEAR_ITER): a level this close to a feasible one is solved in a few steps if
            # feasible, and taking it for infeasible when it is not costs at most the
            # stopping tolerance, the precision the search promises anyway. If it is
            # feasible, hi moves down to it and the search goes on as before.
            s = _near_level(hi, tol)
            if s > 0.0:
                ok, V, lam, box, kkt, iters = _relaxed(v_ref, lb, ub, G, g, blk, tol, min(max_iter, _NEAR_ITER),
                                                       weight, max_qp, bV, s, wk, ks)
                total += iters
                if not ok:
                    return True, bV, blam, bbox, bkkt, total, hi
                hi = s
                bV, blam, bbox, bkkt = V, lam, box, kkt
            # Lower probe. D(s), the least squared distance at violation level s, is convex
            # and the slack optimum has subgradient -2 W t1 there, so
            # t1 - t* <= (D(t*) - D(t1)) / (2 W t1) <= Dmax / (2 W t1), Dmax the largest
            # squared distance from v_ref to the box (exact if phase 1 converged; the probe
            # is verified by a solve either way).
            dmax = 0.0
            for a in range(6):
                dmax += max((v_ref[a] - lb[a]) ** 2, (ub[a] - v_ref[a]) ** 2)
            s = t1 - max(dmax / (2.0 * weight * t1), 1e-6 * t1) - tol if t1 > 0.0 else 0.0
            if not s > 0.0:
                s = 0.0
            ok, V, lam, box, kkt, iters = _relaxed(v_ref, lb, ub, G, g, blk, tol, max_iter, weight, max_qp, V1, s,
                                                   wk, ks)
            total += iters
            if not ok:
                lo = s
            else:  # the bound did not hold (phase 1 unconverged): search below it
                hi = s
                bV, blam, bbox, bkkt = V, lam, box, kkt
        else:
            lo = s
    if not found:
        s = viol1 * (1.0 + 1e-9) + tol
        ok, V, lam, box, kkt, iters = _relaxed(v_ref, lb, ub, G, g, blk, tol, max_iter, weight, max_qp, V1, s, wk, ks)
        total += iters
        if not ok:
            return False, V1, blam, bbox, _BIG, total, s
        hi = s
        bV, blam, bbox, bkkt = V, lam, box, kkt
    for it in range(40):
        if not hi - lo > 1e-6 * hi + tol:
            break
        if wk[WK_SQP] >= wk[WK_SQP_CAP] or wk[WK_QP] >= wk[WK_QP_CAP]:
            wk[WK_FLAGS] |= FLAG_CAP
            break
        mid = 0.5 * (lo + hi)
        if it == 0 and _near_level(hi, tol) > mid:  # first, the near probe again (see above)
            mid = _near_level(hi, tol)
            ok, V, lam, box, kkt, iters = _relaxed(v_ref, lb, ub, G, g, blk, tol, min(max_iter, _NEAR_ITER), weight,
                                                   max_qp, bV, mid, wk, ks)
        else:
            ok, V, lam, box, kkt, iters = _relaxed(v_ref, lb, ub, G, g, blk, tol, max_iter, weight, max_qp, V1, mid,
                                                   wk, ks)
        total += iters
        if ok:
            hi = mid
            bV, blam, bbox, bkkt = V, lam, box, kkt
        else:
            lo = mid
    return True, bV, blam, bbox, bkkt, total, hi


@njit(cache=True, error_model="numpy")
def _clip(z, lb, ub):
    V = np.empty(6)
    for a in range(6):
        V[a] = min(max(z[a], lb[a]), ub[a])
    return V


@njit(cache=True, error_model="numpy")
def _finite(z):
    for a in range(z.shape[0]):
        if not np.isfinite(z[a]):
            return False
    return True
