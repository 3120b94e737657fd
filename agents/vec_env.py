"""stable-baselines3 ``VecEnv`` over a Gymnasium ``VectorEnv`` (the native :class:`OcclusionIBVSVectorEnv`).

SB3 and Gymnasium 1.x disagree on the vector API; this adapter speaks SB3's:

* ``reset()`` returns the observations only (the infos go to ``reset_infos``); the seeds
  of ``seed(s)`` (``s + i`` for sub-env ``i``, as ``DummyVecEnv``) and the options of
  ``set_options`` are used by the next ``reset()`` only;
* ``step_async(actions)`` / ``step_wait()`` return ``(obs, rewards float32, dones, infos)``
  with ``dones = terminated | truncated`` and ``infos`` a list of one dict per sub-env,
  each with ``"TimeLimit.truncated"`` (``truncated and not terminated``) and, for a done
  sub-env, ``"terminal_observation"`` (its last observation, unbatched);
* SB3 resets a done sub-env in the same step (the returned observation is the new
  episode's first): the adapter does so with a masked reset
  (``reset(options={"reset_mask": dones})``), so the Gymnasium env's own next-step
  autoreset never fires.

Per-sub-env info dicts are built from the batched arrays on every step; ``info_keys``
limits them to the keys a learner needs (building all 24 keys for 64 sub-envs costs
about as much as the step itself).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv


class GymnasiumVectorEnvAdapter(VecEnv):
    """SB3 ``VecEnv`` over a Gymnasium ``VectorEnv`` with next-step autoreset (module docstring).

    Args:
        venv: the vector env (e.g. ``gym.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")``).
        info_keys: the info keys copied into each sub-env's dict (default: all of them).
    """

    def __init__(self, venv, info_keys: Sequence[str] | None = None):
        from gymnasium.vector import AutoresetMode

        mode = venv.metadata.get("autoreset_mode")
        if mode != AutoresetMode.NEXT_STEP:
            raise ValueError(f"GymnasiumVectorEnvAdapter needs a vector env with next-step autoreset, got "
                             f"autoreset_mode = {mode!r}")
        self.venv = venv
        self.info_keys = None if info_keys is None else tuple(info_keys)
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions = None
        self._last_info_keys: tuple[str, ...] = ()

    # ------------------------------------------------------------------ SB3 API
    def reset(self):
        seeds = list(self._seeds)
        seed = None if all(s is None for s in seeds) else seeds
        opts = [o for o in self._options if o]
        if opts and (len(opts) != self.num_envs or any(o != opts[0] for o in opts)):
            raise ValueError(f"set_options: the native vector env takes one options dict for every sub-env, got "
                             f"{self._options!r}")
        obs, info = self.venv.reset(seed=seed, options=dict(opts[0]) if opts else None)
        self.reset_infos = self._split(info, range(self.num_envs))
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        dones = terminated | truncated
        infos = self._split(info, range(self.num_envs))
        for i, d in enumerate(infos):
            d["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        done_idx = np.flatnonzero(dones)
        if len(done_idx):
            for i in done_idx:
                infos[i]["terminal_observation"] = {k: v[i].copy() for k, v in obs.items()}
            reset_obs, reset_info = self.venv.reset(options={"reset_mask": dones.copy()})
            for i, d in zip(done_idx, self._split(reset_info, done_idx), strict=True):
                self.reset_infos[i] = d
            obs = reset_obs
        return obs, reward.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        value = getattr(self.venv.unwrapped, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        raise AttributeError(f"set_attr({attr_name!r}): the sub-envs of a native vector env share one state; "
                             "set attributes on the vector env itself")

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        result = getattr(self.venv.unwrapped, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    # ------------------------------------------------------------------ internals
    def _split(self, info: dict[str, np.ndarray], indices) -> list[dict[str, Any]]:
        """One dict per sub-env in ``indices`` from the batched ``info`` (masks honoured)."""
        keys = [k for k in info if not k.startswith("_")] if self.info_keys is None else \
            [k for k in self.info_keys if k in info]
        out = []
        for i in indices:
            out.append({k: info[k][i] for k in keys if info.get("_" + k, None) is None or info["_" + k][i]})
        return out
