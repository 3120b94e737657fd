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

Both run as compiled loops (:mod:`safety._kernels`, numba): the problem is so small that an
interpreted version spends ~100 us per SQP iteration in call overhead, the compiled one a
few microseconds. The first call in a fresh checkout compiles them (a few seconds, then
cached on disk next to the module).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safety import _kernels


@dataclass(frozen=True)
class QPResult:
    """Result of :func:`solve_qp`: ``x``, multipliers ``lam`` (one per row of ``C``),
    ``active`` row indices, ``feasible`` and the number of ``iterations``."""

    x: np.ndarray
    lam: np.ndarray
    active: tuple
    feasible: bool
    iterations: int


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
            ``(N^T H^-1 N) lam = b_A - N^T x0``, dropping the most negative multiplier until
            all are ``>= 0``; if every other row holds, that is the solution (KKT
            conditions), otherwise the dual method continues from that dual-feasible point.

    Returns:
        :class:`QPResult`. When ``feasible`` is False, ``x`` is the last (optimal for the
        active subset) iterate and the problem has no solution.
    """
    C = np.ascontiguousarray(C, dtype=np.float64)
    guess = tuple(dict.fromkeys(int(i) for i in guess))  # without repeats, order kept
    guess_arr = np.array(guess, dtype=np.int64) if len(guess) else _NO_GUESS
    x, lam, act, nact, feasible, iters = _kernels.gi_qp(
        np.ascontiguousarray(Hinv, dtype=np.float64), np.ascontiguousarray(q, dtype=np.float64),
        C, np.ascontiguousarray(b, dtype=np.float64), guess_arr, len(guess), int(max_iter),
    )
    return QPResult(x, lam, tuple(act[:nact].tolist()), bool(feasible), int(iters))


@dataclass(frozen=True)
class ProjectionResult:
    """Output of :func:`project` (the filter wraps it into a ``FilterResult``).

    ``multipliers`` are those of the certificate rows (linear rows first, then the
    nonlinear block), ``box_multipliers`` those of ``V >= lb`` and ``-V >= -ub``.
    ``iterations`` counts SQP iterations (active-set steps for linear rows only) over
    every solve the projection needed, the slack problem's included.
    """

    twist: np.ndarray
    feasible: bool
    slack: float
    iterations: int
    kkt_residual: float
    max_violation: float
    multipliers: np.ndarray
    box_multipliers: np.ndarray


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
        lb, ub: ``(6,)`` box, ``lb < 0 < ub``.
        G, g: linear rows (or None).
        block: a nonlinear block of :mod:`safety.constraints` (or None).
        tol: stopping tolerance on the constraint violation (constraint units) and on the
            KKT stationarity residual.
        max_iter: SQP iterations per solve.
        slack_weight: ``W`` of the slack problem.

    Returns the exact minimiser with ``feasible=True``, or, when the constraints cannot all
    hold inside the box, the least-violating twist with ``feasible=False`` and ``slack`` its
    worst violation. That one comes in two phases: the slack problem gives the least
    achievable violation ``t`` (to ``O(1/W)``), then the problem with every certificate
    relaxed by ``t`` gives the closest twist to ``v_ref`` that achieves it (a
    well-conditioned solve, unlike the slack problem's: its rows differ from each other
    only by ``1/W`` in the metric ``H^-1``). Never raises on a well-formed problem, never
    returns NaN.

    Raises:
        ValueError: if ``v_ref``, ``lb`` or ``ub`` is not 6 finite numbers, ``lb >= ub``
            somewhere, ``G``/``g`` have the wrong shapes, or a setting is out of range.

    Fast path (exact, not an approximation): if the box-clipped reference satisfies every
    certificate it is the minimiser (the projection onto the box is separable and the
    certificates only shrink the set), returned with ``iterations=0``.
    """
    v_ref = _vec6("v_ref", v_ref)
    lb = _vec6("lb", lb)
    ub = _vec6("ub", ub)
    if not (lb < ub).all():
        raise ValueError(f"need lb < ub, got lb={lb!r}, ub={ub!r}")
    if not (tol > 0.0 and max_iter >= 1 and slack_weight > 0.0):
        raise ValueError(f"need tol > 0, max_iter >= 1, slack_weight > 0; got {tol!r}, {max_iter!r}, {slack_weight!r}")
    if G is not None and G.shape[0]:
        G = np.ascontiguousarray(G, dtype=np.float64)
        g = np.ascontiguousarray(g, dtype=np.float64)
        if G.ndim != 2 or G.shape[1] != 6 or g.shape != (G.shape[0],):
            raise ValueError(f"need G (k, 6) and g (k,), got {G.shape} and {g.shape}")
    return project_unchecked(v_ref, lb, ub, G, g, block, float(tol), int(max_iter), float(slack_weight))


def project_unchecked(v_ref, lb, ub, G, g, block=None, tol=1e-10, max_iter=50, slack_weight=1e8) -> ProjectionResult:
    """:func:`project` without the input checks, for callers that guarantee them
    (:class:`~safety.filter.SafetyFilter` validates ``v_ref`` and owns the box): float64
    C-contiguous ``(6,)`` vectors, ``lb < ub``, ``G (k, 6)`` / ``g (k,)`` or None."""
    if G is None or G.shape[0] == 0:
        G, g = _NO_G, _NO_g
    else:  # (a no-op for the filter's arrays; another layout would compile a second version)
        G = np.ascontiguousarray(G, dtype=np.float64)
        g = np.ascontiguousarray(g, dtype=np.float64)
    data = _NO_BLOCK if block is None else block.kernel_data
    V, feasible, slack, iters, kkt, viol, mult, box = _kernels.project(
        v_ref, lb, ub, G, g, *data, float(tol), int(max_iter), float(slack_weight)
    )
    return ProjectionResult(V, bool(feasible), float(slack), int(iters), float(kkt), float(viol), mult, box)


def warmup() -> None:
    """Compile (or load from the on-disk cache) the solver kernels now.

    Call it in a parent process before starting worker processes, so that the workers load
    the cached machine code instead of all compiling it at once. One projection compiles
    every path: the kernels are specialised on argument types only, and every block kind
    and the linear-only case share the same types.
    """
    project(np.ones(6), -np.ones(6), np.ones(6), np.array([[1.0, 0, 0, 0, 0, 0]]), np.array([-2.0]))
    solve_qp(np.eye(2), np.zeros(2), np.eye(2), -np.ones(2))


def _vec6(name: str, x) -> np.ndarray:
    x = np.ascontiguousarray(x, dtype=np.float64)
    if x.shape != (6,) or not np.isfinite(x).all():
        raise ValueError(f"{name} must be 6 finite numbers, got {x!r}")
    return x


_NO_GUESS = np.zeros(1, dtype=np.int64)
_NO_G = np.zeros((0, 6))
_NO_g = np.zeros(0)
_NO_BLOCK = (
    -1, np.zeros((0, 6, 6)), np.zeros((0, 6)), np.zeros(0), np.zeros((0, 1, 1, 6)), np.zeros((0, 1, 1)),
    np.zeros((0, 1)), 0.0, 0.0,
)
