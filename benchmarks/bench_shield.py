"""Shield benchmark: ``SafetyFilter.project`` time per mode vs cvxpy (clarabel).

Usage::

    python benchmarks/bench_shield.py [--states 300] [--cvxpy-states 100] [--repeats 3] [--seed 0]
        [--rollout-episodes 2] [--rollout-states 200] [--out benchmarks/results/shield.json]
        [--multi-states 60] [--multi-cvxpy-states 8] [--multi-repeats 2] [--only-multi]
        [--joint-states 200] [--joint-cvxpy-states 30] [--only-joint] [--joint-out benchmarks/results/shield_joint.json]
        [--only-metric] [--metric-out benchmarks/results/shield_metric.json]

Joint space (``--only-joint`` runs this section alone; written to ``--joint-out``)
    ``SafetyFilter(space="joint", sigma_floor=0.05).project_joint(state, arm, v_ref)`` (the
    opt-in singularity barrier included, as issue 13's target asks) per mode (``"none"``
    included: the rate box only) on ``--joint-states`` problems: a random image state of
    :func:`safety.testing.random_state` (4 features, 1 obstacle), the env's
    ``arm_state()`` at a random pose near the working pose (PUMA kinematics, 5 capsules)
    with 2 spheres placed 0.02-0.10 m from random links and moving at 0.3 m/s (so collision
    rows are kept), and ``v_ref`` uniform in ``1.2`` times the twist box. Per-problem time
    = min over ``--repeats`` calls (building the ArmState from the dict is not included; it
    is measured separately as ``arm_state_from_context_us``). The same problem, written
    directly in ``qd``, is solved by cvxpy + clarabel
    (:func:`safety.reference.solve_joint_rebuild`, rebuilt per call) on the first
    ``--joint-cvxpy-states`` problems, timed once each, in the same run. ``median_us``,
    ``p99_us`` and ``rows`` (median number of kept arm rows) per mode; the baseline measured
    in the same run is the camera-space ``project`` on the same image states and references
    (``camera_project_median_us``), so the joint-space overhead can be read on a loaded machine.

What is measured (all times are wall-clock ``time.perf_counter`` around one call, in one
process, one thread; ``project`` includes building the constraints from the state):

Shield alone (``median_us``, ``median_intervened_us``, ``p90_us``)
    For every state, ``filt.project(state, v_ref)`` is called ``--repeats`` times in a
    row and the per-state time is the minimum. ``median_us`` / ``p90_us`` are over all
    states, ``median_intervened_us`` over the states where the shield intervened (the
    reference was unsafe and a solve was needed).

Shield vs cvxpy (the first ``--cvxpy-states`` states of the same list)
    The same problem solved with cvxpy + clarabel (:data:`safety.reference.CLARABEL_TIGHT`)
    two ways, both written independently from the mode definitions
    (:mod:`safety.reference`): ``rebuild`` constructs a fresh problem per call (what
    typical research code does); ``dpp`` is a parametrised :class:`DPPProjector` built once
    per filter and feature count, which only updates parameter values per call (cvxpy's
    fast path). The DPP problem is built and solved once on the subset's first state
    before timing, so its one-off canonicalisation is not in the per-call time (it is
    recorded as ``cvxpy_dpp_setup_ms``). Then, for each state, ``--repeats`` rounds of
    ``project``, ``rebuild``, ``dpp`` are interleaved (one schedule for all three, so
    changes in machine load hit them alike) and each one's per-state time is the minimum
    over the rounds: the same statistic as the shield-alone loop. Over those same states:

    * ``shield_median_us_on_cvxpy_subset``, ``cvxpy_rebuild_median_us``,
      ``cvxpy_dpp_median_us``: medians of the per-state times;
      ``shield_alone_median_us_on_cvxpy_subset`` is the median, over the same states, of
      the shield-alone loop's times (repeats back to back, not interleaved);
    * ``ratio_rebuild`` / ``ratio_dpp``: median(cvxpy per-state time) / median(shield
      per-state time), the ratio of the medians;
    * ``ratio_rebuild_per_state_median`` / ``ratio_dpp_per_state_median``: median over the
      states of (cvxpy time / shield time) for the same state;
    * ``back_to_back``: the same medians and ratios from a second schedule on the same
      states, where each function's ``--repeats`` calls run in a row (min) before the next
      function's. Interleaving puts every shield call right after a cvxpy call, which
      costs the shield (tens of microseconds against milliseconds) a larger share of
      cold caches than it costs cvxpy; the two schedules bracket the effect;
    * ``max_abs_twist_difference``: the largest ``max_j |V_j - V_cvxpy,j|`` over both cvxpy
      answers, taken where the shield reports feasible and clarabel "optimal"
      (``max_abs_twist_difference_rebuild`` / ``_dpp`` separately; ``compared`` and
      ``compared_dpp`` count those states); ``cvxpy_status_counts`` lists clarabel's
      statuses (near-occlusion states are often "optimal_inaccurate" under the tight
      tolerances, and are then not compared).

Two state distributions, both in the JSON:

``"modes"`` (``random``)
    seeded random states (:func:`safety.testing.random_state`, 60% near occlusion) with
    references uniform in 1.2x the twist box: deliberately hard (many infeasible), with
    the paper-exact filter settings (``fov=False``, disc radius, no drift).
``"closed_loop"``
    states recorded from seeded closed-loop rollouts of ``OcclusionIBVS-v0`` with
    ``agents.MPCController.from_env(env)`` behind ``safety.PrCBCSafetyWrapper(env,
    mode=...)`` at its default settings (fov rows, cone radius, obstacle drift): at every
    step where the obstacle is in front, the ``ImageState`` the wrapper builds
    (``wrapper.image_state(obs)``) and the ``v_ref`` it receives, ``--rollout-states`` of
    them evenly spaced. Timed with the wrapper's own filter, against both cvxpy builds.
``"obstacles"``
    ``project`` with several obstacles (one certificate per (obstacle, feature) pair):
    for each size ``"4x1"``, ``"9x3"``, ``"16x5"`` (features x obstacles), seeded states
    (:func:`safety.testing.random_state` for one obstacle, in its single-obstacle form;
    :func:`safety.testing.random_multi_state` otherwise, 30% of the obstacles near a
    feature), kept only when every pair is outside its disc (``h >= 0``: the states a
    shielded loop visits; with features inside discs most 16 x 5 states are infeasible and
    nothing is compared), with references uniform in 1.2x the box, the paper-exact filter settings,
    ``--multi-states`` states of which the first ``--multi-cvxpy-states`` also go to both
    cvxpy builds (the same records as ``"modes"``; the DPP problem has ``M m`` pair
    constraints), ``--multi-repeats`` repeats. ``--only-multi`` runs this section alone and
    writes it into the existing JSON, leaving the other sections as they were measured
    (the section then carries its own ``machine``, ``python`` and ``measured`` stamp).

Batched shield (``--only-batch``, written to ``--batch-out``, default
``benchmarks/results/shield_batch.json``)
    ``SafetyFilter.project_batch`` against the loop of single ``project`` calls, in the
    same run, on the same ``--batch-problems`` problems (default 256): for each batch size
    ``N`` in ``--batch-sizes`` (default 1, 16, 64, 256) the problems are cut into
    ``256 / N`` batches; one round times every batch (``project_batch``) and, interleaved,
    every single call of the same problems; the per-problem amortised time of a round is
    its total divided by the number of problems, and the figure is the median over
    ``--batch-repeats`` rounds (``speedup`` = loop median / batch median). Every mode, two
    settings: ``"random"`` (the ``"modes"`` section's states and references, paper-exact
    filter settings: disc radius, no FoV, no drift) and ``"wrapper_defaults"`` (the same
    states with FoV rows, the cone radius and a random obstacle drift, the wrapper's
    defaults; the cone model builds each state's data with the single path). The numba
    thread count (``numba.get_num_threads()``; set it with ``NUMBA_NUM_THREADS``) and the
    machine's load average are recorded; the first, compiling call is made before timing.
    ``max_abs_twist_difference`` and ``flags_equal`` check the batch against the single
    answers; ``kernel_floor_us_per_problem`` is the solver kernel's own time on each
    problem's prebuilt data (the floor of the batch's time times the thread count) and
    ``kernel_share_on_infeasible`` the part of it spent on the infeasible problems.

Image metric (``--only-metric``, written to ``--metric-out``, default
``benchmarks/results/shield_metric.json``)
    ``metric="image"`` (:mod:`safety.metric`) against ``metric="twist"`` on the batched
    section's wrapper-default problems, every mode, same run: the single ``project``
    (per state the min over ``--repeats`` calls, the two metrics interleaved; median and
    p99), ``project_batch`` on all problems (per problem, median over ``--repeats``
    rounds) and a clarabel rebuild of the image-metric problem with the same ``W``
    (``safety.reference.solve_rebuild(W=)``) on the first ``--cvxpy-states`` states.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import warnings
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from safety import FILTER_MODES, SafetyFilter, barrier_values  # noqa: E402
from safety.reference import DPPProjector, solve_rebuild  # noqa: E402

#: The metric of every section but ``--only-metric``: the twist metric, whose clarabel references
#: (``solve_rebuild`` without ``W``) are the same problem and whose results the README quotes.
#: The default metric (``"image"`` since 2026-12-22) costs 1.04-1.55x of it (``--only-metric``).
METRIC = "twist"
from safety.testing import DEFAULT_NOISE_STD, random_multi_state, random_state  # noqa: E402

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
    wrapper = PrCBCSafetyWrapper(env, mode=mode, metric=METRIC)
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


def _us(x):
    return 1e6 * float(x)


class _ProxsuiteLinear:
    """The linear-rows-only projection (mode ``cbc``) through proxsuite, for comparison.

    Two ways: ``dense`` keeps one ``proxqp.dense.QP`` per row count (box constraints
    native) and only ``update``-s its data per call, the fastest use of proxsuite's API;
    ``qpsolvers`` is ``qpsolvers.solve_qp(..., solver="proxqp")``, the one-liner. Both build
    the rows with the filter's own ``constraints`` (as ``project`` does, so the times
    compare like with like) and ask for ``eps_abs = 1e-9``.
    """

    def __init__(self, filt):
        from proxsuite import proxqp

        self.proxqp = proxqp
        self.filt = filt
        self.qps = {}
        self.H = 2.0 * np.eye(6)

    def dense(self, st, v):
        G, g, _ = self.filt.constraints(st)
        k = G.shape[0]
        up = np.full(k, 1e20)
        vm = self.filt.v_max
        qp = self.qps.get(k)
        if qp is None:
            qp = self.proxqp.dense.QP(6, 0, k, True)
            qp.settings.eps_abs = 1e-9
            qp.settings.eps_rel = 0.0
            qp.settings.verbose = False
            qp.init(self.H, -2.0 * v, None, None, G, g, up, -vm, vm, True)
            self.qps[k] = qp
        else:
            qp.update(self.H, -2.0 * v, None, None, G, g, up, -vm, vm, False)
        qp.solve()
        ok = qp.results.info.status == self.proxqp.QPSolverOutput.PROXQP_SOLVED
        return (qp.results.x.copy() if ok else None), ok

    def qpsolvers(self, st, v):
        import qpsolvers

        G, g, _ = self.filt.constraints(st)
        vm = self.filt.v_max
        x = qpsolvers.solve_qp(self.H, -2.0 * v, -G, -g, lb=-vm, ub=vm, solver="proxqp", eps_abs=1e-9, eps_rel=0.0)
        return x, x is not None


def _bench(filt, problems, args, tqdm, label, proxsuite: bool = True) -> dict:  # noqa: C901 - one timing loop
    # (the shield and the cvxpy baselines are timed state by state in the same loop, on purpose)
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
        "median_us": _us(np.median(times)),
        "median_intervened_us": _us(np.median(t_int)) if t_int else None,
        "p90_us": _us(np.percentile(times, 90)),
        "intervened_fraction": len(t_int) / len(times),
        "infeasible": n_inf,
    }
    sub = problems[: args.cvxpy_states]
    if not sub:
        return rec
    # cvxpy on the same problems (a subset: it is slow). One DPP problem per feature count,
    # built and solved once before timing (its canonicalisation is a one-off cost).
    dpps, setup = {}, []
    for st, v in sub:
        key = (st.num_features, st.num_obstacles)
        if key not in dpps:
            t0 = time.perf_counter()
            dpps[key] = DPPProjector(filt, key[0], num_obstacles=key[1])
            dpps[key].solve(st, v)
            setup.append(time.perf_counter() - t0)
    t_sh, t_rb, t_dpp = [], [], []
    err_rb, err_dpp, obj_gap, viol_sh = [], [], [], []
    statuses_rb, statuses_dpp = Counter(), Counter()
    for st, v in tqdm(sub, desc=f"{label:13s} cvxpy", leave=False):
        dpp = dpps[st.num_features, st.num_obstacles]
        b_sh = b_rb = b_dpp = np.inf
        for _ in range(args.repeats):  # interleaved rounds, min of each
            res, dt = _timed(filt.project, st, v)
            b_sh = min(b_sh, dt)
            (V, status), dt = _timed(solve_rebuild, filt, st, v)
            b_rb = min(b_rb, dt)
            (Vd, status_d), dt = _timed(dpp.solve, st, v)
            b_dpp = min(b_dpp, dt)
        t_sh.append(b_sh)
        t_rb.append(b_rb)
        t_dpp.append(b_dpp)
        statuses_rb[status] += 1
        statuses_dpp[status_d] += 1
        if res.feasible and status == "optimal":
            err_rb.append(float(np.abs(V - res.twist).max()))
            # the shield's answer must be feasible and no worse than clarabel's
            obj_gap.append(float(np.sum((res.twist - v) ** 2) - np.sum((V - v) ** 2)))
            viol_sh.append(float(res.max_violation))
        if res.feasible and status_d == "optimal":
            err_dpp.append(float(np.abs(Vd - res.twist).max()))
    # Second schedule, back to back: for each state, --repeats calls of one function in a
    # row (min), then the next function. Each function then runs on its own warm caches;
    # in the interleaved rounds above every shield call follows a cvxpy call.
    b2b = {"shield": [], "rebuild": [], "dpp": []}
    fns = {"shield": filt.project, "rebuild": lambda st, v: solve_rebuild(filt, st, v)}
    prox = None
    if proxsuite and filt.mode == "cbc" and not filt.fov:
        # linear rows only: proxsuite is a natural alternative solver, timed the same way
        prox = _ProxsuiteLinear(filt)
        fns.update(proxsuite_dense=prox.dense, proxsuite_qpsolvers=prox.qpsolvers)
        b2b.update(proxsuite_dense=[], proxsuite_qpsolvers=[])
        err_px = []
    for st, v in tqdm(sub, desc=f"{label:13s} cvxpy b2b", leave=False):
        for name, fn in (*fns.items(), ("dpp", dpps[st.num_features, st.num_obstacles].solve)):
            best = np.inf
            for _ in range(args.repeats):
                out, dt = _timed(fn, st, v)
                best = min(best, dt)
            b2b[name].append(best)
            if name == "proxsuite_dense":
                res = filt.project(st, v)
                if res.feasible and out[1]:
                    err_px.append(float(np.abs(out[0] - res.twist).max()))
    t_sh, t_rb, t_dpp = np.array(t_sh), np.array(t_rb), np.array(t_dpp)
    shield_sub = float(np.median(t_sh))
    rec["cvxpy_states"] = len(sub)
    rec["cvxpy_repeats"] = args.repeats
    rec["shield_median_us_on_cvxpy_subset"] = _us(shield_sub)
    # the same states' times from the shield-alone loop (back-to-back repeats), to show
    # what the interleaving itself costs the shield
    rec["shield_alone_median_us_on_cvxpy_subset"] = _us(np.median(times[: len(sub)]))
    rec["cvxpy_rebuild_median_us"] = _us(np.median(t_rb))
    rec["cvxpy_dpp_median_us"] = _us(np.median(t_dpp))
    rec["ratio_rebuild"] = float(np.median(t_rb)) / shield_sub
    rec["ratio_dpp"] = float(np.median(t_dpp)) / shield_sub
    rec["ratio_rebuild_per_state_median"] = float(np.median(t_rb / t_sh))
    rec["ratio_dpp_per_state_median"] = float(np.median(t_dpp / t_sh))
    bs, br, bd = (np.array(b2b[k]) for k in ("shield", "rebuild", "dpp"))
    rec["back_to_back"] = {
        "shield_median_us": _us(np.median(bs)),
        "cvxpy_rebuild_median_us": _us(np.median(br)),
        "cvxpy_dpp_median_us": _us(np.median(bd)),
        "ratio_rebuild": float(np.median(br) / np.median(bs)),
        "ratio_dpp": float(np.median(bd) / np.median(bs)),
        "ratio_rebuild_per_state_median": float(np.median(br / bs)),
        "ratio_dpp_per_state_median": float(np.median(bd / bs)),
    }
    if prox is not None:
        for name in ("proxsuite_dense", "proxsuite_qpsolvers"):
            t = np.array(b2b[name])
            rec["back_to_back"][f"{name}_median_us"] = _us(np.median(t))
            rec["back_to_back"][f"ratio_{name}"] = float(np.median(t) / np.median(bs))
        rec["back_to_back"]["max_abs_twist_difference_proxsuite_dense"] = max(err_px) if err_px else None
    rec["cvxpy_dpp_setup_ms"] = 1e3 * float(max(setup))
    # ||V_shield - v||^2 - ||V_clarabel - v||^2 where both are feasible/optimal: <= ~0 means
    # the shield's answer is at least as good (clarabel stops slightly inside the set)
    rec["max_objective_excess_vs_rebuild"] = max(obj_gap) if obj_gap else None
    rec["max_violation_compared"] = max(viol_sh) if viol_sh else None
    errs = err_rb + err_dpp
    rec["max_abs_twist_difference"] = max(errs) if errs else None
    rec["max_abs_twist_difference_rebuild"] = max(err_rb) if err_rb else None
    rec["max_abs_twist_difference_dpp"] = max(err_dpp) if err_dpp else None
    rec["compared"] = len(err_rb)
    rec["compared_dpp"] = len(err_dpp)
    rec["cvxpy_status_counts"] = {"rebuild": dict(statuses_rb), "dpp": dict(statuses_dpp)}
    return rec


def _print_table(title, modes):
    print(title)
    print(
        f"{'mode':14s} {'median':>9s} {'med.int':>9s} {'subset':>9s} {'rebuild':>10s} {'x':>6s} {'x/st':>6s} "
        f"{'dpp':>9s} {'x':>6s} {'x/st':>6s} {'max|dV|':>9s} {'cmp':>5s} {'infeas':>7s}"
    )
    for mode, r in modes.items():
        mi = r["median_intervened_us"]
        mi = f"{mi:8.1f}u" if mi is not None else f"{'-':>9s}"
        if "ratio_rebuild" in r:
            cv = (
                f"{r['shield_median_us_on_cvxpy_subset']:8.1f}u "
                f"{r['cvxpy_rebuild_median_us']:9.0f}u {r['ratio_rebuild']:6.1f} "
                f"{r['ratio_rebuild_per_state_median']:6.1f} "
                f"{r['cvxpy_dpp_median_us']:8.0f}u {r['ratio_dpp']:6.1f} {r['ratio_dpp_per_state_median']:6.1f}"
            )
            dv = r["max_abs_twist_difference"]
            dv = f"{dv:9.1e}" if dv is not None else f"{'-':>9s}"
            cmp_ = f"{r['compared']:2d}/{r['compared_dpp']:<2d}"
        else:
            cv = " ".join(f"{'-':>{w}s}" for w in (9, 10, 6, 6, 9, 6, 6))
            dv, cmp_ = f"{'-':>9s}", f"{'-':>5s}"
        print(f"{mode:14s} {r['median_us']:8.1f}u {mi} {cv} {dv} {cmp_} {r['infeasible']:3d}/{r['states']}")
    print(
        "  median/med.int: shield alone, all states / intervened; subset: shield median on the cvxpy subset, "
        "interleaved with the cvxpy calls; x = ratio of medians, x/st = median per-state ratio; "
        "cmp = states compared (rebuild/dpp)"
    )
    bb = [(mode, r["back_to_back"]) for mode, r in modes.items() if "back_to_back" in r]
    if bb:
        print("  back to back (each function's repeats in a row) on the same subset:")
        for mode, b in bb:
            print(
                f"  {mode:14s} shield {b['shield_median_us']:8.1f}u  rebuild {b['cvxpy_rebuild_median_us']:7.0f}u "
                f"x{b['ratio_rebuild']:6.1f}  dpp {b['cvxpy_dpp_median_us']:6.0f}u x{b['ratio_dpp']:6.1f}"
            )
            if "proxsuite_dense_median_us" in b:
                print(
                    f"  {'':14s} proxsuite dense (reused QP) {b['proxsuite_dense_median_us']:6.1f}u "
                    f"x{b['ratio_proxsuite_dense']:5.1f}, via qpsolvers {b['proxsuite_qpsolvers_median_us']:6.1f}u "
                    f"x{b['ratio_proxsuite_qpsolvers']:5.1f}; max|dV| vs shield "
                    f"{b['max_abs_twist_difference_proxsuite_dense']:.1e}"
                )


#: (features, obstacles) of the "obstacles" section.
OBSTACLE_SIZES = ((4, 1), (9, 3), (16, 5))


def _bench_obstacles(args, tqdm) -> dict:
    """The ``"obstacles"`` section: every mode at each size of :data:`OBSTACLE_SIZES`."""
    sub_args = argparse.Namespace(repeats=args.multi_repeats, cvxpy_states=args.multi_cvxpy_states)
    out = {
        "description": ("project with M obstacles, one certificate per (obstacle, feature) pair; seeded states "
                        "(random_state for 1 obstacle, random_multi_state with near_occlusion=0.3 otherwise), "
                        "kept only if every pair is outside its disc (h >= 0, as the shield keeps the closed "
                        "loop; states_drawn counts the draws), references uniform in 1.2x the box, paper-exact "
                        "filter settings"),
        "states": args.multi_states,
        "cvxpy_states": args.multi_cvxpy_states,
        "repeats": args.multi_repeats,
        "seed": args.seed,
        "sizes": {},
    }
    for m, M in OBSTACLE_SIZES:
        rng = np.random.default_rng([args.seed, m, M])
        states, drawn = [], 0
        while len(states) < args.multi_states:  # safe states only: every pair outside its disc
            drawn += 1
            st = (random_state(rng, num_features=m) if M == 1
                  else random_multi_state(rng, num_features=m, num_obstacles=M, near_occlusion=0.3))
            if barrier_values(st).min() >= 0.0:
                states.append(st)
        problems = [(st, rng.uniform(-1.2, 1.2, 6) * VMAX) for st in states]
        size = {"features": m, "obstacles": M, "pairs": m * M, "states_drawn": drawn, "modes": {}}
        for mode in [md for md in FILTER_MODES if md != "none"]:
            filt = SafetyFilter(mode=mode, confidence=0.9, gamma=args.gamma, noise_std=DEFAULT_NOISE_STD, v_max=VMAX,
                                metric=METRIC)
            # (no proxsuite here: on a 16x5 CBC state its QP ran for 10 minutes)
            size["modes"][mode] = _bench(filt, problems, sub_args, tqdm, f"{mode} {m}x{M}", proxsuite=False)
        out["sizes"][f"{m}x{M}"] = size
    return out


def _print_obstacles(section: dict) -> None:
    for key, size in section["sizes"].items():
        _print_table(f"obstacles {key} ({size['pairs']} pairs)", size["modes"])


def _batch_problems(args, setting):
    """The batched section's problems: ``(filter kwargs, states, v_refs)`` of one setting."""
    import dataclasses

    rng = np.random.default_rng(args.seed)
    states, refs = [], []
    for _ in range(args.batch_problems):  # (the "modes" section's draws)
        states.append(random_state(rng))
        refs.append(rng.uniform(-1.2, 1.2, 6) * VMAX)
    if setting == "random":
        return {}, states, np.array(refs)
    drng = np.random.default_rng([args.seed, 1])
    states = [dataclasses.replace(s, obstacle_image_velocity=drng.normal(0.0, 0.1, 2),
                                  obstacle_radius_rate=float(drng.normal(0.0, 0.02))) for s in states]
    return {"fov": True, "radius_model": "cone", "obstacle_drift": True}, states, np.array(refs)


