"""Pinhole-camera geometry shared by the environment and the safety shield.

Why a package of its own: docs/DESIGN.md §6 requires that ``safety/`` imports nothing from
``occlusion_ibvs_env/`` and that the environment imports nothing from ``safety/``, yet both
need the *same* projection, interaction matrices and sphere-image formulas (the env for its
ground-truth metrics and rendering, the shield for its barriers). Writing them twice would
give two drifting copies of one formula, so they live here, once, in pure numpy, and both
wings import them. Nothing in this package knows about PyBullet, Gymnasium or any solver.

Conventions (docs/DESIGN.md §2): the camera frame has ``z`` along the optical axis, ``x`` to the
right and ``y`` down. Normalized coordinates are ``x = X/Z, y = Y/Z``; pixels are
``u = f x + px``. A static point moves in the camera frame as ``dP/dt = -v - w x P`` under
the camera twist ``V = (v, w)``.
"""

from ibvs_geometry.camera import (
    normalized_to_pixels,
    pixels_to_normalized,
    project_points,
)
from ibvs_geometry.capsule import (
    capsule_sphere_distance,
    capsule_sphere_distance_rate,
    segment_point_closest,
)
from ibvs_geometry.interaction import (
    depth_rate,
    interaction_matrix_gradients,
    interaction_matrix_stack,
    point_interaction_matrix,
    point_velocity_camera,
    radius_interaction_row,
)
from ibvs_geometry.sphere import (
    CONE_RADIUS_CAP,
    SPHERE_RADIUS_MODELS,
    cone_radius_interaction_row,
    min_feature_obstacle_distance,
    segment_sphere_occluded,
    sphere_image_radius,
    sphere_radius_terms,
)

__all__ = [
    "CONE_RADIUS_CAP",
    "SPHERE_RADIUS_MODELS",
    "capsule_sphere_distance",
    "capsule_sphere_distance_rate",
    "cone_radius_interaction_row",
    "depth_rate",
    "interaction_matrix_gradients",
    "interaction_matrix_stack",
    "min_feature_obstacle_distance",
    "normalized_to_pixels",
    "pixels_to_normalized",
    "point_interaction_matrix",
    "point_velocity_camera",
    "project_points",
    "radius_interaction_row",
    "segment_point_closest",
    "segment_sphere_occluded",
    "sphere_image_radius",
    "sphere_radius_terms",
]
