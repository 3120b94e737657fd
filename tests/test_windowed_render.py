"""Windowed rendering of the detection image (issue 14, speed): the same dark and red pixels as
the full frame, the arm's culling never hides a visible part, the geometry of the windows, and
the faster obstacle mask equal to the HSV test on every colour."""

from __future__ import annotations

import math

import cv2
import gymnasium as gym
import numpy as np
import pybullet
import pytest

import occlusion_ibvs_env  # noqa: F401
from occlusion_ibvs_env.perception import (
    RED_GB_MAX,
    RED_MIN,
    _red_hsv_mask,
    detect_blobs,
    marker_mask,
    measure_sphere,
    obstacle_mask,
)
from occlusion_ibvs_env.puma import JOINT_LIMITS, ArmCapsules, dh_frames
from occlusion_ibvs_env.windowed import (
    CAMERA_FAR,
    CAMERA_NEAR,
    RADIUS_FACTOR,
    WINDOW_MARGIN_PX,
    capsules_in_frustum,
    clip_box,
    frame_intrinsics,
    merge_windows,
    sphere_box,
)


def _env(scale: float = 1.0):
    return gym.make("OcclusionIBVS-v0", features_from="image", image_scale=scale, obstacle_motion="static",
                    obstacle_speed=0.0, obstacle_start_jitter=0.0, obstacle_speed_jitter=0.0)


def _place_sphere(u, rng):
    """World position of the sphere: across a random marker's line of sight (70 %: it covers or
    grazes the marker) or anywhere in front of the camera, up to 1.3 times the image (cut by the
    border or out of view)."""
    T = u.camera_pose
    R = u.obstacles[0].radius
    if rng.uniform() < 0.7:
        P = u.camera.to_camera(T, u.target_world)[rng.integers(u.n_features)]
        Q = P * rng.uniform(0.3, 0.8)
        d = rng.normal(size=3)
        d -= (d @ P) / (P @ P) * P
        Q = Q + d / np.linalg.norm(d) * rng.uniform(0, 2.5) * R
    else:
        Z = rng.uniform(0.12, 0.45)
        x0, x1, y0, y1 = u.config.image_bounds
        Q = np.array([rng.uniform(1.3 * x0, 1.3 * x1) * Z, rng.uniform(1.3 * y0, 1.3 * y1) * Z, Z])
    return T[:3, :3] @ Q + T[:3, 3]


def _states(env, n: int, seed: int):
    """``n`` seeded states (reset seeds, a few steps of random motion, the sphere placed)."""
    u = env.unwrapped
    rng = np.random.default_rng(seed)
    for k in range(n):
        env.reset(seed=seed + k)
        for _ in range(int(rng.integers(0, 4))):
            env.step(rng.uniform(-1, 1, 6).astype(np.float32))
        u.obstacles[0].position = _place_sphere(u, rng)
        u._sim_dirty = True
        yield u


