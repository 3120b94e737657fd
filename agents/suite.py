"""Suites of evaluation configs: the paper's runs, the study, the benchmark leaderboard.

Suites are looked up by name in the registry :data:`SUITES` (``evaluate.py --suite NAME``):
each :class:`Suite` has a ``validate`` function that builds (and so checks) all its configs
without running anything, a ``run`` function, and the extra options it accepts beyond the
common ``episodes``, ``workers``, ``max_steps``, ``progress``, ``command_line``. A module
adds its own suite with :func:`register_suite` when imported; modules listed in
:data:`SUITE_MODULES` are imported by :func:`get_suite` / :func:`suite_names`, so their
suites are available on the command line without ``agents.suite`` importing them up front.

``python evaluate.py --suite benchmark --out DIR`` runs the leaderboard grid
(:mod:`agents.benchmark`).

``python evaluate.py --suite study --out DIR`` runs the study beyond the paper
(:func:`study_configs`: calibration against sigma, conservatism against noise, baselines).

``python evaluate.py --suite paper --out DIR`` runs every ``configs/paper/*.yaml`` run (in
the order of :data:`PAPER_RUNS`), each through :func:`agents.evaluation.run_evaluation`
into ``DIR/<name>/``, then writes ``DIR/paper_results.md`` and ``DIR/paper_results.json``
(one row per config) and ``DIR/trials_50.png`` (the 50-trial summary of ``Dis``), and
checks the paper's claims against the numbers (:func:`paper_claims`).
"""

from __future__ import annotations

import csv
import importlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from agents.evaluation import EvalConfig, _jsonable, markdown_table, run_evaluation

ROOT = Path(__file__).resolve().parents[1]
PAPER_RUNS = ("cbc_no_noise", "cbc_noise", "prcbc_noise", "no_shield_noise", "prcbc_50_trials", "cbc_no_noise_drift",
              "prcbc_noise_drift")
TABLE_KEYS = ("episodes", "success_rate", "reached_rate", "occlusion_episodes", "occluded_step_fraction",
              "min_distance_px_min", "min_distance_px_mean", "min_distance_px_var", "steps_to_success_mean",
              "intervention_rate", "infeasible_steps", "filter_time_us_median")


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
    """Each claim of the paper with the measured figure and whether it reproduced.

    The paper's "converges" is judged on ``reached_rate`` (the error reached the threshold),
    its own meaning; the held ``success_rate`` is shown beside it.
    """

    def get(run, key):
        return results.get(run, {}).get(key)

    def reached(run):  # summaries written before reached_rate existed: success meant reached
        value = get(run, "reached_rate")
        return get(run, "success_rate") if value is None else value

    claims = []

    def add(claim, run, measured, ok):
        if run in results:
            claims.append({"claim": claim, "run": run, "measured": measured, "reproduced": bool(ok)})

    add("CBC without noise never occludes", "cbc_no_noise",
        f"occlusion_episodes={get('cbc_no_noise', 'occlusion_episodes')}",
        get("cbc_no_noise", "occlusion_episodes") == 0)
    add("CBC without noise converges", "cbc_no_noise",
        f"reached_rate={reached('cbc_no_noise')} (held success_rate={get('cbc_no_noise', 'success_rate')}), "
        f"steps={get('cbc_no_noise', 'steps_to_success_mean')}",
        reached("cbc_no_noise") == 1.0)
    add("CBC with noise gets occluded", "cbc_noise",
        f"occlusion_episodes={get('cbc_noise', 'occlusion_episodes')}/{get('cbc_noise', 'episodes')}",
        (get("cbc_noise", "occlusion_episodes") or 0) > 0)
    add("PrCBC (sigma 0.8) with noise never occludes", "prcbc_noise",
        f"occlusion_episodes={get('prcbc_noise', 'occlusion_episodes')}/{get('prcbc_noise', 'episodes')}",
        get("prcbc_noise", "occlusion_episodes") == 0)
    add("PrCBC (sigma 0.8) with noise converges by step 400", "prcbc_noise",
        f"reached_rate={reached('prcbc_noise')} (held success_rate={get('prcbc_noise', 'success_rate')}), "
        f"steps={get('prcbc_noise', 'steps_to_success_mean')}",
        reached("prcbc_noise") == 1.0)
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
              max_steps: int | None = None, progress: bool = True, command_line: str = "",
              **options) -> dict[str, Any]:
    """Run the registered suite ``name`` into ``out_dir`` and write its results files; returns them.

    ``options`` are the suite's extra options (:attr:`Suite.options`, e.g. ``backend``).

    Raises:
        ConfigError: for an unknown suite or an option the suite does not take.
    """
    suite = get_suite(name)
    suite.check_options(options)
    return suite.run(out_dir, episodes=episodes, workers=workers, max_steps=max_steps, progress=progress,
                     command_line=command_line, **options)


