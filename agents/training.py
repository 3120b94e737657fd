"""PPO behind the safety shield: configuration, environment stack, callbacks, comparison.

The environment stack of one worker, from the inside out::

    OcclusionIBVS-v0 -> PrCBCSafetyWrapper (projects the executed action)
                     -> ResidualIBVSWrapper (optional: action = IBVS law + scale * policy)
                     -> Monitor (episode statistics and the safety info keywords)

so the shield always sees the action that will be executed, residual or not. Training
uses stable-baselines3's PPO with ``MultiInputPolicy`` on the Dict observation,
``SubprocVecEnv`` over ``n_envs`` workers (which die with the training process) and
``VecNormalize`` (its statistics saved beside the model as plain arrays, ``.npz``).
:class:`SafetyMetricsCallback` writes the safety metrics to TensorBoard; an
``EvalCallback`` on a separate environment and a ``CheckpointCallback`` run alongside.
At the end :func:`compare_with_mpc` evaluates the final policy and the MPC expert on the
same seeded episodes through :mod:`agents.evaluation`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import yaml
from stable_baselines3.common.callbacks import BaseCallback

from safety.wrapper import EPISODE_INFO_KEYS

#: The per-episode statistics, listed once: :class:`EpisodeStatsWrapper`'s own keys, then
#: the shield's (:data:`safety.wrapper.EPISODE_INFO_KEYS`). ``Monitor`` records them, the
#: wrapper fills in the shield's with zeros when there is no shield, and
#: :class:`SafetyMetricsCallback` logs each one.
EPISODE_STATS_KEYS = ("episode_occluded_steps", "episode_collision_steps", "episode_success") + tuple(EPISODE_INFO_KEYS)
MONITOR_KEYWORDS = EPISODE_STATS_KEYS

#: ``TrainConfig.vec_env``: today's one-process-per-worker stack, or the native vector env.
VEC_ENV_CHOICES = ("subproc", "native")

PPO_DEFAULTS = {
    "learning_rate": 3e-4, "n_steps": 1024, "batch_size": 256, "n_epochs": 10, "gamma": 0.98,
    "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.0, "vf_coef": 0.5, "max_grad_norm": 0.5,
    "log_std_init": -1.0, "net_arch": [128, 128],
}


@dataclass(frozen=True)
class TrainConfig:
    """Settings of ``train.py``; ``configs/train/*.yaml`` hold overrides, validated here.

    ``shield``/``shield_params`` configure :class:`safety.PrCBCSafetyWrapper` (its
    ``penalty`` is the reward penalty on the correction norm). ``residual`` adds the
    policy's action, scaled by ``residual_scale``, to the IBVS law with ``ibvs_params``.
    ``ppo`` overrides :data:`PPO_DEFAULTS`. ``compare_episodes`` seeded episodes (seed
    ``compare_seed + i``) compare the final policy with the MPC expert. ``vec_env``:
    ``"subproc"`` (one process per worker, each a wrapped single env: SubprocVecEnv, or
    DummyVecEnv for one) or ``"native"`` (:func:`make_native_vec_env`: the ``n_envs``
    sub-envs stepped together in this process by the native vector env, behind the batched
    shield). The class defaults keep the earlier stack (``"subproc"``, 2 workers, PPO's
    ``n_steps`` 1024); ``configs/train/ppo_prcbc.yaml``, which ``train.py`` reads by default,
    sets ``"native"`` with 8 sub-envs and ``n_steps`` 256 (the same 2048-step rollout), and
    the shield ``"prcbc_robust"`` (the class default stays the paper's ``"prcbc"``).
    """

    total_timesteps: int = 300_000
    n_envs: int = 2
    seed: int = 0
    device: str = "cpu"
    env_config: str | None = "configs/env/default.yaml"
    env_overrides: dict = field(default_factory=dict)
    shield: str = "prcbc"
    shield_params: dict = field(default_factory=lambda: {"confidence": 0.9, "penalty": 0.1})
    residual: bool = True
    residual_scale: float = 0.5
    ibvs_params: dict = field(default_factory=lambda: {"gain": 1.0})
    vecnormalize: bool = True
    ppo: dict = field(default_factory=dict)
    eval_freq: int = 20_000
    eval_episodes: int = 5
    checkpoint_freq: int = 50_000
    compare_episodes: int = 50
    compare_seed: int = 10_000
    compare_workers: int = 0
    mpc_params: dict = field(default_factory=dict)
    vec_env: str = "subproc"

    def __post_init__(self):
        from agents.evaluation import check_integer_fields
        from occlusion_ibvs_env.config_tools import ConfigError, check_field_types

        def bad(name, why):
            raise ConfigError(f"TrainConfig.{name} = {getattr(self, name)!r} is invalid: {why}", field=name)

        check_field_types(self)
        check_integer_fields(self, positive=("total_timesteps", "n_envs", "eval_freq", "eval_episodes",
                                             "checkpoint_freq"),
                             nonnegative=("seed", "compare_episodes", "compare_seed", "compare_workers"))
        if self.device not in ("cpu", "cuda", "auto"):
            bad("device", "must be 'cpu', 'cuda' or 'auto'")
        if not (isinstance(self.residual_scale, (int, float)) and math.isfinite(self.residual_scale)
                and self.residual_scale > 0):
            bad("residual_scale", "must be a finite number > 0")
        from safety import FILTER_MODES

        if self.shield not in FILTER_MODES:
            bad("shield", f"must be one of {list(FILTER_MODES)}")
        if self.vec_env not in VEC_ENV_CHOICES:
            bad("vec_env", f"must be one of {list(VEC_ENV_CHOICES)}")
        for name in ("env_overrides", "shield_params", "ibvs_params", "ppo", "mpc_params"):
            if not isinstance(getattr(self, name), dict):
                bad(name, "must be a mapping")
        unknown = sorted(set(self.ppo) - set(PPO_DEFAULTS))
        if unknown:
            raise ValueError(f"TrainConfig.ppo has unknown key(s) {unknown}; valid: {sorted(PPO_DEFAULTS)}")
        from occlusion_ibvs_env import EnvConfig

        env_cfg = EnvConfig.from_yaml(self.env_config) if self.env_config else EnvConfig()
        env_cfg = env_cfg.replace(**self.env_overrides)  # raises ValueError naming a bad field
        if self.shield != "none":
            self._check_shield_params()
        if self.vec_env == "native":
            from occlusion_ibvs_env.env import OcclusionIBVSEnv
            from occlusion_ibvs_env.vector import check_vector_config

            try:
                check_vector_config(env_cfg, OcclusionIBVSEnv)
            except ConfigError as e:  # (names the EnvConfig field; say where it came from and the fix)
                raise ConfigError(f"TrainConfig.vec_env = 'native' cannot run this env config "
                                  f"(env_config / env_overrides): {e}; use vec_env='subproc'", field=e.field) from e

    def _check_shield_params(self) -> None:
        """Every ``shield_params`` key must be an argument of the shield wrapper that the
        ``vec_env`` builds (:class:`safety.PrCBCSafetyWrapper`, or
        :class:`safety.vector.PrCBCVectorWrapper` for ``"native"``, which has no joint-space
        shield nor the invalid-feature rule): otherwise :class:`ConfigError` naming the key,
        not a ``TypeError`` from the wrapper (in a worker process, for ``"subproc"``). A
        single-wrapper option left at its default changes nothing and is accepted."""
        import inspect

        from occlusion_ibvs_env.config_tools import ConfigError
        from safety import PrCBCSafetyWrapper
        from safety.vector import PrCBCVectorWrapper

        single = inspect.signature(PrCBCSafetyWrapper.__init__).parameters
        vector = inspect.signature(PrCBCVectorWrapper.__init__).parameters
        for key, value in self.shield_params.items():
            if key in ("self", "env") or key not in single:
                valid = sorted(k for k in single if k not in ("self", "env", "mode"))
                raise ConfigError(f"TrainConfig.shield_params[{key!r}] = {value!r} is not an option of the shield "
                                  f"wrapper; valid keys are {valid}", field="shield_params")
            if key == "mode":
                raise ConfigError(f"TrainConfig.shield_params['mode'] = {value!r}: the mode is TrainConfig.shield",
                                  field="shield_params")
            if self.vec_env == "native" and key not in vector and value != single[key].default:
                raise ConfigError(f"TrainConfig.shield_params[{key!r}] = {value!r} is not supported with "
                                  "vec_env='native' (safety.vector.PrCBCVectorWrapper takes "
                                  f"{sorted(k for k in vector if k not in ('self', 'env', 'mode'))}); "
                                  "use vec_env='subproc'", field="shield_params")

    @classmethod
    def from_yaml(cls, path: str | Path, **overrides) -> "TrainConfig":
        """Load ``path``; keyword ``overrides`` that are not ``None`` replace its keys."""
        from agents.evaluation import config_from_yaml

        return config_from_yaml(cls, path, "train", overrides)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def ppo_params(self) -> dict:
        return {**PPO_DEFAULTS, **self.ppo}


class ResidualIBVSWrapper(gym.ActionWrapper):
    """``action = clip(a_IBVS(obs) + scale * a_policy, -1, 1)``: PPO learns a correction.

    The IBVS law (:class:`agents.ibvs.IBVSController`) is evaluated on the latest
    observation, the same noisy measurement the policy sees.
    """

    def __init__(self, env, scale: float = 0.5, ibvs_params: dict | None = None):
        super().__init__(env)
        from agents.ibvs import IBVSController

        self.scale = float(scale)
        self.base = IBVSController.from_env(env, **(ibvs_params or {}))
        self._obs = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._obs = obs
        self.base.reset()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        self._obs = obs
        return obs, reward, terminated, truncated, info

    def action(self, action):
        a = np.asarray(action, dtype=np.float32)
        if a.shape != (6,) or not np.all(np.isfinite(a)):
            raise ValueError(f"residual action must be 6 finite numbers, got {action!r}")
        return np.clip(self.base.act(self._obs) + self.scale * a, -1.0, 1.0).astype(np.float32)


class EpisodeStatsWrapper(gym.Wrapper):
    """Adds flat per-episode keys to the final step's ``info`` for ``Monitor(info_keywords=...)``.

    ``episode_occluded_steps`` (ground-truth occluded steps), ``episode_collision_steps``
    (steps with an arm-obstacle collision, ``info["collision"]``: the 3-D capsule-sphere
    ground truth; the env ends the episode on one, so 0 or 1; an env without the key
    counts none), ``episode_success`` (reached the success threshold at some step), and
    the shield's ``safety_*`` statistics (zeros without a shield): every key of
    :data:`EPISODE_STATS_KEYS`.
    """

    def reset(self, **kwargs):
        self._occluded = 0
        self._collisions = 0
        self._success = False
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._occluded += int(np.any(info["occluded"]))
        self._collisions += int(bool(info.get("collision", False)))
        self._success |= bool(info["is_success"])
        if terminated or truncated:
            info["episode_occluded_steps"] = self._occluded
            info["episode_collision_steps"] = self._collisions
            info["episode_success"] = float(self._success)
            for key in EPISODE_STATS_KEYS:
                info.setdefault(key, 0.0)
        return obs, reward, terminated, truncated, info


def make_train_env(cfg: TrainConfig, rank: int = 0, monitor_dir: str | None = None):
    """One worker's environment stack (module docstring); picklable for ``SubprocVecEnv``."""
    import occlusion_ibvs_env  # noqa: F401
    from stable_baselines3.common.monitor import Monitor

    env = gym.make("OcclusionIBVS-v0", config=cfg.env_config, **cfg.env_overrides)
    if cfg.shield != "none":
        from safety import PrCBCSafetyWrapper

        env = PrCBCSafetyWrapper(env, mode=cfg.shield, **cfg.shield_params)
    if cfg.residual:
        env = ResidualIBVSWrapper(env, cfg.residual_scale, cfg.ibvs_params)
    env = EpisodeStatsWrapper(env)
    filename = None if monitor_dir is None else str(Path(monitor_dir) / f"worker{rank}")
    return Monitor(env, filename=filename, info_keywords=MONITOR_KEYWORDS)


class _EnvFactory:
    """A picklable ``() -> env`` for ``SubprocVecEnv``; remembers the process that made it."""

    def __init__(self, cfg: TrainConfig, rank: int, monitor_dir: str | None):
        self.cfg, self.rank, self.monitor_dir = cfg, rank, monitor_dir
        self.parent_pid = os.getpid()

    def __call__(self):
        from agents.processes import die_with_parent

        # a SubprocVecEnv worker dies with train.py, even when that is killed (SIGKILL);
        # in the main process (DummyVecEnv) this does nothing
        die_with_parent(self.parent_pid)
        # workers leave Ctrl-C to the main process, which saves the model and closes them
        # (with DummyVecEnv this runs in the main process, where train() sets the handler later)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        return make_train_env(self.cfg, self.rank, self.monitor_dir)


class ResidualIBVSVectorWrapper(gym.vector.VectorWrapper):
    """:class:`ResidualIBVSWrapper` for a vector env: ``clip(a_IBVS(obs_i) + scale * a_i, -1, 1)`` per sub-env.

    The IBVS law is evaluated on each sub-env's latest observation (after a reset: the new
    episode's first), as the single wrapper does.
    """

    def __init__(self, env, scale: float = 0.5, ibvs_params: dict | None = None):
        super().__init__(env)
        from agents.ibvs import IBVSController

        self.scale = float(scale)
        self.base = IBVSController.from_env(env, **(ibvs_params or {}))
        self._obs = None

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        self.base.reset()
        return obs, info

    def step(self, actions):
        a = np.asarray(actions, dtype=np.float32)
        if a.shape != (self.num_envs, 6) or not np.all(np.isfinite(a)):
            raise ValueError(f"residual actions must be ({self.num_envs}, 6) finite numbers, got {actions!r}")
        base = self.base_actions(self._obs)
        obs, reward, terminated, truncated, info = self.env.step(
            np.clip(base + self.scale * a, -1.0, 1.0).astype(np.float32))
        self._obs = obs
        return obs, reward, terminated, truncated, info

    def base_actions(self, obs) -> np.ndarray:
        """The IBVS law's action ``(N, 6)`` for every sub-env.

        For the default law (constant gain, current interaction matrix) the regular rows are
        computed in one batch, ``V = -lambda L^+ e`` saturated and normalized
        (:meth:`IBVSController.twist`: the same numpy calls on stacked arrays); a row with a
        non-finite value, a non-positive depth or a singular ``L`` (``sigma_min / sigma_max <
        rcond``), and every row of another law, goes through ``IBVSController.act`` itself,
        fallbacks and their counters included (the batched rows are not counted in
        ``n_calls``).
        """
        from agents.ibvs import AdaptiveGain
        from ibvs_geometry import point_interaction_matrix

        n = self.num_envs
        b = self.base
        rows = range(n)
        out = np.zeros((n, 6), dtype=np.float32)
        if not isinstance(b.gain, AdaptiveGain) and b.interaction == "current":
            f = np.asarray(obs["features"], dtype=float)
            z = np.asarray(obs["feature_depths"], dtype=float)
            e = f - np.asarray(obs["desired_features"], dtype=float)
            finite = np.ones(n, dtype=bool)
            for v in obs.values():
                finite &= np.isfinite(np.asarray(v, dtype=float)).reshape(n, -1).all(axis=1)
            finite &= (z > 0.0).all(axis=1)
            s = f.reshape(n, -1, 2)
            z_safe = np.where(finite[:, None], z, 1.0)
            L = point_interaction_matrix(s[..., 0], s[..., 1], z_safe).reshape(n, -1, 6)
            L = np.where(finite[:, None, None], L, 0.0)
            sv = np.linalg.svd(L, compute_uv=False)
            regular = finite & np.isfinite(sv).all(axis=1) & (sv[:, 0] > 0.0)
            regular &= np.divide(sv[:, -1], sv[:, 0], out=np.zeros(n), where=regular) >= b.rcond
            if regular.any():
                V = -b.gain * (np.linalg.pinv(L[regular]) @ e[regular][:, :, None])[:, :, 0]
                ratio = np.max(np.abs(V) / b.twist_scale, axis=1)
                V = np.where((ratio > 1.0)[:, None], V / ratio[:, None], V)
                out[regular] = np.clip(V / b.twist_scale, -1.0, 1.0).astype(np.float32)
            rows = np.flatnonzero(~regular)
        for i in rows:
            out[i] = b.act({k: v[i] for k, v in obs.items()})
        return out


class EpisodeStatsVectorWrapper(gym.vector.VectorWrapper):
    """:class:`EpisodeStatsWrapper` for a vector env: the :data:`EPISODE_STATS_KEYS` of each
    finished episode in the final step's infos (masked to the sub-envs that finished; the
    shield's keys zero when there is no shield). A sub-env being autoreset (next-step mode)
    starts its counts afresh."""

    def __init__(self, env):
        super().__init__(env)
        n = self.num_envs
        self._occluded = np.zeros(n, dtype=np.int64)
        self._collisions = np.zeros(n, dtype=np.int64)
        self._success = np.zeros(n, dtype=bool)
        self._pending = np.zeros(n, dtype=bool)

    def reset(self, *, seed=None, options=None):
        mask = np.ones(self.num_envs, dtype=bool)
        if options is not None and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], dtype=bool)
        obs, info = self.env.reset(seed=seed, options=options)
        self._occluded[mask] = 0
        self._collisions[mask] = 0
        self._success[mask] = False
        self._pending[mask] = False
        return obs, info

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.env.step(actions)
        fresh = self._pending
        self._occluded[fresh] = 0
        self._collisions[fresh] = 0
        self._success[fresh] = False
        live = ~fresh
        n = self.num_envs
        self._occluded += live & np.asarray(info["occluded"]).reshape(n, -1).any(axis=1)
        self._collisions += live & np.asarray(info.get("collision", np.zeros(n, dtype=bool)), dtype=bool)
        self._success |= live & np.asarray(info["is_success"], dtype=bool)
        done = np.asarray(terminated) | np.asarray(truncated)
        if done.any():
            info = dict(info)
            info["episode_occluded_steps"] = self._occluded.copy()
            info["episode_collision_steps"] = self._collisions.copy()
            info["episode_success"] = self._success.astype(float)
            for key in EPISODE_STATS_KEYS:
                if key not in info:
                    info[key] = np.zeros(self.num_envs)
                info["_" + key] = done.copy()
        self._pending = done.copy()
        return obs, reward, terminated, truncated, info


def make_native_vec_env(cfg: TrainConfig, n_envs: int, seed: int, monitor_dir: str | None = None):
    """The training stack on the native vector env, as an SB3 ``VecEnv``::

        OcclusionIBVSVectorEnv (n_envs sub-envs, one process)
          -> safety.vector.PrCBCVectorWrapper (one batched projection per step)
          -> ResidualIBVSVectorWrapper (optional) -> EpisodeStatsVectorWrapper
          -> agents.vec_env.GymnasiumVectorEnvAdapter -> VecMonitor (MONITOR_KEYWORDS)

    the same layers, in the same order, as :func:`make_train_env`'s single-env stack.
    """
    import occlusion_ibvs_env  # noqa: F401
    from stable_baselines3.common.vec_env import VecMonitor

    from agents.vec_env import GymnasiumVectorEnvAdapter

    venv = gym.make_vec("OcclusionIBVS-v0", num_envs=n_envs, vectorization_mode="vector_entry_point",
                        config=cfg.env_config, **cfg.env_overrides)
    if cfg.shield != "none":
        from safety.vector import PrCBCVectorWrapper

        venv = PrCBCVectorWrapper(venv, mode=cfg.shield, **cfg.shield_params)
    if cfg.residual:
        venv = ResidualIBVSVectorWrapper(venv, cfg.residual_scale, cfg.ibvs_params)
    venv = EpisodeStatsVectorWrapper(venv)
    sb3 = GymnasiumVectorEnvAdapter(venv, info_keys=MONITOR_KEYWORDS)
    sb3.seed(seed)
    filename = None if monitor_dir is None else str(Path(monitor_dir) / "native")
    return VecMonitor(sb3, filename=filename, info_keywords=MONITOR_KEYWORDS)


def make_vec_env(cfg: TrainConfig, n_envs: int, seed: int, monitor_dir: str | None = None,
                 native: bool | None = None):
    """The training (or evaluation) ``VecEnv``: :func:`make_native_vec_env` when ``native``
    (default: ``cfg.vec_env == "native"``), else one wrapped single env per worker."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if native is None:
        native = cfg.vec_env == "native"
    if native:
        return make_native_vec_env(cfg, n_envs, seed, monitor_dir)

    factories = [_EnvFactory(cfg, i, monitor_dir) for i in range(n_envs)]
    if n_envs > 1:
        from agents.processes import warmup_kernels

        warmup_kernels()  # compile the shield's and the env's kernels once here; the workers load them
    venv = SubprocVecEnv(factories, start_method="spawn") if n_envs > 1 else DummyVecEnv(factories)
    venv.seed(seed)
    return venv


#: Seed offset of the evaluation env (its episodes are never the training env's).
EVAL_SEED_OFFSET = 1_000_000


def make_eval_env(cfg: TrainConfig):
    """The ``EvalCallback``'s env, with the training env's wrapper layers
    (``sync_envs_normalization`` walks both), seeded ``cfg.seed + EVAL_SEED_OFFSET``.

    ``"subproc"``: one wrapped single env (DummyVecEnv), whose ``eval_episodes`` episodes
    run one after another. ``"native"``: a native vector env of ``eval_episodes`` sub-envs,
    stepped together: SB3's ``evaluate_policy`` runs exactly one episode on each (its
    per-env targets ``(n + i) // n`` are 1), with the same deterministic policy and the same
    number of episodes; sub-env ``i``'s episodes are those of seed ``cfg.seed +
    EVAL_SEED_OFFSET + i`` (on the 1-sub-env env they were the next episodes of seed
    ``cfg.seed + EVAL_SEED_OFFSET``). Later evaluations draw further episodes from each
    sub-env's own generator (seeded once, as the single env is).
    """
    n = cfg.eval_episodes if cfg.vec_env == "native" else 1
    return make_vec_env(cfg, n, cfg.seed + EVAL_SEED_OFFSET)


def episode_stat_tag(key: str) -> str:
    """TensorBoard tag of an :data:`EPISODE_STATS_KEYS` entry: ``safety/`` + the key without
    its ``episode_``/``safety_`` prefix (``safety_intervention_rate -> safety/intervention_rate``)."""
    for prefix in ("episode_", "safety_"):
        if key.startswith(prefix):
            return "safety/" + key[len(prefix):]
    return "safety/" + key


class SafetyMetricsCallback(BaseCallback):
    """Per finished episode: occlusions, success, and the shield's statistics.

    Logs every key of :data:`EPISODE_STATS_KEYS` under :func:`episode_stat_tag`, plus
    ``safety/occlusion_episode`` (1 if the episode had an occluded step) and
    ``safety/collision_episode`` (1 if the arm hit an obstacle), as means over
    the episodes finished since the last dump. Episodes whose final ``info`` lacks the keys
    (an env without :class:`EpisodeStatsWrapper`) are skipped.
    """

    def _on_step(self) -> bool:
        for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
            if not done or "episode_occluded_steps" not in info:
                continue
            self.logger.record_mean("safety/occlusion_episode", float(info["episode_occluded_steps"] > 0))
            self.logger.record_mean("safety/collision_episode", float(info["episode_collision_steps"] > 0))
            for key in EPISODE_STATS_KEYS:
                self.logger.record_mean(episode_stat_tag(key), float(info[key]))
        return True


def train(cfg: TrainConfig, out_dir: str | Path, *, command_line: str = "", progress_bar: bool = True,
          compare: bool = True) -> dict[str, Any]:
    """Train PPO behind the shield; returns paths and timings. Ctrl-C still saves the model."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback, EvalCallback
    from stable_baselines3.common.vec_env import VecNormalize

    check_device(cfg.device)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    (out / "command.txt").write_text(command_line + "\n")
    (out / "monitor").mkdir(exist_ok=True)
    torch.set_num_threads(1)

    venv = make_vec_env(cfg, cfg.n_envs, cfg.seed, str(out / "monitor"))
    eval_env = make_eval_env(cfg)
    if cfg.vecnormalize:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=10.0, gamma=cfg.ppo_params()["gamma"])
        eval_env = VecNormalize(eval_env, norm_obs=True, norm_reward=False, clip_obs=10.0, training=False)
    params = cfg.ppo_params()
    policy_kwargs = {"log_std_init": params.pop("log_std_init"), "net_arch": list(params.pop("net_arch"))}
    model = PPO("MultiInputPolicy", venv, seed=cfg.seed, device=cfg.device, verbose=0,
                tensorboard_log=str(out / "tb"), policy_kwargs=policy_kwargs, **params)
    callbacks = CallbackList([
        SafetyMetricsCallback(),
        EvalCallback(eval_env, n_eval_episodes=cfg.eval_episodes, eval_freq=max(cfg.eval_freq // cfg.n_envs, 1),
                     best_model_save_path=str(out / "best"), log_path=str(out / "eval"), deterministic=True,
                     verbose=0),
        CheckpointCallback(save_freq=max(cfg.checkpoint_freq // cfg.n_envs, 1), save_path=str(out / "checkpoints"),
                           name_prefix="ppo", save_vecnormalize=cfg.vecnormalize),
    ])
    bar = train_progress_callback() if progress_bar else None
    if bar is not None:
        callbacks.callbacks.append(bar)
    t0 = time.perf_counter()
    interrupted = False
    # raise KeyboardInterrupt on Ctrl-C even when SIGINT was inherited as ignored (a job
    # started in the background by a non-interactive shell)
    previous_handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        model.learn(total_timesteps=cfg.total_timesteps, callback=callbacks, tb_log_name="ppo")
    except KeyboardInterrupt:
        interrupted = True
    finally:
        signal.signal(signal.SIGINT, previous_handler)
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    model_path = save_policy(model, venv if cfg.vecnormalize else None, cfg, out / "model")
    if interrupted:
        # Ctrl-C may land between two workers' replies: a graceful close would wait for a
        # reply that never comes, so the workers are terminated instead
        _terminate_workers(venv)
        _terminate_workers(eval_env)
    else:
        venv.close()
        eval_env.close()
    result = {"model": str(model_path), "wall_time_s": wall, "timesteps": int(model.num_timesteps),
              "interrupted": interrupted, "steps_per_s": model.num_timesteps / wall if wall > 0 else None}
    if compare and not interrupted and cfg.compare_episodes > 0:
        result["comparison"] = compare_with_mpc(cfg, model_path, out, progress=progress_bar)
    (out / "train_result.json").write_text(json.dumps(result, indent=2, default=str))
    return result


def check_device(device: str) -> None:
    """Raise :class:`agents.errors.ConfigError` if ``device`` is ``"cuda"`` without a CUDA GPU."""
    import torch

    from agents.errors import ConfigError

    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was requested but no CUDA GPU is available (torch.cuda.is_available() "
                          "is False); use --device cpu")


def _terminate_workers(vec_env) -> None:
    """Kill the worker processes under (possibly wrapped) ``SubprocVecEnv`` ``vec_env``."""
    while vec_env is not None and not hasattr(vec_env, "processes"):
        vec_env = getattr(vec_env, "venv", None)
    for proc in getattr(vec_env, "processes", []):
        proc.terminate()
        proc.join(timeout=5)
    if vec_env is not None:
        vec_env.closed = True


def progress_text(steps: int, total: int, elapsed_s: float) -> str:
    """The progress bar's rate: ``steps / elapsed_s`` over the whole run so far.

    "Overall" counts rollouts, PPO updates, evaluations and checkpoints together: the rate
    ``train.py`` reports at the end, so the ETA ``(total - steps) / rate`` can be trusted.
    (tqdm's default rate is a moving average of the step updates, i.e. of the rollouts
    alone: it showed 635 it/s on a run that measured 392 steps/s.)
    """
    if elapsed_s <= 0 or steps <= 0:
        return "PPO - steps/s overall, ETA -"
    rate = steps / elapsed_s
    eta = max(total - steps, 0) / rate
    h, rem = divmod(int(round(eta)), 3600)
    return f"PPO {rate:.0f} steps/s overall, ETA {h}:{rem // 60:02d}:{rem % 60:02d}"


def train_progress_callback(refresh_s: float = 1.0):
    """A rich progress bar (``tqdm.rich``: needs ``rich``) that shows :func:`progress_text`."""
    from stable_baselines3.common.callbacks import BaseCallback

    class TrainProgressBar(BaseCallback):
        def _on_training_start(self) -> None:
            import warnings

            from rich.progress import BarColumn, TimeElapsedColumn
            from tqdm import TqdmExperimentalWarning
            from tqdm.rich import FractionColumn, tqdm

            self._total = self.locals["total_timesteps"] - self.model.num_timesteps
            self._done, self._t0, self._shown = 0, time.perf_counter(), 0.0
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", TqdmExperimentalWarning)
                self.pbar = tqdm(total=self._total, desc=progress_text(0, self._total, 0.0),
                                 progress=("[progress.description]{task.description}", BarColumn(), FractionColumn(),
                                           TimeElapsedColumn()))

        def _on_step(self) -> bool:
            self._done += self.training_env.num_envs
            now = time.perf_counter()
            if now - self._shown >= refresh_s:
                self._shown = now
                self.pbar.set_description(progress_text(self._done, self._total, now - self._t0), refresh=False)
            self.pbar.update(self.training_env.num_envs)
            return True

        def _on_training_end(self) -> None:
            self.pbar.set_description(progress_text(self._done, self._total, time.perf_counter() - self._t0))
            self.close()

        def close(self) -> None:
            """Stop the bar (also after Ctrl-C, when ``_on_training_end`` never runs)."""
            pbar = getattr(self, "pbar", None)
            if pbar is not None:
                pbar.refresh()
                pbar.close()
                self.pbar = None

    return TrainProgressBar()


def save_policy(model, vecnormalize, cfg: TrainConfig, stem: Path) -> Path:
    """``stem.zip`` plus ``stem_vecnormalize.npz`` (plain arrays) and ``stem_policy.yaml``
    (settings and the data-only spaces), read without pickle by :func:`agents.policy.load_policy`."""
    from agents.policy import NORMALIZER_SUFFIX, POLICY_SUFFIX, ObsNormalizer, policy_settings, save_normalizer

    stem = Path(stem)
    model.save(str(stem))
    if vecnormalize is not None:
        save_normalizer(ObsNormalizer.from_vecnormalize(vecnormalize), stem.with_name(stem.name + NORMALIZER_SUFFIX))
    meta = policy_settings(cfg, model.observation_space, model.action_space)
    text = yaml.safe_dump(meta, sort_keys=False, default_flow_style=None)
    stem.with_name(stem.name + POLICY_SUFFIX).write_text(text)
    return stem.with_suffix(".zip")


def compare_with_mpc(cfg: TrainConfig, model_path: Path, out: Path, episodes: int | None = None,
                     progress: bool = True) -> dict[str, Any]:
    """Evaluate the policy and the MPC expert on the same seeded episodes, behind the same shield.

    Writes ``comparison.md`` and ``comparison.json`` into ``out`` and returns the table.
    """
    from agents.evaluation import EvalConfig, markdown_table, run_evaluation

    n = cfg.compare_episodes if episodes is None else episodes
    common = dict(episodes=n, seed=cfg.compare_seed, shield=cfg.shield,
                  shield_params={k: v for k, v in cfg.shield_params.items() if k != "penalty"},
                  env_config=cfg.env_config, env_overrides=cfg.env_overrides, workers=cfg.compare_workers)
    rows = {}
    for label, controller, params in (("ppo", f"ppo:{model_path}", {}), ("mpc", "mpc", cfg.mpc_params)):
        ecfg = EvalConfig(controller=controller, controller_params=params, name=f"{label}+{cfg.shield}", **common)
        rows[label] = run_evaluation(ecfg, out / f"compare_{label}", progress=progress, plots=True,
                                     command_line=f"compare_with_mpc({label})")
    keys = ("success_rate", "occlusion_episodes", "min_distance_px_min", "steps_to_success_mean",
            "intervention_rate", "final_error_px_mean")
    table = {label: {k: rows[label][k] for k in keys} for label in rows}
    lines = [f"# PPO vs MPC behind `{cfg.shield}` ({n} seeded episodes, seeds {cfg.compare_seed}..)", ""]
    lines += markdown_table(table, keys, first="controller")
    (out / "comparison.md").write_text("\n".join(lines) + "\n")
    (out / "comparison.json").write_text(json.dumps(table, indent=2, default=str))
    print("\n".join(lines))
    return table
