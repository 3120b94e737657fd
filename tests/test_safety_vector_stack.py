"""The stacked-state shield path (safety.batch.StateStack) equals the ImageState path.

Reference: :func:`safety.batch.project_problems` on the list of problems the vector shield
built before the stacked path existed (one :class:`ImageState` of the present slots per
sub-env, :class:`FovOnly` or None without one; rebuilt here by hand from the same arrays,
and by ``PrCBCVectorWrapper.problems`` on env observations). The two paths share the
kernel and the batched formulas but not the packing (slot selection, grouping by present
count, the batched FoV-only rows, the vectorised checks), which is what these tests
check, bit for bit. The wrapper's stacked step is also compared with single wrappers
(tests/test_safety_vector.py's harness) at ``SMALL_BATCH`` sub-envs, where it starts.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401  (registers the scenes)
from safety import InputError, SafetyFilter
from safety.barriers import ImageState
from safety.batch import SMALL_BATCH, FovOnly, StateStack, project_problems
from safety.testing import DEFAULT_NOISE_STD, random_multi_state, random_state
from safety.vector import PrCBCVectorWrapper
from tests.test_safety_vector import _run_pair

VMAX = np.array([0.1, 0.1, 0.1, 0.5, 0.5, 0.5])
MODES = ("cbc", "prcbc", "prcbc_tight", "prcbc_robust")
FIELDS = ("twists", "feasible", "intervened", "slack", "max_violation", "iterations", "kkt_residual",
          "qp_iterations", "bad_data")


def _assert_identical(r1, r2, where=""):
    for f in FIELDS:
        assert np.array_equal(getattr(r1, f), getattr(r2, f), equal_nan=True), (where, f)
    assert r1.status == r2.status, where


def _random_stack(seed: int, N: int, M: int, drift: bool, m: int = 4):
    """Arrays of ``N`` rows with ``M`` slots, each row with a random number of present slots
    (0..M, in random slots; absent slots hold junk: depth <= 0 or radius 0, NaN centres),
    drawn from random_state / random_multi_state so that many rows need the shield."""
    rng = np.random.default_rng(seed)
    F = np.empty((N, m, 2))
    Z = np.empty((N, m))
    C = np.full((N, M, 2), np.nan)
    Zo = rng.choice([-1.0, 0.0, 2.0], (N, M))
    R = np.where(Zo > 0.0, 0.0, 0.1)  # an absent slot: no depth in front, or no radius
    Vd = rng.normal(0.0, 0.1, (N, M, 2)) if drift else None
    Rd = rng.normal(0.0, 0.02, (N, M)) if drift else None
    present = np.zeros((N, M), dtype=bool)
    bounds = None
    for i in range(N):
        k = int(rng.integers(0, M + 1)) if i > 1 else (0 if i == 0 else M)  # row 0: none, row 1: all
        st = random_state(rng, num_features=m) if k <= 1 else random_multi_state(rng, num_features=m,
                                                                                    num_obstacles=k)
        bounds = st.image_bounds
        F[i], Z[i] = st.features, st.depths
        slots = np.sort(rng.choice(M, k, replace=False))
        present[i, slots] = True
        C[i, slots] = st._obs_centers
        Zo[i, slots] = st._obs_depths
        R[i, slots] = [ob.radius for ob in st._obstacles]
    return F, Z, C, Zo, R, present, bounds, Vd, Rd


def _problem_list(F, Z, C, Zo, R, present, bounds, Vd, Rd, active, fov):
    """The pre-stack wrapper's problems, by hand: scalar ImageState form for M = 1."""
    out = []
    M = present.shape[1]
    for i in range(len(F)):
        p = present[i]
        if not active[i]:
            out.append(None)
        elif not p.any():
            out.append(FovOnly(F[i], Z[i], bounds) if fov else None)
        elif M == 1:
            out.append(ImageState(F[i], Z[i], C[i, 0], float(Zo[i, 0]), float(R[i, 0]), image_bounds=bounds,
                                  obstacle_image_velocity=None if Vd is None else Vd[i, 0],
                                  obstacle_radius_rate=None if Rd is None else float(Rd[i, 0])))
        else:
            out.append(ImageState(F[i], Z[i], C[i][p], Zo[i][p], R[i][p], image_bounds=bounds,
                                  obstacle_image_velocity=None if Vd is None else Vd[i][p],
                                  obstacle_radius_rate=None if Rd is None else Rd[i][p]))
    return out


