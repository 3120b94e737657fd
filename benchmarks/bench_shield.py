"""Shield benchmark: median ``SafetyFilter.project`` time per mode vs cvxpy (clarabel).

Usage::

    python benchmarks/bench_shield.py [--states 300] [--cvxpy-states 60] [--seed 0] [--out benchmarks/results/shield.json]

For seeded random states (:func:`safety.testing.random_state`, 60% near occlusion) and
references uniform in 1.2x the twist box, it times ``project`` for each mode. In the same
run it solves the same problems with cvxpy + clarabel, built from scratch per call
("rebuild", what typical research code does) and, for the paper's two modes, as a
parametrised DPP problem built once ("dpp"), checks that the answers agree, and writes
medians and speed-up ratios to JSON. Medians are reported over all calls and over the calls
where the shield intervened (the reference was unsafe and a solve was needed).

Two state distributions, both in the JSON:

``"modes"`` (``random``)
    the seeded random states above: deliberately hard (60% near occlusion, references up
    to 1.2x the box, many infeasible), with the paper-exact filter settings
    (``fov=False``, disc radius, no drift), so cvxpy DPP applies to cbc/prcbc.
``"closed_loop"``
    states recorded from seeded closed-loop rollouts of ``OcclusionIBVS-v0`` with
    ``agents.MPCController.from_env(env)`` behind ``safety.PrCBCSafetyWrapper(env,
    mode=...)`` at its default settings (fov rows, cone radius, obstacle drift): at every
    step where the obstacle is in front, the ``ImageState`` the wrapper builds
    (``wrapper.image_state(obs)``) and the ``v_ref`` it receives. Timed with the
    wrapper's own filter. cvxpy DPP does not support fov/drift, so only the rebuild ratio
    is reported there.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from safety import FILTER_MODES, SafetyFilter  # noqa: E402
from safety.reference import DPPProjector, solve_rebuild  # noqa: E402
from safety.testing import DEFAULT_NOISE_STD, random_state  # noqa: E402

VMAX = np.array([0.25, 0.25, 0.25, 0.6, 0.6, 0.6])


def _timed(fn, *args):
    t = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t


def _record_closed_loop(mode, args):
    """``(filter, [(ImageState, v_ref), ...])`` from seeded MPC rollouts behind the wrapper."""
    import gymnasium as gym

    import occlusion_ibvs_env  # noqa: F401  (registers OcclusionIBVS-v0)
    from agents import MPCController
    from safety import PrCBCSafetyWrapper

    env = gym.make("OcclusionIBVS-v0")
    wrapper = PrCBCSafetyWrapper(env, mode=mode)
    ctrl = MPCController.from_env(env)
    recorded = []
    for ep in range(args.rollout_episodes):
        obs, _ = wrapper.reset(seed=args.seed + ep)
        ctrl.reset()
        done = False
        while not done:
            st = wrapper.image_state(obs)
            a = np.asarray(ctrl.act(obs), dtype=float).reshape(-1)
            if st is not None:
                recorded.append((st, a * wrapper.twist_scale))
            obs, _, term, trunc, _ = wrapper.step(a)
            done = term or trunc
    env.close()
    if len(recorded) > args.rollout_states:
        idx = np.linspace(0, len(recorded) - 1, args.rollout_states).round().astype(int)
        recorded = [recorded[i] for i in idx]
    return wrapper.filter, recorded


def _bench(filt, problems, dpp, args, tqdm, label) -> dict:
    times, t_int, n_inf = [], [], 0
    for st, v in tqdm(problems, desc=f"{label:13s} shield", leave=False):
        best = np.inf
        for _ in range(args.repeats):
            res, dt = _timed(filt.project, st, v)
            best = min(best, dt)
        times.append(best)
        if res.intervened:
            t_int.append(best)
        n_inf += int(not res.feasible)
    rec = {
        "states": len(problems),
        "median_us": 1e6 * float(np.median(times)),
        "median_intervened_us": 1e6 * float(np.median(t_int)) if t_int else None,
        "p90_us": 1e6 * float(np.percentile(times, 90)),
        "intervened_fraction": len(t_int) / len(times),
        "infeasible": n_inf,
    }
    # cvxpy, same problems (a subset: it is slow)
    t_rb, t_dpp, t_sh, errs = [], [], [], []
    for st, v in tqdm(problems[: args.cvxpy_states], desc=f"{label:13s} cvxpy", leave=False):
        res, dt = _timed(filt.project, st, v)
        t_sh.append(dt)
        (V, status), dt = _timed(solve_rebuild, filt, st, v)
        t_rb.append(dt)
        if dpp is not None:
            (Vd, status_d), dt = _timed(dpp.solve, st, v)
            t_dpp.append(dt)
        if status == "optimal" and res.feasible:
            errs.append(float(np.abs(V - res.twist).max()))
    shield_sub = float(np.median(t_sh))
    rec["cvxpy_rebuild_median_us"] = 1e6 * float(np.median(t_rb))
    rec["ratio_rebuild"] = float(np.median(t_rb)) / shield_sub
    if t_dpp:
        rec["cvxpy_dpp_median_us"] = 1e6 * float(np.median(t_dpp))
        rec["ratio_dpp"] = float(np.median(t_dpp)) / shield_sub
    rec["shield_median_us_on_cvxpy_subset"] = 1e6 * shield_sub
    rec["max_abs_twist_difference"] = max(errs) if errs else None
    rec["compared"] = len(errs)
    return rec


def _print_table(title, modes):
    print(title)
    print(f"{'mode':14s} {'median':>9s} {'med.int':>9s} {'rebuild':>10s} {'x':>6s} {'dpp':>9s} {'x':>6s} {'max|dV|':>9s} {'infeas':>7s}")
    for mode, r in modes.items():
        dpp = f"{r['cvxpy_dpp_median_us']:9.0f} {r['ratio_dpp']:6.1f}" if "ratio_dpp" in r else f"{'-':>9s} {'-':>6s}"
        mi = r["median_intervened_us"]
        mi = f"{mi:8.1f}u" if mi is not None else f"{'-':>9s}"
        dv = r["max_abs_twist_difference"]
        dv = f"{dv:9.1e}" if dv is not None else f"{'-':>9s}"
        print(
            f"{mode:14s} {r['median_us']:8.1f}u {mi} {r['cvxpy_rebuild_median_us']:9.0f}u {r['ratio_rebuild']:6.1f} "
            f"{dpp} {dv} {r['infeasible']:3d}/{r['states']}"
        )


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=300)
    ap.add_argument("--cvxpy-states", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3, help="timing repeats per state (min taken)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gamma", type=float, default=2.0)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "shield.json")
    ap.add_argument("--rollout-episodes", type=int, default=2, help="closed-loop episodes per mode (0: skip)")
    ap.add_argument("--rollout-states", type=int, default=200, help="closed-loop states kept per mode (evenly spaced)")
    args = ap.parse_args(argv)
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        def tqdm(x, **_):
            return x

    rng = np.random.default_rng(args.seed)
    problems = [(random_state(rng), rng.uniform(-1.2, 1.2, 6) * VMAX) for _ in range(args.states)]
    results = {
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "states": args.states,
        "cvxpy_states": args.cvxpy_states,
        "gamma": args.gamma,
        "v_max": VMAX.tolist(),
        "modes": {},
    }
    warnings.simplefilter("ignore")
    for mode in [m for m in FILTER_MODES if m != "none"]:
        filt = SafetyFilter(mode=mode, confidence=0.9, gamma=args.gamma, noise_std=DEFAULT_NOISE_STD, v_max=VMAX)
        dpp = DPPProjector(filt, 4) if mode in ("cbc", "prcbc") else None
        results["modes"][mode] = _bench(filt, problems, dpp, args, tqdm, mode)
    if args.rollout_episodes > 0:
        results["closed_loop"] = {
            "description": "states from seeded MPC rollouts of OcclusionIBVS-v0 behind PrCBCSafetyWrapper(mode) defaults, obstacle in front",
            "episodes": args.rollout_episodes,
            "seed": args.seed,
            "modes": {},
        }
        for mode in [m for m in FILTER_MODES if m != "none"]:
            filt, cl = _record_closed_loop(mode, args)
            rec = _bench(filt, cl, None, args, tqdm, mode + " (loop)")
            rec["filter"] = repr(filt)
            results["closed_loop"]["modes"][mode] = rec

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    _print_table("random states (paper-exact filter settings)", results["modes"])
    if "closed_loop" in results:
        _print_table("closed-loop MPC states (wrapper defaults)", results["closed_loop"]["modes"])
    print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
