"""agents.evaluation records every controller fallback in episodes.csv and summary.json."""

import csv
import json

import pytest

from agents.base import FALLBACK_REASONS
from agents.evaluation import EPISODE_FIELDS, EvalConfig, controller_fallback_counts, run_evaluation


def _run(tmp_path, **params):
    cfg = EvalConfig(episodes=2, seed=0, controller="ibvs", controller_params=params, shield="none", workers=1,
                     max_steps=6, env_overrides={"noise_std_px": 0.0})
    summary = run_evaluation(cfg, tmp_path, progress=False, plots=False)
    with open(tmp_path / "episodes.csv") as fh:
        rows = list(csv.DictReader(fh))
    return summary, rows, json.loads((tmp_path / "summary.json").read_text())


def test_forced_fallbacks_are_counted_per_episode_and_summed(tmp_path):
    """``rcond = 2`` calls every interaction matrix singular (sigma_min / sigma_max < 1 always):
    each of the 6 steps of each episode takes the damped fallback, counted as singular_interaction."""
    summary, rows, written = _run(tmp_path, rcond=2.0)
    assert len(rows) == 2
    for row in rows:
        assert int(row["steps"]) == 6
        assert int(row["fallbacks"]) == 6 and int(row["fallback_singular_interaction"]) == 6
        assert all(int(row[f"fallback_{r}"]) == 0 for r in FALLBACK_REASONS if r != "singular_interaction")
    for s in (summary, written):
        assert s["controller_fallbacks"] == 12
        assert s["controller_fallback_counts"] == {r: (12 if r == "singular_interaction" else 0)
                                                   for r in FALLBACK_REASONS}


def test_no_fallback_records_zeros(tmp_path):
    summary, rows, _ = _run(tmp_path)
    assert all(int(row["fallbacks"]) == 0 for row in rows)
    assert summary["controller_fallbacks"] == 0
    assert set(summary["controller_fallback_counts"].values()) == {0}


def test_csv_has_one_column_per_reason():
    assert {f"fallback_{r}" for r in FALLBACK_REASONS} | {"fallbacks"} <= set(EPISODE_FIELDS)


def test_fallback_counts_include_a_residual_policys_base_and_refuse_unknown_reasons():
    from collections import Counter
    from types import SimpleNamespace

    base = SimpleNamespace(fallback_counts=Counter(bad_observation=2))
    policy = SimpleNamespace(residual_base=base)  # a PPO policy: no counters of its own
    assert controller_fallback_counts(policy)["bad_observation"] == 2
    assert sum(controller_fallback_counts(SimpleNamespace()).values()) == 0
    with pytest.raises(ValueError, match="compute_error"):
        controller_fallback_counts(SimpleNamespace(fallback_counts=Counter(compute_error=1)))
