"""Fuzzing the shield: whatever the state, the filter never returns a falsely feasible twist.

Every mode and option (FoV rows, disc/cone radius, obstacle drift) is fed seeded states from
six families: ordinary random states, extreme magnitudes (radius, depths, features and
drift spread over 1e-200 .. 1e200), duplicated features, a feature exactly at the obstacle
centre, near-zero depths and huge references. For every call one of two things must happen:

* an :class:`~safety.exceptions.InputError` (a ``ShieldError`` and ``ValueError``) -- only
  for the families that can overflow the certificate arithmetic; or
* a :class:`~safety.filter.FilterResult` whose twist is finite and inside the box, whose
  ``status`` is one of :data:`safety.filter.STATUSES`, with ``feasible`` exactly when
  ``status == "optimal"``, and where ``feasible=True`` implies that the violation
  *recomputed independently of the solver* (the mode's own numpy constraint functions,
  ``SafetyFilter.constraints`` and ``block.values``, at the returned twist) is at most the
  documented tolerance ``tol + 1e-12 * magnitude`` (``magnitude`` the sum of the absolute
  values of the terms of the constraint, i.e. its floating-point rounding scale;
  docs/SHIELD.md, "Limits").

The work of every call is bounded by the solver's budget (counted, not timed), and the
slowest call's thread CPU time is compared with the median's (a floor keeps a loaded
machine from failing the check by scheduling noise).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from safety import ImageState, InputError, SafetyFilter, ShieldError
from safety.constraints import HuberBlock, NormSumBlock, QuadraticBlock
from safety.filter import STATUSES
from safety.solver import MAX_QP_TOTAL, MAX_SQP_TOTAL
from safety.testing import DEFAULT_NOISE_STD, random_state

VMAX = np.array([0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
SOLVED_MODES = ("cbc", "prcbc", "prcbc_tight", "prcbc_robust")
FAMILIES = ("ordinary", "extreme", "duplicated", "at_centre", "near_zero_depth", "huge_reference")
#: Families whose states may overflow the certificate arithmetic (an InputError is allowed).
MAY_OVERFLOW = ("extreme", "near_zero_depth")
ROUNDING = 1e-12
#: The slowest call may take this many times the median, or this floor (s), whichever is
#: larger (thread CPU time, so other processes on a loaded machine do not count).
TIME_RATIO = 100.0
TIME_FLOOR_S = 0.02


def _log_uniform(rng, lo, hi, size=None):
    return 10.0 ** rng.uniform(lo, hi, size)


def _case(rng: np.random.Generator, family: str, drift: bool):
    """One fuzz state and reference of ``family``."""
    st = random_state(rng, num_features=int(rng.integers(1, 6)))
    m = st.num_features
    v_ref = rng.uniform(-1.5, 1.5, 6) * VMAX
    if family == "extreme":
        fields = {}
        for name in rng.choice(["obstacle_radius", "obstacle_depth", "depths", "features", "obstacle_center"],
                               size=int(rng.integers(1, 3)), replace=False):
            scale = _log_uniform(rng, -200, 200)
            if name == "obstacle_radius":
                fields[name] = scale
            elif name == "obstacle_depth":
                fields[name] = scale
            elif name == "depths":
                fields[name] = st.depths * scale
            elif name == "features":
                fields[name] = st.features * scale
            else:
                fields[name] = st.obstacle_center * scale
        st = replace(st, **fields)
    elif family == "duplicated":
        f = st.features.copy()
        d = st.depths.copy()
        if m > 1:
            f[1] = f[0]
            d[1] = d[0]
        st = replace(st, features=np.vstack((f, f[:1])), depths=np.concatenate((d, d[:1])))
    elif family == "at_centre":
        i = int(rng.integers(m))
        st = replace(st, obstacle_center=st.features[i].copy())
    elif family == "near_zero_depth":
        d = st.depths.copy()
        d[int(rng.integers(m))] = _log_uniform(rng, -300, -3)
        st = replace(st, depths=d, obstacle_depth=float(_log_uniform(rng, -300, 0)) if rng.random() < 0.5
                     else st.obstacle_depth)
    elif family == "huge_reference":
        v_ref = rng.normal(size=6) * _log_uniform(rng, 0, 300)
    if drift:
        vel = rng.normal(size=2) * 0.05
        rate = float(rng.normal() * 0.01)
        if family == "extreme" and rng.random() < 0.5:
            vel = vel * _log_uniform(rng, 0, 200)
            rate = rate * float(_log_uniform(rng, 0, 200))
        st = replace(st, obstacle_image_velocity=vel, obstacle_radius_rate=rate)
    return st, v_ref


def _abs_matvec(M, V):
    return np.abs(M) @ np.abs(V)


def recomputed_violation(filt: SafetyFilter, st: ImageState, V: np.ndarray) -> tuple[float, float]:
    """``(violation, allowance)`` at ``V`` from the mode's numpy constraint functions.

    ``violation = max(0, -min_j f_j(V))`` over the certificates and the box, and
    ``allowance = tol + ROUNDING * max_j magnitude_j``, the magnitude of a constraint being
    the sum of the absolute values of its terms (its rounding scale in floating point).
    """
    G, g, block = filt.constraints(st)
    parts = [np.abs(V) - filt.v_max]
    mags = [np.zeros(1)]
    with np.errstate(all="ignore"):
        if G is not None:
            parts.append(g - G @ V)
            mags.append(np.abs(g) + _abs_matvec(G, V))
        if block is not None:
            parts.append(-block.values(V))
            aV = np.abs(V)
            if isinstance(block, QuadraticBlock):
                m_i = np.einsum("a,mab,b->m", aV, np.abs(block.A), aV) + np.abs(block.b) @ aV + np.abs(block.c)
            elif isinstance(block, HuberBlock):
                nu = np.linalg.norm(np.abs(block.P) @ aV + np.abs(block.p), axis=-1)
                r, gam = block.r, block.gamma
                m_i = np.abs(block.q) @ aV + np.abs(block.c0) + gam * r * r + 2.0 * r * nu + nu * nu / gam
            else:
                assert isinstance(block, NormSumBlock)
                nz = np.linalg.norm(np.abs(block.M) @ aV + np.abs(block.n), axis=-1) + np.sqrt(block.eps2)
                m_i = np.abs(block.q) @ aV + np.abs(block.c0) + np.einsum("mk,mk->m", block.alpha, nz)
            mags.append(m_i)
    values = np.concatenate(parts)
    # a constraint that cannot be evaluated (NaN, or an overflow whose sign says nothing)
    # counts as infinitely violated
    viol = np.inf if not np.isfinite(values).all() else max(0.0, float(values.max()))
    mag = float(np.concatenate(mags).max())
    return viol, filt.tol + ROUNDING * mag


def _filters():
    out = []
    for mode in SOLVED_MODES:
        for fov in (False, True):
            for radius_model in ("disc", "cone"):
                for drift in (False, True):
                    out.append(SafetyFilter(
                        mode=mode, confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=VMAX, fov=fov,
                        radius_model=radius_model, obstacle_drift=drift,
                    ))
    return out


def _fuzz(per_family: int, seed: int):
    """Run every filter on ``per_family`` states of every family; return the statistics."""
    rng = np.random.default_rng(seed)
    calls = 0
    raised = 0
    feasible = 0
    times = {mode: [] for mode in SOLVED_MODES}
    for filt in _filters():
        filt.project(random_state(np.random.default_rng(0)) if not filt.obstacle_drift else
                     _case(np.random.default_rng(0), "ordinary", True)[0], np.zeros(6))  # warm (dispatch)
        for family in FAMILIES:
            for _ in range(per_family):
                st, v_ref = _case(rng, family, filt.obstacle_drift)
                t0 = time.thread_time()
                try:
                    res = filt.project(st, v_ref)
                except InputError as e:
                    assert isinstance(e, ShieldError) and isinstance(e, ValueError)
                    assert family in MAY_OVERFLOW, f"{family} state raised {e}"
                    raised += 1
                    continue
                times[filt.mode].append(time.thread_time() - t0)
                calls += 1
                ctx = f"{filt!r}, family {family}, state {st}, v_ref {v_ref}, result {res}"
                V = res.twist
                assert V.shape == (6,) and np.all(np.isfinite(V)), ctx
                assert np.all(np.abs(V) <= VMAX), ctx
                assert res.status in STATUSES, ctx
                assert res.feasible == (res.status == "optimal"), ctx
                assert res.iterations <= MAX_SQP_TOTAL + MAX_QP_TOTAL, ctx
                assert res.qp_iterations <= MAX_QP_TOTAL + MAX_SQP_TOTAL, ctx
                if res.feasible:
                    feasible += 1
                    viol, allowed = recomputed_violation(filt, st, V)
                    assert viol <= allowed, f"feasible=True but the recomputed violation is {viol:.3e}: {ctx}"
                    assert res.max_violation <= filt.tol, ctx
                if not res.intervened:
                    assert np.array_equal(V, v_ref) and res.feasible, ctx
    return calls, raised, feasible, times


def _check_times(times):
    for mode, ts in times.items():
        ts = np.asarray(ts)
        bound = max(TIME_RATIO * float(np.median(ts)), TIME_FLOOR_S)
        assert ts.max() <= bound, f"{mode}: slowest call {ts.max():.4f} s, median {np.median(ts):.2e} s"


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_fuzz_every_mode_never_falsely_feasible():
    """~2900 calls over 32 filter configurations and 6 state families (default suite)."""
    calls, raised, feasible, times = _fuzz(per_family=15, seed=20261215)
    assert calls + raised == 32 * 6 * 15
    # the families exercise what they claim: both outcomes occur, most calls are answered
    assert raised > 50 and calls > 2000 and feasible > 500
    _check_times(times)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_fuzz_every_mode_never_falsely_feasible_large():
    calls, raised, feasible, times = _fuzz(per_family=150, seed=7)
    assert calls + raised == 32 * 6 * 150
    _check_times(times)
