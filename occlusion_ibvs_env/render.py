"""Overlays drawn on rendered camera images (pure numpy rasterisation).

Colours: desired features are blue squares, true current features green discs, the noisy
measurements yellow crosses, an occluded feature is ringed in red, and each obstacle's image
is outlined in red (the paper's disc ``R / Z_o``) with its conservative cone disc dashed.
"""

from __future__ import annotations

import numpy as np

BLUE = (40, 90, 230)
GREEN = (20, 170, 60)
YELLOW = (240, 200, 0)
RED = (220, 30, 30)
ORANGE = (255, 140, 0)


def _window(img, cx, cy, r):
    h, w = img.shape[:2]
    x0, x1 = max(int(np.floor(cx - r - 1)), 0), min(int(np.ceil(cx + r + 1)), w - 1)
    y0, y1 = max(int(np.floor(cy - r - 1)), 0), min(int(np.ceil(cy + r + 1)), h - 1)
    if x0 > x1 or y0 > y1:
        return None
    yy, xx = np.mgrid[y0:y1 + 1, x0:x1 + 1]
    return (slice(y0, y1 + 1), slice(x0, x1 + 1)), xx + 0.5 - cx, yy + 0.5 - cy


def draw_circle(img: np.ndarray, center, radius: float, color, thickness: float = 2.0,
                filled: bool = False, dashed: bool = False) -> None:
    """Draw a circle (outline or filled) in place; parts outside the image are clipped."""
    if not np.all(np.isfinite(center)) or not np.isfinite(radius) or radius <= 0:
        return
    win = _window(img, center[0], center[1], radius + thickness)
    if win is None:
        return
    sl, dx, dy = win
    d = np.hypot(dx, dy)
    mask = d <= radius if filled else np.abs(d - radius) <= thickness / 2.0
    if dashed:
        mask &= (np.floor((np.arctan2(dy, dx) + np.pi) / (np.pi / 12)) % 2) == 0
    img[sl][mask] = color


def draw_square(img: np.ndarray, center, half: float, color, thickness: float = 2.0) -> None:
    win = _window(img, center[0], center[1], half + thickness)
    if win is None:
        return
    sl, dx, dy = win
    m = np.maximum(np.abs(dx), np.abs(dy))
    img[sl][np.abs(m - half) <= thickness / 2.0] = color


def draw_cross(img: np.ndarray, center, half: float, color, thickness: float = 1.5) -> None:
    win = _window(img, center[0], center[1], half)
    if win is None:
        return
    sl, dx, dy = win
    on_diagonal = (np.abs(dx - dy) <= thickness) | (np.abs(dx + dy) <= thickness)
    mask = on_diagonal & (np.maximum(np.abs(dx), np.abs(dy)) <= half)
    img[sl][mask] = color


def draw_overlay(img: np.ndarray, *, current_px, desired_px, measured_px, occluded,
                 obstacle_px=None, obstacle_radius_px=None, obstacle_cone_radius_px=None,
                 obstacles=()) -> np.ndarray:
    """Draw the IBVS overlay on a copy of ``img``.

    Args:
        img: ``(H, W, 3)`` uint8 camera image.
        current_px, desired_px, measured_px: ``(n, 2)`` pixel positions of the features.
        occluded: ``(n,)`` bools (occluded by any obstacle).
        obstacle_px, obstacle_radius_px, obstacle_cone_radius_px: one obstacle's centre
            (px), disc radius and cone radius (px, or ``None``); kept for one-obstacle callers.
        obstacles: ``(centre_px, disc_radius_px, cone_radius_px or None)`` per obstacle in
            front of the camera, all drawn.

    Returns:
        The drawn copy.
    """
    out = img.copy()
    for q in desired_px:
        draw_square(out, q, 7, BLUE)
    discs = list(obstacles)
    if obstacle_px is not None:
        discs.append((obstacle_px, obstacle_radius_px, obstacle_cone_radius_px))
    for centre, radius, cone in discs:
        draw_circle(out, centre, radius, RED, thickness=2.5)
        if cone is not None:
            draw_circle(out, centre, cone, ORANGE, thickness=1.5, dashed=True)
    for q, occ in zip(current_px, occluded, strict=True):
        draw_circle(out, q, 5, GREEN, filled=True)
        if occ:
            draw_circle(out, q, 10, RED, thickness=2.5)
    for q in measured_px:
        draw_cross(out, q, 5, YELLOW)
    return out
