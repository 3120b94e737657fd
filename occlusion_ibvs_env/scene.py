"""The static target (4 coplanar points) and the moving spherical obstacle. Pure numpy."""

from __future__ import annotations

import numpy as np


def target_points(T_world_desired_camera: np.ndarray, distance: float, size: float) -> tuple[np.ndarray, np.ndarray]:
    """World points of a square target facing the desired camera.

    The square (side ``size``) lies in the plane ``Z = distance`` of the desired camera
    frame, centred on the optical axis. Its corners, in the order used everywhere, are
    ``(-h, -h), (h, -h), (h, h), (-h, h)`` in camera ``(X, Y)`` with ``h = size / 2``:
    top-left, top-right, bottom-right, bottom-left in the desired image.

    Returns:
        ``(points_world (4, 3), board_pose (4, 4))``; the board's local ``z`` points back
        at the camera.
    """
    h = size / 2.0
    local = np.array([[-h, -h, distance], [h, -h, distance], [h, h, distance], [-h, h, distance]])
    R, p = T_world_desired_camera[:3, :3], T_world_desired_camera[:3, 3]
    points = local @ R.T + p
    board = np.eye(4)
    board[:3, :3] = R @ np.diag([1.0, -1.0, -1.0])
    board[:3, 3] = p + R[:, 2] * (distance + 0.003)  # just behind the feature points
    return points, board


class MovingSphere:
    """A sphere moving along the segment ``start -> end`` at constant speed.

    ``motion``: ``"pingpong"`` bounces between the two waypoints, ``"constant"`` keeps the
    initial velocity forever, ``"static"`` never moves.
    """

    def __init__(self, radius: float, start: np.ndarray, end: np.ndarray, speed: float, motion: str):
        self.radius = float(radius)
        self.motion = motion
        self.reset(start, end, speed)

    def reset(self, start: np.ndarray, end: np.ndarray, speed: float):
        self.start = np.asarray(start, dtype=float).copy()
        self.end = np.asarray(end, dtype=float).copy()
        self.position = self.start.copy()
        path = self.end - self.start
        self.length = float(np.linalg.norm(path))
        self.direction = path / self.length if self.length > 0 else np.zeros(3)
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