# ---------------------------------------------------------------------------------- windows
def test_a_window_renders_the_same_pixels_as_that_block_of_the_full_frame():
    """Random blocks (seeded), some over the sphere, against the same block of the full frame.

    Up to 3 pixels in all may differ: the off-centre projection is rounded to float32 in
    TinyRenderer, which moves a sample by about 1e-5 px and flips a pixel only when its
    sample lies that close to a triangle's edge (1 of 615 000 pixels here; a window off by one
    row or column differs in thousands)."""
    env = _env()
    u = next(_states(env, 1, seed=3))
    u._sync_sim()
    w, h = u._image_wh
    fov = u.camera.fov_y_deg
    full = u._sim.render(u._T_wc, w, h, fov)
    rng = np.random.default_rng(0)
    differing, total = 0, 0
    for _ in range(30):
        ww, hh = int(rng.integers(4, 320)), int(rng.integers(4, 240))
        col, row = int(rng.integers(0, w - ww + 1)), int(rng.integers(0, h - hh + 1))
        block = u._sim.render(u._T_wc, w, h, fov, window=(col, row, ww, hh))
        assert block.shape == (hh, ww, 3)
        differing += int((block != full[row:row + hh, col:col + ww]).any(axis=2).sum())
        total += ww * hh
    assert total > 500_000 and differing <= 3
    with pytest.raises(ValueError, match="window"):
        u._sim.render(u._T_wc, w, h, fov, window=(w - 10, 0, 20, 10))


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_the_detection_image_has_the_full_frames_dark_and_red_pixels_and_detections(scale):
    """Over seeded states with the sphere on and off the markers' lines of sight (and cut by the
    border or out of view): the dark and the red mask of :meth:`detection_image` are those of the
    full frame up to a pixel in a few frames (the float32 rounding above), the windows are used
    (not the full-frame fallback) and every detection is the same to 0.05 px."""
    env = _env(scale)
    u = env.unwrapped
    frames = windowed = mask_pixels = frames_differing = 0
    worst_centroid = worst_sphere = 0.0
    f, c = u._image_focal, np.array(u._image_principal)
    for u in _states(env, 40, seed=11):
        u._sync_sim()
        full, det = u.camera_image(), u.detection_image()
        windowed += u._window_plan() is not None
        frames += 1
        d = int((marker_mask(full) != marker_mask(det)).sum() + (obstacle_mask(full) != obstacle_mask(det)).sum())
        mask_pixels += d
        frames_differing += d > 0
        ob_full, ob_det = obstacle_mask(full), obstacle_mask(det)
        bf, bd = detect_blobs(full, ob_full), detect_blobs(det, ob_det)
        assert len(bf.areas) == len(bd.areas) >= 3
        worst_centroid = max(worst_centroid, float(np.abs(bf.centroids - bd.centroids).max()))
        assert np.abs(bf.areas - bd.areas).max() <= 1
        assert np.array_equal(bf.at_border, bd.at_border) and np.array_equal(bf.near_obstacle, bd.near_obstacle)
        sf = measure_sphere(ob_full, f, c, u.obstacles[0].radius)
        sd = measure_sphere(ob_det, f, c, u.obstacles[0].radius)
        assert (sf is None) == (sd is None)
        if sf is not None:
            worst_sphere = max(worst_sphere, float(np.abs(sf[0] - sd[0]).max() * f), abs(sf[1] - sd[1]) * 100.0)
    assert windowed >= 0.9 * frames
    assert frames_differing <= 3 and mask_pixels <= 6
    assert worst_centroid <= 0.05 and worst_sphere <= 0.05


def test_the_step_measures_the_detection_image(monkeypatch):
    """Each image-mode step renders :meth:`detection_image` once (not the full frame)."""
    env = _env()
    u = env.unwrapped
    env.reset(seed=0)
    calls = []
    detection_image = u.detection_image
    monkeypatch.setattr(u, "detection_image", lambda: calls.append(1) or detection_image())
    monkeypatch.setattr(u, "camera_image", lambda: pytest.fail("the step rendered the full frame"))
    env.step(np.zeros(6, np.float32))
    assert calls == [1]


# ---------------------------------------------------------------------------------- the arm
def test_the_arm_is_culled_only_when_no_pixel_of_it_is_in_view():
    """Random joint configurations (seeded, over the joint limits): whenever
    :func:`capsules_in_frustum` culls every capsule of the robot, the full frame's segmentation
    mask has no robot pixel; some configurations do see the arm (the test is not vacuous) and
    then the detection image is the full frame."""
    env = _env()
    u = env.unwrapped
    env.reset(seed=0)
    u._sync_sim()
    sim = u._sim
    w, h = 160, 120
    fov = u.camera.fov_y_deg
    f, _, _ = frame_intrinsics(w, h, fov)
    rng = np.random.default_rng(0)
    lo, hi = np.array(JOINT_LIMITS).T
    seen = culled = 0
    for _ in range(400):
        q = rng.uniform(lo, hi)
        u._q = q
        u._set_kinematics(q)
        u._sim_dirty = True
        u._sync_sim()
        T = u._T_wc
        a, b, r = sim.visual_capsules("robot")
        R, t = T[:3, :3], T[:3, 3]
        maybe = capsules_in_frustum((a - t) @ R, (b - t) @ R, r, f, w, h, CAMERA_NEAR, CAMERA_FAR).any()
        eye = t
        view = sim.client.computeViewMatrix(eye.tolist(), (eye + T[:3, 2]).tolist(), (-T[:3, 1]).tolist())
        proj = sim.client.computeProjectionMatrixFOV(fov, w / h, CAMERA_NEAR, CAMERA_FAR)
        seg = np.asarray(sim.client.getCameraImage(w, h, view, proj, renderer=pybullet.ER_TINY_RENDERER)[4])
        robot_pixels = int((seg.reshape(-1) == sim.bodies["robot"]).sum())
        seen += robot_pixels > 0
        if not maybe:
            culled += 1
            assert robot_pixels == 0
        if robot_pixels > 0:
            assert u._window_plan() is None
    print(f"arm in view {seen}, culled {culled} of 400")
    assert seen >= 8 and culled >= 100


