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


# ---------------------------------------------------------------------- the benchmark leaderboard
def _tiny_benchmark(out, **kw):
    from agents.benchmark import run_benchmark

    args = dict(episodes=1, max_steps=12, workers=1, progress=False, scenes=("OcclusionIBVS-v0",),
                controllers=("ibvs",), shields=("none", "prcbc_robust"))
    return run_benchmark(out, **{**args, **kw})


def test_benchmark_grid_is_every_controller_shield_and_scene():
    from agents.benchmark import BENCHMARK_CONTROLLERS, BENCHMARK_SHIELDS, benchmark_cells
    from agents.evaluation import load_yaml_overrides, scene_ids

    cells = benchmark_cells()
    assert len(cells) == len(scene_ids()) * len(BENCHMARK_CONTROLLERS) * len(BENCHMARK_SHIELDS) == len(
        {c.key for c in cells})
    assert {(c.scene, c.controller, c.shield) for c in cells} == {
        (s, c, sh) for s in scene_ids() for c in BENCHMARK_CONTROLLERS for sh in BENCHMARK_SHIELDS}
    assert set(BENCHMARK_CONTROLLERS) == {"ibvs", "mpc", "mpc_cbf", "ppo"}
    assert set(BENCHMARK_SHIELDS) == {"none", "cbc", "prcbc", "prcbc_tight", "prcbc_robust", "prcbc_paper"}
    for c in cells:  # same seeded episodes everywhere, the scene's own defaults, the cell's scene
        assert (c.config.episodes, c.config.seed, c.config.env_config, c.config.env_id) == (50, 0, None, c.scene)
    by = {(c.scene, c.controller, c.shield): c.config for c in cells}
    v0 = "OcclusionIBVS-v0"
    mpc_cbf = load_yaml_overrides(ROOT / "configs/eval/mpc_cbf_prcbc.yaml", "eval", {})
    assert by[(v0, "mpc_cbf", "none")].controller_params == mpc_cbf["controller_params"]
    assert by[(v0, "mpc_cbf", "none")].controller_params["occlusion_constraints"] is True
    assert by[(v0, "mpc", "none")].controller_params == {}
    assert by[(v0, "ppo", "none")].controller == "ppo:models/ppo_prcbc.zip"
    paper = by[(v0, "ibvs", "prcbc_paper")]
    assert paper.shield == "prcbc" and paper.shield_params == {"confidence": 0.9, "gamma": 3.0, "fov": False,
                                                              "radius_model": "disc", "obstacle_drift": False,
                                                              "metric": "twist"}  # the paper's objective too
    for sh in ("cbc", "prcbc", "prcbc_tight", "prcbc_robust"):  # the library's defaults: no parameter set
        assert by[(v0, "mpc", sh)].shield == sh and by[(v0, "mpc", sh)].shield_params == {}
    with pytest.raises(ValueError, match="magic"):
        benchmark_cells(shields=("magic",))


def test_shield_confidence_is_the_wrappers_default_unless_set():
    import inspect

    from agents.benchmark import shield_confidence
    from safety import PrCBCSafetyWrapper

    default = inspect.signature(PrCBCSafetyWrapper.__init__).parameters["confidence"].default
    assert shield_confidence(EvalConfig(shield="prcbc_robust")) == default
    assert shield_confidence(EvalConfig(shield="prcbc", shield_params={"confidence": 0.8})) == 0.8
    assert shield_confidence(EvalConfig(shield="cbc")) is None and shield_confidence(EvalConfig(shield="none")) is None


def test_ppo_cell_is_na_with_the_shapes_when_the_observation_differs(tmp_path):
    import shutil

    import yaml

    from agents.benchmark import cell_unavailable

    v0 = EvalConfig(controller="ppo:models/ppo_prcbc.zip", env_config=None, shield="none")
    assert cell_unavailable(v0) is None  # the shipped policy was trained on this scene's shapes
    assert cell_unavailable(EvalConfig(controller="mpc", env_config=None)) is None
    # a policy trained with 9 features: the same scene is now refused, naming the key and both shapes
    shutil.copy(ROOT / "models/ppo_prcbc.zip", tmp_path / "p.zip")
    meta = yaml.safe_load((ROOT / "models/ppo_prcbc_policy.yaml").read_text())
    space = meta["observation_space"]["spaces"]["features"]
    space.update(shape=[18], low=[-2.0] * 18, high=[2.0] * 18)
    (tmp_path / "p_policy.yaml").write_text(yaml.safe_dump(meta))
    reason = cell_unavailable(EvalConfig(controller=f"ppo:{tmp_path / 'p.zip'}", env_config=None, shield="none"))
    assert reason is not None and "features (8,) here vs (18,) trained" in reason
    assert "feature_depths" not in reason  # only the keys that differ


