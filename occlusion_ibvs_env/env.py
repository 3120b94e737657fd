"""``OcclusionIBVS-v0``: eye-in-hand IBVS on a PUMA 560 with moving spherical obstacles.

The scenes of :mod:`occlusion_ibvs_env.scenes` are subclasses of :class:`OcclusionIBVSEnv`
that change its config defaults (and, for the Random scene, the draws of an episode).
"""

from __future__ import annotations

import math
import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy.linalg.lapack import dgesdd as _dgesdd
from scipy.linalg.lapack import dposv as _dposv

from ibvs_geometry import (
    min_feature_obstacle_distance,
    normalized_to_pixels,
    project_points,
    segment_sphere_occluded,
    sphere_image_radius,
)
from occlusion_ibvs_env._arm_kernels import capsule_clearances, capsule_jacobians, sigma_min_gradient
from occlusion_ibvs_env.camera import PinholeCamera
from occlusion_ibvs_env.config import EnvConfig
from occlusion_ibvs_env.config_tools import ConfigError
from occlusion_ibvs_env.perception import (
    MARKER_RADIUS,
    ImagePerception,
    ObstacleKalman,
    sphere_measurement_std_px,
)
from occlusion_ibvs_env.puma import (
    JOINT_LIMITS,
    ArmCapsules,
    Puma560,
    dh_frames,
    _svd,
    puma_urdf,
)
from occlusion_ibvs_env.scene import MovingSphere, board_half_extent, target_points
from occlusion_ibvs_env.windowed import CAMERA_FAR, CAMERA_NEAR, plan_windows

#: Depth below which a point counts as behind the camera (m).
MIN_DEPTH = 1e-3
_COORD_BOUND = 2.0     # normalized-coordinate bound of the observation space
_OBSTACLE_BOUND = 10.0  # bound on the obstacle's normalized centre (it may be far off-image)
_DEPTH_BOUND = 10.0
#: Where an absent obstacle slot's sphere is parked in the PyBullet scene (far below the floor).
_PARKED = (0.0, 0.0, -50.0)
#: ``info["min_clearance_m"]`` (and a clearance entry) when no sphere is present (m): finite, "far".
NO_OBSTACLE_CLEARANCE = 1.0e3
#: Draws :meth:`OcclusionIBVSEnv.reset` makes for a start with every line of sight clear
#: (``EnvConfig.clear_start``) before it gives up with a :class:`ConfigError`.
START_DRAWS = 100
#: Reset options that place the start pose or a sphere: a start given this way is taken as
#: it is, occluded or not (``clear_start`` redraws only what the scene draws).
_PLACEMENT_OPTIONS = frozenset(("initial_joint_angles_deg", "obstacle_start", "obstacle_end", "obstacles"))
#: Executed-vs-commanded twist difference (relative, for |V| > 1) above which ``twist_clamped`` is set.
_TRACKING_TOL = 1e-3


