"""Paper-style figures (matplotlib, ``Agg`` backend): Fig. 2-4 equivalents.

* :func:`plot_episode` -- image-plane trajectories of the ``n`` features at an early step,
  at the closest approach of an obstacle and at the end, with the circle of every obstacle
  in front of the camera and a legend for the start (red squares) and desired (blue
  squares) features; the minimum feature-obstacle
  distance ``Dis`` against time in seconds (``t = step * dt``) with the zero safety line and
  the 3-D occluded and arm-collision steps marked (:func:`plot_min_distance`); the feature
  error against time.
* :func:`plot_trials` -- the multi-trial summary of ``Dis`` (mean and spread per trial),
  coloured by obstacle start position when the trials cycle through ``period`` of them.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

COLORS = ("tab:red", "tab:green", "tab:purple", "tab:orange")


def feature_color(i: int, n: int) -> str | tuple:
    """Colour of feature ``i`` of ``n``: the paper's four colours for ``n <= 4``, else ``tab10``/``tab20``."""
    if n <= len(COLORS):
        return COLORS[i]
    return plt.get_cmap("tab10" if n <= 10 else "tab20")(i % (10 if n <= 10 else 20))


def _pixels(s: np.ndarray, ctx: dict) -> np.ndarray:
    return s * ctx["focal_px"] + np.asarray(ctx["principal_point"])


