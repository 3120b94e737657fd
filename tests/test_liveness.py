"""Liveness metrics of agents.evaluation: each definition on hand-made step traces, the
summary keys, and one short real evaluation checked against its own recorded trace."""

import csv
import json

import numpy as np
import pytest

from agents.evaluation import (
    EPISODE_FIELDS,
    SUMMARY_KEYS,
    EvalConfig,
    liveness_metrics,
    run_evaluation,
    summarize,
)
from occlusion_ibvs_env.config_tools import ConfigError

try:
    from test_agents_scene import TWIST_SCALE, KinematicScene, camera_pose, default_scene, run_closed_loop
except ImportError:  # run from the repository root as a package
    from tests.test_agents_scene import TWIST_SCALE, KinematicScene, camera_pose, default_scene, run_closed_loop

T, F = True, False


def test_reached_is_some_step_success_is_the_last_hold_steps():
    m = liveness_metrics([F, T, T, F, F], [F] * 5, hold_steps=2)
    assert m["reached"] is True and m["success"] is False and m["first_goal_step"] == 2
    m = liveness_metrics([F, F, T, T, T], [F] * 5, hold_steps=3)
    assert m["reached"] is True and m["success"] is True
    # one step more than the goal was held: not a success (the window is exactly hold_steps long)
    assert liveness_metrics([F, F, T, T, T], [F] * 5, hold_steps=4)["success"] is False
    # a single late drop-out inside the window breaks the hold
    assert liveness_metrics([T, T, T, F, T], [F] * 5, hold_steps=3)["success"] is False


def test_episode_shorter_than_the_window_must_hold_every_step():
    assert liveness_metrics([T, T, T], [F] * 3, hold_steps=50)["success"] is True
    assert liveness_metrics([F, T, T], [F] * 3, hold_steps=50)["success"] is False


def test_an_episode_ended_by_reaching_the_goal_counts_as_held():
    # terminate_on_success: the env stops at the first goal step, there is no window to hold
    assert liveness_metrics([F, F, T], [F] * 3, hold_steps=50, ended_on_success=True)["success"] is True
    assert liveness_metrics([F, F, F], [F] * 3, hold_steps=50, ended_on_success=True)["success"] is False


def test_time_in_goal_counts_from_the_first_goal_step():
    m = liveness_metrics([F, F, F, T, F, T], [F] * 6, hold_steps=1)
    assert m["time_in_goal"] == pytest.approx(2 / 3)
    assert liveness_metrics([F, T, T, T], [F] * 4, hold_steps=1)["time_in_goal"] == 1.0
    never = liveness_metrics([F, F], [F, F], hold_steps=1)
    assert never["reached"] is False and never["time_in_goal"] is None and never["first_goal_step"] is None


def test_stalled_steps_are_shield_stalls_outside_the_goal():
    # candidates at steps 0, 1, 3; step 1 is in the goal, so it is holding the goal, not stalling
    m = liveness_metrics([F, T, F, F], [T, T, F, T], hold_steps=1)
    assert m["stalled_steps"] == 2


def test_liveness_metrics_refuse_bad_input():
    with pytest.raises(ValueError, match="differ in length"):
        liveness_metrics([T, F], [F], hold_steps=1)
    for bad in (0, -3, True, 2.5):
        with pytest.raises(ValueError, match="hold_steps"):
            liveness_metrics([T], [F], hold_steps=bad)
    with pytest.raises(ConfigError, match="hold_steps"):
        EvalConfig(hold_steps=0)


def _row(i, steps, success, reached, tig, stalled, sts):
    return {"episode": i, "steps": steps, "success": success, "reached": reached, "time_in_goal": tig,
            "stalled_steps": stalled, "steps_to_success": sts, "any_occlusion": False, "occluded_steps": 0,
            "out_of_view": False, "interventions": 0, "infeasible_steps": 0, "final_error_px": 1.0}


