"""Monte Carlo check of the PrCBC derivations (docs/DESIGN.md §3, "Known weakness").

For each random *measured* state ``s_hat`` we take twists the filter certifies (its outputs
for a random reference and for far-away references, i.e. points on the boundary of the
certified set with large speed), draw thousands of noise vectors ``w`` and evaluate the
exact CBC at the true state ``s_hat - w``. The per-feature success frequency must be at
least ``sigma``:

* paper / tight with ``L`` held at the estimate (the assumption they are derived under);
* robust with ``L`` at the sampled true state (the physical truth).

The worst cases are printed (``pytest -s``) and put in the assertion messages. The paper's
bound with ``L`` at the true state is only measured: it can fall below ``sigma``. Plain CBC
is the negative control that shows the test can fail.
"""

from __future__ import annotations

import numpy as np
import pytest

from safety import SafetyFilter
from safety.testing import (
    DEFAULT_NOISE_STD,
    monte_carlo_success,
    probe_twists,
    random_multi_state,
    random_state,
    true_cbc_values,
)

SIGMA = 0.9
VMAX = np.array([0.5, 0.5, 0.5, 1.0, 1.0, 1.0])


def _worst(mode, gamma, n_states, draws, seed, interaction_at):
    rng = np.random.default_rng(seed)
    filt = SafetyFilter(mode=mode, confidence=SIGMA, gamma=gamma, noise_std=DEFAULT_NOISE_STD, v_max=VMAX)
    worst = 1.0
    n_twists = 0
    for _ in range(n_states):
        st = random_state(rng)
        for V in probe_twists(filt, st, rng):
            p = monte_carlo_success(st, V, DEFAULT_NOISE_STD, gamma, draws, rng, interaction_at).min()
            worst = min(worst, float(p))
            n_twists += 1
    return worst, n_twists


CASES = [
    # mode, interaction_at, must hold
    ("prcbc", "estimate", True),
    ("prcbc_tight", "estimate", True),
    ("prcbc_robust", "true", True),
]


@pytest.mark.parametrize("gamma", [0.5, 2.0])
@pytest.mark.parametrize("mode, at, _", CASES)
def test_certified_twists_hold_with_probability_sigma(mode, at, _, gamma):
    worst, n = _worst(mode, gamma, n_states=200, draws=2000, seed=1, interaction_at=at)
    print(f"\n{mode} gamma={gamma} L at {at}: worst per-feature success {worst:.4f} over {n} twists")
    assert n >= 300, f"only {n} certified twists"
    assert worst >= SIGMA, f"{mode} (gamma={gamma}, L at {at}): worst success {worst:.4f} < {SIGMA} over {n} twists"


def _paired(mode, gamma, n_states, draws, seed):
    """Per certified twist, the worst per-feature success with L at the true state and with
    L at the estimate, from the *same* noise draws: ``(p_true (n,), p_est (n,))``."""
    rng = np.random.default_rng(seed)
    filt = SafetyFilter(mode=mode, confidence=SIGMA, gamma=gamma, noise_std=DEFAULT_NOISE_STD, v_max=VMAX)
    p_true, p_est = [], []
    for _ in range(n_states):
        st = random_state(rng)
        for V in probe_twists(filt, st, rng):
            w_i = rng.normal(0.0, DEFAULT_NOISE_STD, size=(draws, st.num_features, 2))
            w_o = rng.normal(0.0, DEFAULT_NOISE_STD, size=(draws, 2))
            p_true.append((true_cbc_values(st, V, w_i, w_o, gamma, "true") >= 0).mean(0).min())
            p_est.append((true_cbc_values(st, V, w_i, w_o, gamma, "estimate") >= 0).mean(0).min())
    return np.array(p_true), np.array(p_est)


@pytest.mark.parametrize("gamma", [0.5, 2.0])
def test_paper_bound_with_true_interaction_matrix_is_measured(gamma):
    """The weakness docs/DESIGN.md reports: with L at the true state the paper's bound can fail.

    On the same twists and noise draws, each bound holds with probability >= sigma under
    its own assumption (L at the estimate), so a shortfall with L at the truth is the error
    of L alone. The exact robust set over the difference disc ("tight") has no slack for
    that error and breaks at both gains (measured: 0.50 at gamma 0.5, 0.69 at 2); the
    paper's looser set breaks at gamma 0.5 (measured 0.52). The robust mode, certified with
    L at the truth, is the fix (``CASES`` above).
    """
    for mode in ("prcbc", "prcbc_tight"):
        p_true, p_est = _paired(mode, gamma, n_states=120, draws=2000, seed=1)
        k = int(np.argmin(p_true))
        print(f"\n{mode} gamma={gamma}: worst with L at truth {p_true[k]:.4f} (at the estimate {p_est[k]:.4f}), "
              f"worst at the estimate {p_est.min():.4f}, {len(p_true)} twists")
        assert len(p_true) >= 200, f"only {len(p_true)} certified twists"
        assert p_est.min() >= SIGMA, f"{mode}: the bound fails under its own assumption: {p_est.min():.4f}"
        if mode == "prcbc_tight" or gamma == 0.5:
            assert p_true[k] < SIGMA, (f"{mode} gamma={gamma}: expected the L error to break the bound, "
                                       f"worst {p_true[k]:.4f}")
            assert p_est[k] >= SIGMA  # the same twist is safe when L is exact: the error of L did it


