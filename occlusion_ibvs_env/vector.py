"""A native Gymnasium vector env: ``N`` copies of a scene stepped together in batched numpy.

``gym.make_vec("OcclusionIBVS-v0", num_envs=N, vectorization_mode="vector_entry_point")``
(any id of :data:`occlusion_ibvs_env.scenes.SCENE_IDS`) returns an
:class:`OcclusionIBVSVectorEnv`: one process, one compiled call per step over all ``N``
sub-environments (:func:`occlusion_ibvs_env._vector_kernels.step_kernel`: damped least
squares, rate and joint limits, DH kinematics and camera Jacobian, obstacle motion,
projection, noise, 3-D line-of-sight occlusion, field of view, the arm's 3-D ground truth
(capsule-sphere clearances, ``sigma_min`` of ``J_cam``, the joint-limit margin), failures,
reward), with
Gymnasium 1.x's default autoreset, ``AutoresetMode.NEXT_STEP``.

Equivalence with the single env
    Sub-env ``i`` is the single env seeded like Gymnasium's ``SyncVectorEnv`` seeds it
    (``reset(seed=s)`` gives sub-env ``i`` the seed ``s + i``; a list gives one seed per
    sub-env): for the same seeds and actions its observations, rewards, terminations,
    truncations and infos equal the single env's to ``1e-12`` over whole episodes
    (``tests/test_env_vector.py``; relative above 1, as pixel quantities reach hundreds).
    Not bit for bit: the kernel's hand-written Cholesky solve (LAPACK ``dposv`` in the single
    env) and its loop-order products round differently in the last bits.

    Resets are the single env's own code: each sub-env keeps an
    :class:`~occlusion_ibvs_env.env.OcclusionIBVSEnv` (of the scene's class) whose
    ``reset`` draws the episode (start pose, obstacles, and the Random scene's target and
    obstacle count) from its own ``np_random``, in the single env's order; the vector env
    then copies that state into its arrays. Resets happen once per episode, so this costs
    little. Steps draw the measurement noise from the same generator: right after a reset
    the vector env draws the whole episode's noise, ``max_steps x (2n + 2M)`` normals, in one
    call (numpy's generator fills an array in order, so this is the same stream as one
    draw of ``2n + 2M`` per step), and on an episode that ends early (or a reset before the
    end) it rewinds the generator to the state before that draw and draws only the rows
    the episode used, so the next reset draws exactly what the single env's would.

Autoreset (next step)
    A sub-env whose step returned ``terminated`` or ``truncated`` is reset on the *next*
    ``step`` call: that call ignores its action and returns the reset observation, reward
    0, ``terminated = truncated = False`` and the reset's info. No ``final_obs`` /
    ``final_info`` keys (next-step mode has none: the last observation was the one
    returned with the done flag).

Infos
    A dict of arrays, one row per sub-env, with the ``_key`` boolean masks of Gymnasium's
    vector envs (every key is set for every sub-env on every step, so the masks are all
    true). Shapes: the single env's value with a leading ``N``; ``failure`` is an object
    array of strings, ``true_obstacle_center`` an ``(N, 2)`` float array (the single env's
    is a 2-tuple), booleans are ``bool`` arrays, counts ``int64``. The arm keys of issue 13
    are there too, computed in the same compiled step: ``capsule_clearance_m`` ``(N, L, M)``
    (by :func:`occlusion_ibvs_env._arm_kernels.capsule_clearances`, the single env's own
    compiled function), ``min_clearance_m``, ``collision`` (then ``cost`` is 1 and, after
    the other failures, ``failure = "arm_collision"`` terminates the sub-env),
    ``joint_limit_margin_rad``, ``jacobian_sigma_min`` (one-sided Jacobi,
    :func:`occlusion_ibvs_env._vector_kernels.sigma_min6`; LAPACK ``dgesdd`` in the single
    env), ``joint_limit_hit``, ``joint_rates`` (executed) and
    ``commanded_joint_rates`` (the damped-least-squares rates before the rate and joint-limit
    clamps, what the single env reports in twist mode).

Supported configs
    Every scene (``SCENE_IDS``) with any :class:`~occlusion_ibvs_env.config.EnvConfig`
    whose fields are the ones this module knows (:data:`SUPPORTED_FIELDS`: twist actions,
    features projected from the exact kinematics). ``action_space="joint_velocity"`` is
    refused: it raises :class:`ConfigError` naming ``action_space`` (use
    ``vectorization_mode="sync"`` for it). Any other config field added later (an
    image-feature mode) set to anything but its default raises :class:`ConfigError` naming
    it, as does a scene class that overrides ``step`` or the observation, and
    ``render_mode`` (no rendering here: use the single env).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from occlusion_ibvs_env import _vector_kernels as _k
from occlusion_ibvs_env._kernel_state import FAILURES as _FAILURES
from occlusion_ibvs_env._kernel_state import KernelState
from occlusion_ibvs_env.config import EnvConfig
from occlusion_ibvs_env.config_tools import ConfigError
from occlusion_ibvs_env.env import (
    _OBSTACLE_BOUND,
    _REWARD_TERMS,
    MIN_DEPTH,
    OcclusionIBVSEnv,
    unseen_obstacles,
)
from occlusion_ibvs_env.puma import DH_A, DH_ALPHA, DH_D

#: The :class:`EnvConfig` fields the vector env implements; any other field must keep its default.
SUPPORTED_FIELDS = (
    "image_width", "image_height", "focal_px", "principal_point", "camera_offset", "camera_rpy_deg", "dt",
    "max_linear_speed", "max_angular_speed", "joint_rate_limit", "dls_damping", "desired_joint_angles_deg",
    "initial_joint_angles_deg", "initial_joint_noise_deg", "clear_start", "target_distance", "target_size",
    "target_grid", "target_points", "obstacle_radius", "obstacle_start", "obstacle_end", "obstacle_speed",
    "obstacle_motion", "obstacle_start_jitter", "obstacle_speed_jitter", "obstacles", "noise_std_px", "max_steps",
    "success_threshold_px", "terminate_on_success", "reward_error_weight", "reward_progress_weight",
    "reward_occlusion_weight", "reward_success_bonus", "reward_failure_penalty", "reward_action_weight",
    "render_width", "render_height", "obstacle_out_of_view", "step_backend",
)

_COS_ALPHA = np.cos(DH_ALPHA)
_SIN_ALPHA = np.sin(DH_ALPHA)


def check_vector_config(config: EnvConfig, env_class: type) -> None:
    """Raise :class:`ConfigError` unless the vector env implements ``config`` on ``env_class``."""
    defaults = {f.name: f for f in dataclasses.fields(config)}
    for name, f in defaults.items():
        if name in SUPPORTED_FIELDS:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if getattr(config, name) != default:
            raise ConfigError(f"EnvConfig.{name} = {getattr(config, name)!r} is not supported by the native vector "
                              f"env (it implements {list(SUPPORTED_FIELDS)} only); use "
                              "gym.make_vec(..., vectorization_mode='sync') for this config", field=name)
    for method in ("step", "_observe", "_reward", "_set_kinematics"):
        if getattr(env_class, method) is not getattr(OcclusionIBVSEnv, method):
            raise ConfigError(f"{env_class.__name__}.{method} overrides OcclusionIBVSEnv's: the native vector env "
                              "only batches the base env's step; use vectorization_mode='sync'", field="env_class")


def camera_kinematics_batch(q: np.ndarray, flange_to_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched :meth:`Puma560.camera_jacobian`: ``(J_cam (N, 6, 6), T_world_camera (N, 4, 4))`` for ``q (N, 6)``.

    The compiled kinematics of the vector env's step
    (:func:`occlusion_ibvs_env._vector_kernels.camera_kinematics`): the DH chain
    ``T_6 = A_1 ... A_6``, ``A_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``, and the Jacobian
    columns ``[R^T (z_{i-1} x (p_c - p_{i-1})); R^T z_{i-1}]``.
    """
    q = np.ascontiguousarray(q, dtype=float)
    J, T, frames = np.empty((len(q), 6, 6)), np.empty((len(q), 4, 4)), np.empty((7, 4, 4))
    flange = np.ascontiguousarray(flange_to_camera, dtype=float)
    for i in range(len(q)):
        _k.camera_kinematics(q[i], DH_A, DH_D, _COS_ALPHA, _SIN_ALPHA, flange, J[i], T[i], frames)
    return J, T