def _bench_batch(args) -> dict:
    """The batched-shield section (module docstring)."""
    import os

    import numba

    sizes = [int(x) for x in args.batch_sizes.split(",")]
    P = args.batch_problems
    out = {
        "description": ("per-problem amortised wall time (median over rounds of round total / problems) of "
                        "SafetyFilter.project_batch in batches of N vs the loop of single project calls on the "
                        "same problems, interleaved in each round"),
        "numba_threads": numba.get_num_threads(),
        "NUMBA_NUM_THREADS": os.environ.get("NUMBA_NUM_THREADS"),
        "threading_layer": None,
        "cpu_count": os.cpu_count(),
        "load_average_before": list(os.getloadavg()),
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "measured": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "problems": P,
        "repeats": args.batch_repeats,
        "gamma": args.gamma,
        "seed": args.seed,
        "settings": {},
    }
    for setting in ("random", "wrapper_defaults"):
        kw, states, refs = _batch_problems(args, setting)
        sec = {"filter_settings": kw or {"fov": False, "radius_model": "disc", "obstacle_drift": False}, "modes": {}}
        for mode in [md for md in FILTER_MODES if md != "none"]:
            filt = SafetyFilter(mode=mode, confidence=0.9, gamma=args.gamma, noise_std=DEFAULT_NOISE_STD, v_max=VMAX,
                                metric=METRIC, **kw)
            full = filt.project_batch(states, refs)  # (compiles on first use; not timed)
            if out["threading_layer"] is None:
                out["threading_layer"] = numba.threading_layer()
            single = [filt.project(st, v) for st, v in zip(states, refs, strict=True)]
            diff = max(float(np.abs(r.twist - full.twists[j]).max()) for j, r in enumerate(single))
            rec = {"infeasible": int((~full.feasible).sum()), "intervened": int(full.intervened.sum()),
                   "max_abs_twist_difference": diff,
                   "flags_equal": all(r.feasible == full.feasible[j] and r.status == full.status[j]
                                      for j, r in enumerate(single)),
                   "sizes": {}}
            for N in sizes:
                cuts = list(range(0, P, N))
                tb, tl = [], []
                for _ in range(args.batch_repeats):
                    t_batch = t_loop = 0.0
                    for c0 in cuts:
                        sl = slice(c0, min(c0 + N, P))
                        t = time.perf_counter()
                        filt.project_batch(states[sl], refs[sl])
                        t_batch += time.perf_counter() - t
                        t = time.perf_counter()
                        for st, v in zip(states[sl], refs[sl], strict=True):
                            filt.project(st, v)
                        t_loop += time.perf_counter() - t
                    tb.append(t_batch / P)
                    tl.append(t_loop / P)
                b, lp = float(np.median(tb)), float(np.median(tl))
                rec["sizes"][str(N)] = {"batch_us_per_problem": _us(b), "loop_us_per_problem": _us(lp),
                                        "speedup": lp / b, "batch_rounds_us": [_us(x) for x in tb],
                                        "loop_rounds_us": [_us(x) for x in tl]}
            rec.update(_kernel_floor(filt, states, refs, full, args.batch_repeats))
            sec["modes"][mode] = rec
            print(f"{setting} {mode}: " + ", ".join(f"N={n} x{c['speedup']:.1f}" for n, c in rec["sizes"].items()),
                  flush=True)
        out["settings"][setting] = sec
    out["load_average_after"] = list(os.getloadavg())
    return out


