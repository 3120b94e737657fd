"""The camera image as the sensor: marker detection, PnP depths, the sphere's cone fit, a Kalman filter.

Used by ``features_from="image"`` (:class:`ImagePerception`); every function here sees the
rendered RGB image and the known geometry (target layout, marker and sphere radii, camera
intrinsics), never the simulator's state.

**Why dot markers, not an AprilTag.** The target's four features are black spherical
markers (radius :data:`MARKER_RADIUS`) on a grey board. Each one is detected on its own
(threshold on darkness, connected components, centroid: sub-pixel by averaging the
component's pixel centres), so a sphere that covers part of one marker biases that
marker's centre and a sphere that covers it removes that one feature: the other three
stay measured, which is what the shield's validity mask needs. One AprilTag carrying the
four corners is lost as a whole as soon as any part of its border is covered. The price is
identity: four equal dots are symmetric under quarter turns, so :class:`MarkerTracker`
labels them once (the labelling with the smallest in-plane rotation from the desired view,
valid while the start view is within 45 degrees of it, as in every shipped scene) and then
tracks them with the camera's own motion (``s + dt L(s, Z) V``) and a gated assignment.

**Pixel convention (measured).** PyBullet's TinyRenderer samples pixel ``(row, col)`` of
the returned image (top row first) at ``u = col``, ``v = row + 1`` in ``u = f x + p_x``,
``v = f y + p_y`` (it rasterises at integer window coordinates, bottom-up), not at the
pixel centre ``(col + 0.5, row + 0.5)``: with the centre convention every marker came out
``(+0.49, -0.49)`` px off the true projection over 1200 detections; with
:data:`SAMPLE_OFFSET` the bias is gone (``tests/test_perception.py`` checks it).

**Sphere from its silhouette.** The sphere (known radius ``R``) is seen inside the cone of
rays tangent to it: unit rays ``r`` with ``r . a = cos(alpha)``, ``a = C / |C|``,
``sin(alpha) = R / |C|``. The tangent rays therefore lie on a *plane* cut through the unit
sphere of directions. :func:`fit_sphere_cone` fits that plane to the unit rays of the
silhouette's edge points (total least squares: normal = the covariance's smallest
eigenvector, offset ``d = n . mean``), so ``a = n``, ``cos(alpha) = d`` and
``C = a R / sin(alpha)``: the exact centre and depth of an off-axis sphere (whose image
is an ellipse, not a circle), from any arc that is not straight (a sphere cut by the image
border still works). The depth is ``Z_o = C_z``, the centre ``(C_x, C_y) / C_z`` and the
radius ``R / Z_o``, the observation's disc radius.

**Obstacle filter.** :class:`ObstacleKalman` (docstring) estimates each sphere's *own*
image motion (``obstacle_drift``) from the measured centres and radii, with the camera's
known motion as an input.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from ibvs_geometry import point_interaction_matrix, radius_interaction_row

#: Radius (m) of the black marker spheres at the target's feature points.
MARKER_RADIUS = 0.008
#: A pixel is "dark" (marker) when all its channels are below this.
DARK_MAX = 64
#: Smallest HSV value (brightness) of an obstacle pixel (:func:`obstacle_mask`).
RED_MIN = 80
#: Largest G or B value of any colour that :func:`obstacle_mask`'s HSV test accepts (every one
#: of the 2^24 RGB colours is checked in ``tests/test_windowed_render.py``).
RED_GB_MAX = 157
#: Smallest marker component (px) that counts as a detection.
MIN_MARKER_AREA = 6
#: Smallest obstacle component (px) that is fitted.
MIN_OBSTACLE_AREA = 30
#: A marker is *suspect* when its area is below this fraction of the area its depth predicts.
SUSPECT_AREA_RATIO = 0.8

#: Status codes of a feature (``info["feature_status"]``).
STATUS_OK, STATUS_SUSPECT, STATUS_MISSING = 0, 1, 2


#: ``(u, v)`` of pixel ``(row, col)`` is ``(col, row) + SAMPLE_OFFSET`` (module docstring).
SAMPLE_OFFSET = np.array([0.0, 1.0])


def pixel_coordinates(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``(k, 2)`` image coordinates ``(u, v)`` where pixels ``(rows, cols)`` were sampled."""
    return np.column_stack((np.asarray(cols, dtype=float), np.asarray(rows, dtype=float))) + SAMPLE_OFFSET


