"""Compiled step of :class:`occlusion_ibvs_env.vector.OcclusionIBVSVectorEnv` (numba, cached on disk).

One call advances every active sub-env by one control period and computes its observation,
ground truth and reward: the single env's :meth:`~occlusion_ibvs_env.env.OcclusionIBVSEnv.step`,
``_observe`` and ``_reward`` written as loops over the sub-envs and the tiny dimensions
(6 joints, ``n`` features, ``M`` spheres). Interpreted batched numpy spent most of its time
in per-call overhead (about 1 ms per step at ``N = 64``, 0.5 ms at ``N = 1``, measured);
compiled, a sub-env step costs about a microsecond.

The maths, line by line as in :mod:`occlusion_ibvs_env.env`:

* damped least squares ``qdot = J^T (J J^T + lambda^2 I)^{-1} V`` (the 6x6 system solved
  by Cholesky, as LAPACK ``dposv`` does in the single env), uniform scaling to the joint
  rate limit, clipping at the joint limits (``qdot`` recomputed), ``executed = J qdot``,
  ``twist_clamped`` when any of these, or ``|executed - V|^2 > tol^2 max(1, |V|^2)``;
* the DH chain ``T_6 = A_1 ... A_6`` (:func:`occlusion_ibvs_env.puma.link_transforms`), the
  camera pose ``T_6 T_fc`` and its Jacobian columns ``[R^T (z_{i-1} x (p_c - p_{i-1}));
  R^T z_{i-1}]`` (:meth:`occlusion_ibvs_env.puma.Puma560.camera_jacobian`);
* :meth:`occlusion_ibvs_env.scene.MovingSphere.step` for each sphere;
* projection ``x = X / Z`` (from ``max(Z, 1 mm)`` when a point is behind the camera),
  noise, clipping to the space bounds, ``R / Z_o``, the paper's ``Dis``, the 3-D
  segment-sphere occlusion test (:func:`ibvs_geometry.segment_sphere_occluded`), field of
  view, failures and the reward terms;
* the arm ground truth of ``OcclusionIBVSEnv._arm_ground_truth`` (issue 13): the DH frames
  of the kinematics above fed to :func:`occlusion_ibvs_env._arm_kernels.capsule_clearances`
  (the single env's own compiled function, called from this kernel), the joint-limit margin,
  ``sigma_min`` of ``J_cam`` (:func:`sigma_min6`, one-sided Jacobi; the single env uses
  LAPACK ``dgesdd``), and the ``arm_collision`` failure, checked after the others.

The equivalence test (``tests/test_env_vector.py``) holds this to the single env at
``1e-12``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from occlusion_ibvs_env._arm_kernels import capsule_clearances

# info["failure"] codes (vector._FAILURES), in the single env's order of checks
FAIL_NONE, FAIL_BEHIND, FAIL_OUT_OF_VIEW, FAIL_INSIDE, FAIL_ARM = 0, 1, 2, 3, 4
STATIC, PINGPONG, CONSTANT = 0, 1, 2


@njit(cache=True, error_model="numpy")
def _solve_spd6(M, b, out):
    """``out = M^{-1} b`` for a symmetric positive-definite 6x6 ``M`` (Cholesky); False if not SPD."""
    L = np.zeros((6, 6))
    for j in range(6):
        s = M[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, 6):
            t = M[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    y = np.empty(6)
    for i in range(6):
        t = b[i]
        for k in range(i):
            t -= L[i, k] * y[k]
        y[i] = t / L[i, i]
    for i in range(5, -1, -1):
        t = y[i]
        for k in range(i + 1, 6):
            t -= L[k, i] * out[k]
        out[i] = t / L[i, i]
    return True


@njit(cache=True, error_model="numpy")
def sigma_min6(J, A):
    """Smallest singular value of a 6x6 ``J`` by one-sided (Hestenes) Jacobi; ``A (6, 6)`` is scratch.

    Plane rotations of column pairs ``(p, q)`` orthogonalize the columns of ``A = J V``:
    with ``alpha = |a_p|^2``, ``beta = |a_q|^2``, ``gamma = a_p . a_q``, the rotation
    ``zeta = (beta - alpha) / (2 gamma)``, ``t = sign(zeta) / (|zeta| + sqrt(1 + zeta^2))``,
    ``c = 1 / sqrt(1 + t^2)``, ``s = c t`` makes ``a_p . a_q = 0``. Sweeps stop when every
    pair has ``|gamma| <= 1e-15 sqrt(alpha beta)`` (at 1e-16, below the
    rounding of ``gamma``, some matrices never stop: measured); then ``A = U S`` and the singular values are
    the column norms (recomputed from the columns, not updated, to keep relative accuracy near
    rank deficiency). The same values as LAPACK's ``dgesdd`` to about ``1e-15`` (measured
    ``tests/test_env_vector.py``), and cheaper than numba's ``np.linalg.norm(J, -2)``
    (``dgesdd`` with its workspace query and copies: about 5 us against 3.5 us per call).
    """
    for r in range(6):
        for c in range(6):
            A[r, c] = J[r, c]
    for _sweep in range(60):
        rotated = False
        for p in range(5):
            for q in range(p + 1, 6):
                al = 0.0
                be = 0.0
                ga = 0.0
                for r in range(6):
                    al += A[r, p] * A[r, p]
                    be += A[r, q] * A[r, q]
                    ga += A[r, p] * A[r, q]
                if abs(ga) > 1e-15 * math.sqrt(al * be):
                    rotated = True
                    z = (be - al) / (2.0 * ga)
                    t = (1.0 if z >= 0.0 else -1.0) / (abs(z) + math.sqrt(1.0 + z * z))
                    c = 1.0 / math.sqrt(1.0 + t * t)
                    sn = c * t
                    for r in range(6):
                        x, y = A[r, p], A[r, q]
                        A[r, p] = c * x - sn * y
                        A[r, q] = sn * x + c * y
        if not rotated:
            break
    smin = np.inf
    for p in range(6):
        acc = 0.0
        for r in range(6):
            acc += A[r, p] * A[r, p]
        smin = min(smin, math.sqrt(acc))
    return smin


@njit(cache=True, error_model="numpy")
def camera_kinematics(q, dh_a, dh_d, cos_alpha, sin_alpha, flange, J, T, frames):
    """Camera Jacobian ``J (6, 6)`` (camera frame), pose ``T (4, 4)`` and the DH frames ``0..6``
    ``frames (7, 4, 4)`` (:func:`occlusion_ibvs_env.puma.dh_frames`) at joint angles ``q``, in place."""
    F = np.eye(4)
    G = np.empty((4, 4))
    A = np.zeros((4, 4))
    A[3, 3] = 1.0
    z = np.empty((6, 3))
    p = np.empty((6, 3))
    for j in range(6):
        frames[j, :, :] = F
        for r in range(3):
            z[j, r] = F[r, 2]
            p[j, r] = F[r, 3]
        c, s = math.cos(q[j]), math.sin(q[j])
        ca, sa = cos_alpha[j], sin_alpha[j]
        A[0, 0], A[0, 1], A[0, 2], A[0, 3] = c, -s * ca, s * sa, dh_a[j] * c
        A[1, 0], A[1, 1], A[1, 2], A[1, 3] = s, c * ca, -c * sa, dh_a[j] * s
        A[2, 0], A[2, 1], A[2, 2], A[2, 3] = 0.0, sa, ca, dh_d[j]
        for r in range(4):
            for col in range(4):
                G[r, col] = F[r, 0] * A[0, col] + F[r, 1] * A[1, col] + F[r, 2] * A[2, col] + F[r, 3] * A[3, col]
        F[:, :] = G
    frames[6, :, :] = F
    for r in range(4):
        for col in range(4):
            T[r, col] = (F[r, 0] * flange[0, col] + F[r, 1] * flange[1, col] + F[r, 2] * flange[2, col]
                         + F[r, 3] * flange[3, col])
    for j in range(6):
        dx, dy, dz = T[0, 3] - p[j, 0], T[1, 3] - p[j, 1], T[2, 3] - p[j, 2]
        cx = z[j, 1] * dz - z[j, 2] * dy
        cy = z[j, 2] * dx - z[j, 0] * dz
        cz = z[j, 0] * dy - z[j, 1] * dx
        for r in range(3):
            J[r, j] = cx * T[0, r] + cy * T[1, r] + cz * T[2, r]
            J[3 + r, j] = z[j, 0] * T[0, r] + z[j, 1] * T[1, r] + z[j, 2] * T[2, r]


@njit(cache=True, error_model="numpy")
def step_kernel(active, actions, q, J, T, frames, target, desired, ob_start, ob_end, ob_dir, ob_pos, ob_vel, ob_speed,
                ob_length, ob_travelled, ob_motion, ob_radius, present, ob_cam, noise, noise_row, has_noise,
                twist_scale, damping2, rate_limit, joint_lo, joint_hi, dt, tracking_tol2,
                dh_a, dh_d, cos_alpha, sin_alpha, flange,
                f, principal, image_size, min_depth, coord_bound, obstacle_bound, depth_bound,
                success_px, weights, prev_err, cap_fidx, cap_local_a, cap_local_b, cap_radius, far,
                clipped, clamped, commanded, executed, commanded_rates, rates, limit_hit,
                features, feature_depths, obstacle_center, obstacle_depth, obstacle_radius,
                true_features, true_centers, occluded, pairs, n_occ, min_dist, err_px, out_of_view, code,
                is_success, terms, reward, clearance, min_clearance, collision, margin, sigma_min):
    """Advance the sub-envs with ``active[i]`` by one step (state arrays in place) and fill the outputs.

    ``frames`` ``(N, 7, 4, 4)`` are the DH frames of :func:`camera_kinematics`, advanced
    with ``q``, ``J`` and ``T`` (the single env's ``arm_state`` reads them); ``ob_cam``
    ``(N, M, 3)`` receives each present sphere's centre in the camera frame (others keep
    their last value).

    ``weights`` = ``(w_e, w_p, w_o, bonus, penalty, w_a)``; ``terms`` ``(N, 6)`` the reward
    terms in :data:`occlusion_ibvs_env.env._REWARD_TERMS` order; ``prev_err`` is updated.
    ``cap_*`` are :class:`occlusion_ibvs_env.puma.ArmCapsules`' ``frame_index``, ``local_a``,
    ``local_b``, ``radius``; ``far`` is :data:`occlusion_ibvs_env.env.NO_OBSTACLE_CLEARANCE`.
    The arm ground truth (``clearance (N, L, M)``, ``min_clearance``, ``collision``,
    ``margin``, ``sigma_min``) is the single env's ``_arm_ground_truth``: the clearances by
    :func:`occlusion_ibvs_env._arm_kernels.capsule_clearances` (the same compiled function),
    ``sigma_min`` by :func:`sigma_min6` (the single env: LAPACK ``dgesdd``).
    """
    N = actions.shape[0]
    n = target.shape[1]
    m = ob_pos.shape[1]
    JJt = np.empty((6, 6))
    x = np.empty(6)
    qdot = np.empty(6)
    V = np.empty(6)
    a = np.empty(6)
    P = np.empty((n, 3))
    s = np.empty((n, 2))
    L = cap_fidx.shape[0]
    cap_a = np.empty((L, 3))
    cap_b = np.empty((L, 3))
    svd_scratch = np.empty((6, 6))
    for i in range(N):
        if not active[i]:
            continue
        # ---- action -> joint rates (OcclusionIBVSEnv.step)
        was_clipped = False
        for j in range(6):
            v = actions[i, j]
            if v < -1.0 or v > 1.0:
                was_clipped = True
            a[j] = min(max(v, -1.0), 1.0)
            V[j] = a[j] * twist_scale[j]
            commanded[i, j] = V[j]
        clipped[i] = was_clipped
        Ji = J[i]
        for r in range(6):
            for c in range(r, 6):
                acc = 0.0
                for k in range(6):
                    acc += Ji[r, k] * Ji[c, k]
                JJt[r, c] = acc
                JJt[c, r] = acc
            JJt[r, r] += damping2
        if not _solve_spd6(JJt, V, x):
            x[:] = np.linalg.lstsq(JJt, V)[0]
        for k in range(6):
            acc = 0.0
            for r in range(6):
                acc += Ji[r, k] * x[r]
            qdot[k] = acc
            commanded_rates[i, k] = acc
        was_clamped = False
        peak = 0.0
        for k in range(6):
            peak = max(peak, abs(qdot[k]))
        peak = peak / rate_limit
        if peak > 1.0:
            for k in range(6):
                qdot[k] = qdot[k] / peak
            was_clamped = True
        out = False
        qn = np.empty(6)
        for k in range(6):
            qn[k] = q[i, k] + qdot[k] * dt
            if qn[k] < joint_lo[k] or qn[k] > joint_hi[k]:
                out = True
        if out:
            for k in range(6):
                qn[k] = min(max(qn[k], joint_lo[k]), joint_hi[k])
                qdot[k] = (qn[k] - q[i, k]) / dt
            was_clamped = True
        dev2 = 0.0
        vv = 0.0
        for r in range(6):
            acc = 0.0
            for k in range(6):
                acc += Ji[r, k] * qdot[k]
            executed[i, r] = acc
            d = acc - V[r]
            dev2 += d * d
            vv += V[r] * V[r]
        if dev2 > tracking_tol2 * max(1.0, vv):
            was_clamped = True
        clamped[i] = was_clamped
        limit_hit[i] = out
        for k in range(6):
            q[i, k] = qn[k]
            rates[i, k] = qdot[k]
        camera_kinematics(q[i], dh_a, dh_d, cos_alpha, sin_alpha, flange, J[i], T[i], frames[i])
        # ---- obstacles (MovingSphere.step)
        for k in range(m):
            sp = ob_speed[i, k]
            if sp == 0.0:
                continue
            if ob_motion[i, k] == CONSTANT:
                for r in range(3):
                    ob_pos[i, k, r] = ob_pos[i, k, r] + ob_vel[i, k, r] * dt
            elif ob_motion[i, k] == PINGPONG:
                ob_travelled[i, k] += sp * dt
                L = ob_length[i, k]
                phase = ob_travelled[i, k] % (2.0 * L)
                if phase <= L:
                    for r in range(3):
                        ob_pos[i, k, r] = ob_start[i, k, r] + ob_dir[i, k, r] * phase
                        ob_vel[i, k, r] = ob_dir[i, k, r] * sp
                else:
                    for r in range(3):
                        ob_pos[i, k, r] = ob_end[i, k, r] - ob_dir[i, k, r] * (phase - L)
                        ob_vel[i, k, r] = -ob_dir[i, k, r] * sp
        # ---- observation (OcclusionIBVSEnv._observe)
        Ti = T[i]
        tx, ty, tz = Ti[0, 3], Ti[1, 3], Ti[2, 3]
        behind = False
        for j in range(n):
            wx, wy, wz = target[i, j, 0] - tx, target[i, j, 1] - ty, target[i, j, 2] - tz
            for r in range(3):
                P[j, r] = wx * Ti[0, r] + wy * Ti[1, r] + wz * Ti[2, r]
            if P[j, 2] <= min_depth:
                behind = True
        row = noise_row[i]
        for j in range(n):
            Zj = max(P[j, 2], min_depth) if behind else P[j, 2]
            s[j, 0] = P[j, 0] / Zj
            s[j, 1] = P[j, 1] / Zj
            for r in range(2):
                val = s[j, r]
                true_features[i, 2 * j + r] = val
                if has_noise:
                    val = val + noise[i, row, 2 * j + r]
                features[i, 2 * j + r] = min(max(val, -coord_bound), coord_bound)
            feature_depths[i, j] = min(max(P[j, 2], 0.0), depth_bound)
            for k in range(m):
                pairs[i, j, k] = False
        best = np.inf
        inside = False
        for k in range(m):
            if not present[i, k]:
                obstacle_center[i, 2 * k] = obstacle_bound
                obstacle_center[i, 2 * k + 1] = obstacle_bound
                obstacle_depth[i, k] = 0.0
                obstacle_radius[i, k] = 0.0
                true_centers[i, k, 0] = obstacle_bound
                true_centers[i, k, 1] = obstacle_bound
                continue
            wx, wy, wz = ob_pos[i, k, 0] - tx, ob_pos[i, k, 1] - ty, ob_pos[i, k, 2] - tz
            cx = wx * Ti[0, 0] + wy * Ti[1, 0] + wz * Ti[2, 0]
            cy = wx * Ti[0, 1] + wy * Ti[1, 1] + wz * Ti[2, 1]
            cz = wx * Ti[0, 2] + wy * Ti[1, 2] + wz * Ti[2, 2]
            ob_cam[i, k, 0] = cx
            ob_cam[i, k, 1] = cy
            ob_cam[i, k, 2] = cz
            R_obs = ob_radius[i, k]
            obstacle_depth[i, k] = min(max(cz, -depth_bound), depth_bound)
            if cz > min_depth:
                xo, yo = cx / cz, cy / cz
                true_centers[i, k, 0] = xo
                true_centers[i, k, 1] = yo
                nx, ny = xo, yo
                if has_noise:
                    nx = xo + noise[i, row, 2 * n + 2 * k]
                    ny = yo + noise[i, row, 2 * n + 2 * k + 1]
                obstacle_center[i, 2 * k] = min(max(nx, -obstacle_bound), obstacle_bound)
                obstacle_center[i, 2 * k + 1] = min(max(ny, -obstacle_bound), obstacle_bound)
                radius_n = R_obs / cz
                obstacle_radius[i, k] = min(radius_n, obstacle_bound)
                d2min = np.inf
                for j in range(n):
                    dx, dy = s[j, 0] - xo, s[j, 1] - yo
                    d2min = min(d2min, dx * dx + dy * dy)
                best = min(best, f * (math.sqrt(d2min) - radius_n))
            else:
                true_centers[i, k, 0] = obstacle_bound
                true_centers[i, k, 1] = obstacle_bound
                obstacle_center[i, 2 * k] = obstacle_bound
                obstacle_center[i, 2 * k + 1] = obstacle_bound
                obstacle_radius[i, k] = 0.0
            R2 = R_obs * R_obs
            for j in range(n):
                if behind:
                    pairs[i, j, k] = True
                    continue
                pc = P[j, 0] * cx + P[j, 1] * cy + P[j, 2] * cz
                pp = P[j, 0] * P[j, 0] + P[j, 1] * P[j, 1] + P[j, 2] * P[j, 2]
                t = min(max(pc / pp, 0.0), 1.0)
                gx, gy, gz = t * P[j, 0] - cx, t * P[j, 1] - cy, t * P[j, 2] - cz
                pairs[i, j, k] = gx * gx + gy * gy + gz * gz < R2
            if cx * cx + cy * cy + cz * cz <= R2:
                inside = True
        count = 0
        for j in range(n):
            occ = behind
            for k in range(m):
                occ = occ or pairs[i, j, k]
            occluded[i, j] = occ
            if occ:
                count += 1
        n_occ[i] = count
        min_dist[i] = best
        err_sum = 0.0
        in_view = not behind
        for j in range(n):
            ex = (true_features[i, 2 * j] - desired[i, 2 * j]) * f
            ey = (true_features[i, 2 * j + 1] - desired[i, 2 * j + 1]) * f
            err_sum += math.sqrt(ex * ex + ey * ey)
            for r in range(2):
                px = s[j, r] * f + principal[r]
                if not (px >= 0.0 and px <= image_size[r]):
                    in_view = False
        err = err_sum / n
        err_px[i] = err
        out_of_view[i] = not in_view
        # ---- arm ground truth (OcclusionIBVSEnv._arm_ground_truth)
        mc = capsule_clearances(frames[i], cap_fidx, cap_local_a, cap_local_b, cap_radius, ob_pos[i], ob_radius[i],
                                present[i], far, cap_a, cap_b, clearance[i])
        min_clearance[i] = mc
        hit = mc < 0.0
        collision[i] = hit
        mg = np.inf
        for k in range(6):
            mg = min(mg, q[i, k] - joint_lo[k], joint_hi[k] - q[i, k])
        margin[i] = mg
        sigma_min[i] = sigma_min6(J[i], svd_scratch)
        fail = FAIL_NONE
        if behind:
            fail = FAIL_BEHIND
        elif not in_view:
            fail = FAIL_OUT_OF_VIEW
        elif inside:
            fail = FAIL_INSIDE
        elif hit:
            fail = FAIL_ARM
        code[i] = fail
        success = err <= success_px and fail == FAIL_NONE
        is_success[i] = success
        # ---- reward (OcclusionIBVSEnv._reward)
        aa = 0.0
        for j in range(6):
            aa += a[j] * a[j]
        terms[i, 0] = -weights[0] * err / 100.0
        terms[i, 1] = weights[1] * (prev_err[i] - err) / 100.0
        terms[i, 2] = -weights[2] * count / n
        terms[i, 3] = weights[3] if success else 0.0
        terms[i, 4] = -weights[4] if fail != FAIL_NONE else 0.0
        terms[i, 5] = -weights[5] * aa
        prev_err[i] = err
        total = 0.0
        for j in range(6):
            total += terms[i, j]
        reward[i] = total