class OcclusionIBVSVectorEnv(VectorEnv):
    """``num_envs`` copies of a scene stepped together (see the module docstring).

    Args:
        num_envs: ``N >= 1``.
        config: an :class:`EnvConfig`, a YAML path or ``None``, as for the single env.
        env_class: the scene class (default :class:`OcclusionIBVSEnv`; the registered
            vector entry points pass their scene's).
        **kwargs: the single env's keyword arguments (``scene_seed`` for the Random scene,
            any :class:`EnvConfig` field).

    Raises:
        ConfigError: for ``num_envs < 1``, a config or scene the vector env does not
            implement (:func:`check_vector_config`), or ``render_mode``.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, config: EnvConfig | str | None = None,
                 env_class: type = OcclusionIBVSEnv, render_mode: str | None = None, **kwargs: Any):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ConfigError(f"num_envs = {num_envs!r} is invalid: must be an integer >= 1", field="num_envs")
        if render_mode is not None:
            raise ConfigError(f"render_mode = {render_mode!r} is not supported by the native vector env; render a "
                              "single env (gym.make) instead", field="render_mode")
        kwargs.pop("max_episode_steps", None) if kwargs.get("max_episode_steps") is None else None
        if "max_episode_steps" in kwargs:
            raise ConfigError(f"max_episode_steps = {kwargs['max_episode_steps']!r} is not an option of the vector "
                              "env; set the EnvConfig field max_steps", field="max_episode_steps")
        self.num_envs = int(num_envs)
        self._envs = [env_class(config, **kwargs) for _ in range(self.num_envs)]
        first = self._envs[0]
        check_vector_config(first.config, env_class)
        self.env_class = env_class
        self.config = cfg = first.config
        self.render_mode = None
        self.metadata = {**self.metadata, "render_fps": first.metadata["render_fps"]}
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.n_features, self.n_obstacles = first.n_features, first.n_obstacles
        self.twist_scale = first.twist_scale.copy()
        self.dt = float(cfg.dt)
        self._noise_std = float(first._noise_std)
        self._noise_dim = 2 * self.n_features + 2 * self.n_obstacles
        self._max_steps = int(cfg.max_steps)
        N, m = self.num_envs, self.n_obstacles
        #: the compiled step's state, one row per sub-env (the names below are its arrays)
        self._ks = ks = KernelState(first, N)
        self.n_capsules = ks.n_capsules
        self._q, self._T, self._desired32 = ks.q, ks.T, ks.desired32
        self._ob_pos, self._ob_vel, self._ob_radius, self._present = ks.ob_pos, ks.ob_vel, ks.ob_radius, ks.present
        self._hide_unseen = cfg.obstacle_out_of_view == "absent"
        self._unseen = np.zeros((N, m), dtype=np.int64)
        self._bounds = tuple(float(b) for b in cfg.image_bounds)
        self._steps = np.zeros(N, dtype=np.int64)
        self._noise = np.zeros((N, self._max_steps if self._noise_std > 0 else 1, self._noise_dim))
        self._rng_state: list[dict | None] = [None] * N
        self._autoreset = np.zeros(N, dtype=bool)
        self._all_true = np.ones(N, dtype=bool)
        self._all_true.flags.writeable = False
        self._started = False
        self.closed = False

    # ------------------------------------------------------------------ public helpers
    @property
    def sub_env_class(self) -> type:
        return self.env_class

    def safety_context(self) -> dict[str, Any]:
        """The single env's :meth:`~OcclusionIBVSEnv.safety_context` (the same for every sub-env)."""
        return self._envs[0].safety_context()

    @property
    def np_random(self) -> tuple[np.random.Generator, ...]:
        """Each sub-env's generator (the one its single-env twin would use)."""
        return tuple(e.np_random for e in self._envs)

    @property
    def joint_angles(self) -> np.ndarray:
        """``(N, 6)`` joint angles (rad)."""
        return self._q.copy()

    @property
    def camera_poses(self) -> np.ndarray:
        """``(N, 4, 4)`` world poses of the cameras."""
        return self._T.copy()

    @property
    def obstacle_positions(self) -> np.ndarray:
        """``(N, M, 3)`` world positions of the spheres."""
        return self._ob_pos.copy()

    def obstacle_image_drifts(self) -> tuple[np.ndarray, np.ndarray]:
        """Batched :meth:`OcclusionIBVSEnv.obstacle_image_drifts`: ``(sdot (N, M, 2), rdot (N, M))``."""
        R, t = self._T[:, :3, :3], self._T[:, :3, 3]
        C = (self._ob_pos - t[:, None, :]) @ R
        u = self._ob_vel @ R
        Z = C[..., 2]
        ok = self._present & (Z > MIN_DEPTH)
        Zs = np.where(ok, Z, 1.0)
        x, y = C[..., 0] / Zs, C[..., 1] / Zs
        sdot = np.stack(((u[..., 0] - x * u[..., 2]) / Zs, (u[..., 1] - y * u[..., 2]) / Zs), axis=-1)
        rdot = -self._ob_radius * u[..., 2] / Zs**2
        return np.where(ok[..., None], sdot, 0.0), np.where(ok, rdot, 0.0)

    #: Sub-env methods :meth:`call` runs on each sub-env's single env: they read the config only
    #: (those envs' own state is the last reset's, not the batched state).
    STATIC_METHODS = ("safety_context", "action_to_twist", "twist_to_action")
    #: Sub-env attributes :meth:`get_attr` reads from each single env (fixed per instance).
    STATIC_ATTRIBUTES = ("config", "n_features", "n_obstacles", "twist_scale", "dt", "camera", "desired_depths",
                         "metadata", "observation_space", "action_space")

    def call(self, name: str, *args, **kwargs) -> tuple:
        """``SyncVectorEnv.call``'s contract (one result per sub-env) for what the batched state supports.

        ``obstacle_image_drifts`` comes from the batched state (one ``(sdot (M, 2), rdot (M,))``
        per sub-env); ``joint_angles`` and ``camera_pose`` likewise; the
        :data:`STATIC_METHODS` run on each sub-env. Anything else raises ``AttributeError``
        (the single envs behind the batch do not hold the current state).
        """
        if name == "obstacle_image_drifts":
            sdot, rdot = self.obstacle_image_drifts()
            return tuple((sdot[i], rdot[i]) for i in range(self.num_envs))
        if name == "joint_angles":
            return tuple(self._q.copy())
        if name == "camera_pose":
            return tuple(self._T.copy())
        if name in self.STATIC_METHODS:
            return tuple(getattr(e, name)(*args, **kwargs) for e in self._envs)
        if name in self.STATIC_ATTRIBUTES:
            return self.get_attr(name)
        raise AttributeError(f"OcclusionIBVSVectorEnv.call({name!r}) is not supported: the native vector env "
                             f"provides obstacle_image_drifts, joint_angles, camera_pose, {list(self.STATIC_METHODS)} "
                             f"and the attributes {list(self.STATIC_ATTRIBUTES)}")

    def get_attr(self, name: str) -> tuple:
        """Each sub-env's attribute ``name`` (only :data:`STATIC_ATTRIBUTES`; see :meth:`call`)."""
        if name not in self.STATIC_ATTRIBUTES:
            raise AttributeError(f"OcclusionIBVSVectorEnv.get_attr({name!r}) is not supported; the fixed attributes "
                                 f"are {list(self.STATIC_ATTRIBUTES)} (use call() for the state)")
        return tuple(getattr(e, name) for e in self._envs)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        """Reset every sub-env (or those of ``options["reset_mask"]``); seeds as ``SyncVectorEnv``'s."""
        N = self.num_envs
        if seed is None:
            seeds = [None] * N
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(N)]
        else:
            seeds = list(seed)
            if len(seeds) != N:
                raise ValueError(f"seed = {seed!r}: a list of seeds must have num_envs = {N} entries, "
                                 f"got {len(seeds)}")
        options = dict(options) if options is not None else None
        mask = np.ones(N, dtype=bool)
        if options is not None and "reset_mask" in options:
            mask = options.pop("reset_mask")
            if not isinstance(mask, np.ndarray) or mask.shape != (N,) or mask.dtype != np.bool_ or not mask.any():
                raise ValueError(f"options['reset_mask'] = {mask!r} must be a bool numpy array of shape ({N},) "
                                 "with at least one True")
            if not self._started and not mask.all():
                raise ValueError("options['reset_mask'] before the first full reset(): reset every sub-env first")
        # a partial reset starts from copies of the last step's arrays (the caller may hold those)
        obs = self._copy_obs(self._obs) if self._started else self._empty_obs()
        infos = {k: v.copy() for k, v in self._infos.items()} if self._started else None
        for i in np.flatnonzero(mask):
            o, info = self._reset_one(int(i), seeds[i], options)
            infos = self._put_row(obs, infos, int(i), o, info)
        self._obs, self._infos = obs, infos
        self._autoreset[mask] = False
        self._started = True
        return self._copy_obs(obs), self._copy_infos(infos, mask)

    def step(self, actions):
        if not self._started:
            raise RuntimeError("step() called before reset()")
        N = self.num_envs
        a = np.array(actions, dtype=float)
        if a.shape != (N, 6):
            raise ValueError(f"actions must have shape ({N}, 6), got shape {a.shape}: {actions!r}")
        resetting = self._autoreset.copy()
        if resetting.any():
            a[resetting] = 0.0
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"actions[{i}] must be finite, got {np.asarray(actions)[i]!r}")
        obs, reward, terminated, truncated, info = self._step_batch(a, ~resetting)
        for i in np.flatnonzero(resetting):
            o, rinfo = self._reset_one(int(i), None, None)
            self._put_row(obs, info, int(i), o, rinfo)
            reward[i] = 0.0
            terminated[i] = truncated[i] = False
        self._autoreset = terminated | truncated  # reset on the next step (which rewinds the noise)
        self._obs, self._infos = obs, info
        return obs, reward, terminated, truncated, info

    def close_extras(self, **kwargs):
        for e in self._envs:
            e.close()

    # ------------------------------------------------------------------ reset internals
    def _reset_one(self, i: int, seed, options):
        """Reset sub-env ``i`` with the single env's own code; copy its state into the arrays."""
        env = self._envs[i]
        if self._started and self._rng_state[i] is not None and self._steps[i] < self._max_steps:
            self._rewind_noise(i)  # a reset before the episode's end: give back the unused noise
        o, info = env.reset(seed=seed, options=options)
        self._ks.load(i, env)
        self._unseen[i] = env._unseen_steps
        self._steps[i] = 0
        rng = env.np_random
        if self._noise_std > 0:
            self._rng_state[i] = rng.bit_generator.state
            self._noise[i] = rng.normal(0.0, self._noise_std, (self._max_steps, self._noise_dim))
        else:
            self._rng_state[i] = None
        return o, info

    def _rewind_noise(self, i: int):
        """Put sub-env ``i``'s generator where the single env's is after ``steps[i]`` steps."""
        state = self._rng_state[i]
        if state is None:
            return
        rng = self._envs[i].np_random
        rng.bit_generator.state = state
        used = int(self._steps[i])
        if used:
            rng.normal(0.0, self._noise_std, (used, self._noise_dim))
        self._rng_state[i] = None

    def _empty_obs(self) -> dict[str, np.ndarray]:
        return {k: np.zeros((self.num_envs, *sp.shape), dtype=sp.dtype)
                for k, sp in self.single_observation_space.spaces.items()}

    def _put_row(self, obs, infos, i, o, info):
        for k, v in o.items():
            obs[k][i] = v
        if infos is None:
            infos = self._empty_infos()
        for k, v in info.items():
            infos[k][i] = v
        return infos

    def _empty_infos(self) -> dict[str, np.ndarray]:
        N, n, m = self.num_envs, self.n_features, self.n_obstacles
        infos = {
            "true_features": np.zeros((N, 2 * n)), "true_obstacle_center": np.zeros((N, 2)),
            "true_obstacle_centers": np.zeros((N, m, 2)), "occluded": np.zeros((N, n), dtype=bool),
            "occluded_pairs": np.zeros((N, n, m), dtype=bool), "n_occluded": np.zeros(N, dtype=np.int64),
            "min_distance_px": np.zeros(N), "feature_error_px": np.zeros(N), "out_of_view": np.zeros(N, dtype=bool),
            "cost": np.zeros(N), "is_success": np.zeros(N, dtype=bool), "failure": np.full(N, "", dtype=object),
            "action_clipped": np.zeros(N, dtype=bool), "twist_clamped": np.zeros(N, dtype=bool),
            "commanded_twist": np.zeros((N, 6)), "executed_twist": np.zeros((N, 6)),
            "commanded_joint_rates": np.zeros((N, 6)), "joint_rates": np.zeros((N, 6)),
            "joint_limit_hit": np.zeros(N, dtype=bool), "collision": np.zeros(N, dtype=bool),
            "min_clearance_m": np.zeros(N), "capsule_clearance_m": np.zeros((N, self.n_capsules, m)),
            "joint_limit_margin_rad": np.zeros(N), "jacobian_sigma_min": np.zeros(N),
        }
        infos.update({k: np.zeros(N) for k in _REWARD_TERMS})
        return self._with_masks(infos)

    def _with_masks(self, infos):
        """Add the ``_key`` masks: every key is set for every sub-env (one shared read-only array)."""
        ones = self._all_true
        for k in list(infos):
            infos["_" + k] = ones
        return infos

    @staticmethod
    def _copy_obs(obs):
        return {k: v.copy() for k, v in obs.items()}

    def _copy_infos(self, infos, mask):
        out = {k: v.copy() for k, v in infos.items()}
        if not mask.all():  # a partial reset reports only the sub-envs it reset
            for k in [k for k in out if k.startswith("_")]:
                out[k] = mask.copy()
        return out

    # ------------------------------------------------------------------ the batched step
    def _hide_unseen_obstacles(self, active: np.ndarray, out: dict) -> None:
        """``obstacle_out_of_view="absent"``: :func:`~occlusion_ibvs_env.env.unseen_obstacles`
        (the single env's rule) on the ``active`` rows of the kernel's output; the slots it
        hides read as absent (in place)."""
        self._unseen, hide = unseen_obstacles(out["true_centers"], out["obstacle_radius"],
                                              active[:, None] & self._present, self._unseen, self._bounds)
        if hide.any():
            centers = out["obstacle_center"].reshape(self.num_envs, -1, 2)
            centers[hide] = _OBSTACLE_BOUND
            out["obstacle_depth"][hide] = 0.0
            out["obstacle_radius"][hide] = 0.0

    def _step_batch(self, a: np.ndarray, active: np.ndarray):
        """One step of the ``active`` sub-envs: the compiled :func:`occlusion_ibvs_env._vector_kernels.step_kernel`."""
        cfg = self.config
        self._steps += active
        # fresh arrays every step (a caller may keep them); rows of resetting sub-envs are filled later
        out = self._ks.outputs()
        row = np.minimum(np.maximum(self._steps - 1, 0), self._noise.shape[1] - 1)
        self._ks.step(active, a, self._noise, row, self._noise_std > 0, out)
        if self._hide_unseen:
            self._hide_unseen_obstacles(active, out)
        obs = {
            "features": out["features"],
            "desired_features": self._desired32.copy(),
            "feature_depths": out["feature_depths"],
            "obstacle_center": out["obstacle_center"],
            "obstacle_depth": out["obstacle_depth"],
            "obstacle_radius": out["obstacle_radius"],
        }
        n_occ, out_of_view, terms, collision = out["n_occ"], out["out_of_view"], out["terms"], out["collision"]
        info = {
            "true_features": out["true_features"],
            "true_obstacle_center": out["true_centers"][:, 0].copy(),
            "true_obstacle_centers": out["true_centers"],
            "occluded": out["occluded"],
            "occluded_pairs": out["pairs"],
            "n_occluded": n_occ,
            "min_distance_px": out["min_dist"],
            "feature_error_px": out["err_px"],
            "out_of_view": out_of_view,
            "cost": ((n_occ > 0) | out_of_view | collision).astype(float),
            "is_success": out["is_success"],
            "failure": _FAILURES[out["code"]],
            "action_clipped": out["clipped"],
            "twist_clamped": out["clamped"],
            "commanded_twist": out["commanded"],
            "executed_twist": out["executed"],
            "commanded_joint_rates": out["commanded_rates"],
            "joint_rates": out["rates"],
            "joint_limit_hit": out["limit_hit"],
            "collision": collision,
            "min_clearance_m": out["min_clearance"],
            "capsule_clearance_m": out["clearance"],
            "joint_limit_margin_rad": out["margin"],
            "jacobian_sigma_min": out["sigma_min"],
        }
        for j, key in enumerate(_REWARD_TERMS):
            info[key] = terms[:, j]
        terminated = out["code"] > 0
        if cfg.terminate_on_success:
            terminated = terminated | out["is_success"]
        truncated = ~terminated & (self._steps >= self._max_steps)
        return obs, out["reward"], terminated, truncated, self._with_masks(info)