def marker_mask(img: np.ndarray) -> np.ndarray:
    """uint8 mask (0/255) of the dark (marker) pixels of an ``(H, W, 3)`` uint8 RGB image."""
    return cv2.inRange(img, (0, 0, 0), (DARK_MAX - 1,) * 3)


def obstacle_mask(img: np.ndarray) -> np.ndarray:
    """uint8 mask (0/255) of the obstacle's red pixels (any shading of the lit sphere).

    HSV: hue within 10 (of 180) of red, saturation ``>= 150``, value ``>= RED_MIN``;
    shading scales R, G, B together, so it keeps hue and saturation. The HSV test runs
    only on the bounding box of the pixels that can pass it at all (R ``>= RED_MIN``, G and
    B ``<=`` :data:`RED_GB_MAX`): the same mask, at a third of the cost of converting the
    whole image.
    """
    candidates = cv2.inRange(img, (RED_MIN, 0, 0), (255, RED_GB_MAX, RED_GB_MAX))
    x, y, w, h = cv2.boundingRect(candidates)
    out = np.zeros(img.shape[:2], dtype=np.uint8)
    if w > 0:
        out[y:y + h, x:x + w] = _red_hsv_mask(img[y:y + h, x:x + w])
    return out


def _red_hsv_mask(img: np.ndarray) -> np.ndarray:
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    low = cv2.inRange(hsv, (0, 150, RED_MIN), (10, 255, 255))
    high = cv2.inRange(hsv, (170, 150, RED_MIN), (180, 255, 255))
    return cv2.bitwise_or(low, high)


@dataclass
class Blobs:
    """Dark components of one image: centroids ``(k, 2)`` (px), areas ``(k,)``, and per blob
    whether it touches the obstacle's pixels (dilated by 2 px) or the image border."""

    centroids: np.ndarray
    areas: np.ndarray
    near_obstacle: np.ndarray
    at_border: np.ndarray


def detect_blobs(img: np.ndarray, obstacle: np.ndarray | None = None) -> Blobs:
    """The marker candidates of ``img``: outer contours of the dark mask, each component's
    centroid the mean of its pixels' sample points (module docstring), its area in pixels.

    Args:
        img: ``(H, W, 3)`` uint8 RGB.
        obstacle: the obstacle mask (:func:`obstacle_mask`), or ``None`` for "no obstacle".
    """
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    mask = marker_mask(img)
    h, w = mask.shape
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    grown = None
    if obstacle is not None and obstacle.any():
        grown = cv2.dilate(obstacle, np.ones((5, 5), np.uint8))
    centroids, areas, near, border = [], [], [], []
    for c in contours:
        x0, y0, bw, bh = cv2.boundingRect(c)
        roi = np.zeros((bh, bw), np.uint8)
        cv2.drawContours(roi, [c], 0, 255, thickness=cv2.FILLED, offset=(-x0, -y0))
        roi &= mask[y0:y0 + bh, x0:x0 + bw]   # the component's own pixels (no fill of neighbours)
        mom = cv2.moments(roi, binaryImage=True)
        if mom["m00"] < MIN_MARKER_AREA:
            continue
        centroids.append((x0 + mom["m10"] / mom["m00"], y0 + mom["m01"] / mom["m00"]))
        areas.append(mom["m00"])
        border.append(x0 == 0 or y0 == 0 or x0 + bw == w or y0 + bh == h)
        near.append(grown is not None and bool((grown[y0:y0 + bh, x0:x0 + bw] & roi).any()))
    centroids = np.asarray(centroids, dtype=float).reshape(-1, 2) + SAMPLE_OFFSET
    areas, near, border = np.asarray(areas, dtype=float), np.asarray(near, dtype=bool), np.asarray(border, dtype=bool)
    return Blobs(centroids, areas, near, border)