def run_paper(out_dir: str | Path, *, episodes: int | None = None, workers: int | None = None,
              max_steps: int | None = None, progress: bool = True, command_line: str = "",
              backend: str = "local", address: str | None = None) -> dict[str, Any]:
    """Run :func:`paper_configs` into ``out_dir``; write ``paper_results.json``/``.md`` and the
    50-trial figure; returns the results document."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = {}
    cfgs = paper_configs(episodes, workers, max_steps)
    with _suite_backend(backend, address, cfgs) as runner:
        for cfg in cfgs:
            summary = run_evaluation(cfg, out / cfg.name, progress=progress, command_line=command_line,
                                     backend=runner)
            results[cfg.name] = {k: summary[k] for k in TABLE_KEYS}
    wall = time.perf_counter() - t0
    claims = paper_claims(results)
    doc = {"suite": "paper", "wall_time_s": wall, "command": command_line, "results": results, "claims": claims}
    (out / "paper_results.json").write_text(json.dumps(_jsonable(doc), indent=2))
    (out / "paper_results.md").write_text(results_markdown(results, claims, wall, command_line))
    trials = out / "prcbc_50_trials" / "episodes.csv"
    if trials.is_file():
        plot_trials_csv(trials, out / "trials_50.png")
    return doc


class _NoBackend:
    """Stands for "each run starts its own pool" (``backend=None`` in ``run_evaluation``)."""

    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return None


def _suite_backend(backend: str, address: str | None, cfgs: list[EvalConfig]):
    """The backend a suite shares over its runs: with ``"local"``, ``None`` (each run keeps
    its own ``workers`` count, as the paper configs set it per run); else the Ray backend."""
    from agents.backends import make_backend

    if backend == "local":
        make_backend(backend, address=address)  # validates: --address needs ray
        return _NoBackend()
    return make_backend(backend, address=address)


def results_markdown(results: dict, claims: list, wall: float, command: str) -> str:
    lines = [f"# Paper runs ({command or 'evaluate.py --suite paper'}; wall time {wall:.0f} s)", ""]
    lines += markdown_table(results, TABLE_KEYS)
    lines += ["", "| paper claim | run | measured | reproduced |", "|---|---|---|---|"]
    for c in claims:
        lines.append(f"| {c['claim']} | {c['run']} | {c['measured']} | {'yes' if c['reproduced'] else 'NO'} |")
    return "\n".join(lines) + "\n"


def plot_trials_csv(csv_path: Path, png_path: Path) -> Path:
    """``plot_trials`` of an ``episodes.csv``; the start-position period is the number of
    ``reset_options`` in the ``config.yaml`` beside it (episode ``i`` uses option ``i mod n``)."""
    import yaml

    from agents.plots import plot_trials

    with open(csv_path) as fh:
        rows = list(csv.DictReader(fh))
    cfg_path = Path(csv_path).with_name("config.yaml")
    options = (yaml.safe_load(cfg_path.read_text()) or {}).get("reset_options") if cfg_path.is_file() else None
    period = len(options) if options else None
    labels = [r["episode"] for r in rows]
    means = [float(r["dis_mean_px"]) for r in rows]
    stds = [float(r["dis_var_px"]) ** 0.5 for r in rows]
    mins = [float(r["dis_min_px"]) for r in rows]
    return plot_trials(labels, means, stds, mins, png_path, title=f"PrCBC, {len(rows)} trials: Dis per trial",
                       period=period)


# ---------------------------------------------------------------------- beyond the paper
STUDY_SIGMAS = (0.5, 0.8, 0.9, 0.95, 0.99)
STUDY_NOISE_PX = (0.0, 1.0, 3.1622776601683795, 6.0)
STUDY_VARIANTS = ("prcbc", "prcbc_tight", "prcbc_robust")
STUDY_KEYS = ("episodes", "success_rate", "reached_rate", "occlusion_episodes", "occluded_step_fraction",
              "out_of_view_episodes", "min_distance_px_min", "steps_to_success_mean", "intervention_rate",
              "infeasible_steps", "certificate_violation_rate", "certificate_violation_rate_active",
              "filter_time_us_median")


def study_configs(episodes: int = 50, workers: int | None = None, max_steps: int | None = None) -> list[EvalConfig]:
    """Calibration (sigma sweep), conservatism (noise sweep) and baselines, MPC expert throughout.

    Every config uses the default randomised scene (``configs/env/default.yaml``), the
    library's shield defaults (gamma 3, cone radius, obstacle drift, FoV barriers) and
    seeds ``0..episodes-1``, so all points share the same episodes.
    """
    base = dict(episodes=episodes, seed=0, controller="mpc", workers=workers or 0, max_steps=max_steps)
    cfgs = []
    for variant in STUDY_VARIANTS:
        for sigma in STUDY_SIGMAS:
            cfgs.append(EvalConfig(name=f"calib_{variant}_s{sigma}", shield=variant,
                                   shield_params={"confidence": sigma}, **base))
        for noise in STUDY_NOISE_PX:
            if noise == 3.1622776601683795:
                continue  # the sigma = 0.9 point of the calibration sweep is this one
            cfgs.append(EvalConfig(name=f"noise_{variant}_n{noise:g}", shield=variant,
                                   shield_params={"confidence": 0.9}, env_overrides={"noise_std_px": noise}, **base))
    cfgs.append(EvalConfig(name="baseline_mpc_none", shield="none", **base))
    cfgs.append(EvalConfig(name="baseline_ibvs_none", shield="none", **{**base, "controller": "ibvs"}))
    cfgs.append(EvalConfig(name="baseline_mpc_cbc", shield="cbc", **base))
    cfgs.append(EvalConfig(name="baseline_mpc_cbc_paper", shield="cbc",
                           shield_params={"fov": False, "radius_model": "disc", "obstacle_drift": False}, **base))
    cfgs.append(EvalConfig(name="baseline_mpc_prcbc_paper", shield="prcbc",
                           shield_params={"confidence": 0.9, "fov": False, "radius_model": "disc",
                                          "obstacle_drift": False}, **base))
    return cfgs


def run_study(out_dir: str | Path, *, episodes: int | None = 50, workers: int | None = None,
              max_steps: int | None = None, progress: bool = True, command_line: str = "", backend: str = "local",
              address: str | None = None) -> dict[str, Any]:
    """Run :func:`study_configs`; write ``study_results.json``/``.md`` and the figures."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = {}
    cfgs = study_configs(episodes or 50, workers, max_steps)
    with _suite_backend(backend, address, cfgs) as runner:
        for cfg in cfgs:
            summary = run_evaluation(cfg, out / cfg.name, progress=progress, plots=False, command_line=command_line,
                                     backend=runner)
            results[cfg.name] = {k: summary.get(k) for k in STUDY_KEYS}
    wall = time.perf_counter() - t0
    doc = {"suite": "study", "wall_time_s": wall, "command": command_line, "results": results}
    (out / "study_results.json").write_text(json.dumps(_jsonable(doc), indent=2))
    lines = [f"# Study ({command_line or 'evaluate.py --suite study'}; wall time {wall:.0f} s)", ""]
    lines += markdown_table(results, STUDY_KEYS)
    (out / "study_results.md").write_text("\n".join(lines) + "\n")
    plot_study(results, out)
    return doc


