"""The benchmark leaderboard: every controller behind every shield on every scene.

``python evaluate.py --suite benchmark --out DIR`` runs the grid of :func:`benchmark_cells`:

* controllers (:data:`BENCHMARK_CONTROLLERS`): classical IBVS, the MPC expert, MPC-CBF
  (the MPC with the occlusion certificates in its horizon, parameters from
  ``configs/eval/mpc_cbf_prcbc.yaml``) and the shipped PPO policy (:data:`PPO_MODEL`);
* shields (:data:`BENCHMARK_SHIELDS`): none, ``cbc``, ``prcbc``, ``prcbc_tight`` and
  ``prcbc_robust``, each with the wrapper's defaults, plus ``prcbc_paper``, the paper-exact
  PrCBC (the shield of ``configs/paper/prcbc_50_trials.yaml``: no FoV barriers, disc
  radius, no obstacle drift, gamma 3, sigma 0.9);
* scenes: every id of :func:`agents.evaluation.scene_ids` (``occlusion_ibvs_env.SCENE_IDS``),
  each with its own defaults (``env_config: null``).

Each cell runs :data:`BENCHMARK_EPISODES` seeded episodes (seeds ``0..49``, the same in
every cell) into ``DIR/<scene>/<controller>+<shield>/`` (the usual run folder), then
``DIR/leaderboard.json`` and ``DIR/leaderboard.md`` (:mod:`agents.leaderboard`) and one
figure per scene. ``--quick`` runs :data:`QUICK_EPISODES` full-length episodes per cell:
the same grid at CI size, and the measured per-episode cost of every cell, from which the
full grid's wall time is estimated (:func:`agents.leaderboard.estimate_wall_time`).

A cell that cannot run is listed with status ``"n/a"`` and the reason (the PPO policy on a
scene whose observation shapes differ from the ones it was trained on); a cell that raised
is listed as ``"failed"`` with the error, and the grid goes on. With ``resume`` a cell whose
folder already holds a complete ``summary.json`` of the same config (the ``workers`` count
aside) is read back instead of run again, so an interrupted grid continues where it stopped;
the leaderboard records the git commit it ran at, and resuming a folder of another commit is
refused (:func:`check_resumable`), since its cells would pass for results of this code.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents.errors import ConfigError
from agents.evaluation import EvalConfig, _jsonable, load_yaml_overrides, run_evaluation, scene_ids

ROOT = Path(__file__).resolve().parents[1]
BENCHMARK_CONTROLLERS = ("ibvs", "mpc", "mpc_cbf", "ppo")
BENCHMARK_SHIELDS = ("none", "cbc", "prcbc", "prcbc_tight", "prcbc_robust", "prcbc_paper")
#: The shipped PPO policy (trained behind PrCBC on ``OcclusionIBVS-v0``), relative to the repository
#: root: the benchmark runs from there (``evaluate.py`` and, on a cluster, Ray's shipped ``working_dir``).
PPO_MODEL = "models/ppo_prcbc.zip"
#: Source of the MPC-CBF controller and of the paper-exact PrCBC shield.
MPC_CBF_CONFIG = "configs/eval/mpc_cbf_prcbc.yaml"
PAPER_SHIELD_CONFIG = "configs/paper/prcbc_50_trials.yaml"
BENCHMARK_EPISODES = 50
QUICK_EPISODES = 2
#: The summary keys each leaderboard cell keeps (``agents.evaluation`` defines them).
CELL_KEYS = ("episodes", "success_rate", "reached_rate", "occlusion_episodes", "out_of_view_episodes",
             "final_error_px_mean", "time_in_goal_mean", "stalled_steps", "stalled_step_fraction",
             "steps_to_success_mean", "intervention_rate", "infeasible_steps", "certificate_violation_rate",
             "certificate_violation_rate_active", "filter_time_us_median", "filter_time_us_p99",
             "min_distance_px_min", "controller_fallbacks", "total_steps", "arm_collision_episodes")


@dataclass(frozen=True)
class Cell:
    """One leaderboard cell: a controller behind a shield on a scene, as an :class:`EvalConfig`."""

    scene: str
    controller: str
    shield: str
    config: EvalConfig

    @property
    def key(self) -> str:
        """``<scene>/<controller>+<shield>``: the cell's folder under the suite folder."""
        return f"{self.scene}/{self.controller}+{self.shield}"


