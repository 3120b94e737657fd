"""Capsules (segments swept by a ball) and their distance to spheres. Pure numpy.

The arm's links and the camera body are modelled as capsules: the set of points within
``r`` of the segment ``[a, b]``. The surface distance of a capsule to a sphere of centre
``c`` and radius ``R`` is ``d - r - R`` with ``d`` the distance of ``c`` to the segment.

Closest point (:func:`segment_point_closest`). With ``u = b - a`` the point
``p(t) = a + t u`` is closest to ``c`` at the minimiser of the convex quadratic
``||c - a - t u||^2`` over ``t in [0, 1]``: ``t* = clip((c - a) . u / (u . u), 0, 1)``.
A degenerate segment (``a == b``) is a point: ``t* = 0``.

Derivative (Danskin). ``d(q) = min_t ||c - p(t)||`` is the minimum over a fixed set
(``t in [0, 1]``) of a function that is smooth in the moving points, so wherever the
minimiser is unique and ``d > 0``,

.. math::

    \\dot d = n \\cdot \\bigl(\\dot c - ((1 - t^*) \\dot a + t^* \\dot b)\\bigr),
    \\qquad n = (c - p) / d,

with ``t*`` held fixed: the term through ``dt*/dq`` vanishes, either because the interior
optimum makes ``n . u = 0`` (first-order condition), or because ``t*`` sits at a bound
``0``/``1`` and stays there to first order (when ``(c - a) . u / (u . u)`` is strictly
outside ``[0, 1]``). At the switch points themselves the one-sided derivatives still agree
(both formulas give ``n . (c_dot - a_dot)`` at ``t* = 0``), so ``d`` is ``C^1`` in the
endpoints wherever ``d > 0``. ``tests/test_capsule.py`` checks the formula against central
differences in the interior and at both clamped ends.
"""

from __future__ import annotations

import numpy as np


def _as_points(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim == 0 or a.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {x!r}")
    return a


def segment_point_closest(a, b, c) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest point of the segment ``[a, b]`` to the point ``c``.

    Args:
        a, b: ``(..., 3)`` segment endpoints.
        c: ``(..., 3)`` query points; all three broadcast against each other.

    Returns:
        ``(t, p, d)``: ``t (...)`` in ``[0, 1]`` with ``p = a + t (b - a)`` the closest
        point ``(..., 3)``, and ``d = ||c - p|| (...)``. Scalars (0-d arrays) for single
        points.

    Raises:
        ValueError: for an input that is not ``(..., 3)`` or not finite (named).
    """
    a, b, c = _as_points(a, "a"), _as_points(b, "b"), _as_points(c, "c")
    return closest_unchecked(a, b, c)


def closest_unchecked(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`segment_point_closest` without the input checks (float arrays ``(..., 3)``, finite)."""
    u = b - a
    w = c - a
    uu = (u * u).sum(axis=-1)
    wu = (w * u).sum(axis=-1)
    pos = uu > 0.0
    t = np.where(pos, wu / np.where(pos, uu, 1.0), 0.0)
    t = np.minimum(np.maximum(t, 0.0), 1.0)
    p = a + t[..., None] * u
    diff = c - p
    d = np.sqrt((diff * diff).sum(axis=-1))
    return t, p, d


def capsule_sphere_distance(a, b, r_capsule, c, r_sphere):
    """Surface distance ``||c - p|| - r_capsule - r_sphere`` of a capsule and a sphere.

    Negative means penetration (by that depth). Broadcasts like
    :func:`segment_point_closest`; a ``float`` for single inputs.

    Raises:
        ValueError: for bad shapes, non-finite values or a negative radius (named).
    """
    rc, rs = np.asarray(r_capsule, dtype=float), np.asarray(r_sphere, dtype=float)
    for name, r in (("r_capsule", rc), ("r_sphere", rs)):
        if not np.all(np.isfinite(r)) or np.any(r < 0):
            raise ValueError(f"{name} must be finite and >= 0, got {r!r}")
    _, _, d = segment_point_closest(a, b, c)
    out = d - rc - rs
    return float(out) if np.ndim(out) == 0 else out


def capsule_sphere_distance_rate(a, b, c, a_dot, b_dot, c_dot):
    """``d/dt`` of the segment-point distance by Danskin's formula (see the module docstring).

    ``n . (c_dot - ((1 - t) a_dot + t b_dot))`` with ``t`` the minimiser held fixed and
    ``n = (c - p) / d``; zero where ``d = 0`` (the distance has no derivative there).
    Same broadcasting as :func:`segment_point_closest`.
    """
    t, p, d = segment_point_closest(a, b, c)
    n = (np.asarray(c, float) - p) / np.where(d > 0, d, 1.0)[..., None]
    t_ = t[..., None]
    rel = np.asarray(c_dot, float) - ((1.0 - t_) * np.asarray(a_dot, float) + t_ * np.asarray(b_dot, float))
    rate = np.einsum("...i,...i->...", n, rel)
    return np.where(d > 0, rate, 0.0)
