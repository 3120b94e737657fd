"""Suites of evaluation configs: the paper's runs, with a results table and figures.

``python evaluate.py --suite paper --out DIR`` runs every ``configs/paper/*.yaml`` run (in
the order of :data:`PAPER_RUNS`), each through :func:`agents.evaluation.run_evaluation`
into ``DIR/<name>/``, then writes ``DIR/paper_results.md`` and ``DIR/paper_results.json``
(one row per config) and ``DIR/trials_50.png`` (the 50-trial summary of ``Dis``), and
checks the paper's claims against the numbers (:func:`paper_claims`).
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Any

from agents.evaluation import EvalConfig, _jsonable, run_evaluation

ROOT = Path(__file__).resolve().parents[1]
PAPER_RUNS = ("cbc_no_noise", "cbc_noise", "prcbc_noise", "no_shield_noise", "prcbc_50_trials", "cbc_no_noise_drift",
              "prcbc_noise_drift")
TABLE_KEYS = ("episodes", "success_rate", "occlusion_episodes", "occluded_step_fraction", "min_distance_px_min",
              "min_distance_px_mean", "min_distance_px_var", "steps_to_success_mean", "intervention_rate",
              "infeasible_steps", "filter_time_us_median")


def paper_configs(episodes: int | None = None, workers: int | None = None,
                  max_steps: int | None = None) -> list[EvalConfig]:
    """The paper's runs; ``episodes`` caps each run's episode count (for smoke tests)."""
    cfgs = []
    for name in PAPER_RUNS:
        cfg = EvalConfig.from_yaml(ROOT / "configs" / "paper" / f"{name}.yaml", workers=workers, max_steps=max_steps)
        if episodes is not None and episodes < cfg.episodes:
            cfg = EvalConfig(**{**cfg.to_dict(), "episodes": episodes})
        cfgs.append(cfg)
    return cfgs


def paper_claims(results: dict[str, dict]) -> list[dict[str, Any]]:
    """Each claim of the paper with the measured figure and whether it reproduced."""

    def get(run, key):
        return results.get(run, {}).get(key)

    claims = []

    def add(claim, run, measured, ok):
        if run in results:
            claims.append({"claim": claim, "run": run, "measured": measured, "reproduced": bool(ok)})

    add("CBC without noise never occludes", "cbc_no_noise",
        f"occlusion_episodes={get('cbc_no_noise', 'occlusion_episodes')}",
        get("cbc_no_noise", "occlusion_episodes") == 0)
    add("CBC without noise converges", "cbc_no_noise",
        f"success_rate={get('cbc_no_noise', 'success_rate')}, steps={get('cbc_no_noise', 'steps_to_success_mean')}",
        get("cbc_no_noise", "success_rate") == 1.0)
    add("CBC with noise gets occluded", "cbc_noise",
        f"occlusion_episodes={get('cbc_noise', 'occlusion_episodes')}/{get('cbc_noise', 'episodes')}",
        (get("cbc_noise", "occlusion_episodes") or 0) > 0)
    add("PrCBC (sigma 0.8) with noise never occludes", "prcbc_noise",
        f"occlusion_episodes={get('prcbc_noise', 'occlusion_episodes')}/{get('prcbc_noise', 'episodes')}",
        get("prcbc_noise", "occlusion_episodes") == 0)
    add("PrCBC (sigma 0.8) with noise converges by step 400", "prcbc_noise",
        f"success_rate={get('prcbc_noise', 'success_rate')}, steps={get('prcbc_noise', 'steps_to_success_mean')}",
        get("prcbc_noise", "success_rate") == 1.0)
    add("Without a shield the scene provokes occlusion", "no_shield_noise",
        f"occlusion_episodes={get('no_shield_noise', 'occlusion_episodes')}/{get('no_shield_noise', 'episodes')}",
        (get("no_shield_noise", "occlusion_episodes") or 0) > 0.5 * (get("no_shield_noise", "episodes") or 1))
    add("50 trials (sigma 0.9): Dis > 0 throughout", "prcbc_50_trials",
        f"min Dis={get('prcbc_50_trials', 'min_distance_px_min')} px",
        (get("prcbc_50_trials", "min_distance_px_min") or -1.0) > 0.0)
    add("50 trials (sigma 0.9): no ground-truth occlusion", "prcbc_50_trials",
        f"occlusion_episodes={get('prcbc_50_trials', 'occlusion_episodes')}",
        get("prcbc_50_trials", "occlusion_episodes") == 0)
    add("Beyond the paper: CBC with obstacle drift + cone radius, no noise, never occludes", "cbc_no_noise_drift",
        f"occlusion_episodes={get('cbc_no_noise_drift', 'occlusion_episodes')}",
        get("cbc_no_noise_drift", "occlusion_episodes") == 0)
    add("Beyond the paper: PrCBC (sigma 0.8) with drift + cone under noise never occludes", "prcbc_noise_drift",
        f"occlusion_episodes={get('prcbc_noise_drift', 'occlusion_episodes')}/{get('prcbc_noise_drift', 'episodes')}",
        get("prcbc_noise_drift", "occlusion_episodes") == 0)
    return claims


def run_suite(name: str, out_dir: str | Path, *, episodes: int | None = None, workers: int | None = None,
              max_steps: int | None = None, progress: bool = True, command_line: str = "") -> dict[str, Any]:
    """Run a named suite (``"paper"``) and write its results files; returns the results."""
    if name != "paper":
        raise ValueError(f"unknown suite {name!r}; available: ['paper']")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = {}
    for cfg in paper_configs(episodes, workers, max_steps):
        summary = run_evaluation(cfg, out / cfg.name, progress=progress, command_line=command_line)
        results[cfg.name] = {k: summary[k] for k in TABLE_KEYS}
    wall = time.perf_counter() - t0
    claims = paper_claims(results)
    doc = {"suite": name, "wall_time_s": wall, "command": command_line, "results": results, "claims": claims}
    (out / "paper_results.json").write_text(json.dumps(_jsonable(doc), indent=2))
    (out / "paper_results.md").write_text(results_markdown(results, claims, wall, command_line))
    trials = out / "prcbc_50_trials" / "episodes.csv"
    if trials.is_file():
        plot_trials_csv(trials, out / "trials_50.png")
    return doc


def results_markdown(results: dict, claims: list, wall: float, command: str) -> str:
    lines = [f"# Paper runs ({command or 'evaluate.py --suite paper'}; wall time {wall:.0f} s)", "",
             "| run | " + " | ".join(TABLE_KEYS) + " |", "|---" * (len(TABLE_KEYS) + 1) + "|"]
    for run, vals in results.items():
        lines.append(f"| {run} | " + " | ".join(_fmt(vals[k]) for k in TABLE_KEYS) + " |")
    lines += ["", "| paper claim | run | measured | reproduced |", "|---|---|---|---|"]
    for c in claims:
        lines.append(f"| {c['claim']} | {c['run']} | {c['measured']} | {'yes' if c['reproduced'] else 'NO'} |")
    return "\n".join(lines) + "\n"


def plot_trials_csv(csv_path: Path, png_path: Path) -> Path:
    from agents.plots import plot_trials

    with open(csv_path) as fh:
        rows = list(csv.DictReader(fh))
    labels = [r["episode"] for r in rows]
    means = [float(r["dis_mean_px"]) for r in rows]
    stds = [float(r["dis_var_px"]) ** 0.5 for r in rows]
    mins = [float(r["dis_min_px"]) for r in rows]
    return plot_trials(labels, means, stds, mins, png_path, title=f"PrCBC, {len(rows)} trials: Dis per trial")


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)
