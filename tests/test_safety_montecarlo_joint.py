"""Monte Carlo of the probabilistic modes in joint space (mirrors tests/test_safety_montecarlo.py).

The certificates are imposed on ``V = J_cam qd`` (safety.joint), so each twist the
joint-space filter returns must satisfy the camera-space guarantee unchanged: for random
measured states, random PUMA poses (tests/_arm_fixtures.py, with spheres near the links so
the collision rows bind too) and random or far-away references, the executed twist
``J qd`` keeps the exact CBC at the true state with per-pair frequency ``>= sigma``. Plain
CBC is the negative control that shows the check can fail.
"""

from __future__ import annotations

import numpy as np
import pytest

from _arm_fixtures import make_arm, random_q, spheres_near_arm
from safety import SafetyFilter
from safety.testing import DEFAULT_NOISE_STD, monte_carlo_success, random_multi_state, random_state

SIGMA = 0.9
VMAX = np.array([0.25, 0.25, 0.25, 0.6, 0.6, 0.6])


def _joint_twists(filt, state, arm, rng, count=3):
    out = []
    for k in range(count):
        if k == 0:
            v_ref = rng.uniform(-1.0, 1.0, 6) * VMAX
        else:
            d = rng.normal(size=6)
            v_ref = 20.0 * VMAX * d / np.linalg.norm(d)
        res = filt.project_joint(state, arm, v_ref)
        if res.feasible:
            assert np.allclose(res.twist, arm.J_cam @ res.joint_rates, atol=1e-12)
            out.append(res.twist)
    return out


def _worst(mode, gamma, n_states, draws, seed, at, multi=False):
    rng = np.random.default_rng(seed)
    filt = SafetyFilter(mode=mode, confidence=SIGMA, gamma=gamma, noise_std=DEFAULT_NOISE_STD, v_max=VMAX,
                        space="joint")
    worst, n = 1.0, 0
    for _ in range(n_states):
        st = random_multi_state(rng, num_features=4, num_obstacles=3) if multi else random_state(rng)
        q = random_q(rng)
        arm = make_arm(q, *spheres_near_arm(rng, q, 2))
        for V in _joint_twists(filt, st, arm, rng):
            worst = min(worst, float(monte_carlo_success(st, V, DEFAULT_NOISE_STD, gamma, draws, rng, at).min()))
            n += 1
    return worst, n


CASES = [("prcbc", "estimate"), ("prcbc_tight", "estimate"), ("prcbc_robust", "true")]


@pytest.mark.parametrize("mode, at", CASES)
def test_joint_space_twists_hold_with_probability_sigma(mode, at):
    worst, n = _worst(mode, 2.0, n_states=60, draws=2000, seed=21, at=at)
    print(f"\njoint {mode} L at {at}: worst per-feature success {worst:.4f} over {n} twists")
    assert n >= 90, f"only {n} certified twists"
    assert worst >= SIGMA, f"joint-space {mode}: worst success {worst:.4f} < {SIGMA} over {n} twists"


def test_joint_space_robust_with_three_obstacles_holds_per_pair():
    worst, n = _worst("prcbc_robust", 2.0, n_states=25, draws=2000, seed=22, at="true", multi=True)
    print(f"\njoint prcbc_robust M=3: worst per-pair {worst:.4f} over {n} twists")
    assert n >= 30 and worst >= SIGMA


def test_joint_space_plain_cbc_under_noise_fails_the_check():
    worst, _ = _worst("cbc", 2.0, n_states=40, draws=1000, seed=23, at="estimate")
    print(f"\njoint plain CBC under noise: worst {worst:.4f}")
    assert worst < SIGMA


@pytest.mark.slow
@pytest.mark.parametrize("gamma", [0.5, 2.0, 5.0])
@pytest.mark.parametrize("mode, at", CASES)
def test_joint_space_twists_hold_with_probability_sigma_large(mode, at, gamma):
    worst, n = _worst(mode, gamma, n_states=400, draws=10000, seed=24, at=at)
    print(f"\n[slow] joint {mode} gamma={gamma} L at {at}: worst {worst:.4f} over {n} twists")
    assert worst >= SIGMA, f"joint-space {mode} (gamma={gamma}): worst success {worst:.4f} < {SIGMA}"
