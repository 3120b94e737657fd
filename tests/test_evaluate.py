"""evaluate.py and agents.evaluation: the summary, the run folder and the command line."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.evaluation import SUMMARY_KEYS, EvalConfig, summarize

ROOT = Path(__file__).resolve().parents[1]


def _row(i, steps, success, occ, inter=0, infeas=0, err=3.0, sts=""):
    return {"episode": i, "steps": steps, "success": success, "steps_to_success": sts, "any_occlusion": occ > 0,
            "occluded_steps": occ, "out_of_view": False, "interventions": inter, "infeasible_steps": infeas,
            "final_error_px": err}


def test_summarize_on_a_hand_made_case():
    rows = [_row(0, 10, True, 0, inter=5, sts=8), _row(1, 30, False, 3, inter=1, infeas=2, err=9.0)]
    extras = [{"dis": np.array([5.0, 1.0]), "controller_times": np.array([1e-4]), "filter_times": np.array([2e-5])},
              {"dis": np.array([-2.0, 4.0]), "controller_times": np.array([3e-4]), "filter_times": np.array([4e-5])}]
    s = summarize(rows, extras)
    assert s["episodes"] == 2 and s["success_rate"] == 0.5
    assert s["occlusion_episodes"] == 1 and s["occluded_step_fraction"] == pytest.approx(3 / 40)
    assert s["min_distance_px_min"] == -2.0
    assert s["min_distance_px_mean"] == pytest.approx(2.0) and s["min_distance_px_var"] == pytest.approx(7.5)
    assert s["intervention_rate"] == pytest.approx(6 / 40) and s["infeasible_steps"] == 2
    assert s["steps_to_success_mean"] == 8 and s["final_error_px_mean"] == 6.0
    assert s["filter_time_us_median"] == pytest.approx(30.0) and s["controller_time_us_median"] == pytest.approx(200.0)
    # numpy's linear interpolation between the two pooled solve times: 20 + 0.99 * (40 - 20) us
    assert s["filter_time_us_p99"] == pytest.approx(39.8)


def test_summary_p99_and_stalled_steps_pool_every_step():
    rows = [{**_row(0, 100, True, 0), "stalled_steps": 4}, {**_row(1, 100, False, 0), "stalled_steps": 6}]
    times = np.arange(1, 201) * 1e-6  # 1..200 us over the two episodes' 200 steps
    extras = [{"dis": np.zeros(0), "controller_times": times[:100], "filter_times": times[:100]},
              {"dis": np.zeros(0), "controller_times": times[100:], "filter_times": times[100:]}]
    s = summarize(rows, extras)
    assert s["stalled_steps"] == 10 and s["stalled_step_fraction"] == pytest.approx(10 / 200)
    assert s["filter_time_us_p99"] == pytest.approx(np.percentile(np.arange(1, 201), 99))
    assert s["filter_time_us_median"] == pytest.approx(100.5)
    assert summarize(rows, [{**e, "filter_times": np.zeros(0)} for e in extras])["filter_time_us_p99"] is None


def test_eval_config_validation():
    with pytest.raises(ValueError, match="controller"):
        EvalConfig(controller="lqr")
    with pytest.raises(ValueError, match="shield"):
        EvalConfig(shield="magic")
    with pytest.raises(ValueError, match="episodes"):
        EvalConfig(episodes=0)
    with pytest.raises(ValueError, match="unknown EvalConfig key"):
        EvalConfig.from_dict({"episode": 3})
    EvalConfig.from_yaml(ROOT / "configs/eval/default.yaml")
    with pytest.raises(ValueError, match="env_id = 'OcclusionIBVS-v9'.*OcclusionIBVS-v0"):
        EvalConfig(env_id="OcclusionIBVS-v9")


@pytest.mark.parametrize("path", sorted((ROOT / "configs/eval").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_eval_config_loads(path):
    """Each committed eval YAML (the commands of README and docs/RESULTS.md) is a valid EvalConfig."""
    assert EvalConfig.from_yaml(path).episodes >= 1


def test_make_env_builds_the_configs_scene(monkeypatch):
    import gymnasium as gym

    from agents.evaluation import make_env, scene_ids

    made = []
    real = gym.make
    monkeypatch.setattr(gym, "make", lambda env_id, **kw: made.append(env_id) or real(env_id, **kw))
    for env_id in scene_ids():
        env = make_env(EvalConfig(env_id=env_id, env_config=None, shield="none"))
        env.close()
    assert made == list(scene_ids()) and "OcclusionIBVS-v0" in made


def _run(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "evaluate.py", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600)


def test_evaluate_subprocess_writes_every_summary_key(tmp_path):
    out = tmp_path / "run"
    r = _run("--episodes", "2", "--controller", "ibvs", "--shield", "prcbc", "--workers", "1",
             "--max-steps", "120", "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    missing = [k for k in SUMMARY_KEYS if k not in summary]
    assert not missing, missing
    assert summary["episodes"] == 2 and summary["config"]["shield"] == "prcbc"
    lines = (out / "episodes.csv").read_text().strip().splitlines()
    assert len(lines) == 3
    for name in ("trajectories.png", "min_distance.png", "feature_error.png", "config.yaml", "command.txt"):
        assert (out / name).is_file(), name
    assert math.isfinite(summary["filter_time_us_median"])


def test_bad_controller_exits_nonzero_with_one_line_message(tmp_path):
    r = _run("--controller", "lqr", "--episodes", "1", "--out", str(tmp_path / "x"))
    assert r.returncode != 0
    assert "controller" in r.stderr and "lqr" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_bad_shield_and_missing_config_exit_nonzero(tmp_path):
    r = _run("--shield", "bogus", "--out", str(tmp_path / "x"))
    assert r.returncode != 0 and "shield" in r.stderr
    r = _run("--config", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "x"))
    assert r.returncode != 0 and "does not exist" in r.stderr


@pytest.mark.parametrize("args, words", [
    (("--quick",), ("--quick", "--suite")),
    (("--backend", "ray"), ("--backend", "--suite")),
    (("--suite", "benchmark", "--address", "auto"), ("--address", "--backend ray")),
    (("--suite", "paper", "--quick"), ("paper", "quick")),
    (("--suite", "benchmark", "--resume", "--overwrite"), ("--resume", "--overwrite")),
    (("--suite", "benchmark", "--backend", "spark"), ("spark", "local", "ray")),
    (("--suite", "nope"), ("nope", "benchmark")),
    (("--scenes", "v0"), ("--scenes", "--suite")),
    (("--suite", "benchmark", "--scenes", "v0"), ("benchmark", "scenes")),
    (("--suite", "arm", "--scenes", "v0,Nowhere"), ("Nowhere", "Block", "OcclusionIBVS-Arm-v0")),
])
def test_suite_flags_are_checked_before_anything_runs(tmp_path, capsys, args, words):
    import evaluate

    out = tmp_path / "x"
    assert evaluate.main([*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and all(w in err for w in words), err
    assert not out.exists()


def test_resume_refuses_a_folder_that_is_not_a_run_folder(tmp_path, capsys):
    import evaluate

    (tmp_path / "notes.txt").write_text("mine")
    assert evaluate.main(["--suite", "benchmark", "--resume", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--resume" in err and "command.txt" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