def _kernel_floor(filt, states, refs, full, repeats) -> dict:
    """The solver's own time: the single kernel on each problem's prebuilt data (no Python
    around it), per problem, median over rounds; and the share of it spent on the
    infeasible problems. The batch cannot go below this divided by the thread count."""
    from safety.solver import project_raw

    data = [filt.constraints(st) for st in states]
    rounds, shares = [], []
    for _ in range(repeats):
        times = np.empty(len(states))
        for j, ((G, g, block), v) in enumerate(zip(data, refs, strict=True)):
            t = time.perf_counter()
            project_raw(v, filt._lb, filt._ub, G, g, block, filt.tol)
            times[j] = time.perf_counter() - t
        rounds.append(times.mean())
        shares.append(times[~full.feasible].sum() / times.sum())
    return {"kernel_floor_us_per_problem": _us(np.median(rounds)),
            "kernel_share_on_infeasible": float(np.median(shares))}


def _print_batch(res: dict) -> None:
    print(f"batched shield: {res['numba_threads']} numba threads ({res['threading_layer']}), "
          f"{res['problems']} problems, load {res['load_average_before']}")
    for setting, sec in res["settings"].items():
        print(f"-- {setting} {sec['filter_settings']}")
        for mode, rec in sec["modes"].items():
            cells = "  ".join(f"N={n}: {c['batch_us_per_problem']:.1f} vs {c['loop_us_per_problem']:.1f} us "
                              f"(x{c['speedup']:.1f})" for n, c in rec["sizes"].items())
            print(f"{mode:13s} {cells}  [kernel floor {rec['kernel_floor_us_per_problem']:.1f} us, "
                  f"{100 * rec['kernel_share_on_infeasible']:.0f}% on infeasible; "
                  f"max diff {rec['max_abs_twist_difference']:.1e}]")


