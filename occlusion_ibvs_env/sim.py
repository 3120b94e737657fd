"""The only module that talks to PyBullet.

Each :class:`BulletSim` owns its own physics client (``pybullet_utils.bullet_client``), so
several environments live in one process, and keeps a name-to-body-id map. The
environment is kinematic: joint angles are *set* (``resetJointState``), never simulated,
so PyBullet serves as the scene for rendering and as an independent check of the
kinematics (the tests compare its link frames with the DH model).
"""

from __future__ import annotations

import os
import tempfile

import cv2
import numpy as np
import pybullet
from pybullet_utils import bullet_client

from occlusion_ibvs_env.windowed import CAMERA_FAR, CAMERA_NEAR


class BulletSim:
    """A PyBullet world holding the PUMA, the target board and the obstacle spheres.

    Args:
        urdf_text: robot URDF (see :func:`occlusion_ibvs_env.puma.puma_urdf`).
        gui: open the PyBullet GUI (``render_mode="human"``); needs a display.
    """

    def __init__(self, urdf_text: str, gui: bool = False):
        mode = pybullet.GUI if gui else pybullet.DIRECT
        self.gui = gui
        try:
            self.client = bullet_client.BulletClient(connection_mode=mode)
        except Exception as e:  # pragma: no cover - depends on a display
            raise RuntimeError(f"could not start PyBullet in {'GUI' if gui else 'DIRECT'} mode: {e}") from e
        self.bodies: dict[str, int] = {}
        self._colours: dict[str, list] = {}   # per body: (link, shape index, rgba) of each visual shape
        self._hidden: set[str] = set()
        self._shapes: dict[str, tuple] = {}   # per body: its visual shapes' links and local geometry
        fd, path = tempfile.mkstemp(suffix=".urdf", prefix="puma560_")
        with os.fdopen(fd, "w") as fh:
            fh.write(urdf_text)
        try:
            self.bodies["robot"] = self.client.loadURDF(path, basePosition=[0, 0, 0], useFixedBase=True)
        finally:
            os.unlink(path)
        robot = self.bodies["robot"]
        self.link_index = {}
        for j in range(self.client.getNumJoints(robot)):
            info = self.client.getJointInfo(robot, j)
            self.link_index[info[12].decode()] = j
        self.arm_joints = [self.link_index[f"link{i}"] for i in range(1, 7)]

    # ------------------------------------------------------------------ bodies
    def add_sphere(self, name: str, radius: float, rgba=(0.85, 0.15, 0.1, 1.0), segments: int | None = None) -> int:
        """A sphere; ``segments`` (e.g. 96) builds it as a fine mesh whose silhouette is within
        ``1 - cos(pi / segments)`` of the true radius (PyBullet's own sphere is coarser)."""
        if segments is None:
            vis = self.client.createVisualShape(pybullet.GEOM_SPHERE, radius=radius, rgbaColor=list(rgba))
        else:
            vertices, indices, normals = sphere_mesh(radius, segments)
            vis = self.client.createVisualShape(pybullet.GEOM_MESH, vertices=vertices, indices=indices,
                                                normals=normals, rgbaColor=list(rgba))
        self.bodies[name] = self.client.createMultiBody(baseMass=0.0, baseVisualShapeIndex=vis)
        return self.bodies[name]

    def add_board(self, name: str, pose: np.ndarray, half_extents, rgba=(0.95, 0.95, 0.95, 1.0)) -> int:
        """A thin box whose local ``z`` is the board normal, at world ``pose`` (4x4)."""
        vis = self.client.createVisualShape(pybullet.GEOM_BOX, halfExtents=list(half_extents), rgbaColor=list(rgba))
        body = self.client.createMultiBody(baseMass=0.0, baseVisualShapeIndex=vis)
        self.bodies[name] = body
        self.set_pose(name, pose)
        return body

    def remove(self, name: str) -> None:
        """Remove the body ``name`` if there is one (a sphere's radius is fixed, so a new one replaces it)."""
        body = self.bodies.pop(name, None)
        self._colours.pop(name, None)
        self._shapes.pop(name, None)
        self._hidden.discard(name)
        if body is not None:
            self.client.removeBody(body)

    def set_pose(self, name: str, pose: np.ndarray):
        quat = _quat_from_matrix(pose[:3, :3])
        self.client.resetBasePositionAndOrientation(self.bodies[name], pose[:3, 3].tolist(), quat)

    def set_position(self, name: str, position: np.ndarray):
        self.client.resetBasePositionAndOrientation(self.bodies[name], list(position), [0, 0, 0, 1])

    # ------------------------------------------------------------------ robot
    def set_joint_angles(self, q: np.ndarray):
        robot = self.bodies["robot"]
        for j, qj in zip(self.arm_joints, q, strict=True):
            self.client.resetJointState(robot, j, float(qj))

    def link_pose(self, link_name: str) -> np.ndarray:
        """World pose (4x4) of a URDF link frame, as PyBullet computes it."""
        state = self.client.getLinkState(self.bodies["robot"], self.link_index[link_name],
                                         computeForwardKinematics=True)
        T = np.eye(4)
        T[:3, :3] = np.array(self.client.getMatrixFromQuaternion(state[5])).reshape(3, 3)
        T[:3, 3] = state[4]
        return T

    # ------------------------------------------------------------------ images
    def render(self, eye_pose: np.ndarray, width: int, height: int, fov_y_deg: float,
               near: float = CAMERA_NEAR, far: float = CAMERA_FAR,
               window: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """RGB image ``(height, width, 3)`` uint8 seen from a camera at ``eye_pose``.

        ``eye_pose`` follows the vision convention (``z`` forward, ``y`` down); TinyRenderer
        is used, so this works headless. ``window = (col, row, w, h)`` renders only that
        block of the ``width x height`` frame and returns it, ``(h, w, 3)``: the pixels of
        ``render(...)[row:row + h, col:col + w]`` (an off-centre frustum over the block,
        :func:`window_projection`; the float32 rounding of that projection can flip a pixel
        whose sample lies within about 1e-5 px of a triangle's edge, see
        ``tests/test_windowed_render.py``). TinyRenderer's cost is mostly per pixel of the
        frame, background included, so a block costs about its share of the frame.
        """
        eye = eye_pose[:3, 3]
        target = eye + eye_pose[:3, 2]
        up = -eye_pose[:3, 1]
        view = self.client.computeViewMatrix(eye.tolist(), target.tolist(), up.tolist())
        proj = self.client.computeProjectionMatrixFOV(fov_y_deg, width / height, near, far)
        if window is not None:
            proj = window_projection(proj, width, height, window)
            width, height = int(window[2]), int(window[3])
        _, _, rgba, _, _ = self.client.getCameraImage(width, height, view, proj, renderer=pybullet.ER_TINY_RENDERER,
                                                      flags=pybullet.ER_NO_SEGMENTATION_MASK)
        return cv2.cvtColor(np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4), cv2.COLOR_RGBA2RGB)

    def set_visible(self, name: str, visible: bool) -> None:
        """Show or hide body ``name`` in the renders.

        A hidden body's shapes get alpha 0, which TinyRenderer skips before any vertex work
        (a shown body costs its triangles in every render, in view or not: the 96-segment
        sphere about 2.7 ms); showing it again restores the colours it had.
        """
        if visible == (name not in self._hidden):
            return
        body = self.bodies[name]
        if name not in self._colours:
            counts: dict[int, int] = {}
            shapes = []
            for data in self.client.getVisualShapeData(body):
                link = data[1]
                shapes.append((link, counts.get(link, 0), tuple(data[7])))
                counts[link] = counts.get(link, 0) + 1
            self._colours[name] = shapes
        for link, index, rgba in self._colours[name]:
            self.client.changeVisualShape(body, link, shapeIndex=index,
                                          rgbaColor=list(rgba) if visible else [*rgba[:3], 0.0])
        if visible:
            self._hidden.discard(name)
        else:
            self._hidden.add(name)

    def position(self, name: str) -> np.ndarray:
        """World position ``(3,)`` of body ``name``'s base (where it is rendered)."""
        return np.array(self.client.getBasePositionAndOrientation(self.bodies[name])[0], dtype=float)

    def visual_capsules(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-frame capsules ``(a (k, 3), b (k, 3), r (k,))``, one containing each visual shape of ``name``.

        Capsules and cylinders lie along their local ``z`` with PyBullet's ``(length, radius)``
        (a cylinder is inside the capsule of its axis and radius), a sphere is a point with its
        radius, a box a point with the norm of its dimensions; a mesh or any other shape gets an
        infinite radius (extent unknown: never culled). The visual frames are composed with
        the link's inertial frame, where PyBullet keeps them (``puma_urdf`` puts every inertial
        origin at its link's origin; ``tests/test_windowed_render.py`` compares the robot's
        capsules with :class:`occlusion_ibvs_env.puma.ArmCapsules`).
        """
        body = self.bodies[name]
        if name not in self._shapes:   # the shapes are fixed: read them once
            links, centres, axes, half, radius = [], [], [], [], []
            for data in self.client.getVisualShapeData(body):
                geom, dims = data[2], data[3]
                R = np.array(self.client.getMatrixFromQuaternion(data[6])).reshape(3, 3)
                links.append(data[1])
                centres.append(data[5])
                axes.append(R[:, 2])
                if geom in (pybullet.GEOM_CAPSULE, pybullet.GEOM_CYLINDER):
                    half.append(0.5 * dims[0])
                    radius.append(dims[1])
                else:
                    half.append(0.0)
                    # a box: the norm of its dimensions bounds it whether they are full or half extents
                    radius.append(dims[0] if geom == pybullet.GEOM_SPHERE else
                                  float(np.linalg.norm(dims)) if geom == pybullet.GEOM_BOX else np.inf)
            self._shapes[name] = (links, np.array(centres, dtype=float).reshape(-1, 3),
                                  np.array(axes, dtype=float).reshape(-1, 3), np.array(half), np.array(radius))
        links, centres, axes, half, radius = self._shapes[name]
        moving = sorted({link for link in links if link >= 0})
        frames = {-1: self.client.getBasePositionAndOrientation(body)}
        states = self.client.getLinkStates(body, moving, computeForwardKinematics=True) if moving else ()
        for link, state in zip(moving, states, strict=True):
            frames[link] = (state[0], state[1])
        pos = np.array([frames[link][0] for link in links], dtype=float).reshape(-1, 3)
        rot = np.array([_matrix_from_quat(frames[link][1]) for link in links]).reshape(-1, 3, 3)
        c = pos + (rot @ centres[:, :, None])[:, :, 0]
        d = (rot @ axes[:, :, None])[:, :, 0] * half[:, None]
        return c - d, c + d, radius.copy()

    def close(self):
        try:
            self.client.disconnect()
        except Exception:  # already disconnected
            pass


def window_projection(proj, width: int, height: int, window) -> list[float]:
    """The projection matrix (16 floats, OpenGL's column-major) that renders only ``window``.

    ``window = (col, row, w, h)`` is a block of the ``width x height`` frame of ``proj``
    (rows counted from the top). TinyRenderer maps normalized device coordinates to window
    coordinates ``x_w = w / 2 (x_ndc + 1)`` and samples them at integers; the block's
    ``x_ndc' = (width / w) x_ndc + (width - w - 2 col) / w`` (and the same in ``y``, with the
    block's bottom edge ``height - row - h``, as ``y`` is up there) puts every sample of the
    block where the frame has it. Only the first two rows of the matrix change (depth and
    the near-plane clipping are untouched).
    """
    col, row, w, h = (int(v) for v in window)
    if not (0 <= col and 0 <= row and w > 0 and h > 0 and col + w <= width and row + h <= height):
        raise ValueError(f"window {tuple(window)} is not inside the {width}x{height} frame")
    M = np.array(proj, dtype=float).reshape(4, 4).T
    bottom = height - row - h
    S = np.eye(4)
    S[0, 0], S[0, 3] = width / w, (width - w - 2 * col) / w
    S[1, 1], S[1, 3] = height / h, (height - h - 2 * bottom) / h
    return (S @ M).T.reshape(-1).tolist()


def sphere_mesh(radius: float, segments: int) -> tuple[list, list, list]:
    """Vertices, triangle indices and normals of a UV sphere: ``segments`` around, ``segments // 2`` pole to pole.

    The vertices lie on the sphere, so the mesh is inscribed; it is scaled by
    ``1 / cos(pi / segments)`` so that its silhouette's mean radius is within
    ``(1 - cos(pi / segments)) / 2`` of ``radius`` (1.3e-4 relative at 96 segments).
    """
    rows = max(segments // 2, 2)
    scale = radius / np.cos(np.pi / segments) ** 0.5 / np.cos(np.pi / (2 * rows)) ** 0.5
    theta = np.linspace(0.0, np.pi, rows + 1)
    phi = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    normals = np.stack((np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)), axis=-1).reshape(-1, 3)
    idx = []
    for i in range(rows):
        for j in range(segments):
            a, b = i * segments + j, i * segments + (j + 1) % segments
            c, d = a + segments, b + segments
            idx += [a, c, b, b, c, d]
    return (normals * scale).tolist(), idx, normals.tolist()


def _matrix_from_quat(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``[x, y, z, w]``."""
    x, y, z, w = (float(v) for v in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _quat_from_matrix(R: np.ndarray) -> list[float]:
    """Unit quaternion ``[x, y, z, w]`` of a rotation matrix (Shepperd's method)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    return [float(v) for v in q]