def test_the_robots_visual_capsules_are_the_arm_model():
    """:meth:`BulletSim.visual_capsules` of the robot holds every capsule of :class:`ArmCapsules`
    (the capsules the env's collision model uses) and the base pedestal's."""
    env = _env()
    u = env.unwrapped
    env.reset(seed=1)
    u._sync_sim()
    a, b, r = u._sim.visual_capsules("robot")
    caps = ArmCapsules(u.config.camera_offset)
    ma, mb = caps.endpoints(dh_frames(u._q))
    for k in range(caps.n):
        d = np.minimum(np.linalg.norm(a - ma[k], axis=1) + np.linalg.norm(b - mb[k], axis=1),
                       np.linalg.norm(a - mb[k], axis=1) + np.linalg.norm(b - ma[k], axis=1))
        j = int(np.argmin(d))
        assert d[j] < 1e-6 and r[j] == pytest.approx(caps.radius[k]), caps.names[k]
    pedestal = (np.linalg.norm(a, axis=1) < 1e-9) & (np.linalg.norm(b - [0, 0, 0.5], axis=1) < 1e-9)
    assert pedestal.sum() == 1 and r[pedestal][0] == pytest.approx(0.08)


def test_hidden_bodies_skip_the_render_and_come_back_with_their_colours():
    env = _env()
    u = next(_states(env, 1, seed=5))
    u._sync_sim()
    sim = u._sim
    w, h = u._image_wh
    before = sim.render(u._T_wc, w, h, u.camera.fov_y_deg)
    assert obstacle_mask(before).any()
    sim.set_visible("obstacle", False)
    sim.set_visible("robot", False)
    assert not obstacle_mask(sim.render(u._T_wc, w, h, u.camera.fov_y_deg)).any()
    sim.set_visible("obstacle", True)
    sim.set_visible("robot", True)
    assert np.array_equal(sim.render(u._T_wc, w, h, u.camera.fov_y_deg), before)


# ---------------------------------------------------------------------------------- geometry
def test_sphere_box_holds_every_point_of_the_spheres_image_and_is_tight():
    """Seeded spheres in front of the camera: every sampled surface point's pixel lies inside the
    box, and the samples reach to within a pixel and a half of the box (less its margin) on every
    side (the box is exact; 100 000 samples come that close to its extremes)."""
    rng = np.random.default_rng(2)
    f, px, py = 800.0, 320.0, 240.0
    m = WINDOW_MARGIN_PX
    n_boxes = 0
    for _ in range(150):
        C = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(0.1, 1.0)])
        R = rng.uniform(0.005, 0.09)
        box = sphere_box(C, R / RADIUS_FACTOR, f, px, py, CAMERA_NEAR, CAMERA_FAR)
        if C[2] - R <= CAMERA_NEAR:
            assert box == "full"
            continue
        n_boxes += 1
        d = rng.normal(size=(100_000, 3))
        P = C + R * d / np.linalg.norm(d, axis=1, keepdims=True)
        col, row = f * P[:, 0] / P[:, 2] + px, f * P[:, 1] / P[:, 2] + py - 1.0   # (u, v) = (col, row + 1)
        c0, r0, c1, r1 = box
        inner = np.array([c0 + m, r0 + m, c1 - 1 - m, r1 - 1 - m], dtype=float)
        ext = np.array([col.min(), row.min(), col.max(), row.max()])
        assert np.all(ext[:2] >= inner[:2]) and np.all(ext[2:] <= inner[2:])
        tol = 1.5 + 1e-3 * (inner[2:] - inner[:2])
        assert np.all(ext[:2] - inner[:2] < tol) and np.all(inner[2:] - ext[2:] < tol)
    assert n_boxes > 100
    assert sphere_box(np.array([0.0, 0.0, 6.0]), 0.05, f, px, py, CAMERA_NEAR, CAMERA_FAR) is None
    assert sphere_box(np.array([0.0, 0.0, -0.5]), 0.05, f, px, py, CAMERA_NEAR, CAMERA_FAR) is None
    assert clip_box((-5, -5, 3, 2), 640, 480) == (0, 0, 3, 2) and clip_box((700, 0, 710, 5), 640, 480) is None


