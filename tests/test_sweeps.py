"""The obstacle-speed sweep (agents/sweeps.py): configs, headline logic, end-to-end outputs."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

import agents.sweeps as sweeps
from agents.errors import ConfigError
from agents.evaluation import EvalConfig, make_env
from agents.sweeps import (
    SPEED_GRID,
    SPEED_SHIELDS,
    SWEEP_SHIELDS,
    refinement_speeds,
    run_speed_sweep,
    safe_speed,
    speed_config,
    speed_configs,
)

ROOT = Path(__file__).resolve().parents[1]


def cells(counts: dict[float, int]) -> list[dict]:
    return [{"speed": v, "occlusion_episodes": n} for v, n in counts.items()]


# ---------------------------------------------------------------------- configs
def test_grid_is_eleven_speeds_from_0_to_0_25():
    assert len(SPEED_GRID) == 11 and SPEED_GRID[0] == 0.0 and SPEED_GRID[-1] == 0.25
    assert np.allclose(np.diff(SPEED_GRID), 0.025)


@pytest.mark.parametrize("shield", list(SPEED_SHIELDS))
def test_cell_config_is_the_paper_config_with_only_the_speed_changed(shield):
    paper = EvalConfig.from_yaml(ROOT / "configs" / "paper" / f"{SPEED_SHIELDS[shield]}.yaml").to_dict()
    cfg = speed_config(shield, 0.125, episodes=20, workers=2).to_dict()
    assert cfg["env_overrides"] == {**paper["env_overrides"], "obstacle_speed": 0.125, "obstacle_speed_jitter": 0.0}
    assert (cfg["episodes"], cfg["seed"], cfg["workers"]) == (20, 0, 2)
    assert Path(cfg["env_config"]).resolve() == (ROOT / paper["env_config"]).resolve()
    same = {k for k in paper if k not in ("env_overrides", "episodes", "seed", "workers", "name", "env_config")}
    assert {k: cfg[k] for k in same} == {k: paper[k] for k in same}


def test_the_four_shields_are_paper_exact_and_drift_cone_with_and_without_noise():
    cfgs = {s: speed_config(s, 0.05) for s in SPEED_SHIELDS}
    for s in ("cbc_paper", "prcbc_paper"):
        p = cfgs[s].shield_params
        assert (p["radius_model"], p["obstacle_drift"], p["fov"]) == ("disc", False, False)
    for s in ("cbc_drift_cone", "prcbc_drift_cone"):
        p = cfgs[s].shield_params
        assert (p["radius_model"], p["obstacle_drift"]) == ("cone", True)
    for s in ("cbc_paper", "cbc_drift_cone"):
        assert cfgs[s].shield == "cbc" and cfgs[s].env_overrides["noise_std_px"] == 0.0
    for s in ("prcbc_paper", "prcbc_drift_cone"):
        assert cfgs[s].shield == "prcbc" and cfgs[s].shield_params["confidence"] == 0.8
        assert cfgs[s].env_overrides["noise_std_px"] == pytest.approx(math.sqrt(10.0))


def test_diagnostic_lines_change_one_thing_each_from_the_paper_exact_cbc():
    paper = speed_config("cbc_paper", 0.05)
    control = speed_config("none_no_noise", 0.05)
    assert control.shield == "none" and control.env_overrides["noise_std_px"] == 0.0
    assert control.env_overrides == paper.env_overrides
    drift = speed_config("cbc_drift_disc", 0.05)
    cone = speed_config("cbc_cone_no_drift", 0.05)
    assert drift.shield_params == {**paper.shield_params, "obstacle_drift": True}
    assert cone.shield_params == {**paper.shield_params, "radius_model": "cone"}
    assert drift.env_overrides == cone.env_overrides == paper.env_overrides
    assert list(SWEEP_SHIELDS)[:4] == list(SPEED_SHIELDS)


@pytest.mark.parametrize("speed", [0.0, 0.1])
def test_the_obstacle_moves_at_exactly_the_cell_speed(speed):
    cfg = speed_config("cbc_paper", speed)
    env = make_env(cfg)
    try:
        env.reset(seed=7)
        sphere = env.unwrapped.obstacle
        p0 = np.array(sphere.position, dtype=float)
        steps = 5  # far from a waypoint: no bounce within 5 steps at 0.1 m/s
        for _ in range(steps):
            env.step(np.zeros(6, dtype=np.float32))
        moved = np.linalg.norm(np.array(sphere.position, dtype=float) - p0)
        assert moved == pytest.approx(speed * env.unwrapped.config.dt * steps, abs=1e-9)
        assert np.linalg.norm(sphere.velocity) == pytest.approx(speed, abs=1e-12)
    finally:
        env.close()


@pytest.mark.parametrize("bad", [-0.01, float("nan"), float("inf")])
def test_invalid_speed_is_refused_naming_it(bad):
    with pytest.raises(ConfigError, match=str(bad)):
        speed_config("cbc_paper", bad)


def test_unknown_shield_and_bad_sweep_arguments_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="'cbc_fast'"):
        speed_config("cbc_fast", 0.05)
    with pytest.raises(ConfigError, match="twice"):
        speed_configs(speeds=[0.05, 0.05])
    with pytest.raises(ConfigError, match="at least one"):
        speed_configs(speeds=[])
    with pytest.raises(ConfigError, match="refine"):
        run_speed_sweep(tmp_path / "x", refine=-1, progress=False)
    with pytest.raises(ValueError, match="episodes = 0"):  # EvalConfig's own ConfigError
        run_speed_sweep(tmp_path / "y", episodes=0, progress=False)
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()  # refused before anything ran


def test_configs_are_shield_major_over_sorted_speeds():
    cfgs = speed_configs(episodes=3, speeds=[0.1, 0.0])
    assert [c.name for c in cfgs[:2]] == ["cbc_paper_v0.0000", "cbc_paper_v0.1000"]
    assert len(cfgs) == 2 * len(SWEEP_SHIELDS) and all(c.episodes == 3 for c in cfgs)


# ---------------------------------------------------------------------- headline logic
def test_safe_speed_is_the_largest_speed_safe_at_it_and_below():
    h = safe_speed(cells({0.0: 0, 0.025: 0, 0.05: 0, 0.075: 2, 0.1: 0, 0.125: 5}))
    assert h["safe_speed"] == 0.05  # 0.1 is clean, but 0.075 below it is not
    assert h["first_unsafe_speed"] == 0.075
    assert h["max_speed_without_occlusion"] == 0.1
    assert h["safe_everywhere"] is False


def test_safe_speed_ignores_the_order_cells_are_given_in():
    h = safe_speed(cells({0.1: 1, 0.0: 0, 0.05: 0}))
    assert (h["safe_speed"], h["first_unsafe_speed"]) == (0.05, 0.1)


def test_safe_speed_when_never_or_always_occluded():
    never = safe_speed(cells({0.0: 0, 0.1: 0, 0.25: 0}))
    assert never == {"safe_speed": 0.25, "first_unsafe_speed": None, "max_speed_without_occlusion": 0.25,
                     "safe_everywhere": True}
    always = safe_speed(cells({0.0: 1, 0.1: 0, 0.25: 3}))
    assert always["safe_speed"] is None and always["first_unsafe_speed"] == 0.0
    assert always["max_speed_without_occlusion"] == 0.1


@pytest.mark.parametrize("bad", [[], cells({0.1: 0}) + cells({0.1: 1}), cells({0.1: -1}), cells({0.1: None}),
                                 cells({0.1: True}), cells({0.1: 0.5})])
def test_safe_speed_refuses_bad_cells(bad):
    with pytest.raises(ValueError):
        safe_speed(bad)


def test_refinement_speeds_lie_strictly_between_last_safe_and_first_unsafe():
    h = safe_speed(cells({0.0: 0, 0.05: 0, 0.075: 1, 0.1: 4}))
    assert refinement_speeds(h, 4) == pytest.approx([0.055, 0.06, 0.065, 0.07])
    assert refinement_speeds(h, 0) == []
    assert refinement_speeds(safe_speed(cells({0.0: 0, 0.1: 0})), 4) == []  # nothing failed
    assert refinement_speeds(safe_speed(cells({0.0: 2, 0.1: 0})), 4) == []  # no safe speed to refine from


def test_sweep_refines_and_reports_the_refined_headline(tmp_path, monkeypatch):
    """Orchestration on synthetic cells: ``run_evaluation`` replaced by a fake whose
    occlusion count is a known step function of the speed (first occlusion at 0.062 m/s)."""
    calls = []

    def fake_run_evaluation(cfg, out_dir, **kw):
        v = cfg.env_overrides["obstacle_speed"]
        calls.append((cfg.name, v, Path(out_dir)))
        n = 0 if v < 0.062 else 3
        return {"episodes": cfg.episodes, "occlusion_episodes": n, "success_rate": 1.0, "reached_rate": 1.0,
                "min_distance_px_min": 5.0 - 100 * v, "occluded_step_fraction": 0.0, "intervention_rate": 0.1,
                "infeasible_steps": 0}

    monkeypatch.setattr(sweeps, "run_evaluation", fake_run_evaluation)
    doc = run_speed_sweep(tmp_path, episodes=20, speeds=[0.0, 0.05, 0.075, 0.1], refine=4, shields=["cbc_paper"],
                          progress=False)
    e = doc["shields"]["cbc_paper"]
    assert e["headline_grid"]["safe_speed"] == 0.05 and e["headline_grid"]["first_unsafe_speed"] == 0.075
    assert [c["speed"] for c in e["refined"]] == pytest.approx([0.055, 0.06, 0.065, 0.07])
    assert e["headline_refined"]["safe_speed"] == pytest.approx(0.06)
    assert e["headline_refined"]["first_unsafe_speed"] == pytest.approx(0.065)
    assert len(calls) == 8 and calls[-1][2] == tmp_path / "cbc_paper" / "v0.0700"
    md = (tmp_path / "speed_sweep.md").read_text()
    assert "| 0.065 (refined) | 3 |" in md
    assert "| cbc_paper (paper-exact CBC, no noise) | 0.05 m/s | 0.075 m/s | 0.06 m/s | 0.065 m/s | 0.06 m/s |" in md


# ---------------------------------------------------------------------- end to end
def test_tiny_sweep_runs_end_to_end_and_writes_its_three_files(tmp_path):
    speeds = [0.0, 0.2]
    doc = run_speed_sweep(tmp_path, episodes=2, workers=1, speeds=speeds, max_steps=12, progress=False,
                          command_line="pytest tiny sweep")
    saved = json.loads((tmp_path / "speed_sweep.json").read_text())
    assert saved["grid_speeds"] == speeds and saved["episodes_per_cell"] == 2
    assert saved["command"] == "pytest tiny sweep"
    assert list(saved["shields"]) == list(SWEEP_SHIELDS) == list(doc["shields"])
    for name, e in saved["shields"].items():
        assert e["headline"] is (name in SPEED_SHIELDS)
        assert [c["speed"] for c in e["grid"]] == speeds
        for c in e["grid"] + e["refined"]:
            summary = json.loads((tmp_path / c["run_dir"] / "summary.json").read_text())
            assert summary["episodes"] == 2 and summary["total_steps"] == 24
            assert summary["config"]["env_overrides"]["obstacle_speed"] == c["speed"]
            assert summary["config"]["env_overrides"]["obstacle_speed_jitter"] == 0.0
            for key in ("occlusion_episodes", "success_rate", "reached_rate"):
                assert c[key] == summary[key]
        assert e["headline_grid"] == safe_speed(e["grid"])
        assert e["headline_refined"] == safe_speed(e["grid"] + e["refined"])
    md = (tmp_path / "speed_sweep.md").read_text().splitlines()
    assert md[0].startswith("# Obstacle-speed sweep (pytest tiny sweep")
    for name in SWEEP_SHIELDS:  # one headline row and one section per shield, a row per speed in it
        assert sum(line.startswith(f"| {name} (") for line in md) == 1
        start = md.index(next(line for line in md if line.startswith(f"## {name}:")))
        rows = [line for line in md[start + 4:] if line.startswith("| ")]
        assert [r.split("|")[1].strip() for r in rows[1:1 + len(speeds)]] == ["0", "0.2"]
    png = (tmp_path / "speed_sweep.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_scene_overrides_apply_to_every_cell_and_may_not_set_the_speed():
    cfgs = speed_configs(speeds=[0.05, 0.1], shields=["cbc_paper", "none_no_noise"],
                         env_overrides={"obstacle_start_jitter": 0.03})
    assert all(c.env_overrides["obstacle_start_jitter"] == 0.03 for c in cfgs)
    assert [c.env_overrides["obstacle_speed"] for c in cfgs] == [0.05, 0.1, 0.05, 0.1]
    with pytest.raises(ConfigError, match="obstacle_speed"):
        speed_config("cbc_paper", 0.05, env_overrides={"obstacle_speed": 0.2})
    with pytest.raises(ConfigError, match="obstacle_sped"):
        speed_config("cbc_paper", 0.05, env_overrides={"obstacle_sped": 0.2})
    with pytest.raises(ConfigError, match="mapping"):
        speed_config("cbc_paper", 0.05, env_overrides=[("obstacle_start_jitter", 0.03)])


def test_command_line_runs_a_sweep_and_reports_errors_in_one_line(tmp_path, capsys):
    code = sweeps.main(["--out", str(tmp_path / "cli"), "--episodes", "1", "--workers", "1", "--speeds", "0.1,0",
                        "--max-steps", "5", "--shields", "cbc_paper", "--set", "obstacle_start_jitter=0.01",
                        "--no-progress"])
    assert code == 0 and "cbc_paper: safe up to" in capsys.readouterr().out
    doc = json.loads((tmp_path / "cli" / "speed_sweep.json").read_text())
    assert doc["grid_speeds"] == [0.0, 0.1] and list(doc["shields"]) == ["cbc_paper"]
    assert doc["env_overrides"] == {"obstacle_start_jitter": 0.01}
    assert doc["command"].startswith("python -m agents.sweeps --out ")
    code = sweeps.main(["--out", str(tmp_path / "bad"), "--speeds", "-0.1", "--no-progress"])
    err = capsys.readouterr().err
    assert code != 0 and "-0.1" in err and "Traceback" not in err
    assert not (tmp_path / "bad").exists()


def test_paper_cbc_intrusion_depth_is_the_obstacle_own_motion_over_gamma():
    """At 0.05 m/s (the paper scene's speed) the paper-exact CBC's deepest intrusion sits at
    ``h = d / gamma`` (d: the own-motion term it drops), within 10%; with the drift term in
    the barrier the same episode stays outside the disc."""
    paper = sweeps.own_motion_penetration(0.05, "cbc_paper")
    assert paper["h_min"] < 0 and paper["dis_min_px"] < -5.0
    assert paper["d_over_gamma"] == pytest.approx(paper["h_min"], rel=0.1)
    drift = sweeps.own_motion_penetration(0.05, "cbc_drift_disc")
    assert drift["h_min"] > 0
    with pytest.raises(ConfigError, match="noise"):
        sweeps.own_motion_penetration(0.05, "prcbc_paper")
    with pytest.raises(ConfigError, match="none_no_noise"):
        sweeps.own_motion_penetration(0.05, "none_no_noise")


def test_speed_sweep_is_a_registered_suite_of_evaluate_py():
    from agents.suite import get_suite, suite_names

    assert "speed" in suite_names()
    suite = get_suite("speed")
    cfgs = suite.validate(2, 1, 5)
    assert len(cfgs) == len(sweeps.SPEED_GRID) * len(sweeps.SWEEP_SHIELDS)
    assert {c.episodes for c in cfgs} == {2} and {c.max_steps for c in cfgs} == {5}
