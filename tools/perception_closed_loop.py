"""Image features (issue 14): closed-loop runs behind prcbc_robust, calibrated vs Gaussian.

    python tools/perception_closed_loop.py [--episodes 20] [--image-scale 0.5]
        [--calibration benchmarks/results/perception/summary_scale0.5.json]
        [--out benchmarks/results/perception/closed_loop.json] [--only sweep|table]
        [--metric twist|image] [--workers 1] [--seed 0]

``sweep``: IBVS behind ``prcbc_robust`` on ``OcclusionIBVS-v0`` with image features, at
every ``sigma`` of the study, ``noise_std`` calibrated for that ``sigma`` (split-conformal,
``safety.calibration``): the certificate's violation rate at the true state against
``1 - sigma``. ``table``: MPC and IBVS on ``OcclusionIBVS-v0`` and ``-Pass-v0`` at
``sigma = 0.9``, calibrated and with the Gaussian assumption (``noise_std`` = the errors'
per-axis RMS) beside it. Every run is :func:`agents.evaluation.run_evaluation` (one worker)
with ``env_overrides={"features_from": "image", "image_scale": ...}``; the invalid-feature
margin is the study's conformal 0.99 bound. Seeds ``0 .. episodes-1``. ``--metric image``
runs the table behind the shield's image metric (:mod:`safety.metric`) and keys its rows
``"ENV_ID CONTROLLER LABEL image-metric"``; ``--workers`` processes per run (the answers do
not depend on it); ``--seed S`` runs the table on seeds ``S .. S+episodes-1`` (keys get a
``" seeds S+"`` suffix when ``S > 0``). Each table row records its own command line.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.evaluation import EvalConfig, run_evaluation  # noqa: E402

KEYS = ("success_rate", "occlusion_episodes", "occluded_step_fraction", "certificate_violation_rate",
        "certificate_violation_rate_active", "intervention_rate", "infeasible_steps", "min_distance_px_min",
        "final_error_px_mean", "out_of_view_episodes")


FOCAL_PX = 800.0  # the study's detector errors are in pixels of the 640x480, f = 800 px image


def shield_params(cal: dict, sigma: str = "0.9", noise: str = "calibrated") -> dict:
    """``prcbc_robust``'s settings from a study's ``calibration`` block (``perception_study.py``):
    confidence ``sigma``, ``noise_std`` (normalized) split-conformal for that ``sigma``
    (``"calibrated"``) or the errors' per-axis RMS (``"gaussian"``), and the invalid-feature
    margin, the conformal 0.99 bound (8 px where the study had too few invalid pairs for it)."""
    if noise == "calibrated":
        std_px = cal["by_sigma"][sigma]["noise_std_px"]
    elif noise == "gaussian":
        std_px = cal["gaussian_noise_std_px"]
    else:
        raise ValueError(f"noise must be 'calibrated' or 'gaussian', got {noise!r}")
    margin = cal["invalid_margin_px_conformal_0.99"] or 8.0
    return {"confidence": float(sigma), "noise_std": std_px / FOCAL_PX, "invalid_margin_px": margin}


def _run(name, env_id, controller, shield_params, episodes, scale, extra_overrides=None, workers=1, seed=0):
    """One :func:`run_evaluation` behind ``prcbc_robust``; ``scale=None``: projection features;
    ``extra_overrides``: more ``EnvConfig`` fields."""
    overrides = {} if scale is None else {"features_from": "image", "image_scale": scale}
    overrides.update(extra_overrides or {})
    cfg = EvalConfig(name=name, episodes=episodes, seed=seed, controller=controller, shield="prcbc_robust",
                     shield_params=shield_params, env_id=env_id, workers=workers, env_overrides=overrides)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        s = run_evaluation(cfg, d, progress=False, plots=False)
    row = {k: s.get(k) for k in KEYS}
    row.update({"env_id": env_id, "controller": controller, "shield_params": shield_params,
                "episodes": episodes, "seed": seed, "wall_s": time.perf_counter() - t0})
    print(name, json.dumps({k: row[k] for k in KEYS[:5]}), f"{row['wall_s']:.0f} s", flush=True)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--image-scale", type=float, default=0.5)
    ap.add_argument("--calibration", default=str(ROOT / "benchmarks/results/perception/summary_scale0.5.json"))
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/perception/closed_loop.json"))
    ap.add_argument("--only", choices=("sweep", "table"), default=None)
    ap.add_argument("--runs", nargs="*", default=None,
                    help="table rows to run, as 'ENV_ID CONTROLLER calibrated|gaussian' (default: all); "
                         "rows already in --out are kept")
    ap.add_argument("--metric", choices=("twist", "image"), default="twist",
                    help="the shield's objective metric for the table (safety.metric; default: twist, the metric of "
                         "the recorded rows without a metric in their key; the library's default is image)")
    ap.add_argument("--workers", type=int, default=1, help="processes per run (default: 1)")
    ap.add_argument("--seed", type=int, default=0, help="first seed of the table's runs (default: 0)")
    args = ap.parse_args(argv)
    cal = json.loads(Path(args.calibration).read_text())["calibration"]
    margin = shield_params(cal)["invalid_margin_px"]
    out_path = Path(args.out)
    result = json.loads(out_path.read_text()) if out_path.is_file() else {}
    result.update({"command": "python tools/perception_closed_loop.py " + " ".join(argv or sys.argv[1:]),
                   "image_scale": args.image_scale, "invalid_margin_px": margin, "calibration": args.calibration})
    if args.only in (None, "sweep"):
        sweep = {}
        for sigma, row in cal["by_sigma"].items():
            if row is None:
                continue
            sp = shield_params(cal, sigma)
            sweep[sigma] = _run(f"ibvs sigma={sigma}", "OcclusionIBVS-v0", "ibvs", sp, args.episodes,
                                args.image_scale)
            sweep[sigma]["one_minus_sigma"] = 1.0 - float(sigma)
        result["sweep"] = sweep
        out_path.write_text(json.dumps(result, indent=2))
    if args.only in (None, "table"):
        table = result.get("table", {})
        for env_id in ("OcclusionIBVS-v0", "OcclusionIBVS-Pass-v0"):
            for controller in ("mpc", "ibvs"):
                for label in ("calibrated", "gaussian"):
                    sp = shield_params(cal, "0.9", label)
                    key = f"{env_id} {controller} {label}"
                    if args.metric != "twist":
                        sp["metric"] = args.metric
                        key += f" {args.metric}-metric"
                    if args.seed:
                        key += f" seeds {args.seed}+"
                    if args.runs is not None and key not in args.runs:
                        continue
                    table[key] = _run(key, env_id, controller, sp, args.episodes, args.image_scale,
                                      workers=args.workers, seed=args.seed)
                    table[key]["command"] = result["command"]
                    result["table"] = table
                    out_path.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
