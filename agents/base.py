"""The one interface every controller in :mod:`agents` shares.

A controller maps the environment's observation (docs/DESIGN.md §4: a dict of ``float32``
arrays ``features`` (2n,), ``desired_features`` (2n,), ``feature_depths`` (n,),
``obstacle_center`` (2M,) ``[x_1, y_1, ..., x_M, y_M]``, ``obstacle_depth`` (M,),
``obstacle_radius`` (M,) ``R / Z_o``; the default scene has ``n = 4``, ``M = 1``) to a
*normalized* action in ``[-1, 1]^6``; the env scales it to the camera twist with
``V = action * twist_scale``. The number of features ``n`` (``features.size // 2``) and of
obstacle slots ``M`` (``obstacle_depth.size``) are read from each observation, never
assumed. A slot with ``obstacle_depth <= 0`` or ``obstacle_radius <= 0`` is *absent*
(behind the camera, or padding of a scene with fewer spheres): it occludes nothing
(:func:`present_obstacles`).

Two entry points:

``act(obs) -> action``
    One observation dict in, one ``(6,)`` ``float32`` action out.
``predict(obs, state=None, episode_start=None, deterministic=True) -> (action, state)``
    stable-baselines3's signature, so that
    :func:`stable_baselines3.common.evaluation.evaluate_policy` takes a controller
    wherever it takes a PPO model. ``obs`` may be one observation or a batched
    (vectorized-env) observation whose arrays carry a leading batch dimension; the
    action then has shape ``(n_envs, 6)``.

A step that cannot be computed for one of the documented numerical reasons returns the
controller's documented fallback action, and the reason is counted in
:attr:`Controller.fallback_counts` (:data:`FALLBACK_REASONS`):

* ``"bad_observation"``: an :class:`ObservationError` (missing key, wrong size,
  non-finite value, ``Z <= 0``);
* ``"linalg_error"``: a ``numpy.linalg.LinAlgError`` inside the law (e.g. an SVD that does
  not converge);
* ``"non_finite_action"``: the law returned NaN or inf;
* ``"singular_interaction"`` (IBVS): an ill-conditioned ``L_s_hat``, damped or zero twist;
* ``"qp_failed"`` (MPC): the QP was not solved.

Everything else (a ``TypeError``, an ``IndexError``, a ``ValueError`` from wrong code, an
action of the wrong shape) is a bug and raises: a zero twist would hide it. Constructor
arguments are validated eagerly and bad values raise :class:`ValueError` naming the
argument and the value.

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

#: Keys and sizes of the obstacle part of the observation dict with one obstacle slot
#: (docs/DESIGN.md §4); :func:`obstacle_observation_sizes` gives them for ``M`` slots.
OBSTACLE_OBS_SIZES: dict[str, int] = {"obstacle_center": 2, "obstacle_depth": 1, "obstacle_radius": 1}

ACTION_DIM = 6

#: Every fallback reason a controller may count (module docstring); evaluation writes one
#: ``episodes.csv`` column per reason.
FALLBACK_REASONS = ("bad_observation", "linalg_error", "non_finite_action", "singular_interaction", "qp_failed")


def _check_count(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def obstacle_observation_sizes(n_obstacles: int = 1) -> dict[str, int]:
    """Key -> number of values of the obstacle part of an observation with ``n_obstacles`` slots.

    Raises:
        ValueError: unless ``n_obstacles`` is an integer >= 1.
    """
    m = _check_count("n_obstacles", n_obstacles)
    return {"obstacle_center": 2 * m, "obstacle_depth": m, "obstacle_radius": m}


def observation_sizes(n_features: int, n_obstacles: int = 1) -> dict[str, int]:
    """Key -> number of values of an observation with ``n_features`` features and ``n_obstacles`` slots.

    Raises:
        ValueError: unless both counts are integers >= 1.
    """
    n = _check_count("n_features", n_features)
    return {"features": 2 * n, "desired_features": 2 * n, "feature_depths": n,
            **obstacle_observation_sizes(n_obstacles)}


def present_obstacles(obs: Mapping[str, Any]) -> np.ndarray:
    """``(M,)`` bools: obstacle slot ``k`` is in front of the camera (``Z_o > 0`` and ``R_n > 0``).

    A slot that is behind the camera or absent (the env reads it as centre ``(10, 10)``,
    depth ``<= 0``, radius 0) is ``False``: it occludes nothing and gets no certificate.
    ``obs`` is an unpacked or a raw single observation.
    """
    depth = np.asarray(obs["obstacle_depth"], dtype=float).reshape(-1)
    radius = np.asarray(obs["obstacle_radius"], dtype=float).reshape(-1)
    return (depth > 0.0) & (radius > 0.0)


class ObservationError(ValueError):
    """An observation that a controller cannot use (wrong shape, non-finite, Z <= 0).

    Raised by :func:`unpack_observation` (or a controller's ``_compute``);
    :meth:`Controller.act` catches it and returns the fallback action.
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
    """Single observation dict -> flat float64 arrays with the sizes of :func:`observation_sizes`.

    The number of features ``n`` is ``features.size // 2`` (``features`` must have a
    positive even size) and the number of obstacle slots ``M`` is ``obstacle_depth.size``
    (positive); the other arrays must have the sizes that ``n`` and ``M`` imply
    (``obstacle_center`` ``2M``, ``obstacle_radius`` ``M``).

    Raises:
        ObservationError: on a missing key, a wrong size, a non-finite value or a
            non-positive feature depth, naming the key.
    """
    for key in ("features", "obstacle_depth"):
        if key not in obs:
            raise ObservationError(f"observation has no {key!r}")
    n_coords = np.size(obs["features"])
    if n_coords == 0 or n_coords % 2:
        raise ObservationError(f"observation 'features' must hold 2 values per feature (a positive even number), "
                               f"got shape {np.shape(obs['features'])}")
    n_obst = np.size(obs["obstacle_depth"])
    if n_obst == 0:
        raise ObservationError(f"observation 'obstacle_depth' must hold one depth per obstacle slot (at least one), "
                               f"got shape {np.shape(obs['obstacle_depth'])}")
    out = {}
    for key, size in observation_sizes(n_coords // 2, n_obst).items():
        if key not in obs:
            raise ObservationError(f"observation has no {key!r}")
        arr = np.asarray(obs[key], dtype=float).reshape(-1)
        if arr.size != size:
            raise ObservationError(f"observation {key!r} must have {size} values for {n_coords // 2} features and "
                                   f"{n_obst} obstacle slot{'s' * (n_obst != 1)}, got shape {np.shape(obs[key])}")
        if not np.all(np.isfinite(arr)):
            raise ObservationError(f"observation {key!r} is not finite: {arr}")
        out[key] = arr
    if np.any(out["feature_depths"] <= 0.0):
        raise ObservationError(f"observation 'feature_depths' must be > 0, got {out['feature_depths']}")
    # obstacle_depth <= 0 (or a zero radius) is legal: that slot is beside or behind the
    # camera, or absent, and occludes nothing (present_obstacles; controllers that use the
    # obstacles must skip it).
    return out


def _is_batched(obs: Mapping[str, Any]) -> bool:
    feats = np.asarray(obs["features"])
    return feats.ndim == 2


class Controller:
    """Base class of the classical controllers (IBVS, MPC).

    Subclasses implement :meth:`_compute`, which takes the unpacked observation and
    returns ``(action, fallback_reason)`` with ``fallback_reason`` ``None`` on a normal
    step or one of :data:`FALLBACK_REASONS`, and optionally :meth:`_reset_memory` /
    :meth:`_get_memory` / :meth:`_set_memory`.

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

        On a documented numerical failure (module docstring) returns
        :meth:`fallback_action` instead and counts the reason (``"bad_observation"`` for an
        :class:`ObservationError`, ``"linalg_error"`` for a ``LinAlgError``,
        ``"non_finite_action"`` for a NaN/inf action); the message is kept in
        :attr:`last_error`.

        Raises:
            ValueError: if ``_compute`` returns an action that is not ``(6,)`` or a reason
                outside :data:`FALLBACK_REASONS` (a bug in the controller). Any other
                exception of the law propagates unchanged.
        """
        t0 = time.perf_counter()
        self.n_calls += 1
        try:
            data = unpack_observation(obs)
            action, reason = self._compute(data)
        except ObservationError as e:
            action, reason = self.fallback_action(), "bad_observation"
            self.last_error = str(e)
        except np.linalg.LinAlgError as e:
            action, reason = self.fallback_action(), "linalg_error"
            self.last_error = f"{type(e).__name__}: {e}"
        action = np.asarray(action, dtype=float)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"{type(self).__name__}._compute returned an action of shape {action.shape}, "
                             f"expected ({ACTION_DIM},): {action!r}")
        if reason is not None and reason not in FALLBACK_REASONS:
            raise ValueError(f"{type(self).__name__}._compute returned the undocumented fallback reason "
                             f"{reason!r}; expected None or one of {FALLBACK_REASONS}")
        if not np.all(np.isfinite(action)):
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
