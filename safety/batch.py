"""The batched shield: ``N`` projections in one compiled call (:meth:`SafetyFilter.project_batch`).

``project_batch(filt, states, v_refs)`` returns, for every problem ``j``, the answer of
``filt.project(states[j], v_refs[j])`` (to rounding, 1e-12; tested for every mode, with
field-of-view rows, drift, both radius models, several obstacles and infeasible problems)
as the rows of one :class:`BatchResult`. Two stages:

1. **Certificate data, batched.** The states are grouped by layout (``m`` features, ``M``
   obstacles); each group's certificate rows and nonlinear block are built for the whole
   group at once, in numpy, by the formulas of :mod:`safety.barriers` with a leading batch
   axis (:func:`_group_disc`: every mode, FoV rows, drift; the disc radius model). The cone
   radius model (its radius, rate row and their central differences are scalar code in
   :mod:`ibvs_geometry`) builds each state's data with the single path,
   :meth:`SafetyFilter.constraints`: exact, but it keeps the single path's ~15 us of Python
   per state (measured in ``benchmarks/bench_shield.py --only-batch``).
2. **One kernel.** :func:`safety._batch_kernels.project_many` runs the single
   projection's compiled kernel on every problem in a ``numba.prange`` loop (parallel over
   problems, ``NUMBA_NUM_THREADS`` threads; the answers do not depend on the thread count).

**Layouts.** A batch may mix layouts: states with different numbers of features or
obstacles (or the single- and array-forms of one obstacle, whose certificates are
identical) are grouped, built per group and solved in one kernel call on ragged data
(row offsets per problem); the results come back in the input order. Nothing is padded.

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

import numpy as np

from ibvs_geometry import interaction_matrix_gradients, point_interaction_matrix
from safety import _kernels
from safety._batch_kernels import project_many
from safety.barriers import ROBUST_NORM_EPS, ImageState
from safety.exceptions import InputError
from safety.solver import STATUS_NAMES, _interrupt_cause

#: ``BatchResult.status`` of a problem with non-finite data (see the module docstring).
BAD_DATA_STATUS = "bad_data"

_STATUS_BY_CODE = dict(STATUS_NAMES)
_STATUS_BY_CODE[_kernels.BAD_DATA] = BAD_DATA_STATUS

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


# ---------------------------------------------------------------------------------------
# certificate data of one layout group, batched (disc radius model)
# ---------------------------------------------------------------------------------------
def _stack_group(states, drift: bool, fov: bool):
    """The group's states as arrays: features ``(n, m, 2)``, depths ``(n, m)``, centres
    ``(n, M, 2)``, obstacle depths and metric radii ``(n, M)``, bounds ``(n, 4)`` (or None),
    drift ``(n, M, 2)`` / ``(n, M)`` (or None)."""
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
    return F, Z, C, Zo, R, B, Vd, Rd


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


def _group_disc(filt, states):
    """Certificate data of a group of one layout, disc radius model, in batched numpy.

    The formulas are those of :mod:`safety.barriers` (``barrier_terms``,
    ``_cbc_from_terms``, ``_prcbc_from_terms``, ``_tight_from_terms``,
    ``robust_coefficients``, ``_fov_arrays``; docs/DESIGN.md §3) with a leading batch axis
    and the obstacle axis kept apart from the feature axis (pair ``(k, i)`` flattens to row
    ``k m + i``, obstacle-major, as the single path stacks them). Returns
    ``(G (n, kl, 6) | None, g (n, kl) | None, kind, block arrays with leading (n, P))``.
    """
    gamma = filt.gamma
    drift = filt.obstacle_drift
    F, Z, C, Zo, R, B, Vd, Rd = _stack_group(states, drift, filt.fov)
    n, m = F.shape[:2]
    M = C.shape[1]
    P_ = M * m
    pts = np.concatenate((F, C), axis=1)
    zs = np.concatenate((Z, Zo), axis=1)
    L_all = point_interaction_matrix(pts[..., 0], pts[..., 1], zs)  # (n, m + M, 2, 6)
    L, L_o = L_all[:, :m], L_all[:, m:]
    x_o, y_o = C[..., 0], C[..., 1]
    # disc radius and its rate row (ibvs_geometry.radius_interaction_row), per obstacle
    R_n = R / Zo  # (n, M)
    L_r = np.zeros((n, M, 6))
    L_r[..., 2] = R / Zo**2
    L_r[..., 3] = R * y_o / Zo
    L_r[..., 4] = -R * x_o / Zo
    Ds = F[:, None] - C[:, :, None]  # (n, M, m, 2)
    DL = L[:, None] - L_o[:, :, None]  # (n, M, m, 2, 6)
    h = (Ds * Ds).sum(-1) - (R_n * R_n)[..., None]  # (n, M, m)
    R_n3 = R_n[..., None]
    if drift:
        a0 = -Vd  # (n, M, 2)
        l0 = Rd  # (n, M)
        Dsa0 = (Ds @ a0[..., None])[..., 0]  # (n, M, m)
    mode = filt.mode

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
        cc = (2.0 * R_n**2)[..., None] + 4.0 * e * e - (Ds * Ds).sum(-1)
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
        qq, gg = cbc()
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
        # disc: grad R_n = 0 and J_r = [[0, 0, 0, 0, -R/Z_o, 0], [0, 0, 0, R/Z_o, 0, 0]]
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
        kind = _kernels.NORM_SUM
        q, c = qq, -gg
        Pm = Mm.reshape(n, P_, 5, 4, 6)
        pm = nn.reshape(n, P_, 5, 4)
        alpha = aa.reshape(n, P_, 5)
    if filt.fov:
        Gf, gf = _fov_batch(F, L, B, gamma, filt.fov_shift)
        if G is None:
            G, g = Gf, gf
        else:
            G, g = np.concatenate((G, Gf), axis=1), np.concatenate((g, gf), axis=1)
    return G, g, kind, (A, q, c, Pm, pm, alpha)


def _single_data(filt, problem):
    """``(G, g, kernel record)`` of one problem by the single path (cone model, FoV-only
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
    obstacle in front and no FoV rows)."""
    t0 = perf_counter()
    try:
        V = np.array(v_refs, dtype=float)
    except (TypeError, ValueError) as e:
        raise InputError(f"v_refs must be an (N, 6) array of numbers, got {v_refs!r}") from e
    N = len(problems)
    if V.shape != (N, 6):
        raise InputError(f"v_refs must have shape (N, 6) = ({N}, 6) for {N} states, got {V.shape}")
    bad_ref = ~np.isfinite(V).all(axis=1)
    V[bad_ref] = 0.0  # (solved on a placeholder, then replaced by the fallback)
    if filt.spec.certificate is None:
        problems = [None] * N
    passthrough, groups, singles = _classify(filt, problems)
    order, data, bad = _gather(filt, problems, groups, singles, bad_ref.copy())
    twists = V.copy()
    feasible = np.ones(N, dtype=bool)
    slack = np.zeros(N)
    iters = np.zeros(N, dtype=np.int64)
    kkt = np.zeros(N)
    viol = np.zeros(N)
    codes = np.full(N, _kernels.OPTIMAL, dtype=np.int64)
    qp = np.zeros(N, dtype=np.int64)
    if order:
        G, g, row_off, kind, blk, blk_off = data.arrays()
        try:
            out = project_many(np.ascontiguousarray(V[order]), filt._lb, filt._ub, G, g, row_off, kind, *blk,
                               blk_off, *_block_scalars(filt), filt.tol, 50, 1e8)
        except SystemError as e:
            if _interrupt_cause(e):
                raise KeyboardInterrupt from None
            raise
        o = np.asarray(order)
        twists[o], feasible[o], slack[o], iters[o], kkt[o], viol[o], codes[o], qp[o] = out
    return _results(filt, V, twists, feasible, slack, iters, kkt, viol, codes, qp, bad, passthrough, t0)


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
        if filt.radius_model == "disc":
            groups.setdefault((st.num_features, st.num_obstacles), []).append(j)
        else:
            singles.append(j)
    return passthrough, groups, singles


def _gather(filt, problems, groups, singles, bad):
    """The problems' data in kernel order: ``(order, _Ragged, bad)`` (``bad`` gains the
    problems whose single-path data raised)."""
    order = []
    data = _Ragged()
    with np.errstate(all="ignore"):  # overflow becomes inf/NaN data: flagged per problem by the kernel
        for idx in groups.values():
            G, g, kind, blk = _group_disc(filt, [problems[j] for j in idx])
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
