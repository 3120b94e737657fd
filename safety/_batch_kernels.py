"""Compiled kernel of :mod:`safety.batch`: many shield projections in one call (numba).

:func:`project_many` runs :func:`safety._kernels.project_block` (the single projection's
compiled kernel, unchanged) on ``N`` problems in a ``numba.prange`` loop, so the answers
are those of ``N`` calls of :func:`safety._kernels.project`: the same arithmetic on the
same data, in a different loop. The problems are ragged: problem ``j`` has the linear rows
``G[row_off[j]:row_off[j + 1]]`` and the block constraints
``[blk_off[j]:blk_off[j + 1]]`` of every block array (``kind[j]`` picks the block kind,
``NONE`` for a problem without one); the scalars ``gamma``, ``radius``, ``eps2`` and the
solver settings are shared (one filter), the box is per problem. Each iteration allocates its own work
arrays and writes only row ``j`` of the outputs, so the loop has no shared state and its
result does not depend on the number of threads (``NUMBA_NUM_THREADS``,
``numba.set_num_threads``).

Threading layer: unless ``NUMBA_THREADING_LAYER`` is set, this module selects numba's
``workqueue`` layer (before any parallel launch in the process; no other code of the
project runs parallel numba). Measured on the shared 2-core machine at a load average of
10: with the OpenMP layer, one call with 2 threads took about 20 times longer than with
1 thread (threads spin-waiting at the region's barrier while the other is descheduled);
with ``workqueue``, 2 threads cost no more than 1. ``workqueue`` does not support calls
from several Python threads at once (numba aborts with a message); a program that needs
that sets ``NUMBA_THREADING_LAYER=omp`` or ``tbb``.
"""

from __future__ import annotations

import os

import numba
import numpy as np
from numba import njit, prange

from safety._kernels import MAX_QP_TOTAL, MAX_SQP_TOTAL, KernelBlock, project_block

if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"


@njit(parallel=True, cache=True, error_model="numpy")
def project_many(v_refs, lb, ub, G, g, row_off, kind, A, q, c, P, p, alpha, blk_off, gamma, radius, eps2, tol,
                 max_iter, weight, nhard):
    """Project ``v_refs[j]`` for every problem ``j`` (see the module docstring).

    ``lb``, ``ub``: ``(N, 6)`` boxes, row ``j`` for problem ``j``; the last ``nhard`` linear
    rows of every problem are hard (:func:`safety._kernels.project_block`; the image
    metric's twist box, :mod:`safety.metric`; 0 for the twist metric).

    Returns ``(V (N, 6), feasible (N,), slack (N,), iterations (N,), kkt (N,),
    max_violation (N,), status (N,), qp_iterations (N,))``, row ``j`` equal to the
    corresponding fields of :func:`safety._kernels.project` on problem ``j`` alone.
    """
    n = v_refs.shape[0]
    V_out = np.empty((n, 6))
    feas_out = np.zeros(n, dtype=np.bool_)
    slack_out = np.empty(n)
    iters_out = np.zeros(n, dtype=np.int64)
    kkt_out = np.empty(n)
    viol_out = np.empty(n)
    status_out = np.zeros(n, dtype=np.int64)
    qp_out = np.zeros(n, dtype=np.int64)
    for j in prange(n):
        r0 = row_off[j]
        r1 = row_off[j + 1]
        b0 = blk_off[j]
        b1 = blk_off[j + 1]
        # (an unused block array is empty: its slice stays empty)
        blk = KernelBlock(kind[j], A[b0:b1], q[b0:b1], c[b0:b1], P[b0:b1], p[b0:b1], alpha[b0:b1], gamma, radius,
                          eps2)
        res = project_block(v_refs[j], lb[j], ub[j], G[r0:r1], g[r0:r1], blk, tol, max_iter, weight, MAX_SQP_TOTAL,
                            MAX_QP_TOTAL, nhard)
        for a in range(6):
            V_out[j, a] = res[0][a]
        feas_out[j] = res[1]
        slack_out[j] = res[2]
        iters_out[j] = res[3]
        kkt_out[j] = res[4]
        viol_out[j] = res[5]
        status_out[j] = res[8]
        qp_out[j] = res[9]
    return V_out, feas_out, slack_out, iters_out, kkt_out, viol_out, status_out, qp_out