def test_benchmark_writes_a_leaderboard_of_its_cells(tmp_path, monkeypatch):
    import agents.benchmark as bm

    real = bm.cell_unavailable
    monkeypatch.setattr(bm, "cell_unavailable", lambda cfg, cache=None: "not this one" if cfg.shield == "none"
                        and cfg.controller == "mpc" else real(cfg, cache))
    doc = _tiny_benchmark(tmp_path, controllers=("ibvs", "mpc"))
    assert doc["complete"] and [(e["controller"], e["shield"], e["status"]) for e in doc["cells"]] == [
        ("ibvs", "none", "ok"), ("ibvs", "prcbc_robust", "ok"), ("mpc", "none", "n/a"), ("mpc", "prcbc_robust", "ok")]
    on_disk = json.loads((tmp_path / "leaderboard.json").read_text())
    assert on_disk["cells"][2]["reason"] == "not this one"
    for e in on_disk["cells"]:
        if e["status"] != "ok":
            assert e["metrics"] is None and not (tmp_path / e["folder"]).exists()
            continue
        summary = json.loads((tmp_path / e["folder"] / "summary.json").read_text())
        assert summary["total_steps"] == 12 and summary["config"]["env_id"] == "OcclusionIBVS-v0"
        assert e["metrics"] == {k: summary[k] for k in bm.CELL_KEYS}
        assert e["episode_wall_s_mean"] > 0
    assert on_disk["cells"][1]["sigma"] == 0.9 and on_disk["cells"][0]["sigma"] is None
    md = (tmp_path / "leaderboard.md").read_text()
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in md.splitlines() if line.startswith("| ")]
    assert rows[0][:4] == ["controller", "shield", "success (held)", "reached"]
    assert rows[3] == ["mpc", "none"] + ["n/a"] * (len(rows[0]) - 2)
    m = on_disk["cells"][1]["metrics"]
    assert rows[2][2] == f"{round(m['success_rate'])}/1" and rows[2][-3] == "0.1"
    assert rows[2][-1] == str(m["controller_fallbacks"])
    assert "* n/a: mpc + none: not this one" in md
    assert (tmp_path / "img" / "benchmark_OcclusionIBVS-v0.png").is_file()


