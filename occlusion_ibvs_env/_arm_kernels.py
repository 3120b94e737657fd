"""Compiled per-step arm ground truth (numba, ``nopython``; compiled once, cached on disk).

Every step the env reports the surface distance of each arm capsule to each present sphere
(``info["capsule_clearance_m"]``). In numpy that is some twenty array calls on ``(5, M, 3)``
arrays, about 100 us per step on the shared 2-core machine (measured; the whole step was
about 250 us before), nearly all of it call overhead; as explicit loops it is a few
microseconds. The formulas are those of :class:`occlusion_ibvs_env.puma.ArmCapsules`
(endpoints) and :func:`ibvs_geometry.capsule.segment_point_closest` (closest point);
``tests/test_env_arm.py`` checks this kernel against both and against PyBullet.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def capsule_clearances(frames, fidx, local_a, local_b, radius, centers, radii, present, far, a_out, b_out,
                       clear_out):  # pragma: no cover - compiled
    """World endpoints of the capsules and their sphere clearances, written into the outputs.

    ``a_out[l] = F[:3, :3] local_a[l] + F[:3, 3]`` with ``F = frames[fidx[l]]`` (likewise
    ``b``); ``clear_out[l, k] = ||c_k - p|| - radius[l] - radii[k]`` with ``p`` the point of
    ``[a_l, b_l]`` closest to ``c_k``, ``t = clip((c - a).u / u.u, 0, 1)`` (``t = 0`` for a
    point capsule); ``far`` for an absent slot. Returns the smallest entry (``far`` when
    there is none).
    """
    L = fidx.shape[0]
    M = centers.shape[0]
    best = far
    for ell in range(L):
        F = frames[fidx[ell]]
        for i in range(3):
            a_out[ell, i] = F[i, 0] * local_a[ell, 0] + F[i, 1] * local_a[ell, 1] + F[i, 2] * local_a[ell, 2] + F[i, 3]
            b_out[ell, i] = F[i, 0] * local_b[ell, 0] + F[i, 1] * local_b[ell, 1] + F[i, 2] * local_b[ell, 2] + F[i, 3]
        u0 = b_out[ell, 0] - a_out[ell, 0]
        u1 = b_out[ell, 1] - a_out[ell, 1]
        u2 = b_out[ell, 2] - a_out[ell, 2]
        uu = u0 * u0 + u1 * u1 + u2 * u2
        for k in range(M):
            if not present[k]:
                clear_out[ell, k] = far
                continue
            w0 = centers[k, 0] - a_out[ell, 0]
            w1 = centers[k, 1] - a_out[ell, 1]
            w2 = centers[k, 2] - a_out[ell, 2]
            t = 0.0
            if uu > 0.0:
                t = (w0 * u0 + w1 * u1 + w2 * u2) / uu
                t = min(max(t, 0.0), 1.0)
            e0 = w0 - t * u0
            e1 = w1 - t * u1
            e2 = w2 - t * u2
            c = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2) - radius[ell] - radii[k]
            clear_out[ell, k] = c
            if c < best:
                best = c
    return best
