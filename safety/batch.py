"""The batched shield: ``N`` projections in one compiled call (:meth:`SafetyFilter.project_batch`).

``project_batch(filt, states, v_refs)`` returns, for every problem ``j``, the answer of
``filt.project(states[j], v_refs[j])`` (to rounding, 1e-12; tested for every mode, with
field-of-view rows, drift, both radius models, several obstacles and infeasible problems)
as the rows of one :class:`BatchResult`. Two stages:

1. **Certificate data, batched.** The states are grouped by layout (``m`` features, ``M``
   obstacles); each group's certificate rows and nonlinear block are built for the whole
   group at once, in numpy, by the formulas of :mod:`safety.barriers` and
   :mod:`ibvs_geometry.sphere` with a leading batch axis (:func:`_group_data`: every mode,
   FoV rows, drift, both radius models with the cone model's cap and central differences).
   Every operation is the single path's, in its order (``x ** 2`` of a Python float is C
   ``pow``, which numpy's ``a ** 2`` is not: :func:`_cpow`), so the data agree to rounding
   (tested to 1e-13; on the benchmark's problems the twists come out bit-identical); the
   tests compare the answers to 1e-12.
2. **One kernel.** :func:`safety._batch_kernels.project_many` runs the single
   projection's compiled kernel on every problem in a ``numba.prange`` loop (parallel over
   problems, ``NUMBA_NUM_THREADS`` threads; the answers do not depend on the thread count).

A batch of fewer than :data:`SMALL_BATCH` problems skips both stages: each problem's data
come from the single path and are solved by the single kernel, one call each (the answers
are then the single path's by construction; batching only pays from a few problems on).

**Layouts.** A batch may mix layouts: states with different numbers of features or
obstacles (or the single- and array-forms of one obstacle, whose certificates are
identical) are grouped, built per group and solved in one kernel call on ragged data
(row offsets per problem); the results come back in the input order. Nothing is padded.

**Stacked states.** :func:`project_problems` also takes a :class:`StateStack`: ``N``
states as arrays with a leading axis (a vector env's observation, with a mask of the
obstacle slots present and of the rows to shield), checked once with vectorised checks
that name the row. Its rows are grouped by their number of present slots and go to
:func:`_group_data` as arrays; the rows with no obstacle present get their field-of-view
rows built together. No :class:`ImageState` is made; the answers equal those of the list
of :class:`ImageState` / :class:`FovOnly` / None that the rows stand for (bit for bit in
the tests). This is the vector shield's path (:mod:`safety.vector`).

**Bad problems.** What raises for the whole batch: ``v_refs`` not of shape ``(N, 6)``,
an entry of ``states`` that is not an :class:`ImageState`, a state without drift when the
filter uses drift, or without image bounds when it uses FoV rows (a configuration error,
the message names the index). What does not: a problem whose reference twist has a
non-finite entry, or whose certificate data are not finite (e.g. ``obstacle_depth=1e-200``:
the single :meth:`~SafetyFilter.project` raises :class:`InputError` for it). That problem
gets ``bad_data[j] = True``, ``status[j] = "bad_data"``, ``feasible[j] = False`` and the
documented fallback twist (zero, clipped to the box); every other problem is solved as if
it were alone. A caller driving a robot must check ``bad_data``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from time import perf_counter
from typing import NamedTuple

import numpy as np

from ibvs_geometry import interaction_matrix_gradients, point_interaction_matrix
from safety import _kernels
from safety._batch_kernels import project_many
from safety._metric_kernels import metric_map, metric_problems
from ibvs_geometry import CONE_RADIUS_CAP
from ibvs_geometry.sphere import CONE_RHO_EPS
from safety.barriers import _CONE_FD_STEP, ROBUST_NORM_EPS, ImageState, _as_float_array, _as_positive_float
from safety.constraints import NO_BLOCK
from safety.exceptions import InputError
from safety.solver import STATUS_NAMES, _interrupt_cause

#: ``BatchResult.status`` of a problem with non-finite data (see the module docstring).
BAD_DATA_STATUS = "bad_data"

_STATUS_BY_CODE = dict(STATUS_NAMES)
_STATUS_BY_CODE[_kernels.BAD_DATA] = BAD_DATA_STATUS

#: Batches smaller than this are solved problem by problem with the single path's data and
#: kernel (bit-identical to ``project``): below it, the batched numpy code's fixed cost and
#: the parallel launch (measured ~180 us per call on the loaded 2-core machine, about twice
#: a whole single ``project``) outweigh what batching saves.
SMALL_BATCH = 8

_NO_G = np.zeros((0, 6))
_NO_g = np.zeros(0)
_NO_A = np.zeros((0, 6, 6))
_NO_q = np.zeros((0, 6))
_NO_c = np.zeros(0)
_NO_P = np.zeros((0, 1, 1, 6))
_NO_p = np.zeros((0, 1, 1))
_NO_alpha = np.zeros((0, 1))


@dataclass(frozen=True)
class BatchResult:
    """What :meth:`SafetyFilter.project_batch` returns: one row per problem.

    Attributes (``N`` problems; row ``j`` holds the :class:`~safety.filter.FilterResult`
    field of the same name for problem ``j``):
        twists: ``(N, 6)`` certified twists, finite and inside the box.
        feasible, intervened: ``(N,)`` bool.
        slack, max_violation, kkt_residual: ``(N,)`` float (``kkt_residual`` may be inf,
            as in ``FilterResult``).
        iterations, qp_iterations: ``(N,)`` int.
        status: ``(N,)`` tuple of the status names of :data:`safety.filter.STATUSES`, or
            ``"bad_data"`` for a problem with non-finite data.
        bad_data: ``(N,)`` bool, True for a problem with a non-finite reference twist or
            certificate data (see the module docstring); its twist is the fallback.
        mode: the filter mode.
        solve_time_s: wall time of the whole batch (data and solve).
    """

    twists: np.ndarray
    feasible: np.ndarray
    intervened: np.ndarray
    slack: np.ndarray
    max_violation: np.ndarray
    iterations: np.ndarray
    kkt_residual: np.ndarray
    status: tuple
    qp_iterations: np.ndarray
    bad_data: np.ndarray
    mode: str
    solve_time_s: float

    def __len__(self) -> int:
        return self.twists.shape[0]

    def item(self, j: int):
        """Problem ``j`` as a :class:`~safety.filter.FilterResult` (``solve_time_s``: the
        batch's time divided by ``N``). Raises :class:`InputError` for a ``bad_data``
        problem, as :meth:`SafetyFilter.project` would."""
        from safety.filter import FilterResult

        if self.bad_data[j]:
            raise InputError(f"problem {j} of the batch has non-finite data (status 'bad_data')")
        return FilterResult(
            self.twists[j].copy(), bool(self.feasible[j]), bool(self.intervened[j]), float(self.slack[j]),
            float(self.max_violation[j]), self.solve_time_s / max(len(self), 1), int(self.iterations[j]), self.mode,
            float(self.kkt_residual[j]), self.status[j], int(self.qp_iterations[j]),
        )

    def as_info(self, j: int) -> dict:
        """Problem ``j``'s ``info["safety"]`` dict (the keys of ``FilterResult.as_info``);
        a ``bad_data`` problem reports its fallback twist with ``feasible=False``."""
        kkt = float(self.kkt_residual[j])
        return {
            "twist": self.twists[j].copy(),
            "feasible": bool(self.feasible[j]),
            "intervened": bool(self.intervened[j]),
            "slack": float(self.slack[j]),
            "max_violation": float(self.max_violation[j]),
            "solve_time_s": self.solve_time_s / max(len(self), 1),
            "iterations": int(self.iterations[j]),
            "mode": self.mode,
            "kkt_residual": kkt if math.isfinite(kkt) else math.nan,
            "status": self.status[j],
            "qp_iterations": int(self.qp_iterations[j]),
        }


class FovOnly:
    """A problem with no obstacle in front: the field-of-view rows and the box alone
    (:meth:`SafetyFilter.project_fov_only`'s problem, for :func:`project_problems`)."""

    __slots__ = ("features", "depths", "image_bounds")

    def __init__(self, features, depths, image_bounds):
        self.features = features
        self.depths = depths
        self.image_bounds = image_bounds


class StateStack:
    """``N`` image states as arrays with a leading axis ``N``, for :func:`project_problems`:
    a vector env's observation turned into problems without one :class:`ImageState` (and
    its per-object checks) per sub-env.

    Row ``i`` (sub-env ``i``) is the problem the vector shield builds for it, as in
    :meth:`safety.vector.PrCBCVectorWrapper.problems`:

    * ``active[i]`` False: nothing to certify (``None``: the reference passes through);
    * no slot ``present[i]``: the field-of-view rows alone (:class:`FovOnly`) when the
      filter has them, else nothing (``None``);
    * otherwise the :class:`ImageState` of the present slots, in slot order.

    :func:`project_problems` groups the rows by their number of present slots and hands
    each group's arrays to the batched builder directly; its answers equal those of the
    list of problems above (tested to 1e-12; bit for bit on the tests' data).

    Args:
        features: ``(N, m, 2)`` normalized feature coordinates.
        depths: ``(N, m)`` feature depths.
        obstacle_center: ``(N, M, 2)`` normalized obstacle centres.
        obstacle_depth: ``(N, M)`` obstacle depths ``Z_o``.
        obstacle_radius: ``(N, M)`` *metric* radii ``R`` (as :class:`ImageState`'s).
        present: ``(N, M)`` bool, the slots that enter the certificates.
        image_bounds: ``(x_min, x_max, y_min, y_max)``, shared by the rows, or None.
        focal_px: shared focal length in pixels, or None (checked as ImageState does).
        obstacle_image_velocity: ``(N, M, 2)`` or None; ``obstacle_radius_rate``: ``(N, M)``
            or None (given together, as in ImageState).
        active: ``(N,)`` bool, or None for all rows.

    The arrays are kept as given (float64 ones are not copied): the stack is meant to be
    solved right away, not kept and changed after its checks.

    Raises:
        InputError: on arrays whose shapes disagree, and where :class:`ImageState` would
            raise for a row that becomes an image state (a non-finite feature, centre or
            drift of a present slot, a depth or metric radius that is not finite and > 0,
            bad bounds or focal length); the message names the sub-env and the value. A
            field-of-view-only row with bad data is flagged ``bad_data`` by the solve
            instead, as a :class:`FovOnly` entry is.
    """

    __slots__ = ("features", "depths", "obstacle_center", "obstacle_depth", "obstacle_radius", "present",
                 "image_bounds", "focal_px", "obstacle_image_velocity", "obstacle_radius_rate", "active")

    def __init__(self, features, depths, obstacle_center, obstacle_depth, obstacle_radius, present,
                 image_bounds=None, focal_px=None, obstacle_image_velocity=None, obstacle_radius_rate=None,
                 active=None):
        F = _stack_field("features", features, 3)
        N, m = F.shape[:2]
        if F.shape[2] != 2 or m < 1:
            raise InputError(f"features must have shape (N, m, 2) with m >= 1, got {F.shape}")
        Z = _stack_field("depths", depths, 2, (N, m))
        C = _stack_field("obstacle_center", obstacle_center, 3)
        M = C.shape[1]
        if C.shape[0] != N or C.shape[2] != 2 or M < 1:
            raise InputError(f"obstacle_center must have shape (N, M, 2) = ({N}, M, 2) with M >= 1, got {C.shape}")
        Zo = _stack_field("obstacle_depth", obstacle_depth, 2, (N, M))
        R = _stack_field("obstacle_radius", obstacle_radius, 2, (N, M))
        P = np.asarray(present, dtype=bool)
        if P.shape != (N, M):
            raise InputError(f"present must have shape ({N}, {M}), got {P.shape}")
        act = np.ones(N, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        if act.shape != (N,):
            raise InputError(f"active must have shape ({N},), got {act.shape}")
        has_v, has_r = obstacle_image_velocity is not None, obstacle_radius_rate is not None
        if has_v != has_r:
            raise InputError("obstacle_image_velocity and obstacle_radius_rate must be given together, got "
                             f"{obstacle_image_velocity!r} and {obstacle_radius_rate!r}")
        Vd = _stack_field("obstacle_image_velocity", obstacle_image_velocity, 3, (N, M, 2)) if has_v else None
        Rd = _stack_field("obstacle_radius_rate", obstacle_radius_rate, 2, (N, M)) if has_v else None
        if image_bounds is not None:
            b = _as_float_array("image_bounds", image_bounds, (4,))
            if not (b[0] < b[1] and b[2] < b[3]):
                raise InputError(f"image_bounds must be (x_min, x_max, y_min, y_max) with min < max, got {tuple(b)}")
            image_bounds = tuple(float(v) for v in b)
        if focal_px is not None:
            focal_px = _as_positive_float("focal_px", focal_px)
        rows = act & P.any(axis=1)  # the rows that become image states: ImageState's checks
        slot = rows[:, None] & P
        _raise_first("features must be finite", F, rows & ~np.isfinite(F).all(axis=(1, 2)))
        _raise_first("depths must be finite and > 0", Z, rows & ~(np.isfinite(Z) & (Z > 0.0)).all(axis=1))
        _raise_first("obstacle_center of a present slot must be finite", C,
                     (slot & ~np.isfinite(C).all(axis=2)).any(axis=1))
        _raise_first("obstacle_depth of a present slot must be finite and > 0", Zo,
                     (slot & ~(np.isfinite(Zo) & (Zo > 0.0))).any(axis=1))
        _raise_first("obstacle_radius (metric) of a present slot must be finite and > 0", R,
                     (slot & ~(np.isfinite(R) & (R > 0.0))).any(axis=1))
        if has_v:
            _raise_first("obstacle_image_velocity of a present slot must be finite", Vd,
                         (slot & ~np.isfinite(Vd).all(axis=2)).any(axis=1))
            _raise_first("obstacle_radius_rate of a present slot must be finite", Rd,
                         (slot & ~np.isfinite(Rd)).any(axis=1))
        self.features, self.depths, self.obstacle_center = F, Z, C
        self.obstacle_depth, self.obstacle_radius, self.present, self.active = Zo, R, P, act
        self.image_bounds, self.focal_px = image_bounds, focal_px
        self.obstacle_image_velocity, self.obstacle_radius_rate = Vd, Rd

    def __len__(self) -> int:
        return self.features.shape[0]

    @property
    def has_drift(self) -> bool:
        return self.obstacle_image_velocity is not None


def _stack_field(name: str, value, ndim: int, shape: tuple | None = None) -> np.ndarray:
    """``value`` as a float64 array of ``ndim`` dimensions (and ``shape`` when given); the
    values are checked per row by :class:`StateStack`, not here."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name} must be an array of numbers, got {value!r}") from e
    if arr.ndim != ndim or (shape is not None and arr.shape != shape):
        want = shape if shape is not None else f"{ndim} dimensions"
        raise InputError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


def _raise_first(what: str, values: np.ndarray, bad: np.ndarray) -> None:
    """InputError naming the first sub-env flagged in ``bad`` and its row of ``values``."""
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"sub-env {i}: {what}, got {values[i]!r}")


# ---------------------------------------------------------------------------------------
# certificate data of one layout group, batched (disc radius model)
# ---------------------------------------------------------------------------------------
class _GroupArrays(NamedTuple):
    """One layout group's states as arrays (what :func:`_group_data` reads): features
    ``F (n, m, 2)``, depths ``Z (n, m)``, centres ``C (n, M, 2)``, obstacle depths ``Zo``
    and metric radii ``R (n, M)``, bounds ``B (n, 4)`` (or None), drift ``Vd (n, M, 2)`` /
    ``Rd (n, M)`` (or None)."""

    F: np.ndarray
    Z: np.ndarray
    C: np.ndarray
    Zo: np.ndarray
    R: np.ndarray
    B: np.ndarray | None
    Vd: np.ndarray | None
    Rd: np.ndarray | None


def _stack_group(states, drift: bool, fov: bool) -> _GroupArrays:
    """The group's :class:`ImageState` objects as :class:`_GroupArrays`."""
    F = np.stack([s.features for s in states])
    Z = np.stack([s.depths for s in states])
    C = np.stack([s._obs_centers for s in states])
    Zo = np.stack([s._obs_depths for s in states])
    R = np.array([[ob.radius for ob in s._obstacles] for s in states])
    B = np.array([s.image_bounds for s in states]) if fov else None
    if drift:
        Vd = np.stack([np.reshape(s.obstacle_image_velocity, (-1, 2)) for s in states])
        Rd = np.array([np.reshape(s.obstacle_radius_rate, -1) for s in states], dtype=float)
    else:
        Vd = Rd = None
    return _GroupArrays(F, Z, C, Zo, R, B, Vd, Rd)


def _fov_batch(F, L, B, gamma, shift):
    """:func:`safety.barriers._fov_arrays` with a leading batch axis: ``(n, 4m, 6)``, ``(n, 4m)``."""
    n, m = F.shape[:2]
    G = np.empty((n, m, 4, 6))
    G[:, :, 0] = -L[:, :, 0]
    G[:, :, 1] = L[:, :, 0]
    G[:, :, 2] = -L[:, :, 1]
    G[:, :, 3] = L[:, :, 1]
    h = np.empty((n, m, 4))
    h[:, :, 0] = B[:, 1, None] - F[:, :, 0]
    h[:, :, 1] = F[:, :, 0] - B[:, 0, None]
    h[:, :, 2] = B[:, 3, None] - F[:, :, 1]
    h[:, :, 3] = F[:, :, 1] - B[:, 2, None]
    h -= shift
    return G.reshape(n, 4 * m, 6), (-gamma * h).reshape(n, 4 * m)


# ---------------------------------------------------------------------------------------
# the cone radius model, batched (ibvs_geometry.sphere with arrays)
# ---------------------------------------------------------------------------------------
def _cpow(a, e: float):
    """``a ** e`` as the single path computes it on Python floats and numpy scalars (C
    ``pow``), elementwise. numpy's array ``a ** 2`` is ``a * a``, which differs from ``pow(a,
    2)`` in the last bit for about 1 value in 1000; its array ``a ** 3`` is the ``power`` loop,
    which on CPUs with AVX-512 (numpy's ``X86_V4``) is a SIMD ``pow`` that differs from C
    ``pow`` in the last bit. Through the cone model's central differences (step 1e-6) either
    moves the batched data 1e-12 from the single path's, and an infeasible problem's
    least-violation answer by up to 1e-4 (measured on a 2-core Xeon with AVX-512; CPUs without
    it gave equal bits for the cube)."""
    return np.asarray(_POW(a, float(e)), dtype=float)


_POW = np.frompyfunc(math.pow, 2, 1)


def _cone_radius(x, y, Z, R):
    """:func:`ibvs_geometry.sphere_image_radius` (``"cone"``) elementwise: ``inf`` where the
    camera is inside the sphere or the cone reaches the horizon."""
    rho2 = x * x + y * y
    t = np.sqrt(rho2 + CONE_RHO_EPS**2)
    d2 = Z * Z * (1.0 + rho2)
    gap = d2 - R * R
    ok = gap > 0.0
    tau = np.where(ok, R / np.sqrt(np.where(ok, gap, 1.0)), np.inf)
    denom = np.where(ok, 1.0 - t * tau, 0.0)
    good = np.isfinite(tau) & (denom > 0.0)
    return np.where(good, tau * (1.0 + t * t) / np.where(good, denom, 1.0), np.inf)


def _cone_row(x, y, Z, R):
    """:func:`ibvs_geometry.cone_radius_interaction_row` elementwise: ``S + (6,)``, zeros
    where the radius is infinite."""
    rho2 = x * x + y * y
    t = np.sqrt(rho2 + CONE_RHO_EPS**2)
    d2 = Z * Z * (1.0 + rho2)
    gap = d2 - R * R
    ok = gap > 0.0
    tau = np.where(ok, R / np.sqrt(np.where(ok, gap, 1.0)), 1.0)
    denom = 1.0 - t * tau
    good = ok & (denom > 0.0)
    denom = np.where(good, denom, 1.0)
    L_o = point_interaction_matrix(x, y, Z)
    den2 = _cpow(denom, 2.0)
    dR_dt = tau * (2.0 * t * denom + tau * (1.0 + t * t)) / den2
    dR_dtau = (1.0 + t * t) / den2
    dtau_dd2 = -_cpow(tau, 3.0) / (2.0 * R * R)
    t_row = (x[..., None] * L_o[..., 0, :] + y[..., None] * L_o[..., 1, :]) / t[..., None]
    z2 = -2.0 * Z
    d2_row = np.zeros(x.shape + (6,))
    d2_row[..., 0] = z2 * x
    d2_row[..., 1] = z2 * y
    d2_row[..., 2] = z2 * 1.0
    row = dR_dt[..., None] * t_row + (dR_dtau * dtau_dd2)[..., None] * d2_row
    return np.where(good[..., None], row, 0.0)


def _cone_terms_batch(x_o, y_o, Zo, R, Vd, Rd, drift: bool, gradients: bool):
    """The cone model's per-obstacle quantities, as :func:`safety.barriers.barrier_terms`
    (and ``_drift_terms``, ``_radius_gradients``) compute them, for ``(n, M)`` obstacles:
    ``(R_n, L_r (n, M, 6), l0 (n, M), capped (n, M), gradR (n, M, 2), JLr (n, M, 2, 6))``.
    A capped obstacle has ``R_n = CONE_RADIUS_CAP`` and zero rows, rate and derivatives."""
    h = _CONE_FD_STEP
    # every cone radius this needs (the radius, then the central differences of the drift
    # and of the gradients), in one elementwise call on stacked points: (K, n, M)
    xs, ys, zs = [x_o], [y_o], [Zo]
    if drift:
        hz = _CONE_FD_STEP * Zo
        xs += [x_o + h, x_o - h, x_o, x_o, x_o, x_o]
        ys += [y_o, y_o, y_o + h, y_o - h, y_o, y_o]
        zs += [Zo, Zo, Zo, Zo, Zo + hz, Zo - hz]
    g0 = len(xs)
    if gradients:
        for ddx, ddy in ((h, 0.0), (0.0, h)):
            xs += [x_o + ddx, x_o - ddx]
            ys += [y_o + ddy, y_o - ddy]
            zs += [Zo, Zo]
    X, Y, ZZ = np.stack(xs), np.stack(ys), np.stack(zs)
    rc = _cone_radius(X, Y, ZZ, R)
    beyond = ~(rc <= CONE_RADIUS_CAP)  # (_cone_rc of safety.barriers raises there)
    R_c = rc[0]
    capped = ~(np.isfinite(R_c) & (R_c <= CONE_RADIUS_CAP))
    l0 = np.zeros(x_o.shape)
    if drift:
        rxp, rxm, ryp, rym, rzp, rzm = rc[1:7]
        z_dot = -_cpow(Zo, 2.0) * Rd / R
        dx = (rxp - rxm) / (2 * h)
        dy = (ryp - rym) / (2 * h)
        dz = (rzp - rzm) / (2 * hz)
        l0 = dx * Vd[..., 0] + dy * Vd[..., 1] + dz * z_dot
        capped = capped | beyond[1:7].any(axis=0)
    gradR = JLr = None
    if gradients:
        rows = _cone_row(np.concatenate((X[:1], X[g0:])), np.concatenate((Y[:1], Y[g0:])),
                         np.concatenate((ZZ[:1], ZZ[g0:])), R)  # (5, n, M, 6)
        L_c = rows[0]
        gradR = np.empty(x_o.shape + (2,))
        JLr = np.empty(x_o.shape + (2, 6))
        for k in range(2):
            gradR[..., k] = (rc[g0 + 2 * k] - rc[g0 + 2 * k + 1]) / (2 * h)
            JLr[..., k, :] = (rows[1 + 2 * k] - rows[2 + 2 * k]) / (2 * h)
        capped_g = capped | beyond[g0:].any(axis=0)
    else:
        L_c = _cone_row(x_o, y_o, Zo, R)
        capped_g = capped
    R_n = np.where(capped_g, CONE_RADIUS_CAP, R_c)
    L_r = np.where(capped_g[..., None], 0.0, L_c)
    l0 = np.where(capped_g, 0.0, l0)
    if gradients:
        gradR = np.where(capped_g[..., None], 0.0, gradR)
        JLr = np.where(capped_g[..., None, None], 0.0, JLr)
    return R_n, L_r, l0, capped_g, gradR, JLr


def _group_data(filt, states):
    """Certificate data of a group of one layout, in batched numpy: ``states`` is a
    sequence of :class:`ImageState` or their :class:`_GroupArrays` (the stacked path).

    The formulas are those of :mod:`safety.barriers` (``barrier_terms``,
    ``_cbc_from_terms``, ``_prcbc_from_terms``, ``_tight_from_terms``,
    ``robust_coefficients``, ``_fov_arrays``; docs/DESIGN.md §3) and, for the cone model,
    of :mod:`ibvs_geometry.sphere` and the central differences of ``_drift_terms`` and
    ``_radius_gradients`` (:func:`_cone_terms_batch`), with a leading batch axis
    and the obstacle axis kept apart from the feature axis (pair ``(k, i)`` flattens to row
    ``k m + i``, obstacle-major, as the single path stacks them). Returns
    ``(G (n, kl, 6) | None, g (n, kl) | None, kind, block arrays with leading (n, P))``.
    """
    gamma = filt.gamma
    drift = filt.obstacle_drift
    group = states if isinstance(states, _GroupArrays) else _stack_group(states, drift, filt.fov)
    F, Z, C, Zo, R, B, Vd, Rd = group
    n, m = F.shape[:2]
    M = C.shape[1]
    P_ = M * m
    pts = np.concatenate((F, C), axis=1)
    zs = np.concatenate((Z, Zo), axis=1)
    L_all = point_interaction_matrix(pts[..., 0], pts[..., 1], zs)  # (n, m + M, 2, 6)
    L, L_o = L_all[:, :m], L_all[:, m:]
    x_o, y_o = C[..., 0], C[..., 1]
    mode = filt.mode
    cone = filt.radius_model == "cone"
    if cone:  # (capped obstacles: R_n = CONE_RADIUS_CAP, zero rows, rates and derivatives)
        R_n, L_r, l0_cone, _, gradR, JLr = _cone_terms_batch(x_o, y_o, Zo, R, Vd, Rd, drift, mode == "prcbc_robust")
    else:  # disc radius and its rate row (ibvs_geometry.radius_interaction_row), per obstacle
        R_n = R / Zo  # (n, M)
        L_r = np.zeros((n, M, 6))
        L_r[..., 2] = R / _cpow(Zo, 2.0)
        L_r[..., 3] = R * y_o / Zo
        L_r[..., 4] = -R * x_o / Zo
    Ds = F[:, None] - C[:, :, None]  # (n, M, m, 2)
    DL = L[:, None] - L_o[:, :, None]  # (n, M, m, 2, 6)
    h = (Ds * Ds).sum(-1) - (R_n * R_n)[..., None]  # (n, M, m)
    if drift:
        a0 = -Vd  # (n, M, 2)
        l0 = l0_cone if cone else Rd  # (n, M)
        Dsa0 = (Ds @ a0[..., None])[..., 0]  # (n, M, m)
    else:
        l0 = np.zeros((n, M))

    def cbc():
        G = 2.0 * (Ds[..., None, :] @ DL)[..., 0, :] - (2.0 * R_n)[..., None, None] * L_r[:, :, None, :]
        if drift:
            g = -gamma * h - 2.0 * Dsa0 + (2.0 * R_n * l0)[..., None]
        else:
            g = -gamma * h
        return G.reshape(n, P_, 6), g.reshape(n, P_)

    G = g = None
    kind = _kernels.NONE
    A = q = c = Pm = pm = alpha = None
    if mode == "cbc":
        G, g = cbc()
    elif mode == "prcbc":
        e = filt.halfwidth
        A = (DL.swapaxes(-1, -2) @ DL) * (1.0 / gamma**2)
        b = -(2.0 / gamma) * ((Ds[..., None, :] @ DL)[..., 0, :] - (2.0 * R_n)[..., None, None] * L_r[:, :, None, :])
        if drift:
            b += (2.0 / gamma**2) * (a0[:, :, None, None, :] @ DL)[..., 0, :]
        cc = (2.0 * _cpow(R_n, 2.0))[..., None] + 4.0 * e * e - (Ds * Ds).sum(-1)
        if drift:
            cc += ((a0 * a0).sum(-1) / gamma**2 + (4.0 / gamma) * R_n * l0)[..., None] - (2.0 / gamma) * Dsa0
        kind = _kernels.QUADRATIC
        A = A.reshape(n, P_, 6, 6)
        q = -b.reshape(n, P_, 6)
        c = -cc.reshape(n, P_)
    elif mode == "prcbc_tight":
        qq, gg = cbc()
        kind = _kernels.HUBER
        q, c = qq, -gg
        Pm = DL.reshape(n, P_, 1, 2, 6)
        pp = gamma * Ds
        if drift:
            pp = pp + a0[:, :, None, :]
        pm = pp.reshape(n, P_, 1, 2)
    elif mode == "prcbc_robust":
        kind = _kernels.NORM_SUM
        q, c, Pm, pm, alpha = _robust_batch(filt, cbc(), pts, zs, Ds, DL, R_n, R, Zo, l0, a0 if drift else None,
                                            gradR if cone else None, JLr if cone else None, L_r)
    if filt.fov:
        Gf, gf = _fov_batch(F, L, B, gamma, filt.fov_shift)
        if G is None:
            G, g = Gf, gf
        else:
            G, g = np.concatenate((G, Gf), axis=1), np.concatenate((g, gf), axis=1)
    return G, g, kind, (A, q, c, Pm, pm, alpha)


def _robust_batch(filt, cbc_rows, pts, zs, Ds, DL, R_n, R, Zo, l0, a0, gradR, JLr, L_r):
    """``(q, c0, P, p, alpha)`` of the robust block for a group (``robust_coefficients``
    with a leading batch axis; ``a0`` None without drift, ``gradR``/``JLr`` None for the
    disc model)."""
    gamma = filt.gamma
    n, M, m = Ds.shape[:3]
    P_ = M * m
    drift = a0 is not None
    cone = gradR is not None
    R_n3 = R_n[..., None]
    qq, gg = cbc_rows
    r1 = filt.robust_radius
    dLdx, dLdy = interaction_matrix_gradients(pts[..., 0], pts[..., 1], zs)  # (n, m + M, 2, 6)
    Mm = np.zeros((n, M, m, 5, 4, 6))
    nn = np.zeros((n, M, m, 5, 4))
    Mm[..., 2, :2, :] = dLdx[:, None, :m]
    Mm[..., 2, 2:, :] = dLdy[:, None, :m]
    Jo_x, Jo_y = dLdx[:, m:], dLdy[:, m:]  # (n, M, 2, 6)
    Mm[..., 3, :2, :] = Jo_x[:, :, None]
    Mm[..., 3, 2:, :] = Jo_y[:, :, None]
    Mm[..., 4, 0, 3] = 1.0
    Mm[..., 4, 1, 4] = 1.0
    dsx, dsy = Ds[..., 0, None], Ds[..., 1, None]  # (n, M, m, 1)
    K_i = np.empty((n, M, m, 2, 6))
    K_i[..., 0, :] = dsx * dLdx[:, None, :m, 0] + dsy * dLdx[:, None, :m, 1]
    K_i[..., 1, :] = dsx * dLdy[:, None, :m, 0] + dsy * dLdy[:, None, :m, 1]
    K_o = np.empty((n, M, m, 2, 6))
    K_o[..., 0, :] = Ds @ Jo_x
    K_o[..., 1, :] = Ds @ Jo_y
    DL2 = 2.0 * DL
    Mm[..., 0, :2, :] = DL2 + 2.0 * K_i
    gDs2 = 2.0 * gamma * Ds
    if drift:
        nn[..., 0, :2] = 2.0 * a0[:, :, None, :] + gDs2
        no = -2.0 * a0[:, :, None, :] - gDs2
    else:
        nn[..., 0, :2] = 2.0 * np.zeros(2) + gDs2
        no = -2.0 * np.zeros(2) - gDs2
    Mo = -DL2 - 2.0 * K_o
    if cone:  # -2 R_n J_r - 2 grad R_n L_r^T, and -2 (l0 + gamma R_n) grad R_n in the offset
        Mo = (Mo - (2.0 * R_n)[..., None, None, None] * JLr[:, :, None]
              - (2.0 * (gradR[..., :, None] * L_r[..., None, :]))[:, :, None])
        no = no - (2.0 * (l0 + gamma * R_n))[..., None, None] * gradR[:, :, None, :]
    else:  # disc: grad R_n = 0 and J_r = [[0, 0, 0, 0, -R/Z_o, 0], [0, 0, 0, R/Z_o, 0, 0]]
        Mo[..., 0, 4] -= (2.0 * R_n3) * (-R / Zo)[..., None]
        Mo[..., 1, 3] -= (2.0 * R_n3) * (R / Zo)[..., None]
    Mm[..., 1, :2, :] = Mo
    nn[..., 1, :2] = no
    ds_norm = np.sqrt((Ds * Ds).sum(-1))
    aa = np.empty((n, M, m, 5))
    r12 = r1 * r1
    aa[..., 0] = r1
    aa[..., 1] = r1
    aa[..., 2] = 4.0 * r12
    aa[..., 3] = 4.0 * r12
    aa[..., 4] = np.sqrt(6.0) * (2.0 * r12 * ds_norm + 4.0 * r1**3)
    return qq, -gg, Mm.reshape(n, P_, 5, 4, 6), nn.reshape(n, P_, 5, 4), aa.reshape(n, P_, 5)


def _single_data(filt, problem):
    """``(G, g, kernel record)`` of one problem by the single path (small batches, FoV-only
    problems); raises :class:`InputError` where the single path does."""
    if type(problem) is FovOnly:
        from safety.barriers import fov_rows_of_features

        G, g = fov_rows_of_features(problem.features, problem.depths, problem.image_bounds, filt.gamma,
                                    filt.fov_shift)
        return G, g, None
    with np.errstate(all="ignore"):
        G, g, block = filt.constraints(problem)
    return G, g, None if block is None else block.kernel


# ---------------------------------------------------------------------------------------
# the batch
# ---------------------------------------------------------------------------------------
class _Ragged:
    """Ragged concatenation of the problems' data, in kernel order."""

    def __init__(self):
        self.G, self.g, self.kind, self.blk = [], [], [], [[] for _ in range(6)]
        self.rows, self.cons = [], []
        self.items = []  # (G, g, kernel record) of the problems added one by one

    def add_group(self, G, g, kind, blk, n):
        if G is not None and G.shape[1]:
            self.G.append(G.reshape(-1, 6))
            self.g.append(g.reshape(-1))
            self.rows.append(np.full(n, G.shape[1], dtype=np.int64))
        else:
            self.rows.append(np.zeros(n, dtype=np.int64))
        self.kind.append(np.full(n, kind, dtype=np.int64))
        cnt = 0 if kind == _kernels.NONE else blk[2].shape[1]
        self.cons.append(np.full(n, cnt, dtype=np.int64))
        if kind != _kernels.NONE:
            for i, a in enumerate(blk):
                if a is not None:
                    self.blk[i].append(a.reshape((-1,) + a.shape[2:]))

    def add_one(self, G, g, rec):
        self.items.append((_NO_G if G is None or not G.shape[0] else np.ascontiguousarray(G, dtype=np.float64),
                           _NO_g if G is None or not G.shape[0] else np.ascontiguousarray(g, dtype=np.float64),
                           NO_BLOCK if rec is None else rec))
        if G is not None and G.shape[0]:
            self.G.append(np.asarray(G, dtype=float))
            self.g.append(np.asarray(g, dtype=float))
            self.rows.append(np.array([G.shape[0]], dtype=np.int64))
        else:
            self.rows.append(np.zeros(1, dtype=np.int64))
        if rec is None:
            self.kind.append(np.array([_kernels.NONE], dtype=np.int64))
            self.cons.append(np.zeros(1, dtype=np.int64))
            return
        self.kind.append(np.array([rec.kind], dtype=np.int64))
        self.cons.append(np.array([rec.c.shape[0]], dtype=np.int64))
        used = {_kernels.QUADRATIC: (0, 1, 2), _kernels.HUBER: (1, 2, 3, 4), _kernels.NORM_SUM: (1, 2, 3, 4, 5)}
        fields = (rec.A, rec.q, rec.c, rec.P, rec.p, rec.alpha)
        for i in used[rec.kind]:
            self.blk[i].append(fields[i])

    def arrays(self):
        def cat(parts, empty):
            if not parts:
                return empty
            return np.ascontiguousarray(parts[0] if len(parts) == 1 else np.concatenate(parts), dtype=np.float64)

        G = cat(self.G, np.zeros((0, 6)))
        g = cat(self.g, np.zeros(0))
        rows = np.concatenate(self.rows)
        cons = np.concatenate(self.cons)
        row_off = np.zeros(rows.size + 1, dtype=np.int64)
        np.cumsum(rows, out=row_off[1:])
        blk_off = np.zeros(cons.size + 1, dtype=np.int64)
        np.cumsum(cons, out=blk_off[1:])
        kind = np.concatenate(self.kind)
        empties = (_NO_A, _NO_q, _NO_c, _NO_P, _NO_p, _NO_alpha)
        blk = []
        for i, parts in enumerate(self.blk):
            if parts and len({p.shape[1:] for p in parts}) > 1:  # (cannot happen within one mode)
                raise InputError(f"block arrays of different shapes in one batch: {[p.shape for p in parts]}")
            blk.append(cat(parts, empties[i]))
        return G, g, row_off, kind, blk, blk_off


def project_problems(filt, problems, v_refs) -> BatchResult:
    """:func:`project_batch` where an entry of ``problems`` may also be a :class:`FovOnly`
    (the field-of-view rows alone, as :meth:`SafetyFilter.project_fov_only`) or ``None``
    (nothing to certify: ``v_ref`` passes through unchanged, as the wrapper does with no
    obstacle in front and no FoV rows).

    ``problems`` may also be a :class:`StateStack` (row ``j``: the problem its docstring
    describes): its rows are grouped by their number of present obstacle slots and built
    from the stacked arrays, with no object per row, and always solved in one batched call
    (also below :data:`SMALL_BATCH`)."""
    t0 = perf_counter()
    N = len(problems)
    try:
        V = np.array(v_refs, dtype=float)
    except (TypeError, ValueError) as e:
        raise InputError(f"v_refs must be an (N, 6) array of numbers, got {v_refs!r}") from e
    if V.shape != (N, 6):
        raise InputError(f"v_refs must have shape (N, 6) = ({N}, 6) for {N} states, got {V.shape}")
    bad_ref = ~np.isfinite(V).all(axis=1)
    V[bad_ref] = 0.0  # (solved on a placeholder, then replaced by the fallback)
    small = False
    if isinstance(problems, StateStack):
        passthrough, order, data, bad = _gather_stack(filt, problems, bad_ref.copy())
    else:
        if filt.spec.certificate is None:
            problems = [None] * N
        passthrough, groups, singles = _classify(filt, problems)
        small = N < SMALL_BATCH
        if small:  # the single path's data and kernel, problem by problem (module docstring)
            singles = sorted(singles + [j for idx in groups.values() for j in idx])
            groups = {}
        order, data, bad = _gather(filt, problems, groups, singles, bad_ref.copy())
    metric = None
    if filt.metric == "image" and order:  # (always one kernel call: its answers are the single path's)
        small = False
        metric = _metric_data(filt, problems, order, data, V, bad)
    twists = V.copy()
    feasible = np.ones(N, dtype=bool)
    slack = np.zeros(N)
    iters = np.zeros(N, dtype=np.int64)
    kkt = np.zeros(N)
    viol = np.zeros(N)
    codes = np.full(N, _kernels.OPTIMAL, dtype=np.int64)
    qp = np.zeros(N, dtype=np.int64)
    if order and small:
        for j, (G, g, rec) in zip(order, data.items, strict=True):
            try:
                res = _kernels.project(V[j], filt._lb, filt._ub, G, g, *rec, filt.tol, 50, 1e8, 0)
            except SystemError as e:
                if _interrupt_cause(e):
                    raise KeyboardInterrupt from None
                raise
            twists[j], feasible[j], slack[j], iters[j], kkt[j], viol[j] = res[:6]
            codes[j], qp[j] = res[8], res[9]
    elif order:
        o = np.asarray(order)
        twists[o], feasible[o], slack[o], iters[o], kkt[o], viol[o], codes[o], qp[o] = _solve_many(filt, V, o, data,
                                                                                                   metric)
    return _results(filt, V, twists, feasible, slack, iters, kkt, viol, codes, qp, bad, passthrough, t0)


def _solve_many(filt, V, o, data, metric):
    """:func:`~safety._batch_kernels.project_many` on the problems ``o`` (kernel order): its
    outputs, with the twists mapped back from ``y`` for the image metric (``metric``: the
    data of :func:`_metric_data`, None for the twist metric)."""
    n = o.size
    if metric is None:
        G, g, row_off, kind, blk, blk_off = data.arrays()
        refs, nhard = np.ascontiguousarray(V[o]), 0
        lbs, ubs = np.tile(filt._lb, (n, 1)), np.tile(filt._ub, (n, 1))
    else:
        G, g, row_off, kind, blk, blk_off, refs, ybound, T = metric
        lbs, ubs, nhard = -ybound, ybound, 12
    try:
        out = project_many(refs, lbs, ubs, G, g, row_off, kind, *blk, blk_off, *_block_scalars(filt), filt.tol, 50,
                           1e8, nhard)
    except SystemError as e:
        if _interrupt_cause(e):
            raise KeyboardInterrupt from None
        raise
    if metric is None:
        return out
    y = out[0]  # y -> V = T y, clipped (rounding only); an untouched reference stays itself
    same = (out[3] == 0) & out[1] & (y == refs).all(axis=1)
    twist = np.clip(np.stack([T[i] @ y[i] for i in range(n)]), filt._lb, filt._ub)
    twist[same] = V[o[same]]
    return (twist,) + tuple(out[1:])


def _problem_features(problems, j):
    """``(features, depths)`` of problem ``j`` (an :class:`ImageState`, a :class:`FovOnly` or a
    row of a :class:`StateStack`)."""
    if isinstance(problems, StateStack):
        return problems.features[j], problems.depths[j]
    pr = problems[j]
    return pr.features, pr.depths


def _metric_data(filt, problems, order, data, V, bad):
    """The kernel's data in ``y = C V`` for ``metric="image"`` (:mod:`safety.metric`), every
    problem of ``order`` with its own map (:func:`safety._metric_kernels.metric_map`), mapped
    by :func:`safety._metric_kernels.metric_problems`: the single path's helpers on the same
    operands, so the data are bit-identical to it (an infeasible problem's answer is
    sensitive to rounding). A problem whose features make no metric (non-finite) is flagged
    in ``bad`` and solved on the identity map. Returns ``(G, g, row_off, kind, blk, blk_off,
    y_refs, y_bound, T)``."""
    G, g, row_off, kind, blk, blk_off = data.arrays()
    A, q, c, P, p, alpha = blk
    n = len(order)
    C = np.empty((n, 6, 6))
    T = np.empty((n, 6, 6))
    yb = np.empty((n, 6))
    for i, j in enumerate(order):
        F, Z = _problem_features(problems, j)
        C[i], T[i], yb[i], ok = metric_map(np.ascontiguousarray(F, dtype=np.float64).reshape(-1, 2),
                                           np.ascontiguousarray(Z, dtype=np.float64).reshape(-1), filt.v_max,
                                           filt.image_weight)
        if not ok:
            bad[j] = True
    p_rows = int(np.prod(P.shape[1:-1])) if P.ndim > 2 else 1
    refs, G2, g2, new_off, A2, q2, P2 = metric_problems(np.ascontiguousarray(V[order]), G, g, row_off, A, q,
                                                        P.reshape(-1, 6), blk_off, p_rows, T, C, filt.v_max)
    return G2, g2, new_off, kind, [A2, q2, c, P2.reshape(P.shape), p, alpha], blk_off, refs, yb, T


def _gather_stack(filt, stack: StateStack, bad):
    """:func:`_classify` and :func:`_gather` for a :class:`StateStack`: ``(passthrough,
    order, _Ragged, bad)``, one group per number ``k`` of present slots (the present slots'
    arrays, in slot order) and one group of the field-of-view-only rows (a row with
    non-finite features or a depth <= 0 there is flagged in ``bad``, as the single path's
    :func:`~safety.barriers.fov_rows_of_features` raises for it)."""
    N = len(stack)
    order: list = []
    data = _Ragged()
    if filt.spec.certificate is None:
        return np.ones(N, dtype=bool), order, data, bad
    counts = stack.present.sum(axis=1)
    image = stack.active & (counts > 0)
    fov_only = stack.active & (counts == 0) if filt.fov else np.zeros(N, dtype=bool)
    passthrough = ~(image | fov_only)
    if image.any():
        if filt.obstacle_drift and not stack.has_drift:
            raise InputError("obstacle_drift=True but the StateStack carries no obstacle drift")
    if (image.any() or fov_only.any()) and filt.fov and stack.image_bounds is None:
        raise InputError("fov=True but the StateStack carries no image_bounds")
    drift = filt.obstacle_drift
    M = stack.present.shape[1]
    B = None
    with np.errstate(all="ignore"):  # overflow becomes inf/NaN data: flagged per problem by the kernel
        for k in np.unique(counts[image]):
            idx = np.flatnonzero(image & (counts == k))
            n = idx.size
            if filt.fov:
                B = np.broadcast_to(np.asarray(stack.image_bounds), (n, 4))
            sel = None if k == M else stack.present[idx]
            group = _GroupArrays(
                stack.features[idx], stack.depths[idx], _slots(stack.obstacle_center, idx, sel, k),
                _slots(stack.obstacle_depth, idx, sel, k), _slots(stack.obstacle_radius, idx, sel, k), B,
                _slots(stack.obstacle_image_velocity, idx, sel, k) if drift else None,
                _slots(stack.obstacle_radius_rate, idx, sel, k) if drift else None)
            G, g, kind, blk = _group_data(filt, group)
            data.add_group(G, g, kind, blk, n)
            order.extend(idx.tolist())
        if fov_only.any():
            F, Z = stack.features, stack.depths
            ok = np.isfinite(F).all(axis=(1, 2)) & (np.isfinite(Z) & (Z > 0.0)).all(axis=1)
            bad |= fov_only & ~ok
            idx = np.flatnonzero(fov_only & ok)
            if idx.size:
                F, Z = F[idx], Z[idx]
                L = point_interaction_matrix(F[..., 0], F[..., 1], Z)
                G, g = _fov_batch(F, L, np.broadcast_to(np.asarray(stack.image_bounds), (idx.size, 4)), filt.gamma,
                                  filt.fov_shift)
                data.add_group(G, g, _kernels.NONE, None, idx.size)
                order.extend(idx.tolist())
    return passthrough, order, data, bad


def _slots(a: np.ndarray, idx: np.ndarray, sel: np.ndarray | None, k: int) -> np.ndarray:
    """Rows ``idx`` of the per-slot array ``a (N, M, ...)``, keeping the ``k`` slots marked in
    ``sel (len(idx), M)`` (all when ``sel`` is None), in slot order: ``(len(idx), k, ...)``."""
    rows = a[idx]
    if sel is None:
        return rows
    return rows[sel].reshape((idx.size, int(k)) + a.shape[2:])


def _classify(filt, problems):
    """``(passthrough mask, {layout: indices} for the batched builder, single-path indices)``;
    raises :class:`InputError` naming the index of an entry the filter cannot take."""
    passthrough = np.zeros(len(problems), dtype=bool)
    groups: dict = {}
    singles = []
    for j, st in enumerate(problems):
        if st is None:
            passthrough[j] = True
            continue
        if type(st) is FovOnly:
            singles.append(j)
            continue
        if type(st) is not ImageState and not isinstance(st, ImageState):
            raise InputError(f"states[{j}] must be an ImageState, got {type(st).__name__}")
        if filt.obstacle_drift and not st.has_drift:
            raise InputError(f"states[{j}]: obstacle_drift=True but the ImageState carries no obstacle drift")
        if filt.fov and st.image_bounds is None:
            raise InputError(f"states[{j}]: fov=True but the ImageState carries no image_bounds")
        groups.setdefault((st.num_features, st.num_obstacles), []).append(j)
    return passthrough, groups, singles


def _gather(filt, problems, groups, singles, bad):
    """The problems' data in kernel order: ``(order, _Ragged, bad)`` (``bad`` gains the
    problems whose single-path data raised)."""
    order = []
    data = _Ragged()
    with np.errstate(all="ignore"):  # overflow becomes inf/NaN data: flagged per problem by the kernel
        for idx in groups.values():
            G, g, kind, blk = _group_data(filt, [problems[j] for j in idx])
            data.add_group(G, g, kind, blk, len(idx))
            order.extend(idx)
    for j in singles:
        try:
            G, g, rec = _single_data(filt, problems[j])
        except InputError:
            bad[j] = True
            continue
        data.add_one(G, g, rec)
        order.append(j)
    return order, data, bad


def _results(filt, V, twists, feasible, slack, iters, kkt, viol, codes, qp, bad, passthrough, t0) -> BatchResult:
    """The kernel's arrays as a :class:`BatchResult`, with the single path's conventions."""
    bad |= codes == _kernels.BAD_DATA
    # the single path's fast path: the reference itself, untouched
    unchanged = (iters == 0) & feasible & (twists == V).all(axis=1)
    unchanged |= passthrough
    intervened = ~unchanged
    slack[unchanged] = 0.0
    viol[unchanged] = 0.0
    kkt[unchanged] = 0.0
    qp[unchanged] = 0
    codes[unchanged] = _kernels.OPTIMAL
    nonfinite = ~np.isfinite(twists).all(axis=1) & ~bad
    if nonfinite.any():  # defensive, as the single path: never hand NaN to a robot, and say so
        twists[nonfinite] = np.clip(np.nan_to_num(twists[nonfinite]), filt._lb, filt._ub)
        feasible[nonfinite] = False
        codes[nonfinite] = _kernels.NUMERICAL_FAILURE
    if bad.any():
        twists[bad] = np.clip(np.zeros(6), filt._lb, filt._ub)
        feasible[bad] = False
        intervened[bad] = True
        slack[bad] = viol[bad] = kkt[bad] = np.inf
        codes[bad] = _kernels.BAD_DATA
    status = tuple(_STATUS_BY_CODE[int(k)] for k in codes)
    return BatchResult(twists, feasible, intervened, slack, viol, iters, kkt, status, qp, bad, filt.mode,
                       perf_counter() - t0)


def _block_scalars(filt):
    """``(gamma, radius, eps2)`` of the mode's kernel record (:mod:`safety.constraints`)."""
    if filt.mode == "prcbc_tight":
        return float(filt.gamma), float(filt.tight_radius), 0.0
    if filt.mode == "prcbc_robust":
        return 0.0, 0.0, float(ROBUST_NORM_EPS**2)
    return 0.0, 0.0, 0.0


def project_batch(filt, states, v_refs) -> BatchResult:
    """``filt.project(states[j], v_refs[j])`` for every ``j``, in one compiled call.

    Args:
        filt: a :class:`~safety.filter.SafetyFilter`.
        states: a sequence of ``N`` :class:`ImageState` (layouts may differ).
        v_refs: ``(N, 6)`` reference twists.

    Returns:
        :class:`BatchResult`, row ``j`` for problem ``j``.

    Raises:
        InputError: see the module docstring (what raises for the whole batch and what is
            flagged per problem).
    """
    states = list(states)
    for j, st in enumerate(states):
        if st is None or type(st) is FovOnly:
            raise InputError(f"states[{j}] must be an ImageState, got {type(st).__name__}")
    return project_problems(filt, states, v_refs)


def warmup() -> None:
    """Compile (or load from the on-disk cache) the batched kernel now, as
    :func:`safety.solver.warmup` does for the single one: call it in a parent process before
    starting workers that use :func:`project_batch` (the first compile takes a minute or
    more on a loaded machine; later processes load it in about a second)."""
    from safety.filter import SafetyFilter
    from safety.testing import random_state

    rng = np.random.default_rng(0)
    states = [random_state(rng) for _ in range(2)]
    SafetyFilter("prcbc").project_batch(states, np.ones((2, 6)))