def fit_sphere_cone(rays: np.ndarray, radius: float) -> np.ndarray | None:
    """Camera-frame centre ``C (3,)`` of a sphere of ``radius`` from unit rays of its silhouette edge.

    Total-least-squares plane ``n . r = d`` through the rays (module docstring); ``None``
    when fewer than 5 rays are given or the plane does not describe a cone
    (``d`` not in ``(0, 1)``).
    """
    rays = np.asarray(rays, dtype=float)
    if rays.ndim != 2 or rays.shape[1] != 3 or len(rays) < 5:
        return None
    m = rays.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((rays - m).T))
    n = vecs[:, 0]
    d = float(n @ m)
    if d < 0:
        n, d = -n, -d
    if not (0.0 < d < 1.0):
        return None
    return n * (radius / math.sqrt(1.0 - d * d))


def silhouette_edge_pixels(mask: np.ndarray) -> np.ndarray:
    """``(k, 2)`` sub-pixel edge points (px) of the largest component of ``mask``.

    The outer contour's pixel centres, moved half a pixel outwards (away from the
    component's centroid): the true edge lies between the last pixel centre inside and
    the first outside. Points within 1.5 px of the image border are dropped (the border
    cuts the silhouette there, it is not its edge). Empty when the largest component is
    smaller than :data:`MIN_OBSTACLE_AREA`.
    """
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2))
    c = max(contours, key=cv2.contourArea)
    if cv2.contourArea(c) < MIN_OBSTACLE_AREA:
        return np.zeros((0, 2))
    pts = c.reshape(-1, 2).astype(float) + SAMPLE_OFFSET  # (col, row) -> (u, v)
    centre = pts.mean(axis=0)
    d = pts - centre
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    pts = pts + 0.5 * d / np.maximum(norm, 1e-9)
    h, w = mask.shape
    inside = (pts[:, 0] > 1.5) & (pts[:, 0] < w - 1.5) & (pts[:, 1] > 1.5) & (pts[:, 1] < h - 1.5)
    return pts[inside]


def sphere_measurement_std_px(n_edge: int, base_px: float = 0.5) -> float:
    """Pixel std assumed for a cone fit from ``n_edge`` edge points (heuristic, docs/RESULTS.md).

    ``base_px`` for a sphere in full view (about 60 or more edge points at the scenes'
    sizes: measured centre error below 0.2 px), growing as ``(60 / n_edge)^2`` for the short
    arcs of a sphere cut by the image border (measured: about 1, 3 and 15 px at 52, 32 and
    18 points).
    """
    return base_px * max(1.0, 60.0 / max(n_edge, 1)) ** 2


def measure_sphere(img_or_mask: np.ndarray, focal_px: float, principal, radius: float):
    """``(centre (2,) normalized, depth Z_o, R / Z_o, n_edge_points)`` of the red sphere, or ``None``.

    Args:
        img_or_mask: an RGB image or an obstacle mask (:func:`obstacle_mask`).
        focal_px, principal: intrinsics of the image (px).
        radius: the sphere's known metric radius.
    """
    mask = obstacle_mask(img_or_mask) if img_or_mask.ndim == 3 else img_or_mask
    edge = silhouette_edge_pixels(mask)
    if len(edge) < 8:
        return None
    xy = (edge - np.asarray(principal, dtype=float)) / focal_px
    rays = np.column_stack((xy, np.ones(len(xy))))
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    C = fit_sphere_cone(rays, radius)
    if C is None or C[2] <= 1e-3:
        return None
    Z = float(C[2])
    return np.array([C[0] / Z, C[1] / Z]), Z, radius / Z, len(edge)


# ---------------------------------------------------------------------------------- PnP
def camera_matrix(focal_px: float, principal) -> np.ndarray:
    px, py = principal
    return np.array([[focal_px, 0.0, px], [0.0, focal_px, py], [0.0, 0.0, 1.0]])


