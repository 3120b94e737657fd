"""safety.calibration: split-conformal quantiles and the noise parameter they give the shield."""

from __future__ import annotations

import math

import numpy as np
import pytest

from safety import SafetyFilter
from safety.calibration import (
    CALIBRATED_MODES,
    calibrated_noise_std,
    conformal_quantile,
    gaussian_noise_std,
    pair_scores,
)
from safety.exceptions import ConfigError, InputError


def test_conformal_quantile_is_the_right_order_statistic():
    s = np.arange(1.0, 20.0)   # N = 19
    assert conformal_quantile(s[::-1], 0.9) == 18.0   # ceil(20 * 0.9) = 18th smallest
    assert conformal_quantile(s, 0.5) == 10.0
    assert conformal_quantile(np.arange(1.0, 11.0), 0.85) == 10.0   # ceil(11 * 0.85) = 10, not ceil(10 * 0.85) = 9
    with pytest.raises(InputError, match="N >= 99"):
        conformal_quantile(s, 0.99)
    for bad in ([], [[1.0, 2.0]], [1.0, np.nan], [-1.0, 2.0]):
        with pytest.raises(InputError):
            conformal_quantile(bad, 0.5)
    with pytest.raises(ConfigError):
        conformal_quantile(s, 1.0)


@pytest.mark.parametrize("sigma", [0.5, 0.8, 0.9, 0.95, 0.99])
def test_conformal_coverage_holds_for_a_heavy_tailed_error_where_a_gaussian_fit_does_not(sigma):
    """Seeded Monte Carlo (400 calibration sets of N = 199, 2000 fresh draws each): coverage
    of the robust event is in [sigma - 0.01, sigma + 1/(N + 1) + 0.01]. Student-t (3 dof)
    errors: the Gaussian radius with the RMS as std under-covers at 0.99."""
    rng = np.random.default_rng(7)
    N, trials = 199, 400
    cover, gauss = [], []
    for _ in range(trials):
        wi, wo = rng.standard_t(3, (N, 2)), rng.standard_t(3, (N, 2))
        q = conformal_quantile(pair_scores(wi, wo), sigma)
        ti, to = rng.standard_t(3, (2000, 2)), rng.standard_t(3, (2000, 2))
        cover.append(np.mean(pair_scores(ti, to) <= q))
        s = gaussian_noise_std(np.vstack((wi, wo)))
        r1 = s * math.sqrt(-2 * math.log(1 - math.sqrt(sigma)))
        gauss.append(np.mean(pair_scores(ti, to) <= r1))
    assert sigma - 0.01 <= np.mean(cover) <= sigma + 1 / (N + 1) + 0.01
    if sigma == 0.99:
        assert np.mean(gauss) < 0.985


@pytest.mark.parametrize("mode", CALIBRATED_MODES)
@pytest.mark.parametrize("sigma", [0.5, 0.9, 0.99])
def test_calibrated_noise_std_makes_the_filter_use_the_quantile(mode, sigma):
    rng = np.random.default_rng(3)
    scores = pair_scores(rng.normal(0, 1e-3, (500, 2)), rng.laplace(0, 1e-3, (500, 2)), rng.normal(0, 1e-4, 500),
                         mode=mode)
    s = calibrated_noise_std(scores, sigma, mode)
    filt = SafetyFilter(mode=mode, confidence=sigma, noise_std=s)
    radius = {"prcbc_robust": filt.robust_radius, "prcbc_tight": filt.tight_radius, "prcbc": filt.halfwidth}[mode]
    assert radius == pytest.approx(conformal_quantile(scores, sigma), rel=1e-12)


def test_pair_scores_bound_each_modes_event():
    rng = np.random.default_rng(4)
    wi, wo, dr = rng.normal(size=(1000, 2)), rng.normal(size=(1000, 2)), rng.normal(size=1000)
    r = 1.3
    robust = pair_scores(wi, wo, dr) <= r
    both = (np.linalg.norm(wi, axis=1) <= r) & (np.linalg.norm(wo, axis=1) + np.abs(dr) <= r)
    np.testing.assert_array_equal(robust, both)
    d = wi - wo
    np.testing.assert_array_equal(pair_scores(wi, wo, None, "prcbc_tight") <= r, np.hypot(d[:, 0], d[:, 1]) <= r)
    box = (np.abs(d[:, 0]) + np.abs(dr) <= r) & (np.abs(d[:, 1]) + np.abs(dr) <= r)
    np.testing.assert_array_equal(pair_scores(wi, wo, dr, "prcbc") <= r, box)
    with pytest.raises(InputError):
        pair_scores(wi, wo[:5])
    with pytest.raises(ConfigError):
        pair_scores(wi, wo, mode="cbc")