def controller_spec(name: str) -> tuple[str, dict]:
    """``(EvalConfig.controller, EvalConfig.controller_params)`` of benchmark controller ``name``.

    Raises:
        ConfigError: for a name outside :data:`BENCHMARK_CONTROLLERS`.
    """
    if name == "ibvs":
        return "ibvs", {}
    if name == "mpc":
        return "mpc", {}
    if name == "mpc_cbf":
        data = load_yaml_overrides(ROOT / MPC_CBF_CONFIG, "eval", {})
        return data["controller"], dict(data.get("controller_params") or {})
    if name == "ppo":
        return f"ppo:{PPO_MODEL}", {}
    raise ConfigError(f"unknown benchmark controller {name!r}; available: {list(BENCHMARK_CONTROLLERS)}")


def shield_spec(name: str) -> tuple[str, dict]:
    """``(EvalConfig.shield, EvalConfig.shield_params)`` of benchmark shield ``name``.

    Raises:
        ConfigError: for a name outside :data:`BENCHMARK_SHIELDS`.
    """
    if name == "prcbc_paper":
        data = load_yaml_overrides(ROOT / PAPER_SHIELD_CONFIG, "eval", {})
        return data["shield"], dict(data.get("shield_params") or {})
    if name in BENCHMARK_SHIELDS:
        return name, {}
    raise ConfigError(f"unknown benchmark shield {name!r}; available: {list(BENCHMARK_SHIELDS)}")


def _pick(given, default, what: str) -> tuple[str, ...]:
    values = tuple(default if given is None else given)
    unknown = [v for v in values if v not in default]
    if unknown or not values:
        raise ConfigError(f"benchmark {what} {list(values)} invalid: choose from {list(default)}")
    return values


def benchmark_cells(*, episodes: int = BENCHMARK_EPISODES, seed: int = 0, workers: int = 1,
                    max_steps: int | None = None, hold_steps: int = 50, scenes=None, controllers=None,
                    shields=None) -> list[Cell]:
    """The grid, scene-major then controller then shield; every cell shares the seeds.

    ``scenes``, ``controllers``, ``shields`` restrict the grid (default: all of
    :func:`scene_ids`, :data:`BENCHMARK_CONTROLLERS`, :data:`BENCHMARK_SHIELDS`).

    Raises:
        ConfigError: for an unknown scene, controller or shield, or an invalid setting.
    """
    scenes = _pick(scenes, scene_ids(), "scenes")
    controllers = _pick(controllers, BENCHMARK_CONTROLLERS, "controllers")
    shields = _pick(shields, BENCHMARK_SHIELDS, "shields")
    cells = []
    for scene in scenes:
        for ctrl in controllers:
            controller, controller_params = controller_spec(ctrl)
            for sh in shields:
                shield, shield_params = shield_spec(sh)
                cfg = EvalConfig(name=f"{scene}/{ctrl}+{sh}", env_id=scene, env_config=None, episodes=episodes,
                                 seed=seed, controller=controller, controller_params=controller_params,
                                 shield=shield, shield_params=shield_params, workers=workers, max_steps=max_steps,
                                 hold_steps=hold_steps)
                cells.append(Cell(scene, ctrl, sh, cfg))
    return cells


def shield_confidence(cfg: EvalConfig) -> float | None:
    """The ``sigma`` the cell's shield promises (its ``confidence``, else the wrapper's
    default); ``None`` for no shield and for ``cbc``, which promises no probability."""
    if cfg.shield in ("none", "cbc"):
        return None
    if "confidence" in cfg.shield_params:
        return float(cfg.shield_params["confidence"])
    import inspect

    from safety import PrCBCSafetyWrapper

    return float(inspect.signature(PrCBCSafetyWrapper.__init__).parameters["confidence"].default)


