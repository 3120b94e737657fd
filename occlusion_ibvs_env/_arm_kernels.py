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


@njit(cache=True, error_model="numpy")
def capsule_jacobians(frames, fidx, a, b, Ja, Jb):  # pragma: no cover - compiled
    """``Ja[l, :, i] = z_i x (a_l - p_i)`` for joints ``i < fidx[l]``, else 0 (likewise ``Jb``).

    The loop form of :meth:`occlusion_ibvs_env.puma.ArmCapsules.jacobians`.
    """
    L = fidx.shape[0]
    for ell in range(L):
        for i in range(6):
            if i < fidx[ell]:
                z0, z1, z2 = frames[i, 0, 2], frames[i, 1, 2], frames[i, 2, 2]
                r0, r1, r2 = a[ell, 0] - frames[i, 0, 3], a[ell, 1] - frames[i, 1, 3], a[ell, 2] - frames[i, 2, 3]
                Ja[ell, 0, i] = z1 * r2 - z2 * r1
                Ja[ell, 1, i] = z2 * r0 - z0 * r2
                Ja[ell, 2, i] = z0 * r1 - z1 * r0
                r0, r1, r2 = b[ell, 0] - frames[i, 0, 3], b[ell, 1] - frames[i, 1, 3], b[ell, 2] - frames[i, 2, 3]
                Jb[ell, 0, i] = z1 * r2 - z2 * r1
                Jb[ell, 1, i] = z2 * r0 - z0 * r2
                Jb[ell, 2, i] = z0 * r1 - z1 * r0
            else:
                for r in range(3):
                    Ja[ell, r, i] = 0.0
                    Jb[ell, r, i] = 0.0


@njit(cache=True, error_model="numpy")
def sigma_min_gradient(frames, T_c, u, v, grad):  # pragma: no cover - compiled
    """``grad[j] = sum_{i <= j} v_i (V_j . A_i - V_i . A_j + z_j . B_i)``, ``A_i = U_v x z_i``,
    ``B_i = U_w x z_i``, ``U_v = R u[:3]``, ``U_w = R u[3:]``, ``V_i = z_i x (p_c - p_i)``.

    The loop form of :func:`occlusion_ibvs_env.puma.sigma_min_and_gradient` (derivation there).
    """
    Uv = np.zeros(3)
    Uw = np.zeros(3)
    for r in range(3):
        for c in range(3):
            Uv[r] += T_c[r, c] * u[c]
            Uw[r] += T_c[r, c] * u[3 + c]
    z = np.empty((6, 3))
    V = np.empty((6, 3))
    A = np.empty((6, 3))
    B = np.empty((6, 3))
    for i in range(6):
        z0, z1, z2 = frames[i, 0, 2], frames[i, 1, 2], frames[i, 2, 2]
        r0, r1, r2 = T_c[0, 3] - frames[i, 0, 3], T_c[1, 3] - frames[i, 1, 3], T_c[2, 3] - frames[i, 2, 3]
        z[i, 0], z[i, 1], z[i, 2] = z0, z1, z2
        V[i, 0], V[i, 1], V[i, 2] = z1 * r2 - z2 * r1, z2 * r0 - z0 * r2, z0 * r1 - z1 * r0
        A[i, 0], A[i, 1], A[i, 2] = Uv[1] * z2 - Uv[2] * z1, Uv[2] * z0 - Uv[0] * z2, Uv[0] * z1 - Uv[1] * z0
        B[i, 0], B[i, 1], B[i, 2] = Uw[1] * z2 - Uw[2] * z1, Uw[2] * z0 - Uw[0] * z2, Uw[0] * z1 - Uw[1] * z0
    for j in range(6):
        g = 0.0
        for i in range(j + 1):
            VjAi = V[j, 0] * A[i, 0] + V[j, 1] * A[i, 1] + V[j, 2] * A[i, 2]
            ViAj = V[i, 0] * A[j, 0] + V[i, 1] * A[j, 1] + V[i, 2] * A[j, 2]
            zjBi = z[j, 0] * B[i, 0] + z[j, 1] * B[i, 1] + z[j, 2] * B[i, 2]
            g += v[i] * (VjAi - ViAj + zjBi)
        grad[j] = g