def _joint_problems(args):
    """``[(ImageState, ArmState, v_ref), ...]`` for the joint-space section (see the docstring)."""
    import gymnasium as gym

    import occlusion_ibvs_env  # noqa: F401
    from safety import ArmState

    env = gym.make("OcclusionIBVS-v0", action_space="joint_velocity")
    env.reset(seed=args.seed)
    u = env.unwrapped
    rng = np.random.default_rng(args.seed + 7)
    q0 = np.radians([0.0, 45.0, -180.0, 0.0, 45.0, 0.0])
    out = []
    for _ in range(args.joint_states):
        q = q0 + rng.uniform(-0.3, 0.3, 6)
        u._q = q
        u._set_kinematics(q)
        d = u.arm_state()
        a, b, r = d["capsules"]["a"], d["capsules"]["b"], d["capsules"]["radius"]
        centres, vels = [], []
        for _k in range(2):
            i = int(rng.integers(len(r)))
            axis = b[i] - a[i]
            p = a[i] + rng.uniform(0.1, 0.9) * axis
            n = rng.normal(size=3)
            if axis @ axis > 0:
                n -= axis * (n @ axis) / (axis @ axis)
            n /= np.linalg.norm(n)
            centres.append(p + (r[i] + 0.05 + rng.uniform(0.02, 0.10)) * n)
            v = rng.normal(size=3)
            vels.append(0.3 * v / np.linalg.norm(v))
        d["spheres"] = {"center": np.array(centres), "velocity": np.array(vels), "radius": np.full(2, 0.05),
                        "present": np.ones(2, dtype=bool)}
        out.append((random_state(rng), ArmState.from_context(d), rng.uniform(-1.2, 1.2, 6) * VMAX, d))
    env.close()
    return out


