"""Pinhole projection between camera-frame points, normalized coordinates and pixels."""

from __future__ import annotations

import numpy as np


def project_points(points_cam: np.ndarray) -> np.ndarray:
    """Project camera-frame points to normalized image coordinates.

    .. math::  x = X / Z, \\qquad y = Y / Z

    Args:
        points_cam: ``(n, 3)`` points in the camera frame, metres. ``Z`` must be positive.

    Returns:
        ``(n, 2)`` normalized coordinates (dimensionless).

    Raises:
        ValueError: if a point has ``Z <= 0`` (behind or on the camera plane).
    """
    points_cam = np.asarray(points_cam, dtype=float)
    if points_cam.ndim != 2 or points_cam.shape[1] != 3:
        raise ValueError(f"points_cam must have shape (n, 3), got {points_cam.shape}")
    z = points_cam[:, 2]
    if np.any(~(z > 0.0)):
        raise ValueError(f"cannot project points with Z <= 0 (or non-finite): Z = {z}")
    return points_cam[:, :2] / z[:, None]


def normalized_to_pixels(s: np.ndarray, focal_px: float, principal_point: tuple[float, float]) -> np.ndarray:
    """``u = f x + px``, ``v = f y + py`` for ``s`` of shape ``(..., 2)``."""
    s = np.asarray(s, dtype=float)
    return s * focal_px + np.asarray(principal_point, dtype=float)


def pixels_to_normalized(q: np.ndarray, focal_px: float, principal_point: tuple[float, float]) -> np.ndarray:
    """Inverse of :func:`normalized_to_pixels`."""
    q = np.asarray(q, dtype=float)
    return (q - np.asarray(principal_point, dtype=float)) / focal_px