def _vector_class(name: str, env_class: type) -> type:
    """A vector env class bound to one scene (the ``vector_entry_point`` of its id)."""

    def __init__(self, num_envs: int = 1, config=None, **kwargs):
        OcclusionIBVSVectorEnv.__init__(self, num_envs, config, env_class=env_class, **kwargs)

    doc = f":class:`OcclusionIBVSVectorEnv` of :class:`{env_class.__module__}.{env_class.__name__}`."
    return type(name, (OcclusionIBVSVectorEnv,), {"__init__": __init__, "__doc__": doc, "__module__": __name__})


def _scene_classes() -> dict[str, type]:
    from occlusion_ibvs_env import scenes

    return {"OcclusionIBVS-v0": OcclusionIBVSEnv, "OcclusionIBVS-Pass-v0": scenes.PassScene,
            "OcclusionIBVS-Block-v0": scenes.BlockScene, "OcclusionIBVS-Fast-v0": scenes.FastScene,
            "OcclusionIBVS-Multi-v0": scenes.MultiScene, "OcclusionIBVS-Random-v0": scenes.RandomScene,
            "OcclusionIBVS-Arm-v0": scenes.ArmScene}


_SCENES = _scene_classes()
DefaultVectorEnv = _vector_class("DefaultVectorEnv", _SCENES["OcclusionIBVS-v0"])
PassVectorEnv = _vector_class("PassVectorEnv", _SCENES["OcclusionIBVS-Pass-v0"])
BlockVectorEnv = _vector_class("BlockVectorEnv", _SCENES["OcclusionIBVS-Block-v0"])
FastVectorEnv = _vector_class("FastVectorEnv", _SCENES["OcclusionIBVS-Fast-v0"])
MultiVectorEnv = _vector_class("MultiVectorEnv", _SCENES["OcclusionIBVS-Multi-v0"])
RandomVectorEnv = _vector_class("RandomVectorEnv", _SCENES["OcclusionIBVS-Random-v0"])
ArmVectorEnv = _vector_class("ArmVectorEnv", _SCENES["OcclusionIBVS-Arm-v0"])
_CLASSES = {"OcclusionIBVS-v0": DefaultVectorEnv, "OcclusionIBVS-Pass-v0": PassVectorEnv,
            "OcclusionIBVS-Block-v0": BlockVectorEnv, "OcclusionIBVS-Fast-v0": FastVectorEnv,
            "OcclusionIBVS-Multi-v0": MultiVectorEnv, "OcclusionIBVS-Random-v0": RandomVectorEnv,
            "OcclusionIBVS-Arm-v0": ArmVectorEnv}

#: ``vector_entry_point`` of each scene id (``occlusion_ibvs_env/__init__.py`` registers them).
VECTOR_ENTRY_POINTS = {sid: f"occlusion_ibvs_env.vector:{cls.__name__}" for sid, cls in _CLASSES.items()}

__all__ = ["SUPPORTED_FIELDS", "VECTOR_ENTRY_POINTS", "ArmVectorEnv", "BlockVectorEnv", "DefaultVectorEnv",
           "FastVectorEnv", "MultiVectorEnv", "OcclusionIBVSVectorEnv", "PassVectorEnv", "RandomVectorEnv",
           "camera_kinematics_batch", "check_vector_config"]
