"""The state arrays and the call of the compiled step, shared by the single and the vector env.

:class:`KernelState` holds, for ``N`` environments of one config, every array that
:func:`occlusion_ibvs_env._vector_kernels.step_kernel` reads or advances (joint angles,
camera Jacobian and pose, DH frames, target, desired features, the spheres' paths and
positions, the previous error), the config's constants in the kernel's types, and the
call itself. The native vector env (:mod:`occlusion_ibvs_env.vector`) keeps one of ``N``
rows; the single env (:class:`~occlusion_ibvs_env.env.OcclusionIBVSEnv`, its default
``step_backend``) keeps one of one row. Both load a row from a single env's state after
that env's own ``reset`` (:meth:`KernelState.load`), so every draw of an episode stays the
single env's code.
"""

from __future__ import annotations

import numpy as np

from occlusion_ibvs_env import _vector_kernels as _k
from occlusion_ibvs_env.env import (
    _COORD_BOUND,
    _FAILURE_NAMES,
    _DEPTH_BOUND,
    _OBSTACLE_BOUND,
    _TRACKING_TOL,
    MIN_DEPTH,
    NO_OBSTACLE_CLEARANCE,
)
from occlusion_ibvs_env.puma import DH_A, DH_ALPHA, DH_D, JOINT_LIMITS

#: ``MovingSphere.motion`` codes of the batched obstacle arrays.
MOTION_CODE = {"static": _k.STATIC, "pingpong": _k.PINGPONG, "constant": _k.CONSTANT}
#: ``info["failure"]`` by the kernel's code (0: none).
FAILURES = np.array(_FAILURE_NAMES, dtype=object)
_JOINT_LO = np.ascontiguousarray(JOINT_LIMITS[:, 0])
_JOINT_HI = np.ascontiguousarray(JOINT_LIMITS[:, 1])
_COS_ALPHA = np.cos(DH_ALPHA)
_SIN_ALPHA = np.sin(DH_ALPHA)