@pytest.mark.parametrize("fov", [True, False])
@pytest.mark.parametrize("drift", [True, False])
@pytest.mark.parametrize("M", [1, 3])
@pytest.mark.parametrize("mode", MODES)
def test_stack_equals_the_image_state_path_on_random_arrays(mode, M, drift, fov):
    radius_model = "cone" if mode != "cbc" else "disc"
    filt = SafetyFilter(mode, 0.9, 3.0, DEFAULT_NOISE_STD, VMAX, fov=fov, radius_model=radius_model,
                        obstacle_drift=drift)
    N = 40
    F, Z, C, Zo, R, present, bounds, Vd, Rd = _random_stack(7 * M + drift, N, M, drift)
    rng = np.random.default_rng(M)
    active = rng.random(N) > 0.15
    active[:2] = True
    refs = rng.uniform(-1.2, 1.2, (N, 6)) * VMAX
    stack = StateStack(F, Z, C, Zo, R, present, bounds, 600.0, Vd, Rd, active)
    r_stack = project_problems(filt, stack, refs)
    r_list = project_problems(filt, _problem_list(F, Z, C, Zo, R, present, bounds, Vd, Rd, active, fov), refs)
    _assert_identical(r_stack, r_list, (mode, M, drift, fov))
    counts = present.sum(axis=1)
    assert (counts == 0).any() and (counts == M).any()  # FoV-only and full rows
    if M == 3:
        assert ((counts > 0) & (counts < M)).any()  # and mixed present/absent ones
    assert r_stack.intervened[active & (counts > 0)].sum() >= 3  # the shield acted on image rows
    assert np.array_equal(r_stack.twists[~active], refs[~active]) and not r_stack.intervened[~active].any()


@pytest.mark.parametrize("n", [1, SMALL_BATCH - 1, SMALL_BATCH])
def test_stack_below_and_at_small_batch(n):
    """The stack is solved batched at any N: still the list path's answers (which below
    SMALL_BATCH are the single path's, problem by problem)."""
    filt = SafetyFilter("prcbc", 0.9, 3.0, DEFAULT_NOISE_STD, VMAX, fov=True, obstacle_drift=True)
    F, Z, C, Zo, R, present, bounds, Vd, Rd = _random_stack(3, n, 2, True)
    refs = np.random.default_rng(1).uniform(-1.2, 1.2, (n, 6)) * VMAX
    active = np.ones(n, dtype=bool)
    r1 = project_problems(filt, StateStack(F, Z, C, Zo, R, present, bounds, None, Vd, Rd), refs)
    r2 = project_problems(filt, _problem_list(F, Z, C, Zo, R, present, bounds, Vd, Rd, active, True), refs)
    for f in ("twists", "slack", "max_violation", "kkt_residual"):
        assert np.allclose(getattr(r1, f), getattr(r2, f), rtol=0.0, atol=1e-12, equal_nan=True), f
    for f in ("feasible", "intervened", "iterations", "qp_iterations", "bad_data"):
        assert np.array_equal(getattr(r1, f), getattr(r2, f)), f
    assert r1.status == r2.status