def marker_image_areas(points_camera: np.ndarray, focal_px: float, marker_radius: float = MARKER_RADIUS) -> np.ndarray:
    """Image areas (px^2) of marker spheres of ``marker_radius`` centred at ``points_camera``
    ``(n, 3)``: ``pi (f r_m / Z)^2 / cos(alpha)``, ``cos(alpha) = Z / |P|`` (a small sphere's
    image is an ellipse of area ``pi f^2 (r_m / |P|)^2 / cos^3(alpha)``, to first order in
    ``r_m / |P|``)."""
    P = np.asarray(points_camera, dtype=float)
    Z = np.maximum(P[:, 2], 1e-6)
    cos_a = Z / np.linalg.norm(P, axis=1)
    return math.pi * (focal_px * marker_radius / Z) ** 2 / cos_a


def solve_target_pose(object_points: np.ndarray, image_px: np.ndarray, K: np.ndarray,
                      guess: tuple[np.ndarray, np.ndarray] | None = None, allow_ambiguous: bool = False,
                      areas: np.ndarray | None = None, marker_radius: float = MARKER_RADIUS):
    """Pose ``(rvec, tvec)`` of the target from ``k >= 3`` correspondences, or ``None``.

    ``k >= 4``: IPPE (planar targets, no guess needed), refined by Levenberg-Marquardt
    (``cv2.solvePnPRefineLM``), or the iterative solver from ``guess``; ``k = 3`` uses the
    iterative solver from ``guess`` (the previous pose): three points alone have up to
    four poses, all with zero reprojection error. Without a guess and with the markers'
    measured image ``areas`` (px^2; ``NaN`` for a marker whose area says nothing, e.g. a
    partly covered one), the choice among P3P's poses (:func:`p3p_candidates`) is the one
    whose predicted areas (:func:`marker_image_areas`) fit the finite ones best in
    ``sum(log(area / predicted)^2)``. In the synthetic cases of ``tests/test_perception.py``
    (a 0.16 m square at 0.5 m, turned 0 to 0.5 rad, 320x240) the wrong poses put some
    marker 2.4-22 cm off in depth, and the best wrong pose's cost was 8-70x the true one's
    (a clean marker's area is within 1% of its prediction there). Without a guess or
    finite areas, ``allow_ambiguous`` takes SQPnP's pose (one of the four, arbitrary)
    instead of ``None``.
    """
    obj = np.ascontiguousarray(object_points, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(image_px, dtype=np.float64).reshape(-1, 1, 2)
    k = len(obj)
    dist = np.zeros(4)
    if k >= 4:
        if guess is not None:
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, guess[0].copy(), guess[1].copy(),
                                          useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        else:
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
            if ok:
                rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    elif k == 3 and guess is not None:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, guess[0].copy(), guess[1].copy(),
                                      useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    elif k == 3 and areas is not None:
        pose = _p3p_by_area(obj.reshape(3, 3), img, K, np.asarray(areas, dtype=float), marker_radius)
        if pose is None:
            return None
        ok, rvec, tvec = True, pose[0], pose[1]
    elif k == 3 and allow_ambiguous:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_SQPNP)
    else:
        return None
    if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return None
    return rvec.reshape(3), tvec.reshape(3)


def p3p_candidates(object_points: np.ndarray, image_px: np.ndarray, K: np.ndarray) -> list:
    """Every pose ``(rvec, tvec)`` of P3P (``cv2.solveP3P``) with all three points in front."""
    obj = np.ascontiguousarray(object_points, dtype=np.float64).reshape(3, 1, 3)
    img = np.ascontiguousarray(image_px, dtype=np.float64).reshape(3, 1, 2)
    try:
        n, rvecs, tvecs = cv2.solveP3P(obj, img, K, np.zeros(4), flags=cv2.SOLVEPNP_P3P)
    except cv2.error:
        return []
    out = []
    for r, t in zip(rvecs[:n], tvecs[:n], strict=True):
        r, t = np.asarray(r, dtype=float).reshape(3), np.asarray(t, dtype=float).reshape(3)
        if np.all(np.isfinite(r)) and np.all(np.isfinite(t)) and np.all(
                target_points_camera(obj.reshape(3, 3), (r, t))[:, 2] > 1e-3):
            out.append((r, t))
    return out


