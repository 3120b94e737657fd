"""Compiled per-step arithmetic of the joint-space shield (numba; see :mod:`safety.joint`).

Two loops that numpy spends most of a control step's budget on in call overhead (tiny
arrays): the arm barrier rows with the exact "cannot bind in the rate box" pruning
(:func:`arm_rows`) and the change of variables ``y = R qd`` (:func:`joint_map`). They compute
exactly what the documented numpy functions of :mod:`safety.joint` compute
(:func:`~safety.joint.joint_limit_rows`, :func:`~safety.joint.singularity_row`,
:func:`~safety.joint.collision_terms` with :mod:`ibvs_geometry.capsule`'s closest point,
:func:`~safety.joint.never_binding`, :class:`~safety.joint.JointMap`);
``tests/test_safety_joint.py`` checks that they agree.
"""

from __future__ import annotations

import numpy as np
from numba import njit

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