def test_plain_cbc_under_noise_fails_the_check():
    """Negative control: the exact-measurement CBC applied to noisy measurements."""
    worst, n = _worst("cbc", 2.0, n_states=100, draws=1000, seed=2, interaction_at="estimate")
    print(f"\nplain CBC under noise: worst {worst:.4f}")
    assert worst < SIGMA


@pytest.mark.slow
@pytest.mark.parametrize("gamma", [0.5, 1.0, 2.0, 5.0])
@pytest.mark.parametrize("mode, at, _", CASES)
def test_certified_twists_hold_with_probability_sigma_large(mode, at, _, gamma):
    worst, n = _worst(mode, gamma, n_states=1000, draws=10000, seed=3, interaction_at=at)
    print(f"\n[slow] {mode} gamma={gamma} L at {at}: worst {worst:.4f} over {n} twists")
    assert worst >= SIGMA, f"{mode} (gamma={gamma}, L at {at}): worst success {worst:.4f} < {SIGMA}"


# ----------------------------------------------------------------------------- M obstacles


def _multi(mode, gamma, n_states, draws, seed, interaction_at, confidence=SIGMA, m=4, M=3):
    """Certified twists of ``M``-obstacle states: ``(worst per-pair success, joint success
    per twist (n,))``; every obstacle centre has its own independent noise. The joint
    success is the fraction of draws for which *all* ``M m`` pair certificates hold."""
    rng = np.random.default_rng(seed)
    filt = SafetyFilter(mode=mode, confidence=confidence, gamma=gamma, noise_std=DEFAULT_NOISE_STD, v_max=VMAX)
    worst, joint = 1.0, []
    for _ in range(n_states):
        st = random_multi_state(rng, num_features=m, num_obstacles=M)
        for V in probe_twists(filt, st, rng):
            w_i = rng.normal(0.0, DEFAULT_NOISE_STD, size=(draws, m, 2))
            w_o = rng.normal(0.0, DEFAULT_NOISE_STD, size=(draws, M, 2))
            ok = true_cbc_values(st, V, w_i, w_o, gamma, interaction_at) >= 0.0  # (draws, M m)
            worst = min(worst, float(ok.mean(0).min()))
            joint.append(ok.all(1).mean())
    return worst, np.array(joint)


@pytest.mark.parametrize("gamma", [0.5, 2.0])
def test_robust_certificate_holds_per_pair_with_three_obstacles(gamma):
    """prcbc_robust with M = 3 spheres and m = 4 features (P = 12 pairs), L at the true state:
    every pair's certificate holds with probability >= sigma. The joint rate (all 12 at
    once) is only reported: the union bound promises no more than 1 - P (1 - sigma) = -0.2
    here, i.e. nothing."""
    worst, joint = _multi("prcbc_robust", gamma, n_states=50, draws=2000, seed=11, interaction_at="true")
    print(f"\nprcbc_robust M=3 m=4 gamma={gamma}: worst per-pair {worst:.4f}, joint min {joint.min():.4f} "
          f"median {np.median(joint):.4f} over {joint.size} twists")
    assert joint.size >= 60, f"only {joint.size} certified twists"
    assert worst >= SIGMA, f"worst per-pair success {worst:.4f} < {SIGMA}"


def test_union_bound_confidence_gives_the_joint_probability():
    """With the per-pair confidence ``1 - (1 - sigma) / P`` (the union bound, P = 12 pairs)
    every certified twist keeps all 12 pairs safe together with probability >= sigma."""
    P = 12
    worst, joint = _multi("prcbc_robust", 2.0, n_states=40, draws=2000, seed=12, interaction_at="true",
                          confidence=1.0 - (1.0 - SIGMA) / P)
    print(f"\nunion-bound confidence {1 - (1 - SIGMA) / P:.4f}: joint min {joint.min():.4f} over {joint.size} twists, "
          f"worst per-pair {worst:.4f}")
    assert joint.size >= 30, f"only {joint.size} certified twists"
    assert joint.min() >= SIGMA, f"joint success {joint.min():.4f} < {SIGMA}"


def test_plain_cbc_with_three_obstacles_fails_the_check():
    """Negative control for the M-obstacle Monte Carlo: the exact-measurement CBC under noise."""
    worst, joint = _multi("cbc", 2.0, n_states=40, draws=1000, seed=13, interaction_at="estimate")
    print(f"\nplain CBC M=3: worst per-pair {worst:.4f}, joint min {joint.min():.4f}")
    assert worst < SIGMA


@pytest.mark.slow
@pytest.mark.parametrize("gamma", [0.5, 2.0, 5.0])
def test_robust_certificate_holds_per_pair_with_three_obstacles_large(gamma):
    worst, joint = _multi("prcbc_robust", gamma, n_states=400, draws=10000, seed=14, interaction_at="true", m=9)
    print(f"\n[slow] prcbc_robust M=3 m=9 gamma={gamma}: worst per-pair {worst:.4f}, joint min {joint.min():.4f} "
          f"median {np.median(joint):.4f} over {joint.size} twists")
    assert worst >= SIGMA, f"worst per-pair success {worst:.4f} < {SIGMA}"
