"""Image features (issue 14): the detector's error study, the shield's calibration, the camera figure.

    python tools/perception_study.py errors  [--states 500] [--seed 0] [--image-scale 1.0]
                                             [--out benchmarks/results/perception]
    python tools/perception_study.py figure  [--out docs/img/perception_camera_view.png]
    python tools/perception_study.py drift   [--episodes 3] [--image-scale 0.5]   (Kalman drift vs truth, IBVS)

``errors`` draws ``--states`` seeded states of ``OcclusionIBVS-v0`` in image mode (640x480):
the camera between the start and the goal pose (``q = q0 + a (q* - q0) + U(+-3 deg)`` per
joint, all features in view), the sphere either near a random feature's line of sight
(60 %: at a fraction ``U(0.3, 0.8)`` of its depth, moved ``U(0, 2.5) R`` sideways) or
anywhere between the camera and the target (40 %: depth ``U(0.15, 0.45)`` m, centre within
1.2 times the image; a sphere partly hidden *behind* the board is outside the study: the
cone fit assumes its silhouette is cut by the image border only). Each state is rendered
twice: once with the sphere parked out of view (the tracker labels the markers, as after a
clear first image) and once with it in place; the second image's detections are compared
with the env's 3-D truth. It writes
``errors.json`` (every record), ``summary.json`` (the statistics and the calibration: the
first half of the states calibrates, the second half tests the coverage at every
``sigma``), and ``docs/img/perception_error.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import occlusion_ibvs_env  # noqa: E402,F401
from occlusion_ibvs_env.config_tools import ConfigError  # noqa: E402
from occlusion_ibvs_env.perception import STATUS_MISSING, STATUS_OK, STATUS_SUSPECT  # noqa: E402
from safety.calibration import (  # noqa: E402
    calibrated_noise_std,
    conformal_quantile,
    gaussian_noise_std,
    pair_scores,
    unit_radius,
)

SIGMAS = (0.5, 0.8, 0.9, 0.95, 0.99)
PARK = (0.95, 0.8, 0.2)   # out of the camera's view at every sampled pose


def _env(scale: float = 1.0):
    return gym.make("OcclusionIBVS-v0", features_from="image", image_scale=scale, obstacle_motion="static",
                    obstacle_speed=0.0, obstacle_start_jitter=0.0, obstacle_speed_jitter=0.0,
                    initial_joint_noise_deg=0.0, noise_std_px=0.0)


def _draw_pose(u, rng):
    q0, q1 = np.array(u.config.initial_joint_angles_deg), np.array(u.config.desired_joint_angles_deg)
    for _ in range(200):
        q = q0 + rng.uniform(0, 1) * (q1 - q0) + rng.uniform(-3, 3, 6)
        if np.all(u._visible(np.radians(q))):
            return q
    raise RuntimeError("no pose with every feature in view")


def _draw_obstacle(u, rng):
    """World position of the sphere for the current camera pose (module docstring)."""
    T = u.camera_pose
    R = u.obstacles[0].radius
    if rng.uniform() < 0.6:
        P = u.camera.to_camera(T, u.target_world)[rng.integers(u.n_features)]
        Q = P * rng.uniform(0.3, 0.8)
        d = rng.normal(size=3)
        d -= (d @ P) / (P @ P) * P
        Q = Q + d / np.linalg.norm(d) * rng.uniform(0, 2.5) * R
        kind = "near_line_of_sight"
    else:
        Z = rng.uniform(0.15, 0.45)   # in front of the target (at 0.5-0.8 m), as in every scene
        x0, x1, y0, y1 = u.config.image_bounds
        Q = np.array([rng.uniform(1.2 * x0, 1.2 * x1) * Z, rng.uniform(1.2 * y0, 1.2 * y1) * Z, Z])
        kind = "anywhere"
    return T[:3, :3] @ Q + T[:3, 3], kind


def collect(states: int, seed: int, scale: float = 1.0) -> list[dict]:
    env = _env(scale)
    u = env.unwrapped
    rng = np.random.default_rng(seed)
    f = u.config.focal_px
    records = []
    board_normal_world = u._T_desired[:3, 2]
    while len(records) < states:
        q = _draw_pose(u, rng)
        try:
            env.reset(seed=0, options={"initial_joint_angles_deg": tuple(q), "obstacle_start": PARK,
                                       "obstacle_end": (PARK[0], PARK[1] + 0.01, PARK[2])})
        except ConfigError:
            continue
        world, kind = _draw_obstacle(u, rng)
        u.obstacles[0].position = np.asarray(world, dtype=float)
        obs, _, _, _, info = env.step(np.zeros(6, np.float32))
        P = u.camera.to_camera(u.camera_pose, u.target_world)
        C = u._obstacle_cams[0]
        true = info["true_features"].reshape(-1, 2)
        meas = obs["features"].reshape(-1, 2).astype(float)
        centroid = np.asarray(info["feature_detected"], dtype=float).reshape(-1, 2)
        n_cam = u.camera_pose[:3, :3].T @ board_normal_world
        rec = {"kind": kind, "features": []}
        R_true = info["true_obstacle_radii"][0]
        so = np.asarray(info["true_obstacle_center"], dtype=float)
        for i in range(u.n_features):
            ray = P[i] / np.linalg.norm(P[i])
            rec["features"].append({
                "err_px": ((meas[i] - true[i]) * f).tolist(),
                # the marker's own centroid (what a suspect marker reported before it read its
                # PnP reprojection); None where missing
                "centroid_err_px": ((centroid[i] - true[i]) * f).tolist() if np.isfinite(centroid[i]).all()
                else None,
                "status": int(info["feature_status"][i]),
                "occluded": bool(info["occluded"][i]),
                "depth": float(P[i, 2]),
                "depth_err": float(obs["feature_depths"][i] - P[i, 2]),
                "view_angle_deg": float(np.degrees(np.arccos(min(1.0, abs(ray @ n_cam))))),
                "edge_distance_px": float((np.linalg.norm(true[i] - so) - R_true) * f) if C[2] > 1e-3 else None,
            })
        det = bool(info["obstacle_detected"])
        rec["obstacle"] = {
            "detected": det, "depth": float(C[2]),
            "in_image": bool(np.all(np.abs(so * f) < (320 - R_true * f, 240 - R_true * f))) if C[2] > 1e-3 else False,
            "centre_err_px": ((obs["obstacle_center"].astype(float) - so) * f).tolist() if det else None,
            "depth_err": float(obs["obstacle_depth"][0] - C[2]) if det else None,
            "radius_err_px": float((obs["obstacle_radius"][0] - R_true) * f) if det else None,
        }
        records.append(rec)
    env.close()
    return records


def _stats(x) -> dict:
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return {"n": 0}
    q = np.quantile(x, [0.5, 0.95, 0.99])
    return {"n": int(x.size), "median": float(q[0]), "p95": float(q[1]), "p99": float(q[2]),
            "max": float(x.max()), "mean": float(x.mean())}


def summarize(records: list[dict], focal_px: float = 800.0) -> dict:
    feats = [(r, ft) for r in records for ft in r["features"]]
    err = np.array([ft["err_px"] for _, ft in feats])
    norm = np.linalg.norm(err, axis=1)
    st = np.array([ft["status"] for _, ft in feats])
    ok = st == STATUS_OK
    depth = np.array([ft["depth"] for _, ft in feats])
    ang = np.array([ft["view_angle_deg"] for _, ft in feats])
    edge = np.array([np.nan if ft["edge_distance_px"] is None else ft["edge_distance_px"] for _, ft in feats])
    out = {"states": len(records), "features": len(feats),
           "status_counts": {"ok": int(ok.sum()), "suspect": int((st == STATUS_SUSPECT).sum()),
                             "missing": int((st == STATUS_MISSING).sum())},
           "valid_error_px": _stats(norm[ok]), "valid_bias_px": err[ok].mean(axis=0).tolist(),
           "valid_axis_std_px": err[ok].std(axis=0).tolist(),
           "suspect_error_px": _stats(norm[st == STATUS_SUSPECT]),
           "suspect_centroid_error_px": _stats([np.linalg.norm(ft["centroid_err_px"]) for _, ft in feats
                                                if ft["status"] == STATUS_SUSPECT and ft.get("centroid_err_px")]),
           "missing_prediction_error_px": _stats(norm[st == STATUS_MISSING]),
           "invalid_error_px": _stats(norm[~ok]),
           "valid_depth_error_mm": _stats(1e3 * np.abs([ft["depth_err"] for _, ft in feats])[ok]),
           "valid_occluded_in_3d": int(np.sum(ok & np.array([ft["occluded"] for _, ft in feats])))}
    # by distance, viewing angle and closeness to the obstacle
    out["valid_error_by_depth"] = {f"{lo:.2f}-{hi:.2f} m": _stats(norm[ok & (depth >= lo) & (depth < hi)])
                                   for lo, hi in ((0.4, 0.55), (0.55, 0.7), (0.7, 0.85), (0.85, 1.2))}
    out["valid_error_by_view_angle"] = {f"{lo}-{hi} deg": _stats(norm[ok & (ang >= lo) & (ang < hi)])
                                        for lo, hi in ((0, 15), (15, 30), (30, 45), (45, 90))}
    near = {}
    for lo, hi in ((-1e9, 0), (0, 5), (5, 20), (20, 1e9)):
        m = ok & np.isfinite(edge) & (edge >= lo) & (edge < hi)
        e = err[m]
        so_dir = []  # bias along the direction away from the obstacle centre
        near[f"{lo:g}..{hi:g} px"] = {**_stats(norm[m]), "mean_err_px": e.mean(axis=0).tolist() if len(e) else None}
        del so_dir
    out["valid_error_by_obstacle_edge_distance"] = near
    # Gaussian? per-axis excess kurtosis and quantile ratios against a Rayleigh of the same RMS
    e = err[ok]
    rms = float(np.sqrt((e**2).mean()))
    kurt = [float(((a - a.mean()) ** 4).mean() / a.var() ** 2 - 3.0) for a in e.T]
    ray_q = {p: rms * math.sqrt(-2 * math.log(1 - p)) for p in (0.5, 0.95, 0.99, 0.999)}
    emp_q = {p: float(np.quantile(norm[ok], p)) for p in ray_q}
    out["gaussianity"] = {"axis_rms_px": rms, "excess_kurtosis_xy": kurt,
                          "rayleigh_quantiles_px": {str(k): v for k, v in ray_q.items()},
                          "empirical_quantiles_px": {str(k): v for k, v in emp_q.items()}}
    # obstacle
    obs = [r["obstacle"] for r in records]
    det = [o for o in obs if o["detected"]]
    full = [o for o in det if o["in_image"]]
    cut = [o for o in det if not o["in_image"]]
    out["obstacle"] = {
        "detected": len(det), "in_front": int(sum(o["depth"] > 1e-3 for o in obs)),
        "centre_error_px_full_view": _stats([np.linalg.norm(o["centre_err_px"]) for o in full]),
        "centre_error_px_cut_by_border": _stats([np.linalg.norm(o["centre_err_px"]) for o in cut]),
        "depth_error_mm_full_view": _stats([1e3 * abs(o["depth_err"]) for o in full]),
        "depth_error_mm_cut_by_border": _stats([1e3 * abs(o["depth_err"]) for o in cut]),
        "radius_error_px_full_view": _stats([abs(o["radius_err_px"]) for o in full]),
    }
    out["calibration"] = calibration(records, focal_px)
    return out


def _pairs(records, focal_px):
    wi, wo, dr = [], [], []
    for r in records:
        o = r["obstacle"]
        if not o["detected"]:
            continue
        for ft in r["features"]:
            if ft["status"] == STATUS_OK:
                wi.append(np.array(ft["err_px"]) / focal_px)
                wo.append(np.array(o["centre_err_px"]) / focal_px)
                dr.append(o["radius_err_px"] / focal_px)
    return np.array(wi).reshape(-1, 2), np.array(wo).reshape(-1, 2), np.array(dr)


def calibration(records: list[dict], focal_px: float) -> dict:
    """First half of the states calibrates, second half tests (split conformal), per sigma."""
    half = len(records) // 2
    cal, test = _pairs(records[:half], focal_px), _pairs(records[half:], focal_px)
    s_cal, s_test = pair_scores(*cal), pair_scores(*test)
    rows = {}
    g = gaussian_noise_std(np.vstack((cal[0], cal[1])))
    for sigma in SIGMAS:
        if math.ceil((len(s_cal) + 1) * sigma) > len(s_cal):
            rows[str(sigma)] = None   # too few calibration pairs for this sigma
            continue
        q = conformal_quantile(s_cal, sigma)
        rg = g * unit_radius("prcbc_robust", sigma)
        rows[str(sigma)] = {
            "conformal_radius_px": q * focal_px, "noise_std_px": calibrated_noise_std(s_cal, sigma) * focal_px,
            "test_coverage": float(np.mean(s_test <= q)),
            "gaussian_radius_px": rg * focal_px, "gaussian_test_coverage": float(np.mean(s_test <= rg)),
        }
    # invalid features: the margin the wrapper's rule needs (p99 of their reported error)
    inv = [np.linalg.norm(ft["err_px"]) for r in records for ft in r["features"] if ft["status"] != STATUS_OK]
    return {"pairs_calibration": int(len(s_cal)), "pairs_test": int(len(s_test)), "gaussian_noise_std_px": g * focal_px,
            "by_sigma": rows, "invalid_feature_error_px": _stats(inv),
            "invalid_margin_px_conformal_0.99": conformal_quantile(inv, 0.99) if len(inv) >= 99 else None}


def figure(records: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    feats = [ft for r in records for ft in r["features"]]
    err = np.array([ft["err_px"] for ft in feats])
    st = np.array([ft["status"] for ft in feats])
    norm = np.linalg.norm(err, axis=1)
    edge = np.array([np.nan if ft["edge_distance_px"] is None else ft["edge_distance_px"] for ft in feats])
    ok = st == STATUS_OK
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    e = norm[ok]
    rms = np.sqrt((err[ok] ** 2).mean())
    ax[0].hist(e, bins=60, density=True, alpha=0.7, label="valid markers")
    r = np.linspace(0, e.max(), 200)
    ax[0].plot(r, r / rms**2 * np.exp(-r**2 / (2 * rms**2)), "k--", label=f"Rayleigh, same RMS ({rms:.3f} px)")
    ax[0].set_xlabel("|detected - true| (px)")
    ax[0].set_title("Valid markers: error magnitude")
    ax[0].legend()
    p = np.linspace(0.01, 0.999, 200)
    ax[1].plot(rms * np.sqrt(-2 * np.log(1 - p)), np.quantile(e, p), ".", ms=3)
    lim = max(e.max(), rms * 3.8)
    ax[1].plot([0, lim], [0, lim], "k--", lw=1)
    ax[1].set_xlabel("Rayleigh quantile (px)")
    ax[1].set_ylabel("empirical quantile (px)")
    ax[1].set_title("Q-Q against the Gaussian model")
    for code, name, c in ((STATUS_OK, "valid", "tab:blue"), (STATUS_SUSPECT, "suspect", "tab:orange"),
                          (STATUS_MISSING, "missing (PnP prediction)", "tab:red")):
        m = (st == code) & np.isfinite(edge)
        ax[2].scatter(edge[m], norm[m], s=6, c=c, label=name, alpha=0.6)
    ax[2].set_xscale("symlog", linthresh=5)
    ax[2].set_yscale("log")
    ax[2].set_xlabel("true distance to the sphere's disc edge (px; < 0: inside)")
    ax[2].set_ylabel("error (px)")
    ax[2].set_title("Error near the obstacle")
    ax[2].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def camera_view(path: Path) -> None:
    """Detected markers, the fitted sphere and the truth on one rendered image (partial cover)."""
    import cv2

    from occlusion_ibvs_env.render import BLUE, GREEN, RED, YELLOW, draw_circle, draw_cross

    env = _env()
    u = env.unwrapped
    env.reset(seed=0, options={"obstacle_start": PARK, "obstacle_end": (PARK[0], PARK[1] + 0.01, PARK[2])})
    T = u.camera_pose
    P = u.camera.to_camera(T, u.target_world)
    R = u.obstacles[0].radius
    Q = P[1] * 0.45 + np.array([0.0, 1.0, 0.0]) * 0.9 * R   # across feature 1's line of sight
    u.obstacles[0].position = T[:3, :3] @ Q + T[:3, 3]
    obs, _, _, _, info = env.step(np.zeros(6, np.float32))
    img = u.camera_image()
    f, c = u.config.focal_px, np.array(u.config.principal)
    true = info["true_features"].reshape(-1, 2) * f + c
    meas = obs["features"].reshape(-1, 2).astype(float) * f + c
    so = np.asarray(info["true_obstacle_center"]) * f + c
    out = img.copy()
    draw_circle(out, so, info["true_obstacle_radii"][0] * f, RED, thickness=2.0, dashed=True)
    draw_circle(out, obs["obstacle_center"].astype(float) * f + c, float(obs["obstacle_radius"][0]) * f, BLUE, 2.0)
    for i in range(len(true)):
        draw_circle(out, true[i], 4, GREEN, filled=True)
        draw_cross(out, meas[i], 7, YELLOW if obs["feature_valid"][i] else RED, thickness=1.5)
    lines = ("green: true projection; yellow x: detected (valid)", "red x: suspect / missing (PnP prediction)",
             "blue: fitted sphere (cone fit); red dashed: true disc R/Z")
    for k, line in enumerate(lines):
        cv2.putText(out, line, (8, 18 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), out[:, :, ::-1])
    print("status", info["feature_status"].tolist(), "occluded", info["occluded"].tolist())


def drift_study(episodes: int, scale: float) -> dict:
    """The Kalman drift estimate against the simulator's drift in closed loop (IBVS, no shield)."""
    from agents.ibvs import IBVSController

    env = gym.make("OcclusionIBVS-v0", features_from="image", image_scale=scale)
    u = env.unwrapped
    ctl = IBVSController(u.twist_scale)
    err, true_speed, rerr = [], [], []
    for ep in range(episodes):
        obs, info = env.reset(seed=ep)
        for _ in range(u.config.max_steps):
            obs, _, term, trunc, info = env.step(ctl.act(obs))
            if info["obstacle_detected"] and u._drift_filters[0].initialised:
                e = info["obstacle_drift_estimate"][0] - info["true_obstacle_drifts"][0]
                err.append(np.linalg.norm(e[:2]) * 800.0)
                rerr.append(abs(e[2]) * 800.0)
                true_speed.append(np.linalg.norm(info["true_obstacle_drifts"][0][:2]) * 800.0)
            if term or trunc:
                break
    env.close()
    return {"episodes": episodes, "image_scale": scale, "steps_with_estimate": len(err),
            "centre_drift_error_px_per_s": _stats(err), "radius_drift_error_px_per_s": _stats(rerr),
            "true_centre_drift_px_per_s": _stats(true_speed)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("errors")
    e.add_argument("--states", type=int, default=500)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--image-scale", type=float, default=1.0,
                   help="detection image scale (errors are still reported in 640x480 pixels)")
    e.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "perception"))
    e.add_argument("--figure", default=str(ROOT / "docs" / "img" / "perception_error.png"))
    dr = sub.add_parser("drift")
    dr.add_argument("--episodes", type=int, default=3)
    dr.add_argument("--image-scale", type=float, default=0.5)
    dr.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "perception" / "drift.json"))
    fg = sub.add_parser("figure")
    fg.add_argument("--out", default=str(ROOT / "docs" / "img" / "perception_camera_view.png"))
    args = ap.parse_args(argv)
    if args.cmd == "figure":
        camera_view(Path(args.out))
        return 0
    if args.cmd == "drift":
        res = {"command": "python tools/perception_study.py " + " ".join(argv or sys.argv[1:]),
               **drift_study(args.episodes, args.image_scale)}
        Path(args.out).write_text(json.dumps(res, indent=2))
        print(json.dumps(res, indent=1))
        return 0
    records = collect(args.states, args.seed, args.image_scale)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = "" if args.image_scale == 1.0 else f"_scale{args.image_scale:g}"
    (out / f"errors{tag}.json").write_text(json.dumps(records))
    summary = {"command": "python tools/perception_study.py " + " ".join(argv or sys.argv[1:]),
               "states": args.states, "seed": args.seed, "image_scale": args.image_scale, **summarize(records)}
    (out / f"summary{tag}.json").write_text(json.dumps(summary, indent=2))
    if not tag:
        figure(records, Path(args.figure))
    print(json.dumps({k: summary[k] for k in ("status_counts", "valid_error_px", "invalid_error_px")}, indent=1))
    print(json.dumps(summary["calibration"]["by_sigma"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
