"""The one interface every controller in :mod:`agents` shares.

A controller maps the environment's observation (DESIGN.md §4: a dict of ``float32``
arrays ``features`` (8,), ``desired_features`` (8,), ``feature_depths`` (4,),
``obstacle_center`` (2,), ``obstacle_depth`` (1,), ``obstacle_radius`` (1,)) to a
*normalized* action in ``[-1, 1]^6``; the env scales it to the camera twist with
``V = action * twist_scale``.

Two entry points:

``act(obs) -> action``
    One observation dict in, one ``(6,)`` ``float32`` action out.
``predict(obs, state=None, episode_start=None, deterministic=True) -> (action, state)``
    stable-baselines3's signature, so that
    :func:`stable_baselines3.common.evaluation.evaluate_policy` takes a controller
    wherever it takes a PPO model. ``obs`` may be one observation or a batched
    (vectorized-env) observation whose arrays carry a leading batch dimension; the
    action then has shape ``(n_envs, 6)``.

Controllers never raise inside an episode. A step that cannot be computed (non-finite
observation, singular interaction matrix, failed QP) returns the controller's documented
fallback action, and the reason is counted in :attr:`Controller.fallback_counts`.
Constructor arguments, on the other hand, are validated eagerly and bad values raise
:class:`ValueError` naming the argument and the value.

Stateful controllers (the MPC keeps its previous plan to warm-start the next solve)
expose that state through :meth:`Controller._get_memory` / :meth:`_set_memory`. In a
batched :meth:`predict` the base class keeps one memory per environment index and
clears it where ``episode_start`` is true, so parallel episodes never share a warm start.
"""

from __future__ import annotations

import time
from collections import Counter
from typing import Any, Mapping

import numpy as np

#: Keys and per-sample shapes of the observation dict (DESIGN.md §4).
OBS_SHAPES: dict[str, tuple[int, ...]] = {
    "features": (8,),
    "desired_features": (8,),
    "feature_depths": (4,),
    "obstacle_center": (2,),
    "obstacle_depth": (1,),
    "obstacle_radius": (1,),
}

ACTION_DIM = 6


class ObservationError(ValueError):
    """An observation that a controller cannot use (wrong shape, non-finite, Z <= 0).

    Raised only by the internal ``_compute`` step; :meth:`Controller.act` catches it and
    returns the fallback action.
    """


def validate_twist_scale(twist_scale) -> np.ndarray:
    """Check and return ``twist_scale`` as a ``(6,)`` float array of positive, finite values.

    Raises:
        ValueError: naming the bad value.
    """
    scale = np.asarray(twist_scale, dtype=float)
    if scale.shape == ():
        scale = np.full(ACTION_DIM, float(scale))
    if scale.shape != (ACTION_DIM,) or not np.all(np.isfinite(scale)) or np.any(scale <= 0.0):
        raise ValueError(f"twist_scale must be 6 positive finite numbers (or one), got {twist_scale!r}")
    return scale


def validate_positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    """Return ``float(value)`` if it is finite and positive (or zero), else raise ``ValueError``."""
    try:
        v = float(value)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a number, got {value!r}") from e
    ok = np.isfinite(v) and (v >= 0.0 if allow_zero else v > 0.0)
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {bound}, got {value!r}")
    return v


def saturate_twist(V: np.ndarray, twist_scale: np.ndarray) -> np.ndarray:
    """Scale the whole twist so that ``|V_j| <= twist_scale_j`` for every axis.

    .. math::  V \\leftarrow V \\min\\left(1, \\min_j \\frac{V_{\\max,j}}{|V_j|}\\right)

    The direction of ``V`` is kept (a per-axis clip would bend it).
    """
    ratio = np.max(np.abs(V) / twist_scale)
    return V / ratio if ratio > 1.0 else V


def twist_to_action(V: np.ndarray, twist_scale: np.ndarray) -> np.ndarray:
    """Normalized ``float32`` action ``clip(V / twist_scale, -1, 1)``."""
    return np.clip(np.asarray(V, dtype=float) / twist_scale, -1.0, 1.0).astype(np.float32)