def trace_obstacles(trace: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(centres (T, M, 2), radii (T, M))`` of a trace; a one-obstacle trace written before
    issue 12 (``(T, 2)`` and ``(T,)``) reads as ``M = 1``."""
    T = len(trace["feature_error_px"])
    centers = np.asarray(trace["obstacle_center"], float).reshape(T, -1, 2)
    radii = np.asarray(trace["obstacle_radius"], float).reshape(T, -1)
    if radii.shape[1] != centers.shape[1]:
        raise ValueError(f"trace has {centers.shape[1]} obstacle centres but {radii.shape[1]} radii per step")
    return centers, radii


def plot_image_plane(ax, trace: dict, ctx: dict, step: int, title: str = "") -> None:
    """Feature trajectories up to ``step`` in pixels, with every obstacle's disc at ``step``.

    Red squares: the features at the start; blue squares: the desired features (legend);
    a black cross: a feature occluded (3-D) at ``step``. An obstacle slot with radius
    ``<= 0`` at ``step`` (behind the camera or absent) is not drawn; each drawn disc is
    labelled with its slot number.
    """
    T = len(trace["feature_error_px"])
    step = int(min(step, T - 1))
    f = ctx["focal_px"]
    n = np.asarray(trace["true_features"]).shape[1] // 2
    q = _pixels(np.asarray(trace["true_features"]).reshape(T, n, 2), ctx)
    qd = _pixels(np.asarray(trace["desired_features"][0]).reshape(n, 2), ctx)
    w, h = ctx["image_size"]
    for i in range(n):
        color = feature_color(i, n)
        ax.plot(q[: step + 1, i, 0], q[: step + 1, i, 1], color=color, lw=1.2)
        ax.plot(*q[0, i], "s", mfc="none", mec="red", ms=9 if n <= 4 else 6, label="start" if i == 0 else None)
        ax.plot(*qd[i], "s", mfc="none", mec="blue", ms=9 if n <= 4 else 6, label="desired" if i == 0 else None)
        ax.annotate(str(i + 1), q[step, i], color=color, fontsize=11 if n <= 4 else 8, weight="bold",
                    xytext=(4, 4), textcoords="offset points")
        if trace["occluded"][step, i]:
            ax.plot(*q[step, i], "x", color="k", ms=10, mew=2)
    centers, radii = trace_obstacles(trace)
    M = centers.shape[1]
    for o in range(M):
        if not (radii[step, o] > 0.0):
            continue
        c = _pixels(centers[step, o], ctx)
        ax.add_patch(plt.Circle(c, f * radii[step, o], fill=False, color="k", lw=2))
        if M > 1:
            ax.annotate(f"o{o + 1}", c, color="k", fontsize=8, ha="center", va="center")
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.set_title(title or f"step {step}")
    ax.legend(loc="lower right", fontsize=7)


def plot_episode(trace: dict, out_dir: str | Path, ctx: dict, early_step: int = 11, title: str = "",
                 dt: float = 0.02) -> list[Path]:
    """Write ``trajectories.png``, ``min_distance.png`` and ``feature_error.png`` into ``out_dir``.

    ``dt`` is the control period in seconds: trace row ``k`` (``k`` steps after the reset)
    is plotted at ``t = k dt``.
    """
    if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt = {dt!r} must be a finite number of seconds > 0")
    out = Path(out_dir)
    paths = []
    T = len(trace["feature_error_px"])
    dis_all = np.where(np.isfinite(trace["min_distance_px"]), trace["min_distance_px"], np.inf)
    closest = int(np.argmin(dis_all))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    early = min(early_step, T - 1)
    plot_image_plane(axes[0], trace, ctx, early, f"{title}: t = {early * dt:.2f} s (step {early})")
    plot_image_plane(axes[1], trace, ctx, closest,
                     f"closest approach: t = {closest * dt:.2f} s, Dis {dis_all[closest]:.0f} px")
    plot_image_plane(axes[2], trace, ctx, T - 1, f"t = {(T - 1) * dt:.2f} s (end, step {T - 1})")
    fig.tight_layout()
    paths.append(out / "trajectories.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)

    t = np.arange(T) * dt
    time_label = f"time (s); 1 step = {dt * 1000:g} ms"
    fig, ax = plt.subplots(figsize=(5, 3.2))
    plot_min_distance(ax, trace, dt, title)
    fig.tight_layout()
    paths.append(out / "min_distance.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 3.2))
    n = np.asarray(trace["true_features"]).shape[1] // 2
    e = (np.asarray(trace["true_features"]) - np.asarray(trace["desired_features"])).reshape(T, n, 2) * ctx["focal_px"]
    for i in range(n):
        ax.plot(t, e[:, i, 0], color=feature_color(i, n), lw=1, label=f"u{i + 1}")
        ax.plot(t, e[:, i, 1], color=feature_color(i, n), lw=1, ls="--", label=f"v{i + 1}")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel(time_label)
    ax.set_ylabel("feature error (px)")
    ax.set_title(title)
    ax.legend(fontsize=7 if n <= 4 else 5, ncol=4 if n <= 4 else 6)
    fig.tight_layout()
    paths.append(out / "feature_error.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)
    return paths


def plot_min_distance(ax, trace: dict, dt: float, title: str = "") -> None:
    """``Dis`` at the true state over time, the safety line, and the steps the 3-D ground truth
    flags: black dots where a feature is occluded, red crosses where the sphere touches the
    arm (``trace["collision"]``, the env's capsule ground truth; traces without it have none)."""
    T = len(trace["min_distance_px"])
    t = np.arange(T) * dt
    dis = np.where(np.isfinite(trace["min_distance_px"]), trace["min_distance_px"], np.nan)
    ax.plot(t, dis, color="tab:blue", label="Dis (true state)")
    ax.axhline(0.0, color="red", ls="--", label="occlusion-free safety line")
    occ = np.asarray(trace["occluded"], bool).any(axis=1)
    if occ.any():
        ax.plot(t[occ], dis[occ], ".", color="k", ms=4, label="3-D occluded")
    col = np.asarray(trace.get("collision", np.zeros(T, bool)), bool).reshape(T)
    if col.any():
        ax.plot(t[col], dis[col], "x", color="tab:red", ms=6, label="arm collision (3-D)")
    ax.set_xlabel(f"time (s); 1 step = {dt * 1000:g} ms")
    ax.set_ylabel("min feature-obstacle distance (px)")
    ax.set_title(title)
    ax.legend(fontsize=8)


def plot_trials(labels: list[str], dis_means: list[float], dis_stds: list[float], dis_mins: list[float],
                path: str | Path, title: str = "", period: int | None = None) -> Path:
    """Bar chart of the per-trial mean ``Dis`` with its spread, and the per-trial minimum.

    ``period``: trial ``i`` used obstacle start position ``i mod period`` (the paper's
    50 trials: 5 positions x 10 seeds); the bars are then coloured by start position and
    the x label says so, so the repeating pattern reads as what it is. The safety line
    ``Dis = 0`` is drawn solid and kept inside the axes (the y range always includes 0).
    """
    if period is not None and (not isinstance(period, int) or period <= 0):
        raise ValueError(f"period = {period!r} must be a positive integer or None")
    fig, ax = plt.subplots(figsize=(max(6, 0.18 * len(labels)), 3.5))
    x = np.arange(len(labels))
    if period is None or period == 1:
        ax.bar(x, dis_means, yerr=dis_stds, color="tab:blue", alpha=0.7, capsize=2, label="mean Dis +- std")
        ax.set_xlabel("trial")
    else:
        colors = plt.get_cmap("tab10")
        for k in range(period):
            sel = x[x % period == k]
            ax.bar(sel, np.asarray(dis_means)[sel], yerr=np.asarray(dis_stds)[sel], color=colors(k % 10), alpha=0.7,
                   capsize=2, label=f"start position {k}")
        ax.set_xlabel(f"trial i (obstacle start position i mod {period}, noise seed i)")
    ax.plot(x, dis_mins, "v", color="k", ms=4, label="min Dis")
    ax.axhline(0.0, color="red", ls="-", lw=2.0, zorder=3, label="safety line Dis = 0")
    top = max([0.0, *(np.asarray(dis_means) + np.asarray(dis_stds)), *dis_mins])
    bottom = min([0.0, *(np.asarray(dis_means) - np.asarray(dis_stds)), *dis_mins])
    margin = 0.08 * (top - bottom) if top > bottom else 1.0
    ax.set_ylim(bottom - margin, top + margin)
    ax.set_xticks(x[:: max(1, len(x) // 10)])
    ax.set_ylabel("Dis (px): bar mean +- std")
    ax.set_title(title)
    ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.2))  # below: bars stay visible
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)


def read_scalars(run_dir: str | Path, tags: tuple[str, ...]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{tag: (steps, values)}`` from the TensorBoard event files under ``run_dir``."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: dict[str, tuple[list, list]] = {t: ([], []) for t in tags}
    for events in sorted(Path(run_dir).rglob("events.out.tfevents*")):
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in tags:
            if tag in acc.Tags().get("scalars", []):
                for e in acc.Scalars(tag):
                    out[tag][0].append(e.step)
                    out[tag][1].append(e.value)
    return {t: (np.asarray(s), np.asarray(v)) for t, (s, v) in out.items()}


def plot_learning_curves(runs: dict[str, str | Path], path: str | Path,
                         tags: tuple[str, ...] = ("safety/success_rate", "safety/intervention_rate",
                                                  "safety/occlusion_episode")) -> Path:
    """One panel per tag, one line per run (``{label: run_dir}``), against timesteps."""
    fig, axes = plt.subplots(1, len(tags), figsize=(4.2 * len(tags), 3.3))
    for label, run_dir in runs.items():
        data = read_scalars(run_dir, tags)
        for ax, tag in zip(np.atleast_1d(axes), tags, strict=True):
            steps, values = data[tag]
            if steps.size:
                ax.plot(steps, values, label=label, lw=1.2)
    for ax, tag in zip(np.atleast_1d(axes), tags, strict=True):
        ax.set_xlabel("timesteps")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
        ax.set_title(tag.split("/")[-1].replace("_", " "))
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)
