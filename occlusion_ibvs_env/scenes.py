"""The registered scenes: each a set of :class:`~occlusion_ibvs_env.config.EnvConfig` defaults.

Every scene is a subclass of :class:`~occlusion_ibvs_env.env.OcclusionIBVSEnv` whose
:attr:`scene_overrides` are applied to the defaults; ``config=None`` gives the scene as
written, a YAML file's overrides and keyword overrides apply on top of it (an
:class:`EnvConfig` instance is used as it is). ``configs/env/<scene>.yaml`` restates each
scene's overrides (a test keeps them equal). World frame, metres: the desired camera sits
at about ``(0.66, -0.15, 0.66)`` looking along world ``+x``; the target plane is
``x = 1.156`` (``target_distance = 0.5``); the start camera is about ``(0.41, -0.19, 0.64)``.

:data:`SCENE_IDS` lists the ids in registration order.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ibvs_geometry import segment_sphere_occluded
from occlusion_ibvs_env.config import EnvConfig, ObstacleConfig
from occlusion_ibvs_env.config_tools import ConfigError
from occlusion_ibvs_env.env import OcclusionIBVSEnv
from occlusion_ibvs_env.scene import board_half_extent, target_layout

SCENE_IDS = (
    "OcclusionIBVS-v0",
    "OcclusionIBVS-Pass-v0",
    "OcclusionIBVS-Block-v0",
    "OcclusionIBVS-Fast-v0",
    "OcclusionIBVS-Multi-v0",
    "OcclusionIBVS-Random-v0",
    "OcclusionIBVS-Arm-v0",
)


class PassScene(OcclusionIBVSEnv):
    """``OcclusionIBVS-Pass-v0``: the paper's setting, one crossing and a long hold.

    One sphere (``R = 0.025``) moves at constant velocity (``motion="constant"``,
    ``0.06 m/s +- 10 %``, start jittered by ``+-1 cm``) along the diagonal of the goal
    image, through the lines of sight of two target corners at the goal pose (at
    ``x = 0.95``, about 0.3 m in front of the goal camera) and, shortly before, through
    those of the approach; then it leaves the view for good (below and to the right of the
    target; it never comes back). Measured at the goal pose over 12 seeds: the goal's lines
    of sight are occluded between 1.8 and 5.6 s, and the sphere's image has left the goal
    image by 7.1 s. The episode lasts 15 s (750 steps), so a controller has about 8 s
    after it has left to return and hold the goal (held success: error ``<= 5 px`` over
    the last 50 steps; plain IBVS, unshielded, is occluded on the way and holds, 10 of 10
    seeds). Tests: does the shield keep the features visible during one crossing, and
    does the policy converge and hold once the obstacle has gone? Checked by
    ``tests/test_env_scenes.py`` (3-D line of sight: the goal pose is occluded during
    the crossing for most seeds and free over the last 100 steps for every seed).
    """

    scene_overrides: dict[str, Any] = {
        "obstacle_start": (0.95, 0.0, 0.807),
        "obstacle_end": (0.95, -0.30, 0.507),
        "obstacle_speed": 0.06,
        "obstacle_motion": "constant",
        "obstacle_start_jitter": 0.01,
        "obstacle_speed_jitter": 0.1,
        "max_steps": 750,
    }


class BlockScene(OcclusionIBVSEnv):
    """``OcclusionIBVS-Block-v0``: a parked sphere on the approach's lines of sight.

    A static sphere (``R = 0.015``, position jittered by ``+-3 mm`` per axis) sits between
    the lines of sight of the top-right target corner seen from the start and from the
    goal, about 1 cm clear of each (nominal poses), 2.4 cm ahead of the goal camera along
    its optical axis. Neither the start nor the goal pose is occluded (so held success is
    possible), but a controller that drives straight to the goal sweeps that corner's
    line of sight through the sphere on the way (measured with plain IBVS: occluded in
    20 of 20 seeds, held success in 20 of 20); one that avoids occlusion must go around.
    10 s (500 steps).
    """

    scene_overrides: dict[str, Any] = {
        "obstacle_radius": 0.015,
        "obstacle_start": (0.68, -0.18, 0.667),
        "obstacle_end": (0.68, -0.18, 0.667),
        "obstacle_speed": 0.0,
        "obstacle_motion": "static",
        "obstacle_start_jitter": 0.003,
        "obstacle_speed_jitter": 0.0,
        "max_steps": 500,
    }


class FastScene(OcclusionIBVSEnv):
    """``OcclusionIBVS-Fast-v0``: v0's crossing at 4x the speed.

    v0's path (``pingpong`` between ``(0.95, 0.10, 0.57)`` and ``(0.95, -0.30, 0.69)``,
    ``+-3 cm`` start jitter) at ``0.2 m/s +- 20 %``, i.e. 3.2 to 4.8 times v0's 0.05 m/s: the
    sphere sweeps the lines of sight about every 2 s. Tests the obstacle-drift terms of
    the certificates and a shield's reaction time at the control rate.
    """

    scene_overrides: dict[str, Any] = {
        "obstacle_speed": 0.2,
        "obstacle_speed_jitter": 0.2,
    }


class MultiScene(OcclusionIBVSEnv):
    """``OcclusionIBVS-Multi-v0``: 3 spheres of different sizes, 9 features (3x3 grid).

    The target is a 3x3 grid over v0's square (``n = 9``). Sphere 0 (``R = 0.02``) takes
    v0's path (pingpong, 0.05 m/s); sphere 1 (``R = 0.03``) moves vertically through the
    left column's lines of sight (pingpong, 0.04 m/s); sphere 2 (``R = 0.012``) crosses
    the middle of the view diagonally, 0.15 m in front of the goal camera (pingpong,
    0.07 m/s); with plain IBVS each of the three occludes some feature in 10 of 10 seeds. Each start is
    jittered by ``+-2 cm``, each speed by ``+-20 %``. Tests the stacking of the
    certificates over ``M = 3`` obstacles and ``n = 9`` features, and occlusion by
    any one of several spheres.
    """

    scene_overrides: dict[str, Any] = {
        "target_grid": (3, 3),
        "obstacles": (
            ObstacleConfig(radius=0.02, start=(0.95, 0.10, 0.57), end=(0.95, -0.30, 0.69), speed=0.05,
                           motion="pingpong", start_jitter=0.02, speed_jitter=0.2),
            ObstacleConfig(radius=0.03, start=(1.0, -0.09, 0.85), end=(1.0, -0.09, 0.45), speed=0.04,
                           motion="pingpong", start_jitter=0.02, speed_jitter=0.2),
            ObstacleConfig(radius=0.012, start=(0.80, -0.35, 0.80), end=(0.80, 0.05, 0.52), speed=0.07,
                           motion="pingpong", start_jitter=0.02, speed_jitter=0.2),
        ),
    }


class RandomScene(OcclusionIBVSEnv):
    """``OcclusionIBVS-Random-v0``: target, start, obstacle count, sizes, speeds and paths drawn per episode.

    **Fixed per instance** (the spaces must be): the feature grid, chosen at construction
    by the constructor argument ``scene_seed`` (integer ``>= 0``, default 0):
    ``RANDOM_GRIDS[scene_seed % 3]`` with ``RANDOM_GRIDS`` = 2x2, 2x3, 3x3 (``n`` = 4, 6,
    9; so ``gym.make("OcclusionIBVS-Random-v0", scene_seed=2)`` has 9 features; a
    ``target_grid`` or ``target_points`` override wins), and ``M = 3`` obstacle slots.

    **Drawn at every reset from ``self.np_random``** (seeded by ``reset(seed=...)``), in
    this order:

    * target pose relative to the (fixed) desired camera: distance ``U(0.45, 0.60)`` m
      along the optical axis, rotation about the axis ``U(-25, 25)`` deg, tilts about the
      camera ``x`` and ``y`` axes ``U(-12, 12)`` deg each; redrawn (at most 100 times)
      until every desired feature is 20 px inside the image (with a ``target_points``
      override the points are kept as given: no pose is drawn);
    * start pose: ``initial_joint_angles_deg + U(-3, 3)`` deg per joint
      (``initial_joint_noise_deg = 3``), redrawn until every feature is in view;
    * obstacle count ``K`` uniform in {1, 2, 3}; slots ``0..K-1`` are present, the others
      are padded (observation: centre ``(10, 10)``, depth 0, radius 0);
    * per present sphere: radius ``U(0.012, 0.035)`` m; speed ``U(0.03, 0.15)`` m/s;
      motion ``"pingpong"`` or ``"constant"`` (equal odds); a crossing point on the goal's
      line of sight to a random feature point, at ``U(0.35, 0.75)`` of the way from
      the goal camera; a direction uniform on the circle perpendicular to that line of
      sight; it reaches the crossing point after ``U(0.5, 6)`` s, and a pingpong sphere
      turns ``U(0.05, 0.25)`` m beyond it. Redrawn (at most 100 times) while its path
      comes within ``R + 5 cm`` of the start or goal camera centre, or it occludes a
      feature from the start pose at ``t = 0``.

    The config's single ``obstacle_*`` fields and its ``obstacles`` list are not used for
    the episode's spheres (they are drawn); its ``max_steps`` etc. are.
    """

    #: The feature grids ``scene_seed`` chooses among.
    RANDOM_GRIDS = ((2, 2), (2, 3), (3, 3))
    scene_overrides: dict[str, Any] = {
        "initial_joint_noise_deg": 3.0,
        "obstacles": (ObstacleConfig(), ObstacleConfig(), ObstacleConfig()),
    }

    def __init__(self, config: EnvConfig | str | None = None, render_mode: str | None = None,
                 render_view: str = "camera", scene_seed: int = 0, **overrides):
        if isinstance(scene_seed, bool) or not isinstance(scene_seed, (int, np.integer)) or scene_seed < 0:
            raise ConfigError(f"scene_seed = {scene_seed!r} is invalid: must be an integer >= 0",
                              field="scene_seed")
        self.scene_seed = int(scene_seed)
        grid = self.RANDOM_GRIDS[self.scene_seed % len(self.RANDOM_GRIDS)]
        if "target_grid" not in overrides and "target_points" not in overrides:
            overrides = {**overrides, "target_grid": grid}
        super().__init__(config, render_mode, render_view, **overrides)
        self._template_local = target_layout(0.0, self.config.target_size, self.config.target_grid,
                                             None) if self.config.target_points is None else None

    def _draw_episode(self, cfg: EnvConfig, options: dict, rng: np.random.Generator) -> np.ndarray:
        self._draw_target(cfg, rng)
        q0 = self._draw_start(cfg, options, rng)
        self._draw_obstacles(cfg, rng)
        return q0

    def _draw_target(self, cfg: EnvConfig, rng: np.random.Generator) -> None:
        if self._template_local is None:  # explicit target points: kept as given
            return
        x_min, x_max, y_min, y_max = cfg.image_bounds
        margin = 20.0 / cfg.focal_px
        T = self._T_desired
        for _ in range(100):
            d = rng.uniform(0.45, 0.60)
            psi, tx, ty = np.radians(rng.uniform(-25.0, 25.0)), *np.radians(rng.uniform(-12.0, 12.0, 2))
            R = _rot_z(psi) @ _rot_x(tx) @ _rot_y(ty)
            local = self._template_local[:, :3] @ R.T + np.array([0.0, 0.0, d])
            s = local[:, :2] / local[:, 2:3]
            if (np.all(local[:, 2] > 0.1) and np.all(s[:, 0] > x_min + margin) and np.all(s[:, 0] < x_max - margin)
                    and np.all(s[:, 1] > y_min + margin) and np.all(s[:, 1] < y_max - margin)):
                break
        Rw, p = T[:3, :3], T[:3, 3]
        board = np.eye(4)
        board[:3, :3] = Rw @ R @ np.diag([1.0, -1.0, -1.0])
        board[:3, 3] = p + Rw @ (R @ np.array([0.0, 0.0, 0.003]) + np.array([0.0, 0.0, d]))
        self._set_target(local @ Rw.T + p, board, board_half_extent(self._template_local))

    def _draw_obstacles(self, cfg: EnvConfig, rng: np.random.Generator) -> None:
        m = self.n_obstacles
        count = int(rng.integers(1, m + 1))
        c_goal = self._T_desired[:3, 3]
        c_start = self.robot.camera_pose(self._q_start)[:3, 3]
        configs = []
        for k in range(m):
            if k >= count:
                configs.append(ObstacleConfig(motion="static", start=(0.0, 0.0, -50.0), end=(0.0, 0.0, -50.0)))
                continue
            for _ in range(100):
                radius = rng.uniform(0.012, 0.035)
                speed = rng.uniform(0.03, 0.15)
                motion = ("pingpong", "constant")[int(rng.integers(2))]
                aim = self.target_world[int(rng.integers(len(self.target_world)))]
                u = rng.uniform(0.35, 0.75)
                cross = c_goal + u * (aim - c_goal)
                axis = (aim - c_goal) / np.linalg.norm(aim - c_goal)
                e1 = np.cross(axis, [0.0, 0.0, 1.0])
                e1 /= np.linalg.norm(e1)
                e2 = np.cross(axis, e1)
                phi = rng.uniform(0.0, 2.0 * math.pi)
                direction = math.cos(phi) * e1 + math.sin(phi) * e2
                t_cross = rng.uniform(0.5, 6.0)
                beyond = rng.uniform(0.05, 0.25)
                start = cross - direction * speed * t_cross
                end = cross + direction * beyond
                clear = radius + 0.05
                if (_segment_clear(start, end, c_goal, clear) and _segment_clear(start, end, c_start, clear)
                        and not segment_sphere_occluded(self.target_world - c_start, start - c_start, radius).any()):
                    break
            configs.append(ObstacleConfig(radius=radius, start=tuple(start), end=tuple(end), speed=speed,
                                          motion=motion))
        self._reset_obstacles(configs, rng, present=np.arange(m) < count)


class ArmScene(OcclusionIBVSEnv):
    """``OcclusionIBVS-Arm-v0``: a sphere that sweeps through the forearm at the goal pose.

    v0's target, start and 8 s (400 steps); its sphere is replaced by one (``R = 0.03``)
    that moves at constant velocity (``motion="constant"``, ``0.2 m/s +- 20 %``, start
    jittered by ``+-1 cm`` per axis) along world ``-y``, horizontally through the arm's
    plane (``y = -0.15``) at ``(0.34, -0.15, 0.92)``, where the forearm lies once the arm
    is at the goal pose (6-7 cm inside it). It starts 0.6 m to the side and reaches the
    arm's plane 2.5 to 3.75 s in, after a controller that goes straight to the goal has
    arrived there. Its centre stays behind the camera's image plane (depth ``<= 0.02 m``
    at the start, negative once the camera moves forward), so it is never in the image and
    never occludes: a shield that only certifies the lines of sight ignores it, and what
    keeps the arm off it can only be an arm-sphere collision barrier. Measured over seeds
    0-19 (``tools/arm_collisions.py``): unshielded IBVS and MPC, and both behind the
    camera-space ``prcbc_robust``, hit the forearm (once the upper arm) in 20 of 20
    episodes, between steps 107 and 164. A safe answer exists: the arm can give way while the
    sphere passes and go back; the joint-space shield (``space="joint"``, default 2 cm
    ``collision_margin``) does that (docs/RESULTS.md: seeds 100-149, 0 of 50 collisions and
    50 of 50 held for IBVS and for MPC, the camera moved up to 0.35 m meanwhile).
    Tests the collision barriers in closed loop. Why not a crossing during the approach:
    a sphere ahead of the camera's image plane, even far to the side and out of view, stops
    the ``prcbc_robust`` camera short of that plane (the cone model's image radius is
    infinite once the sphere's tangent cone reaches the image plane's horizon; measured with
    a crossing at ``(0.46, -0.15, 0.82)``, 0.7 s in: 18 and 20 of 20 collisions unshielded,
    0 of 20 behind the camera-space shield), so such a scene measures that side effect, not
    the barriers.
    """

    scene_overrides: dict[str, Any] = {
        "obstacle_radius": 0.03,
        "obstacle_start": (0.34, 0.45, 0.92),
        "obstacle_end": (0.34, -0.15, 0.92),
        "obstacle_speed": 0.2,
        "obstacle_motion": "constant",
        "obstacle_start_jitter": 0.01,
        "obstacle_speed_jitter": 0.2,
    }


def _segment_clear(a: np.ndarray, b: np.ndarray, c: np.ndarray, clearance: float) -> bool:
    """Whether the segment ``[a, b]`` stays farther than ``clearance`` from the point ``c``."""
    ab = b - a
    t = min(max(float((c - a) @ ab / (ab @ ab)), 0.0), 1.0)
    return float(np.linalg.norm(a + t * ab - c)) > clearance


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


#: Entry point of each id (``occlusion_ibvs_env/__init__.py`` registers them).
SCENE_ENTRY_POINTS = {
    "OcclusionIBVS-v0": "occlusion_ibvs_env.env:OcclusionIBVSEnv",
    "OcclusionIBVS-Pass-v0": "occlusion_ibvs_env.scenes:PassScene",
    "OcclusionIBVS-Block-v0": "occlusion_ibvs_env.scenes:BlockScene",
    "OcclusionIBVS-Fast-v0": "occlusion_ibvs_env.scenes:FastScene",
    "OcclusionIBVS-Multi-v0": "occlusion_ibvs_env.scenes:MultiScene",
    "OcclusionIBVS-Random-v0": "occlusion_ibvs_env.scenes:RandomScene",
    "OcclusionIBVS-Arm-v0": "occlusion_ibvs_env.scenes:ArmScene",
}

__all__ = ["SCENE_ENTRY_POINTS", "SCENE_IDS", "ArmScene", "BlockScene", "FastScene", "MultiScene", "PassScene",
           "RandomScene"]