def calibration_points(results: dict, variant: str) -> tuple[list[float], list[float | None], list[float]]:
    """``(sigmas, measured certificate-violation rates on intervened steps, occlusion-episode rates)``."""
    sig, viol, occ = [], [], []
    for sigma in STUDY_SIGMAS:
        r = results.get(f"calib_{variant}_s{sigma}")
        if r is None:
            continue
        sig.append(sigma)
        viol.append(r["certificate_violation_rate_active"])
        occ.append(r["occlusion_episodes"] / r["episodes"])
    return sig, viol, occ


def plot_study(results: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    s = np.linspace(0.45, 1.0, 50)
    axes[0].plot(s, 1 - s, "k--", label="ideal: 1 - sigma")
    for variant in STUDY_VARIANTS:
        sig, viol, occ = calibration_points(results, variant)
        if sig:
            axes[0].plot(sig, [np.nan if v is None else v for v in viol], "o-", label=variant)
            axes[1].plot(sig, occ, "o-", label=variant)
    axes[0].set_xlabel("confidence sigma")
    axes[0].set_ylabel("P(true certificate violated | shield active)")
    axes[0].set_yscale("symlog", linthresh=1e-3)
    axes[0].legend(fontsize=8)
    axes[0].set_title("calibration of the chance constraint")
    axes[1].set_xlabel("confidence sigma")
    axes[1].set_ylabel("fraction of episodes with a 3-D occlusion")
    axes[1].legend(fontsize=8)
    axes[1].set_title("episode occlusion rate")
    fig.tight_layout()
    fig.savefig(out / "calibration.png", dpi=90)
    plt.close(fig)

    # conservatism: how much the shield acts, and how far it keeps the obstacle, per noise level
    panels = (("intervention_rate", "intervention rate"), ("min_distance_px_min", "min Dis over 50 episodes (px)"),
              ("steps_to_success_mean", "steps to converge (mean)"))
    fig, axes = plt.subplots(1, len(panels), figsize=(13, 3.6))
    for variant in STUDY_VARIANTS:
        rows = []
        for noise in STUDY_NOISE_PX:
            name = (f"calib_{variant}_s0.9" if noise == 3.1622776601683795 else f"noise_{variant}_n{noise:g}")
            if name in results:
                rows.append((noise, results[name]))
        for ax, (key, label) in zip(axes, panels, strict=True):
            ax.plot([n for n, _ in rows], [np.nan if r[key] is None else r[key] for _, r in rows], "o-",
                    label=variant)
            ax.set_xlabel("pixel noise std (px)")
            ax.set_ylabel(label)
    for ax in axes:
        ax.legend(fontsize=8)
    fig.suptitle("conservatism at sigma = 0.9 (MPC expert, 50 episodes per point)")
    fig.tight_layout()
    fig.savefig(out / "conservatism.png", dpi=90)
    plt.close(fig)


# ---------------------------------------------------------------------- the registry
@dataclass(frozen=True)
class Suite:
    """A named suite of evaluation runs.

    Attributes:
        name: the ``--suite`` name.
        run: ``run(out_dir, *, episodes, workers, max_steps, progress, command_line, **options)``;
            runs the suite, writes its results files, returns its results document.
        validate: ``validate(episodes, workers, max_steps, **options)``; builds every config
            of the suite (raising ``ValueError`` / ``ConfigError`` on a bad one) and runs nothing.
        description: one line for ``--help``.
        options: the extra keyword options ``run`` and ``validate`` accept (e.g. ``"backend"``).
    """

    name: str
    run: Callable[..., dict]
    validate: Callable[..., Any]
    description: str = ""
    options: tuple[str, ...] = ()

    def check_options(self, options: dict) -> None:
        """Raise :class:`ConfigError` naming an option this suite does not take."""
        from agents.errors import ConfigError

        bad = sorted(set(options) - set(self.options))
        if bad:
            raise ConfigError(f"suite {self.name!r} does not take {bad}; it takes {list(self.options) or 'none'}")


#: The registered suites by name (:func:`register_suite`).
SUITES: dict[str, Suite] = {}
#: Modules that register further suites when imported (imported on the first lookup; a
#: module that does not exist in this checkout is skipped).
SUITE_MODULES: tuple[str, ...] = ("agents.sweeps", "agents.arm_suite")
_loaded_modules: set[str] = set()


def register_suite(suite: Suite) -> Suite:
    """Add ``suite`` to :data:`SUITES` (``evaluate.py --suite NAME`` finds it); returns it.

    Raises:
        ValueError: if another suite already has that name.
    """
    if suite.name in SUITES and SUITES[suite.name] is not suite:
        raise ValueError(f"a suite named {suite.name!r} is already registered")
    SUITES[suite.name] = suite
    return suite


def _load_suite_modules() -> None:
    for module in SUITE_MODULES:
        if module in _loaded_modules:
            continue
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name != module:  # the module exists but something it imports is missing: a real error
                raise
        _loaded_modules.add(module)


def suite_names() -> list[str]:
    """Names of every registered suite, :data:`SUITE_MODULES` included."""
    _load_suite_modules()
    return list(SUITES)


def get_suite(name: str) -> Suite:
    """The registered suite ``name``.

    Raises:
        ConfigError: naming the valid suites if there is none of that name.
    """
    from agents.errors import ConfigError

    _load_suite_modules()
    if name not in SUITES:
        raise ConfigError(f"unknown suite {name!r}; available: {list(SUITES)}")
    return SUITES[name]


def _validate_paper(episodes, workers, max_steps, backend="local", address=None):
    from agents.backends import make_backend

    make_backend(backend, address=address)
    return paper_configs(episodes, workers, max_steps)


def _validate_study(episodes, workers, max_steps, backend="local", address=None):
    from agents.backends import make_backend

    make_backend(backend, address=address)
    return study_configs(episodes or 50, workers, max_steps)


def _run_benchmark(out_dir, **kwargs):
    from agents.benchmark import run_benchmark

    return run_benchmark(out_dir, **kwargs)


def _validate_benchmark(episodes, workers, max_steps, quick=False, backend="local", address=None, resume=False):
    from agents.backends import make_backend
    from agents.benchmark import BENCHMARK_EPISODES, QUICK_EPISODES, benchmark_cells

    make_backend(backend, address=address)
    n = episodes if episodes is not None else (QUICK_EPISODES if quick else BENCHMARK_EPISODES)
    return benchmark_cells(episodes=n, workers=max(1, workers or 1), max_steps=max_steps)


_BACKEND_OPTIONS = ("backend", "address")
register_suite(Suite("paper", run_paper, _validate_paper, "the paper's runs (configs/paper/*.yaml) and its claims",
                     _BACKEND_OPTIONS))
register_suite(Suite("study", run_study, _validate_study,
                     "calibration against sigma, conservatism against noise, baselines", _BACKEND_OPTIONS))
register_suite(Suite("benchmark", _run_benchmark, _validate_benchmark,
                     "the leaderboard: controllers x shields x scenes (agents.benchmark)",
                     ("quick", "resume") + _BACKEND_OPTIONS))
