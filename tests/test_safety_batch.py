"""The batched shield (safety.batch): project_batch gives the single project's answers.

The reference is the single path, ``SafetyFilter.project`` on each problem alone (itself
tested against cvxpy + clarabel in test_safety_solver.py / test_safety_reference.py); the
batch builds its certificate data by other code (batched numpy) and solves in another
compiled loop, so agreement to 1e-12 on every field, for every mode and setting, is the
check that neither the batched formulas nor the ragged kernel lost or changed a term.
"""

from __future__ import annotations

import dataclasses

import numba
import numpy as np
import pytest

from safety import InputError, SafetyFilter
from safety.batch import BAD_DATA_STATUS, BatchResult, FovOnly, project_problems
from safety.testing import DEFAULT_NOISE_STD, random_multi_state, random_state

VMAX = np.array([0.1, 0.1, 0.1, 0.5, 0.5, 0.5])
MODES = ("cbc", "prcbc", "prcbc_tight", "prcbc_robust")
TOL = 1e-12


def _with_drift(st, rng):
    M = st.num_obstacles
    if np.ndim(st.obstacle_center) == 1:
        return dataclasses.replace(st, obstacle_image_velocity=rng.normal(0.0, 0.1, 2),
                                   obstacle_radius_rate=float(rng.normal(0.0, 0.02)))
    return dataclasses.replace(st, obstacle_image_velocity=rng.normal(0.0, 0.1, (M, 2)),
                               obstacle_radius_rate=rng.normal(0.0, 0.02, M))


def _mixed_states(seed: int, n_single: int = 24, n_multi: int = 9):
    """Single-obstacle states (scalar form, 4 features) interleaved with multi-obstacle ones
    (2 obstacles x 4 features, 3 x 6 features, and one obstacle in the array form), all
    with drift: several layouts in one batch, in an order the grouping must restore."""
    rng = np.random.default_rng(seed)
    states = [random_state(rng) for _ in range(n_single)]
    multi = []
    for k in range(n_multi):
        if k % 3 == 0:
            multi.append(random_multi_state(rng, num_features=4, num_obstacles=2))
        elif k % 3 == 1:
            multi.append(random_multi_state(rng, num_features=6, num_obstacles=3))
        else:
            multi.append(random_multi_state(rng, num_features=4, num_obstacles=1))
    for k, st in enumerate(multi):
        states.insert(3 * k + 1, st)
    states = [_with_drift(st, rng) for st in states]
    refs = rng.uniform(-1.2, 1.2, (len(states), 6)) * VMAX
    return states, refs


def _assert_same(filt, states, refs, br: BatchResult):
    assert len(br) == len(states)
    for j, (st, v) in enumerate(zip(states, refs, strict=True)):
        r = filt.project(st, v)
        assert np.abs(r.twist - br.twists[j]).max() <= TOL, (j, r.twist, br.twists[j])
        assert r.feasible == br.feasible[j], j
        assert r.intervened == br.intervened[j], j
        assert r.status == br.status[j], (j, r.status, br.status[j])
        assert r.iterations == br.iterations[j], j
        assert r.qp_iterations == br.qp_iterations[j], j
        for name in ("slack", "max_violation", "kkt_residual"):
            a, b = getattr(r, name), getattr(br, name)[j]
            assert a == b or abs(a - b) <= TOL, (j, name, a, b)
        assert not br.bad_data[j]


@pytest.mark.parametrize("radius_model", ["disc", "cone"])
@pytest.mark.parametrize("mode", MODES)
def test_batch_equals_single_project_for_every_mode_and_setting(mode, radius_model):
    states, refs = _mixed_states(1)
    n_infeasible = n_intervened = 0
    for fov in (False, True):
        for drift in (False, True):
            filt = SafetyFilter(mode, 0.9, 2.0, DEFAULT_NOISE_STD, VMAX, fov=fov, radius_model=radius_model,
                                obstacle_drift=drift)
            br = filt.project_batch(states, refs)
            _assert_same(filt, states, refs, br)
            n_infeasible += int((~br.feasible).sum())
            n_intervened += int(br.intervened.sum())
    # the comparison covered infeasible problems (least-violation answers) and solved ones
    assert n_infeasible > 0
    assert n_intervened > n_infeasible


def test_batch_of_many_random_states_paper_settings():
    """150 single-obstacle states per mode at the paper-exact settings (the benchmark's)."""
    rng = np.random.default_rng(7)
    states = [random_state(rng) for _ in range(150)]
    refs = rng.uniform(-1.2, 1.2, (150, 6)) * VMAX
    for mode in MODES:
        filt = SafetyFilter(mode, 0.9, 2.0, DEFAULT_NOISE_STD, VMAX)
        _assert_same(filt, states, refs, filt.project_batch(states, refs))


def test_mode_none_and_safe_references_pass_unchanged():
    states, refs = _mixed_states(2, 6, 3)
    br = SafetyFilter("none").project_batch(states, refs)
    assert np.array_equal(br.twists, refs) and br.feasible.all() and not br.intervened.any()
    # a reference that is already safe comes back bit-identical, not intervened
    filt = SafetyFilter("prcbc", 0.9, 2.0, DEFAULT_NOISE_STD, VMAX)
    zero = np.zeros((len(states), 6))
    br = filt.project_batch(states, zero)
    for j, st in enumerate(states):
        r = filt.project(st, zero[j])
        assert br.intervened[j] == r.intervened
        if not r.intervened:
            assert np.array_equal(br.twists[j], zero[j])