class KernelState:
    """``N`` rows of compiled-step state for environments configured like ``env`` (see the module docstring).

    Args:
        env: an :class:`~occlusion_ibvs_env.env.OcclusionIBVSEnv` (any scene); only its
            config-fixed constants are read here (:meth:`load` reads its episode state).
        N: number of rows.
    """

    def __init__(self, env, N: int):
        cfg = env.config
        n, m = env.n_features, env.n_obstacles
        self.N, self.n, self.m = N, n, m
        self.twist_scale = np.ascontiguousarray(env.twist_scale, dtype=float)
        self.dt = float(cfg.dt)
        self.flange = np.ascontiguousarray(env.camera.flange_to_camera, dtype=float)
        self.f = float(env.camera.focal_px)
        self.principal = np.ascontiguousarray(env._principal, dtype=float)
        self.image_size = np.ascontiguousarray(env._image_size, dtype=float)
        self.rate_limit = float(cfg.joint_rate_limit)
        self.damping2 = float(cfg.dls_damping**2)
        self.success_px = float(cfg.success_threshold_px)
        self.weights = np.array([cfg.reward_error_weight, cfg.reward_progress_weight, cfg.reward_occlusion_weight,
                                 cfg.reward_success_bonus, cfg.reward_failure_penalty, cfg.reward_action_weight])
        caps = env._capsules  # the arm capsules of the ground truth (fixed per config)
        self.cap_fidx = np.ascontiguousarray(caps.frame_index, dtype=np.int64)
        self.cap_local_a = np.ascontiguousarray(caps.local_a, dtype=float)
        self.cap_local_b = np.ascontiguousarray(caps.local_b, dtype=float)
        self.cap_radius = np.ascontiguousarray(caps.radius, dtype=float)
        self.n_capsules = int(caps.n)
        self.q = np.zeros((N, 6))
        self.J = np.zeros((N, 6, 6))
        self.T = np.tile(np.eye(4), (N, 1, 1))
        self.frames = np.tile(np.eye(4), (N, 7, 1, 1))
        self.target = np.zeros((N, n, 3))
        self.desired32 = np.zeros((N, 2 * n), dtype=np.float32)
        self.desired = np.zeros((N, 2 * n))
        self.ob_start = np.zeros((N, m, 3))
        self.ob_end = np.zeros((N, m, 3))
        self.ob_dir = np.zeros((N, m, 3))
        self.ob_pos = np.zeros((N, m, 3))
        self.ob_vel = np.zeros((N, m, 3))
        self.ob_speed = np.zeros((N, m))
        self.ob_length = np.zeros((N, m))
        self.ob_travelled = np.zeros((N, m))
        self.ob_motion = np.zeros((N, m), dtype=np.int64)
        self.ob_radius = np.ones((N, m))
        self.present = np.ones((N, m), dtype=bool)
        self.ob_cam = np.zeros((N, m, 3))
        self.prev_err = np.zeros(N)
        # the kernel's arguments before and after the noise, bound once (the arrays change in place)
        self._state = (self.q, self.J, self.T, self.frames, self.target, self.desired, self.ob_start, self.ob_end,
                       self.ob_dir, self.ob_pos, self.ob_vel, self.ob_speed, self.ob_length, self.ob_travelled,
                       self.ob_motion, self.ob_radius, self.present, self.ob_cam)
        self._constants = (self.twist_scale, self.damping2, self.rate_limit, _JOINT_LO, _JOINT_HI, self.dt,
                           _TRACKING_TOL**2, DH_A, DH_D, _COS_ALPHA, _SIN_ALPHA, self.flange, self.f, self.principal,
                           self.image_size, MIN_DEPTH, _COORD_BOUND, _OBSTACLE_BOUND, _DEPTH_BOUND, self.success_px,
                           self.weights, self.prev_err, self.cap_fidx, self.cap_local_a, self.cap_local_b,
                           self.cap_radius, NO_OBSTACLE_CLEARANCE)

    def load(self, i: int, env) -> None:
        """Copy ``env``'s state (just after its ``reset``) into row ``i``."""
        self.q[i] = env._q
        self.J[i] = env._J_cam
        self.T[i] = env._T_wc
        self.frames[i] = env._frames
        self.target[i] = env.target_world
        self.desired32[i] = env._desired
        self.desired[i] = env._desired_flat
        for k, sphere in enumerate(env.obstacles):
            self.ob_start[i, k] = sphere.start
            self.ob_end[i, k] = sphere.end
            self.ob_dir[i, k] = sphere.direction
            self.ob_pos[i, k] = sphere.position
            self.ob_vel[i, k] = sphere.velocity
            self.ob_speed[i, k] = sphere.speed
            self.ob_length[i, k] = sphere.length
            self.ob_travelled[i, k] = sphere._travelled
            self.ob_motion[i, k] = MOTION_CODE[sphere.motion]
            self.ob_radius[i, k] = sphere.radius
        self.present[i] = env.obstacle_present
        self.prev_err[i] = env._prev_error_px

    def outputs(self, scratch: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """Output arrays of one step, in the kernel's order: fresh ones, except that the
        per-row scalars are ``scratch``'s (an earlier :meth:`outputs` result) when it is given.

        A vector env returns every output to its caller, so it takes all of them fresh; the
        single env converts the scalars to Python values right after the step and reuses them.
        """
        N, n, m = self.N, self.n, self.m
        e, f32, b = np.empty, np.float32, bool
        if scratch is None:
            scalars = {"clipped": e(N, dtype=b), "clamped": e(N, dtype=b), "limit_hit": e(N, dtype=b),
                       "n_occ": e(N, dtype=np.int64), "min_dist": e(N), "err_px": e(N), "out_of_view": e(N, dtype=b),
                       "code": np.zeros(N, dtype=np.int64), "is_success": e(N, dtype=b), "terms": e((N, 6)),
                       "reward": e(N), "min_clearance": e(N), "collision": e(N, dtype=b), "margin": e(N),
                       "sigma_min": e(N)}
        else:
            scalars = scratch
        s = scalars
        return {
            "clipped": s["clipped"], "clamped": s["clamped"], "commanded": e((N, 6)), "executed": e((N, 6)),
            "commanded_rates": e((N, 6)), "rates": e((N, 6)), "limit_hit": s["limit_hit"],
            "features": e((N, 2 * n), dtype=f32), "feature_depths": e((N, n), dtype=f32),
            "obstacle_center": e((N, 2 * m), dtype=f32), "obstacle_depth": e((N, m), dtype=f32),
            "obstacle_radius": e((N, m), dtype=f32), "true_features": e((N, 2 * n)), "true_centers": e((N, m, 2)),
            "occluded": e((N, n), dtype=b), "pairs": e((N, n, m), dtype=b), "n_occ": s["n_occ"],
            "min_dist": s["min_dist"], "err_px": s["err_px"], "out_of_view": s["out_of_view"], "code": s["code"],
            "is_success": s["is_success"], "terms": s["terms"], "reward": s["reward"],
            "clearance": e((N, self.n_capsules, m)), "min_clearance": s["min_clearance"], "collision": s["collision"],
            "margin": s["margin"], "sigma_min": s["sigma_min"],
        }

    def step(self, active: np.ndarray, actions: np.ndarray, noise: np.ndarray, noise_row: np.ndarray,
             has_noise: bool, out: dict[str, np.ndarray]) -> None:
        """Advance the rows with ``active[i]`` by one step in place; fill ``out`` (from :meth:`outputs`).

        ``actions`` ``(N, 6)`` float (clipped to ``[-1, 1]`` in the kernel, which reports
        it); row ``i`` reads the noise ``noise[i, noise_row[i]]`` (``2 n + 2 M`` entries).
        """
        _k.step_kernel(active, actions, *self._state, noise, noise_row, has_noise, *self._constants,
                       *out.values())