def cell_unavailable(cfg: EvalConfig, _cache: dict | None = None) -> str | None:
    """Why the cell cannot run, or ``None``: a PPO policy needs the observation shapes it was
    trained on, so a scene with other feature or obstacle counts is refused with the shapes."""
    if not cfg.controller.startswith("ppo:"):
        return None
    from agents.evaluation import make_env
    from agents.policy import POLICY_SUFFIX, _read_settings, resolve_model_path, space_from_data

    key = (cfg.env_id, cfg.controller, cfg.env_config, json.dumps(cfg.env_overrides, sort_keys=True, default=str))
    if _cache is not None and key in _cache:
        return _cache[key]
    path = resolve_model_path(cfg.controller.split(":", 1)[1])
    meta = _read_settings(path.with_name(path.stem + POLICY_SUFFIX))
    reason = None
    if "observation_space" not in meta:
        reason = f"{path.name} records no observation space to check against {cfg.env_id}"
    else:
        trained = {k: tuple(s.shape) for k, s in space_from_data(meta["observation_space"]).spaces.items()}
        env = make_env(EvalConfig(**{**cfg.to_dict(), "shield": "none", "shield_params": {}}))
        try:
            have = {k: tuple(s.shape) for k, s in env.observation_space.spaces.items()}
        finally:
            env.close()
        diff = sorted(k for k in set(trained) | set(have) if trained.get(k) != have.get(k))
        if diff:
            reason = ("observation shapes differ from the policy's training env: "
                      + ", ".join(f"{k} {have.get(k)} here vs {trained.get(k)} trained" for k in diff))
    if _cache is not None:
        _cache[key] = reason
    return reason


def finished_summary(folder: Path, cfg: EvalConfig) -> dict | None:
    """The complete ``summary.json`` in ``folder`` if it was written for ``cfg`` (the
    ``workers`` count aside), else ``None`` (missing, partial, unreadable or another config)."""
    try:
        summary = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(summary, dict) or summary.get("partial", True):
        return None
    want = json.loads(json.dumps(_jsonable(cfg.to_dict())))
    have = summary.get("config")
    if not isinstance(have, dict):
        return None
    if {k: v for k, v in have.items() if k != "workers"} != {k: v for k, v in want.items() if k != "workers"}:
        return None
    return summary


def code_version() -> dict[str, Any]:
    """``{"commit": HEAD's sha or None, "dirty": uncommitted changes or None}`` of the
    repository (``None`` where git or the repository is not available)."""
    import subprocess

    def git(*args):
        try:
            r = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.SubprocessError):
            return None
        return r.stdout.strip() if r.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def check_resumable(out: Path, version: dict) -> None:
    """Refuse to resume into ``out`` when its cells were run by another commit.

    Raises:
        ConfigError: if ``out/leaderboard.json`` records a commit other than ``version``'s
            (cells of another code version would be read back as finished).
    """
    try:
        previous = json.loads((out / "leaderboard.json").read_text()).get("code_version") or {}
    except (OSError, ValueError, AttributeError):
        return
    before, now = previous.get("commit"), version.get("commit")
    if before and now and before != now:
        raise ConfigError(f"--resume: {str(out)!r} holds cells run at commit {before[:12]}, this checkout is at "
                          f"{now[:12]}; its finished cells would be read back as results of this code. Start a new "
                          "--out folder")


def _episode_wall_mean(folder: Path) -> float | None:
    import csv

    try:
        with open(folder / "episodes.csv") as fh:
            walls = [float(r["wall_time_s"]) for r in csv.DictReader(fh)]
    except (OSError, ValueError, KeyError):
        return None
    return sum(walls) / len(walls) if walls else None