def test_benchmark_resume_reruns_only_unfinished_cells(tmp_path):
    first = _tiny_benchmark(tmp_path)
    done = tmp_path / first["cells"][0]["folder"] / "episodes.csv"
    stamp = done.stat().st_mtime_ns
    broken = tmp_path / first["cells"][1]["folder"] / "summary.json"
    broken.write_text(broken.read_text().replace('"partial": false', '"partial": true'))
    again = _tiny_benchmark(tmp_path, resume=True)
    assert [e["resumed"] for e in again["cells"]] == [True, False]
    assert done.stat().st_mtime_ns == stamp  # read back, not run again
    untimed = [[{k: v for k, v in e["metrics"].items() if "time_us" not in k} for e in d["cells"]]
               for d in (first, again)]
    assert untimed[0] == untimed[1]  # seeded: the rerun cell gives the same numbers
    # another config (a longer episode) does not count as finished
    third = _tiny_benchmark(tmp_path, resume=True, max_steps=13)
    assert [e["resumed"] for e in third["cells"]] == [False, False]
    # nor does a folder run by another commit: refused before anything runs
    doc = json.loads((tmp_path / "leaderboard.json").read_text())
    assert doc["code_version"]["commit"]
    doc["code_version"]["commit"] = "0123456789abcdef"
    (tmp_path / "leaderboard.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="commit 0123456789ab"):
        _tiny_benchmark(tmp_path, resume=True, max_steps=13)


def test_benchmark_lists_a_cell_that_raised_and_goes_on(tmp_path, monkeypatch):
    import agents.benchmark as bm

    real = bm.run_evaluation

    def flaky(cfg, *a, **kw):
        if cfg.shield == "none":
            raise RuntimeError("solver exploded")
        return real(cfg, *a, **kw)

    monkeypatch.setattr(bm, "run_evaluation", flaky)
    doc = _tiny_benchmark(tmp_path)
    assert [(e["status"], e["reason"]) for e in doc["cells"]][0] == ("failed", "RuntimeError: solver exploded")
    assert doc["cells"][1]["status"] == "ok" and doc["complete"]
    assert "* failed: ibvs + none: RuntimeError: solver exploded" in (tmp_path / "leaderboard.md").read_text()


def _ray_and_pool_summaries(tmp_path):
    """The same tiny run on the local backend (in this process, the default ``workers: 1``)
    and on a local Ray instance whose two worker processes share the episodes."""
    import ray

    from agents.backends import LocalPool, RayBackend

    cfg = EvalConfig(episodes=3, seed=5, controller="ibvs", shield="prcbc_robust", env_config=None, max_steps=20,
                     workers=1, plot_episode=99)
    with LocalPool(1) as pool:
        run_evaluation(cfg, tmp_path / "pool", progress=False, plots=False, backend=pool)
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        with RayBackend() as backend:  # uses the session started above and leaves it running
            run_evaluation(cfg, tmp_path / "ray", progress=False, plots=False, backend=backend)
        assert ray.is_initialized()
    finally:
        ray.shutdown()
    return [(json.loads((tmp_path / k / "summary.json").read_text()),
             (tmp_path / k / "episodes.csv").read_text().splitlines()) for k in ("pool", "ray")]


def test_ray_backend_gives_the_local_pools_results(tmp_path):
    """Results must not depend on where episodes run: the pool's and Ray's files are equal but
    for the measured times (episode order included: seeds 5, 6, 7 give different rows)."""
    import csv

    timing = {"filter_time_us_median", "filter_time_us_p99", "controller_time_us_median", "wall_time_s"}
    (pool, pool_csv), (ray_, ray_csv) = _ray_and_pool_summaries(tmp_path)
    assert {k: v for k, v in pool.items() if k not in timing} == {k: v for k, v in ray_.items() if k not in timing}
    rows = [[{k: v for k, v in r.items() if k not in timing} for r in csv.DictReader(lines)]
            for lines in (pool_csv, ray_csv)]
    assert rows[0] == rows[1] and [r["seed"] for r in rows[0]] == ["5", "6", "7"]
    assert len({r["final_error_px"] for r in rows[0]}) == 3


def test_backend_settings_are_checked():
    from agents.backends import LocalPool, RayBackend, make_backend

    with pytest.raises(ValueError, match="backend 'spark'"):
        make_backend("spark")
    with pytest.raises(ValueError, match="--address"):
        make_backend("local", address="auto")
    with pytest.raises(ValueError, match="workers = 0"):
        LocalPool(0)
    with pytest.raises(ValueError, match="num_cpus = -1"):
        RayBackend(num_cpus=-1)
    assert isinstance(make_backend("ray"), RayBackend) and make_backend("local", workers=3).workers == 3


def test_suite_registry_runs_a_registered_suite(tmp_path):
    from agents import suite as s

    seen = {}

    def run(out_dir, **kw):
        seen.update(kw, out=out_dir)
        return {"ok": True}

    custom = s.Suite("unit_test_suite", run, lambda *a, **kw: [], "a test", ("backend",))
    try:
        s.register_suite(custom)
        assert "unit_test_suite" in s.suite_names() and s.get_suite("unit_test_suite") is custom
        with pytest.raises(ValueError, match="already registered"):
            s.register_suite(s.Suite("unit_test_suite", run, run))
        assert s.run_suite("unit_test_suite", tmp_path, episodes=3, backend="ray") == {"ok": True}
        assert seen["episodes"] == 3 and seen["backend"] == "ray" and seen["out"] == tmp_path
        with pytest.raises(ValueError, match=r"does not take \['quick'\]"):
            s.run_suite("unit_test_suite", tmp_path, quick=True)
    finally:
        s.SUITES.pop("unit_test_suite", None)
    with pytest.raises(ValueError, match="unknown suite 'nope'.*benchmark"):
        s.get_suite("nope")
    assert {"paper", "study", "benchmark"} <= set(s.suite_names())


def test_leaderboard_doc_is_written_from_the_json_alone(tmp_path):
    """A hand-made leaderboard: the page shows exactly its numbers, the n/a reason and the figure."""
    from agents.leaderboard import estimate_wall_time, main

    metrics = {"episodes": 50, "success_rate": 0.96, "reached_rate": 1.0, "occlusion_episodes": 2,
               "out_of_view_episodes": 0, "arm_collision_episodes": 1, "final_error_px_mean": 3.21,
               "time_in_goal_mean": 0.875,
               "stalled_steps": 7, "steps_to_success_mean": 123.4, "intervention_rate": 0.25, "infeasible_steps": 3,
               "certificate_violation_rate": 0.012, "certificate_violation_rate_active": 0.0456,
               "filter_time_us_median": 210.0, "filter_time_us_p99": 987.0, "controller_fallbacks": 4}
    doc = {"suite": "benchmark", "command": "python evaluate.py --suite benchmark --out X", "backend": "local",
           "workers": 2, "episodes_per_cell": 50, "max_steps": None, "seed": 0, "complete": True,
           "wall_time_s": 3000.0, "scenes": ["OcclusionIBVS-v0"], "controllers": ["mpc", "ppo"],
           "shields": ["prcbc_robust"], "cells": [
               {"scene": "OcclusionIBVS-v0", "controller": "mpc", "shield": "prcbc_robust", "status": "ok",
                "sigma": 0.9, "metrics": metrics, "episode_wall_s_mean": 1.5, "reason": None},
               {"scene": "OcclusionIBVS-v0", "controller": "ppo", "shield": "prcbc_robust", "status": "n/a",
                "sigma": 0.9, "metrics": None, "episode_wall_s_mean": None, "reason": "shapes differ"}]}
    src = tmp_path / "leaderboard.json"
    src.write_text(json.dumps(doc))
    page = tmp_path / "docs" / "BENCHMARK.md"
    page.parent.mkdir()
    assert main([str(src), "--doc", str(page)]) == 0
    text = page.read_text()
    assert "| mpc | prcbc_robust | 48/50 | 50/50 | 2/50 | 0/50 | 1/50 | 3.21 | 0.875 | 7 | 123 | 0.25 | 3 | " \
           "0.012 / 0.0456 | 0.1 | 210 / 987 | 4 |" in text
    assert "| ppo | prcbc_robust | n/a |" in text and "* n/a: ppo + prcbc_robust: shapes differ" in text
    assert "![held success against occlusion episodes, OcclusionIBVS-v0](img/benchmark_OcclusionIBVS-v0.png)" in text
    assert (tmp_path / "docs" / "img" / "benchmark_OcclusionIBVS-v0.png").is_file()
    assert "wall time 3000 s" in text and "Do not edit" not in text and "do not edit by hand" in text
    est = estimate_wall_time(doc)
    assert est["seconds"] == 1.5 * 50 / 2 and est["cells_measured"] == 1 and est["cells_not_run"] == 1
    assert "full grid (50 episodes per cell) on 2 cores: 1 min (1 cells measured; the 1 cells that did not run" in text
    assert main([str(tmp_path / "missing.json")]) == 2


def test_leaderboard_episode_count_matches_the_benchmark():
    from agents.benchmark import BENCHMARK_EPISODES
    from agents.leaderboard import FULL_EPISODES

    assert FULL_EPISODES == BENCHMARK_EPISODES


def test_local_pool_survives_jobs_that_raised():
    """A suite shares one pool over its runs: a run whose job raised must leave it usable
    (terminating a pool and starting another deadlocked after a few failed cells)."""
    import math

    from agents.backends import LocalPool

    got = []
    with LocalPool(2) as pool:
        workers = sorted(p.pid for p in pool._pool._pool)
        for _ in range(6):
            with pytest.raises(ValueError, match="math domain error") as err:
                pool.run(math.sqrt, [4.0, -1.0, 9.0, -4.0], got.append)
            assert "raised in a pool worker" in "".join(getattr(err.value, "__notes__", []))
        pool.run(math.sqrt, [16.0, 25.0], got.append)
        assert sorted(p.pid for p in pool._pool._pool) == workers  # the same workers throughout
    assert got == [2.0] * 6 + [4.0, 5.0]  # results before the failure are consumed, none after it


def test_benchmark_ctrl_c_keeps_the_finished_cells_for_resume(tmp_path, monkeypatch):
    import agents.benchmark as bm
    from agents.errors import RunInterrupted

    real = bm.run_evaluation

    def interrupted_on_second(cfg, *a, **kw):
        if cfg.shield != "none":
            raise RunInterrupted("Ctrl-C")
        return real(cfg, *a, **kw)

    monkeypatch.setattr(bm, "run_evaluation", interrupted_on_second)
    with pytest.raises(RunInterrupted, match="1 of 2 cells finished.*--resume"):
        _tiny_benchmark(tmp_path)
    doc = json.loads((tmp_path / "leaderboard.json").read_text())
    assert not doc["complete"] and [e["shield"] for e in doc["cells"]] == ["none"]
    assert "incomplete" in (tmp_path / "leaderboard.md").read_text()
    monkeypatch.setattr(bm, "run_evaluation", real)
    again = _tiny_benchmark(tmp_path, resume=True)
    assert again["complete"] and [e["resumed"] for e in again["cells"]] == [True, False]
