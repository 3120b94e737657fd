"""Seeded random image states for tests, Monte Carlo checks and benchmarks.

The generator is built the way a reviewer would attack the shield: besides comfortable
states it produces near-occlusion states (a feature on, just outside or already inside the
obstacle's disc) with the obstacle between the camera and the target.
"""

from __future__ import annotations

import numpy as np

from safety.barriers import ImageState

#: Image of 640 x 480 pixels at f = 800 px, in normalized coordinates.
DEFAULT_FOCAL_PX = 800.0
DEFAULT_BOUNDS = (-0.4, 0.4, -0.3, 0.3)
#: Pixel variance 10 (DESIGN.md §5): std sqrt(10) px, normalized by f = 800.
DEFAULT_NOISE_STD = float(np.sqrt(10.0) / DEFAULT_FOCAL_PX)


def random_state(rng: np.random.Generator, near_occlusion: float = 0.6, num_features: int = 4) -> ImageState:
    """One random state: a square target of ``num_features`` corners and a sphere in front.

    With probability ``near_occlusion`` the obstacle centre is placed so that one feature
    sits at ``||Ds|| / R_n`` drawn from ``[0.5, 1.6]`` (inside, on, or just outside the
    disc); otherwise the obstacle is anywhere in the image.
    """
    Z = rng.uniform(0.6, 2.0)
    half = rng.uniform(0.05, 0.18)
    centre = rng.uniform(-0.15, 0.15, size=2)
    ang = rng.uniform(0, 2 * np.pi)
    k = np.arange(num_features)
    corners = np.stack([np.cos(ang + 2 * np.pi * k / num_features), np.sin(ang + 2 * np.pi * k / num_features)], 1)
    features = centre + half * np.sqrt(2) * corners + rng.normal(0, 0.01, size=(num_features, 2))
    depths = Z + rng.uniform(-0.1, 0.1, size=num_features)
    Z_o = rng.uniform(0.25, 0.8) * Z
    R_n = rng.uniform(0.03, 0.15)
    R = R_n * Z_o
    if rng.random() < near_occlusion:
        i = rng.integers(num_features)
        d = R_n * rng.uniform(0.5, 1.6)
        phi = rng.uniform(0, 2 * np.pi)
        s_o = features[i] + d * np.array([np.cos(phi), np.sin(phi)])
    else:
        s_o = rng.uniform(-0.35, 0.35, size=2)
    return ImageState(
        features=features,
        depths=depths,
        obstacle_center=s_o,
        obstacle_depth=Z_o,
        obstacle_radius=R,
        focal_px=DEFAULT_FOCAL_PX,
        image_bounds=DEFAULT_BOUNDS,
    )


def with_measurement(state: ImageState, features, obstacle_center) -> ImageState:
    """A copy of ``state`` with other feature and obstacle-centre coordinates."""
    return ImageState(
        features=features,
        depths=state.depths,
        obstacle_center=obstacle_center,
        obstacle_depth=state.obstacle_depth,
        obstacle_radius=state.obstacle_radius,
        focal_px=state.focal_px,
        image_bounds=state.image_bounds,
        obstacle_image_velocity=state.obstacle_image_velocity,
        obstacle_radius_rate=state.obstacle_radius_rate,
    )
