"""Evaluation runner: episodes of any controller, behind any shield, through the env API.

:class:`EvalConfig` is the typed configuration (``configs/eval/*.yaml`` hold overrides);
:func:`run_evaluation` runs the episodes (in parallel over processes when ``workers > 1``),
writes ``episodes.csv`` row by row as episodes finish (a crash never loses finished
episodes), then ``summary.json``, the resolved config and the paper-style plots of the
first episode. ``evaluate.py`` at the top level is a thin command line over this module.

Definitions used in the summary (``Dis`` is the paper's eq. (16), ``info["min_distance_px"]``,
on the true state):

* ``occlusion_episodes``: episodes with at least one step where the 3-D ground truth has a
  feature occluded; ``occluded_step_fraction``: such steps over all steps.
* ``min_distance_px_min``: the smallest ``Dis`` over all steps of all episodes;
  ``min_distance_px_mean`` / ``_var``: mean and variance of ``Dis`` pooled over all steps
  (steps with the obstacle behind the camera, ``Dis = inf``, are left out).
* Liveness (:func:`liveness_metrics`, on the per-step ``info["is_success"]``, i.e. the true
  mean feature error at most ``success_threshold_px`` and no failure): ``reached`` (the goal
  was reached at some step); ``success`` (*held* success: the goal holds at every one of the
  last ``hold_steps`` steps of the episode, or the episode ended on reaching it when the env
  terminates on success); ``time_in_goal`` (fraction of the steps from the first goal step on
  spent in the goal); ``stalled_steps`` (steps where the shield intervened, the executed
  twist is below :data:`STALL_TWIST_NORM` in action units and the goal does not hold: the
  shield is holding the task still). ``success_rate`` is the held success over episodes and
  ``reached_rate`` the old "below threshold at some step"; ``time_in_goal_mean`` averages
  over the episodes that reached the goal; ``stalled_step_fraction`` is over all steps.
* ``steps_to_success_mean``: over the episodes that reached the goal, the first goal step.
* ``intervention_rate``: fraction of steps where the shield changed the action;
  ``infeasible_steps``: steps where its problem was infeasible (a flagged least-violation
  twist was applied);
* ``certificate_violation_rate``: over (step, obstacle, feature) triples with that obstacle
  in front (``cert_pairs`` counts them: ``n`` per present obstacle and step), the fraction
  where the shield's certificate, evaluated at the *true* state with the
  shield's twist (:func:`true_certificate_rows`), is violated by more than
  :data:`CERTIFICATE_TOL` (whether the arm then executed that twist is reported apart, by
  ``info["twist_clamped"]``); ``_active``: the same over
  the steps where the shield intervened. This is the measured side of the chance
  constraint ``Pr(certificate holds) >= sigma``; ``filter_time_us_median`` and ``controller_time_us_median``: medians
  over all steps; ``filter_time_us_p99``: the 99th percentile of the shield's solve time over all steps;
  ``stalled_steps``: the episodes' stalled steps summed.
* Arm (issue 13): ``arm_collision_episodes``: episodes with ``info["collision"]`` at some
  step (env ground truth on the URDF capsules); ``min_clearance_m_min``: the smallest
  ``info["min_clearance_m"]`` (capsule-sphere surface distance, negative inside) over all
  steps of all episodes; ``collision_active_steps``: steps where a joint-space shield reported
  its collision family binding (``"collision" in info["safety"]["active"]``: a collision
  barrier row active or violated at its answer; always 0 in camera space, which has none).
* ``controller_fallbacks``: steps where the controller played its fallback action instead of
  its law (:data:`agents.base.FALLBACK_REASONS`; a residual policy's IBVS base counts too),
  summed over episodes; ``controller_fallback_counts``: the same per reason. In
  ``episodes.csv``: ``fallbacks`` and one ``fallback_<reason>`` column per reason.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from agents.base import FALLBACK_REASONS, present_obstacles
from occlusion_ibvs_env.config_tools import (
    ConfigError,
    check_field_types,
    load_yaml_mapping,
    located_in,
    mapping_with_str_keys,
)

CONTROLLERS = ("ibvs", "mpc", "ppo")
#: Slack (normalized^2 / s) below which a certificate counts as held; float32 observations
#: alone move an active certificate by ~1e-8, while gamma h is of order 1e-2 here.
CERTIFICATE_TOL = 1e-6
#: Norm (action units: the twist divided by ``twist_scale`` component-wise, so 1 is a full-scale
#: axis) below which an executed twist counts as standing still for ``stalled_steps``. At the
#: default limits 0.01 is 2.5 mm/s or 6 mrad/s, which moves a feature of the 0.5 m target by
#: about 4-5 px/s (``f v / Z`` or ``f w``, ``f = 800``): under 0.1 px per 20 ms step.
STALL_TWIST_NORM = 0.01
SUMMARY_KEYS = (
    "episodes", "success_rate", "reached_rate", "time_in_goal_mean", "stalled_steps", "stalled_step_fraction",
    "occlusion_episodes",
    "occluded_step_fraction", "out_of_view_episodes",
    "min_distance_px_min", "min_distance_px_mean", "min_distance_px_var", "final_error_px_mean",
    "steps_to_success_mean", "intervention_rate", "infeasible_steps", "filter_time_us_median", "filter_time_us_p99",
    "controller_time_us_median", "controller_fallbacks", "controller_fallback_counts",
    "arm_collision_episodes", "joint_limit_hit_steps", "twist_clamped_steps", "min_clearance_m_min",
    "collision_active_steps",
)
#: ``episodes.csv`` columns of the controller's fallback steps: the total, then one per reason.
FALLBACK_FIELDS = ("fallbacks",) + tuple(f"fallback_{r}" for r in FALLBACK_REASONS)
EPISODE_FIELDS = (
    "episode", "seed", "steps", "success", "reached", "time_in_goal", "stalled_steps", "steps_to_success",
    "final_error_px", "occluded_steps",
    "any_occlusion", "out_of_view", "failure", "dis_min_px", "dis_mean_px", "dis_var_px", "interventions",
    "infeasible_steps", "cert_pairs", "cert_violations", "cert_pairs_active", "cert_violations_active", "return",
    "filter_time_us_median", "controller_time_us_median", "wall_time_s",
    "arm_collision", "joint_limit_hit_steps", "twist_clamped_steps", "min_clearance_m", "collision_active_steps",
) + FALLBACK_FIELDS


@dataclass(frozen=True)
class EvalConfig:
    """Settings of an evaluation run.

    ``controller`` is ``"ibvs"``, ``"mpc"`` or ``"ppo:PATH"``; ``controller_params`` go to
    its ``from_env``. ``shield`` is ``"none"`` or a ``safety.FILTER_MODES`` name;
    ``shield_params`` go to ``safety.PrCBCSafetyWrapper``. ``env_config`` is a YAML path
    (relative paths resolve against the working directory) and ``env_overrides`` replace
    its fields. Episode ``i`` resets with ``seed + i`` and, when ``reset_options`` is a
    non-empty list, with ``reset_options[i % len(reset_options)]``. ``workers``: processes
    (``0`` = all cores). ``max_steps`` overrides the env's episode length when set.
    ``hold_steps``: the held-success window, the last ``hold_steps`` steps of an episode
    (module docstring; an episode shorter than that must hold the goal at all its steps).
    ``env_id``: the registered scene (:func:`scene_ids`). ``env_config`` and then
    ``env_overrides`` apply on top of that scene's defaults; ``env_config=None`` (the
    default) runs the scene as registered. ``configs/env/default.yaml`` restates
    ``OcclusionIBVS-v0``'s defaults, so with another scene it would undo the scene's settings.
    """

    episodes: int = 50
    seed: int = 0
    controller: str = "mpc"
    controller_params: dict = field(default_factory=dict)
    shield: str = "prcbc"
    shield_params: dict = field(default_factory=dict)
    env_config: str | None = None
    env_overrides: dict = field(default_factory=dict)
    reset_options: list = field(default_factory=list)
    workers: int = 1
    max_steps: int | None = None
    hold_steps: int = 50
    plot_episode: int = 0
    early_step: int = 11
    name: str = ""
    env_id: str = "OcclusionIBVS-v0"
    space: str = "camera"

    def __post_init__(self):
        def bad(name, why):
            raise ConfigError(f"EvalConfig.{name} = {getattr(self, name)!r} is invalid: {why}", field=name)

        check_field_types(self)
        check_integer_fields(self, positive=("episodes", "hold_steps"), nonnegative=("seed", "workers", "plot_episode",
                                                                      "early_step"))
        if self.max_steps is not None and self.max_steps <= 0:
            bad("max_steps", "must be a positive integer or null")
        kind = self.controller.split(":", 1)[0]
        if kind not in CONTROLLERS:
            bad("controller", "must be one of 'ibvs', 'mpc', 'ppo:PATH'")
        if kind == "ppo" and not self.controller.split(":", 1)[1:]:
            bad("controller", "ppo needs a model path, as 'ppo:PATH'")
        if self.env_id not in scene_ids():
            bad("env_id", f"must be one of {list(scene_ids())}")
        from safety import FILTER_MODES

        if self.shield not in FILTER_MODES:
            bad("shield", f"must be one of {list(FILTER_MODES)}")
        if self.space not in ("camera", "joint"):
            bad("space", "must be 'camera' or 'joint' (joint: the env in action_space='joint_velocity' behind "
                         "PrCBCSafetyWrapper(space='joint'))")
        for name in ("controller_params", "shield_params", "env_overrides"):
            if not isinstance(getattr(self, name), dict):
                bad(name, "must be a mapping")
        if not all(isinstance(o, dict) for o in self.reset_options):
            bad("reset_options", "must be a list of mappings")
        from occlusion_ibvs_env.config import RESET_OPTIONS

        unknown = sorted({str(k) for o in self.reset_options for k in o} - set(RESET_OPTIONS))
        if unknown:
            bad("reset_options", f"unknown option(s) {unknown}; valid: {list(RESET_OPTIONS)}")

    @classmethod
    def from_yaml(cls, path: str | Path, **overrides) -> "EvalConfig":
        """Load ``path``; keyword ``overrides`` that are not ``None`` replace its keys."""
        return config_from_yaml(cls, path, "eval", overrides)

    @classmethod
    def from_dict(cls, data: dict) -> "EvalConfig":
        return dataclass_from_dict(cls, data)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def label(self) -> str:
        """``name``, or ``<controller>+<shield>`` when no name is set."""
        return self.name or f"{self.controller}+{self.shield}"


def scene_ids() -> tuple[str, ...]:
    """The env ids an :class:`EvalConfig` may name: ``occlusion_ibvs_env.SCENE_IDS`` (the
    registered scenes, in their documented order), or, in a version of the env package
    without it, every registered Gymnasium id starting with ``OcclusionIBVS``."""
    import gymnasium as gym

    import occlusion_ibvs_env

    ids = getattr(occlusion_ibvs_env, "SCENE_IDS", None)
    if ids is not None:
        return tuple(ids)
    return tuple(sorted(k for k in gym.registry if k.startswith("OcclusionIBVS")))


def check_integer_fields(cfg, positive=(), nonnegative=()) -> None:
    """Raise :class:`ConfigError` naming the first field of ``cfg`` that is not a positive
    (resp. non-negative) integer; booleans do not count as integers."""
    for names, ok, why in ((positive, lambda v: v > 0, "a positive integer"),
                           (nonnegative, lambda v: v >= 0, "an integer >= 0")):
        for name in names:
            v = getattr(cfg, name)
            if not isinstance(v, int) or isinstance(v, bool) or not ok(v):
                raise ConfigError(f"{type(cfg).__name__}.{name} = {v!r} is invalid: must be {why}", field=name)


def load_yaml_overrides(path: str | Path, kind: str, overrides: dict) -> dict:
    """The mapping in the YAML file ``path``, updated with the non-``None`` ``overrides``.

    The file is read by the project's strict loader
    (:func:`occlusion_ibvs_env.config_tools.load_yaml_mapping`).

    Raises:
        ConfigError: one line naming the file (and the line) if the file is missing,
            unreadable, binary, not valid YAML, holds a duplicate key or is not a mapping.
    """
    data, _ = load_yaml_mapping(path, kind)
    return {**data, **_given(overrides)}


def config_from_yaml(cls, path: str | Path, kind: str, overrides: dict):
    """``cls`` built from the YAML file ``path`` and the non-``None`` ``overrides``.

    Like ``dataclass_from_dict(cls, load_yaml_overrides(path, kind, overrides))``, but an
    invalid field names the file and the line of its key (unless an override set it).

    Raises:
        ConfigError: for a bad file (see :func:`load_yaml_overrides`), an unknown key or an
            invalid value.
    """
    data, lines = load_yaml_mapping(path, kind)
    given = _given(overrides)
    with located_in(path, kind, lines, overridden=given):
        return dataclass_from_dict(cls, {**data, **given})


def _given(overrides: dict) -> dict:
    return {k: v for k, v in overrides.items() if v is not None}


def dataclass_from_dict(cls, data: dict):
    """``cls(**data)``, refusing keys that are not fields of ``cls`` with a message naming them."""
    data = mapping_with_str_keys(data, f"{cls.__name__} values")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} key(s) {unknown}; valid keys are {sorted(names)}",
                          field=unknown[0])
    return cls(**data)


# ---------------------------------------------------------------------- building blocks
def make_env(cfg: EvalConfig, render_mode: str | None = None):
    """The env ``cfg.env_id`` of ``cfg``, wrapped in the shield unless ``cfg.shield == "none"``."""
    import gymnasium as gym

    import occlusion_ibvs_env  # noqa: F401

    overrides = dict(cfg.env_overrides)
    if cfg.max_steps is not None:
        overrides["max_steps"] = cfg.max_steps
    if cfg.space == "joint":
        overrides["action_space"] = "joint_velocity"
    env = gym.make(cfg.env_id, config=cfg.env_config, render_mode=render_mode, **overrides)
    if cfg.shield != "none" or cfg.space == "joint":
        from safety import PrCBCSafetyWrapper

        params = dict(cfg.shield_params)
        if cfg.space == "joint":  # (shield "none": the twist mapped to joint rates by least squares, rate box only)
            params["space"] = "joint"
        env = PrCBCSafetyWrapper(env, mode=cfg.shield, **params)
    return env


def make_controller(cfg: EvalConfig, env):
    """The controller named by ``cfg.controller``, built for ``env``.

    Raises:
        agents.policy.ObservationSpaceError: (a :class:`agents.errors.UserError`) for a PPO
            model trained on another observation layout than ``env``'s.
    """
    kind, _, path = cfg.controller.partition(":")
    if kind == "ibvs":
        from agents.ibvs import IBVSController

        return IBVSController.from_env(env, **cfg.controller_params)
    if kind == "mpc":
        from agents.mpc import MPCController

        return MPCController.from_env(env, **cfg.controller_params)
    from agents.policy import load_policy

    policy = load_policy(path, **cfg.controller_params)
    policy.check_observation_space(env.observation_space)  # another n or M: ObservationSpaceError, a UserError
    return policy


def run_episode(cfg: EvalConfig, index: int, record: bool = False) -> dict[str, Any]:
    """Run episode ``index`` of ``cfg``; returns its CSV row, and the trace when ``record``."""
    env = make_env(cfg)
    controller = make_controller(cfg, env)
    seed = cfg.seed + index
    options = cfg.reset_options[index % len(cfg.reset_options)] if cfg.reset_options else None
    t_start = time.perf_counter()
    obs, info = env.reset(seed=seed, options=options)
    if hasattr(controller, "reset"):
        controller.reset()
    fallbacks_before = controller_fallback_counts(controller)
    dis, ctrl_t, filt_t, trace, in_goal, stall = [], [], [], [], [], []
    twist_scale = np.asarray(env.unwrapped.twist_scale, dtype=float)
    occluded_steps = interventions = infeasible = 0
    arm_collision = False
    limit_hits = clamped_steps = collision_active = 0
    min_clearance = float(info.get("min_clearance_m", math.inf))
    total_reward = 0.0
    out_of_view = False
    if record:
        trace.append(_trace_row(env, obs, info))
    shield_filter = getattr(env, "filter", None) if cfg.shield != "none" else None
    cert_pairs = cert_viol = cert_pairs_active = cert_viol_active = 0
    step = 0
    while True:
        t0 = time.perf_counter()
        action = controller.act(obs)
        ctrl_t.append(time.perf_counter() - t0)
        rows = true_certificate_rows(env, obs, info, shield_filter) if shield_filter is not None else None
        obs, reward, terminated, truncated, info = env.step(action)
        if rows is not None:
            G, g = rows
            violated = int(np.count_nonzero(G @ np.asarray(info["safety"]["twist"]) < g - CERTIFICATE_TOL))
            cert_pairs += len(g)
            cert_viol += violated
            if info["safety"]["intervened"]:
                cert_pairs_active += len(g)
                cert_viol_active += violated
        step += 1
        total_reward += float(reward)
        occluded_steps += int(np.any(info["occluded"]))
        arm_collision |= bool(info.get("collision", False))
        limit_hits += int(bool(info.get("joint_limit_hit", False)))
        clamped_steps += int(bool(info.get("twist_clamped", False)))
        min_clearance = min(min_clearance, float(info.get("min_clearance_m", math.inf)))
        out_of_view |= bool(info["out_of_view"])
        if math.isfinite(info["min_distance_px"]):
            dis.append(info["min_distance_px"])
        in_goal.append(bool(info["is_success"]))
        shield = info.get("safety")
        stall.append(shield is not None and bool(shield["intervened"]) and float(
            np.linalg.norm(np.asarray(info["executed_twist"], float) / twist_scale)) < STALL_TWIST_NORM)
        if shield is not None:
            interventions += int(shield["intervened"])
            infeasible += int(not shield["feasible"])
            filt_t.append(shield["solve_time_s"])
            collision_active += int("collision" in shield.get("active", ()))
        if record:
            trace.append(_trace_row(env, obs, info))
        if terminated or truncated:
            break
    env.close()
    fallbacks = {r: k - fallbacks_before[r] for r, k in controller_fallback_counts(controller).items()}
    dis_arr = np.asarray(dis)
    live = liveness_metrics(in_goal, stall, cfg.hold_steps,
                            ended_on_success=bool(terminated and info["is_success"] and not info["failure"]))
    steps_to_success = live["first_goal_step"]
    row = {
        "episode": index,
        "seed": seed,
        "steps": step,
        "success": live["success"],
        "reached": live["reached"],
        "time_in_goal": live["time_in_goal"] if live["time_in_goal"] is not None else "",
        "stalled_steps": live["stalled_steps"],
        "steps_to_success": steps_to_success if steps_to_success is not None else "",
        "final_error_px": float(info["feature_error_px"]),
        "occluded_steps": occluded_steps,
        "any_occlusion": occluded_steps > 0,
        "out_of_view": out_of_view,
        "failure": info["failure"],
        "dis_min_px": float(dis_arr.min()) if dis_arr.size else math.inf,
        "dis_mean_px": float(dis_arr.mean()) if dis_arr.size else math.inf,
        "dis_var_px": float(dis_arr.var()) if dis_arr.size else 0.0,
        "interventions": interventions,
        "infeasible_steps": infeasible,
        "cert_pairs": cert_pairs,
        "cert_violations": cert_viol,
        "cert_pairs_active": cert_pairs_active,
        "cert_violations_active": cert_viol_active,
        "arm_collision": arm_collision,
        "joint_limit_hit_steps": limit_hits,
        "twist_clamped_steps": clamped_steps,
        "min_clearance_m": min_clearance,
        "collision_active_steps": collision_active,
        "return": total_reward,
        "filter_time_us_median": float(np.median(filt_t) * 1e6) if filt_t else "",
        "controller_time_us_median": float(np.median(ctrl_t) * 1e6),
        "wall_time_s": time.perf_counter() - t_start,
        "fallbacks": sum(fallbacks.values()),
        **{f"fallback_{r}": k for r, k in fallbacks.items()},
    }
    # pooled statistics travel beside the row, not in the CSV
    extras = {"dis": dis_arr, "controller_times": np.asarray(ctrl_t), "filter_times": np.asarray(filt_t)}
    return {"row": row, "extras": extras, "trace": _stack_trace(trace) if record else None}


def controller_fallback_counts(controller) -> dict[str, int]:
    """``{reason: count}`` over :data:`FALLBACK_REASONS` of ``controller``'s fallback steps so far.

    Adds the counts of a residual policy's base law (``controller.residual_base``); a
    controller without ``fallback_counts`` (a plain PPO policy) counts zero.

    Raises:
        ValueError: if a counter holds a reason outside :data:`FALLBACK_REASONS`.
    """
    total = dict.fromkeys(FALLBACK_REASONS, 0)
    for c in (controller, getattr(controller, "residual_base", None)):
        for reason, k in (getattr(c, "fallback_counts", None) or {}).items():
            if reason not in total:
                raise ValueError(f"controller {c!r} counted the undocumented fallback reason {reason!r}")
            total[reason] += int(k)
    return total


def liveness_metrics(in_goal, stalled_candidates, hold_steps: int, ended_on_success: bool = False) -> dict[str, Any]:
    """The liveness metrics of one episode from its per-step flags (module docstring).

    Args:
        in_goal: ``(T,)`` bools, step ``t`` (after the ``t+1``-th action) is in the goal
            (``info["is_success"]``: true error at most the threshold, no failure).
        stalled_candidates: ``(T,)`` bools, the shield intervened at that step and the
            executed twist was below :data:`STALL_TWIST_NORM`.
        hold_steps: the held-success window (positive).
        ended_on_success: the env terminated the episode because the goal was reached
            (``terminate_on_success``): then reaching is holding.

    Returns:
        ``reached`` (bool), ``success`` (held success, bool), ``time_in_goal`` (float in
        [0, 1], ``None`` when never reached), ``stalled_steps`` (int, stalled-candidate
        steps that are not in the goal), ``first_goal_step`` (1-based, ``None`` if never).

    Raises:
        ValueError: if the two traces differ in length or ``hold_steps`` is not positive.
    """
    goal = np.asarray(in_goal, dtype=bool).reshape(-1)
    stall = np.asarray(stalled_candidates, dtype=bool).reshape(-1)
    if goal.shape != stall.shape:
        raise ValueError(f"in_goal and stalled_candidates differ in length ({goal.size} vs {stall.size})")
    if isinstance(hold_steps, bool) or not isinstance(hold_steps, (int, np.integer)) or hold_steps <= 0:
        raise ValueError(f"hold_steps must be a positive integer, got {hold_steps!r}")
    hits = np.flatnonzero(goal)
    reached = hits.size > 0
    held = bool(goal.size > 0 and goal[-int(hold_steps):].all())
    return {
        "reached": bool(reached),
        "success": held or bool(ended_on_success and reached and goal[-1]),
        "time_in_goal": float(goal[hits[0]:].mean()) if reached else None,
        "stalled_steps": int(np.count_nonzero(stall & ~goal)),
        "first_goal_step": int(hits[0]) + 1 if reached else None,
    }


def true_certificate_rows(env, obs, info, shield_filter):
    """The shield's certificate rows ``G V >= g`` evaluated at the *true* state (or ``None``).

    Same barrier model as the shield (``gamma``, radius model, drift), but with the
    noise-free features and obstacle centres from ``info`` and, for the drift, each
    obstacle's true image motion. One row per (present obstacle, feature) pair, stacked
    obstacle-major like the shield's (row ``k m + i`` is the ``k``-th *present* obstacle and
    feature ``i``); slots behind the camera or absent (:func:`agents.base.present_obstacles`)
    have no rows, and with none present the result is ``None``. A row violated by the
    executed twist is a violation of the chance constraint the PrCBC modes promise to keep
    with probability ``>= sigma``. Where the env reports estimates in the observation
    (``features_from="image"``: PnP depths, the cone fit's depth and radius; an estimated
    drift) the truth is taken from ``info`` (``true_feature_depths``,
    ``true_obstacle_depths``, ``true_obstacle_radii``, ``true_obstacle_drifts``).
    """
    from safety import ImageState, cbc_rows
    from safety.wrapper import env_obstacle_drifts

    # image features (and estimated drifts): the observation's depths, radii and drifts are
    # estimates; the truth is in info (true_feature_depths, true_obstacle_*), so use it there
    Z_o = np.asarray(info.get("true_obstacle_depths", obs["obstacle_depth"]), float).reshape(-1)
    R_n = np.asarray(info.get("true_obstacle_radii", obs["obstacle_radius"]), float).reshape(-1)
    present = (Z_o > 0.0) & (R_n > 0.0) if "true_obstacle_depths" in info else present_obstacles(obs)
    if not present.any():
        return None
    depths = np.asarray(info.get("true_feature_depths", obs["feature_depths"]), float)
    centers = true_obstacle_centers(info, Z_o.size)
    drift_v = drift_r = None
    if shield_filter.obstacle_drift:
        if "true_obstacle_drifts" in info:
            true_drift = np.asarray(info["true_obstacle_drifts"], float).reshape(Z_o.size, 3)
            drift_v, drift_r = true_drift[:, :2], true_drift[:, 2]
        else:
            drift_v, drift_r = env_obstacle_drifts(env, Z_o.size)
        drift_v, drift_r = drift_v[present], drift_r[present]
    state = ImageState(features=np.asarray(info["true_features"], float).reshape(-1, 2),
                       depths=depths, obstacle_center=centers[present],
                       obstacle_depth=Z_o[present], obstacle_radius=R_n[present] * Z_o[present],
                       obstacle_image_velocity=drift_v, obstacle_radius_rate=drift_r)
    return cbc_rows(state, shield_filter.gamma, shield_filter.radius_model, drift=shield_filter.obstacle_drift)


def true_obstacle_centers(info, n_obstacles: int) -> np.ndarray:
    """``(M, 2)`` true obstacle centres from ``info`` (``true_obstacle_centers``, or the
    one-obstacle ``true_obstacle_center`` of an env that predates it).

    Raises:
        ValueError: if ``info`` holds another number of centres than ``n_obstacles``.
    """
    if "true_obstacle_centers" in info:
        centers = np.asarray(info["true_obstacle_centers"], float).reshape(-1, 2)
    else:
        centers = np.asarray(info["true_obstacle_center"], float).reshape(1, 2)
    if centers.shape[0] != n_obstacles:
        raise ValueError(f"info holds {centers.shape[0]} true obstacle centres but the observation has "
                         f"{n_obstacles} obstacle slots")
    return centers


def _trace_row(env, obs, info) -> dict:
    """One step of the recorded trace; ``M`` obstacle slots (absent: centre (10, 10), radius 0).

    Keys: ``true_features`` (2n,), ``features`` (2n,), ``desired_features`` (2n,),
    ``obstacle_center`` (M, 2) true centres, ``obstacle_radius`` (M,) ``R / Z_o``,
    ``obstacle_depth`` (M,), ``min_distance_px``, ``feature_error_px``, ``occluded`` (n,)
    (by any sphere), ``occluded_pairs`` (n, M), ``collision`` (the sphere touches the arm:
    ``info["collision"]``, False where the env has no arm ground truth) and
    ``min_clearance_m`` (``inf`` there).
    """
    depth = np.asarray(obs["obstacle_depth"], float).reshape(-1)
    occluded = np.asarray(info["occluded"], bool).copy()
    pairs = info.get("occluded_pairs")
    pairs = occluded[:, None].copy() if pairs is None else np.asarray(pairs, bool).reshape(occluded.size, -1).copy()
    return {
        "true_features": np.asarray(info["true_features"], float).copy(),
        "features": np.asarray(obs["features"], float).copy(),
        "desired_features": np.asarray(obs["desired_features"], float).copy(),
        "obstacle_center": true_obstacle_centers(info, depth.size).copy(),
        "obstacle_radius": np.asarray(obs["obstacle_radius"], float).reshape(-1).copy(),
        "obstacle_depth": depth.copy(),
        "min_distance_px": float(info["min_distance_px"]),
        "feature_error_px": float(info["feature_error_px"]),
        "occluded": occluded,
        "occluded_pairs": pairs,
        "collision": bool(info.get("collision", False)),
        "min_clearance_m": float(info.get("min_clearance_m", math.inf)),
    }


def _stack_trace(rows: list[dict]) -> dict[str, np.ndarray]:
    """The trace rows stacked along a leading step axis (``obstacle_center`` (T, M, 2), ...)."""
    return {k: np.asarray([r[k] for r in rows]) for k in rows[0]}


def summarize(rows: list[dict], extras: list[dict]) -> dict[str, Any]:
    """The summary of finished episodes (see the module docstring for the definitions)."""
    n = len(rows)
    steps = sum(r["steps"] for r in rows)
    dis = np.concatenate([e["dis"] for e in extras]) if extras else np.zeros(0)
    ctrl = np.concatenate([e["controller_times"] for e in extras]) if extras else np.zeros(0)
    filt = np.concatenate([e["filter_times"] for e in extras]) if extras else np.zeros(0)
    succ = [r["steps_to_success"] for r in rows if _reached(r)]
    tig = [float(r["time_in_goal"]) for r in rows if _reached(r) and r.get("time_in_goal", "") != ""]
    return {
        "episodes": n,
        "success_rate": sum(r["success"] for r in rows) / n if n else 0.0,
        "reached_rate": sum(_reached(r) for r in rows) / n if n else 0.0,
        "time_in_goal_mean": float(np.mean(tig)) if tig else None,
        "stalled_steps": int(sum(r.get("stalled_steps", 0) for r in rows)),
        "stalled_step_fraction": sum(r.get("stalled_steps", 0) for r in rows) / steps if steps else 0.0,
        "occlusion_episodes": int(sum(r["any_occlusion"] for r in rows)),
        "occluded_step_fraction": sum(r["occluded_steps"] for r in rows) / steps if steps else 0.0,
        "out_of_view_episodes": int(sum(r["out_of_view"] for r in rows)),
        "min_distance_px_min": float(dis.min()) if dis.size else None,
        "min_distance_px_mean": float(dis.mean()) if dis.size else None,
        "min_distance_px_var": float(dis.var()) if dis.size else None,
        "final_error_px_mean": float(np.mean([r["final_error_px"] for r in rows])) if n else None,
        "steps_to_success_mean": float(np.mean(succ)) if succ else None,
        "intervention_rate": sum(r["interventions"] for r in rows) / steps if steps else 0.0,
        "infeasible_steps": int(sum(r["infeasible_steps"] for r in rows)),
        "certificate_violation_rate": _ratio(rows, "cert_violations", "cert_pairs"),
        "certificate_violation_rate_active": _ratio(rows, "cert_violations_active", "cert_pairs_active"),
        "filter_time_us_median": float(np.median(filt) * 1e6) if filt.size else None,
        "filter_time_us_p99": float(np.percentile(filt, 99) * 1e6) if filt.size else None,
        "controller_time_us_median": float(np.median(ctrl) * 1e6) if ctrl.size else None,
        "controller_fallbacks": int(sum(r.get("fallbacks", 0) for r in rows)),
        "controller_fallback_counts": {reason: int(sum(r.get(f"fallback_{reason}", 0) for r in rows))
                                       for reason in FALLBACK_REASONS},
        "arm_collision_episodes": int(sum(bool(r.get("arm_collision", False)) for r in rows)),
        "joint_limit_hit_steps": int(sum(int(r.get("joint_limit_hit_steps", 0) or 0) for r in rows)),
        "twist_clamped_steps": int(sum(int(r.get("twist_clamped_steps", 0) or 0) for r in rows)),
        "min_clearance_m_min": _min_clearance(rows),
        "collision_active_steps": int(sum(int(r.get("collision_active_steps", 0) or 0) for r in rows)),
        "total_steps": int(steps),
    }


def _min_clearance(rows) -> float | None:
    """The smallest finite per-episode ``min_clearance_m`` (rows from before the column: left out)."""
    vals = [float(r["min_clearance_m"]) for r in rows if r.get("min_clearance_m", "") not in ("", None)]
    vals = [v for v in vals if math.isfinite(v)]
    return min(vals) if vals else None


def _reached(row) -> bool:
    """``row["reached"]``; rows written before that column existed: a first goal step."""
    if "reached" in row:
        return bool(row["reached"])
    return row.get("steps_to_success", "") not in ("", None)


def _ratio(rows, num, den):
    d = sum(r.get(den, 0) for r in rows)
    return sum(r.get(num, 0) for r in rows) / d if d else None


def _episode_job(args):
    cfg_dict, index, record = args
    return run_episode(EvalConfig(**cfg_dict), index, record)


def run_evaluation(cfg: EvalConfig, out_dir: str | Path, *, command_line: str | None = None,
                   progress: bool = True, plots: bool = True, backend=None) -> dict[str, Any]:
    """Run all episodes of ``cfg``, write the run folder, return the summary.

    ``backend``: an entered :mod:`agents.backends` backend to run the episodes on (a
    suite's shared local pool, or Ray); ``None`` runs them on ``cfg.workers`` local
    processes. The results do not depend on it: episodes are consumed in index order.

    On Ctrl-C (``KeyboardInterrupt``) the workers are ended, ``summary.json`` is written
    over the finished episodes with ``"partial": true`` (``episodes_planned`` says how many
    were asked for), and :class:`agents.errors.RunInterrupted` is raised.
    """
    from tqdm.auto import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    (out / "command.txt").write_text((command_line or " ".join(sys.argv)) + "\n")
    workers = cfg.workers or os.cpu_count() or 1
    workers = max(1, min(workers, cfg.episodes))
    jobs = [(cfg.to_dict(), i, i == cfg.plot_episode) for i in range(cfg.episodes)]
    rows, extras, trace = [], [], None
    interrupted = False
    with open(out / "episodes.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=EPISODE_FIELDS)
        writer.writeheader()
        fh.flush()
        bar = tqdm(total=cfg.episodes, desc=cfg.label, disable=not progress, unit="ep")

        def consume(result):
            nonlocal trace
            writer.writerow(result["row"])
            fh.flush()
            rows.append(result["row"])
            extras.append(result["extras"])
            if result["trace"] is not None:
                trace = result["trace"]
            bar.update(1)
            bar.set_postfix(occl=sum(r["any_occlusion"] for r in rows), succ=sum(r["success"] for r in rows))

        try:
            _run_jobs(jobs, workers, consume, backend)
        except KeyboardInterrupt:
            interrupted = True
        bar.close()
    order = np.argsort([r["episode"] for r in rows])
    rows = [rows[i] for i in order]
    extras = [extras[i] for i in order]
    summary = summarize(rows, extras)
    summary["partial"] = interrupted
    summary["episodes_planned"] = cfg.episodes
    summary["config"] = cfg.to_dict()
    (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2))
    if interrupted:
        from agents.errors import RunInterrupted

        raise RunInterrupted(f"{len(rows)} of {cfg.episodes} episodes finished; partial summary (\"partial\": true) "
                             f"in {out / 'summary.json'}", summary)
    if trace is not None:
        np.savez_compressed(out / "trace_episode.npz", **trace)
        if plots:
            from agents.plots import plot_episode

            env = make_env(cfg)
            ctx, dt = env.unwrapped.safety_context(), env.unwrapped.config.dt
            env.close()
            plot_episode(trace, out, ctx, early_step=cfg.early_step, title=cfg.label, dt=dt)
    return summary


def _run_jobs(jobs: list, workers: int, consume, backend=None) -> None:
    """``consume(_episode_job(job))`` for every job, in job order.

    On ``backend`` (an entered :mod:`agents.backends` backend: a suite's shared process pool
    or Ray) when given, else on a :class:`agents.backends.LocalPool` of ``workers``
    processes started for these jobs alone (workers die with this process, even when it is
    killed, and are killed at once on any exception here, Ctrl-C included).
    """
    if backend is not None:
        backend.run(_episode_job, jobs, consume)
        return
    from agents.backends import LocalPool

    with LocalPool(workers) as pool:
        pool.run(_episode_job, jobs, consume)


def fmt(v) -> str:
    """Compact cell text for result tables (``-`` for missing values)."""
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def markdown_table(rows: dict[str, dict], keys, first: str = "run") -> list[str]:
    """Lines of a Markdown table: one row per ``rows`` entry, one column per key."""
    lines = [f"| {first} | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for label, vals in rows.items():
        lines.append(f"| {label} | " + " | ".join(fmt(vals.get(k)) for k in keys) + " |")
    return lines


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else (None if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj
