"""Exact projection of a twist onto the certified set: a dual active-set QP inside SQP.

The shield problem is tiny (6 variables, a handful of certificates, 12 box rows) and solved
at every control step, so general-purpose solvers spend most of their time on set-up. This
module solves it exactly with two pieces:

:func:`solve_qp`
    Goldfarb and Idnani's dual active-set method (Math. Programming 27, 1983) for
    ``min 1/2 x^T H x + q^T x  s.t.  C x >= b``, ``H`` positive definite. It starts at the
    unconstrained minimiser ``-H^-1 q`` and repeatedly adds the most violated constraint,
    dropping active ones whose multiplier would turn negative, so every iterate is optimal
    for the constraints active so far and the last one is the exact solution (to machine
    precision). With ``N`` the active normals it keeps ``B = H^-1 N`` and
    ``M = (N^T H^-1 N)^-1`` (bordered updates when adding, recomputed when dropping);
    the primal step for candidate ``n_p`` is ``z = H^-1 n_p - B M N^T H^-1 n_p`` and the dual
    step ``r = M N^T H^-1 n_p``. Primal infeasibility is detected when no step can reduce a
    violation (``z = 0`` and no multiplier can drop). At the end the equality QP on the final
    active set is re-solved from scratch (the bordered updates lose accuracy on nearly
    dependent normals) and every row is verified; a solution that fails the check is
    reported as not feasible, never as a solution.

:func:`project`
    ``min ||V - V_ref||^2`` subject to linear blocks, concave nonlinear blocks and the box.
    With only linear blocks it is one QP. Otherwise it runs sequential quadratic
    programming: each subproblem linearises the constraints and uses the exact Lagrangian
    Hessian ``2 I + sum_j lam_j (-Hess f_j)`` (for the paper's PrCBC the constraints are
    quadratic, so the model is exact), with an l1 merit line search for global convergence.
    It stops when the step, the constraint violation and the KKT residual are below
    ``tol`` (about 1e-10), never earlier. Because every ``f_j`` is concave, the linearised
    set contains the true one, so an infeasible subproblem proves the problem infeasible.

    Infeasible problems go to the slack problem
    ``min ||V - V_ref||^2 + W t^2  s.t.  f_j(V) + t >= 0, t >= 0, box`` (7 variables, same
    machinery): ``W`` is large, so ``t`` is (to ``O(1/W)``) the least achievable worst-case
    violation and ``V`` the closest twist to ``V_ref`` that achieves it. It starts where the
    failed solve stopped (the slack SQP would otherwise retrace its iterates, with ``t`` at
    its lower bound while the linearisations are feasible), and from the clipped reference
    if that does not converge.

Robustness (docs/SHIELD.md, "Limits"): every loop has a hard cap and the projection one
work budget (:data:`MAX_SQP_TOTAL`, :data:`MAX_QP_TOTAL`), because compiled loops cannot be
interrupted; every test deciding "feasible", "converged" or "solved" fails on NaN; the
constraint data are checked finite before any solve; ``feasible`` is reported only when
the returned twist's recomputed violation is ``<= tol`` (``tol <= TOL_MAX = 1e-6``); and
``status`` says why a result is not optimal. Errors are :class:`~safety.exceptions.InputError`
(data) and :class:`~safety.exceptions.ConfigError` (settings), both ``ValueError``.

Both run as compiled loops (:mod:`safety._kernels`, numba): the problem is so small that an
interpreted version spends ~100 us per SQP iteration in call overhead, the compiled one a
few microseconds. The first call in a fresh checkout compiles them (a few seconds, then
cached on disk next to the module).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safety import _kernels
from safety.constraints import NO_BLOCK as _NO_BLOCK
from safety.exceptions import ConfigError, InputError

#: ``status`` of a projection, by the kernels' code (:mod:`safety._kernels`).
STATUS_NAMES = {
    _kernels.OPTIMAL: "optimal",
    _kernels.INFEASIBLE: "infeasible",
    _kernels.ITERATION_LIMIT: "iteration_limit",
    _kernels.NUMERICAL_FAILURE: "numerical",
    _kernels.FALLBACK: "fallback",
}

#: ``status`` of :func:`solve_qp`, by the kernel's code.
QP_STATUS_NAMES = {
    _kernels.QP_OPTIMAL: "optimal",
    _kernels.QP_INFEASIBLE_SET: "infeasible",
    _kernels.QP_ITERATION_LIMIT: "iteration_limit",
    _kernels.QP_NUMERICAL: "numerical",
    _kernels.QP_INACCURATE: "inaccurate",
}

#: Names of the constraint arrays, by the index :func:`safety._kernels.data_finite` returns.
DATA_NAMES = (
    "G (linear rows)", "g (linear bounds)", "A (quadratic term)", "q (linear term)", "c (constant term)",
    "P (affine maps)", "p (affine offsets)", "alpha (norm weights)", "the block's scalars gamma/radius/eps2",
)

#: Largest solver tolerance accepted. ``tol`` bounds the violation a "feasible" answer may
#: have, in each constraint's own units: CBC rows are ``dh/dt + gamma h`` with ``h`` in
#: squared normalized image units, so at gamma = 1 a violation of 1e-6 is a barrier deficit
#: of 1e-6, a distance deficit of ``1e-6 / (2 R_n)`` (about 1e-5 normalized, 0.01 px at
#: f = 800 and R_n = 0.05), far below any measurement noise; FoV rows are in
#: ``gamma x`` normalized units (1e-6 ~ 1e-3 px). Larger values stop SQP early with a
#: visibly violating twist (0.02 at ``tol = 1``) and are refused.
TOL_MAX = 1e-6
#: Smallest solver tolerance accepted: below it the stopping tests compare numbers under the
#: rounding of the constraint values (~1e-16 of terms up to ~1e2) and rarely pass.
TOL_MIN = 1e-14
#: Per-solve SQP iterations accepted by :func:`project` (``max_iter``).
MAX_ITER_RANGE = (1, 1000)
#: Slack weights accepted by :func:`project`.
SLACK_WEIGHT_RANGE = (1e2, 1e12)
#: Work budget of one projection (SQP iterations and active-set steps over every solve it
#: needs; defined with the kernels, which cannot be interrupted: see :mod:`safety._kernels`).
MAX_SQP_TOTAL = _kernels.MAX_SQP_TOTAL
MAX_QP_TOTAL = _kernels.MAX_QP_TOTAL


@dataclass(frozen=True)
class QPResult:
    """Result of :func:`solve_qp`: ``x``, multipliers ``lam`` (one per row of ``C``),
    ``active`` row indices, ``feasible``, the number of ``iterations`` and ``status``
    (``"optimal"``, ``"infeasible"``: proved, ``"iteration_limit"``, ``"numerical"``: a NaN step or
    residual, or ``"inaccurate"``: nearly dependent active rows made a factorisation or the
    final check of the rows fail)."""

    x: np.ndarray
    lam: np.ndarray
    active: tuple
    feasible: bool
    iterations: int
    status: str = "optimal"


def _interrupt_cause(e: BaseException) -> bool:
    """Whether a ``SystemError`` from a compiled kernel is Ctrl-C in disguise.

    A SIGINT that arrives while a numba kernel runs is handled by Python's signal handler
    the next time the kernel's boxing code calls into Python (``_numba_unpickle``): the
    ``KeyboardInterrupt`` is raised there, and numba reports it as ``SystemError: ...
    returned a result with an exception set``, with the interrupt in the exception's chain.
    The kernels' callers turn such an error back into ``KeyboardInterrupt``, so that the
    scripts' Ctrl-C path (partial results, exit code 130) sees the interrupt it handles.
    """
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def solve_qp(
    Hinv: np.ndarray, q: np.ndarray, C: np.ndarray, b: np.ndarray, guess: tuple = (), max_iter: int = 100
) -> QPResult:
    """Goldfarb-Idnani dual active set for ``min 1/2 x^T H x + q^T x  s.t.  C x >= b``.

    Args:
        Hinv: ``(n, n)`` inverse of the positive-definite Hessian.
        q: ``(n,)`` linear term.
        C: ``(p, n)`` constraint normals; rows should have comparable scale.
        b: ``(p,)`` lower bounds.
        guess: a predicted active set (e.g. the previous SQP iteration's). The
            equality-constrained QP on it is solved first, ``x = x0 + H^-1 N lam`` with
            ``(N^T H^-1 N) lam = b_A - N x0``, dropping the most negative multiplier until
            all are ``>= 0``; if every other row holds, that is the solution (KKT
            conditions), otherwise the dual method continues from that dual-feasible point.
        max_iter: cap on active-set steps (adds and drops), ``>= 1``.

    Returns:
        :class:`QPResult`. When ``feasible`` is False, ``x`` is the last (optimal for the
        active subset) iterate; only ``status == "infeasible"`` proves that the problem has
        no solution.

    Raises:
        InputError: (a ``ValueError``) on wrong shapes or non-finite data.
        ConfigError: if ``max_iter < 1`` or a guessed index is out of range.
    """
    Hinv = np.ascontiguousarray(Hinv, dtype=np.float64)
    q = np.ascontiguousarray(q, dtype=np.float64)
    C = np.ascontiguousarray(C, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    n = q.shape[0] if q.ndim == 1 else -1
    if q.ndim != 1 or Hinv.shape != (n, n) or C.ndim != 2 or C.shape[1] != n or b.shape != (C.shape[0],):
        raise InputError(f"need Hinv (n, n), q (n,), C (p, n), b (p,); "
                         f"got {Hinv.shape}, {q.shape}, {C.shape}, {b.shape}")
    for name, arr in (("Hinv", Hinv), ("q", q), ("C", C), ("b", b)):
        if not np.isfinite(arr).all():
            raise InputError(f"{name} must be finite, got {arr!r}")
    if not (isinstance(max_iter, (int, np.integer)) and max_iter >= 1):
        raise ConfigError(f"max_iter must be an integer >= 1, got {max_iter!r}")
    guess = tuple(dict.fromkeys(int(i) for i in guess))  # without repeats, order kept
    if any(not 0 <= i < C.shape[0] for i in guess):
        raise ConfigError(f"guess indices must lie in [0, {C.shape[0]}), got {guess!r}")
    guess_arr = np.array(guess, dtype=np.int64) if len(guess) else _NO_GUESS
    try:
        x, lam, act, nact, feasible, iters, status = _kernels.gi_qp(Hinv, q, C, b, guess_arr, len(guess),
                                                                    int(max_iter))
    except SystemError as e:
        if _interrupt_cause(e):
            raise KeyboardInterrupt from None
        raise
    return QPResult(x, lam, tuple(act[:nact].tolist()), bool(feasible), int(iters), QP_STATUS_NAMES[int(status)])


@dataclass(frozen=True)
class ProjectionResult:
    """Output of :func:`project` (the filter wraps it into a ``FilterResult``).

    ``multipliers`` are those of the certificate rows (linear rows first, then the
    nonlinear block), ``box_multipliers`` those of ``V >= lb`` and ``-V >= -ub``.
    ``iterations`` counts SQP iterations (active-set steps for linear rows only) over
    every solve the projection needed, the slack problem's included; ``qp_iterations`` the
    active-set steps of every QP. ``status`` says why the result is what it is:

    * ``"optimal"``: ``feasible``; the exact projection (``max_violation <= tol``);
    * ``"infeasible"``: no twist in the box satisfies every certificate; the
      least-violation twist (``slack`` its violation);
    * ``"iteration_limit"``: the projection's work budget (:data:`MAX_SQP_TOTAL` SQP
      iterations, :data:`MAX_QP_TOTAL` active-set steps) ran out, a QP reached its own
      cap, or no relaxed solve of the least-violation search converged within
      ``max_iter``; the least violating twist found, not certified least-violating (one
      relaxed solve stopping at ``max_iter`` is normal in that search and is not reported);
    * ``"numerical"``: the search met non-finite values (e.g. coefficients so large that
      their products overflow, or a Lagrangian Hessian that is not positive definite);
      the least violating twist found;
    * ``"fallback"``: no candidate twist had a finite violation; the zero twist clipped to
      the box (docs/SHIELD.md, "Limits").

    Every status but ``"optimal"`` comes with ``feasible=False``; the twist is always
    finite and inside the box.
    """

    twist: np.ndarray
    feasible: bool
    slack: float
    iterations: int
    kkt_residual: float
    max_violation: float
    multipliers: np.ndarray
    box_multipliers: np.ndarray
    status: str = "optimal"
    qp_iterations: int = 0


def project(
    v_ref: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    G: np.ndarray | None,
    g: np.ndarray | None,
    block=None,
    tol: float = 1e-10,
    max_iter: int = 50,
    slack_weight: float = 1e8,
) -> ProjectionResult:
    """``min ||V - v_ref||^2  s.t.  G V >= g,  f_j(V) >= 0 (block),  lb <= V <= ub``.

    Args:
        v_ref: ``(6,)`` reference twist.
        lb, ub: ``(6,)`` box, ``lb < ub``.
        G, g: linear rows (or None).
        block: a nonlinear block of :mod:`safety.constraints` (or None).
        tol: stopping tolerance on the constraint violation (constraint units) and on the
            KKT stationarity residual, in ``[TOL_MIN, TOL_MAX]``.
        max_iter: SQP iterations per solve, in :data:`MAX_ITER_RANGE`.
        slack_weight: ``W`` of the slack problem, in :data:`SLACK_WEIGHT_RANGE`.

    Returns the exact minimiser with ``feasible=True``, or, when the constraints cannot all
    hold inside the box, the least-violating twist with ``feasible=False`` and ``slack`` its
    worst violation. That one comes in two phases: the slack problem gives the least
    achievable violation ``t`` (to ``O(1/W)``), then the problem with every certificate
    relaxed by ``t`` gives the closest twist to ``v_ref`` that achieves it (a
    well-conditioned solve, unlike the slack problem's: its rows differ from each other
    only by ``1/W`` in the metric ``H^-1``). ``feasible=True`` only when the returned
    twist's violation, recomputed after the last solve, is ``<= tol``. Never returns NaN,
    never runs past the work budget (``status`` says why a result is not optimal).

    Raises:
        InputError: (a ``ValueError``) if ``v_ref``, ``lb`` or ``ub`` is not 6 finite
            numbers, ``lb >= ub`` somewhere, ``G``/``g`` have the wrong shapes or any
            constraint coefficient is not finite (the message names the array).
        ConfigError: (a ``ValueError``) if ``tol``, ``max_iter`` or ``slack_weight`` is out
            of range.

    Fast path (exact, not an approximation): if the box-clipped reference satisfies every
    certificate it is the minimiser (the projection onto the box is separable and the
    certificates only shrink the set), returned with ``iterations=0``.
    """
    v_ref = _vec6("v_ref", v_ref)
    lb = _vec6("lb", lb)
    ub = _vec6("ub", ub)
    if not (lb < ub).all():
        raise InputError(f"need lb < ub, got lb={lb!r}, ub={ub!r}")
    tol = check_tol(tol)
    if not (isinstance(max_iter, (int, np.integer)) and MAX_ITER_RANGE[0] <= max_iter <= MAX_ITER_RANGE[1]):
        raise ConfigError(f"max_iter must be an integer in {list(MAX_ITER_RANGE)}, got {max_iter!r}")
    slack_weight = float(slack_weight)
    if not SLACK_WEIGHT_RANGE[0] <= slack_weight <= SLACK_WEIGHT_RANGE[1]:
        raise ConfigError(f"slack_weight must lie in {list(SLACK_WEIGHT_RANGE)}, got {slack_weight!r}")
    if G is not None and np.shape(G)[0]:
        G = np.ascontiguousarray(G, dtype=np.float64)
        g = np.ascontiguousarray(g, dtype=np.float64)
        if G.ndim != 2 or G.shape[1] != 6 or g.shape != (G.shape[0],):
            raise InputError(f"need G (k, 6) and g (k,), got {G.shape} and {g.shape}")
    res = project_unchecked(v_ref, lb, ub, G, g, block, tol, int(max_iter), slack_weight)
    if res.status == "bad_data":
        raise InputError(nonfinite_message(G, g, block))
    return res


def check_tol(tol) -> float:
    """``tol`` as a float in ``[TOL_MIN, TOL_MAX]``; :class:`ConfigError` naming it otherwise."""
    try:
        out = float(tol)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"tol must be a number in [{TOL_MIN}, {TOL_MAX}], got {tol!r}") from e
    if not TOL_MIN <= out <= TOL_MAX:  # (False for NaN)
        raise ConfigError(
            f"tol must lie in [{TOL_MIN}, {TOL_MAX}] (a larger one lets 'feasible' twists violate the "
            f"certificates visibly), got {tol!r}"
        )
    return out


def nonfinite_message(G, g, block) -> str:
    """Which constraint array is not finite, for the :class:`InputError` of a bad state."""
    kb = _NO_BLOCK if block is None else block.kernel
    Ga, ga = (_NO_G, _NO_g) if G is None or np.shape(G)[0] == 0 else (np.asarray(G, float), np.asarray(g, float))
    try:
        idx = int(_kernels.data_finite(np.ascontiguousarray(Ga), np.ascontiguousarray(ga), kb))
    except SystemError as e:
        if _interrupt_cause(e):
            raise KeyboardInterrupt from None
        raise
    name = DATA_NAMES[idx] if idx >= 0 else "?"
    arrays = (Ga, ga, kb.A, kb.q, kb.c, kb.P, kb.p, kb.alpha, np.array([kb.gamma, kb.radius, kb.eps2]))
    bad = arrays[idx] if idx >= 0 else np.zeros(0)
    where = np.argwhere(~np.isfinite(bad))
    first = tuple(where[0].tolist()) if where.size else ()
    value = bad[first] if where.size else float("nan")
    return (
        f"the certificate data are not finite: {name} has {len(where)} non-finite entries "
        f"(first at index {first}: {value!r}); the state's magnitudes overflow the constraint "
        f"coefficients"
    )


def project_unchecked(v_ref, lb, ub, G, g, block=None, tol=1e-10, max_iter=50, slack_weight=1e8) -> ProjectionResult:
    """:func:`project` without the input checks, for callers that guarantee them
    (:class:`~safety.filter.SafetyFilter` validates ``v_ref``, ``tol`` and owns the box):
    float64 C-contiguous ``(6,)`` vectors, ``lb < ub``, ``G (k, 6)`` / ``g (k,)`` or None.

    Non-finite constraint data are still detected (in the kernel, before any solve): the
    result then has ``status == "bad_data"``, ``feasible=False`` and the fallback twist,
    and the caller raises (see :func:`nonfinite_message`)."""
    V, feasible, slack, iters, kkt, viol, mult, box, status, qp_iters = project_raw(
        v_ref, lb, ub, G, g, block, tol, max_iter, slack_weight
    )
    name = "bad_data" if status == _kernels.BAD_DATA else STATUS_NAMES[status]
    return ProjectionResult(
        V, bool(feasible), float(slack), int(iters), float(kkt), float(viol), mult, box, name, int(qp_iters)
    )


def project_raw(v_ref, lb, ub, G, g, block=None, tol=1e-10, max_iter=50, slack_weight=1e8, nhard=0) -> tuple:
    """The kernel's tuple ``(V, feasible, slack, iterations, kkt, max_violation,
    multipliers, box_multipliers, status code, qp_iterations)`` for
    :func:`project_unchecked`'s inputs: the filter's per-step path, which builds its own
    result and saves the intermediate frozen record (~2 us of a ~30 us projection).

    ``nhard``: the last ``nhard`` rows of ``G`` are hard constraints, never relaxed by the
    infeasible path (the joint-rate rows of :mod:`safety.joint`; they must hold at
    ``V = 0``); 0 (camera space) leaves every row a certificate."""
    if G is None or G.shape[0] == 0:
        G, g = _NO_G, _NO_g
    else:  # (a no-op for the filter's arrays; another layout would compile a second version)
        G = np.ascontiguousarray(G, dtype=np.float64)
        g = np.ascontiguousarray(g, dtype=np.float64)
    return project_record(v_ref, lb, ub, G, g, _NO_BLOCK if block is None else block.kernel, tol, max_iter,
                          slack_weight, nhard)


def project_record(v_ref, lb, ub, G, g, record, tol=1e-10, max_iter=50, slack_weight=1e8, nhard=0) -> tuple:
    """:func:`project_raw` with the block given as its kernel record (a
    :class:`~safety._kernels.KernelBlock`) and ``G``, ``g`` already float64 and contiguous."""
    try:
        return _kernels.project(v_ref, lb, ub, G, g, *record, float(tol), int(max_iter), float(slack_weight),
                                int(nhard))
    except SystemError as e:  # zero cost unless raised (Python >= 3.11)
        if _interrupt_cause(e):
            raise KeyboardInterrupt from None
        raise


def warmup() -> None:
    """Compile (or load from the on-disk cache) the solver kernels now.

    Call it in a parent process before starting worker processes, so that the workers load
    the cached machine code instead of all compiling it at once. One projection compiles
    every path: the kernels are specialised on argument types only, and every block kind
    and the linear-only case share the same types.
    """
    project(np.ones(6), -np.ones(6), np.ones(6), np.array([[1.0, 0, 0, 0, 0, 0]]), np.array([-2.0]))
    solve_qp(np.eye(2), np.zeros(2), np.eye(2), -np.ones(2))
    # the image metric's kernels (safety._metric_kernels), one feature at the optical axis
    from safety._metric_kernels import metric_map, metric_problem

    C, T, _, _ = metric_map(np.zeros((1, 2)), np.ones(1), np.ones(6), 1.0)
    metric_problem(np.ones(6), np.zeros((0, 6)), np.zeros(0), T, C, np.ones(6), np.zeros((0, 6, 6)), np.zeros((0, 6)),
                   np.zeros((0, 6)))


def _vec6(name: str, x) -> np.ndarray:
    x = np.ascontiguousarray(x, dtype=np.float64)
    if x.shape != (6,) or not np.isfinite(x).all():
        raise InputError(f"{name} must be 6 finite numbers, got {x!r}")
    return x


_NO_GUESS = np.zeros(1, dtype=np.int64)
_NO_G = np.zeros((0, 6))
_NO_g = np.zeros(0)