def _p3p_by_area(obj, img, K, areas, marker_radius):
    best, best_cost = None, math.inf
    for pose in p3p_candidates(obj, img, K):
        r = np.log(areas / marker_image_areas(target_points_camera(obj, pose), K[0, 0], marker_radius))
        cost = float(np.sum(r[np.isfinite(r)] ** 2))
        if cost < best_cost:
            best, best_cost = pose, cost
    return best


def target_points_camera(object_points: np.ndarray, pose) -> np.ndarray:
    """``(n, 3)`` camera-frame points of the target at ``pose = (rvec, tvec)``."""
    R, _ = cv2.Rodrigues(np.asarray(pose[0], dtype=float))
    return np.asarray(object_points, dtype=float) @ R.T + np.asarray(pose[1], dtype=float)


# ---------------------------------------------------------------------------------- tracking
def label_by_layout(points: np.ndarray, layout: np.ndarray) -> np.ndarray:
    """Labels (indices into ``layout``) of ``k >= 3`` image points of a 4-point target.

    Every injective labelling is scored by the residual of the best similarity transform
    (rotation, scale, shift; no reflection) from ``layout[labels]`` to ``points``, plus
    ``0.01 |rotation angle|`` to choose, among the quarter turns of a symmetric layout,
    the one closest to upright. ``layout`` is the desired image (normalized ``(n, 2)``).
    """
    points = np.asarray(points, dtype=float)
    best, best_cost = None, math.inf
    for labels in itertools.permutations(range(len(layout)), len(points)):
        src = layout[list(labels)]
        a, b = src - src.mean(0), points - points.mean(0)
        za, zb = a[:, 0] + 1j * a[:, 1], b[:, 0] + 1j * b[:, 1]
        s = np.vdot(za, zb) / max(np.vdot(za, za).real, 1e-12)   # complex scale-rotation
        resid = np.linalg.norm(zb - s * za) / max(np.linalg.norm(zb), 1e-12)
        cost = resid + 0.01 * abs(np.angle(s))
        if cost < best_cost:
            best, best_cost = np.array(labels), cost
    return best


@dataclass
class Measurement:
    """What :class:`ImagePerception` reads from one image (normalized coordinates, metres)."""

    features: np.ndarray          # (n, 2): detected centre; PnP prediction where not detected
    status: np.ndarray            # (n,) STATUS_OK / STATUS_SUSPECT / STATUS_MISSING
    depths: np.ndarray            # (n,) from PnP (the previous pose's when PnP failed)
    pnp_ok: bool
    pnp_points: int               # correspondences used
    obstacle: tuple | None        # (centre (2,), Z_o, R_n, n_edge) of the sphere, None if not seen
    predicted: np.ndarray = field(default=None)  # (n, 2) PnP reprojection of every feature
    detected: np.ndarray = field(default=None)   # (n, 2) the markers' own centroids, NaN where missing

    @property
    def valid(self) -> np.ndarray:
        return self.status == STATUS_OK