def test_summary_separates_held_success_from_reaching():
    rows = [_row(0, 100, True, True, 1.0, 0, 40), _row(1, 100, False, True, 0.5, 7, 60),
            _row(2, 100, False, False, "", 13, "")]
    s = summarize(rows, [])
    assert s["success_rate"] == pytest.approx(1 / 3) and s["reached_rate"] == pytest.approx(2 / 3)
    assert s["time_in_goal_mean"] == pytest.approx(0.75)  # over the episodes that reached the goal
    assert s["stalled_step_fraction"] == pytest.approx(20 / 300)
    assert s["steps_to_success_mean"] == pytest.approx(50.0)  # first goal step, reached episodes


def test_a_real_evaluation_writes_the_liveness_metrics_of_its_trace(tmp_path):
    # MPC converges in about 50 steps, before the obstacle arrives: reached, and held over a
    # short window, but not over a window reaching back before convergence
    summaries = {}
    for hold in (20, 79):
        cfg = EvalConfig(episodes=1, controller="mpc", shield="prcbc", max_steps=80, hold_steps=hold, workers=1)
        out = tmp_path / f"hold{hold}"
        summaries[hold] = run_evaluation(cfg, out, progress=False, plots=False)
        assert not [k for k in SUMMARY_KEYS if k not in json.loads((out / "summary.json").read_text())]
        with open(out / "episodes.csv") as fh:
            reader = csv.DictReader(fh)
            assert tuple(reader.fieldnames) == EPISODE_FIELDS
            (row,) = list(reader)
        err = np.load(out / "trace_episode.npz")["feature_error_px"][1:]  # [0] is the reset
        goal = err <= 5.0
        assert row["reached"] == str(bool(goal.any()))
        assert row["success"] == str(bool(goal[-hold:].all()))
        first = int(np.flatnonzero(goal)[0])
        assert int(row["steps_to_success"]) == first + 1
        assert float(row["time_in_goal"]) == pytest.approx(goal[first:].mean())
    assert summaries[20]["success_rate"] == 1.0 and summaries[20]["reached_rate"] == 1.0
    assert summaries[79]["success_rate"] == 0.0 and summaries[79]["reached_rate"] == 1.0


def test_run_episode_counts_shield_stalls_with_the_documented_norm(monkeypatch):
    # IBVS at gain 0.5 is still far from the goal after 200 steps, and the obstacle's pass
    # makes the shield intervene: with an unreachable norm threshold every intervened step
    # is a stall, with a zero threshold none is.
    import agents.evaluation as ev

    cfg = EvalConfig(episodes=1, controller="ibvs", controller_params={"gain": 0.5}, shield="prcbc", max_steps=200,
                     hold_steps=10)
    monkeypatch.setattr(ev, "STALL_TWIST_NORM", 1e9)
    row = ev.run_episode(cfg, 0)["row"]
    assert row["reached"] is False and row["interventions"] > 0
    assert row["stalled_steps"] == row["interventions"]
    monkeypatch.setattr(ev, "STALL_TWIST_NORM", 0.0)
    assert ev.run_episode(cfg, 0)["row"]["stalled_steps"] == 0


@pytest.mark.parametrize("gamma", [3.0, 10.0])
def test_drift_standoff_of_a_still_camera_is_2_d_v_over_gamma(gamma):
    # The reason for the wrapper's gamma default (safety/wrapper.py, docs/RESULTS.md section 4):
    # an obstacle closing on a feature at image speed v makes the CBC of a *still* camera,
    # dh/dt + gamma h = -2 d v + gamma (d^2 - R_n^2) >= 0, bind at d^2 - R_n^2 = 2 d v / gamma,
    # i.e. at d = v/gamma + sqrt((v/gamma)^2 + R_n^2), v/gamma to 2 v/gamma outside the disc.
    from safety import ImageState, cbc_rows

    Z_o, R, v = 0.3, 0.015, 0.2  # R_n = 0.05 normalized (40 px), v = 160 px/s at f = 800
    R_n = R / Z_o
    d_bind = v / gamma + np.sqrt((v / gamma) ** 2 + R_n**2)

    def still_camera_ok(d):
        st = ImageState(features=np.array([[d, 0.0]]), depths=np.array([0.5]), obstacle_center=np.zeros(2),
                        obstacle_depth=Z_o, obstacle_radius=R, obstacle_image_velocity=np.array([v, 0.0]),
                        obstacle_radius_rate=0.0)
        G, g = cbc_rows(st, gamma, "disc", drift=True)
        return bool(np.all(G @ np.zeros(6) >= g))

    assert still_camera_ok(d_bind * 1.001) and not still_camera_ok(d_bind * 0.999)
    # the standoff d - R_n lies between v / gamma and 2 v / gamma (sqrt(a^2 + R^2) - R is in [0, a])
    assert v / gamma <= d_bind - R_n <= 2 * v / gamma


