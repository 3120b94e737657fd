"""Windowed rendering of the detection image (issue 14): the frame's dark and red pixels at a fraction of the cost.

TinyRenderer's cost is mostly per pixel of the frame (clearing and copying its buffers,
about 50 ns a pixel, background included: 16 ms of an empty 640x480 frame here) plus the
vertex work of every shown triangle in every render (the 96-segment obstacle sphere about
2.7 ms, whether it is in view or not). The detector reads only two masks of the image: the
dark pixels (:func:`occlusion_ibvs_env.perception.marker_mask`) and the red ones
(:func:`~occlusion_ibvs_env.perception.obstacle_mask`); everything it returns is a function
of those two masks. In the scene only the marker spheres are dark and only the obstacle
spheres red (the board and the background are light grey and white, at every shading:
TinyRenderer's ambient term keeps every colour at 60 % or more of its own), so the masks are
zero outside the images of the spheres.

:func:`plan_windows` therefore bounds the image of every sphere (its exact projected
bounding box, :func:`sphere_box`, plus a margin), merges the boxes where one render is
cheaper than two (:func:`merge_windows`), and says which obstacle spheres each window must
show (those whose box it meets: a sphere can hide a marker there; the others are hidden,
which changes no pixel of that window and saves their triangles). The caller renders each
window (:meth:`occlusion_ibvs_env.sim.BulletSim.render`) onto a white frame. A window is the
same block of the full frame pixel for pixel, but for a rare pixel whose sample lies within
about 1e-5 px of a triangle's edge (TinyRenderer rounds the off-centre projection to float32;
measured: 2 mask pixels in 180 frames of random motion, the effect of moving the camera by
micrometres). The robot is hidden in these renders, which is only
exact when no part of it can be in view: :func:`capsules_in_frustum` tests its capsules
against the viewing frustum, and the plan is ``None`` (render the full frame) whenever one
might be, or when a sphere reaches the near plane.
"""

from __future__ import annotations

import functools
import math

import numpy as np

#: Near and far clipping distances (m) of the camera renders (``BulletSim.render``'s defaults).
CAMERA_NEAR, CAMERA_FAR = 0.01, 5.0
#: Pixels added on every side of a sphere's projected box (covers the meshes' deviation
#: from the true sphere and the rounding of the box to pixels).
WINDOW_MARGIN_PX = 3
#: A sphere's bound is this factor times its radius (the 96-segment mesh reaches 1.0003 R).
RADIUS_FACTOR = 1.01
#: Cost of one render call in pixels of the frame (measured: about 0.15 ms for the board and
#: the markers, at about 50 ns per pixel) and of one shown obstacle mesh (2.7 ms). Used only
#: to decide which windows to merge: they change the speed, never a pixel.
CALL_COST_PX = 3_000
OBSTACLE_COST_PX = 50_000


def frame_intrinsics(width: int, height: int, fov_y_deg: float) -> tuple[float, float, float]:
    """``(f, p_x, p_y)`` (px) of the frame TinyRenderer draws for ``fov_y_deg`` and ``width x height``.

    Pixel ``(row, col)`` is sampled at ``u = col, v = row + 1`` with ``u = f x + p_x``,
    ``v = f y + p_y`` (see :data:`occlusion_ibvs_env.perception.SAMPLE_OFFSET`).
    """
    f = 0.5 * height / math.tan(math.radians(fov_y_deg) / 2.0)
    return f, 0.5 * width, 0.5 * height


def sphere_box(center: np.ndarray, radius: float, f: float, px: float, py: float, near: float, far: float):
    """Pixel box ``(col0, row0, col1, row1)`` (half-open, unclipped) holding every sample of a sphere's image.

    ``center`` is in the camera frame (``z`` forward, ``y`` down). The extent of ``u`` is
    exact: the planes through the camera centre that contain the ``y`` axis and touch the
    sphere have ``x / z = tan(theta +- alpha)``, ``theta = atan2(C_x, C_z)``,
    ``sin(alpha) = R / |(C_x, C_z)|`` (and the same for ``v``); the box adds
    :data:`WINDOW_MARGIN_PX`. Returns ``None`` when the sphere is beyond the far plane or
    behind the near plane (not drawn), and ``"full"`` when it reaches the near plane (its
    image is unbounded there: render the full frame).
    """
    cx, cy, cz = (float(v) for v in center)
    r = RADIUS_FACTOR * float(radius)
    if cz - r > far or cz + r < near:
        return None
    if cz - r <= near:
        return "full"
    lo_hi = []
    for c in (cx, cy):
        theta = math.atan2(c, cz)
        alpha = math.asin(min(r / math.hypot(c, cz), 1.0))
        lo_hi.append((math.tan(theta - alpha), math.tan(theta + alpha)))
    (x0, x1), (y0, y1) = lo_hi
    m = WINDOW_MARGIN_PX
    col0, col1 = math.floor(f * x0 + px) - m, math.ceil(f * x1 + px) + m + 1
    row0, row1 = math.floor(f * y0 + py) - 1 - m, math.ceil(f * y1 + py) - 1 + m + 1
    return col0, row0, col1, row1


