"""The eye-in-hand pinhole camera: intrinsics, its fixed mount on the flange, projection.

The projection formulas themselves live in :mod:`ibvs_geometry` (shared with the shield);
this module only adds the frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ibvs_geometry import normalized_to_pixels


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF convention: ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (fixed axes x, y, z)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    Ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    Rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics ``(f, px, py)`` and image size, and the flange-to-camera pose.

    The camera frame has ``z`` along the optical axis, ``x`` right and ``y`` down.
    """

    width: int
    height: int
    focal_px: float
    principal_point: tuple[float, float]
    flange_to_camera: np.ndarray

    @classmethod
    def from_config(cls, config) -> "PinholeCamera":
        T = np.eye(4)
        T[:3, :3] = rpy_matrix(*np.radians(config.camera_rpy_deg))
        T[:3, 3] = config.camera_offset
        return cls(config.image_width, config.image_height, float(config.focal_px), config.principal, T)

    @property
    def fov_y_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.height / (2.0 * self.focal_px)))

    def to_camera(self, T_world_camera: np.ndarray, points_world: np.ndarray) -> np.ndarray:
        """Camera-frame coordinates ``(n, 3)`` of world points ``(n, 3)``."""
        R = T_world_camera[:3, :3]
        return (np.asarray(points_world) - T_world_camera[:3, 3]) @ R

    def to_pixels(self, s: np.ndarray) -> np.ndarray:
        return normalized_to_pixels(s, self.focal_px, self.principal_point)

    def in_image(self, s: np.ndarray) -> np.ndarray:
        """Which normalized points ``(n, 2)`` fall inside the image rectangle."""
        q = self.to_pixels(s)
        return (q[:, 0] >= 0) & (q[:, 0] <= self.width) & (q[:, 1] >= 0) & (q[:, 1] <= self.height)
