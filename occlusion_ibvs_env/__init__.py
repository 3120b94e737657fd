"""Gymnasium environment for occlusion-free IBVS: ``import occlusion_ibvs_env`` registers
``OcclusionIBVS-v0`` and the scenes of :mod:`scenes` (ids in :data:`SCENE_IDS`).

Modules, one job each: :mod:`config` (typed defaults and validation), :mod:`config_tools`
(the strict YAML loader, the annotation checks and :class:`ConfigError`, shared with the
agents' configs), :mod:`puma` (DH
kinematics and URDF), :mod:`camera` (intrinsics and mount), :mod:`scene` (target and moving
obstacle), :mod:`sim` (the only PyBullet importer), :mod:`windowed` (which blocks of the frame image mode
renders), :mod:`perception` (the image-mode detector), :mod:`render` (image overlays) and
:mod:`env` (the Gymnasium env), :mod:`vector` (its native vector env: ``gym.make_vec(id, num_envs=N,
vectorization_mode="vector_entry_point")``).
"""

from gymnasium.envs.registration import register

from occlusion_ibvs_env.config import EnvConfig, ObstacleConfig
from occlusion_ibvs_env.config_tools import ConfigError
from occlusion_ibvs_env.env import OcclusionIBVSEnv
from occlusion_ibvs_env.scenes import SCENE_ENTRY_POINTS, SCENE_IDS
from occlusion_ibvs_env.vector import VECTOR_ENTRY_POINTS, OcclusionIBVSVectorEnv

for _id in SCENE_IDS:
    register(id=_id, entry_point=SCENE_ENTRY_POINTS[_id], vector_entry_point=VECTOR_ENTRY_POINTS[_id])

__all__ = ["SCENE_IDS", "ConfigError", "EnvConfig", "ObstacleConfig", "OcclusionIBVSEnv", "OcclusionIBVSVectorEnv"]