class ImagePerception:
    """Detection, labelling, PnP depths and the obstacle's cone fit for the 4-point target.

    **What each feature reports** (:attr:`Measurement.features`, status in
    :attr:`Measurement.status`): an *ok* marker (detected clean: away from the sphere's image
    and the image border, and as large as its depth predicts) its own centroid; a *missing*
    one its reprojection from the PnP pose of the others; a *suspect* one (touching the
    sphere's image or the image border, or smaller than its depth predicts) its centroid,
    except that a suspect touching the sphere's image is moved towards its PnP reprojection
    when the pose was solved from at least three ok markers, starting from the previous
    image's pose (on the first image after :meth:`reset` the centroid is kept unless four
    markers are ok): onto the reprojection if that
    lies within the marker's image radius ``rho = r_m / Z_i`` (normalized) of the centroid,
    else ``rho`` along the way. The reason: a partly covered marker's visible part is its
    far side, so its centroid is biased *away from the sphere*, which overstates its
    clearance, while the clean markers' pose predicts the centre better; and the centroid
    of any visible part of a disc lies inside the disc, so the true centre is within ``rho``
    of the centroid: a reprojection farther than that (a wrong three-point pose) is not
    believed beyond it. In the detector study (``tools/perception_study.py errors``, 600
    states at 320x240, docs/RESULTS.md) this cut the error of the suspects touching the
    sphere from 2.2 px median, 8.0 px p95 (their centroids) to 0.3 and 3.8 px; for the
    suspects at the border or too small the three-point reprojection was worse than their
    centroid (1.3 against 1.0 px median, 10.6 against 3.9 px p95), so they keep it. The
    centroids stay in :attr:`Measurement.detected`. A suspect feature keeps its status
    either way, so the shield's invalid-feature rule still applies to it.

    **Pose from three markers.** With a previous pose, the iterative PnP starts from it. On
    the first image (or after the pose was lost) three points alone have up to four exact
    poses; their markers' areas choose one (:func:`solve_target_pose`). An arbitrary one of
    the four put the depths up to 22 cm off, which then made the next image's area test
    call clean markers suspect and its gated assignment lose a marker.

    Args:
        object_points: ``(n, 3)`` target points (m) in the target's own frame (here the
            desired camera frame), in observation order.
        desired: ``(n, 2)`` desired normalized image points (the labelling's reference).
        focal_px, principal: intrinsics of the image that is passed to :meth:`measure`.
        obstacle_radius: metric radius of the (single) sphere.
        marker_radius: metric radius of the markers (for the expected-area test).
    """

    def __init__(self, object_points, desired, focal_px: float, principal, obstacle_radius: float,
                 marker_radius: float = MARKER_RADIUS):
        self.object_points = np.asarray(object_points, dtype=float)
        self.desired = np.asarray(desired, dtype=float).reshape(-1, 2)
        self.n = len(self.object_points)
        self.f = float(focal_px)
        self.principal = np.asarray(principal, dtype=float)
        self.K = camera_matrix(self.f, self.principal)
        self.obstacle_radius = float(obstacle_radius)
        self.marker_radius = float(marker_radius)
        self.reset()

    def reset(self):
        self._pose = None
        self._last = None   # (n, 2) last feature estimates (normalized)
        self._depths = None

    def _to_norm(self, px):
        return (np.asarray(px, dtype=float) - self.principal) / self.f

    def _assign(self, pts: np.ndarray, areas: np.ndarray, twist, dt: float) -> np.ndarray:
        """Blob index per feature (``-1``: none): labelled by layout on the first image, else
        the gated optimal assignment to the predicted positions ``s + dt L(s, Z) V``."""
        n = self.n
        assigned = -np.ones(n, dtype=int)
        if self._last is None:
            if len(pts) >= 3:
                use = np.argsort(-areas)[:n]
                assigned[label_by_layout(pts[use], self.desired)] = use
            return assigned
        if not len(pts):
            return assigned
        pred = self._last.copy()
        if twist is not None and dt > 0 and self._depths is not None:
            V = np.asarray(twist, dtype=float)
            for i in range(n):
                pred[i] = pred[i] + dt * (point_interaction_matrix(pred[i, 0], pred[i, 1],
                                                                   max(self._depths[i], 1e-3)) @ V)
        Z = self._depths if self._depths is not None else np.full(n, 0.5)
        gate = np.maximum(2.5 * self.marker_radius / np.maximum(Z, 1e-3), 12.0 / self.f)
        cost = np.linalg.norm(pred[:, None, :] - pts[None, :, :], axis=2)
        rows, cols = linear_sum_assignment(cost)
        for r, c in zip(rows, cols, strict=True):
            if cost[r, c] <= gate[r]:
                assigned[r] = c
        return assigned

    def measure(self, img: np.ndarray, twist: np.ndarray | None = None, dt: float = 0.0) -> Measurement:
        """Measure the features and the sphere in ``img``.

        ``twist`` (camera frame, executed since the previous image) and ``dt`` predict
        where each labelled marker moved (``s + dt L(s, Z) V``) before the gated
        assignment; the first image after :meth:`reset` is labelled by
        :func:`label_by_layout`.
        """
        prior = self._pose
        obst = obstacle_mask(img)
        blobs = detect_blobs(img, obst)
        sphere = measure_sphere(obst, self.f, self.principal, self.obstacle_radius)
        pts = self._to_norm(blobs.centroids)
        n = self.n
        assigned = self._assign(pts, blobs.areas, twist, dt)
        status = np.full(n, STATUS_MISSING)
        features = np.zeros((n, 2))
        covered = np.zeros(n, dtype=bool)   # touches the sphere's image
        for i in np.flatnonzero(assigned >= 0):
            j = assigned[i]
            features[i] = pts[j]
            covered[i] = blobs.near_obstacle[j]
            status[i] = STATUS_SUSPECT if (blobs.near_obstacle[j] or blobs.at_border[j]) else STATUS_OK
            if status[i] == STATUS_OK and self._depths is not None:
                expected = math.pi * (self.f * self.marker_radius / max(self._depths[i], 1e-3)) ** 2
                if blobs.areas[j] < SUSPECT_AREA_RATIO * expected:
                    status[i] = STATUS_SUSPECT
        ok = status == STATUS_OK
        use = ok if ok.sum() >= 3 else status != STATUS_MISSING
        pose = None
        if use.sum() >= 3:
            areas = None
            if self._pose is None and use.sum() == 3:
                # three markers without a previous pose: their areas choose among P3P's poses
                # (a suspect marker's area is cut, so it gives none)
                areas = np.array([blobs.areas[assigned[i]] if ok[i] else np.nan for i in np.flatnonzero(use)])
                areas = areas if np.isfinite(areas).any() else None
            pose = solve_target_pose(self.object_points[use], features[use] * self.f + self.principal, self.K,
                                     self._pose, allow_ambiguous=True, areas=areas,
                                     marker_radius=self.marker_radius)
        if pose is not None:
            P = target_points_camera(self.object_points, pose)
            if np.any(P[:, 2] <= 1e-3):
                pose = None
        if pose is not None:
            self._pose = pose
            depths = P[:, 2].copy()
            predicted = P[:, :2] / P[:, 2:3]
        else:
            # no pose: keep the last depths; on the first image (fewer than 3 usable markers right
            # after reset) fall back to the goal pose's depths (the target geometry in the desired
            # camera frame, known to the controller anyway): finite and positive, so the shield
            # gets a valid state, and every such feature is missing or suspect (never OK here),
            # so the shield's invalid-feature rule applies to it
            depths = self._depths.copy() if self._depths is not None else self.object_points[:, 2].copy()
            predicted = self._last.copy() if self._last is not None else features.copy()
        missing = status == STATUS_MISSING
        detected = features.copy()
        detected[missing] = np.nan
        features[missing] = predicted[missing]
        if pose is not None and ok.sum() >= 3 and (ok.sum() >= 4 or prior is not None):
            # a marker touching the sphere's image has its centroid biased away from the sphere
            # (its visible part is its far part); the pose of >= 3 clean markers predicts it
            # better, within the disc the true centre must lie in (class docstring)
            for i in np.flatnonzero((status == STATUS_SUSPECT) & covered):
                rho = self.marker_radius / max(depths[i], 1e-3)
                d = predicted[i] - detected[i]
                dist = float(np.linalg.norm(d))
                features[i] = predicted[i] if dist <= rho else detected[i] + d * (rho / dist)
        self._depths = depths
        self._last = features.copy()
        return Measurement(features=features, status=status, depths=depths, pnp_ok=pose is not None,
                           pnp_points=int(use.sum()), obstacle=sphere, predicted=predicted, detected=detected)


