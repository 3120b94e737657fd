"""The shield for Gymnasium vector envs: :class:`PrCBCVectorWrapper` (one batched projection per step).

A ``gymnasium.vector.VectorEnv`` of ``N`` sub-envs that each follow the env protocol of
:mod:`safety.wrapper` (``safety_context()``, optional ``obstacle_image_drifts()``, Dict
observations with ``features``, ``feature_depths``, ``obstacle_center``,
``obstacle_depth``, ``obstacle_radius``) is shielded exactly as ``N``
:class:`~safety.wrapper.PrCBCSafetyWrapper` would shield its sub-envs one by one: same
checks, same state per sub-env, same filter, same actions, same ``info["safety"]`` fields
and episode statistics (tested against ``N`` single wrappers stepping the same seeds), but
with one :meth:`SafetyFilter.project_batch` call per step instead of ``N`` projections.
From :data:`~safety.batch.SMALL_BATCH` sub-envs on, the step hands the observation to the
solve as one :class:`~safety.batch.StateStack` (:meth:`PrCBCVectorWrapper.state_stack`:
arrays with a leading sub-env axis, checked once, vectorised), not as ``N``
:class:`ImageState` objects (:meth:`PrCBCVectorWrapper.problems`, still there and used
below that size): the answers are the same bit for bit (tests/test_safety_vector_stack.py).
It imports nothing from the environment package.

Vector conventions (Gymnasium 1.x):

* ``step(actions)``: ``actions`` of shape ``(N, 6)``, each row checked and clipped as the
  single wrapper does (a bad row raises :class:`~safety.exceptions.InputError` naming the
  sub-env). The sub-envs' camera constants must agree (one filter for all).
* ``infos["safety"]``: a dict of ``(N,)`` arrays, one per key of the single wrapper's
  ``info["safety"]`` (``twist`` is ``(N, 6)``), with the mask ``infos["_safety"]``: False for
  a sub-env whose action was not shielded on this step (the step of a ``next_step``
  autoreset, where the vector env ignores the action and resets the sub-env).
* Episode statistics (:data:`safety.wrapper.EPISODE_INFO_KEYS`): on the step where a
  sub-env's episode ends, ``infos[key][i]`` holds its statistics and ``infos["_" + key][i]``
  is True (Gymnasium's masked-info layout).
* Autoreset modes ``next_step`` (the default), ``same_step`` and ``disabled`` (then
  ``reset(options={"reset_mask": mask})`` restarts the masked sub-envs' statistics).
* A problem with non-finite certificate data, which makes the single wrapper raise, is
  reported per sub-env instead: its action is the fallback twist (zero, clipped to the
  box), ``info["safety"]["status"]`` is ``"bad_data"`` and ``feasible`` False.

For stable-baselines3, whose PPO consumes an SB3 ``VecEnv``: see :class:`SB3VecEnv`.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorWrapper

from safety.barriers import ImageState
from safety.batch import SMALL_BATCH, FovOnly, StateStack, project_problems
from safety.exceptions import ConfigError, InputError
from safety.filter import FILTER_MODES, SafetyFilter
from safety.metric import DEFAULT_IMAGE_WEIGHT, DEFAULT_METRIC
from safety.wrapper import _CONTEXT_KEYS, EPISODE_INFO_KEYS, camera_constants

#: Keys of ``infos["safety"]`` (those of the single wrapper's ``info["safety"]``).
SAFETY_INFO_KEYS = ("twist", "feasible", "intervened", "slack", "max_violation", "solve_time_s", "iterations",
                    "mode", "kkt_residual", "status", "qp_iterations", "correction_norm", "action_clipped")


def _forwarded(env, name: str):
    """``env``'s (or its unwrapped env's) vector method ``name`` (``call``, ``get_attr``,
    ``set_attr``: Gymnasium's ``VectorEnv`` base and ``VectorWrapper`` do not define them,
    ``SyncVectorEnv`` and ``AsyncVectorEnv`` do)."""
    for target in (env, env.unwrapped):
        method = getattr(target, name, None)
        if method is not None:
            return method
    raise AttributeError(f"{type(env).__name__} has no {name}() (nor has its unwrapped vector env)")


def _check_supported(env) -> None:
    """Refuse sub-envs whose actions are not twists, or whose observations carry image
    features' validity (``feature_valid``): shielding them here would pass actions through
    that the certificates do not describe (ConfigError, naming the fix)."""
    try:
        modes = list(_forwarded(env, "get_attr")("action_mode"))
    except AttributeError:  # an env without action modes takes twists
        modes = []
    if any(m != "twist" for m in modes):
        raise ConfigError(f"the vector shield certifies twists, but the sub-envs have action_mode {modes!r}: "
                          "make them with action_space='twist' (a joint-space vector shield does not exist yet)")
    space = getattr(env, "single_observation_space", None)
    if space is not None and "feature_valid" in getattr(space, "spaces", {}):
        raise ConfigError("the sub-envs observe image features (feature_valid): the vector shield does not apply "
                          "the invalid-feature rule of PrCBCSafetyWrapper yet; shield each sub-env with "
                          "PrCBCSafetyWrapper instead")


def _autoreset_mode(env) -> str:
    """``"next_step"``, ``"same_step"`` or ``"disabled"`` (Gymnasium's ``AutoresetMode``,
    whose values are ``"NextStep"``, ...; a missing entry is Gymnasium's default)."""
    mode = env.metadata.get("autoreset_mode", "NextStep")
    name = str(getattr(mode, "value", mode)).replace("_", "").lower()
    return {"nextstep": "next_step", "samestep": "same_step", "disabled": "disabled"}.get(name, name)


class PrCBCVectorWrapper(VectorWrapper):
    """Shield every sub-env's action with one batched projection (module docstring).

    Arguments are those of :class:`~safety.wrapper.PrCBCSafetyWrapper` (same defaults):
    ``mode``, ``confidence``, ``gamma``, ``fov``, ``radius_model``, ``obstacle_drift``
    (None: use the drift when every sub-env provides ``obstacle_image_drifts()`` or
    ``obstacle_image_drift()``), ``noise_std``, ``penalty``, ``metric`` and ``image_weight``.

    Raises:
        ConfigError: on an unknown mode, a bad penalty, sub-envs without the protocol or
            with different camera constants, or an unknown autoreset mode.
    """

    def __init__(self, env: gym.vector.VectorEnv, mode: str = "prcbc_robust", confidence: float = 0.9,
                 gamma: float = 3.0, fov: bool = True, radius_model: str = "cone", obstacle_drift: bool | None = None,
                 noise_std: float | None = None, penalty: float = 0.0, metric: str = DEFAULT_METRIC,
                 image_weight: float = DEFAULT_IMAGE_WEIGHT):
        super().__init__(env)
        if mode not in FILTER_MODES:
            raise ConfigError(f"unknown mode {mode!r}; expected one of {FILTER_MODES}")
        penalty = float(penalty)
        if not np.isfinite(penalty) or penalty < 0.0:
            raise ConfigError(f"penalty must be finite and >= 0, got {penalty!r}")
        self._reset_mode = _autoreset_mode(env)
        if self._reset_mode not in ("next_step", "same_step", "disabled"):
            raise ConfigError(f"unknown autoreset mode {self._reset_mode!r}")
        try:
            contexts = _forwarded(env, "call")("safety_context")
        except AttributeError as e:
            raise ConfigError(
                f"the sub-envs have no safety_context(); see safety.wrapper for the protocol ({e})") from e
        ctx = contexts[0]
        missing = [k for k in _CONTEXT_KEYS if k not in ctx]
        if missing:
            raise ConfigError(f"safety_context() lacks keys {missing}; got {sorted(ctx)}")
        for i, other in enumerate(contexts[1:], 1):
            for k in _CONTEXT_KEYS:
                if not np.array_equal(np.asarray(other[k], dtype=float), np.asarray(ctx[k], dtype=float)):
                    raise ConfigError(f"sub-env {i} has safety_context()[{k!r}] = {other[k]!r}, sub-env 0 {ctx[k]!r}: "
                                      "one filter needs the same camera constants")
        _check_supported(env)
        self._drift_method = self._find_drift_method(env)
        if obstacle_drift is None:
            obstacle_drift = self._drift_method is not None
        if obstacle_drift and self._drift_method is None:
            raise ConfigError("obstacle_drift=True but the sub-envs have neither obstacle_image_drifts() nor "
                              "obstacle_image_drift()")
        self.focal_px, self.image_bounds, self.twist_scale, noise_std = camera_constants(ctx, noise_std)
        self.mode = mode
        self.penalty = penalty
        self.filter = SafetyFilter(mode=mode, confidence=confidence, gamma=gamma, noise_std=noise_std,
                                   v_max=self.twist_scale, fov=fov, radius_model=radius_model,
                                   obstacle_drift=obstacle_drift, metric=metric, image_weight=image_weight)
        n = self.num_envs
        self._last_obs = None
        self._pending_reset = np.zeros(n, dtype=bool)
        self._steps = np.zeros(n, dtype=np.int64)
        self._interventions = np.zeros(n, dtype=np.int64)
        self._infeasible = np.zeros(n, dtype=np.int64)
        self._correction = np.zeros(n)
        self.last_batch = None

    @staticmethod
    def _find_drift_method(env):
        for name in ("obstacle_image_drifts", "obstacle_image_drift"):
            try:
                _forwarded(env, "call")(name)  # (probe: every sub-env must have it)
            except AttributeError:
                continue
            return name
        return None

    # ------------------------------------------------------------------ helpers
    def _drifts(self, M: int):
        """``(sdot (N, M, 2), rdot (N, M))`` from the sub-envs (see ``env_obstacle_drifts``).

        A vector env that has ``obstacle_image_drifts()`` itself (the native one: batched,
        ``(N, M, 2)`` and ``(N, M)`` arrays) is read in one call; otherwise each sub-env's
        through ``call`` (``SyncVectorEnv``, ``AsyncVectorEnv``)."""
        n = self.num_envs
        batched = getattr(self.env.unwrapped, "obstacle_image_drifts", None)
        if self._drift_method == "obstacle_image_drifts" and callable(batched):
            v, r = batched()
            v, r = np.asarray(v, dtype=float), np.asarray(r, dtype=float)
            if v.shape != (n, M, 2) or r.shape != (n, M):
                raise InputError(f"the vector env's obstacle_image_drifts() must be (({n}, {M}, 2), ({n}, {M})), "
                                 f"got {v.shape} and {r.shape}")
            return v, r
        out = _forwarded(self.env, "call")(self._drift_method)
        sdot = np.empty((n, M, 2))
        rdot = np.empty((n, M))
        for i, (v, r) in enumerate(out):
            v = np.asarray(v, dtype=float)
            r = np.asarray(r, dtype=float).reshape(-1)
            if self._drift_method == "obstacle_image_drift":
                if M != 1:
                    raise InputError(f"the observation has {M} obstacle slots but sub-env {i} has only the "
                                     "single-obstacle obstacle_image_drift(); provide obstacle_image_drifts()")
                v = v.reshape(1, 2) if v.shape == (2,) else v
            if v.shape != (M, 2) or r.shape != (M,):
                raise InputError(
                    f"sub-env {i}: obstacle drifts must be (({M}, 2), ({M},)), got {v.shape} and {r.shape}")
            sdot[i], rdot[i] = v, r
        return sdot, rdot

    def _observed(self, obs):
        """The observation's shield arrays, checked as the single wrapper checks them:
        ``(features (N, m, 2), depths (N, m), centres (N, M, 2), Z_o (N, M), R_n (N, M),
        present (N, M), drift velocities (N, M, 2) | None, radius rates (N, M) | None)``
        (drifts only when the filter uses them and some slot is present)."""
        n = self.num_envs
        centers = np.asarray(obs["obstacle_center"], dtype=float).reshape(n, -1)
        Z_o = np.asarray(obs["obstacle_depth"], dtype=float).reshape(n, -1)
        R_n = np.asarray(obs["obstacle_radius"], dtype=float).reshape(n, -1)
        M = Z_o.shape[1]
        if M < 1 or R_n.shape[1] != M or centers.shape[1] != 2 * M:
            raise InputError(
                "observation obstacle fields disagree on the number of obstacle slots M: obstacle_center has "
                f"{centers.shape[1]} entries (expected 2M), obstacle_depth {Z_o.shape[1]} (M), obstacle_radius "
                f"{R_n.shape[1]} (M)")
        if not (np.isfinite(Z_o).all() and np.isfinite(R_n).all()):
            raise InputError(f"observation has a non-finite obstacle_depth {Z_o!r} or obstacle_radius {R_n!r}")
        present = (Z_o > 0.0) & (R_n > 0.0)
        features = np.asarray(obs["features"], dtype=float).reshape(n, -1, 2)
        depths = np.asarray(obs["feature_depths"], dtype=float).reshape(n, -1)
        drift_v = drift_r = None
        if self.filter.obstacle_drift and present.any():
            drift_v, drift_r = self._drifts(M)
        return features, depths, centers.reshape(n, M, 2), Z_o, R_n, present, drift_v, drift_r

    def problems(self, obs) -> list:
        """One problem per sub-env for the batch: an :class:`ImageState` (the obstacle slots
        in front), a :class:`~safety.batch.FovOnly` (none in front, FoV rows on) or None
        (none in front, nothing to certify), as the single wrapper's ``image_state``.
        (:meth:`step` uses :meth:`state_stack`, the same problems as arrays, from
        :data:`~safety.batch.SMALL_BATCH` sub-envs on.)"""
        features, depths, centers, Z_o, R_n, present, drift_v, drift_r = self._observed(obs)
        M = Z_o.shape[1]
        out = []
        for i in range(self.num_envs):
            p = present[i]
            if not p.any():
                out.append(FovOnly(features[i], depths[i], self.image_bounds) if self.filter.fov else None)
                continue
            if M == 1:
                z, r = float(Z_o[i, 0]), float(R_n[i, 0])
                out.append(ImageState(
                    features=features[i], depths=depths[i], obstacle_center=centers[i, 0], obstacle_depth=z,
                    obstacle_radius=r * z, focal_px=self.focal_px, image_bounds=self.image_bounds,
                    obstacle_image_velocity=None if drift_v is None else drift_v[i, 0],
                    obstacle_radius_rate=None if drift_r is None else float(drift_r[i, 0])))
                continue
            z = Z_o[i][p]
            out.append(ImageState(
                features=features[i], depths=depths[i], obstacle_center=centers[i][p], obstacle_depth=z,
                obstacle_radius=R_n[i][p] * z, focal_px=self.focal_px, image_bounds=self.image_bounds,
                obstacle_image_velocity=None if drift_v is None else drift_v[i][p],
                obstacle_radius_rate=None if drift_r is None else drift_r[i][p]))
        return out

    def state_stack(self, obs, active=None) -> StateStack:
        """The problems of :meth:`problems` as one :class:`~safety.batch.StateStack` (no
        object per sub-env; the same checks, vectorised, naming the sub-env); ``active``
        (``(N,)`` bool, default all) marks the sub-envs to shield, the others pass through."""
        features, depths, centers, Z_o, R_n, present, drift_v, drift_r = self._observed(obs)
        with np.errstate(over="ignore"):  # (an overflowing radius is refused by the stack, naming the sub-env)
            R = R_n * Z_o
        return StateStack(features, depths, centers, Z_o, R, present, image_bounds=self.image_bounds,
                          focal_px=self.focal_px, obstacle_image_velocity=drift_v, obstacle_radius_rate=drift_r,
                          active=active)

    def _checked_actions(self, actions):
        try:
            a = np.array(actions, dtype=float)
        except (TypeError, ValueError) as e:
            raise InputError(f"actions must be ({self.num_envs}, 6) numbers, got {actions!r}") from e
        if a.shape != (self.num_envs, 6):
            raise InputError(f"actions must have shape ({self.num_envs}, 6), got shape {a.shape}")
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(f"action of sub-env {i} must be finite, got {a[i]!r}")
        clipped = (a < -1.0).any(axis=1) | (a > 1.0).any(axis=1)
        return np.clip(a, -1.0, 1.0), clipped

    def call(self, name: str, *args, **kwargs) -> tuple:
        """The wrapped vector env's ``call`` (a method of every sub-env, results in order)."""
        return tuple(_forwarded(self.env, "call")(name, *args, **kwargs))

    def get_attr(self, name: str) -> tuple:
        """The wrapped vector env's ``get_attr``."""
        return tuple(_forwarded(self.env, "get_attr")(name))

    def set_attr(self, name: str, values) -> None:
        """The wrapped vector env's ``set_attr``."""
        _forwarded(self.env, "set_attr")(name, values)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._last_obs = obs
        mask = None if not options or "reset_mask" not in options else np.asarray(options["reset_mask"], dtype=bool)
        if mask is None:
            mask = np.ones(self.num_envs, dtype=bool)
        self._pending_reset[mask] = False
        for arr in (self._steps, self._interventions, self._infeasible, self._correction):
            arr[mask] = 0
        return obs, info

    def step(self, actions):
        if self._last_obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        a, clipped = self._checked_actions(actions)
        n = self.num_envs
        v_ref = a * self.twist_scale
        shielded = ~self._pending_reset if self._reset_mode == "next_step" else np.ones(n, dtype=bool)
        if self.mode == "none":
            problems = [None] * n
        elif n >= SMALL_BATCH:
            problems = self.state_stack(self._last_obs, shielded)
        else:  # (a few sub-envs: the single path's data, problem by problem; safety.batch)
            problems = [p if s else None for p, s in zip(self.problems(self._last_obs), shielded, strict=True)]
        res = project_problems(self.filter, problems, v_ref)
        self.last_batch = res
        safe = np.clip(res.twists / self.twist_scale, -1.0, 1.0).astype(np.float32)
        obs, reward, terminated, truncated, infos = self.env.step(safe)
        self._last_obs = obs
        correction = np.linalg.norm(safe - a, axis=1)
        reward = np.asarray(reward, dtype=float)
        if self.penalty > 0.0:
            reward = np.where(shielded, reward - self.penalty * correction, reward)
        infos = dict(infos)
        safety = {
            "twist": res.twists.copy(), "feasible": res.feasible.copy(), "intervened": res.intervened.copy(),
            "slack": res.slack.copy(), "max_violation": res.max_violation.copy(),
            "solve_time_s": np.full(n, res.solve_time_s / n), "iterations": res.iterations.copy(),
            "mode": np.array([self.mode] * n, dtype=object),
            "kkt_residual": np.where(np.isfinite(res.kkt_residual), res.kkt_residual, np.nan),
            "status": np.array(res.status, dtype=object), "qp_iterations": res.qp_iterations.copy(),
            "correction_norm": correction, "action_clipped": clipped.copy(),
        }
        infos["safety"] = safety
        infos["_safety"] = shielded.copy()
        env_clipped = np.asarray(infos.get("action_clipped", np.zeros(n, dtype=bool)), dtype=bool)
        infos["action_clipped"] = (clipped & shielded) | env_clipped
        infos["_action_clipped"] = np.asarray(infos.get("_action_clipped", shielded), dtype=bool) | shielded
        s = shielded
        self._steps += s
        self._interventions += s & res.intervened
        self._infeasible += s & ~res.feasible
        self._correction += np.where(s, correction, 0.0)
        done = (np.asarray(terminated) | np.asarray(truncated)) & s
        if done.any():
            stats = self.episode_statistics()
            for key in EPISODE_INFO_KEYS:
                infos[key] = stats[key]
                infos["_" + key] = done.copy()
            if self._reset_mode == "same_step":  # those sub-envs restarted already
                for arr in (self._steps, self._interventions, self._infeasible, self._correction):
                    arr[done] = 0
        if self._reset_mode == "next_step":
            # a sub-env whose episode ended is reset on the next step (its action ignored):
            # start its statistics afresh there
            was = self._pending_reset
            for arr in (self._steps, self._interventions, self._infeasible, self._correction):
                arr[was] = 0
            self._pending_reset = done.copy()
        return obs, reward, terminated, truncated, infos

    def episode_statistics(self) -> dict:
        """Each sub-env's current episode statistics, ``(N,)`` arrays under the
        :data:`EPISODE_INFO_KEYS` names (as the single wrapper's, per sub-env)."""
        n = np.maximum(self._steps, 1)
        return {
            "safety_steps": self._steps.copy(),
            "safety_intervention_rate": self._interventions / n,
            "safety_infeasible_steps": self._infeasible.copy(),
            "safety_mean_correction_norm": self._correction / n,
        }
