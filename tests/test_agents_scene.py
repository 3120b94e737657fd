"""A kinematic camera scene and a tiny Gymnasium env for the agents' tests, plus their own checks.

The scene is independent of the controllers' model: 4 static 3-D points, a camera pose
integrated under the twist with the exact SE(3) exponential (``scipy.linalg.expm`` of the
twist's 4x4 matrix), and pinhole reprojection. Other ``test_agents_*`` files import it.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from ibvs_geometry import interaction_matrix_stack, project_points

TARGET_POINTS = np.array([[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]])
TWIST_SCALE = np.array([0.25, 0.25, 0.25, 0.6, 0.6, 0.6])
DT = 0.05


def camera_pose(position, rotvec) -> np.ndarray:
    """4x4 world pose of a camera at ``position`` with orientation ``Rotation.from_rotvec``,
    composed with a base orientation that looks along world +z (camera z = world z)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = position
    return T


def twist_hat(V: np.ndarray) -> np.ndarray:
    """4x4 matrix of the camera-frame twist ``(v, w)``."""
    v, w = V[:3], V[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    M[:3, 3] = v
    return M


class KinematicScene:
    """Static target points seen by a free-flying camera (the camera moves, points do not)."""

    def __init__(self, T_wc: np.ndarray, T_wc_desired: np.ndarray, points_w: np.ndarray = TARGET_POINTS):
        self.T_wc = np.array(T_wc, dtype=float)
        self.points_w = np.array(points_w, dtype=float)
        self.desired_features, self.desired_depths = self._view(T_wc_desired)
        # An obstacle far off the image (obstacle-free scene): centre at (3, 3), tiny radius.
        # place_obstacle() puts a static sphere in the world instead.
        self.obstacle_center = np.array([3.0, 3.0])
        self.obstacle_depth = 0.3
        self.obstacle_radius = 1e-3
        self.obstacle_w: np.ndarray | None = None
        self.obstacle_R = 0.0

    def place_obstacle(self, center_w, radius: float) -> None:
        """A static sphere (world frame, metres); the obs then carries its image."""
        self.obstacle_w, self.obstacle_R = np.asarray(center_w, float), float(radius)

    def _update_obstacle(self) -> None:
        if self.obstacle_w is None:
            return
        T_cw = np.linalg.inv(self.T_wc)
        C = T_cw[:3, :3] @ self.obstacle_w + T_cw[:3, 3]
        self.obstacle_center = C[:2] / C[2]
        self.obstacle_depth = C[2]
        self.obstacle_radius = self.obstacle_R / C[2]

    def barriers(self) -> np.ndarray:
        """``h_i = ||s_i - s_o||^2 - R_n^2`` on the true state (disc model)."""
        self._update_obstacle()
        d = self.features().reshape(-1, 2) - self.obstacle_center
        return np.einsum("ij,ij->i", d, d) - self.obstacle_radius**2

    def _view(self, T_wc):
        T_cw = np.linalg.inv(T_wc)
        P = self.points_w @ T_cw[:3, :3].T + T_cw[:3, 3]
        return project_points(P).reshape(-1), P[:, 2].copy()

    def points_cam(self) -> np.ndarray:
        T_cw = np.linalg.inv(self.T_wc)
        return self.points_w @ T_cw[:3, :3].T + T_cw[:3, 3]

    def features(self) -> np.ndarray:
        return self._view(self.T_wc)[0]

    def depths(self) -> np.ndarray:
        return self._view(self.T_wc)[1]

    def step(self, V: np.ndarray, dt: float) -> None:
        """``T_wc <- T_wc exp(dt [V])``: the camera-frame twist held for ``dt``."""
        self.T_wc = self.T_wc @ expm(dt * twist_hat(np.asarray(V, float)))

    def error(self) -> float:
        return float(np.max(np.abs(self.features() - self.desired_features)))

    def obs(self) -> dict[str, np.ndarray]:
        self._update_obstacle()
        return {
            "features": self.features().astype(np.float32),
            "desired_features": self.desired_features.astype(np.float32),
            "feature_depths": self.depths().astype(np.float32),
            "obstacle_center": self.obstacle_center.astype(np.float32),
            "obstacle_depth": np.array([self.obstacle_depth], np.float32),
            "obstacle_radius": np.array([self.obstacle_radius], np.float32),
        }


def default_scene(variant: int = 0) -> KinematicScene:
    """Desired camera 0.5 m in front of the target; the start is offset and rotated."""
    desired = camera_pose([0.0, 0.0, -0.5], [0.0, 0.0, 0.0])
    starts = [
        camera_pose([0.08, -0.05, -0.7], [0.15, -0.1, 0.5]),
        camera_pose([-0.1, 0.06, -0.6], [-0.1, 0.2, -0.4]),
    ]
    return KinematicScene(starts[variant], desired)


#: Three and five coplanar points (a triangle; the square plus its centre) for the n-feature tests.
POINTS_3 = np.array([[-0.1, -0.1, 0.0], [0.12, -0.05, 0.0], [0.0, 0.1, 0.0]])
POINTS_5 = np.array([[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0], [0.0, 0.0, 0.0]])


def scene_with_points(points, variant: int = 0) -> KinematicScene:
    """:func:`default_scene`'s start and goal poses, looking at ``points`` instead of the square."""
    ref = default_scene(variant)
    return KinematicScene(ref.T_wc, camera_pose([0.0, 0.0, -0.5], [0.0, 0.0, 0.0]), points)


#: A 3 x 3 grid on the 0.2 m square: the 9 features of the multi-obstacle tests.
POINTS_9 = np.array([[x, y, 0.0] for y in (-0.1, 0.0, 0.1) for x in (-0.1, 0.0, 0.1)])


class MultiObstacleScene(KinematicScene):
    """:class:`KinematicScene` with ``M`` static spheres (world frame) in the observation.

    The observation's obstacle part has the env's multi-obstacle layout
    (``obstacle_center`` ``(2M,)``, ``obstacle_depth`` ``(M,)``, ``obstacle_radius`` ``(M,)``);
    a sphere whose centre is behind the camera (``Z_o <= 1 mm``) reads centre ``(10, 10)``,
    depth 0, radius 0, as the env writes an absent slot.
    """

    def __init__(self, T_wc, T_wc_desired, points_w, centers_w, radii):
        super().__init__(T_wc, T_wc_desired, points_w)
        self.centers_w = np.atleast_2d(np.asarray(centers_w, float))
        self.radii = np.asarray(radii, float).reshape(-1)

    def centers_cam(self) -> np.ndarray:
        T_cw = np.linalg.inv(self.T_wc)
        return self.centers_w @ T_cw[:3, :3].T + T_cw[:3, 3]

    def pair_barriers(self) -> np.ndarray:
        """``(M, n)`` disc barriers ``||s_i - s_o||^2 - (R/Z_o)^2`` on the true state (``inf`` behind)."""
        C = self.centers_cam()
        s = self.features().reshape(-1, 2)
        out = np.full((len(C), len(s)), np.inf)
        for o, (c, r) in enumerate(zip(C, self.radii, strict=True)):
            if c[2] > 1e-3:
                d = s - c[:2] / c[2]
                out[o] = np.einsum("ij,ij->i", d, d) - (r / c[2]) ** 2
        return out

    def occluded_pairs(self) -> np.ndarray:
        """``(n, M)`` bools: the 3-D segment camera -> feature meets sphere ``o``."""
        from ibvs_geometry import segment_sphere_occluded

        P = self.points_cam()
        return np.stack([segment_sphere_occluded(P, c, r) for c, r in zip(self.centers_cam(), self.radii,
                                                                              strict=True)], axis=1)

    def obs(self) -> dict[str, np.ndarray]:
        out = super().obs()
        C = self.centers_cam()
        front = C[:, 2] > 1e-3
        z = np.where(front, C[:, 2], 1.0)
        out["obstacle_center"] = np.where(front[:, None], C[:, :2] / z[:, None], 10.0).reshape(-1).astype(np.float32)
        out["obstacle_depth"] = np.where(front, C[:, 2], 0.0).astype(np.float32)
        out["obstacle_radius"] = np.where(front, self.radii / z, 0.0).astype(np.float32)
        return out


def run_closed_loop(controller, scene: KinematicScene, steps: int, tol: float = 1e-3) -> int | None:
    """Step the scene under ``controller.act``; return the first step with error < ``tol``."""
    controller.reset()
    for k in range(steps):
        if scene.error() < tol:
            return k
        a = controller.act(scene.obs())
        scene.step(a.astype(float) * TWIST_SCALE, DT)
    return steps if scene.error() < tol else None


class FakeIBVSEnv(gym.Env):
    """The agents' view of ``OcclusionIBVS-v0``: same spaces and ``safety_context``, kinematic physics."""

    metadata = {"render_modes": []}

    def __init__(self, max_steps: int = 40, tol: float = 2e-3):
        self.max_steps = max_steps
        self.tol = tol

        def box(n, lo, hi):
            return spaces.Box(lo, hi, (n,), np.float32)

        # the bounds of OcclusionIBVS-v0 (finite: the checker warns on infinite Box bounds)
        self.observation_space = spaces.Dict(
            {
                "features": box(8, -2.0, 2.0),
                "desired_features": box(8, -2.0, 2.0),
                "feature_depths": box(4, 0.0, 10.0),
                "obstacle_center": box(2, -10.0, 10.0),
                "obstacle_depth": box(1, -10.0, 10.0),
                "obstacle_radius": box(1, 0.0, 10.0),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (6,), np.float32)
        self.scene = default_scene()

    def safety_context(self) -> dict:
        return {"twist_scale": TWIST_SCALE.copy(), "dt": DT}

    def action_to_twist(self, a):
        return np.asarray(a, float) * TWIST_SCALE

    def twist_to_action(self, V):
        return (np.asarray(V, float) / TWIST_SCALE).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.scene = default_scene(int(self.np_random.integers(2)))
        self.t = 0
        return self.scene.obs(), {}

    def step(self, action):
        self.scene.step(self.action_to_twist(np.clip(action, -1, 1)), DT)
        self.t += 1
        err = self.scene.error()
        success = err < self.tol
        return self.scene.obs(), -err, success, self.t >= self.max_steps, {"is_success": success}


# ---------------------------------------------------------------------------- checks of the helper
def test_scene_feature_rates_match_interaction_matrix():
    """Central differences of the reprojected features equal ``L V`` (the scene is exact kinematics)."""
    rng = np.random.default_rng(0)
    scene = default_scene()
    L = interaction_matrix_stack(scene.features().reshape(4, 2), scene.depths())
    V = rng.normal(size=6) * TWIST_SCALE
    h = 1e-6
    T0 = scene.T_wc.copy()
    scene.step(V, h)
    s_plus = scene.features()
    scene.T_wc = T0 @ expm(-h * twist_hat(V))
    s_minus = scene.features()
    np.testing.assert_allclose((s_plus - s_minus) / (2 * h), L @ V, rtol=1e-6, atol=1e-8)


def test_scene_start_is_far_from_goal_and_in_view():
    scene = default_scene()
    assert scene.error() > 0.05
    assert np.all(scene.depths() > 0.3)
    assert np.all(np.abs(scene.features()) < 0.6)


def test_fake_env_passes_gymnasium_checker():
    """Without a single warning (they would be errors here): its Box bounds are finite."""
    import warnings

    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(FakeIBVSEnv(), skip_render_check=True)


if __name__ == "__main__":  # pragma: no cover
    pytest.main([__file__])