class OcclusionIBVSEnv(gym.Env):
    """Image-based visual servoing with moving occluders, kinematic PUMA 560, eye-in-hand camera.

    The camera, on the PUMA's flange, must bring the ``n`` point features of the target
    (default ``n = 4``, the corners of a square; ``EnvConfig.target_grid`` /
    ``target_points`` for more) to their desired image positions while ``M`` spheres
    (default 1; ``EnvConfig.obstacles``) move across the lines of sight. Every count and
    shape below follows ``n`` (:attr:`n_features`) and ``M``, the number of obstacle slots
    (:attr:`n_obstacles`); both are fixed per instance.

    ## Action Space
    ``Box(-1, 1, (6,), float32)``: the camera twist ``V = [vx, vy, vz, wx, wy, wz]`` in the
    camera frame, normalized; ``V = a * [v_max]*3 + [w_max]*3`` (``max_linear_speed`` m/s,
    ``max_angular_speed`` rad/s). Out-of-range actions are clipped (``info["action_clipped"]``);
    a NaN/inf or wrong-shaped action raises ``ValueError``. The twist is mapped to joint
    rates by damped least squares on the camera Jacobian, scaled down uniformly to respect
    ``joint_rate_limit`` and clipped at the joint limits; ``info["twist_clamped"]`` says when
    that, or the damping near a singularity, changed the executed twist by more than
    ``1e-3 max(1, |V|)`` (``info["executed_twist"]`` is what was executed).

    With ``action_space="joint_velocity"`` (:attr:`EnvConfig.action_space`,
    :attr:`action_mode`) the same box holds normalized joint rates: ``qd = a *
    joint_rate_limit`` rad/s is executed exactly (no least squares, no rescaling), except that
    a joint which would cross its limit within the step stops at it (its rate becomes
    ``(limit - q) / dt``; ``info["joint_limit_hit"]``, ``info["twist_clamped"]``), and
    ``info["executed_twist"] = J_cam(q) qd``. Clipping and errors are those of twist mode.

    ## Speed
    By default (``EnvConfig.step_backend="auto"``) a twist-mode step with projected features
    is one call of the native vector env's compiled kernel on one row (about 50 us, against
    about 300 us for the numpy step); ``step_backend="numpy"`` runs the numpy step, the
    reference the kernel equals to ``1e-12`` over whole episodes (not bit for bit). Other
    configs (joint-velocity actions, image features, an estimated drift) always run the numpy
    step; :attr:`step_backend` says which one runs. Public state changed between steps (a
    sphere's position, velocity, radius, speed, motion or path, in place or rebound; the
    target points; ``obstacle_present``) is read again by the next compiled step, as the
    numpy step reads it; the camera is set through :meth:`_set_kinematics`.

    ## Observation Space
    ``Dict`` of ``float32`` arrays (camera frame, normalized image coordinates ``x = X/Z``):

    | key | shape | meaning | units |
    |---|---|---|---|
    | ``features`` | (2n,) | measured ``[x1, y1, ..., xn, yn]``, true + Gaussian pixel noise | normalized |
    | ``desired_features`` | (2n,) | desired ``[x1*, y1*, ...]`` | normalized |
    | ``feature_depths`` | (n,) | true depths ``Z_i`` (exact, as in the paper) | m |
    | ``obstacle_center`` | (2M,) | measured centres ``[x_1, y_1, ..., x_M, y_M]``, with pixel noise | normalized |
    | ``obstacle_depth`` | (M,) | depth ``Z_o`` of each sphere centre (exact) | m |
    | ``obstacle_radius`` | (M,) | ``R_n = R / Z_o`` of each sphere (the paper's image radius) | normalized |
    | ``feature_valid`` | (n,) | image mode only: 1 detected cleanly, 0 missing or suspect | - |

    With ``features_from="image"`` (``EnvConfig``) every entry is measured in the rendered
    camera image (:mod:`occlusion_ibvs_env.perception`): features from the markers (a missing
    one reads its PnP prediction, a suspect one too when three clean markers give the pose),
    depths from PnP (``depths_from="exact"``: the true ones),
    the sphere's centre, depth and radius from its cone fit (reported from the drift filter's
    prediction for up to 10 steps after it was lost, then as an absent slot). ``info`` then
    adds ``feature_valid``, ``feature_status`` (0 ok, 1 suspect, 2 missing),
    ``feature_detected`` ``(2n,)`` (each marker's own centroid, NaN where missing), ``pnp_ok``,
    ``obstacle_detected`` and the truth: ``true_feature_depths``, ``true_obstacle_depths``,
    ``true_obstacle_radii``. With an estimated drift (``obstacle_drift``) it adds
    ``obstacle_drift_estimate`` ``(M, 3)``, ``obstacle_drift_covariance`` ``(M, 3, 3)`` and
    ``true_obstacle_drifts`` ``(M, 3)``.

    Values are clipped to the space bounds (``|x| <= 2``, ``|s_o| <= 10``, depths in
    ``[-10, 10]``), so no NaN or inf ever enters an observation. A slot whose sphere is
    behind the camera (``Z_o <= 1 mm``) reads centre ``[10, 10]``, radius 0 and its depth
    (``<= 1 mm``); an absent slot (:attr:`obstacle_present` false; only scenes that pad
    slots have them) reads centre ``[10, 10]``, depth 0, radius 0. A consumer skips a slot
    with depth ``<= 0`` or radius ``<= 0``. The noise vector of a step has ``2n + 2M``
    independent entries (features, then each slot's centre).

    ## Rewards
    Returned per term in ``info`` (``reward_error``, ``reward_progress``, ``reward_occlusion``,
    ``reward_success``, ``reward_failure``, ``reward_action``) and summed:
    ``-w_e E/100 + w_p (E_prev - E)/100 - w_o n_occ/n + bonus*success - penalty*failure - w_a ||a||^2``
    with ``E`` the mean true pixel error, ``n_occ`` the number of occluded features, and
    ``success`` true on every step with ``E <= success_threshold_px``.

    ## Starting State
    Joint angles ``initial_joint_angles_deg`` plus a uniform perturbation of
    ``+-initial_joint_noise_deg`` (redrawn until all features are in view); each obstacle at
    its start plus a uniform jitter of ``+-start_jitter`` m per axis, speed scaled by
    ``1 +- speed_jitter`` (for the single obstacle: the ``obstacle_*`` fields), slot by
    slot. With ``clear_start`` (the default) the whole draw is repeated, from the same
    generator, until no line of sight meets a sphere (the 3-D test of ``info["occluded"]``):
    a barrier certificate keeps a safe set invariant only from a safe start, so an episode
    that begins occluded measures the scene, not the shield. A first draw that is clear is
    kept, so such seeds are the same episodes as without the rule; after
    :data:`START_DRAWS` occluded draws ``reset`` raises :class:`ConfigError`. A start placed
    by reset options (start pose or spheres) is taken as given.
    ``reset(options=...)`` accepts ``initial_joint_angles_deg``, ``obstacles`` (one
    :class:`~occlusion_ibvs_env.config.ObstacleConfig` mapping per slot) and, for a
    one-obstacle config without an ``obstacles`` list, ``obstacle_start``,
    ``obstacle_end`` and ``obstacle_speed``, to override them for the episode; they pass
    the config's own checks (:meth:`EnvConfig.with_reset_options`), so a bad option raises
    ``ConfigError`` (a ``ValueError``) naming it, and an explicit start pose must see every
    feature. All randomness comes from ``self.np_random``.

    ## Episode End
    *Terminated* on failure, and on success (mean true pixel error
    ``<= success_threshold_px``) only when ``terminate_on_success`` is set (default off:
    the episode runs on, so the obstacle's later passes still test the shield). Failure
    is a true feature passing behind the camera (``"feature_behind_camera"``) or leaving the
    image (``"feature_out_of_view"``), the camera centre entering any obstacle
    (``"camera_inside_obstacle"``), or any arm capsule touching a present sphere
    (``"arm_collision"``), checked in that order (``info["failure"]`` names the first that
    holds). *Truncated* after ``max_steps`` steps.

    ## Info (every step and at reset)
    ``true_features`` (2n,), ``true_obstacle_center`` (2-tuple of obstacle 0; ``(10, 10)``
    when behind the camera), ``true_obstacle_centers`` ``(M, 2)`` (``(10, 10)`` for a slot
    behind the camera or absent), ``occluded`` (n bools: occluded by any sphere, 3-D
    line-of-sight test), ``occluded_pairs`` ``(n, M)`` bools (feature ``i`` by sphere
    ``k``; all set when a feature is behind the camera), ``min_distance_px`` (the paper's
    ``Dis``: ``min_{i,k} ||q_i - q_k|| - f R_k / Z_k`` on true values over the present
    spheres in front; ``inf`` when there is none), ``feature_error_px``,
    ``cost`` (1.0 if any feature is occluded or out of view), ``is_success``,
    ``out_of_view``, ``n_occluded``, ``action_clipped``, ``twist_clamped``,
    ``commanded_twist``, ``executed_twist``, ``failure``, and the reward terms.
    The arm's 3-D ground truth (issue 13; capsules of :meth:`arm_state`, equal to the URDF's
    collision shapes): ``capsule_clearance_m`` ``(L, M)`` (surface distance of each capsule
    to each sphere, :data:`NO_OBSTACLE_CLEARANCE` for an absent slot), ``min_clearance_m``
    (its minimum), ``collision`` (``min_clearance_m < 0``; ``cost`` is then 1 too),
    ``joint_limit_margin_rad`` (smallest distance of ``q`` to a limit), ``jacobian_sigma_min``
    (smallest singular value of ``J_cam``), ``joint_limit_hit``, ``joint_rates`` (executed,
    rad/s) and ``commanded_joint_rates``.

    ## Arguments
    ``gym.make("OcclusionIBVS-v0", config=None, render_mode=None, render_view="camera", **fields)``:
    ``config`` is an :class:`EnvConfig` or a YAML path, any :class:`EnvConfig` field can be
    overridden by keyword. ``render_mode="rgb_array"`` returns the camera view (PyBullet
    TinyRenderer, headless) with the overlay of :mod:`occlusion_ibvs_env.render`;
    ``render_view="external"`` gives a third-person view of the arm; ``"human"`` opens
    the PyBullet GUI.

    The simulation is kinematic: joint angles are integrated with the control period
    ``dt`` and the kinematics are the exact DH model of :mod:`occlusion_ibvs_env.puma`.
    PyBullet's scene is synchronised with it lazily, whenever an image is rendered.

    ## Version History
    * v0: initial version. Issue 12 added ``n`` features and ``M`` obstacles; with the
      defaults (``n = 4``, ``M = 1``) a seeded episode is bit-identical to before
      (``tests/test_env_scenes.py`` compares it with rollouts recorded on the old code).
      Issue 13 added the joint-velocity action mode, :meth:`arm_state`, the arm ground
      truth in ``info`` and the ``"arm_collision"`` failure; in twist mode an episode in
      which no capsule touches a sphere is bit-identical to before.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 50}

    def __init__(self, config: EnvConfig | str | None = None, render_mode: str | None = None,
                 render_view: str = "camera", **overrides):
        if config is None:
            config = self.default_config()
        elif isinstance(config, (str, os.PathLike)):
            config = EnvConfig.from_yaml(config, base=self.default_config())
        elif not isinstance(config, EnvConfig):
            raise ConfigError(f"config = {config!r} is invalid: must be an EnvConfig, the path of a YAML file, "
                              "or None", field="config")
        self.config = config.replace(**overrides) if overrides else config
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r} is not one of {self.metadata['render_modes']}")
        if render_view not in ("camera", "external"):
            raise ValueError(f"render_view={render_view!r} must be 'camera' or 'external'")
        self.render_mode = render_mode
        self.render_view = render_view
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / self.config.dt))}
        cfg = self.config

        self.camera = PinholeCamera.from_config(cfg)
        self.robot = Puma560(self.camera.flange_to_camera)
        self.dt = cfg.dt
        self.twist_scale = cfg.twist_scale
        self._q_desired = np.radians(cfg.desired_joint_angles_deg)
        self._q_initial = np.radians(cfg.initial_joint_angles_deg)
        self._T_desired = self.robot.camera_pose(self._q_desired)
        local = cfg.target_local_points
        self._set_target(*target_points(self._T_desired, cfg.target_distance, cfg.target_size, local),
                         board_half_extent(local))
        #: Number of point features ``n``: every observation and info shape follows it.
        self.n_features = len(self.target_world)
        self._principal = np.asarray(self.camera.principal_point, dtype=float)
        self._image_size = np.array([self.camera.width, self.camera.height], dtype=float)
        #: The spheres, one per obstacle slot (``M`` of them); slot ``k`` is present in an
        #: episode when ``obstacle_present[k]`` (always, except in scenes that pad slots).
        self.obstacles = [MovingSphere(o.radius, o.start, o.end, o.speed, o.motion) for o in cfg.obstacle_configs]
        #: Number of obstacle slots ``M``: the obstacle observation shapes follow it.
        self.n_obstacles = len(self.obstacles)
        self.obstacle_present = np.ones(self.n_obstacles, dtype=bool)
        self._obstacle_cams = np.zeros((self.n_obstacles, 3))
        if not np.all(self._visible(self._q_initial)):
            raise ValueError(f"EnvConfig.initial_joint_angles_deg = {cfg.initial_joint_angles_deg!r} is invalid: "
                             "some target features are out of view at the initial pose")

        self.action_space = spaces.Box(-1.0, 1.0, shape=(6,), dtype=np.float32)
        b, ob, db, n, m = _COORD_BOUND, _OBSTACLE_BOUND, _DEPTH_BOUND, self.n_features, self.n_obstacles
        self.observation_space = spaces.Dict({
            "features": spaces.Box(-b, b, shape=(2 * n,), dtype=np.float32),
            "desired_features": spaces.Box(-b, b, shape=(2 * n,), dtype=np.float32),
            "feature_depths": spaces.Box(0.0, db, shape=(n,), dtype=np.float32),
            "obstacle_center": spaces.Box(-ob, ob, shape=(2 * m,), dtype=np.float32),
            "obstacle_depth": spaces.Box(-db, db, shape=(m,), dtype=np.float32),
            "obstacle_radius": spaces.Box(0.0, ob, shape=(m,), dtype=np.float32),
            **({"feature_valid": spaces.Box(0.0, 1.0, shape=(n,), dtype=np.float32)}
               if cfg.features_from == "image" else {}),
        })
        self._sim = None
        self._sim_dirty = True
        self._sim_radii: dict[str, float] = {}
        self._noise_std = cfg.noise_std_normalized
        self._init_perception(cfg)
        self._rate_limit = cfg.joint_rate_limit
        self._damping_eye = cfg.dls_damping**2 * np.eye(6)
        #: ``"twist"`` or ``"joint_velocity"`` (:attr:`EnvConfig.action_space`).
        self.action_mode = cfg.action_space
        #: Per-joint rate limit ``(6,)`` rad/s: a joint-velocity action is ``qd / joint_rate_limit``.
        self.joint_rate_limit = np.full(6, float(cfg.joint_rate_limit))
        self._capsules = ArmCapsules(cfg.camera_offset)
        self._q = self._q_initial.copy()
        self._set_kinematics(self._q)
        self._steps = 0
        self._prev_error_px = 0.0
        self._last = None
        self._init_step_backend(cfg)

    #: The scene's :class:`EnvConfig` field overrides (none for v0); see :mod:`occlusion_ibvs_env.scenes`.
    scene_overrides: dict[str, Any] = {}

    @classmethod
    def default_config(cls) -> EnvConfig:
        """The config used for ``config=None``, and under a YAML file's overrides: the scene's preset."""
        return EnvConfig().replace(**cls.scene_overrides)

    # ------------------------------------------------------------------ public helpers
    def action_to_twist(self, action: np.ndarray) -> np.ndarray:
        """Camera twist (m/s, rad/s) of a normalized action."""
        return np.asarray(action, dtype=float) * self.twist_scale

    def twist_to_action(self, twist: np.ndarray) -> np.ndarray:
        """Normalized action (float32, not clipped) of a camera twist."""
        return (np.asarray(twist, dtype=float) / self.twist_scale).astype(np.float32)

    def safety_context(self) -> dict[str, Any]:
        """What a safety shield needs to know about this env (see ``safety.PrCBCSafetyWrapper``).

        Camera constants, the measurement-noise model and the speed limits; plain Python
        and numpy values, so any env that returns the same keys can be shielded.
        """
        cfg = self.config
        ctx = {
            "focal_px": float(cfg.focal_px),
            "principal_point": tuple(float(v) for v in cfg.principal),
            "image_size": (cfg.image_width, cfg.image_height),
            "noise_std_px": float(cfg.noise_std_px),
            "twist_scale": self.twist_scale.copy(),
            "dt": float(cfg.dt),
        }
        if cfg.features_from == "image":
            # features are markers of this radius: one is measured cleanly only while it is
            # wholly inside the image (the shield's field-of-view bounds, safety.wrapper)
            ctx["marker_radius_m"] = float(MARKER_RADIUS)
        return ctx

    def obstacle_image_drifts(self) -> tuple[np.ndarray, np.ndarray]:
        """Image motion of every obstacle caused by its *own* velocity (known in simulation).

        With ``u`` the obstacle velocity in the camera frame and ``C = (X, Y, Z)`` its centre,
        ``d/dt (X/Z, Y/Z) = ((u_x - x u_z) / Z, (u_y - y u_z) / Z)`` and
        ``d/dt (R/Z) = -R u_z / Z^2``.

        With ``EnvConfig.obstacle_drift`` resolving to ``"estimated"`` (image features by
        default) this returns the Kalman filter's estimate from the measured centres and
        radii instead (:meth:`obstacle_drift_estimates`); the simulator's velocity is then
        only in ``info["true_obstacle_drifts"]``.

        Returns:
            ``(sdot (M, 2), rdot (M,))``, one row per obstacle slot; zeros for a slot that
            is behind the camera (``Z <= 1 mm``) or absent.
        """
        if self._drift_filters is not None:
            est, _ = self.obstacle_drift_estimates()
            return est[:, :2].copy(), est[:, 2].copy()
        return self._true_obstacle_image_drifts()

    def obstacle_drift_estimates(self) -> tuple[np.ndarray, np.ndarray]:
        """The Kalman estimates ``(M, 3)`` of ``(sdot_x, sdot_y, Rdot)`` and their covariances ``(M, 3, 3)``.

        Zeros (and the prior covariance) for a slot the filter has not measured yet, or
        that is not reported in the observation. Raises ``ValueError`` when
        ``obstacle_drift`` is ``"true"`` (no filter runs).
        """
        if self._drift_filters is None:
            raise ValueError("obstacle_drift_estimates() needs EnvConfig.obstacle_drift='estimated' (or image "
                             "features with 'auto'); this env reports the simulator's drift")
        m = self.n_obstacles
        est, cov = np.zeros((m, 3)), np.zeros((m, 3, 3))
        for k, kf in enumerate(self._drift_filters):
            cov[k] = kf.drift_covariance
            if self._drift_reported[k]:
                sdot, rdot = kf.drift
                est[k] = (sdot[0], sdot[1], rdot)
        return est, cov

    def _true_obstacle_image_drifts(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`obstacle_image_drifts` from the simulator's sphere velocities."""
        m = self.n_obstacles
        sdot, rdot = np.zeros((m, 2)), np.zeros(m)
        R_wc = self._T_wc[:3, :3]
        for k, sphere in enumerate(self.obstacles):
            C = self._obstacle_cams[k]
            Z = C[2]
            if not self.obstacle_present[k] or Z <= MIN_DEPTH:
                continue
            u = R_wc.T @ sphere.velocity
            x, y = project_points(C[None])[0]
            sdot[k] = ((u[0] - x * u[2]) / Z, (u[1] - y * u[2]) / Z)
            rdot[k] = -sphere.radius * u[2] / Z**2
        return sdot, rdot

    def obstacle_image_drift(self) -> tuple[np.ndarray, float]:
        """The single obstacle's drift ``(sdot_o (2,), dR_n/dt)`` (see :meth:`obstacle_image_drifts`).

        Raises:
            ValueError: when the env has more than one obstacle slot.
        """
        if self.n_obstacles != 1:
            raise ValueError(f"obstacle_image_drift() is the one-obstacle API, but this env has "
                             f"{self.n_obstacles} obstacle slots; use obstacle_image_drifts()")
        sdot, rdot = self.obstacle_image_drifts()
        return sdot[0], float(rdot[0])

    @property
    def obstacle(self) -> MovingSphere:
        """Obstacle slot 0 (the single obstacle of a one-obstacle config)."""
        return self.obstacles[0]

    def arm_state(self) -> dict[str, Any]:
        """The arm's kinematic state now, for a joint-space shield (issue 13's contract).

        Plain numpy/Python values computed from the analytic DH model (no PyBullet):

        * ``q``, ``q_min``, ``q_max`` ``(6,)`` rad; ``qd_max`` ``(6,)`` rad/s (the
          joint-rate limit); ``dt`` s.
        * ``J_cam`` ``(6, 6)``: ``[v; w] = J_cam @ qd``, the camera twist in the camera frame
          (the twist action's convention, :meth:`Puma560.camera_jacobian`).
        * ``sigma_min``, the smallest singular value of ``J_cam``; ``sigma_min_grad`` ``(6,)``,
          ``d sigma_min / dq = u^T (dJ_cam/dq_k) v`` with ``dJ_cam/dq_k`` analytic
          (:func:`~occlusion_ibvs_env.puma.camera_jacobian_derivatives`); ``sigma_min_gap``
          ``= sigma_5 - sigma_6``: where it is (nearly) 0 ``sigma_min`` is not differentiable
          and the gradient is that of one branch (see
          :func:`~occlusion_ibvs_env.puma.sigma_min_and_gradient`).
        * ``capsules``: ``names`` (L str: ``shoulder``, ``upper_arm``, ``forearm``, ``wrist``,
          ``camera``; the fixed pedestal is left out), world endpoints ``a``, ``b``
          ``(L, 3)``, ``radius`` ``(L,)``, and ``Ja``, ``Jb`` ``(L, 3, 6)`` with
          ``a_dot = Ja @ qd`` (world linear velocity). They equal the URDF's collision shapes.
        * ``spheres``: ``center``, ``velocity`` ``(M, 3)`` world (m, m/s, the true motion now),
          ``radius`` ``(M,)``, ``present`` ``(M,)`` bool (slots not in use read their parked
          state and must be skipped).

        Every array is a fresh copy.
        """
        frames = self._frames
        caps = self._capsules
        a, b = (x.copy() for x in self._capsule_endpoints())
        Ja, Jb = np.empty((caps.n, 3, 6)), np.empty((caps.n, 3, 6))
        capsule_jacobians(frames, caps.frame_index, a, b, Ja, Jb)
        # sigma_min_and_gradient's formula as a compiled loop; the values are the per-step ones
        U, _, Vt = _svd(self._J_cam)
        S = self._singular_values()
        grad = np.empty(6)
        sigma_min_gradient(frames, self._T_wc, U[:, -1], Vt[-1], grad)
        smin, gap = float(S[-1]), float(S[-2] - S[-1])
        spheres = self.obstacles
        return {
            "q": self._q.copy(),
            "q_min": JOINT_LIMITS[:, 0].copy(),
            "q_max": JOINT_LIMITS[:, 1].copy(),
            "qd_max": self.joint_rate_limit.copy(),
            "dt": float(self.dt),
            "J_cam": self._J_cam.copy(),
            "sigma_min": smin,
            "sigma_min_grad": grad,
            "sigma_min_gap": gap,
            "capsules": {"names": list(caps.names), "a": a, "b": b, "radius": caps.radius.copy(),
                         "Ja": Ja, "Jb": Jb},
            "spheres": {"center": np.array([s.position for s in spheres], dtype=float).reshape(-1, 3),
                        "velocity": np.array([s.velocity for s in spheres], dtype=float).reshape(-1, 3),
                        "radius": np.array([s.radius for s in spheres], dtype=float),
                        "present": self.obstacle_present.copy()},
        }

    @property
    def joint_angles(self) -> np.ndarray:
        return self._q.copy()

    @property
    def camera_pose(self) -> np.ndarray:
        """World pose (4x4) of the camera."""
        return self._T_wc.copy()

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = {} if options is None else options
        cfg = self.config.with_reset_options(options)  # the config's own checks, or ConfigError
        q0 = self._draw_episode(cfg, options, self.np_random)
        if cfg.clear_start and not _PLACEMENT_OPTIONS.intersection(options):
            draws = 1
            while (blocked := self._start_occlusion(q0)) is not None:
                if draws == START_DRAWS:
                    raise ConfigError(
                        f"clear_start: the start is occluded in each of {START_DRAWS} draws (last: feature "
                        f"{blocked[0]}'s line of sight meets sphere {blocked[1]}); move the obstacle off the "
                        f"start's lines of sight, or set clear_start=False to start occluded on purpose",
                        field="clear_start")
                q0 = self._draw_episode(cfg, options, self.np_random)
                draws += 1
        self._q = q0
        self._set_kinematics(q0)
        self._steps = 0
        self._sim_dirty = True
        self._reset_perception()
        obs, info = self._observe(action=np.zeros(6), commanded=np.zeros(6), executed=np.zeros(6),
                                  clipped=False, clamped=False)
        self._prev_error_px = info["feature_error_px"]
        self._ks_stale = True  # the compiled step reloads the episode's state (step_backend)
        info.update({k: 0.0 for k in _REWARD_TERMS})
        if self.render_mode == "human":
            self.render()
        return obs, info

    def _draw_episode(self, cfg: EnvConfig, options: dict, rng: np.random.Generator) -> np.ndarray:
        """Draw the episode's start pose and obstacles from ``rng``; returns the start joint angles.

        Order of the draws: the start-pose perturbation (redrawn until every feature is in
        view), then each obstacle's jitter (:meth:`_reset_obstacles`). A scene that draws
        more (the target pose, the obstacle count) overrides this.
        """
        q0 = self._draw_start(cfg, options, rng)
        self._reset_obstacles(cfg.obstacle_configs, rng)
        return q0

    def _start_occlusion(self, q0: np.ndarray) -> tuple[int, int] | None:
        """``(feature, sphere)`` of the first line of sight that a present sphere meets at the
        start pose ``q0`` (3-D segment test, the ground truth's), or ``None`` when all are clear."""
        T = self.robot.camera_pose(q0)
        P = self.camera.to_camera(T, self.target_world)
        for k, sphere in enumerate(self.obstacles):
            if self.obstacle_present[k]:
                hit = segment_sphere_occluded(P, self.camera.to_camera(T, sphere.position), sphere.radius)
                if hit.any():
                    return int(np.argmax(hit)), k
        return None

    def _draw_start(self, cfg: EnvConfig, options: dict, rng: np.random.Generator) -> np.ndarray:
        """The start joint angles: the option, or the configured ones perturbed (redrawn until in view)."""
        if "initial_joint_angles_deg" in options:
            q0 = np.radians(cfg.initial_joint_angles_deg)
            if not np.all(self._visible(q0)):
                raise ConfigError(f"invalid reset option: initial_joint_angles_deg = "
                                  f"{options['initial_joint_angles_deg']!r} puts target features out of view",
                                  field="initial_joint_angles_deg")
        else:
            q0 = self._q_initial.copy()
            if cfg.initial_joint_noise_deg > 0:
                for _ in range(100):
                    q_try = q0 + np.radians(rng.uniform(-cfg.initial_joint_noise_deg, cfg.initial_joint_noise_deg, 6))
                    q_try = np.clip(q_try, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
                    if np.all(self._visible(q_try)):
                        q0 = q_try
                        break
        self._q_start = q0
        return q0

    def step(self, action):
        a = np.asarray(action, dtype=float)
        if a.shape != (6,):
            raise ValueError(f"action must have shape (6,), got shape {a.shape}: {action!r}")
        if self._ks is not None:
            if not np.isfinite(a).all():
                raise ValueError(f"action must be finite, got {action!r}")
            return self._step_compiled(a)
        lo, hi = a.min(), a.max()
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"action must be finite, got {action!r}")
        clipped = bool(lo < -1.0 or hi > 1.0)
        if clipped:
            a = np.minimum(np.maximum(a, -1.0), 1.0)
        J = self._J_cam
        lim = JOINT_LIMITS
        if self.action_mode == "joint_velocity":
            # joint rates executed exactly; only a joint that would cross its limit is clamped
            qd_cmd = a * self.joint_rate_limit
            commanded = J @ qd_cmd
            qdot = qd_cmd.copy()
            q_new = self._q + qdot * self.dt
            hit = (q_new < lim[:, 0]) | (q_new > lim[:, 1])
            limit_hit = bool(hit.any())
            if limit_hit:
                q_new[hit] = np.minimum(np.maximum(q_new[hit], lim[hit, 0]), lim[hit, 1])
                qdot[hit] = (q_new[hit] - self._q[hit]) / self.dt
            clamped = limit_hit
            executed = J @ qdot
        else:
            commanded = a * self.twist_scale
            # damped least squares: qdot = J^T (J J^T + lambda^2 I)^-1 V
            JJt = J @ J.T + self._damping_eye
            _, x, fail = _dposv(JJt, commanded)
            qdot = J.T @ (x if fail == 0 else np.linalg.lstsq(JJt, commanded, rcond=None)[0])
            qd_cmd = qdot
            clamped = False
            peak = float(np.abs(qdot).max()) / self._rate_limit
            if peak > 1.0:
                qdot = qdot / peak
                clamped = True
            q_new = self._q + qdot * self.dt
            limit_hit = bool((q_new < lim[:, 0]).any() or (q_new > lim[:, 1]).any())
            if limit_hit:
                q_new = np.minimum(np.maximum(q_new, lim[:, 0]), lim[:, 1])
                qdot = (q_new - self._q) / self.dt
                clamped = True
            executed = J @ qdot
            # damped least squares alone also bends the twist near a singularity: flag that too
            dev = executed - commanded
            if float(dev @ dev) > _TRACKING_TOL**2 * max(1.0, float(commanded @ commanded)):
                clamped = True
        self._q = q_new
        self._set_kinematics(q_new)
        for sphere in self.obstacles:
            sphere.step(self.dt)
        self._steps += 1
        self._sim_dirty = True

        obs, info = self._observe(a, commanded, executed, clipped, clamped, qd_cmd, qdot, limit_hit)
        reward, terms = self._reward(a, info)
        info.update(terms)
        terminated = info["failure"] != "" or (self.config.terminate_on_success and info["is_success"])
        truncated = (not terminated) and self._steps >= self.config.max_steps
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        if self.render_mode == "human":
            self._sync_sim(gui=True)
            return None
        return self.render_camera() if self.render_view == "camera" else self.render_external()

    def render_camera(self) -> np.ndarray:
        """The eye-in-hand camera image ``(H, W, 3)`` uint8, with the feature/obstacle overlay."""
        from occlusion_ibvs_env.render import draw_overlay

        self._sync_sim()
        cam = self.camera
        img = self._sim.render(self._T_wc, cam.width, cam.height, cam.fov_y_deg)
        last = self._last
        discs = []
        for k, sphere in enumerate(self.obstacles):
            C = self._obstacle_cams[k]
            if not self.obstacle_present[k] or C[2] <= MIN_DEPTH:
                continue
            s_o = project_points(C[None])[0]
            radius_px = cam.focal_px * sphere_image_radius(s_o[0], s_o[1], C[2], sphere.radius, "disc")
            cone = sphere_image_radius(s_o[0], s_o[1], C[2], sphere.radius, "cone")
            discs.append((cam.to_pixels(s_o), radius_px, cam.focal_px * cone if np.isfinite(cone) else None))
        return draw_overlay(
            img,
            current_px=cam.to_pixels(last["true_features"].reshape(-1, 2)),
            desired_px=self._desired_px,
            measured_px=cam.to_pixels(last["features"].reshape(-1, 2).astype(float)),
            occluded=last["occluded"],
            obstacles=discs,
        )

    def render_external(self) -> np.ndarray:
        """A third-person view ``(H, W, 3)`` of the arm, the target and the obstacle."""
        self._sync_sim()
        look_at = 0.5 * (np.array([0.0, 0.0, 0.6]) + self.target_world.mean(axis=0))
        eye = look_at + np.array([-0.2, 1.7, 0.5])
        z = look_at - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])  # right = forward x up; then y = z x x points down
        x /= np.linalg.norm(x)
        pose = np.eye(4)
        pose[:3, :3] = np.column_stack((x, np.cross(z, x), z))
        pose[:3, 3] = eye
        return self._sim.render(pose, self.config.render_width, self.config.render_height, 50.0, far=10.0)

    def close(self):
        if self._sim is not None:
            self._sim.close()
            self._sim = None

    # ------------------------------------------------------------------ internals
    def _set_target(self, points_world: np.ndarray, board_pose: np.ndarray, board_half: float):
        """Place the target: world feature points, board pose and size; desired features follow."""
        self.target_world, self._board_pose, self._board_half = points_world, board_pose, board_half
        P_des = self.camera.to_camera(self._T_desired, self.target_world)
        self._desired = project_points(P_des).astype(np.float32).reshape(-1)
        self._desired_px = self.camera.to_pixels(self._desired.reshape(-1, 2).astype(float))
        self.desired_depths = P_des[:, 2].copy()
        self._desired_flat = self._desired.astype(float)
        self._target_dirty = True

    def _reset_obstacles(self, configs, rng, present=None):
        """New spheres for the episode: each config's start and speed jittered from ``rng``.

        Draws, per slot in order, the start jitter (3 uniforms) then the speed jitter (1),
        each only when non-zero. ``present`` (``(M,)`` bool, default all) marks padded slots.
        """
        for k, oc in enumerate(configs):
            start, end, speed = np.array(oc.start), np.array(oc.end), oc.speed
            if oc.start_jitter > 0:
                jitter = rng.uniform(-oc.start_jitter, oc.start_jitter, 3)
                start, end = start + jitter, end + jitter
            if oc.speed_jitter > 0:
                speed *= 1.0 + rng.uniform(-oc.speed_jitter, oc.speed_jitter)
            self.obstacles[k] = MovingSphere(oc.radius, start, end, speed, oc.motion)
        self.obstacle_present = (np.ones(self.n_obstacles, dtype=bool) if present is None
                                 else np.asarray(present, dtype=bool).copy())

    def _set_kinematics(self, q: np.ndarray):
        frames = dh_frames(q)
        self._frames = frames
        self._J_cam, self._T_wc = self.robot.camera_jacobian(q, frames)
        self._svd = None
        self._cap_ab = None
        self._ks_stale = True  # a state set from outside the compiled step: reload it there
        self._ks_sigma_min = None

    # ------------------------------------------------------------------ the compiled step
    def _init_step_backend(self, cfg: EnvConfig):
        """:attr:`EnvConfig.step_backend`: a one-row :class:`~occlusion_ibvs_env._kernel_state.KernelState`
        when the compiled step runs (``self._ks``), else ``None``; ``self.step_backend`` names it."""
        self._ks = None
        self.step_backend = "numpy"
        if cfg.step_backend == "numpy":
            return
        from occlusion_ibvs_env.vector import check_vector_config  # (vector imports this module)

        try:
            check_vector_config(cfg, type(self))
        except ConfigError as err:
            if cfg.step_backend == "compiled":
                raise ConfigError(f"EnvConfig.step_backend = 'compiled' is not available for this env: {err} "
                                  "(step_backend 'auto' or 'numpy' runs the numpy step)",
                                  field="step_backend") from err
            return
        from occlusion_ibvs_env._kernel_state import KernelState

        self._ks = KernelState(self, 1)
        self.step_backend = "compiled"
        self._ks_active = np.ones(1, dtype=bool)
        self._ks_row = np.zeros(1, dtype=np.int64)
        self._ks_action = np.zeros((1, 6))
        self._ks_noise = np.zeros((1, 1, 2 * self.n_features + 2 * self.n_obstacles))
        self._ks_sig: tuple = ((), [])
        self._ks_scratch = self._ks.outputs()  # the per-step scalars, reused (read at once)

    def _ks_signature(self) -> tuple:
        """What the kernel's row was loaded from or left behind, as the public state reads now:
        the target points and ``obstacle_present`` (identity and contents), and per sphere the
        object, its ``position`` and ``velocity`` (identity and contents: ``+=`` on an array is
        in place), ``radius``, ``speed``, ``motion``, ``start`` and ``end``."""
        tw, op = self.target_world, self.obstacle_present
        refs = [tw, op]
        sig = [id(tw), tw.tobytes(), id(op), op.tobytes()]
        for o in self.obstacles:
            refs += [o, o.position, o.velocity, o.start, o.end]
            sig += [id(o), id(o.position), o.position.tobytes(), id(o.velocity), o.velocity.tobytes(), o.radius,
                    o.speed, o.motion, id(o.start), id(o.end)]
        # (ids compare objects safely only while those objects live: the signature holds them)
        return tuple(sig), refs

    def _ks_in_sync(self) -> bool:
        """Whether the kernel's row still holds the env's state: nothing was reset or set from
        outside since the last compiled step, neither by :meth:`_set_kinematics` nor on the
        public state :meth:`_ks_signature` covers (a sphere moved, resized, re-pathed or
        rebound, in place or not; the target or the present mask changed). Private arrays
        (``_q`` and the like) are read again only through :meth:`_set_kinematics`."""
        return not self._ks_stale and self._ks_signature()[0] == self._ks_sig[0]

    def _step_compiled(self, a: np.ndarray):
        """:meth:`step` as one call of :func:`~occlusion_ibvs_env._vector_kernels.step_kernel` on
        one row (``a``: a finite ``(6,)`` float action, not yet clipped; the kernel clips it and
        reports that). The same draws as the numpy step: ``2 n + 2 M`` normals from
        ``np_random`` when there is noise. Returns what :meth:`step` returns."""
        ks = self._ks
        if not self._ks_in_sync():
            ks.load(0, self)
            self._ks_stale = False
        self._ks_action[0] = a
        has_noise = self._noise_std > 0
        if has_noise:
            self._ks_noise[0, 0] = self.np_random.normal(0.0, self._noise_std, self._ks_noise.shape[2])
        out = ks.outputs(self._ks_scratch)
        ks.step(self._ks_active, self._ks_action, self._ks_noise, self._ks_row, has_noise, out)
        # the env's state after the step, as the numpy step leaves it (fresh arrays)
        self._q = ks.q[0].copy()
        self._J_cam = ks.J[0].copy()
        self._T_wc = ks.T[0].copy()
        self._frames = ks.frames[0].copy()
        self._svd = None
        self._cap_ab = None
        self._obstacle_cams = ks.ob_cam[0].copy()  # (each present sphere's; the numpy step's to_camera)
        for k, sphere in enumerate(self.obstacles):
            if sphere.speed != 0.0:
                sphere.position = ks.ob_pos[0, k].copy()
                sphere.velocity = ks.ob_vel[0, k].copy()
                sphere._travelled = float(ks.ob_travelled[0, k])
        self._ks_sig = self._ks_signature()
        self._steps += 1
        self._sim_dirty = True
        true_centers = out["true_centers"][0]
        centers, depths, radii = out["obstacle_center"][0], out["obstacle_depth"][0], out["obstacle_radius"][0]
        if self._hide_unseen:
            self._hide_unseen_obstacles(true_centers, radii, centers, depths)
        obs = {
            "features": out["features"][0],
            "desired_features": self._desired.copy(),
            "feature_depths": out["feature_depths"][0],
            "obstacle_center": centers,
            "obstacle_depth": depths,
            "obstacle_radius": radii,
        }
        failure = _FAILURE_NAMES[int(out["code"][0])]
        is_success = bool(out["is_success"][0])
        n_occ = int(out["n_occ"][0])
        out_of_view = bool(out["out_of_view"][0])
        collision = bool(out["collision"][0])
        err_px = float(out["err_px"][0])
        flat, occluded = out["true_features"][0], out["occluded"][0]
        info = {
            "true_features": flat,
            "true_obstacle_center": (float(true_centers[0, 0]), float(true_centers[0, 1])),
            "true_obstacle_centers": true_centers,
            "occluded": occluded,
            "occluded_pairs": out["pairs"][0],
            "n_occluded": n_occ,
            "min_distance_px": float(out["min_dist"][0]),
            "feature_error_px": err_px,
            "out_of_view": out_of_view,
            "cost": 1.0 if (n_occ > 0 or out_of_view or collision) else 0.0,
            "is_success": is_success,
            "failure": failure,
            "action_clipped": bool(out["clipped"][0]),
            "twist_clamped": bool(out["clamped"][0]),
            "commanded_twist": out["commanded"][0],
            "executed_twist": out["executed"][0],
            "commanded_joint_rates": out["commanded_rates"][0],
            "joint_rates": out["rates"][0],
            "joint_limit_hit": bool(out["limit_hit"][0]),
            "collision": collision,
            "min_clearance_m": float(out["min_clearance"][0]),
            "capsule_clearance_m": out["clearance"][0],
            "joint_limit_margin_rad": float(out["margin"][0]),
            "jacobian_sigma_min": float(out["sigma_min"][0]),
        }
        self._ks_sigma_min = info["jacobian_sigma_min"]
        terms = out["terms"][0].tolist()
        for key, value in zip(_REWARD_TERMS, terms, strict=True):
            info[key] = value
        self._prev_error_px = err_px
        self._last = {"true_features": flat, "features": obs["features"], "occluded": occluded}
        terminated = failure != "" or (self.config.terminate_on_success and is_success)
        truncated = (not terminated) and self._steps >= self.config.max_steps
        if self.render_mode == "human":
            self.render()
        return obs, float(out["reward"][0]), terminated, truncated, info

    def _capsule_endpoints(self) -> tuple[np.ndarray, np.ndarray]:
        """World capsule endpoints ``(a, b)`` of the current state (those of the last ground truth)."""
        if self._cap_ab is None:
            self._arm_ground_truth()
        return self._cap_ab

    def _singular_values(self) -> np.ndarray:
        """Singular values of the current camera Jacobian (descending), computed once per state.

        Every step needs ``sigma_min`` (``info["jacobian_sigma_min"]``); only :meth:`arm_state`
        needs the singular vectors, so the per-step call skips them (``dgesdd`` without
        ``U, V``, 30 % cheaper) and :meth:`arm_state` reports these same values. After a
        compiled step the smallest is the step's own ``sigma_min`` (the kernel's one-sided
        Jacobi, within ``1e-12`` of LAPACK's), so the two readers still see one number.
        """
        if self._svd is None:
            _, S, _, info = _dgesdd(self._J_cam, compute_uv=0)
            S = S if info == 0 else np.linalg.svd(self._J_cam, compute_uv=False)
            if self._ks_sigma_min is not None:
                S[-1] = self._ks_sigma_min
            self._svd = S
        return self._svd

    def _visible(self, q: np.ndarray) -> np.ndarray:
        T = self.robot.camera_pose(q)
        P = self.camera.to_camera(T, self.target_world)
        if np.any(P[:, 2] <= MIN_DEPTH):
            return np.zeros(self.n_features, dtype=bool)
        return self.camera.in_image(project_points(P))

    def _sync_sim(self, gui: bool = False):
        if self._sim is None:
            from occlusion_ibvs_env.sim import BulletSim

            cfg = self.config
            self._sim = BulletSim(puma_urdf(cfg.camera_offset, np.radians(cfg.camera_rpy_deg)), gui=gui)
            for i in range(self.n_features):
                self._sim.add_sphere(f"feature{i}", MARKER_RADIUS, rgba=(0.05, 0.05, 0.05, 1.0))
            self._sim_radii = {}
            self._sim_dirty = self._target_dirty = True
        if self._target_dirty:
            self._sim.remove("target")
            self._sim.add_board("target", self._board_pose, [self._board_half, self._board_half, 0.002])
            for i, p in enumerate(self.target_world):
                self._sim.set_position(f"feature{i}", p)
            self._target_dirty = False
        if self._sim_dirty:
            self._sim.set_joint_angles(self._q)
            for k, sphere in enumerate(self.obstacles):
                name = _obstacle_body(k)
                if self._sim_radii.get(name) != sphere.radius:  # a new radius needs a new visual shape
                    self._sim.remove(name)
                    self._sim.add_sphere(name, sphere.radius, rgba=_OBSTACLE_RGBA[k % len(_OBSTACLE_RGBA)],
                                         segments=_SPHERE_SEGMENTS if self._perception is not None else None)
                    self._sim_radii[name] = sphere.radius
                self._sim.set_position(name, sphere.position if self.obstacle_present[k] else _PARKED)
            self._sim_dirty = False

    def _arm_ground_truth(self) -> dict[str, Any]:
        """3-D arm facts of the current state: capsule-sphere clearances, limits, sigma_min.

        The surface distance of every capsule (:attr:`arm_state`'s, the URDF's collision
        shapes) to every present sphere, by :func:`ibvs_geometry.capsule_sphere_distance`'s
        formula; an absent slot reads :data:`NO_OBSTACLE_CLEARANCE`.
        """
        caps = self._capsules
        obstacles = self.obstacles
        centers = np.array([o.position for o in obstacles], dtype=float).reshape(-1, 3)
        radii = np.array([o.radius for o in obstacles], dtype=float)
        a, b = np.empty((caps.n, 3)), np.empty((caps.n, 3))
        clear = np.empty((caps.n, len(obstacles)))
        min_clear = float(capsule_clearances(self._frames, caps.frame_index, caps.local_a, caps.local_b, caps.radius,
                                             centers, radii, self.obstacle_present, NO_OBSTACLE_CLEARANCE,
                                             a, b, clear))
        self._cap_ab = (a, b)
        q = self._q
        margin = float(min((q - JOINT_LIMITS[:, 0]).min(), (JOINT_LIMITS[:, 1] - q).min()))
        return {
            "collision": min_clear < 0.0,
            "min_clearance_m": min_clear,
            "capsule_clearance_m": clear,
            "joint_limit_margin_rad": margin,
            "jacobian_sigma_min": float(self._singular_values()[-1]),
        }

    def _observe(self, action, commanded, executed, clipped, clamped, commanded_rates=None, rates=None,
                 limit_hit=False):
        """Observation and info of the current state.

        Projection, pixels, ``R / Z_o``, ``Dis`` and the occlusion test are
        :mod:`ibvs_geometry`'s functions (a sphere centre's ``X/Z, Y/Z`` is written out on
        scalars: the same division, without an array round trip per sphere), the frames
        :class:`PinholeCamera`'s. The noise
        vector has ``2 n + 2 M`` entries (features, then each slot's centre, drawn for every
        slot so the stream does not depend on which are present).
        """
        cam = self.camera
        f = cam.focal_px
        n, m = self.n_features, self.n_obstacles
        P = cam.to_camera(self._T_wc, self.target_world)
        Z = P[:, 2]
        behind = bool((Z <= MIN_DEPTH).any())
        # a point behind the camera is projected from depth MIN_DEPTH: finite values, and the
        # step is flagged (failure "feature_behind_camera", terminated)
        s_true = project_points(np.column_stack((P[:, :2], np.maximum(Z, MIN_DEPTH))) if behind else P)
        if self._noise_std > 0:
            noise = self.np_random.normal(0.0, self._noise_std, 2 * n + 2 * m)
        else:
            noise = np.zeros(2 * n + 2 * m)
        flat = s_true.reshape(-1)
        features = np.minimum(np.maximum(flat + noise[: 2 * n], -_COORD_BOUND), _COORD_BOUND)
        bo, db = _OBSTACLE_BOUND, _DEPTH_BOUND
        centers, depths, radii, true_centers, pair_columns = [], [], [], [], []
        min_dist_px = math.inf
        inside = False
        for k, sphere in enumerate(self.obstacles):
            if not self.obstacle_present[k]:  # a padded slot: nothing there
                centers += (bo, bo)
                depths.append(0.0)
                radii.append(0.0)
                true_centers.append((bo, bo))
                pair_columns.append(None)
                continue
            C = cam.to_camera(self._T_wc, sphere.position)
            self._obstacle_cams[k] = C
            R_obs = sphere.radius
            cx, cy, cz = float(C[0]), float(C[1]), float(C[2])
            depths.append(min(max(cz, -db), db))
            if cz > MIN_DEPTH:
                xo, yo = cx / cz, cy / cz  # project_points on one point, as scalars (same IEEE division)
                true_centers.append((xo, yo))
                j = 2 * n + 2 * k
                centers += (min(max(xo + noise[j], -bo), bo), min(max(yo + noise[j + 1], -bo), bo))
                radius_n = sphere_image_radius(xo, yo, cz, R_obs, "disc")
                radii.append(min(radius_n, bo))
                min_dist_px = min(min_dist_px, f * min_feature_obstacle_distance(s_true, (xo, yo), radius_n))
            else:  # behind the camera: no image
                true_centers.append((bo, bo))
                centers += (bo, bo)
                radii.append(0.0)
            pair_columns.append(None if behind else segment_sphere_occluded(P, C, R_obs))
            inside = inside or cx * cx + cy * cy + cz * cz <= R_obs * R_obs
        if behind:  # every line of sight counts as lost (the episode ends on this step)
            occluded = np.ones(n, dtype=bool)
            pairs = np.repeat(self.obstacle_present[None, :], n, axis=0)
        elif m == 1:
            occluded = pair_columns[0] if pair_columns[0] is not None else np.zeros(n, dtype=bool)
            pairs = occluded.reshape(n, 1).copy()
        else:
            pairs = np.column_stack([np.zeros(n, dtype=bool) if c is None else c for c in pair_columns])
            occluded = pairs.any(axis=1)
        e = (flat - self._desired_flat) * f
        ex, ey = e[0::2], e[1::2]
        err_px = float(np.sqrt(ex * ex + ey * ey).mean())
        pix = normalized_to_pixels(s_true, f, self._principal)
        in_view = (not behind) and bool(((pix >= 0.0) & (pix <= self._image_size)).all())
        arm = self._arm_ground_truth()
        failure = ""
        if behind:
            failure = "feature_behind_camera"
        elif not in_view:
            failure = "feature_out_of_view"
        elif inside:
            failure = "camera_inside_obstacle"
        elif arm["collision"]:
            failure = "arm_collision"
        n_occ = int(occluded.sum())
        extra_info = {}
        obs_depths = Z
        if self._perception is not None:
            features, obs_depths, centers, depths, radii, extra_info = self._perceive(
                executed, Z, depths, radii, s_true)
        elif self._hide_unseen:
            self._hide_unseen_obstacles(true_centers, radii, centers, depths)
        obs = {
            "features": features.astype(np.float32),
            "desired_features": self._desired.copy(),
            "feature_depths": np.minimum(np.maximum(obs_depths, 0.0), _DEPTH_BOUND).astype(np.float32),
            "obstacle_center": np.array(centers, dtype=np.float32),
            "obstacle_depth": np.array(depths, dtype=np.float32),
            "obstacle_radius": np.array(radii, dtype=np.float32),
        }
        if self._perception is not None:
            obs["feature_valid"] = extra_info["feature_valid"].astype(np.float32)
        if self._drift_filters is not None:
            extra_info.update(self._filter_drifts(obs, executed))
        info = {
            "true_features": flat,
            "true_obstacle_center": true_centers[0],
            "true_obstacle_centers": np.array(true_centers, dtype=float),
            "occluded": occluded,
            "occluded_pairs": pairs,
            "n_occluded": n_occ,
            "min_distance_px": min_dist_px,
            "feature_error_px": err_px,
            "out_of_view": not in_view,
            "cost": 1.0 if (n_occ > 0 or not in_view or arm["collision"]) else 0.0,
            "is_success": err_px <= self.config.success_threshold_px and failure == "",
            "failure": failure,
            "action_clipped": clipped,
            "twist_clamped": clamped,
            "commanded_twist": commanded,
            "executed_twist": executed,
            "commanded_joint_rates": np.zeros(6) if commanded_rates is None else commanded_rates,
            "joint_rates": np.zeros(6) if rates is None else rates,
            "joint_limit_hit": bool(limit_hit),
            **arm,
            **extra_info,
        }
        self._last = {"true_features": flat, "features": obs["features"], "occluded": occluded}
        return obs, info

    # ------------------------------------------------------------------ perception (image mode)
    def _init_perception(self, cfg: EnvConfig):
        """The detector of ``features_from="image"`` and the drift filters of ``obstacle_drift="estimated"``."""
        self._perception = None
        self._drift_filters = None
        self._drift_reported = np.zeros(self.n_obstacles, dtype=bool)
        self._hide_unseen = cfg.features_from == "projection" and cfg.obstacle_out_of_view == "absent"
        self._unseen_steps = np.zeros(self.n_obstacles, dtype=int)
        if cfg.features_from == "image":
            s = cfg.image_scale
            self._image_wh = (int(round(s * cfg.image_width)), int(round(s * cfg.image_height)))
            self._image_focal = cfg.focal_px * s
            self._image_principal = tuple(s * p for p in cfg.principal)
            self._perception = ImagePerception(cfg.target_local_points, self._desired.reshape(-1, 2),
                                               self._image_focal, self._image_principal, self.obstacles[0].radius)
        if cfg.drift_source == "estimated":
            if cfg.features_from == "image":
                std = _IMAGE_OBSTACLE_STD_PX / self._image_focal
            else:
                std = max(cfg.noise_std_normalized, 1e-6)
            self._drift_filters = [ObstacleKalman(o.radius, std) for o in self.obstacles]

    def _hide_unseen_obstacles(self, true_centers, radii, centers, depths):
        """``obstacle_out_of_view="absent"`` (projection mode): the slots that
        :func:`unseen_obstacles` hides this step (true image disc of centre ``true_centers[k]``
        and radius ``radii[k]``) are written as absent into ``centers``/``radii``/``depths`` (in place)."""
        self._unseen_steps, hide = unseen_obstacles(true_centers, radii, self.obstacle_present,
                                                    self._unseen_steps, self.config.image_bounds)
        for k in np.flatnonzero(hide):
            centers[2 * k], centers[2 * k + 1] = _OBSTACLE_BOUND, _OBSTACLE_BOUND
            depths[k] = 0.0
            radii[k] = 0.0

    def _reset_perception(self):
        self._unseen_steps[:] = 0
        if self._perception is not None:
            self._perception.reset()
        if self._drift_filters is not None:
            for kf in self._drift_filters:
                kf.reset()
            self._drift_reported[:] = False

    def camera_image(self) -> np.ndarray:
        """The full camera frame ``(h, w, 3)`` uint8 of image mode (no overlay; ``image_scale`` applied)."""
        self._sync_sim()
        w, h = self._image_wh
        return self._sim.render(self._T_wc, w, h, self.camera.fov_y_deg)

    def detection_image(self) -> np.ndarray:
        """What the detector reads each step: :meth:`camera_image`'s pixels wherever they are dark or red.

        Rendered window by window (:mod:`occlusion_ibvs_env.windowed`): only the blocks around
        the marker and obstacle spheres, each the same block of the full frame (up to a rare
        pixel at a triangle's edge: float32 rounding), on a white frame (the renderer's
        background); the full frame itself when a part
        of the arm may be in view, a sphere reaches the near plane, or the GUI is open. The
        detector's output is a function of the dark and the red mask only, so it is the same
        as on :meth:`camera_image` (``tests/test_windowed_render.py``), at a fraction of the
        cost (docs/RESULTS.md, "Image features: speed").
        """
        self._sync_sim()
        sim = self._sim
        w, h = self._image_wh
        plan = None if sim.gui else self._window_plan()
        if plan is None:
            return self.camera_image()
        names = [_obstacle_body(k) for k in range(self.n_obstacles)]
        img = np.full((h, w, 3), 255, dtype=np.uint8)
        sim.set_visible("robot", False)
        try:
            for (col, row, ww, hh), shown in plan:
                for k, name in enumerate(names):
                    sim.set_visible(name, k in shown)
                img[row:row + hh, col:col + ww] = sim.render(self._T_wc, w, h, self.camera.fov_y_deg,
                                                             window=(col, row, ww, hh))
        finally:
            sim.set_visible("robot", True)
            for name in names:
                sim.set_visible(name, True)
        return img

    def _window_plan(self) -> list | None:
        """:func:`occlusion_ibvs_env.windowed.plan_windows` for the bodies as PyBullet holds them now."""
        sim = self._sim
        w, h = self._image_wh
        markers = [(sim.position(f"feature{i}"), MARKER_RADIUS) for i in range(self.n_features)]
        obstacles = [(sim.position(name), self._sim_radii[name])
                     for name in (_obstacle_body(k) for k in range(self.n_obstacles))]
        return plan_windows(self._T_wc, w, h, self.camera.fov_y_deg, CAMERA_NEAR, CAMERA_FAR, markers, obstacles,
                            sim.visual_capsules("robot"))

    def _perceive(self, executed, Z_true, depths, radii, s_true):
        """Image mode: render, detect, PnP, fit the sphere; returns the observed quantities and info.

        The obstacle slot (one sphere) reads the cone fit; when the sphere is not found it
        reads the filter's prediction for up to ``_COAST_STEPS`` steps after the last
        detection, then centre ``(10, 10)``, depth 0 and radius 0 (a slot to skip).
        """
        img = self.detection_image()
        meas = self._perception.measure(img, executed, self.dt)
        bo = _OBSTACLE_BOUND
        features = np.minimum(np.maximum(meas.features.reshape(-1), -_COORD_BOUND), _COORD_BOUND)
        obs_depths = Z_true if self.config.depths_from == "exact" else meas.depths
        sphere = meas.obstacle
        kf = self._drift_filters[0] if self._drift_filters is not None else None
        if kf is not None:
            z = None if sphere is None else np.array([sphere[0][0], sphere[0][1], sphere[2]])
            if z is None and kf.initialised and kf.age + 1 >= _COAST_STEPS:
                kf.reset()  # lost for too long: start again at the next detection
            std = None if sphere is None else sphere_measurement_std_px(sphere[3], _IMAGE_OBSTACLE_STD_PX) / \
                self._image_focal
            kf.step(z, executed, self.dt, std)
        if sphere is not None:
            (xo, yo), zo, rn, _ = sphere
            centers, o_depths, o_radii = [min(max(xo, -bo), bo), min(max(yo, -bo), bo)], [min(zo, _DEPTH_BOUND)], \
                [min(rn, bo)]
        elif kf is not None and kf.initialised:
            x, y, r = kf.x[:3]
            zo = self.obstacles[0].radius / max(r, 1e-6)
            centers, o_depths, o_radii = [min(max(x, -bo), bo), min(max(y, -bo), bo)], [min(zo, _DEPTH_BOUND)], \
                [min(max(r, 0.0), bo)]
        else:
            centers, o_depths, o_radii = [bo, bo], [0.0], [0.0]
        info = {
            "feature_valid": meas.valid.copy(),
            "feature_status": meas.status.copy(),
            "feature_detected": meas.detected.reshape(-1).copy(),
            "pnp_ok": meas.pnp_ok,
            "obstacle_detected": sphere is not None,
            "true_feature_depths": np.asarray(Z_true, dtype=float).copy(),
            "true_obstacle_depths": np.array(depths, dtype=float),
            "true_obstacle_radii": np.array(radii, dtype=float),
        }
        return features, obs_depths, centers, o_depths, o_radii, info

    def _filter_drifts(self, obs, executed) -> dict:
        """One Kalman step per obstacle slot on the observed centre and radius (``obstacle_drift="estimated"``).

        Projection mode feeds the noisy centre and the radius of the observation; image
        mode has already fed the cone fit (:meth:`_perceive`; no measurement when the
        sphere was not found, std from :func:`sphere_measurement_std_px`). A slot lost for
        ``_COAST_STEPS`` steps restarts its filter at the next detection.
        """
        centers = obs["obstacle_center"].reshape(-1, 2).astype(float)
        for k, kf in enumerate(self._drift_filters):
            if self._perception is None:  # (image mode stepped its filter in _perceive)
                r = float(obs["obstacle_radius"][k])
                z = None if (r <= 0 or obs["obstacle_depth"][k] <= 0) else np.array([*centers[k], r])
                if z is None and kf.initialised and kf.age + 1 >= _COAST_STEPS:
                    kf.reset()  # lost for too long: start again at the next detection
                kf.step(z, executed, self.dt)
            self._drift_reported[k] = kf.initialised and obs["obstacle_radius"][k] > 0
        est, cov = self.obstacle_drift_estimates()
        sdot, rdot = self._true_obstacle_image_drifts()
        return {"obstacle_drift_estimate": est, "obstacle_drift_covariance": cov,
                "true_obstacle_drifts": np.column_stack((sdot, rdot))}

    def _reward(self, action, info) -> tuple[float, dict[str, float]]:
        cfg = self.config
        err = info["feature_error_px"]
        terms = {
            "reward_error": -cfg.reward_error_weight * err / 100.0,
            "reward_progress": cfg.reward_progress_weight * (self._prev_error_px - err) / 100.0,
            "reward_occlusion": -cfg.reward_occlusion_weight * info["n_occluded"] / self.n_features,
            "reward_success": cfg.reward_success_bonus if info["is_success"] else 0.0,
            "reward_failure": -cfg.reward_failure_penalty if info["failure"] else 0.0,
            "reward_action": -cfg.reward_action_weight * float(action @ action),
        }
        self._prev_error_px = err
        return float(sum(terms.values())), terms