def test_stack_checks_name_the_sub_env_and_value():
    F, Z, C, Zo, R, present, bounds, Vd, Rd = _random_stack(5, 10, 3, True)
    rows = np.flatnonzero(present.any(axis=1))
    empty = np.flatnonzero(~present.any(axis=1))
    i, j = int(rows[2]), int(empty[0])
    k = int(np.flatnonzero(present[i])[0])

    def stack(**kw):
        a = dict(features=F, depths=Z, obstacle_center=C, obstacle_depth=Zo, obstacle_radius=R, present=present,
                 image_bounds=bounds, obstacle_image_velocity=Vd, obstacle_radius_rate=Rd)
        a.update(kw)
        return StateStack(**a)

    def bad(name, value, *index):
        arr = {"features": F, "depths": Z, "obstacle_center": C, "obstacle_depth": Zo, "obstacle_radius": R,
               "obstacle_image_velocity": Vd, "obstacle_radius_rate": Rd}[name].copy()
        arr[index] = value
        return {name: arr}

    for kw, what in [(bad("features", np.nan, i, 1, 0), "features must be finite"),
                     (bad("depths", -0.5, i, 2), "depths must be finite and > 0"),
                     (bad("obstacle_center", np.inf, i, k, 1), "obstacle_center"),
                     (bad("obstacle_depth", np.nan, i, k), "obstacle_depth"),
                     (bad("obstacle_radius", np.inf, i, k), "obstacle_radius"),
                     (bad("obstacle_image_velocity", np.nan, i, k, 0), "obstacle_image_velocity"),
                     (bad("obstacle_radius_rate", np.inf, i, k), "obstacle_radius_rate")]:
        with pytest.raises(InputError, match=f"sub-env {i}: {what}"):
            stack(**kw)
    with pytest.raises(InputError, match=r"sub-env \d+: features must be finite, got array\(\[\[ +nan"):
        stack(**bad("features", np.nan, i, 0))  # (the message shows the row's values)
    # where ImageState is not built, nothing is checked: an absent slot, an inactive row
    absent = int(np.flatnonzero(~present[i])[0]) if not present[i].all() else None
    if absent is not None:
        stack(**bad("obstacle_center", np.nan, i, absent))
    inactive = np.ones(10, dtype=bool)
    inactive[i] = False
    stack(**bad("features", np.nan, i, 0, 0), active=inactive)
    # a FoV-only row with bad data is flagged bad_data, as FovOnly is on the list path
    filt = SafetyFilter("prcbc", 0.9, 3.0, DEFAULT_NOISE_STD, VMAX, fov=True, obstacle_drift=True)
    kw = bad("features", np.nan, j, 0, 0)
    refs = np.zeros((10, 6))
    res = project_problems(filt, stack(**kw), refs)
    ref = project_problems(filt, _problem_list(kw["features"], Z, C, Zo, R, present, bounds, Vd, Rd,
                                               np.ones(10, dtype=bool), True), refs)
    assert res.bad_data[j] and res.status[j] == "bad_data" and ref.bad_data[j]
    _assert_identical(res, ref)
    # whole-stack errors
    with pytest.raises(InputError, match=r"depths must have shape \(10, 4\)"):
        stack(depths=Z[:, :3])
    with pytest.raises(InputError, match="given together"):
        stack(obstacle_radius_rate=None)
    with pytest.raises(InputError, match="image_bounds"):
        stack(image_bounds=(1.0, -1.0, -1.0, 1.0))
    with pytest.raises(InputError, match="focal_px"):
        stack(focal_px=0.0)
    with pytest.raises(InputError, match="no obstacle drift"):
        project_problems(filt, stack(obstacle_image_velocity=None, obstacle_radius_rate=None), refs)
    with pytest.raises(InputError, match="no image_bounds"):
        project_problems(filt, stack(image_bounds=None), refs)


def test_stack_refuses_an_overflowing_radius_like_image_state():
    F, Z, C, Zo, R, present, bounds, _, _ = _random_stack(2, 9, 1, False)
    i = int(np.flatnonzero(present[:, 0])[0])
    Zo, R = Zo.copy(), R.copy()
    Zo[i, 0], R[i, 0] = 1e200, np.inf  # (R_n * Z_o overflowed in the wrapper)
    with pytest.raises(InputError, match=f"sub-env {i}: obstacle_radius"):
        StateStack(F, Z, C, Zo, R, present, bounds)
    with pytest.raises(InputError, match="obstacle_radius"):
        ImageState(F[i], Z[i], C[i, 0], 1e200, np.inf, image_bounds=bounds)


