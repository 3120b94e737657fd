"""The benchmark's outputs, written from its results document (``leaderboard.json``) alone.

:func:`write_leaderboard` writes a suite folder's ``leaderboard.json``, ``leaderboard.md``
and, at the end of a run, one figure per scene (``img/benchmark_<scene>.png``: held success
against the fraction of episodes with an occlusion, one point per controller + shield).
:func:`write_benchmark_doc` writes ``docs/BENCHMARK.md`` and its figures from the same
document, so the published numbers are always those of a run, never edited by hand::

    python -m agents.leaderboard runs/bench/leaderboard.json     # -> docs/BENCHMARK.md, docs/img/benchmark_*.png

Metric definitions are those of :mod:`agents.evaluation`; :data:`COLUMNS` says which
summary key each column shows.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[1]
#: Cores the wall-time estimate assumes (the project's machines and CI have 2).
ESTIMATE_CORES = 2
#: Episodes per cell of the full grid (``agents.benchmark.BENCHMARK_EPISODES``, restated to keep this module light).
FULL_EPISODES = 50


def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def _count(m: dict, rate_key: str) -> str:
    n, rate = m.get("episodes"), m.get(rate_key)
    return "-" if n is None or rate is None else f"{round(rate * n)}/{n}"


def _of(m: dict, key: str) -> str:
    n, k = m.get("episodes"), m.get(key)
    return "-" if n is None or k is None else f"{k}/{n}"


def _one_minus_sigma(entry: dict) -> str:
    return "-" if entry.get("sigma") is None else _fmt(round(1.0 - entry["sigma"], 6))


#: ``(header, cell text from (entry, metrics))`` of the leaderboard tables, in order.
COLUMNS: tuple[tuple[str, Callable[[dict, dict], str]], ...] = (
    ("success (held)", lambda e, m: _count(m, "success_rate")),
    ("reached", lambda e, m: _count(m, "reached_rate")),
    ("occlusion eps", lambda e, m: _of(m, "occlusion_episodes")),
    ("out-of-view eps", lambda e, m: _of(m, "out_of_view_episodes")),
    ("arm collision eps", lambda e, m: _of(m, "arm_collision_episodes")),
    ("final error px", lambda e, m: _fmt(m.get("final_error_px_mean"))),
    ("time in goal", lambda e, m: _fmt(m.get("time_in_goal_mean"))),
    ("stalled steps", lambda e, m: _fmt(m.get("stalled_steps"))),
    ("steps to converge", lambda e, m: _fmt(m.get("steps_to_success_mean"))),
    ("intervention rate", lambda e, m: _fmt(m.get("intervention_rate"))),
    ("infeasible steps", lambda e, m: _fmt(m.get("infeasible_steps"))),
    ("cert. violations (all / active)", lambda e, m: f"{_fmt(m.get('certificate_violation_rate'))} / "
                                                     f"{_fmt(m.get('certificate_violation_rate_active'))}"),
    ("1 - sigma", lambda e, m: _one_minus_sigma(e)),
    ("shield p50 / p99 us", lambda e, m: f"{_fmt(m.get('filter_time_us_median'))} / "
                                         f"{_fmt(m.get('filter_time_us_p99'))}"),
    ("controller fallback steps", lambda e, m: _fmt(m.get("controller_fallbacks"))),
)


def scene_table(doc: dict, scene: str) -> list[str]:
    """Markdown lines of one scene's table (one row per controller + shield), then one
    line per cell that did not run, with its reason."""
    header = ["controller", "shield", *(h for h, _ in COLUMNS)]
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    notes = []
    for e in doc["cells"]:
        if e["scene"] != scene:
            continue
        if e["status"] == "ok":
            cells = [f(e, e["metrics"]) for _, f in COLUMNS]
        else:
            cells = [e["status"]] * len(COLUMNS)
            notes.append(f"* {e['status']}: {e['controller']} + {e['shield']}: {e['reason']}")
        lines.append("| " + " | ".join([e["controller"], e["shield"], *cells]) + " |")
    return lines + ([""] + notes if notes else [])


def estimate_wall_time(doc: dict, episodes: int = 50, cores: int = ESTIMATE_CORES) -> dict[str, Any]:
    """The full grid's wall time estimated from the measured per-episode cost of each cell.

    ``sum over cells of (mean episode wall time) * episodes / cores``: it assumes the
    episodes of the run had the full grid's length and that ``cores`` workers share the
    episodes perfectly (no pool start, no idle tail; each worker's episode time is measured
    inside it, so other load on the machine during the run is in the figure).

    Returns:
        ``seconds`` (the estimate), ``cells_measured``, ``cells_without_cost`` (cells that
        ran but have no episode time), ``cells_not_run`` (``n/a`` and ``failed`` cells: not
        in the estimate), ``episodes``, ``cores``.
    """
    measured = [e["episode_wall_s_mean"] for e in doc["cells"] if e.get("episode_wall_s_mean") is not None]
    missing = sum(1 for e in doc["cells"] if e["status"] == "ok" and e.get("episode_wall_s_mean") is None)
    not_run = sum(1 for e in doc["cells"] if e["status"] != "ok")
    return {"seconds": sum(measured) * episodes / cores, "cells_measured": len(measured),
            "cells_without_cost": missing, "cells_not_run": not_run, "episodes": episodes, "cores": cores}


def cost_table(doc: dict) -> list[str]:
    """Markdown lines: mean seconds per episode of each controller (rows) on each scene
    (columns), averaged over the shields that ran."""
    lines = ["| controller | " + " | ".join(doc["scenes"]) + " |", "|---" * (len(doc["scenes"]) + 1) + "|"]
    for ctrl in doc["controllers"]:
        row = []
        for scene in doc["scenes"]:
            walls = [e["episode_wall_s_mean"] for e in doc["cells"] if e["controller"] == ctrl
                     and e["scene"] == scene and e.get("episode_wall_s_mean") is not None]
            row.append(_fmt(sum(walls) / len(walls)) if walls else "-")
        lines.append(f"| {ctrl} | " + " | ".join(row) + " |")
    return lines


def _run_line(doc: dict) -> str:
    length = "each scene's full episode length" if doc.get("max_steps") is None else f"{doc['max_steps']} steps"
    where = (f"{doc['backend']} backend" + (f", {doc['workers']} workers" if doc.get("workers") else "")
             + (f", address {doc['address']}" if doc.get("address") else ""))
    status = "" if doc.get("complete") else " **(incomplete: interrupted or still running)**"
    resumed = sum(1 for e in doc["cells"] if e.get("resumed"))
    if resumed:
        status += f" ({resumed} cells read back from an earlier run, not in the wall time)"
    counts = {}
    for e in doc["cells"]:
        counts[e["status"]] = counts.get(e["status"], 0) + 1
    ver = doc.get("code_version") or {}
    at = (f" at commit {ver['commit'][:12]}" + (" (with uncommitted changes)" if ver.get("dirty") else "")
          if ver.get("commit") else "")
    line = (f"`{doc.get('command') or 'evaluate.py --suite benchmark'}`{at}: {doc['episodes_per_cell']} seeded "
            f"episodes per cell (seeds {doc.get('seed', 0)}..{doc.get('seed', 0) + doc['episodes_per_cell'] - 1}), "
            f"{length}, {where}; wall time {doc.get('wall_time_s', 0.0):.0f} s{status}. Cells: "
            + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) + ".")
    if doc.get("quick") or doc["episodes_per_cell"] < FULL_EPISODES or doc.get("max_steps") is not None:
        line += (f"\n\n**This is not the full grid** ({FULL_EPISODES} full-length episodes per cell): with "
                 f"{doc['episodes_per_cell']} episodes per cell the rates are anecdotes, good for a smoke test and "
                 "for the cost per episode, not for ranking.")
    return line


def leaderboard_markdown(doc: dict, img_prefix: str | None = "img/") -> str:
    """The leaderboard as Markdown: the run line, then per scene its figure (when
    ``img_prefix`` is given) and table, then the cost table and wall-time estimate."""
    est = estimate_wall_time(doc)
    lines = ["# Benchmark leaderboard", "", _run_line(doc), ""]
    for scene in doc["scenes"]:
        lines += [f"## {scene}", ""]
        if img_prefix is not None:
            lines += [f"![held success against occlusion episodes, {scene}]({img_prefix}{figure_name(scene)})", ""]
        lines += scene_table(doc, scene) + [""]
    lines += ["## Cost per episode (s, mean over shields)", ""] + cost_table(doc) + [""]
    lines += [f"Estimated wall time of the full grid ({est['episodes']} episodes per cell) on {est['cores']} cores: "
              f"{est['seconds'] / 60:.0f} min ({est['cells_measured']} cells measured"
              + (f", {est['cells_without_cost']} without a cost" if est["cells_without_cost"] else "")
              + (f"; the {est['cells_not_run']} cells that did not run are not in it" if est["cells_not_run"] else "")
              + "). Each episode's time is measured inside its worker, so the load on the machine during "
              "the run is in it.", ""]
    return "\n".join(lines)


#: Total width of the display offsets of :func:`plot_scene` (x per controller, y per shield).
SPREAD = 0.04


def _offsets(names: list[str]) -> dict[str, float]:
    """Evenly spaced offsets in ``[-SPREAD/2, SPREAD/2]``, one per name, in order."""
    k = len(names)
    return {n: (SPREAD * (i / (k - 1) - 0.5) if k > 1 else 0.0) for i, n in enumerate(names)}


def figure_name(scene: str) -> str:
    return f"benchmark_{scene}.png"


def plot_scene(doc: dict, scene: str, path: Path) -> Path:
    """Held success rate against the fraction of episodes with an occlusion on ``scene``:
    one point per controller (colour) + shield (marker).

    Points that share a value would hide each other, so each is drawn displaced by a fixed
    offset of its controller (x, within :data:`SPREAD`) and its shield (y, within
    :data:`SPREAD`); the figure says so, and the tables hold the exact numbers.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    colors = dict(zip(doc["controllers"], ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple",
                                           "tab:brown"), strict=False))
    markers = dict(zip(doc["shields"], ("o", "s", "^", "D", "v", "P", "X", "*"), strict=False))
    dx, dy = _offsets(doc["controllers"]), _offsets(doc["shields"])
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    for e in doc["cells"]:
        if e["scene"] != scene or e["status"] != "ok" or not e["metrics"].get("episodes"):
            continue
        m = e["metrics"]
        ax.plot(m["occlusion_episodes"] / m["episodes"] + dx.get(e["controller"], 0.0),
                m["success_rate"] + dy.get(e["shield"], 0.0), markers.get(e["shield"], "o"),
                color=colors.get(e["controller"], "k"), ms=8, mfc="none", mew=1.8)
    ax.set_xlim(-0.05, 1.05)
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel(f"fraction of episodes with a 3-D occlusion (controllers offset by up to +-{SPREAD / 2:g})")
    ax.set_ylabel(f"held success rate (shields offset by up to +-{SPREAD / 2:g})")
    ax.set_title(f"{scene} ({doc['episodes_per_cell']} episodes per point)")
    ax.grid(alpha=0.3)
    handles = [Line2D([], [], color=c, lw=3, label=k) for k, c in colors.items()]
    handles += [Line2D([], [], color="k", marker=mk, ls="none", mfc="none", label=k) for k, mk in markers.items()]
    ax.legend(handles=handles, fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_leaderboard(doc: dict, out: str | Path, figures: bool = False) -> None:
    """``out/leaderboard.json`` and ``out/leaderboard.md``; with ``figures``, the scene figures
    under ``out/img/``."""
    from agents.evaluation import _jsonable

    out = Path(out)
    (out / "leaderboard.json").write_text(json.dumps(_jsonable(doc), indent=2))
    (out / "leaderboard.md").write_text(leaderboard_markdown(doc, "img/" if figures else None))
    if figures:
        for scene in doc["scenes"]:
            plot_scene(doc, scene, out / "img" / figure_name(scene))


DOC_INTRO = """\
<!-- Generated by agents.leaderboard.write_benchmark_doc from {source}; do not edit by hand.
     Rerun the benchmark, then: python -m agents.leaderboard DIR/leaderboard.json -->
# Benchmark: every controller behind every shield on every scene

The grid is controllers (IBVS, the MPC expert, MPC-CBF, the shipped PPO policy) x shields
(none, `cbc`, `prcbc`, `prcbc_tight`, `prcbc_robust`, each with the wrapper's defaults, and
`prcbc_paper`: the paper-exact PrCBC of `configs/paper/prcbc_50_trials.yaml`, as that file
was at the run's commit: it sets the paper's objective, `metric: twist`, from `9e58e55` on;
a run before that used the library's default metric there, the image metric from `052fd1f`)
x every registered scene, the same seeded episodes in every cell (`agents/benchmark.py`).

Measured by {run_line}

## Running it

    python evaluate.py --suite benchmark --out runs/bench            # the full grid, 50 episodes per cell
    python evaluate.py --suite benchmark --quick --out runs/quick    # 2 full-length episodes per cell
    python evaluate.py --suite benchmark --resume --out runs/bench   # continue an interrupted grid
    python -m agents.leaderboard runs/bench/leaderboard.json         # regenerate this page from a run

Each cell is an ordinary run folder, `DIR/<scene>/<controller>+<shield>/` (`summary.json`,
`episodes.csv`); `DIR/leaderboard.json` is rewritten after every cell, and a bar counts the
cells. `--resume` reads back every cell whose folder holds a complete `summary.json` of the
same config and runs the rest; it refuses a folder whose leaderboard was run at another git
commit (those cells would pass for results of this code). A cell that cannot run is listed as `n/a` with the reason (the
PPO policy needs the observation shapes of its training scene, 4 features and 1 obstacle);
one that raised is listed as `failed` with its error.

## On a Ray cluster

Episodes are independent and seeded, so they can run anywhere; results are returned in
episode order, and the leaderboard is the same as the local pool's for the same seeds
(`tests/test_suite.py` compares the `summary.json` of a local Ray run with the pool's).

    pip install -e ".[cluster]"                                       # Ray, on every node
    ray start --head --num-cpus 8                                     # on the head node
    ray start --address HEAD_IP:6379                                  # on each worker node
    python evaluate.py --suite benchmark --backend ray --address auto --out runs/bench   # on the head

`--backend ray` without `--address` starts a new local Ray instance on this machine (even
where `ray start` runs one: join that with `--address auto`). With an
address, the repository root is shipped to the workers as Ray's `working_dir` (without
`.git`, `.venv`, `runs/`), so every node runs this checkout's code and finds `models/` and
`configs/`; each node needs the package's dependencies (the `pip install` above). Each
episode is one Ray task of one CPU; `--workers` applies to the local pool only. Ray costs a
start-up (workers import the stack and load the compiled shield, the code is shipped): on
one 2-core machine, 7 one-episode runs of `--suite paper` took 70 s through a `ray start`
head on loopback against 9 s on the local pool, with the same results; it pays off with
many cores.

## What the columns mean

Definitions are in `agents/evaluation.py`. *success (held)*: the true mean feature error is
below the threshold over each of the last 50 steps; *reached*: below it at some step;
*occlusion eps*: episodes with a 3-D line-of-sight occlusion of any feature by any sphere;
*out-of-view eps*: a feature left the image; *arm collision eps*: episodes where a sphere
touched the arm (`info["collision"]`, capsule ground truth; `-` in a leaderboard run before
the column existed); *final error px*: mean over episodes of the
last step's error; *time in goal*: fraction of the steps after first reaching the goal spent
in it (episodes that reached it); *stalled steps*: steps where the shield intervened, the
executed twist was below 0.01 of full scale and the goal did not hold (summed over
episodes); *steps to converge*: first goal step (episodes that reached it); *intervention
rate*: steps where the shield changed the action; *infeasible steps*: steps where no twist
met every certificate (the least-violating one was applied); *cert. violations*: fraction of
(step, feature, obstacle) certificates of the shield's own model, evaluated at the true
state with the shield's twist, that are violated, over all steps with an obstacle in front /
over the steps where the shield intervened, to compare with *1 - sigma* (the per-step,
per-feature probability the PrCBC modes promise; `cbc` promises none); *shield p50 / p99 us*:
median and 99th percentile of the shield's solve time per step; *controller fallback steps*:
steps where the controller could not apply its law and played its fallback action
(`agents.base.FALLBACK_REASONS`), summed over episodes: a cell where it is close to the
step count measures the fallback, not the controller.
"""


def write_benchmark_doc(doc: dict, doc_path: str | Path | None = None, img_dir: str | Path | None = None,
                        source: str = "a leaderboard.json") -> Path:
    """Write the benchmark page (default ``docs/BENCHMARK.md``) and its scene figures (default
    ``docs/img/benchmark_<scene>.png``) from the leaderboard document ``doc``; returns the page."""
    doc_path = Path(doc_path) if doc_path is not None else ROOT / "docs" / "BENCHMARK.md"
    img_dir = Path(img_dir) if img_dir is not None else doc_path.parent / "img"
    for scene in doc["scenes"]:
        plot_scene(doc, scene, img_dir / figure_name(scene))
    prefix = Path(_relpath(img_dir, doc_path.parent)).as_posix().rstrip("/") + "/"
    body = leaderboard_markdown(doc, prefix).split("\n", 3)[3]  # drop the title and run line: the intro has them
    doc_path.write_text(DOC_INTRO.format(source=source, run_line=_run_line(doc)) + "\n" + body)
    return doc_path


def _relpath(path: Path, start: Path) -> str:
    import os

    return os.path.relpath(path.resolve(), start.resolve())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m agents.leaderboard", description="Write docs/BENCHMARK.md and "
                                 "its figures from a benchmark leaderboard.json.")
    ap.add_argument("leaderboard", help="a leaderboard.json written by evaluate.py --suite benchmark")
    ap.add_argument("--doc", default=None, help="page to write (default: docs/BENCHMARK.md)")
    ap.add_argument("--img-dir", default=None, help="folder of the figures (default: img/ beside the page)")
    args = ap.parse_args(argv)
    try:
        doc = json.loads(Path(args.leaderboard).read_text())
    except (OSError, ValueError) as e:
        print(f"agents.leaderboard: error: cannot read {args.leaderboard!r}: {e}", file=sys.stderr)
        return 2
    if not isinstance(doc, dict) or doc.get("suite") != "benchmark":
        print(f"agents.leaderboard: error: {args.leaderboard!r} is not a benchmark leaderboard.json", file=sys.stderr)
        return 2
    path = write_benchmark_doc(doc, args.doc, args.img_dir, source=Path(args.leaderboard).name)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