def unpack_observation(obs: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Single observation dict -> float64 arrays with the shapes of :data:`OBS_SHAPES`.

    Raises:
        ObservationError: on a missing key, a wrong size, a non-finite value or a
            non-positive feature depth, naming the key.
    """
    out = {}
    for key, shape in OBS_SHAPES.items():
        if key not in obs:
            raise ObservationError(f"observation has no {key!r}")
        arr = np.asarray(obs[key], dtype=float).reshape(-1)
        if arr.size != shape[0]:
            raise ObservationError(f"observation {key!r} must have {shape[0]} values, got shape {np.shape(obs[key])}")
        if not np.all(np.isfinite(arr)):
            raise ObservationError(f"observation {key!r} is not finite: {arr}")
        out[key] = arr
    if np.any(out["feature_depths"] <= 0.0):
        raise ObservationError(f"observation 'feature_depths' must be > 0, got {out['feature_depths']}")
    # obstacle_depth <= 0 is legal: the obstacle is beside or behind the camera and can
    # occlude nothing (controllers that use it must handle that case).
    return out


def _is_batched(obs: Mapping[str, Any]) -> bool:
    feats = np.asarray(obs["features"])
    return feats.ndim == 2


class Controller:
    """Base class of the classical controllers (IBVS, MPC).

    Subclasses implement :meth:`_compute`, which takes the unpacked observation and
    returns ``(action, fallback_reason)`` with ``fallback_reason`` ``None`` on a normal
    step, and optionally :meth:`_reset_memory` / :meth:`_get_memory` / :meth:`_set_memory`.

    Attributes:
        twist_scale: ``(6,)`` ``[v_max]*3 + [w_max]*3``, m/s and rad/s.
        n_calls: number of :meth:`act` calls since construction.
        fallback_counts: :class:`collections.Counter` of fallback reasons.
        last_compute_time_s: wall time of the last :meth:`act` call, seconds.
    """

    def __init__(self, twist_scale) -> None:
        self.twist_scale = validate_twist_scale(twist_scale)
        self.n_calls = 0
        self.fallback_counts: Counter[str] = Counter()
        self.last_compute_time_s = 0.0
        self.last_fallback: str | None = None
        self.last_error: str | None = None
        self._batch_memory: dict[int, Any] = {}

    # ------------------------------------------------------------------ construction
    @staticmethod
    def safety_context(env) -> dict[str, Any]:
        """``env.unwrapped.safety_context()``: the env's ``twist_scale``, ``dt`` and camera constants."""
        unwrapped = getattr(env, "unwrapped", env)
        if not hasattr(unwrapped, "safety_context"):
            raise ValueError(f"env {env!r} has no safety_context(); cannot read twist_scale and dt")
        return dict(unwrapped.safety_context())

    # ------------------------------------------------------------------ interface
    @property
    def n_fallbacks(self) -> int:
        """Total number of fallback steps since construction (all reasons)."""
        return int(sum(self.fallback_counts.values()))

    def reset(self) -> None:
        """Forget per-episode state (warm starts); the counters are kept."""
        self._reset_memory()
        self._batch_memory.clear()
        self.last_fallback = None

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """Normalized ``float32`` action ``(6,)`` in ``[-1, 1]`` for one observation.

        Never raises on a bad observation: returns :meth:`fallback_action` instead and
        counts the reason under ``"bad_observation"`` (a numerical error inside the law,
        ``"compute_error"``); the message is kept in :attr:`last_error`.
        """
        t0 = time.perf_counter()
        self.n_calls += 1
        try:
            data = unpack_observation(obs)
            action, reason = self._compute(data)
        except ObservationError as e:
            action, reason = self.fallback_action(), "bad_observation"
            self.last_error = str(e)
        except (ArithmeticError, ValueError, RuntimeError, np.linalg.LinAlgError) as e:
            # A numerical failure inside the law or the solver: counted, never raised.
            action, reason = self.fallback_action(), "compute_error"
            self.last_error = f"{type(e).__name__}: {e}"
        action = np.asarray(action, dtype=float)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            action, reason = self.fallback_action(), reason or "non_finite_action"
        if reason is not None:
            self.fallback_counts[reason] += 1
        self.last_fallback = reason
        self.last_compute_time_s = time.perf_counter() - t0
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """stable-baselines3's ``predict``: ``(action, state)``; ``state`` is passed through.

        Args:
            observation: one observation dict, or a batched one (leading dim ``n_envs``).
            state: recurrent state; unused, returned unchanged.
            episode_start: ``(n_envs,)`` bools; where true, that env's memory is cleared.
            deterministic: ignored (the controllers are deterministic).

        Returns:
            ``(6,)`` or ``(n_envs, 6)`` ``float32`` actions, and ``state``.
        """
        if not _is_batched(observation):
            if episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]):
                self.reset()
            return self.act(observation), state
        n_envs = np.asarray(observation["features"]).shape[0]
        starts = np.zeros(n_envs, bool) if episode_start is None else np.asarray(episode_start, bool).reshape(-1)
        actions = np.zeros((n_envs, ACTION_DIM), np.float32)
        for i in range(n_envs):
            if starts[i]:
                self._batch_memory.pop(i, None)
            if i in self._batch_memory:
                self._set_memory(self._batch_memory[i])
            else:
                self._reset_memory()
            actions[i] = self.act({k: np.asarray(v)[i] for k, v in observation.items()})
            self._batch_memory[i] = self._get_memory()
        return actions, state

    def fallback_action(self) -> np.ndarray:
        """The action used when a step cannot be computed: zero twist (hold still)."""
        return np.zeros(ACTION_DIM)

    # ------------------------------------------------------------------ subclass hooks
    def _compute(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, str | None]:
        raise NotImplementedError

    def _reset_memory(self) -> None:
        """Clear per-episode state. Stateless controllers need not override."""

    def _get_memory(self) -> Any:
        return None

    def _set_memory(self, memory: Any) -> None:
        """Restore what :meth:`_get_memory` returned."""