def _bench_joint(args, tqdm) -> dict:
    from safety import ArmState
    from safety.reference import solve_joint_rebuild

    problems = _joint_problems(args)
    t_ctx = []
    for _, _, _, d in problems[:50]:
        best = np.inf
        for _r in range(args.repeats):
            _, t = _timed(ArmState.from_context, d)
            best = min(best, t)
        t_ctx.append(best)
    section = {
        "description": ("project_joint on random image states x env arm_state() at random poses with 2 spheres "
                        "0.02-0.10 m from the links (0.3 m/s); cvxpy+clarabel solve_joint_rebuild in qd, same run"),
        "states": len(problems), "cvxpy_states": min(args.joint_cvxpy_states, len(problems)),
        "repeats": args.repeats, "arm_state_from_context_us": _us(np.median(t_ctx)), "modes": {},
    }
    for mode in FILTER_MODES:
        # with the opt-in singularity barrier: issue 13's target is "with collision and singularity rows"
        filt = SafetyFilter(mode=mode, confidence=0.9, gamma=args.gamma, noise_std=DEFAULT_NOISE_STD, v_max=VMAX,
                            fov=True, space="joint", sigma_floor=0.05, metric=METRIC)
        times, statuses, rows, active = [], Counter(), [], Counter()
        for st, arm, v, _ in problems[:3]:  # warm-up (kernel load, first-call dispatch)
            filt.project_joint(st, arm, v)
        for st, arm, v, _ in tqdm(problems, desc=f"joint {mode}", leave=False):
            best = np.inf
            for _r in range(args.repeats):
                res, t = _timed(filt.project_joint, st, arm, v)
                best = min(best, t)
            times.append(best)
            statuses[res.status] += 1
            active.update(res.active)
            rows.append(filt.joint_constraints(st, arm)[3].shape[0])
        # baseline in the same run: the camera-space filter on the same image states and references
        cam = SafetyFilter(mode=mode, confidence=0.9, gamma=args.gamma, noise_std=DEFAULT_NOISE_STD, v_max=VMAX,
                           fov=True, metric=METRIC)
        cam_times = []
        for st, _, v, _ in problems:
            best = np.inf
            for _r in range(args.repeats):
                _, t = _timed(cam.project, st, v)
                best = min(best, t)
            cam_times.append(best)
        cv_times, cv_dev = [], []
        for st, arm, v, _ in problems[: section["cvxpy_states"]]:
            (qd, status), t = _timed(solve_joint_rebuild, filt, st, arm, v)
            cv_times.append(t)
            res = filt.project_joint(st, arm, v)
            if qd is not None and res.feasible:
                cv_dev.append(float(np.abs(qd - res.joint_rates).max()))
        times = np.array(times)
        section["modes"][mode] = {
            "median_us": _us(np.median(times)), "p99_us": _us(np.percentile(times, 99)),
            "max_us": _us(times.max()), "statuses": dict(statuses), "active_counts": dict(active),
            "median_arm_rows": float(np.median(rows)),
            "camera_project_median_us": _us(np.median(cam_times)),
            "camera_project_p99_us": _us(np.percentile(cam_times, 99)),
            "cvxpy_median_us": _us(np.median(cv_times)) if cv_times else None,
            "cvxpy_p99_us": _us(np.percentile(cv_times, 99)) if cv_times else None,
            "ratio_cvxpy_median": float(np.median(cv_times) / np.median(times)) if cv_times else None,
            "max_abs_qd_diff_vs_cvxpy": max(cv_dev) if cv_dev else None,
            "compared_with_cvxpy": len(cv_dev),
        }
    return section