def test_capsules_in_frustum_never_culls_a_capsule_with_a_point_in_view():
    """Seeded capsules around the frustum: a capsule any of whose sampled points lies in the view
    is never culled; many are culled (the test is not vacuous)."""
    rng = np.random.default_rng(4)
    f, w, h = 800.0, 640, 480
    n_culled = 0
    for _ in range(400):
        a = rng.uniform([-0.6, -0.6, -0.3], [0.6, 0.6, 1.0])
        b = a + rng.normal(size=3) * 0.3
        r = rng.uniform(0.01, 0.1)
        culled = not capsules_in_frustum(a[None], b[None], np.array([r]), f, w, h, CAMERA_NEAR, CAMERA_FAR)[0]
        n_culled += culled
        t = rng.uniform(0, 1, (3000, 1))
        d = rng.normal(size=(3000, 3))
        P = a + t * (b - a) + d / np.linalg.norm(d, axis=1, keepdims=True) * r * rng.uniform(0, 1, (3000, 1)) ** (1 / 3)
        z = P[:, 2]
        ok = z > CAMERA_NEAR
        u = np.where(ok, f * P[:, 0] / np.where(ok, z, 1.0) + w / 2, -1.0)
        v = np.where(ok, f * P[:, 1] / np.where(ok, z, 1.0) + h / 2, -1.0)
        in_view = ok & (z < CAMERA_FAR) & (u >= 0) & (u <= w) & (v >= 0) & (v <= h)
        if in_view.any():
            assert not culled
    assert n_culled >= 100


def test_merge_windows_covers_every_box_and_shows_every_obstacle_it_meets():
    rng = np.random.default_rng(6)
    for _ in range(50):
        boxes = []
        for _ in range(int(rng.integers(1, 7))):
            c0, r0 = int(rng.integers(0, 600)), int(rng.integers(0, 440))
            boxes.append((c0, r0, c0 + int(rng.integers(5, 200)), r0 + int(rng.integers(5, 200))))
        obstacles = [boxes[-1], None]
        out = merge_windows(boxes, obstacles)
        assert len(out) <= len(boxes)
        for bx in boxes:
            assert any(w[0] <= bx[0] and w[1] <= bx[1] and bx[2] <= w[2] and bx[3] <= w[3] for w, _ in out)
        for (c0, r0, c1, r1), shown in out:
            ob = obstacles[0]
            meets = ob[0] < c1 and c0 < ob[2] and ob[1] < r1 and r0 < ob[3]
            assert shown == ((0,) if meets else ())
    # two small boxes far apart stay two renders; two overlapping ones become one
    assert len(merge_windows([(0, 0, 20, 20), (600, 400, 620, 420)], [])) == 2
    assert len(merge_windows([(0, 0, 20, 20), (10, 10, 30, 30)], [])) == 1


# ---------------------------------------------------------------------------------- masks
def test_obstacle_mask_is_the_hsv_test_on_every_colour():
    """All 2^24 RGB colours: every colour the HSV test accepts is a candidate (R >= RED_MIN,
    G, B <= RED_GB_MAX, so the bounding box of the candidates holds the whole mask), the bound is
    tight, and :func:`obstacle_mask` equals the HSV test on the whole image."""
    v = np.arange(256, dtype=np.uint8)
    R, G, B = np.meshgrid(v, v, v, indexing="ij")
    img = np.stack((R, G, B), axis=-1).reshape(4096, 4096, 3)
    red = _red_hsv_mask(img) > 0
    px = img[red]
    assert px[:, 0].min() >= RED_MIN and px[:, 1:].max() == RED_GB_MAX
    assert np.array_equal(obstacle_mask(img) > 0, red)
    # on a mostly light image with a red patch the box is the patch's
    sample = np.full((60, 80, 3), 200, np.uint8)
    sample[10:20, 30:45] = (200, 30, 20)
    assert np.array_equal(obstacle_mask(sample), _red_hsv_mask(sample))
    assert obstacle_mask(np.full((8, 8, 3), 255, np.uint8)).sum() == 0
    assert math.isclose(float(cv2.countNonZero(obstacle_mask(sample))), 150.0)
