"""Compiled kernels of the image metric (:mod:`safety.metric`), for the single and the batched shield.

:func:`metric_map` builds ``W`` of ``metric="image"`` from the features and depths and its
change of variables (``C``, ``T = C^-1`` and the redundant box on ``y``), the arithmetic of
:func:`safety.metric.image_metric` and :class:`safety.metric.MetricMap` written as loops
(tested against them). :func:`metric_problem` maps one problem's data to ``y = C V``: the
linear rows ``G T`` followed by the 12 hard box rows, the kernel block's ``A -> T^T A T``,
``q -> q T``, ``P -> P T`` (every block kind is linear in ``V`` through these arrays), and
``y_ref = C v_ref``. :func:`metric_problems` does the same for many ragged problems by
calling the same helpers, so a batched problem's data are bit-identical to the single
path's.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def _gram(F, Z, v_max):
    """``(K, ok)``: ``K = (L N)^T (L N)`` of the point interaction matrices (rows ``[-1/Z, 0,
    x/Z, x y, -(1 + x^2), y]`` and ``[0, -1/Z, y/Z, 1 + y^2, -x y, -x]``), ``ok`` False on a
    non-finite datum or a depth ``<= 0``."""
    K = np.zeros((6, 6))
    row = np.empty(6)
    for i in range(F.shape[0]):
        x = F[i, 0]
        y = F[i, 1]
        z = Z[i]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)) or z <= 0.0:
            return K, False
        iz = 1.0 / z
        for r in range(2):
            if r == 0:
                row[0], row[1], row[2], row[3], row[4], row[5] = -iz, 0.0, x * iz, x * y, -(1.0 + x * x), y
            else:
                row[0], row[1], row[2], row[3], row[4], row[5] = 0.0, -iz, y * iz, 1.0 + y * y, -x * y, -x
            for a in range(6):
                row[a] *= v_max[a]
            for a in range(6):
                for b in range(6):
                    K[a, b] += row[a] * row[b]
    return K, True


@njit(cache=True, error_model="numpy")
def _cholesky_upper(W):
    """``(C, ok)`` with ``C`` upper triangular, ``C^T C = W``."""
    C = np.zeros((6, 6))
    for j in range(6):
        d = W[j, j]
        for k in range(j):
            d -= C[k, j] * C[k, j]
        if not (d > 0.0 and np.isfinite(d)):
            return C, False
        C[j, j] = np.sqrt(d)
        for i in range(j + 1, 6):
            acc = W[j, i]
            for k in range(j):
                acc -= C[k, j] * C[k, i]
            C[j, i] = acc / C[j, j]
    return C, True


@njit(cache=True, error_model="numpy")
def _upper_inverse(C):
    """``C^-1`` of an upper triangular ``C`` by back substitution, column by column."""
    T = np.zeros((6, 6))
    for c in range(6):
        for i in range(5, -1, -1):
            acc = 1.0 if i == c else 0.0
            for k in range(i + 1, 6):
                acc -= C[i, k] * T[k, c]
            T[i, c] = acc / C[i, i]
    return T


@njit(cache=True, error_model="numpy")
def metric_map(F, Z, v_max, weight):
    """``(C, T, y_bound, ok)`` for features ``F (n, 2)`` at depths ``Z (n,)`` (module
    docstring); ``ok`` is False when a datum is not finite or a depth not positive, or the
    factorisation fails (then ``C`` and ``T`` are the identity and ``y_bound = v_max``)."""
    yb = v_max.copy()
    K, ok = _gram(F, Z, v_max)
    if not ok:
        return np.eye(6), np.eye(6), yb, False
    scale = (K[0, 0] + K[1, 1] + K[2, 2] + K[3, 3] + K[4, 4] + K[5, 5]) / 6.0
    W = np.empty((6, 6))
    tr = 0.0
    for a in range(6):
        for b in range(6):
            W[a, b] = ((1.0 if a == b else 0.0) + (weight / scale) * K[a, b]) / (v_max[a] * v_max[b])
        tr += W[a, a]
    s = 6.0 / tr
    for a in range(6):
        for b in range(6):
            W[a, b] *= s
    C, ok = _cholesky_upper(W)
    if not ok:
        return np.eye(6), np.eye(6), yb, False
    for a in range(6):
        acc = 0.0
        for b in range(6):
            acc += abs(C[a, b]) * v_max[b]
        yb[a] = acc * (1.0 + 1e-9)
    return C, _upper_inverse(C), yb, True


@njit(cache=True, error_model="numpy")
def _times(X, r0, r1, T, out, o0):
    """``out[o0 + k] = X[r0 + k] @ T`` for ``k < r1 - r0`` (fixed summation order)."""
    for k in range(r1 - r0):
        for c in range(6):
            acc = 0.0
            for p in range(6):
                acc += X[r0 + k, p] * T[p, c]
            out[o0 + k, c] = acc


@njit(cache=True, error_model="numpy")
def _congruence(A, c0, c1, T, out):
    """``out[k] = T^T A[k] T`` for ``k`` in ``[c0, c1)``, in place of the same index."""
    tmp = np.empty((6, 6))
    for k in range(c0, c1):
        for i in range(6):
            for b in range(6):
                acc = 0.0
                for j in range(6):
                    acc += A[k, i, j] * T[j, b]
                tmp[i, b] = acc
        for a in range(6):
            for b in range(6):
                acc = 0.0
                for i in range(6):
                    acc += T[i, a] * tmp[i, b]
                out[k, a, b] = acc


@njit(cache=True, error_model="numpy")
def box_rows(M, bound, Gy, gy, h):
    """The 12 rows of ``|M y| <= bound`` as ``Gy[h:h + 12] y >= gy[h:h + 12]``: ``M y >=
    -bound`` then ``-M y >= -bound`` (the hard box rows of the image metric and of the
    joint-space rate box, :func:`safety._arm_kernels.joint_problem`)."""
    for i in range(6):
        for c in range(6):
            Gy[h + i, c] = M[i, c]
            Gy[h + 6 + i, c] = -M[i, c]
        gy[h + i] = -bound[i]
        gy[h + 6 + i] = -bound[i]


@njit(cache=True, error_model="numpy")
def _one(v_ref, G, g, r0, r1, T, C, v_max, Gy, gy, o0, y_ref):
    """Rows ``r0:r1`` of ``G`` as ``Gy[o0:]`` (times ``T``), then the 12 hard box rows; ``y_ref = C v_ref``."""
    _times(G, r0, r1, T, Gy, o0)
    for k in range(r1 - r0):
        gy[o0 + k] = g[r0 + k]
    box_rows(T, v_max, Gy, gy, o0 + r1 - r0)
    for a in range(6):
        acc = 0.0
        for b in range(6):
            acc += C[a, b] * v_ref[b]
        y_ref[a] = acc


@njit(cache=True, error_model="numpy")
def metric_problem(v_ref, G, g, T, C, v_max, A, q, P2):
    """One problem in ``y`` (module docstring): ``(y_ref, Gy, gy, A', q', P2')`` with ``P2``
    the block's ``P`` reshaped to ``(-1, 6)`` (reshape the answer back)."""
    r = G.shape[0]
    Gy = np.empty((r + 12, 6))
    gy = np.empty(r + 12)
    y_ref = np.empty(6)
    _one(v_ref, G, g, 0, r, T, C, v_max, Gy, gy, 0, y_ref)
    A2 = np.empty(A.shape)
    _congruence(A, 0, A.shape[0], T, A2)
    q2 = np.empty(q.shape)
    _times(q, 0, q.shape[0], T, q2, 0)
    P3 = np.empty(P2.shape)
    _times(P2, 0, P2.shape[0], T, P3, 0)
    return y_ref, Gy, gy, A2, q2, P3


@njit(cache=True, error_model="numpy")
def metric_problems(V, G, g, row_off, A, q, P2, blk_off, p_rows, T, C, v_max):
    """:func:`metric_problem` for ``n`` ragged problems (rows ``row_off``, block constraints
    ``blk_off``, ``p_rows`` rows of ``P2`` per block constraint): ``(y_refs, Gy, gy,
    new_row_off, A', q', P2')``, each problem's 12 hard rows after its own rows."""
    n = V.shape[0]
    new_off = np.zeros(n + 1, dtype=np.int64)
    for j in range(n):
        new_off[j + 1] = new_off[j] + (row_off[j + 1] - row_off[j]) + 12
    Gy = np.empty((new_off[n], 6))
    gy = np.empty(new_off[n])
    y_refs = np.empty((n, 6))
    A2 = np.empty(A.shape)
    q2 = np.empty(q.shape)
    P3 = np.empty(P2.shape)
    yr = np.empty(6)
    for j in range(n):
        _one(V[j], G, g, row_off[j], row_off[j + 1], T[j], C[j], v_max, Gy, gy, new_off[j], yr)
        for a in range(6):
            y_refs[j, a] = yr[a]
        b0 = blk_off[j]
        b1 = blk_off[j + 1]
        if A.shape[0]:
            _congruence(A, b0, b1, T[j], A2)
        if q.shape[0]:
            _times(q, b0, b1, T[j], q2, b0)
        if P2.shape[0]:
            _times(P2, b0 * p_rows, b1 * p_rows, T[j], P3, b0 * p_rows)
    return y_refs, Gy, gy, new_off, A2, q2, P3
