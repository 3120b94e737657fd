"""Trained stable-baselines3 policies behind the controller interface.

:func:`load_policy` reads a PPO ``.zip`` and, when present beside it, the ``VecNormalize``
statistics (``<stem>_vecnormalize.pkl``, or ``vecnormalize.pkl`` in the same folder) and a
``<stem>_policy.yaml`` describing how the action is formed (``residual: true`` adds the
network's action to an IBVS law's, as trained with ``train.py --residual``). The result has
``act(obs)`` and ``predict(...)`` like every controller in :mod:`agents`.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np
import yaml


class PPOPolicy:
    """A PPO model as a controller: normalizes the observation, predicts, adds the residual base.

    Args:
        model: a loaded ``stable_baselines3.PPO``.
        vecnormalize: an unpickled ``VecNormalize`` (for its ``normalize_obs``), or ``None``.
        residual_base: a controller whose action the network's output is added to, or ``None``.
        residual_scale: scale of the network's action in residual mode.
    """

    def __init__(self, model, vecnormalize=None, residual_base=None, residual_scale: float = 1.0):
        self.model = model
        self.vecnormalize = vecnormalize
        self.residual_base = residual_base
        self.residual_scale = float(residual_scale)

    def reset(self):
        if self.residual_base is not None and hasattr(self.residual_base, "reset"):
            self.residual_base.reset()

    def _normalize(self, obs: dict) -> dict:
        if self.vecnormalize is None:
            return obs
        return self.vecnormalize.normalize_obs({k: np.asarray(v, dtype=np.float32) for k, v in obs.items()})

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        action, state = self.model.predict(self._normalize(obs), state=state, episode_start=episode_start,
                                           deterministic=deterministic)
        if self.residual_base is not None:
            base, _ = self.residual_base.predict(obs, deterministic=True)
            action = np.clip(base + self.residual_scale * action, -1.0, 1.0)
        return np.asarray(action, dtype=np.float32), state

    def act(self, obs) -> np.ndarray:
        return self.predict(obs, deterministic=True)[0]


def load_policy(path: str | Path, device: str = "cpu", **_: Any) -> PPOPolicy:
    """Load ``path`` (a PPO ``.zip``) with its normalization statistics and policy settings.

    Raises:
        ValueError: if the file does not exist.
    """
    from stable_baselines3 import PPO

    path = Path(path)
    if path.suffix != ".zip" and path.with_suffix(".zip").is_file():
        path = path.with_suffix(".zip")
    if not path.is_file():
        raise ValueError(f"PPO model {str(path)!r} does not exist")
    model = PPO.load(str(path), device=device)
    vecnormalize = None
    for cand in (path.with_name(path.stem + "_vecnormalize.pkl"), path.with_name("vecnormalize.pkl")):
        if cand.is_file():
            with open(cand, "rb") as fh:
                vecnormalize = pickle.load(fh)
            vecnormalize.training = False
            break
    residual_base, scale = None, 1.0
    settings = path.with_name(path.stem + "_policy.yaml")
    if settings.is_file():
        meta = yaml.safe_load(settings.read_text()) or {}
        if meta.get("residual"):
            from agents.ibvs import IBVSController

            residual_base = IBVSController(twist_scale=meta["twist_scale"], **meta.get("ibvs_params", {}))
            scale = float(meta.get("residual_scale", 1.0))
    return PPOPolicy(model, vecnormalize, residual_base, scale)
