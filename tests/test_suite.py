"""The paper configs and the suite runner."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.evaluation import EvalConfig, fmt, run_evaluation
from agents.suite import PAPER_RUNS, TABLE_KEYS, paper_claims, paper_configs

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", PAPER_RUNS)
def test_each_paper_config_loads_and_runs_one_short_episode(name, tmp_path):
    cfg = EvalConfig.from_yaml(ROOT / "configs" / "paper" / f"{name}.yaml", episodes=1, workers=1, max_steps=15)
    summary = run_evaluation(cfg, tmp_path, progress=False, plots=False)
    assert summary["episodes"] == 1 and summary["total_steps"] == 15


def test_fifty_trial_config_is_five_starts_by_ten_seeds():
    cfg = [c for c in paper_configs() if c.name == "prcbc_50_trials"][0]
    assert cfg.episodes == 50 and len(cfg.reset_options) == 5
    assert cfg.shield_params["confidence"] == 0.9
    starts = [tuple(cfg.reset_options[i % 5]["obstacle_start"]) for i in range(50)]
    assert all(starts.count(s) == 10 for s in set(starts))


def test_claims_logic_on_synthetic_results():
    results = {"cbc_no_noise": {"occlusion_episodes": 0, "success_rate": 1.0, "steps_to_success_mean": 200},
               "cbc_noise": {"occlusion_episodes": 0, "episodes": 10},
               "no_shield_noise": {"occlusion_episodes": 9, "episodes": 10}}
    claims = {c["claim"]: c["reproduced"] for c in paper_claims(results)}
    assert claims["CBC without noise never occludes"] is True
    assert claims["CBC with noise gets occluded"] is False
    assert claims["Without a shield the scene provokes occlusion"] is True
    assert not any("PrCBC" in c for c in claims)  # runs that did not run are not judged


def test_suite_subprocess_writes_results(tmp_path):
    r = subprocess.run([sys.executable, "evaluate.py", "--suite", "paper", "--episodes", "1", "--max-steps", "10",
                        "--workers", "1", "--out", str(tmp_path), "--no-progress"], cwd=ROOT, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads((tmp_path / "paper_results.json").read_text())
    assert set(doc["results"]) == set(PAPER_RUNS)
    for run in PAPER_RUNS:  # each row is that run's own summary
        summary = json.loads((tmp_path / run / "summary.json").read_text())
        assert summary["episodes"] == 1 and summary["total_steps"] == 10
        assert {k: summary[k] for k in TABLE_KEYS} == doc["results"][run]
    # the Markdown file holds the same numbers: one row per run in PAPER_RUNS order, one column per
    # TABLE_KEYS entry, then one row per claim with its verdict
    rows = [[c.strip() for c in line.strip().strip("|").split("|")]
            for line in (tmp_path / "paper_results.md").read_text().splitlines() if line.startswith("| ")]
    assert rows[0] == ["run", *TABLE_KEYS]
    runs = rows[1 : 1 + len(PAPER_RUNS)]
    assert [r[0] for r in runs] == list(PAPER_RUNS)
    for r in runs:
        assert r[1:] == [fmt(doc["results"][r[0]][k]) for k in TABLE_KEYS], r[0]
    claims = rows[1 + len(PAPER_RUNS):]
    assert claims[0] == ["paper claim", "run", "measured", "reproduced"]
    assert [(c[0], c[1], c[3]) for c in claims[1:]] == [
        (c["claim"], c["run"], "yes" if c["reproduced"] else "NO") for c in doc["claims"]]
    assert doc["claims"]
    assert (tmp_path / "trials_50.png").is_file()


def test_calibration_points_on_a_synthetic_case_with_known_answer():
    """Hand-made results: the extracted curve must be exactly the numbers put in."""
    from agents.suite import STUDY_SIGMAS, calibration_points

    results = {f"calib_prcbc_s{s}": {"certificate_violation_rate_active": round(1 - s, 6),
                                     "occlusion_episodes": i, "episodes": 50}
               for i, s in enumerate(STUDY_SIGMAS)}
    sig, viol, occ = calibration_points(results, "prcbc")
    assert sig == list(STUDY_SIGMAS)
    assert viol == [round(1 - s, 6) for s in STUDY_SIGMAS]
    assert occ == [i / 50 for i in range(len(STUDY_SIGMAS))]
    assert calibration_points(results, "prcbc_robust") == ([], [], [])


def test_true_certificate_violation_is_counted_on_a_known_case():
    """A twist pushing the feature into the obstacle violates the certificate at the true state."""
    from types import SimpleNamespace

    from agents.evaluation import true_certificate_rows

    obs = {"obstacle_depth": np.array([0.3]), "obstacle_radius": np.array([0.025 / 0.3]),
           "feature_depths": np.full(4, 0.5)}
    info = {"true_features": np.array([0.2, 0.0, 0.3, 0.1, -0.3, 0.2, -0.2, -0.3]),
            "true_obstacle_center": (0.0, 0.0)}
    filt = SimpleNamespace(gamma=1.0, radius_model="disc", obstacle_drift=False)
    G, g = true_certificate_rows(None, obs, info, filt)
    assert np.all(G @ np.zeros(6) >= g)  # standing still is safe: every h_i > 0
    # translating the camera so that the obstacle (closer) sweeps onto feature 1 fast
    V = np.array([-0.5, 0, 0, 0, 0, 0])
    assert (G @ V < g).sum() >= 1
