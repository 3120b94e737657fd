"""Typed configuration of the environment: the one place where defaults live.

YAML files hold only overrides (``configs/env/default.yaml`` restates the defaults for
readability). :meth:`EnvConfig.from_yaml` (the strict loader of
:mod:`occlusion_ibvs_env.config_tools`), keyword overrides and ``reset`` options
(:meth:`EnvConfig.with_reset_options`) all end in the same checks: every field is held to
its annotation, then to its range. An unknown field, a value of the wrong type or an
impossible value raises :class:`ConfigError` (a ``ValueError``) naming the field and the
value, and, for a file, the file and the line.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from occlusion_ibvs_env.config_tools import (
    ConfigError,
    check_field_types,
    load_yaml_mapping,
    located_in,
    mapping_with_str_keys,
)
from occlusion_ibvs_env.scene import OBSTACLE_MOTIONS

#: The fields ``reset(options=...)`` may override for one episode. ``obstacles`` (a list of
#: :class:`ObstacleConfig` mappings, as many as the env has slots) replaces the obstacle list;
#: the other three set the single obstacle (``M = 1`` configs without an ``obstacles`` list).
RESET_OPTIONS = ("initial_joint_angles_deg", "obstacle_start", "obstacle_end", "obstacle_speed", "obstacles")
_SINGLE_OBSTACLE_OPTIONS = ("obstacle_start", "obstacle_end", "obstacle_speed")
#: Values of :attr:`EnvConfig.action_space`: what the normalized action means.
ACTION_SPACES = ("twist", "joint_velocity")
#: Values of :attr:`EnvConfig.features_from`.
FEATURE_SOURCES = ("projection", "image")
#: Values of :attr:`EnvConfig.obstacle_out_of_view`.
OUT_OF_VIEW_MODES = ("report", "absent")
#: Values of :attr:`EnvConfig.step_backend`.
STEP_BACKENDS = ("auto", "compiled", "numpy")


@dataclass(frozen=True)
class ObstacleConfig:
    """One spherical obstacle of :attr:`EnvConfig.obstacles` (metres, seconds).

    A sphere of ``radius`` moving from ``start`` towards ``end`` (world frame) at ``speed``
    with ``motion`` ``"pingpong"`` (bounces between them), ``"constant"`` (keeps going) or
    ``"static"`` (stays at ``start``). At reset ``start`` and ``end`` move together by a
    uniform jitter of ``+-start_jitter`` per axis and the speed is scaled by
    ``1 +- speed_jitter``. In YAML an entry is a mapping of these keys; left-out keys take
    the defaults below.

    Raises:
        ConfigError: naming the field and the value, for a non-positive radius, a start or
            end that is not 3 finite numbers, a negative speed or jitter, a speed jitter
            ``>= 1``, an unknown motion or ``end == start`` for a moving sphere.
    """

    radius: float = 0.025
    start: tuple[float, float, float] = (0.95, 0.10, 0.57)
    end: tuple[float, float, float] = (0.95, -0.30, 0.69)
    speed: float = 0.05
    motion: str = "pingpong"
    start_jitter: float = 0.0
    speed_jitter: float = 0.0

    def __post_init__(self):
        check_field_types(self)
        bad = self._bad
        if not (math.isfinite(self.radius) and self.radius > 0):
            bad("radius", "must be a finite number > 0")
        for name in ("speed", "start_jitter", "speed_jitter"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                bad(name, "must be a finite number >= 0")
        for name in ("start", "end"):
            if not all(math.isfinite(x) for x in getattr(self, name)):
                bad(name, "must be 3 finite numbers")
        if self.motion not in OBSTACLE_MOTIONS:
            bad("motion", f"must be one of {OBSTACLE_MOTIONS}")
        if self.motion != "static" and np.allclose(self.start, self.end):
            bad("end", "must differ from start for a moving obstacle")
        if self.speed_jitter >= 1.0:
            bad("speed_jitter", "must be < 1 (a fraction of speed)")

    def _bad(self, name, why):
        raise ConfigError(f"ObstacleConfig.{name} = {getattr(self, name)!r} is invalid: {why}", field=name)


@dataclass(frozen=True)
class EnvConfig:
    """All settings of ``OcclusionIBVS-v0``. Units: metres, seconds, degrees, pixels.

    Camera
        ``image_width``, ``image_height`` (px), ``focal_px`` (px), ``principal_point``
        (px; ``None`` means the image centre). ``camera_offset`` is the camera position in
        the flange frame (m) and ``camera_rpy_deg`` its fixed orientation (roll-pitch-yaw,
        deg) in the flange frame; the default ``(0, 0, -90)`` makes the image upright when
        the flange points along world ``+x`` with its ``x`` axis down.
    Control
        ``dt`` (s) control period; ``max_linear_speed`` (m/s) and ``max_angular_speed``
        (rad/s) scale the normalized action; ``joint_rate_limit`` (rad/s) caps each joint
        rate; ``dls_damping`` is the damping ``lambda`` of the least-squares inverse.
        ``action_space`` (default ``"twist"``): ``"twist"``, the normalized camera twist;
        ``"joint_velocity"``, normalized joint rates ``qd = a * joint_rate_limit``,
        executed exactly (only a joint that would cross its limit is clamped, flagged).
    Scene
        ``desired_joint_angles_deg`` fixes the desired camera pose; the target square
        (side ``target_size``) faces it at ``target_distance`` along the optical axis.
        The feature points (``n >= 4``) are, by default, the square's 4 corners
        (top-left, top-right, bottom-right, bottom-left). ``target_grid = (rows, cols)``
        (each ``>= 2``) puts a ``rows x cols`` grid over the same square instead, row by
        row from the top-left; ``target_points`` gives them explicitly as 3-D points in
        the desired camera frame (m, each in front of the camera and in the image). At
        most one of the two may be set.
        ``initial_joint_angles_deg`` is the start; ``initial_joint_noise_deg`` adds a
        uniform perturbation per joint at reset. ``clear_start`` (default true) redraws the
        episode at reset until no line of sight meets a sphere (see the env's "Starting
        State"); false keeps an occluded draw.
    Obstacle
        A sphere of radius ``obstacle_radius`` moving from ``obstacle_start`` towards
        ``obstacle_end`` (world, m) at ``obstacle_speed`` (m/s): ``"pingpong"`` bounces
        between them, ``"constant"`` keeps going, ``"static"`` stays at the start.
        ``obstacle_start_jitter`` (m) and ``obstacle_speed_jitter`` (fraction) randomise
        them at reset. These single ``obstacle_*`` fields are the one-obstacle case; a
        non-empty ``obstacles`` (a list of :class:`ObstacleConfig`) replaces them with
        ``M = len(obstacles)`` spheres, each with its own radius, path, speed, motion and
        jitter (:attr:`obstacle_configs` is the list in force either way).
    Measurement
        ``noise_std_px``: standard deviation of the Gaussian pixel noise on every observed
        feature and on the obstacle centre (default ``sqrt(10)``, the paper's variance of
        10 px^2; 0 means exact). Depths are exact.
        ``features_from``: ``"projection"`` (default: the true projection plus that noise)
        or ``"image"``: every step renders the camera image and the features, their
        depths and the obstacle are *detected* in it (:mod:`occlusion_ibvs_env.perception`;
        the pixel noise is then the detector's own, ``noise_std_px`` is not used). Image
        mode detects the default 4-corner target with one sphere only (v0, Pass, Block,
        Fast); other targets raise :class:`ConfigError`. ``depths_from`` (image mode):
        ``"pnp"`` (default, ``cv2.solvePnP`` on the target's known geometry) or
        ``"exact"`` (the paper's setting). ``image_scale`` in ``(0, 1]``: the detection
        image is rendered at ``image_scale`` times ``image_width x image_height`` (focal
        length and principal point scaled alike). ``obstacle_drift``: what
        ``obstacle_image_drifts()`` reports to a shield: ``"true"`` (the simulator's
        velocity), ``"estimated"`` (a Kalman filter on the measured centres and radii,
        :class:`~occlusion_ibvs_env.perception.ObstacleKalman`) or ``"auto"`` (default:
        ``"true"`` for projection features, ``"estimated"`` for image features).
        ``obstacle_out_of_view`` (projection features): ``"report"`` (default: a sphere is
        observed wherever it is, off the image too) or ``"absent"``: a sphere whose image
        disc has lain wholly outside the image for more than 10 steps in a row reads as an
        absent slot (centre ``(10, 10)``, depth 0, radius 0) until it returns, which is
        what image mode reports for a sphere it has not seen for that long (it reports its
        filter's prediction for 10 steps first). For training a policy that is to run on
        image features. Image mode ignores it (its own detection decides). The ground
        truth (``Dis``, occlusion) is not affected; the native vector env reads it the same
        way.
    Episode
        ``max_steps`` (truncation), ``success_threshold_px`` (mean true pixel error),
        ``terminate_on_success`` (default ``False``: the episode runs on after convergence,
        so the obstacle's later passes still test the shield, as in the paper's runs),
        and the reward weights ``reward_*`` (``reward_success_bonus`` is paid on every
        step spent within the success threshold).
    Speed
        ``step_backend``: how the single env computes a step. ``"compiled"``: one call of
        the native vector env's compiled kernel
        (:func:`occlusion_ibvs_env._vector_kernels.step_kernel`, one row), available for
        every config the native vector env implements (twist actions, projected features,
        the simulator's obstacle drift, scenes that keep the base env's step); it equals
        ``"numpy"`` to ``1e-12`` over whole episodes (``tests/test_env_compiled_step.py``),
        not bit for bit (a hand-written Cholesky solve and loop-order products).
        ``"numpy"``: the reference implementation in numpy and LAPACK, the code the
        kernel is tested against. ``"auto"`` (default): ``"compiled"`` where the config
        allows it, ``"numpy"`` elsewhere; ``env.step_backend`` says which one runs.
        Resets are the numpy code either way.
    """

    # camera
    image_width: int = 640
    image_height: int = 480
    focal_px: float = 800.0
    principal_point: tuple[float, float] | None = None
    camera_offset: tuple[float, float, float] = (0.0, 0.0, 0.06)
    camera_rpy_deg: tuple[float, float, float] = (0.0, 0.0, -90.0)
    # control
    dt: float = 0.02
    max_linear_speed: float = 0.25
    max_angular_speed: float = 0.6
    joint_rate_limit: float = 2.0
    dls_damping: float = 0.002
    action_space: str = "twist"
    # scene
    desired_joint_angles_deg: tuple[float, ...] = (0.0, 45.0, -180.0, 0.0, 45.0, 0.0)
    initial_joint_angles_deg: tuple[float, ...] = (-6.6, 58.8, -216.9, -8.1, 72.3, 33.1)
    initial_joint_noise_deg: float = 2.0
    clear_start: bool = True
    target_distance: float = 0.5
    target_size: float = 0.16
    target_grid: tuple[int, int] | None = None
    target_points: tuple[tuple[float, float, float], ...] | None = None
    # obstacle
    obstacle_radius: float = 0.025
    obstacle_start: tuple[float, float, float] = (0.95, 0.10, 0.57)
    obstacle_end: tuple[float, float, float] = (0.95, -0.30, 0.69)
    obstacle_speed: float = 0.05
    obstacle_motion: str = "pingpong"
    obstacle_start_jitter: float = 0.03
    obstacle_speed_jitter: float = 0.2
    obstacles: tuple[ObstacleConfig, ...] = ()
    # measurement
    noise_std_px: float = math.sqrt(10.0)
    features_from: str = "projection"
    depths_from: str = "pnp"
    obstacle_drift: str = "auto"
    image_scale: float = 1.0
    obstacle_out_of_view: str = "report"
    # speed
    step_backend: str = "auto"
    # episode
    max_steps: int = 400
    success_threshold_px: float = 5.0
    terminate_on_success: bool = False
    reward_error_weight: float = 1.0
    reward_progress_weight: float = 10.0
    reward_occlusion_weight: float = 1.0
    reward_success_bonus: float = 0.1
    reward_failure_penalty: float = 10.0
    reward_action_weight: float = 0.01
    # rendering
    render_width: int = 480
    render_height: int = 360

    def __post_init__(self):
        check_field_types(self)
        self._validate()

    # ------------------------------------------------------------------ loading
    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None = None, base: "EnvConfig | None" = None) -> "EnvConfig":
        """``base`` (default: the defaults) with ``values`` applied as field overrides."""
        return (cls() if base is None else base).replace(**mapping_with_str_keys(values, "EnvConfig values"))

    @classmethod
    def from_yaml(cls, path: str | Path, base: "EnvConfig | None" = None, **overrides) -> "EnvConfig":
        """Load overrides from a YAML mapping, then apply keyword ``overrides``.

        The overrides apply to ``base`` (default: the defaults; a scene passes its preset).

        Raises:
            ConfigError: for a missing, unreadable, binary or malformed file, a duplicate
                key (see :func:`~occlusion_ibvs_env.config_tools.load_yaml_mapping`), or a
                bad field; the message names the file and the line.
        """
        data, lines = load_yaml_mapping(path, "env")
        with located_in(path, "env", lines, overridden=overrides):
            return cls.from_dict({**data, **overrides}, base=base)

    def replace(self, **changes) -> "EnvConfig":
        """A validated copy with ``changes`` applied; unknown names raise :class:`ConfigError`."""
        names = self.field_names()
        unknown = sorted(set(changes) - set(names))
        if unknown:
            raise ConfigError(f"unknown EnvConfig field(s) {unknown}; valid fields are {list(names)}",
                              field=unknown[0])
        return dataclasses.replace(self, **changes)

    def with_reset_options(self, options: Mapping[str, Any] | None) -> "EnvConfig":
        """The config of one episode: ``reset(options=...)`` applied as field overrides.

        The options go through the very checks of the config (types, lengths, finiteness,
        joint limits, ``obstacle_end != obstacle_start`` for a moving obstacle), so an
        episode can never start from a state the config would have refused.

        Raises:
            ConfigError: for an option that is not one of :data:`RESET_OPTIONS` or an invalid
                value, naming the option and the value.
        """
        if options is None:
            return self
        if not isinstance(options, Mapping):
            raise ConfigError(f"reset options must be a mapping, got {options!r}", field="options")
        if not options:  # no override: this very config (a frozen, already validated instance)
            return self
        unknown = sorted(str(k) for k in options if k not in RESET_OPTIONS)
        if unknown:
            raise ConfigError(f"unknown reset option(s) {unknown}; valid: {list(RESET_OPTIONS)}", field=unknown[0])
        single = sorted(k for k in options if k in _SINGLE_OBSTACLE_OPTIONS)
        if single and (self.obstacles or "obstacles" in options):
            raise ConfigError(f"invalid reset option: {single} set the single obstacle, but this config has an "
                              "obstacles list; pass options={'obstacles': [...]} instead", field=single[0])
        if "obstacles" in options:
            given = options["obstacles"]
            m = len(self.obstacle_configs)
            if not isinstance(given, (list, tuple)) or len(given) != m:
                raise ConfigError(f"invalid reset option: obstacles = {given!r} must be a list of {m} obstacle "
                                  f"mapping(s), one per slot of this env", field="obstacles")
        try:
            return self.replace(**options)
        except ConfigError as e:
            raise ConfigError(f"invalid reset option: {e}", field=e.field) from None

    def to_dict(self) -> dict[str, Any]:
        """Plain values (tuples as lists, obstacles as mappings), as a YAML file would hold them."""
        return {k: _plain(v) for k, v in dataclasses.asdict(self).items()}

    # ------------------------------------------------------------------ derived
    @functools.cached_property
    def obstacle_configs(self) -> tuple[ObstacleConfig, ...]:
        """The obstacles in force: :attr:`obstacles`, or the single ``obstacle_*`` fields as one.

        Computed once per (frozen) config: building and validating an :class:`ObstacleConfig`
        took most of a reset's time."""
        if self.obstacles:
            return self.obstacles
        return (ObstacleConfig(radius=self.obstacle_radius, start=self.obstacle_start, end=self.obstacle_end,
                               speed=self.obstacle_speed, motion=self.obstacle_motion,
                               start_jitter=self.obstacle_start_jitter, speed_jitter=self.obstacle_speed_jitter),)

    @property
    def target_local_points(self) -> np.ndarray:
        """``(n, 3)`` feature points in the desired camera frame (m), in their observation order.

        See :func:`occlusion_ibvs_env.scene.target_layout`.
        """
        from occlusion_ibvs_env.scene import target_layout

        return target_layout(self.target_distance, self.target_size, self.target_grid, self.target_points)

    @property
    def principal(self) -> tuple[float, float]:
        if self.principal_point is None:
            return (self.image_width / 2.0, self.image_height / 2.0)
        return tuple(self.principal_point)

    @property
    def image_bounds(self) -> tuple[float, float, float, float]:
        """Normalized image bounds ``(x_min, x_max, y_min, y_max)``."""
        px, py = self.principal
        f = self.focal_px
        return (-px / f, (self.image_width - px) / f, -py / f, (self.image_height - py) / f)

    @property
    def noise_std_normalized(self) -> float:
        return self.noise_std_px / self.focal_px

    @property
    def twist_scale(self) -> np.ndarray:
        return np.array([self.max_linear_speed] * 3 + [self.max_angular_speed] * 3)

    # ------------------------------------------------------------------ checks
    def _bad(self, name, why):
        raise ConfigError(f"EnvConfig.{name} = {getattr(self, name)!r} is invalid: {why}", field=name)

    def _validate_ranges(self):
        """Each number and list on its own: positive, non-negative, finite, of the right length."""
        bad = self._bad
        for name in ("image_width", "image_height", "max_steps", "render_width", "render_height"):
            if getattr(self, name) <= 0:
                bad(name, "must be a positive integer")
        for name in ("focal_px", "dt", "max_linear_speed", "max_angular_speed", "joint_rate_limit",
                     "target_distance", "target_size", "obstacle_radius", "success_threshold_px"):
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0:
                bad(name, "must be a finite number > 0")
        for name in ("dls_damping", "initial_joint_noise_deg", "obstacle_speed", "obstacle_start_jitter",
                     "obstacle_speed_jitter", "noise_std_px", "reward_error_weight", "reward_progress_weight",
                     "reward_occlusion_weight", "reward_success_bonus", "reward_failure_penalty",
                     "reward_action_weight"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                bad(name, "must be a finite number >= 0")
        for name, n in (("camera_offset", 3), ("camera_rpy_deg", 3), ("desired_joint_angles_deg", 6),
                        ("initial_joint_angles_deg", 6), ("obstacle_start", 3), ("obstacle_end", 3)):
            v = getattr(self, name)
            if len(v) != n or not all(math.isfinite(x) for x in v):
                bad(name, f"must be {n} finite numbers")

    def _validate_target(self):
        """The feature layout: one of grid / points, ``n >= 4``, every desired feature in the image."""
        bad = self._bad
        if self.target_grid is not None and self.target_points is not None:
            bad("target_points", "cannot be set together with target_grid (pick one layout)")
        if self.target_grid is not None and min(self.target_grid) < 2:
            bad("target_grid", "must be (rows, cols) with rows >= 2 and cols >= 2 (n >= 4 features, not collinear)")
        if self.target_points is not None:
            pts = np.array(self.target_points, dtype=float).reshape(-1, 3)
            if len(pts) < 4:
                bad("target_points", f"must hold at least 4 points, got {len(pts)}")
            if not np.all(np.isfinite(pts)) or np.any(pts[:, 2] <= 0.0):
                bad("target_points", "must be finite points with Z > 0 (in front of the desired camera)")
            if np.unique(pts.round(9), axis=0).shape[0] != len(pts):
                bad("target_points", "must be distinct points")
        s = self.target_local_points
        s = s[:, :2] / s[:, 2:3]
        x_min, x_max, y_min, y_max = self.image_bounds
        inside = (s[:, 0] > x_min) & (s[:, 0] < x_max) & (s[:, 1] > y_min) & (s[:, 1] < y_max)
        if not inside.all():
            name = "target_points" if self.target_points is not None else "target_size"
            bad(name, f"with target_distance {self.target_distance} the desired features "
                f"{np.round(s[~inside], 3).tolist()} (normalized) fall outside the image bounds {self.image_bounds}")

    def _validate_perception(self):
        """``features_from``, ``depths_from``, ``obstacle_drift``, ``image_scale``; what image mode can detect."""
        bad = self._bad
        for name, allowed in (("features_from", FEATURE_SOURCES), ("depths_from", ("pnp", "exact")),
                              ("obstacle_drift", ("auto", "true", "estimated")),
                              ("obstacle_out_of_view", OUT_OF_VIEW_MODES), ("step_backend", STEP_BACKENDS)):
            if getattr(self, name) not in allowed:
                bad(name, f"must be one of {allowed}")
        if not (math.isfinite(self.image_scale) and 0.0 < self.image_scale <= 1.0):
            bad("image_scale", "must be a number in (0, 1]")
        if self.features_from == "image":
            if self.target_grid is not None or self.target_points is not None:
                bad("features_from", "needs the default 4-corner target (image mode detects its 4 markers); "
                    f"this config sets target_grid={self.target_grid!r} / target_points")
            if len(self.obstacle_configs) != 1:
                bad("features_from", f"needs exactly one obstacle (image mode segments one red sphere); this config "
                    f"has {len(self.obstacle_configs)}")
            if min(round(self.image_scale * self.image_width), round(self.image_scale * self.image_height)) < 32:
                bad("image_scale", f"gives a detection image smaller than 32 px ({self.image_width}x"
                    f"{self.image_height} scaled by {self.image_scale})")

    @property
    def drift_source(self) -> str:
        """``"true"`` or ``"estimated"``: :attr:`obstacle_drift` with ``"auto"`` resolved."""
        if self.obstacle_drift == "auto":
            return "estimated" if self.features_from == "image" else "true"
        return self.obstacle_drift

    def _validate(self):
        """Ranges and relations; the types are already those of the annotations."""
        self._validate_ranges()
        bad = self._bad
        if self.principal_point is not None:
            px, py = self.principal_point
            if not (0 <= px <= self.image_width and 0 <= py <= self.image_height):
                bad("principal_point", "must lie inside the image")
        if self.action_space not in ACTION_SPACES:
            bad("action_space", f"must be one of {ACTION_SPACES}")
        if self.obstacle_motion not in OBSTACLE_MOTIONS:
            bad("obstacle_motion", f"must be one of {OBSTACLE_MOTIONS}")
        if self.obstacle_motion != "static" and np.allclose(self.obstacle_start, self.obstacle_end):
            bad("obstacle_end", "must differ from obstacle_start for a moving obstacle")
        if self.obstacle_speed_jitter >= 1.0:
            bad("obstacle_speed_jitter", "must be < 1 (a fraction of obstacle_speed)")
        self._validate_target()
        self._validate_perception()
        from occlusion_ibvs_env.puma import JOINT_LIMITS

        for name in ("desired_joint_angles_deg", "initial_joint_angles_deg"):
            q = np.radians(getattr(self, name))
            if np.any(q < JOINT_LIMITS[:, 0]) or np.any(q > JOINT_LIMITS[:, 1]):
                bad(name, f"outside the PUMA 560 joint limits {np.degrees(JOINT_LIMITS).round(1).tolist()} deg")


def _plain(v):
    """``v`` with tuples turned into lists, recursively (dicts kept)."""
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v
