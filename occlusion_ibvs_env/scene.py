"""The static target (``n >= 4`` points) and the moving spherical obstacles. Pure numpy."""

from __future__ import annotations

import math

import numpy as np

from occlusion_ibvs_env.config_tools import ConfigError

#: Motions of :class:`MovingSphere` (``EnvConfig.obstacle_motion``).
OBSTACLE_MOTIONS = ("static", "pingpong", "constant")


def target_layout(distance: float, size: float, grid: tuple[int, int] | None = None,
                  points=None) -> np.ndarray:
    """Feature points in the desired camera frame, ``(n, 3)`` metres, in observation order.

    Default (``grid`` and ``points`` both ``None``): the 4 corners of the square of side
    ``size`` in the plane ``Z = distance``, centred on the optical axis, in the order
    ``(-h, -h), (h, -h), (h, h), (-h, h)`` (``h = size / 2``): top-left, top-right,
    bottom-right, bottom-left in the desired image. ``grid = (rows, cols)``: a grid over the
    same square, ``X = linspace(-h, h, cols)``, ``Y = linspace(-h, h, rows)``, row by row
    from the top-left. ``points``: the given 3-D points as they are.
    """
    if points is not None:
        return np.array(points, dtype=float).reshape(-1, 3)
    h = size / 2.0
    if grid is None:
        return np.array([[-h, -h, distance], [h, -h, distance], [h, h, distance], [-h, h, distance]])
    rows, cols = grid
    X, Y = np.meshgrid(np.linspace(-h, h, cols), np.linspace(-h, h, rows))
    return np.column_stack((X.ravel(), Y.ravel(), np.full(rows * cols, float(distance))))


def target_points(T_world_desired_camera: np.ndarray, distance: float, size: float,
                  local: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World points of a target facing the desired camera, and the pose of its board.

    Args:
        T_world_desired_camera: ``(4, 4)`` world pose of the desired camera.
        distance, size: the default square (see :func:`target_layout`), used when ``local``
            is ``None``.
        local: ``(n, 3)`` points in the desired camera frame (:func:`target_layout`).

    Returns:
        ``(points_world (n, 3), board_pose (4, 4))``. The board is a plane parallel to the
        desired image plane, centred on the points' mean ``(X, Y)``, just behind the
        farthest point; its local ``z`` points back at the camera.
    """
    if local is None:
        local = target_layout(distance, size)
    local = np.asarray(local, dtype=float)
    R, p = T_world_desired_camera[:3, :3], T_world_desired_camera[:3, 3]
    points = local @ R.T + p
    board = np.eye(4)
    board[:3, :3] = R @ np.diag([1.0, -1.0, -1.0])
    centre = np.array([local[:, 0].mean(), local[:, 1].mean(), local[:, 2].max() + 0.003])
    board[:3, 3] = p + R @ centre  # just behind the feature points
    return points, board


def board_half_extent(local: np.ndarray) -> float:
    """Half side (m) of a square board behind the points ``local`` (desired camera frame)."""
    local = np.asarray(local, dtype=float)
    spread = np.abs(local[:, :2] - local[:, :2].mean(axis=0)).max()
    return float(0.7 * 2.0 * spread)


class MovingSphere:
    """A sphere moving along the segment ``start -> end`` at constant speed.

    ``motion``: ``"pingpong"`` bounces between the two waypoints (its arc length is folded
    with period ``2 |end - start|``), ``"constant"`` keeps the initial velocity forever,
    ``"static"`` never moves. A moving sphere needs ``end != start``: the direction of
    travel is ``(end - start) / |end - start|``.

    Raises:
        ConfigError: for a non-positive radius, an unknown motion, a start or end that is
            not 3 finite numbers, a negative or non-finite speed, or ``end == start`` with a
            moving motion (the value is named).
    """

    def __init__(self, radius: float, start: np.ndarray, end: np.ndarray, speed: float, motion: str):
        if not (math.isfinite(radius) and radius > 0):
            raise ConfigError(f"MovingSphere radius = {radius!r} must be a finite number > 0", field="obstacle_radius")
        if motion not in OBSTACLE_MOTIONS:
            raise ConfigError(f"MovingSphere motion = {motion!r} must be one of {OBSTACLE_MOTIONS}",
                              field="obstacle_motion")
        self.radius = float(radius)
        self.motion = motion
        self.reset(start, end, speed)

    def reset(self, start: np.ndarray, end: np.ndarray, speed: float):
        start, end = _point(start, "obstacle_start"), _point(end, "obstacle_end")
        if not (math.isfinite(speed) and speed >= 0):
            raise ConfigError(f"MovingSphere speed = {speed!r} must be a finite number >= 0", field="obstacle_speed")
        path = end - start
        length = float(np.linalg.norm(path))
        if self.motion != "static" and length == 0.0:
            raise ConfigError(f"MovingSphere end = {end.tolist()} equals its start: a {self.motion!r} sphere needs "
                              "two distinct waypoints", field="obstacle_end")
        self.start, self.end = start, end
        self.position = start.copy()
        self.length = length
        self.direction = path / length if length > 0 else np.zeros(3)
        self.speed = 0.0 if self.motion == "static" else float(speed)
        self.velocity = self.direction * self.speed
        self._travelled = 0.0

    def step(self, dt: float):
        """Advance by ``dt``; the velocity reported afterwards is the one in force now."""
        if self.speed == 0.0:
            return
        if self.motion == "constant":
            self.position = self.position + self.velocity * dt
            return
        # pingpong: arc length folded onto [0, L]
        self._travelled += self.speed * dt
        period = 2.0 * self.length
        phase = self._travelled % period
        if phase <= self.length:
            self.position = self.start + self.direction * phase
            self.velocity = self.direction * self.speed
        else:
            self.position = self.end - self.direction * (phase - self.length)
            self.velocity = -self.direction * self.speed


def _point(p, name: str) -> np.ndarray:
    """``p`` as a fresh float array of shape ``(3,)``, or :class:`ConfigError` naming ``name``."""
    try:
        a = np.array(p, dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ConfigError(f"MovingSphere {name} = {p!r} must be 3 finite numbers", field=name)
    return a
