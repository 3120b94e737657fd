"""Controllers that act through the environment's normalized action space.

Every controller has ``act(obs) -> action`` and stable-baselines3's
``predict(obs, state=None, episode_start=None, deterministic=True) -> (action, state)``
(:mod:`agents.base`), so classical controllers and PPO models are interchangeable in
:func:`stable_baselines3.common.evaluation.evaluate_policy`.

- :class:`IBVSController`: ``V = -lambda L_s^+ e`` (:mod:`agents.ibvs`).
- :class:`MPCController`: the paper's MPC as a condensed proxsuite QP, frozen or
  re-linearised, optionally with occlusion certificates in the horizon (:mod:`agents.mpc`).

Interaction matrices come from :mod:`ibvs_geometry`, shared with the env and the shield.
"""

from agents.base import Controller, ObservationError, saturate_twist, twist_to_action, unpack_observation
from agents.ibvs import AdaptiveGain, IBVSController
from agents.mpc import MPCQP, MPCController, MPCSolution

__all__ = [
    "AdaptiveGain",
    "Controller",
    "IBVSController",
    "MPCController",
    "MPCQP",
    "MPCSolution",
    "ObservationError",
    "saturate_twist",
    "twist_to_action",
    "unpack_observation",
]
