"""Compiled per-step arithmetic of the joint-space shield (numba; see :mod:`safety.joint`).

What numpy spends most of a control step's budget on in call overhead (tiny arrays):

* the arm barrier rows with the exact "cannot bind in the rate box" pruning (:func:`arm_rows`)
  and the change of variables ``y = R qd`` (:func:`joint_map`), the documented numpy
  functions of :mod:`safety.joint` (:func:`~safety.joint.joint_limit_rows`,
  :func:`~safety.joint.singularity_row`, :func:`~safety.joint.collision_terms` with
  :mod:`ibvs_geometry.capsule`'s closest point, :func:`~safety.joint.never_binding`,
  :class:`~safety.joint.JointMap`);
* ``prcbc_robust``'s certificate and FoV rows (:func:`robust_certificate`, the formulas of
  :func:`safety.barriers.robust_coefficients` and :func:`safety.barriers.fov_rows`), the
  problem on ``y`` (:func:`joint_problem`) and the answer's bookkeeping (:func:`joint_answer`).

``tests/test_safety_joint.py`` and ``tests/test_safety_joint_compiled.py`` check that they
agree with the definitions (to rounding: numpy's BLAS products fuse multiply-adds that these
loops do not).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from safety._kernels import KernelBlock, block_count, block_eval
from safety._metric_kernels import box_rows

#: Family codes of :func:`arm_rows` (index into ``ARM_FAMILIES``).
ARM_FAMILIES = ("joint_limit", "singularity", "collision")


@njit(cache=True, error_model="numpy")
def _keep(G, g, k, qd_max):
    """Whether row ``k`` of ``G qd >= g`` can bind somewhere in ``|qd| <= qd_max`` (else it is dropped)."""
    s = 0.0
    for j in range(6):
        s += abs(G[k, j]) * qd_max[j]
    return not (g[k] <= -s - 1e-12 * (1.0 + abs(g[k])))


@njit(cache=True, error_model="numpy")
def _pair_normal(a, b, c, li, s, n):
    """Closest point ``p = a + t (b - a)`` of capsule ``li``'s segment to centre ``s`` (the formula of
    :func:`ibvs_geometry.capsule.segment_point_closest`); writes ``n = (c - p) / d`` into ``n``
    (orthogonal to the segment when ``d = 0``, as :func:`safety.joint.collision_terms`); returns
    ``(t, d)``."""
    u0 = b[li, 0] - a[li, 0]
    u1 = b[li, 1] - a[li, 1]
    u2 = b[li, 2] - a[li, 2]
    uu = u0 * u0 + u1 * u1 + u2 * u2
    w0 = c[s, 0] - a[li, 0]
    w1 = c[s, 1] - a[li, 1]
    w2 = c[s, 2] - a[li, 2]
    t = (w0 * u0 + w1 * u1 + w2 * u2) / uu if uu > 0.0 else 0.0
    t = min(max(t, 0.0), 1.0)
    n[0] = w0 - t * u0
    n[1] = w1 - t * u1
    n[2] = w2 - t * u2
    d = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    if d > 1e-12:
        for r in range(3):
            n[r] /= d
        return t, d
    e = np.zeros(3)
    if uu > 0.0:
        e[np.argmin(np.array([abs(u0), abs(u1), abs(u2)]))] = 1.0
    else:
        e[2] = 1.0
    eu = e[0] * u0 + e[1] * u1 + e[2] * u2
    den = max(uu, 1e-300)
    n[0] = e[0] - u0 * eu / den
    n[1] = e[1] - u1 * eu / den
    n[2] = e[2] - u2 * eu / den
    nn = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    for r in range(3):
        n[r] /= nn
    return t, d


@njit(cache=True, error_model="numpy")
def arm_rows(q, q_min, q_max, qd_max, sigma, grad, use_sing, a, b, rad, Ja, Jb, c, cv, R, present,
             gq, mq, gs, floor, gc, mc):
    """The kept arm rows ``G qd >= g`` and their family codes (0 joint limit, 1 singularity, 2
    collision), in the order of :func:`safety.joint.joint_limit_rows` (6 lower, 6 upper), the
    singularity row (``use_sing``), the collision pairs (capsule-major over present spheres);
    rows that hold everywhere in the rate box are dropped."""
    L = a.shape[0]
    M = c.shape[0]
    nmax = 13 + L * M
    G = np.zeros((nmax, 6))
    g = np.zeros(nmax)
    fam = np.zeros(nmax, dtype=np.int64)
    k = 0
    for side in range(2):
        for i in range(6):
            G[k, i] = 1.0 if side == 0 else -1.0
            h = (q[i] - q_min[i] - mq) if side == 0 else (q_max[i] - mq - q[i])
            g[k] = -gq * h
            fam[k] = 0
            if _keep(G, g, k, qd_max):
                k += 1
            else:
                G[k, i] = 0.0
    if use_sing:
        for j in range(6):
            G[k, j] = grad[j]
        g[k] = -gs * (sigma - floor)
        fam[k] = 1
        if _keep(G, g, k, qd_max):
            k += 1
    n = np.empty(3)
    for li in range(L):
        for s in range(M):
            if not present[s]:
                continue
            t, d = _pair_normal(a, b, c, li, s, n)
            drift = 0.0
            for r in range(3):
                drift += n[r] * cv[s, r]
            for j in range(6):
                acc = 0.0
                for r in range(3):
                    acc += n[r] * ((1.0 - t) * Ja[li, r, j] + t * Jb[li, r, j])
                G[k, j] = -acc
            h = d - rad[li] - R[s] - mc
            g[k] = -gc * h - drift
            fam[k] = 2
            if _keep(G, g, k, qd_max):
                k += 1
    return G[:k].copy(), g[:k].copy(), fam[:k].copy()


@njit(cache=True, error_model="numpy")
def joint_map(J, mu, qd_max):
    """``(R, Rinv, T, y_bound, ok)`` of :class:`safety.joint.JointMap`: ``R^T R = J^T J + mu I``
    (``R`` upper triangular), ``Rinv = R^-1``, ``T = J R^-1``, ``y_bound = |R| qd_max (1 +
    1e-9) + 1e-12``; ``ok`` False if the Cholesky factorisation fails."""
    H = J.T @ J
    for i in range(6):
        H[i, i] += mu
    Lc = np.zeros((6, 6))
    ok = True
    for j in range(6):
        s = H[j, j]
        for p in range(j):
            s -= Lc[j, p] * Lc[j, p]
        if not s > 0.0:
            ok = False
            s = 1.0
        d = np.sqrt(s)
        Lc[j, j] = d
        for i in range(j + 1, 6):
            s2 = H[i, j]
            for p in range(j):
                s2 -= Lc[i, p] * Lc[j, p]
            Lc[i, j] = s2 / d
    R = Lc.T.copy()
    # R^-1 by back substitution (upper triangular)
    Rinv = np.zeros((6, 6))
    for col in range(6):
        for i in range(col, -1, -1):
            s = 1.0 if i == col else 0.0
            for p in range(i + 1, col + 1):
                s -= R[i, p] * Rinv[p, col]
            Rinv[i, col] = s / R[i, i]
    T = J @ Rinv
    yb = np.empty(6)
    for i in range(6):
        acc = 0.0
        for j in range(6):
            acc += abs(R[i, j]) * qd_max[j]
        yb[i] = acc * (1.0 + 1e-9) + 1e-12
    return R, Rinv, T, yb, ok


@njit(cache=True, error_model="numpy")
def _interaction(pts, zs):
    """``L``, ``dL/dx``, ``dL/dy`` ``(n, 2, 6)`` at the points ``pts (n, 2)``, depths ``zs``: the
    formulas of :func:`ibvs_geometry.point_interaction_matrix` and
    :func:`ibvs_geometry.interaction_matrix_gradients`."""
    n = pts.shape[0]
    L = np.zeros((n, 2, 6))
    dx = np.zeros((n, 2, 6))
    dy = np.zeros((n, 2, 6))
    for i in range(n):
        x = pts[i, 0]
        y = pts[i, 1]
        iz = 1.0 / zs[i]
        L[i, 0, 0] = -iz
        L[i, 0, 2] = x * iz
        L[i, 0, 3] = x * y
        L[i, 0, 4] = -(1.0 + x * x)
        L[i, 0, 5] = y
        L[i, 1, 1] = -iz
        L[i, 1, 2] = y * iz
        L[i, 1, 3] = 1.0 + y * y
        L[i, 1, 4] = -x * y
        L[i, 1, 5] = -x
        dx[i, 0, 2] = iz
        dx[i, 0, 3] = y
        dx[i, 0, 4] = -2.0 * x
        dx[i, 1, 4] = -y
        dx[i, 1, 5] = -1.0
        dy[i, 0, 3] = x
        dy[i, 0, 5] = 1.0
        dy[i, 1, 2] = iz
        dy[i, 1, 3] = 2.0 * y
        dy[i, 1, 4] = -x
    return L, dx, dy


@njit(cache=True, error_model="numpy")
def _robust_pair(i, o, k, j, pts, L, dx, dy, Rn, Lr, a0, l0, gradR, JLr, general, gamma, q, c0, Mc, n):
    """Pair ``j`` (feature ``i``, obstacle ``k`` at point ``o``) of :func:`robust_certificate`:
    ``q[j]``, ``c0[j]``, ``Mc[j]``, ``n[j]`` (``Mc``, ``n`` zero on entry)."""
    R_n = Rn[k]
    R2 = 2.0 * R_n
    ds0 = pts[i, 0] - pts[o, 0]
    ds1 = pts[i, 1] - pts[o, 1]
    # the CBC row (_cbc_from_terms): q = 2 Ds^T DL - 2 R_n L_r, c0 = -g
    h = (ds0 * ds0 + ds1 * ds1) - R_n * R_n
    for c in range(6):
        q[j, c] = 2.0 * (ds0 * (L[i, 0, c] - L[o, 0, c]) + ds1 * (L[i, 1, c] - L[o, 1, c])) - R2 * Lr[k, c]
    c0[j] = -((-gamma * h - 2.0 * (ds0 * a0[k, 0] + ds1 * a0[k, 1])) + R2 * l0[k])
    for r in range(2):
        for c in range(6):
            DL2 = 2.0 * (L[i, r, c] - L[o, r, c])
            dr = dx if r == 0 else dy  # rows of K = J(V)^T Ds: Ds^T dLdx V, Ds^T dLdy V
            Ki = ds0 * dr[i, 0, c] + ds1 * dr[i, 1, c]
            Ko = ds0 * dr[o, 0, c] + ds1 * dr[o, 1, c]
            Mc[j, 2, r, c] = dx[i, r, c]
            Mc[j, 2, 2 + r, c] = dy[i, r, c]
            Mc[j, 3, r, c] = dx[o, r, c]
            Mc[j, 3, 2 + r, c] = dy[o, r, c]
            Mc[j, 0, r, c] = DL2 + 2.0 * Ki
            mo = -DL2 - 2.0 * Ko
            if general[k]:
                mo = (mo - R2 * JLr[k, r, c]) - 2.0 * (gradR[k, r] * Lr[k, c])
            Mc[j, 1, r, c] = mo
    if not general[k]:  # grad R_n = 0 and the disc's J_r has two entries
        Mc[j, 1, 0, 4] -= R2 * JLr[k, 0, 4]
        Mc[j, 1, 1, 3] -= R2 * JLr[k, 1, 3]
    Mc[j, 4, 0, 3] = 1.0  # (wx, wy)
    Mc[j, 4, 1, 4] = 1.0
    for r in range(2):
        ds = ds0 if r == 0 else ds1
        gd = (2.0 * gamma) * ds
        n[j, 0, r] = 2.0 * a0[k, r] + gd
        n[j, 1, r] = -2.0 * a0[k, r] - gd
        if general[k]:
            n[j, 1, r] -= 2.0 * (l0[k] + gamma * R_n) * gradR[k, r]


@njit(cache=True, error_model="numpy")
def robust_certificate(pts, zs, m, Rn, Lr, a0, l0, gradR, JLr, general, gamma, r1, r12, r13, fov, bounds, shift):
    """The robust certificate of :func:`safety.barriers.robust_coefficients` and the FoV rows of
    :func:`safety.barriers.fov_rows`, by the same formulas in the same order of operations.

    ``pts (m + M, 2)``, ``zs (m + M,)``: the features then the obstacle centres (the state's
    stacked layout); per obstacle ``k``, what :func:`safety.barriers.robust_obstacle_data`
    returns: ``Rn[k]``, ``Lr[k] (6,)``, ``a0[k] (2,)``, ``l0[k]``, ``gradR[k] (2,)``,
    ``JLr[k] (2, 6)`` and ``general[k]`` (False: the disc or capped form, where ``grad R_n =
    0`` and ``J_r`` has the two disc entries only). ``r12 = r1^2``, ``r13 = r1^3`` (computed
    by the caller as the numpy path does). Returns ``(q (M m, 6), c0, Mc (M m, 5, 4, 6),
    n (M m, 5, 4), alpha (M m, 5), G_fov (4 m, 6), g_fov)`` (pairs obstacle-major); the
    FoV rows are empty unless ``fov``.
    """
    M = pts.shape[0] - m
    L, dx, dy = _interaction(pts, zs)
    P = M * m
    q = np.empty((P, 6))
    c0 = np.empty(P)
    Mc = np.zeros((P, 5, 4, 6))
    n = np.zeros((P, 5, 4))
    alpha = np.empty((P, 5))
    s6 = np.sqrt(6.0)
    for k in range(M):
        for i in range(m):
            j = k * m + i
            _robust_pair(i, m + k, k, j, pts, L, dx, dy, Rn, Lr, a0, l0, gradR, JLr, general, gamma, q, c0, Mc, n)
            ds0 = pts[i, 0] - pts[m + k, 0]
            ds1 = pts[i, 1] - pts[m + k, 1]
            alpha[j, 0] = r1
            alpha[j, 1] = r1
            alpha[j, 2] = 4.0 * r12
            alpha[j, 3] = 4.0 * r12
            alpha[j, 4] = s6 * (2.0 * r12 * np.sqrt(ds0 * ds0 + ds1 * ds1) + 4.0 * r13)
    nf = 4 * m if fov else 0
    Gf = np.empty((nf, 6))
    gf = np.empty(nf)
    if fov:  # _fov_arrays: -L_x, L_x, -L_y, L_y per feature
        for i in range(m):
            for c in range(6):
                Gf[4 * i, c] = -L[i, 0, c]
                Gf[4 * i + 1, c] = L[i, 0, c]
                Gf[4 * i + 2, c] = -L[i, 1, c]
                Gf[4 * i + 3, c] = L[i, 1, c]
            x = pts[i, 0]
            y = pts[i, 1]
            gf[4 * i] = -gamma * ((bounds[1] - x) - shift)
            gf[4 * i + 1] = -gamma * ((x - bounds[0]) - shift)
            gf[4 * i + 2] = -gamma * ((bounds[3] - y) - shift)
            gf[4 * i + 3] = -gamma * ((y - bounds[2]) - shift)
    return q, c0, Mc, n, alpha, Gf, gf


@njit(cache=True, error_model="numpy")
def _times(X, T, out, row0):
    """``out[row0 + i] = X[i] T`` for the rows of ``X (k, 6)`` (``T (6, 6)``)."""
    for i in range(X.shape[0]):
        for c in range(6):
            acc = 0.0
            for p in range(6):
                acc += X[i, p] * T[p, c]
            out[row0 + i, c] = acc


@njit(cache=True, error_model="numpy")
def joint_problem(J, mu, qd_max, v_ref, Gv, gv, Gq, gq, Bq, BM):
    """The solver's data of the joint-space step in ``y = R qd`` (:mod:`safety.joint`).

    :func:`joint_map`, then ``Gy = [Gv T; Gq R^-1; R^-1; -R^-1]``, ``gy = [gv; gq; -qd_max;
    -qd_max]`` (the image rows, the arm rows, the 12 hard rate rows), ``y_ref = R^-T J^T
    v_ref``, and the linear parts of a norm-sum block on ``y``: ``Bq T`` and ``BM T`` (``Bq
    (n, 6)``, ``BM (n, K, 4, 6)``; empty for other blocks). Returns ``(Rinv, T, y_bound, ok,
    Gy, gy, y_ref, Bq_y, BM_y)``."""
    R, Rinv, T, yb, ok = joint_map(J, mu, qd_max)
    nv = Gv.shape[0]
    nq = Gq.shape[0]
    Gy = np.empty((nv + nq + 12, 6))
    gy = np.empty(nv + nq + 12)
    _times(Gv, T, Gy, 0)
    _times(Gq, Rinv, Gy, nv)
    for i in range(nv):
        gy[i] = gv[i]
    for i in range(nq):
        gy[nv + i] = gq[i]
    box_rows(Rinv, qd_max, Gy, gy, nv + nq)
    w = np.zeros(6)  # J^T v_ref, then R^-T (J^T v_ref)
    for c in range(6):
        for p in range(6):
            w[c] += J[p, c] * v_ref[p]
    y_ref = np.zeros(6)
    for c in range(6):
        for p in range(6):
            y_ref[c] += Rinv[p, c] * w[p]
    Bq_y = np.empty((Bq.shape[0], 6))
    _times(Bq, T, Bq_y, 0)
    BM_y = np.empty(BM.shape)
    flat = BM.reshape(-1, 6)
    _times(flat, T, BM_y.reshape(-1, 6), 0)
    return Rinv, T, yb, ok, Gy, gy, y_ref, Bq_y, BM_y


@njit(cache=True, error_model="numpy")
def joint_answer(y, y_ref, Rinv, J, qd_max, mult, codes_v, codes_q, fam_arm0, fam_rate, feasible, Gy, gy, tol,
                 kind, A, q, c, P, p, alpha, gamma, radius, eps2):
    """What :meth:`safety.filter.SafetyFilter.project_joint` reports from the solver's ``y``:
    ``(qd, twist, present, unchanged)`` with ``qd = clip(R^-1 y, -qd_max, qd_max)`` (rounding
    only: the rate rows hold), ``twist = J qd``, ``present[f]`` True for every family ``f``
    with a row active (positive multiplier in ``mult``, rows ``Gy`` then the block's) or, when
    not ``feasible``, violated by more than ``tol``; the rows' families are ``codes_v`` (image
    rows), ``codes_q + fam_arm0`` (arm rows), ``fam_rate`` (the 12 rate rows) and 0, the
    occlusion family (the block's). ``unchanged``: ``y == y_ref`` exactly. The block is the
    :class:`~safety._kernels.KernelBlock` given field by field (``*record``: a tuple argument
    takes the dispatcher's slow path, see :func:`safety._kernels.project`)."""
    blk = KernelBlock(kind, A, q, c, P, p, alpha, gamma, radius, eps2)
    qd = np.empty(6)
    for i in range(6):
        acc = 0.0
        for p in range(6):
            acc += Rinv[i, p] * y[p]
        qd[i] = min(max(acc, -qd_max[i]), qd_max[i])
    twist = np.zeros(6)
    for i in range(6):
        for p in range(6):
            twist[i] += J[i, p] * qd[p]
    n_lin = Gy.shape[0]
    nv = codes_v.shape[0]
    nq = codes_q.shape[0]
    m_blk = block_count(blk)
    f = np.zeros(m_blk)
    if not feasible and m_blk > 0:
        block_eval(blk, y, f, np.empty((m_blk, 6)))
    present = np.zeros(6, dtype=np.bool_)
    for i in range(n_lin + m_blk):
        hit = mult[i] > 0.0
        if not hit and not feasible:  # violated rows too (a feasible answer violates none by more than tol)
            if i < n_lin:
                r = 0.0
                for p in range(6):
                    r += Gy[i, p] * y[p]
                r -= gy[i]
            else:
                r = f[i - n_lin]
            hit = r < -tol
        if hit:
            if i < nv:
                present[codes_v[i]] = True
            elif i < nv + nq:
                present[codes_q[i - nv] + fam_arm0] = True
            elif i < n_lin:
                present[fam_rate] = True
            else:
                present[0] = True
    unchanged = True
    for i in range(6):
        unchanged = unchanged and y[i] == y_ref[i]
    return qd, twist, present, unchanged
