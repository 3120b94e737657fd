"""The shield's noise parameter from data: split-conformal calibration of a detector's error.

The probabilistic modes assume Gaussian pixel noise of std ``s`` (``noise_std``, normalized)
and turn ``confidence = sigma`` into a radius (docs/DESIGN.md §3.2): ``prcbc_robust`` needs
``Pr(||w_i|| <= r1 and ||w_o|| <= r1) >= sigma`` for the feature's and the obstacle
centre's errors, ``prcbc_tight`` ``Pr(||w_i - w_o|| <= r) >= sigma``, ``prcbc``
``Pr(|w_i - w_o|_inf <= e) >= sigma``. A real detector's error is not Gaussian (see
docs/RESULTS.md, image features), so the radius that makes ``sigma`` true is taken from
data instead:

1. A calibration set of ``N`` measurements with known truth gives one *score* per (feature,
   obstacle) pair and image, the quantity the mode's event bounds: ``max(||w_i||, ||w_o|| +
   |dR_n|)`` for the robust mode (:func:`pair_scores`; the radius error ``dR_n`` is folded
   into the centre's: the true keep-out disc ``D(s_o, R_n)`` lies inside
   ``D(s_hat_o, R_hat_n + ||w_o|| + |dR_n|)``), ``||w_i - w_o|| + |dR_n|`` for the tight
   mode, ``max(|dx|, |dy|) + |dR_n|`` of the difference for ``prcbc``.
2. The split-conformal quantile (:func:`conformal_quantile`): the ``k``-th smallest score,
   ``k = ceil((N + 1) sigma)``. For a new score exchangeable with the calibration scores,
   ``Pr(score <= q) >= sigma`` (Vovk et al. 2005; Angelopoulos and Bates 2021, Thm. 1),
   with no assumption on the error's distribution; it is at most ``sigma + 1/(N + 1)``
   for continuous scores.
3. The noise parameter whose radius equals that quantile (:func:`calibrated_noise_std`).
   Each mode's radius is linear in ``noise_std``, so ``noise_std = q / radius(sigma, 1)``:
   with it, ``SafetyFilter(confidence=sigma, noise_std=...)`` uses exactly ``q``. It
   depends on ``sigma`` (a heavy tail needs a larger ``noise_std`` at ``0.99`` than at
   ``0.5``): calibrate per confidence.

The guarantee is marginal, over states drawn like the calibration set, and per pair and
step (as in docs/DESIGN.md §3.7); it assumes the calibration images are exchangeable with
the ones the shield sees, which the study's state distribution has to justify.
"""

from __future__ import annotations

import math

import numpy as np

from safety.barriers import confidence_halfwidth, disc_confidence_radius
from safety.exceptions import ConfigError, InputError

#: Modes :func:`calibrated_noise_std` calibrates, and the score each one needs.
CALIBRATED_MODES = ("prcbc_robust", "prcbc_tight", "prcbc")


def _confidence(confidence: float) -> float:
    try:
        c = float(confidence)
    except (TypeError, ValueError):
        c = float("nan")
    if not (0.0 < c < 1.0):
        raise ConfigError(f"confidence must be in (0, 1), got {confidence!r}")
    return c


def conformal_quantile(scores, confidence: float) -> float:
    """Split-conformal quantile: the ``ceil((N + 1) confidence)``-th smallest of ``N`` scores.

    Raises:
        InputError: for scores that are not a non-empty 1-D array of finite numbers
            ``>= 0``, or too few of them for the confidence (``k > N``: the bound would be
            infinite), naming ``N`` and the smallest ``N`` that works.
        ConfigError: for a confidence outside ``(0, 1)``.
    """
    c = _confidence(confidence)
    s = np.asarray(scores, dtype=float)
    if s.ndim != 1 or s.size == 0 or not np.isfinite(s).all() or (s < 0).any():
        raise InputError(f"scores must be a non-empty 1-D array of finite numbers >= 0, got shape {s.shape}")
    n = s.size
    k = math.ceil((n + 1) * c)
    if k > n:
        need = math.ceil(c / (1.0 - c))
        raise InputError(f"{n} calibration scores are too few for confidence {c}: the conformal quantile needs "
                         f"ceil((N + 1) {c}) <= N, i.e. N >= {need}")
    return float(np.partition(s, k - 1)[k - 1])


def pair_scores(feature_err, obstacle_err, radius_err=None, mode: str = "prcbc_robust") -> np.ndarray:
    """Scores of (feature, obstacle) error pairs for ``mode`` (module docstring, step 1).

    Args:
        feature_err: ``(N, 2)`` measured minus true feature position (normalized).
        obstacle_err: ``(N, 2)`` measured minus true obstacle centre, same images.
        radius_err: ``(N,)`` measured minus true ``R_n``, or ``None`` (exact radius).
        mode: one of :data:`CALIBRATED_MODES`.
    """
    if mode not in CALIBRATED_MODES:
        raise ConfigError(f"mode {mode!r} is not calibrated; expected one of {CALIBRATED_MODES}")
    wi = np.asarray(feature_err, dtype=float)
    wo = np.asarray(obstacle_err, dtype=float)
    if wi.ndim != 2 or wi.shape[1] != 2 or wo.shape != wi.shape:
        raise InputError(f"feature_err and obstacle_err must both be (N, 2), got {wi.shape} and {wo.shape}")
    dr = np.zeros(len(wi)) if radius_err is None else np.abs(np.asarray(radius_err, dtype=float).reshape(-1))
    if dr.shape != (len(wi),):
        raise InputError(f"radius_err must hold {len(wi)} entries, got {dr.shape}")
    if mode == "prcbc_robust":
        return np.maximum(np.linalg.norm(wi, axis=1), np.linalg.norm(wo, axis=1) + dr)
    d = wi - wo
    if mode == "prcbc_tight":
        return np.linalg.norm(d, axis=1) + dr
    return np.abs(d).max(axis=1) + dr


def unit_radius(mode: str, confidence: float) -> float:
    """The radius mode ``mode`` uses at ``confidence`` for ``noise_std = 1`` (as :class:`SafetyFilter` computes it)."""
    c = _confidence(confidence)
    if mode == "prcbc_robust":
        return disc_confidence_radius(math.sqrt(c), 1.0)
    if mode == "prcbc_tight":
        return disc_confidence_radius(c, math.sqrt(2.0))
    if mode == "prcbc":
        return confidence_halfwidth(c, math.sqrt(2.0))
    raise ConfigError(f"mode {mode!r} is not calibrated; expected one of {CALIBRATED_MODES}")


def calibrated_noise_std(scores, confidence: float, mode: str = "prcbc_robust") -> float:
    """``noise_std`` (normalized) whose ``mode`` radius at ``confidence`` is the conformal quantile of ``scores``."""
    return conformal_quantile(scores, confidence) / unit_radius(mode, confidence)


def gaussian_noise_std(feature_err) -> float:
    """The uncalibrated alternative: the per-axis RMS of ``(N, 2)`` errors, as a Gaussian ``s``."""
    w = np.asarray(feature_err, dtype=float)
    if w.ndim != 2 or w.shape[1] != 2 or not np.isfinite(w).all():
        raise InputError(f"feature_err must be a finite (N, 2) array, got shape {w.shape}")
    return float(np.sqrt((w**2).mean()))