def test_thread_count_does_not_change_the_answers():
    states, refs = _mixed_states(3)
    filt = SafetyFilter("prcbc_robust", 0.9, 2.0, DEFAULT_NOISE_STD, VMAX, fov=True, obstacle_drift=True)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = filt.project_batch(states, refs)
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        two = filt.project_batch(states, refs)
    finally:
        numba.set_num_threads(before)
    assert np.array_equal(one.twists, two.twists)
    assert one.status == two.status
    assert np.array_equal(one.iterations, two.iterations)
    _assert_same(filt, states, refs, one)


@pytest.mark.parametrize("mode", MODES)
def test_bad_problems_are_flagged_not_raised(mode):
    """Non-finite data (a reference with NaN, a state whose certificate data overflow) make
    the single project raise; the batch flags those problems and solves the others."""
    states, refs = _mixed_states(4, 8, 2)
    refs = refs.copy()
    refs[2, 3] = np.nan
    overflow = dataclasses.replace(states[5], obstacle_depth=1e-200, obstacle_radius=1e-201)
    states[5] = overflow
    filt = SafetyFilter(mode, 0.9, 2.0, DEFAULT_NOISE_STD, VMAX, obstacle_drift=True)
    with pytest.raises(InputError):
        filt.project(states[5], refs[5])
    with pytest.raises(InputError):
        filt.project(states[2], refs[2])
    br = filt.project_batch(states, refs)
    assert np.flatnonzero(br.bad_data).tolist() == [2, 5]
    for j in (2, 5):
        assert br.status[j] == BAD_DATA_STATUS and not br.feasible[j]
        assert np.array_equal(br.twists[j], np.zeros(6))  # the fallback: zero, clipped to the box
        with pytest.raises(InputError, match="non-finite"):
            br.item(j)
    ok = [j for j in range(len(states)) if j not in (2, 5)]
    _assert_same(filt, [states[j] for j in ok], refs[ok],
                 filt.project_batch([states[j] for j in ok], refs[ok]))
    for j in ok:
        r = filt.project(states[j], refs[j])
        assert np.abs(r.twist - br.twists[j]).max() <= TOL and r.status == br.status[j]


def test_whole_batch_errors_name_the_problem():
    states, refs = _mixed_states(5, 4, 0)
    filt = SafetyFilter("prcbc", 0.9, 2.0, DEFAULT_NOISE_STD, VMAX, fov=True, obstacle_drift=True)
    with pytest.raises(InputError, match=r"shape \(N, 6\) = \(4, 6\)"):
        filt.project_batch(states, refs[:3])
    with pytest.raises(InputError, match=r"states\[1\] must be an ImageState"):
        filt.project_batch([states[0], "state", states[2], states[3]], refs)
    no_drift = dataclasses.replace(states[3], obstacle_image_velocity=None, obstacle_radius_rate=None)
    with pytest.raises(InputError, match=r"states\[3\]: obstacle_drift=True"):
        filt.project_batch(states[:3] + [no_drift], refs)
    no_bounds = dataclasses.replace(states[2], image_bounds=None)
    with pytest.raises(InputError, match=r"states\[2\]: fov=True"):
        filt.project_batch(states[:2] + [no_bounds, states[3]], refs)
    empty = filt.project_batch([], np.zeros((0, 6)))
    assert len(empty) == 0


def test_fov_only_and_passthrough_problems_match_the_single_filter():
    states, refs = _mixed_states(6, 6, 0)
    filt = SafetyFilter("prcbc", 0.9, 2.0, DEFAULT_NOISE_STD, VMAX, fov=True, obstacle_drift=True)
    st = states[1]
    problems = list(states)
    problems[1] = FovOnly(st.features, st.depths, st.image_bounds)
    problems[4] = None
    refs = refs.copy()
    refs[1] = np.array([0.1, 0.1, 0.0, 0.0, 0.5, 0.0])  # pushes features out of view
    br = project_problems(filt, problems, refs)
    r = filt.project_fov_only(st.features, st.depths, st.image_bounds, refs[1])
    assert np.abs(r.twist - br.twists[1]).max() <= TOL and r.intervened == br.intervened[1] and r.intervened
    assert np.array_equal(br.twists[4], refs[4]) and not br.intervened[4]
    for j in (0, 2, 3, 5):
        r = filt.project(states[j], refs[j])
        assert np.abs(r.twist - br.twists[j]).max() <= TOL and r.status == br.status[j]


def test_item_and_as_info_match_the_single_result():
    states, refs = _mixed_states(8, 6, 2)
    filt = SafetyFilter("prcbc_tight", 0.9, 2.0, DEFAULT_NOISE_STD, VMAX)
    br = filt.project_batch(states, refs)
    for j, st in enumerate(states):
        single = filt.project(st, refs[j]).as_info()
        for info in (br.as_info(j), br.item(j).as_info()):
            assert set(info) == set(single)
            for k, v in single.items():
                if k == "solve_time_s":
                    continue
                if k == "twist":
                    assert np.abs(v - info[k]).max() <= TOL
                elif isinstance(v, float) and np.isnan(v):
                    assert np.isnan(info[k])
                else:
                    assert v == info[k] or abs(v - info[k]) <= TOL, (j, k)