# ---------------------------------------------------------------------------------- Kalman filter
class ObstacleKalman:
    """Kalman filter on one sphere's image centre and radius, estimating its own image motion.

    State ``z = (x_o, y_o, R_n, d_x, d_y, d_r)``: the measured quantities and their drift
    (the part of their rate that is *not* caused by the camera, ``sdot_d``, ``Rdot_d`` of
    docs/DESIGN.md §3). Over one step ``dt`` with the executed camera twist ``V``:

        (x, y, R_n)_{k+1} = (x, y, R_n)_k + dt (B_k V + d_k) + w_s,   d_{k+1} = d_k + w_d,
        B_k = [L(x_o, y_o, Z_o); L_r(x_o, y_o, Z_o, R)],   Z_o = R / R_n,

    with ``B_k`` evaluated at the current estimate and taken as a known input (the
    camera's motion is known on a robot), ``w_d ~ N(0, q_drift^2 dt I)`` (random-walk
    drift: the sphere may turn) and ``w_s ~ N(0, q_state^2 dt I)`` (the linearised input's
    error). The measurement is ``(x_o, y_o, R_n)`` with covariance ``meas_std^2 I``.
    ``F = [[I, dt I], [0, I]]``, ``H = [I 0]``; the update is the Joseph form. A step
    without a measurement only predicts (the covariance grows).
    """

    def __init__(self, radius: float, meas_std: float, q_drift: float = 0.5, q_state: float = 1e-3,
                 drift_std0: float = 0.5):
        for name, v in (("radius", radius), ("meas_std", meas_std), ("q_drift", q_drift),
                        ("q_state", q_state), ("drift_std0", drift_std0)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ObstacleKalman {name} = {v!r} must be a finite number > 0")
        self.radius = float(radius)
        self.meas_std = float(meas_std)
        self.q_drift = float(q_drift)
        self.q_state = float(q_state)
        self.drift_std0 = float(drift_std0)
        self.reset()

    def reset(self):
        self.x = None
        self.P = None
        self.age = 0   # steps since the last measurement

    @property
    def initialised(self) -> bool:
        return self.x is not None

    def predict(self, twist: np.ndarray, dt: float):
        if self.x is None:
            return
        x, y, r = self.x[:3]
        Z = self.radius / max(r, 1e-6)
        B = np.vstack((point_interaction_matrix(x, y, Z), radius_interaction_row(x, y, Z, self.radius)))
        F = np.eye(6)
        F[:3, 3:] = dt * np.eye(3)
        self.x = F @ self.x
        self.x[:3] += dt * (B @ np.asarray(twist, dtype=float))
        Q = np.diag([self.q_state**2 * dt] * 3 + [self.q_drift**2 * dt] * 3)
        self.P = F @ self.P @ F.T + Q
        self.age += 1

    def update(self, z: np.ndarray, meas_std: float | None = None):
        """Measurement update with ``z = (x_o, y_o, R_n)`` (std ``meas_std``, default the filter's)."""
        z = np.asarray(z, dtype=float).reshape(3)
        std = self.meas_std if meas_std is None else float(meas_std)
        Rm = std**2 * np.eye(3)
        if self.x is None:
            self.x = np.concatenate((z, np.zeros(3)))
            self.P = np.diag([std**2] * 3 + [self.drift_std0**2] * 3)
            self.age = 0
            return
        H = np.hstack((np.eye(3), np.zeros((3, 3))))
        S = H @ self.P @ H.T + Rm
        K = np.linalg.solve(S, H @ self.P).T
        self.x = self.x + K @ (z - H @ self.x)
        IKH = np.eye(6) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ Rm @ K.T
        self.age = 0

    def step(self, z: np.ndarray | None, twist: np.ndarray, dt: float, meas_std: float | None = None):
        """Predict with ``twist`` over ``dt``, then update with ``z`` (``None``: no measurement)."""
        self.predict(twist, dt)
        if z is not None:
            self.update(z, meas_std)

    @property
    def drift(self) -> tuple[np.ndarray, float]:
        """``(sdot_d (2,), Rdot_d)``; zeros before the first measurement."""
        if self.x is None:
            return np.zeros(2), 0.0
        return self.x[3:5].copy(), float(self.x[5])

    @property
    def drift_covariance(self) -> np.ndarray:
        """``(3, 3)`` covariance of ``(d_x, d_y, d_r)`` (the initial one before any measurement)."""
        if self.P is None:
            return np.diag([self.drift_std0**2] * 3)
        return self.P[3:, 3:].copy()