def _print_joint(section: dict) -> None:
    print(f"\njoint space ({section['states']} problems, cvxpy on {section['cvxpy_states']}; "
          f"ArmState.from_context {section['arm_state_from_context_us']:.1f} us)")
    print(f"{'mode':14s} {'median us':>10s} {'p99 us':>9s} {'camera med':>10s} {'cvxpy med':>10s} {'ratio':>7s} "
          f"{'rows':>5s}  statuses")
    for mode, r in section["modes"].items():
        cv = r["cvxpy_median_us"]
        print(f"{mode:14s} {r['median_us']:10.1f} {r['p99_us']:9.1f} {r['camera_project_median_us']:10.1f} "
              f"{cv if cv else float('nan'):10.1f} "
              f"{r['ratio_cvxpy_median'] or float('nan'):7.1f} {r['median_arm_rows']:5.0f}  {r['statuses']}")


def _bench_metric(args) -> dict:
    """``metric="image"`` against ``metric="twist"`` and clarabel with the same ``W``, same run.

    The batched section's wrapper-default problems (FoV rows, cone radius, drift); per mode:
    median single ``project`` per metric (each state's time the min over ``--repeats``
    calls, the two metrics interleaved), the batched call at N = all problems (per problem,
    median over ``--repeats`` rounds) and a cvxpy/clarabel rebuild of the image-metric
    problem on the first ``--cvxpy-states`` states (``safety.reference.solve_rebuild(W=)``)."""
    from safety.metric import image_metric
    from safety.reference import solve_rebuild

    kw, states, refs = _batch_problems(args, "defaults")
    out = {"problems": len(states), "settings": kw, "repeats": args.repeats, "cvxpy_states": args.cvxpy_states,
           "modes": {}}
    for mode in [m for m in FILTER_MODES if m != "none"]:
        f = {m: SafetyFilter(mode=mode, confidence=0.9, gamma=args.gamma, noise_std=DEFAULT_NOISE_STD, v_max=VMAX,
                             metric=m, **kw) for m in ("twist", "image")}
        for filt in f.values():  # (compile and warm)
            filt.project(states[0], refs[0])
            filt.project_batch(states[:16], refs[:16])
        t = {m: [] for m in f}
        for st, v in zip(states, refs, strict=True):
            best = {m: np.inf for m in f}
            for _ in range(args.repeats):
                for m, filt in f.items():
                    best[m] = min(best[m], _timed(filt.project, st, v)[1])
            for m in f:
                t[m].append(best[m])
        batch = {m: [] for m in f}
        for _ in range(args.repeats):
            for m, filt in f.items():
                batch[m].append(_timed(filt.project_batch, states, refs)[1] / len(states))
        cv = []
        for st, v in list(zip(states, refs, strict=True))[:args.cvxpy_states]:
            W = image_metric(st.features, st.depths, VMAX, f["image"].image_weight)
            cv.append(_timed(solve_rebuild, f["image"], st, v, None, 0.0, W)[1])
        rec = {m: {"project_median_us": _us(np.median(t[m])), "project_p99_us": _us(np.quantile(t[m], 0.99)),
                   "batch_per_problem_median_us": _us(np.median(batch[m]))} for m in f}
        rec["image"]["cvxpy_rebuild_median_us"] = _us(np.median(cv))
        rec["image_over_twist_project"] = float(np.median(t["image"]) / np.median(t["twist"]))
        rec["image_over_twist_batch"] = float(np.median(batch["image"]) / np.median(batch["twist"]))
        rec["cvxpy_over_image_project"] = float(np.median(cv) / np.median(t["image"][:len(cv)]))
        out["modes"][mode] = rec
        tw, im = rec["twist"], rec["image"]
        print(f"{mode:>13}: project twist {tw['project_median_us']:.0f} us, image {im['project_median_us']:.0f} us "
              f"({rec['image_over_twist_project']:.2f}x); batch per problem {tw['batch_per_problem_median_us']:.0f} / "
              f"{im['batch_per_problem_median_us']:.0f} us ({rec['image_over_twist_batch']:.2f}x); clarabel rebuild "
              f"{rec['cvxpy_over_image_project']:.0f}x image")
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=300)
    ap.add_argument("--cvxpy-states", type=int, default=100, help="states (the first ones) also solved with cvxpy")
    ap.add_argument(
        "--repeats", type=int, default=3,
        help="timing repeats per state (min taken); interleaved shield/rebuild/dpp rounds on the cvxpy subset",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gamma", type=float, default=2.0)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "shield.json")
    ap.add_argument("--rollout-episodes", type=int, default=2, help="closed-loop episodes per mode (0: skip)")
    ap.add_argument("--rollout-states", type=int, default=200, help="closed-loop states kept per mode (evenly spaced)")
    ap.add_argument("--multi-states", type=int, default=60, help="states per size of the 'obstacles' section (0: skip)")
    ap.add_argument("--multi-cvxpy-states", type=int, default=8, help="of those, the first ones also solved with cvxpy")
    ap.add_argument("--multi-repeats", type=int, default=2, help="timing repeats in the 'obstacles' section")
    ap.add_argument("--only-batch", action="store_true",
                    help="run only the batched-shield section and write it to --batch-out")
    ap.add_argument("--batch-out", type=Path, default=Path(__file__).parent / "results" / "shield_batch.json")
    ap.add_argument("--batch-problems", type=int, default=256, help="problems of the batched-shield section")
    ap.add_argument("--batch-sizes", type=str, default="1,16,64,256", help="batch sizes N (comma-separated)")
    ap.add_argument("--batch-repeats", type=int, default=5, help="timing rounds of the batched-shield section")
    ap.add_argument("--joint-states", type=int, default=200, help="problems of the joint-space section (0: skip)")
    ap.add_argument("--joint-cvxpy-states", type=int, default=30,
                    help="of those, the first ones also solved with cvxpy")
    ap.add_argument("--joint-out", type=Path, default=Path(__file__).parent / "results" / "shield_joint.json")
    ap.add_argument("--only-joint", action="store_true",
                    help="run only the joint-space section and write it to --joint-out")
    ap.add_argument("--only-metric", action="store_true",
                    help="run only the image-metric section (metric='image' vs 'twist' vs clarabel) into --metric-out")
    ap.add_argument("--metric-out", type=Path, default=Path(__file__).parent / "results" / "shield_metric.json")
    ap.add_argument("--only-multi", action="store_true",
                    help="run only the 'obstacles' section and write it into the existing --out JSON")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.multi_repeats < 1:
        ap.error("--repeats and --multi-repeats must be >= 1")
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        def tqdm(x, **_):
            return x

    warnings.simplefilter("ignore")
    if args.only_batch:
        results = _bench_batch(args)
        args.batch_out.parent.mkdir(parents=True, exist_ok=True)
        args.batch_out.write_text(json.dumps(results, indent=2))
        _print_batch(results)
        print(f"wrote {args.batch_out}")
        return results
    if args.only_metric:
        section = _bench_metric(args)
        section.update(machine=platform.processor() or platform.machine(), python=platform.python_version(),
                       measured=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), gamma=args.gamma,
                       v_max=VMAX.tolist())
        args.metric_out.parent.mkdir(parents=True, exist_ok=True)
        args.metric_out.write_text(json.dumps(section, indent=2))
        print(f"wrote {args.metric_out}")
        return section
    if args.only_joint:
        section = _bench_joint(args, tqdm)
        section.update(machine=platform.processor() or platform.machine(), python=platform.python_version(),
                       measured=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), gamma=args.gamma,
                       v_max=VMAX.tolist())
        args.joint_out.parent.mkdir(parents=True, exist_ok=True)
        args.joint_out.write_text(json.dumps(section, indent=2))
        _print_joint(section)
        print(f"wrote {args.joint_out}")
        return section
    if args.only_multi:
        results = json.loads(args.out.read_text())
        results["obstacles"] = _bench_obstacles(args, tqdm)
        results["obstacles"].update(machine=platform.processor() or platform.machine(),
                                    python=platform.python_version(),
                                    measured=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
        args.out.write_text(json.dumps(results, indent=2))
        _print_obstacles(results["obstacles"])
        print(f"wrote {args.out}")
        return results
    rng = np.random.default_rng(args.seed)
    problems = [(random_state(rng), rng.uniform(-1.2, 1.2, 6) * VMAX) for _ in range(args.states)]
    results = {
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "states": args.states,
        "cvxpy_states": args.cvxpy_states,
        "repeats": args.repeats,
        "timing": (
            "per-state time = min over --repeats calls; on the cvxpy subset shield, rebuild and dpp calls are "
            "interleaved in each round; ratio_* = median(cvxpy per-state) / median(shield per-state) on the same "
            "states, ratio_*_per_state_median = median of per-state ratios; back_to_back: the same with each "
            "function's repeats run in a row; DPP built and solved once before timing"
        ),
        "gamma": args.gamma,
        "v_max": VMAX.tolist(),
        "modes": {},
    }
    for mode in [m for m in FILTER_MODES if m != "none"]:
        filt = SafetyFilter(mode=mode, confidence=0.9, gamma=args.gamma, noise_std=DEFAULT_NOISE_STD, v_max=VMAX,
                            metric=METRIC)
        results["modes"][mode] = _bench(filt, problems, args, tqdm, mode)
    if args.rollout_episodes > 0:
        results["closed_loop"] = {
            "description": ("states from seeded MPC rollouts of OcclusionIBVS-v0 behind PrCBCSafetyWrapper(mode) "
                            "defaults, obstacle in front"),
            "episodes": args.rollout_episodes,
            "seed": args.seed,
            "modes": {},
        }
        for mode in [m for m in FILTER_MODES if m != "none"]:
            filt, cl = _record_closed_loop(mode, args)
            rec = _bench(filt, cl, args, tqdm, mode + " (loop)")
            rec["filter"] = repr(filt)
            results["closed_loop"]["modes"][mode] = rec

    if args.multi_states > 0:
        results["obstacles"] = _bench_obstacles(args, tqdm)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    _print_table("random states (paper-exact filter settings)", results["modes"])
    if "closed_loop" in results:
        _print_table("closed-loop MPC states (wrapper defaults)", results["closed_loop"]["modes"])
    if "obstacles" in results:
        _print_obstacles(results["obstacles"])
    print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
