"""Obstacle-speed sweep: where the paper's "CBC without noise never occludes" holds.

``run_speed_sweep(out)`` runs four shields behind the MPC expert on the paper scene
(``configs/paper/_scene.yaml``: deterministic start, no obstacle jitter) at each obstacle
speed of a grid (:data:`SPEED_GRID`: 0 to 0.25 m/s in steps of 0.025), ``episodes`` seeds
(``0..episodes-1``) per cell, one :func:`agents.evaluation.run_evaluation` call per cell into
``out/<shield>/v<speed>/`` (its ``summary.json`` is the cell's record). The shields
(:data:`SPEED_SHIELDS`) are the paper configs, with only the obstacle speed changed and
``obstacle_speed_jitter = 0`` so the speed is exactly the one named:

* ``cbc_paper`` (``configs/paper/cbc_no_noise.yaml``): paper-exact CBC, no pixel noise;
* ``prcbc_paper`` (``prcbc_noise.yaml``): paper-exact PrCBC, sigma 0.8, noise N(0, 10);
* ``cbc_drift_cone`` (``cbc_no_noise_drift.yaml``): CBC with the obstacle drift in
  ``dh/dt`` and the cone radius, no noise;
* ``prcbc_drift_cone`` (``prcbc_noise_drift.yaml``): PrCBC sigma 0.8 with drift and cone,
  noise N(0, 10).

Three diagnostic lines run beside them (:data:`DIAGNOSTIC_SHIELDS`): the unshielded MPC
without noise (the control: at which speeds does the obstacle reach a line of sight at
all?) and the paper-exact CBC with only one of the two fixes (drift term with the disc
radius; cone radius without drift), which split its failure between the two causes.

The headline of a shield (:func:`safe_speed`) is the largest speed of the grid at which
no episode had a 3-D occlusion *and* no episode at any slower grid speed had one (a speed
that is safe only by luck above a failing one does not count; the largest speed with 0
occlusion episodes regardless of the slower ones is reported beside it). With
``refine > 0`` the sweep then runs ``refine`` evenly spaced speeds strictly between each
shield's last safe and first unsafe grid speed and reports the headline over grid plus
refinement points as well.

Outputs under ``out``: ``speed_sweep.json`` (every cell's numbers and the headlines),
``speed_sweep.md`` (the same as tables) and ``speed_sweep.png`` (occlusion episodes against
speed, one line per shield).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from agents.evaluation import EvalConfig, _jsonable, fmt, run_evaluation

ROOT = Path(__file__).resolve().parents[1]
#: The obstacle speeds of the sweep (m/s): 0, 0.025, ..., 0.25.
SPEED_GRID = tuple(round(0.025 * k, 4) for k in range(11))
#: The four shields of the headline: name -> the paper config (``configs/paper/<stem>.yaml``) it runs as.
SPEED_SHIELDS = {
    "cbc_paper": "cbc_no_noise",
    "prcbc_paper": "prcbc_noise",
    "cbc_drift_cone": "cbc_no_noise_drift",
    "prcbc_drift_cone": "prcbc_noise_drift",
}
#: Diagnostic lines: name -> (paper config stem, ``shield`` or None to keep it, ``shield_params``
#: updates, ``env_overrides`` updates). ``none_no_noise`` is the control (does the unshielded
#: MPC get occluded at that speed at all?); the two single-fix CBCs split the paper-exact
#: CBC's failure between the missing drift term and the disc radius.
DIAGNOSTIC_SHIELDS = {
    "none_no_noise": ("no_shield_noise", None, {}, {"noise_std_px": 0.0}),
    "cbc_drift_disc": ("cbc_no_noise", None, {"obstacle_drift": True}, {}),
    "cbc_cone_no_drift": ("cbc_no_noise", None, {"radius_model": "cone"}, {}),
}
#: Every shield the sweep can run, headline ones first.
SWEEP_SHIELDS = {**{k: (v, None, {}, {}) for k, v in SPEED_SHIELDS.items()}, **DIAGNOSTIC_SHIELDS}
#: What each shield is, for the tables and the figure.
SHIELD_LABELS = {
    "cbc_paper": "paper-exact CBC, no noise",
    "prcbc_paper": "paper-exact PrCBC (sigma 0.8), noise N(0, 10)",
    "cbc_drift_cone": "CBC + drift + cone, no noise",
    "prcbc_drift_cone": "PrCBC (sigma 0.8) + drift + cone, noise N(0, 10)",
    "none_no_noise": "control: no shield, no noise",
    "cbc_drift_disc": "diagnostic: paper CBC + drift only (disc radius), no noise",
    "cbc_cone_no_drift": "diagnostic: paper CBC + cone only (no drift), no noise",
}
#: Per-cell numbers copied from the cell's ``summary.json``.
CELL_KEYS = ("episodes", "occlusion_episodes", "success_rate", "reached_rate", "min_distance_px_min",
             "occluded_step_fraction", "intervention_rate", "infeasible_steps")


def cell_name(speed: float) -> str:
    """Run-folder name of a speed: ``v0.0250``."""
    return f"v{speed:.4f}"


def _check_speeds(speeds) -> tuple[float, ...]:
    from agents.errors import ConfigError

    try:
        values = tuple(float(v) for v in speeds)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"speeds = {speeds!r} must be a sequence of numbers (m/s)", field="speeds") from exc
    if not values:
        raise ConfigError("speeds = () must hold at least one speed", field="speeds")
    bad = [v for v in values if not (math.isfinite(v) and v >= 0.0)]
    if bad:
        raise ConfigError(f"speeds {bad} are invalid: each must be a finite number >= 0 (m/s)", field="speeds")
    if len(set(values)) != len(values):
        raise ConfigError(f"speeds = {values} holds a speed twice", field="speeds")
    return tuple(sorted(values))


def _check_scene_overrides(env_overrides) -> dict:
    """``env_overrides`` of the sweep: a mapping of ``EnvConfig`` fields other than the speed."""
    import dataclasses

    from agents.errors import ConfigError
    from occlusion_ibvs_env.config import EnvConfig

    if env_overrides is None:
        return {}
    if not isinstance(env_overrides, dict):
        raise ConfigError(f"env_overrides = {env_overrides!r} must be a mapping of EnvConfig fields",
                          field="env_overrides")
    names = {f.name for f in dataclasses.fields(EnvConfig)}
    unknown = sorted(str(k) for k in env_overrides if k not in names)
    if unknown:
        raise ConfigError(f"env_overrides keys {unknown} are not EnvConfig fields", field="env_overrides")
    fixed = sorted(k for k in env_overrides if k in ("obstacle_speed", "obstacle_speed_jitter"))
    if fixed:
        raise ConfigError(f"env_overrides may not set {fixed}: the sweep sets the speed itself (jitter 0)",
                          field="env_overrides")
    return dict(env_overrides)


def speed_config(shield: str, speed: float, episodes: int = 20, workers: int | None = 2,
                 max_steps: int | None = None, env_overrides: dict | None = None) -> EvalConfig:
    """The config of one cell: the paper config of ``shield`` at obstacle speed ``speed``.

    Args:
        shield: a key of :data:`SWEEP_SHIELDS`.
        speed: obstacle speed (m/s), ``>= 0``.
        episodes: seeds ``0..episodes-1``.
        workers: processes per cell (``None`` keeps 2).
        max_steps: episode length override (``None``: the scene's 400 steps).
        env_overrides: further ``EnvConfig`` fields for every cell, applied after the
            shield's own (e.g. ``{"obstacle_start_jitter": 0.03}`` to vary the scene over
            the seeds); not the speed or its jitter.

    Returns:
        The :class:`EvalConfig`, named ``<shield>_<cell_name(speed)>``.

    Raises:
        ConfigError: for an unknown shield, an invalid speed, episode count or length, or
            an ``env_overrides`` key that is not an ``EnvConfig`` field or sets the speed.
    """
    from agents.errors import ConfigError

    scene = _check_scene_overrides(env_overrides)
    if shield not in SWEEP_SHIELDS:
        raise ConfigError(f"shield = {shield!r} is not a speed-sweep shield; available: {list(SWEEP_SHIELDS)}",
                          field="shield")
    (speed,) = _check_speeds([speed])
    stem, shield_mode, params, env = SWEEP_SHIELDS[shield]
    base = EvalConfig.from_yaml(ROOT / "configs" / "paper" / f"{stem}.yaml")
    data = base.to_dict()
    data["shield"] = shield_mode or base.shield
    data["shield_params"] = {**base.shield_params, **params}
    env_config = data["env_config"]
    if env_config and not Path(env_config).is_absolute() and (ROOT / env_config).is_file():
        data["env_config"] = str(ROOT / env_config)  # the sweep runs from any working directory
    data.update(name=f"{shield}_{cell_name(speed)}", episodes=episodes, seed=0,
                workers=2 if workers is None else workers, max_steps=max_steps,
                env_overrides={**base.env_overrides, **env, **scene, "obstacle_speed": speed,
                               "obstacle_speed_jitter": 0.0})
    return EvalConfig(**data)


def speed_configs(episodes: int = 20, workers: int | None = 2, max_steps: int | None = None,
                  speeds=SPEED_GRID, shields=tuple(SWEEP_SHIELDS),
                  env_overrides: dict | None = None) -> list[EvalConfig]:
    """Every grid cell's config, shield-major (all speeds of ``shields[0]`` first).

    Building them validates the sweep before anything runs (``evaluate.py --suite speed``).
    """
    return [speed_config(s, v, episodes, workers, max_steps, env_overrides) for s in shields
            for v in _check_speeds(speeds)]


# ---------------------------------------------------------------------- headline logic
def safe_speed(cells: list[dict]) -> dict[str, Any]:
    """The headline of one shield from its cells (each with ``speed`` and ``occlusion_episodes``).

    Returns:
        ``{"safe_speed": the largest speed v with 0 occlusion episodes at v and at every
        slower speed (None if the slowest speed already occludes), "first_unsafe_speed": the
        slowest speed with an occlusion episode (None if none), "max_speed_without_occlusion":
        the largest speed with 0 occlusion episodes, whatever the slower ones did (None if
        none), "safe_everywhere": no speed occluded}``.

    Raises:
        ValueError: for no cells, a speed listed twice or a missing/negative count.
    """
    if not cells:
        raise ValueError("safe_speed needs at least one cell")
    ordered = sorted(cells, key=lambda c: float(c["speed"]))
    speeds = [float(c["speed"]) for c in ordered]
    if len(set(speeds)) != len(speeds):
        raise ValueError(f"safe_speed: a speed appears twice in {speeds}")
    counts = []
    for c in ordered:
        n = c.get("occlusion_episodes")
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 0:
            raise ValueError(f"safe_speed: occlusion_episodes = {n!r} at speed {c['speed']} must be an integer >= 0")
        counts.append(int(n))
    safe, first_unsafe = None, None
    for v, n in zip(speeds, counts, strict=True):
        if n > 0:
            first_unsafe = v
            break
        safe = v
    clean = [v for v, n in zip(speeds, counts, strict=True) if n == 0]
    return {"safe_speed": safe, "first_unsafe_speed": first_unsafe,
            "max_speed_without_occlusion": max(clean) if clean else None,
            "safe_everywhere": first_unsafe is None}


def refinement_speeds(headline: dict, points: int) -> list[float]:
    """``points`` evenly spaced speeds strictly between the last safe and the first unsafe speed.

    Empty when the shield never occluded, when it occluded at the slowest speed (there is
    no safe speed to refine from) or when ``points <= 0``.
    """
    lo, hi = headline["safe_speed"], headline["first_unsafe_speed"]
    if points <= 0 or lo is None or hi is None:
        return []
    return [round(float(v), 6) for v in np.linspace(lo, hi, points + 2)[1:-1]]


# ---------------------------------------------------------------------- the sweep
def _cell(summary: dict, speed: float, run_dir: Path, root: Path) -> dict[str, Any]:
    row = {"speed": speed, "run_dir": str(run_dir.relative_to(root))}
    row.update({k: summary.get(k) for k in CELL_KEYS})
    return row


def run_speed_sweep(out_dir: str | Path, *, episodes: int = 20, workers: int | None = 2, speeds=SPEED_GRID,
                    refine: int = 4, max_steps: int | None = None, shields=tuple(SWEEP_SHIELDS),
                    env_overrides: dict | None = None, progress: bool = True,
                    command_line: str = "") -> dict[str, Any]:
    """Run the sweep into ``out_dir`` and write ``speed_sweep.json``, ``.md`` and ``.png``.

    Args:
        out_dir: output folder (created); cell ``(shield, v)`` runs in ``<shield>/v<speed>/``.
        episodes: seeds per cell (``0..episodes-1``).
        workers: processes per cell (``run_evaluation``'s ``workers``).
        speeds: grid speeds (m/s).
        refine: speeds added between each shield's last safe and first unsafe grid speed
            (``0``: none).
        max_steps: episode length override (``None``: 400 steps).
        shields: which of :data:`SWEEP_SHIELDS` to run (default: all, the four headline
            shields and the diagnostic lines).
        env_overrides: ``EnvConfig`` fields for every cell (:func:`speed_config`).
        progress: show a progress bar over the cells.
        command_line: recorded in the outputs.

    Returns:
        The document written to ``speed_sweep.json``.

    Raises:
        ConfigError: for an invalid speed, shield, episode count or worker count (before
            anything runs).
    """
    from tqdm.auto import tqdm

    from agents.errors import ConfigError

    if not isinstance(refine, int) or isinstance(refine, bool) or refine < 0:
        raise ConfigError(f"refine = {refine!r} must be an integer >= 0", field="refine")
    grid = _check_speeds(speeds)
    shields = tuple(shields)
    configs = speed_configs(episodes, workers, max_steps, grid, shields, env_overrides)  # validates everything first
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    bar = tqdm(total=len(configs), desc="speed sweep", unit="cell", disable=not progress)

    def run_cells(shield, cell_speeds, cfgs):
        rows = []
        for v, cfg in zip(cell_speeds, cfgs, strict=True):
            bar.set_postfix_str(f"{shield} v={v:g}")
            run_dir = out / shield / cell_name(v)
            summary = run_evaluation(cfg, run_dir, progress=False, plots=False, command_line=command_line)
            rows.append(_cell(summary, v, run_dir, out))
            bar.update(1)
        return rows

    doc_shields = {}
    for k, shield in enumerate(shields):
        cells = run_cells(shield, grid, configs[k * len(grid):(k + 1) * len(grid)])
        first = configs[k * len(grid)]
        doc_shields[shield] = {"label": SHIELD_LABELS[shield], "headline": shield in SPEED_SHIELDS,
                               "paper_config": f"configs/paper/{SWEEP_SHIELDS[shield][0]}.yaml",
                               "shield": first.shield, "shield_params": first.shield_params,
                               "noise_std_px": first.env_overrides.get("noise_std_px"),
                               "grid": cells, "headline_grid": safe_speed(cells), "refined": []}
    for shield, entry in doc_shields.items():
        extra = [v for v in refinement_speeds(entry["headline_grid"], refine) if v not in grid]
        if extra:
            bar.total += len(extra)
            bar.refresh()
            cfgs = [speed_config(shield, v, episodes, workers, max_steps, env_overrides) for v in extra]
            entry["refined"] = run_cells(shield, extra, cfgs)
        entry["headline_refined"] = safe_speed(entry["grid"] + entry["refined"])
    bar.close()
    wall = time.perf_counter() - t0
    doc = {"suite": "speed", "command": command_line, "wall_time_s": wall, "episodes_per_cell": episodes,
           "seeds": [0, episodes - 1], "grid_speeds": list(grid), "refine_points": refine, "max_steps": max_steps,
           "env_overrides": dict(env_overrides or {}),
           "shields": doc_shields}
    (out / "speed_sweep.json").write_text(json.dumps(_jsonable(doc), indent=2))
    (out / "speed_sweep.md").write_text(sweep_markdown(doc))
    plot_speed_sweep(doc, out / "speed_sweep.png")
    return doc


# ---------------------------------------------------------------------- why the paper CBC fails
def own_motion_penetration(speed: float, shield: str = "cbc_paper", seed: int = 0,
                           max_steps: int | None = None) -> dict[str, Any]:
    """Check the explanation of the paper-exact CBC's failure on one noise-free episode.

    The paper's certificate makes the camera's share of ``dh_i/dt`` at least ``-gamma h_i``;
    the true rate adds the obstacle's own motion, ``d_i = -2 Ds_i^T sdot_d - 2 R_n Rdot_d``
    (``sdot_d``, ``Rdot_d``: ``obstacle_image_drift()``; DESIGN.md §3.1 with ``a_0 = -sdot_d``,
    ``l_0 = Rdot_d``). While the certificate is active, ``dh_i/dt = -gamma h_i + d_i``, so
    where ``h_i`` reaches its minimum (``dh_i/dt = 0``) it sits at ``h_i = d_i / gamma``: the
    depth of the intrusion is set by the obstacle's own image speed over ``gamma``, and a
    barrier that drops ``d_i`` cannot stop it. This runs the episode (the cell's config at
    ``speed``, episode ``seed``) and returns the measured minimum of ``h`` over steps and
    features beside ``d / gamma`` at the same step and feature.

    Args:
        speed: obstacle speed (m/s).
        shield: a noise-free key of :data:`SWEEP_SHIELDS` with a shield (the prediction
            holds for the drift-free ones).
        seed: episode seed.
        max_steps: episode length override.

    Returns:
        ``{"step", "feature", "h_min", "d_over_gamma", "dis_min_px", "dis_predicted_px"}``,
        with ``Dis = f (sqrt(R_n^2 + h) - R_n)`` (the paper's eq. 16 for that feature).

    Raises:
        ConfigError: for an unknown shield, an unshielded one, one with pixel noise or a
            bad speed.
    """
    from agents.errors import ConfigError
    from agents.evaluation import make_controller, make_env

    cfg = speed_config(shield, speed, episodes=1, workers=1, max_steps=max_steps)
    if cfg.shield == "none" or cfg.env_overrides.get("noise_std_px", 0.0) != 0.0:
        raise ConfigError(f"shield = {shield!r}: own_motion_penetration needs a shield and no pixel noise",
                          field="shield")
    env = make_env(cfg)
    try:
        controller = make_controller(cfg, env)
        obs, _ = env.reset(seed=seed)
        if hasattr(controller, "reset"):
            controller.reset()
        f, gamma = env.unwrapped.config.focal_px, float(cfg.shield_params["gamma"])
        best = None
        done, step = False, 0
        while not done:
            s = np.asarray(obs["features"], float).reshape(-1, 2)
            ds = s - np.asarray(obs["obstacle_center"], float)[:2]
            rn = float(obs["obstacle_radius"][0])
            if float(obs["obstacle_depth"][0]) > 0 and rn > 0:
                sdot, rdot = env.unwrapped.obstacle_image_drift()
                h = np.sum(ds**2, axis=1) - rn**2
                d = -2.0 * ds @ np.asarray(sdot, float) - 2.0 * rn * float(rdot)
                i = int(np.argmin(h))
                if best is None or h[i] < best[0]:
                    best = (float(h[i]), float(d[i]) / gamma, rn, step, i)
            obs, _, terminated, truncated, _ = env.step(controller.act(obs))
            done, step = terminated or truncated, step + 1
    finally:
        env.close()
    if best is None:
        raise ConfigError(f"speed = {speed}: the obstacle was never in front of the camera", field="speed")
    h_min, pred, rn, step, i = best

    def dis(h):
        return f * (math.sqrt(max(rn**2 + h, 0.0)) - rn)

    return {"step": step, "feature": i, "h_min": h_min, "d_over_gamma": pred, "dis_min_px": dis(h_min),
            "dis_predicted_px": dis(pred)}


# ---------------------------------------------------------------------- reporting
def _speed_text(v) -> str:
    return "none" if v is None else f"{v:g} m/s"


def _scene_text(doc: dict) -> str:
    overrides = doc.get("env_overrides") or {}
    return "".join(f", {k} {v}" for k, v in overrides.items())


def sweep_markdown(doc: dict) -> str:
    """``speed_sweep.md``: the headlines, then one table per shield (grid and refinement rows)."""
    n = doc["episodes_per_cell"]
    lines = [f"# Obstacle-speed sweep ({doc['command'] or 'agents.sweeps.run_speed_sweep'}; "
             f"wall time {doc['wall_time_s']:.0f} s)", "",
             f"{n} seeds per cell (seeds {doc['seeds'][0]}-{doc['seeds'][1]}), MPC expert, paper scene"
             f"{_scene_text(doc)}, obstacle_speed_jitter 0. Safe speed: the largest speed with 0 occlusion "
             "episodes at it and at every slower speed of the grid (refined: of the grid plus the "
             "refinement speeds).", "",
             "| shield | safe speed (grid) | first unsafe (grid) | safe speed (refined) | first unsafe (refined) "
             "| largest speed with 0 occlusions |", "|---|---|---|---|---|---|"]
    for name, e in doc["shields"].items():
        g, r = e["headline_grid"], e["headline_refined"]
        lines.append(f"| {name} ({e['label']}) | {_speed_text(g['safe_speed'])} "
                     f"| {_speed_text(g['first_unsafe_speed'])} | {_speed_text(r['safe_speed'])} "
                     f"| {_speed_text(r['first_unsafe_speed'])} "
                     f"| {_speed_text(r['max_speed_without_occlusion'])} |")
    for name, e in doc["shields"].items():
        lines += ["", f"## {name}: {e['label']}", "",
                  f"`{e['paper_config']}` at each speed; shield `{e['shield']}` "
                  f"{e['shield_params']}, pixel noise std {fmt(e['noise_std_px'])} px.", "",
                  f"| speed (m/s) | occlusion episodes /{n} | held success | reached | min Dis (px) | "
                  "occluded step fraction | intervention rate | infeasible steps |",
                  "|---|---|---|---|---|---|---|---|"]
        rows = [(c, "") for c in e["grid"]] + [(c, " (refined)") for c in e["refined"]]
        for c, tag in sorted(rows, key=lambda t: t[0]["speed"]):
            lines.append(f"| {c['speed']:g}{tag} | {c['occlusion_episodes']} | {fmt(c['success_rate'])} | "
                         f"{fmt(c['reached_rate'])} | {fmt(c['min_distance_px_min'])} | "
                         f"{fmt(c['occluded_step_fraction'])} | {fmt(c['intervention_rate'])} | "
                         f"{c['infeasible_steps']} |")
    return "\n".join(lines) + "\n"


def plot_speed_sweep(doc: dict, png_path: str | Path) -> Path:
    """Occlusion episodes against obstacle speed, one line per shield (grid and refinement
    points together; refinement points hollow), with each shield's safe speed marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    n = doc["episodes_per_cell"]
    for k, (name, e) in enumerate(doc["shields"].items()):
        cells = sorted(e["grid"] + e["refined"], key=lambda c: c["speed"])
        color = f"C{k}"
        offset = (k - 3) * 0.1  # keep overlapping lines apart (episode counts are integers)
        head = e["headline_refined"]
        label = (f"{name}: occluded from {_speed_text(head['first_unsafe_speed'])}" if e.get("shield") == "none"
                 else f"{name}: safe up to {_speed_text(head['safe_speed'])}")
        ax.plot([c["speed"] for c in cells], [c["occlusion_episodes"] + offset for c in cells],
                "-" if e.get("headline", True) else ":", color=color, label=label)
        ax.plot([c["speed"] for c in e["grid"]], [c["occlusion_episodes"] + offset for c in e["grid"]], "o",
                color=color)
        if e["refined"]:
            ax.plot([c["speed"] for c in e["refined"]], [c["occlusion_episodes"] + offset for c in e["refined"]],
                    "o", mfc="none", color=color)
    ax.set_xlabel("obstacle speed (m/s)")
    ax.set_ylabel(f"occlusion episodes (of {n})")
    ax.set_ylim(-0.8, n + 0.8)
    scene = _scene_text(doc)
    ax.set_title("3-D occlusion against obstacle speed (MPC expert, paper scene)"
                 + (f"\nscene overrides: {scene[2:]}" if scene else ""), fontsize=10)
    ax.legend(fontsize=7, loc="center right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)
    return Path(png_path)


def main(argv=None) -> int:
    """``python -m agents.sweeps --out DIR [--episodes N] [--workers K] [--speeds V,..] [--refine P]
    [--shields A,B] [--set FIELD=VALUE ...]``; prints each shield's safe speed."""
    import argparse
    import shlex
    import sys

    ap = argparse.ArgumentParser(prog="python -m agents.sweeps", description="Obstacle-speed sweep (issue 12).")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--episodes", type=int, default=20, help="seeds per cell (default: %(default)s)")
    ap.add_argument("--workers", type=int, default=2, help="processes per cell (default: %(default)s)")
    ap.add_argument("--refine", type=int, default=4, help="refinement speeds between the last safe and the first "
                    "unsafe grid speed (default: %(default)s)")
    ap.add_argument("--max-steps", type=int, default=None, dest="max_steps", help="episode length (default: 400)")
    ap.add_argument("--speeds", default=",".join(f"{v:g}" for v in SPEED_GRID),
                    help="comma-separated grid speeds in m/s (default: %(default)s)")
    ap.add_argument("--shields", default=",".join(SWEEP_SHIELDS),
                    help="comma-separated shields (default: all: %(default)s)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="an EnvConfig field for every cell (YAML value), repeatable (default: none)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    import yaml

    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            ap.error(f"--set {item!r}: expected FIELD=VALUE")
        overrides[key.strip()] = yaml.safe_load(value)
    argv = sys.argv[1:] if argv is None else argv
    try:
        speeds = [float(v) for v in args.speeds.split(",") if v.strip()]
    except ValueError:
        ap.error(f"--speeds {args.speeds!r}: expected comma-separated numbers")

    def body():
        doc = run_speed_sweep(args.out, episodes=args.episodes, workers=args.workers, speeds=speeds,
                              refine=args.refine, max_steps=args.max_steps,
                              shields=[s for s in args.shields.split(",") if s], env_overrides=overrides,
                              progress=not args.no_progress,
                              command_line="python -m agents.sweeps " + " ".join(shlex.quote(a) for a in argv))
        for name, e in doc["shields"].items():
            print(f"{name}: safe up to {_speed_text(e['headline_refined']['safe_speed'])} "
                  f"(first unsafe {_speed_text(e['headline_refined']['first_unsafe_speed'])})")
        return 0

    from agents.cli import run_main

    return run_main("python -m agents.sweeps", body)


def _run_suite(out_dir, *, episodes=None, workers=None, max_steps=None, progress=True, command_line=""):
    """``evaluate.py --suite speed``: :func:`run_speed_sweep` with its defaults (20 seeds)."""
    return run_speed_sweep(out_dir, episodes=episodes or 20, workers=workers or 2, max_steps=max_steps,
                           progress=progress, command_line=command_line)


def _validate_suite(episodes=None, workers=None, max_steps=None):
    return speed_configs(episodes or 20, workers or 2, max_steps)


if __name__ != "__main__":  # (run as a script, the module is not agents.sweeps: register once, from the import)
    from agents.suite import Suite, register_suite

    register_suite(Suite("speed", _run_suite, _validate_suite,
                         "the obstacle-speed sweep of the paper's shields (agents.sweeps)"))


if __name__ == "__main__":
    raise SystemExit(main())