def run_benchmark(out_dir: str | Path, *, quick: bool = False, episodes: int | None = None,
                  workers: int | None = None, max_steps: int | None = None, progress: bool = True,
                  command_line: str = "", backend: str = "local", address: str | None = None,
                  resume: bool = False, scenes=None, controllers=None, shields=None) -> dict[str, Any]:
    """Run the grid into ``out_dir``; write ``leaderboard.json``/``.md`` and the figures.

    Args:
        out_dir: the suite folder (created).
        quick: :data:`QUICK_EPISODES` episodes per cell instead of :data:`BENCHMARK_EPISODES`.
        episodes: episodes per cell (overrides ``quick``'s count).
        workers: local processes (``0`` or ``None``: all cores); unused by Ray.
        max_steps: episode length (default: each scene's own).
        progress: show a bar over the cells.
        command_line: recorded in the results.
        backend: ``"local"`` or ``"ray"`` (:mod:`agents.backends`).
        address: Ray cluster address (``None``: start a local Ray instance).
        resume: read back the cells already finished in ``out_dir`` (:func:`finished_summary`).
        scenes, controllers, shields: restrict the grid (:func:`benchmark_cells`).

    Returns:
        The leaderboard document (what ``leaderboard.json`` holds).

    Raises:
        ConfigError: for a bad grid or backend setting, before any episode runs.
        agents.errors.RunInterrupted: on Ctrl-C, after writing the leaderboard of the
            finished cells.
    """
    import os

    from tqdm.auto import tqdm

    from agents.backends import make_backend
    from agents.errors import RunInterrupted
    from agents.leaderboard import write_leaderboard

    n_eps = episodes if episodes is not None else (QUICK_EPISODES if quick else BENCHMARK_EPISODES)
    n_workers = max(1, workers or os.cpu_count() or 1)
    cells = benchmark_cells(episodes=n_eps, workers=n_workers, max_steps=max_steps, scenes=scenes,
                            controllers=controllers, shields=shields)
    runner = make_backend(backend, workers=n_workers, address=address)
    out = Path(out_dir)
    version = code_version()
    if resume:
        check_resumable(out, version)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"suite": "benchmark", "quick": bool(quick), "command": command_line, "backend": backend,
           "address": address, "workers": n_workers if backend == "local" else None, "episodes_per_cell": n_eps,
           "max_steps": max_steps, "seed": 0, "scenes": sorted({c.scene for c in cells}, key=scene_ids().index),
           "controllers": list(dict.fromkeys(c.controller for c in cells)),
           "shields": list(dict.fromkeys(c.shield for c in cells)), "code_version": version, "cells": [],
           "complete": False}
    t0 = time.perf_counter()
    cache: dict = {}
    bar = tqdm(total=len(cells), desc="benchmark", unit="cell", disable=not progress)
    try:
        with runner:
            for cell in cells:
                bar.set_postfix_str(cell.key)
                doc["cells"].append(_run_cell(cell, out, runner, resume, cache))
                doc["wall_time_s"] = time.perf_counter() - t0
                write_leaderboard(doc, out)
                bar.update(1)
    except KeyboardInterrupt as e:
        bar.close()
        doc["wall_time_s"] = time.perf_counter() - t0
        write_leaderboard(doc, out)
        raise RunInterrupted(f"{len(doc['cells'])} of {len(cells)} cells finished; leaderboard of those in "
                             f"{out / 'leaderboard.json'}; rerun with --resume to continue") from e
    bar.close()
    doc["wall_time_s"] = time.perf_counter() - t0
    doc["complete"] = True
    write_leaderboard(doc, out, figures=True)
    return doc


def _run_cell(cell: Cell, out: Path, runner, resume: bool, cache: dict) -> dict[str, Any]:
    cfg = cell.config
    entry: dict[str, Any] = {"scene": cell.scene, "controller": cell.controller, "shield": cell.shield,
                             "folder": cell.key, "sigma": shield_confidence(cfg), "status": "ok", "reason": None,
                             "resumed": False, "metrics": None, "wall_time_s": None, "episode_wall_s_mean": None}
    folder = out / cell.key
    reason = cell_unavailable(cfg, cache)
    if reason is not None:
        entry.update(status="n/a", reason=reason)
        return entry
    summary = finished_summary(folder, cfg) if resume else None
    t0 = time.perf_counter()
    if summary is not None:
        entry["resumed"] = True
    else:
        try:
            summary = run_evaluation(cfg, folder, progress=False, plots=False, backend=runner,
                                     command_line=f"benchmark cell {cell.key}")
        except KeyboardInterrupt:
            raise
        except Exception as e:  # one broken cell must not lose the grid: it is listed with its error
            entry.update(status="failed", reason=f"{type(e).__name__}: {e}")
            return entry
        entry["wall_time_s"] = time.perf_counter() - t0
    entry["metrics"] = {k: summary.get(k) for k in CELL_KEYS}
    entry["episode_wall_s_mean"] = _episode_wall_mean(folder)
    return entry