def test_paper_convergence_claims_are_judged_on_reaching_not_holding():
    # the paper's "converges" is "reached the threshold"; a run that reached it in every
    # episode but held it in 7 of 10 still reproduces the claim
    from agents.suite import paper_claims

    results = {"prcbc_noise": {"occlusion_episodes": 0, "episodes": 10, "success_rate": 0.7, "reached_rate": 1.0,
                               "steps_to_success_mean": 48.2},
               "cbc_no_noise": {"occlusion_episodes": 1, "success_rate": 0.0, "reached_rate": 0.0}}
    claims = {c["claim"]: c for c in paper_claims(results)}
    assert claims["PrCBC (sigma 0.8) with noise converges by step 400"]["reproduced"] is True
    assert "held success_rate=0.7" in claims["PrCBC (sigma 0.8) with noise converges by step 400"]["measured"]
    assert claims["CBC without noise converges"]["reproduced"] is False


@pytest.mark.parametrize("variant", [0, 1])
def test_default_ibvs_gain_finishes_the_approach_in_two_seconds(variant):
    # The reason for agents.ibvs.DEFAULT_GAIN (docs/RESULTS.md section 4): at the old 0.5/s the
    # approach alone takes most of an episode, so behind a shield there is no time to come back.
    from agents.ibvs import DEFAULT_GAIN, IBVSController

    steps = round(2.0 / 0.05)  # the kinematic scene's dt is 0.05 s
    assert IBVSController(TWIST_SCALE).gain == DEFAULT_GAIN
    assert run_closed_loop(IBVSController(TWIST_SCALE), default_scene(variant), steps, tol=5.0 / 800) is not None
    assert run_closed_loop(IBVSController(TWIST_SCALE, gain=0.5), default_scene(variant), steps, tol=5.0 / 800) is None


def test_default_ibvs_gain_noise_gain_matches_the_linearised_loop():
    # agents.ibvs docstring: at the goal, e(k+1) = (1 - g) e(k) - g P w(k) with g = lambda dt and
    # P = L L^+ (rank 6 of 8), so E||e||^2 = 6 g / (2 - g) s^2. Seeded Monte Carlo on the kinematic
    # scene held at the goal, the controller fed noisy features (s = 3.16 px at f = 800).
    from agents.ibvs import DEFAULT_GAIN, IBVSController

    dt, s = 0.02, np.sqrt(10.0) / 800
    goal = camera_pose([0.0, 0.0, -0.5], [0.0, 0.0, 0.0])  # default_scene's desired pose
    scene = KinematicScene(goal, goal)
    ctrl = IBVSController(TWIST_SCALE)
    rng = np.random.default_rng(0)
    sq = []
    for k in range(3000):
        obs = scene.obs()
        obs["features"] = (obs["features"] + rng.normal(0.0, s, 8)).astype(np.float32)
        scene.step(ctrl.act(obs).astype(float) * TWIST_SCALE, dt)
        if k >= 200:
            sq.append(np.sum((scene.features() - scene.desired_features) ** 2))
    g = DEFAULT_GAIN * dt
    assert np.mean(sq) == pytest.approx(6 * g / (2 - g) * s**2, rel=0.15)
