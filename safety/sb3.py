"""A Gymnasium ``VectorEnv`` (e.g. the shielded :class:`~safety.vector.PrCBCVectorWrapper`) as a
stable-baselines3 ``VecEnv``, the interface SB3's PPO consumes.

Gymnasium 1.x and SB3 differ in three conventions, which :class:`SB3VecEnv` converts:

* **Autoreset.** SB3 expects a finished sub-env to be reset within the same ``step``, the
  returned observation to be the new episode's first one and the last one to be in
  ``infos[i]["terminal_observation"]``. That is Gymnasium's ``same_step`` autoreset mode
  (``infos["final_obs"]``, ``infos["final_info"]``), which the vector env must use
  (``SyncVectorEnv(..., autoreset_mode=AutoresetMode.SAME_STEP)``); another mode raises
  :class:`~safety.exceptions.ConfigError`.
* **Infos.** Gymnasium returns one dict of arrays with ``"_key"`` masks; SB3 a list of one
  dict per sub-env. Entry ``infos[i]`` holds every key whose mask is True at ``i`` (nested
  dicts such as ``"safety"`` converted the same way), the finished episode's own info
  (``final_info``) under its keys, and ``"TimeLimit.truncated"`` (truncated and not
  terminated), which SB3 uses to bootstrap truncated episodes.
* **Seeding.** ``seed(s)`` is kept for the next ``reset()`` (sub-env ``i`` gets ``s + i``),
  as SB3's own vector envs do.

Episode statistics for SB3's logger come from ``stable_baselines3.common.vec_env.VecMonitor``
on top (with ``info_keywords=safety.wrapper.EPISODE_INFO_KEYS`` for the shield's).
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from safety.exceptions import ConfigError
from safety.vector import _autoreset_mode, _forwarded


def _split(info: dict, n: int) -> list[dict]:
    """Gymnasium's masked dict of arrays as one dict per sub-env."""
    out = [{} for _ in range(n)]
    for key, value in info.items():
        if key.startswith("_") or key in ("final_obs", "final_info"):
            continue
        mask = info.get("_" + key)
        if isinstance(value, dict):
            parts = _split(value, n)
            for i in range(n):
                if mask is None or mask[i]:
                    out[i][key] = parts[i]
            continue
        for i in range(n):
            if mask is None or mask[i]:
                out[i][key] = value[i]
    return out


def _obs_item(obs, i):
    if isinstance(obs, dict):
        return {k: _obs_item(v, i) for k, v in obs.items()}
    return obs[i]


class SB3VecEnv(VecEnv):
    """stable-baselines3 ``VecEnv`` over a Gymnasium ``VectorEnv`` in ``same_step``
    autoreset mode (module docstring).

    Raises:
        ConfigError: if the vector env's autoreset mode is not ``same_step``.
    """

    def __init__(self, venv):
        mode = _autoreset_mode(venv)
        if mode != "same_step":
            raise ConfigError(f"SB3VecEnv needs a vector env with autoreset_mode=SAME_STEP (SB3 resets finished "
                              f"envs within the step), got {mode!r}")
        self.venv = venv
        self._actions = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)

    def reset(self):
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        obs, info = self.venv.reset(seed=seeds)
        self.reset_infos = _split(info, self.num_envs)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        n = self.num_envs
        infos = _split(info, n)
        done = np.asarray(terminated) | np.asarray(truncated)
        final_info = info.get("final_info")
        finals = _split(final_info, n) if isinstance(final_info, dict) else [{} for _ in range(n)]
        for i in np.flatnonzero(done):
            merged = dict(finals[i])
            merged.update({k: v for k, v in infos[i].items() if k not in merged})
            merged["terminal_observation"] = _obs_item(info["final_obs"], i)
            merged["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            infos[i] = merged
        return obs, np.asarray(reward, dtype=np.float32), done, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name, indices=None):
        values = _forwarded(self.venv, "get_attr")(attr_name)
        return [values[i] for i in self._get_indices(indices)]

    def set_attr(self, attr_name, value, indices=None) -> None:
        idx = list(self._get_indices(indices))
        if len(idx) != self.num_envs:
            raise ConfigError("SB3VecEnv.set_attr sets an attribute on every sub-env (Gymnasium's set_attr)")
        _forwarded(self.venv, "set_attr")(attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        values = _forwarded(self.venv, "call")(method_name, *method_args, **method_kwargs)
        return [values[i] for i in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None):
        envs = getattr(self.venv.unwrapped, "envs", None)
        idx = list(self._get_indices(indices))
        if envs is None:
            return [False for _ in idx]
        from stable_baselines3.common.env_util import is_wrapped

        return [is_wrapped(envs[i], wrapper_class) for i in idx]