def clip_box(box, width: int, height: int):
    """``box`` clipped to the frame, or ``None`` when nothing of it is inside."""
    c0, r0, c1, r1 = max(box[0], 0), max(box[1], 0), min(box[2], width), min(box[3], height)
    return (c0, r0, c1, r1) if c0 < c1 and r0 < r1 else None


def capsules_in_frustum(a: np.ndarray, b: np.ndarray, r: np.ndarray, f: float, width: int, height: int,
                        near: float, far: float) -> np.ndarray:
    """Which capsules (camera frame, segment ``a b``, radius ``r``) may be seen: ``(k,)`` bools.

    A capsule is culled when both ends of its segment lie more than ``r`` outside one plane
    of the viewing frustum (the segment's distance to a plane is linear along it, so then
    every point of the capsule is outside); the side planes are taken one pixel wide of
    the image. Conservative: ``True`` may still be out of view, ``False`` never is in it.
    """
    a, b, r = np.atleast_2d(a), np.atleast_2d(b), np.asarray(r, dtype=float).reshape(-1, 1)
    n, d = _frustum_planes(float(f), int(width), int(height), float(near), float(far))
    return ~((a @ n.T - d > r) & (b @ n.T - d > r)).any(axis=1)


@functools.lru_cache(maxsize=16)
def _frustum_planes(f: float, width: int, height: int, near: float, far: float) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals ``(6, 3)`` and offsets ``(6,)`` of the planes ``n . p <= d`` bounding the frustum."""
    normals, offsets = [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]], [-near, far]
    for t, axis in (((0.5 * width + 1.0) / f, 0), ((0.5 * height + 1.0) / f, 1)):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis], n[2] = sign, -t
            normals.append(n / np.linalg.norm(n))
            offsets.append(0.0)
    return np.array(normals), np.array(offsets)


def merge_windows(boxes: list, obstacle_boxes: list) -> list[tuple[tuple[int, int, int, int], tuple[int, ...]]]:
    """Merge clipped boxes while one render of their union is cheaper; ``[(box, shown obstacles)]``.

    A window's cost is :data:`CALL_COST_PX` plus its area plus :data:`OBSTACLE_COST_PX` for
    every obstacle whose box it meets (those must be shown in its render). Greedy: the pair
    whose union saves most is merged until none saves.
    """

    def shown(box):
        return tuple(k for k, ob in enumerate(obstacle_boxes)
                     if ob is not None and ob[0] < box[2] and box[0] < ob[2] and ob[1] < box[3] and box[1] < ob[3])

    @functools.cache
    def cost(box):
        return CALL_COST_PX + (box[2] - box[0]) * (box[3] - box[1]) + OBSTACLE_COST_PX * len(shown(box))

    boxes = list(boxes)
    while len(boxes) > 1:
        best, pair = 0.0, None
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                u = (min(boxes[i][0], boxes[j][0]), min(boxes[i][1], boxes[j][1]),
                     max(boxes[i][2], boxes[j][2]), max(boxes[i][3], boxes[j][3]))
                saving = cost(boxes[i]) + cost(boxes[j]) - cost(u)
                if saving > best:
                    best, pair = saving, (i, j, u)
        if pair is None:
            break
        i, j, u = pair
        boxes = [bx for k, bx in enumerate(boxes) if k not in (i, j)] + [u]
    return [(box, shown(box)) for box in boxes]


def plan_windows(T_world_camera: np.ndarray, width: int, height: int, fov_y_deg: float, near: float, far: float,
                 markers: list, obstacles: list, robot_capsules) -> list | None:
    """The windows to render for the detection image, or ``None`` for the full frame (module docstring).

    Args:
        T_world_camera: camera pose (vision convention) of the render.
        width, height, fov_y_deg, near, far: the render's frame (as passed to ``BulletSim.render``).
        markers: ``[(world position (3,), radius)]`` of the dark spheres (always shown).
        obstacles: ``[(world position (3,), radius)]`` of the red spheres, in the order whose
            indices the plan's ``shown`` tuples refer to.
        robot_capsules: ``(a, b, r)`` world-frame capsules of the robot's visual shapes.

    Returns:
        ``[(col, row, w, h), shown obstacle indices)]``, or ``None``.
    """
    R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
    f, px, py = frame_intrinsics(width, height, fov_y_deg)
    a, b, r = robot_capsules
    if len(r) and capsules_in_frustum((a - t) @ R, (b - t) @ R, r, f, width, height, near, far).any():
        return None

    def box(position, radius):
        bx = sphere_box((np.asarray(position, dtype=float) - t) @ R, radius, f, px, py, near, far)
        return bx if bx is None or bx == "full" else clip_box(bx, width, height)

    marker_boxes = [box(p, rad) for p, rad in markers]
    obstacle_boxes = [box(p, rad) for p, rad in obstacles]
    if any(bx == "full" for bx in marker_boxes + obstacle_boxes):
        return None
    windows = merge_windows([bx for bx in marker_boxes + obstacle_boxes if bx is not None], obstacle_boxes)
    return [((c0, r0, c1 - c0, r1 - r0), shown) for (c0, r0, c1, r1), shown in windows]