def _env_cases():
    for sid, n in (("OcclusionIBVS-v0", 12), ("OcclusionIBVS-Multi-v0", 10), ("OcclusionIBVS-Random-v0", 12)):
        for kw in ({"mode": "prcbc"}, {"mode": "prcbc_robust", "radius_model": "disc"},
                   {"mode": "cbc", "obstacle_drift": False}, {"mode": "prcbc_tight", "fov": False}):
            yield sid, n, kw


@pytest.mark.parametrize("sid,n,kw", list(_env_cases()))
def test_wrapper_stack_equals_its_problem_list_on_env_observations(sid, n, kw):
    """On the native vector env's observations (every mode; M = 1, 3 and the Random
    scene's absent slots; drift on and off), step after step with autoresets."""
    env = PrCBCVectorWrapper(gym.make_vec(sid, num_envs=n, vectorization_mode="vector_entry_point", max_steps=25),
                             **kw)
    env.reset(seed=11)
    rng = np.random.default_rng(4)
    acted = 0
    for t in range(40):
        a = rng.uniform(-1.0, 1.0, (n, 6))
        active = rng.random(n) > 0.1
        V = a * env.twist_scale
        problems = env.problems(env._last_obs)
        r1 = project_problems(env.filter, env.state_stack(env._last_obs, active), V)
        listed = [p if s else None for p, s in zip(problems, active, strict=True)]
        _assert_identical(r1, project_problems(env.filter, listed, V), (sid, kw, t))
        acted += int(r1.intervened.sum())
        shielded = ~env._pending_reset  # (next-step autoreset: the step shields the others)
        env.step(a)  # the step itself, through the stack
        listed = [p if s else None for p, s in zip(problems, shielded, strict=True)]
        _assert_identical(env.last_batch, project_problems(env.filter, listed, V), (sid, kw, t, "step"))
    assert acted > 0
    env.close()


def test_wrapper_step_at_small_batch_equals_single_wrappers():
    """The stacked step (N = SMALL_BATCH) against N single wrappers on the same seeds,
    with autoresets (the harness of tests/test_safety_vector.py)."""
    iv, _, ended = _run_pair("OcclusionIBVS-v0", SMALL_BATCH, 24, 10, {"mode": "prcbc"}, {"max_steps": 10})
    assert iv > 10 and ended >= SMALL_BATCH


def test_wrapper_step_at_small_batch_random_scene_equals_single_wrappers():
    iv, _, ended = _run_pair("OcclusionIBVS-Random-v0", SMALL_BATCH, 14, 21, {"mode": "prcbc_tight"},
                             {"max_steps": 7})
    assert iv > 0 and ended >= SMALL_BATCH


def test_batched_drifts_of_the_native_env_are_read_in_one_call_and_checked(monkeypatch):
    env = PrCBCVectorWrapper(gym.make_vec("OcclusionIBVS-v0", num_envs=SMALL_BATCH,
                                          vectorization_mode="vector_entry_point"))
    env.reset(seed=0)
    base = env.env.unwrapped
    v, r = env._drifts(1)
    per_env = base.call("obstacle_image_drifts")  # the per-sub-env form: the same numbers
    assert np.array_equal(v, np.stack([a for a, _ in per_env])) and np.array_equal(r, np.stack([b for _, b in per_env]))
    monkeypatch.setattr(base, "obstacle_image_drifts", lambda: (np.zeros((SMALL_BATCH, 2)), np.zeros(SMALL_BATCH)))
    with pytest.raises(InputError, match=r"obstacle_image_drifts\(\) must be"):
        env.step(np.zeros((SMALL_BATCH, 6)))
    env.close()