_OBSTACLE_RGBA = ((0.85, 0.15, 0.1, 1.0), (0.9, 0.55, 0.1, 1.0), (0.6, 0.2, 0.75, 1.0), (0.15, 0.5, 0.8, 1.0))


def _obstacle_body(k: int) -> str:
    """PyBullet body name of obstacle slot ``k`` (``"obstacle"`` for slot 0, as before)."""
    return "obstacle" if k == 0 else f"obstacle{k}"


#: Segments of the image-mode obstacle mesh (PyBullet's own sphere is coarse enough to bias
#: the cone fit's depth by 6 %; this mesh's silhouette is within 1e-4 of the radius).
_SPHERE_SEGMENTS = 96
#: Steps an undetected obstacle is still reported from its Kalman prediction (image mode).
_COAST_STEPS = 10
#: Pixel std of the measured obstacle centre and radius assumed by the image-mode filter
#: (docs/RESULTS.md, perception study: the cone fit's centre error is below 0.2 px when the
#: sphere is fully in view, a few px from a short arc at the image border).
_IMAGE_OBSTACLE_STD_PX = 0.5

#: ``info["failure"]`` by the compiled step's failure code (0: none; ``_vector_kernels``' order).
_FAILURE_NAMES = ("", "feature_behind_camera", "feature_out_of_view", "camera_inside_obstacle", "arm_collision")

_REWARD_TERMS = ("reward_error", "reward_progress", "reward_occlusion", "reward_success",
                 "reward_failure", "reward_action")


def unseen_obstacles(true_centers, radii, rows, unseen, bounds) -> tuple[np.ndarray, np.ndarray]:
    """The ``obstacle_out_of_view="absent"`` rule, for the single env and (batched) the vector env.

    A slot with ``rows`` set (present; in the vector env also stepped) whose true image disc
    (centre ``true_centers[..., k, :]``, radius ``radii[..., k]``, read as the observed float32
    value; ``r <= 0``, behind the camera, counts as out) lies wholly outside ``bounds = (x0,
    x1, y0, y1)`` adds one to its count ``unseen``; any other such slot resets it to 0; slots
    without ``rows`` keep theirs. Returns ``(unseen, hide)``: the new counts and the slots
    counted more than ``_COAST_STEPS`` steps in a row, which read as absent.
    """
    x0, x1, y0, y1 = bounds
    c = np.asarray(true_centers, dtype=float)
    r = np.asarray(radii, dtype=np.float32).astype(float)
    dx = np.maximum(np.maximum(x0 - c[..., 0], c[..., 0] - x1), 0.0)
    dy = np.maximum(np.maximum(y0 - c[..., 1], c[..., 1] - y1), 0.0)
    out = (r <= 0.0) | (dx * dx + dy * dy > r * r)
    unseen = np.where(rows, np.where(out, unseen + 1, 0), unseen)
    return unseen, rows & (unseen > _COAST_STEPS)
