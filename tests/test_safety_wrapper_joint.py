"""PrCBCSafetyWrapper(space="joint") on OcclusionIBVS-v0 in action_space="joint_velocity":
whole episodes (IBVS, MPC behind prcbc_robust) execute exactly J qd and never clamp;
infeasible steps are flagged, not raised; bad settings and inputs are named."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import occlusion_ibvs_env  # noqa: F401 (registers the envs)
from agents.ibvs import IBVSController
from safety import ConfigError, InputError, PrCBCSafetyWrapper


def _env(**kw):
    return gym.make("OcclusionIBVS-v0", action_space="joint_velocity", **kw)


def _episode(wrapper, ctrl, seed, max_steps=None):
    obs, _ = wrapper.reset(seed=seed)
    ctrl.reset()
    worst, clamped, steps, infeasible = 0.0, 0, 0, 0
    while True:
        obs, _, term, trunc, info = wrapper.step(ctrl.act(obs))
        s = info["safety"]
        J = wrapper.env.unwrapped.arm_state()["J_cam"]  # (after the step: only for the shape check)
        assert J.shape == (6, 6) and s["joint_rates"].shape == (6,) and isinstance(s["active"], tuple)
        worst = max(worst, float(np.abs(info["executed_twist"] - s["twist"]).max()))
        assert np.all(np.abs(info["joint_rates"] - s["joint_rates"]) <= 1e-12)
        clamped += int(info["twist_clamped"])
        infeasible += int(not s["feasible"])
        steps += 1
        if term or trunc or (max_steps and steps >= max_steps):
            return worst, clamped, steps, infeasible


def test_joint_space_episode_executes_exactly_J_qd_and_never_clamps():
    w = PrCBCSafetyWrapper(_env(), mode="prcbc_robust", space="joint")
    worst, clamped, steps, _ = _episode(w, IBVSController(w.twist_scale), seed=0)
    assert steps > 100 and worst <= 1e-9 and clamped == 0


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["ibvs", "mpc"])
@pytest.mark.parametrize("seed", [1, 2])
def test_joint_space_whole_episodes_ibvs_and_mpc(agent, seed):
    env = _env()
    w = PrCBCSafetyWrapper(env, mode="prcbc_robust", space="joint")
    if agent == "ibvs":
        ctrl = IBVSController(w.twist_scale)
    else:
        from agents.mpc import MPCController

        ctrl = MPCController(w.twist_scale, env.unwrapped.dt)
    worst, clamped, steps, _ = _episode(w, ctrl, seed)
    assert steps > 100 and worst <= 1e-9 and clamped == 0


def test_mode_none_maps_the_twist_by_damped_least_squares():
    env = _env()
    w = PrCBCSafetyWrapper(env, mode="none", space="joint")
    w.reset(seed=0)
    a = np.array([0.2, -0.1, 0.3, 0.1, 0.0, -0.2])
    d = env.unwrapped.arm_state()
    J = d["J_cam"]
    _, _, _, _, info = w.step(a)
    v = a * w.twist_scale
    expect = np.linalg.solve(J.T @ J + 4e-6 * np.eye(6), J.T @ v)
    assert np.allclose(info["safety"]["joint_rates"], expect, atol=1e-12)
    assert not info["twist_clamped"]


def test_twist_env_with_space_joint_names_the_fix():
    with pytest.raises(ConfigError, match="joint_velocity"):
        PrCBCSafetyWrapper(gym.make("OcclusionIBVS-v0"), mode="prcbc_robust", space="joint")
    with pytest.raises(ConfigError, match="space"):
        PrCBCSafetyWrapper(_env(), space="task")
    with pytest.raises(ConfigError, match="joint_gamma"):
        PrCBCSafetyWrapper(_env(), space="joint", joint_options={"joint_gamma": 80.0})
    with pytest.raises(ConfigError, match="space='joint'"):
        PrCBCSafetyWrapper(_env(), joint_options={"mu": 1e-3})


def test_infeasible_step_is_flagged_not_raised_and_stays_in_the_rate_box():
    env = _env()
    w = PrCBCSafetyWrapper(env, mode="prcbc_robust", space="joint")
    w.reset(seed=0)
    base = env.unwrapped
    real = base.arm_state

    def trapped():  # a fast sphere swallowing the camera capsule
        d = real()
        caps = d["capsules"]
        centre = 0.5 * (caps["a"][-1] + caps["b"][-1])
        d["spheres"] = {"center": centre[None], "velocity": np.array([[0.0, 0.0, -5.0]]),
                        "radius": np.array([0.2]), "present": np.array([True])}
        return d

    base.arm_state = trapped
    _, _, _, _, info = w.step(np.ones(6))
    s = info["safety"]
    assert not s["feasible"] and "collision" in s["active"] and s["status"] != "optimal"
    assert np.all(np.abs(s["joint_rates"]) <= base.joint_rate_limit) and not info["twist_clamped"]
    base.arm_state = real


def test_bad_arm_state_and_actions_are_named():
    env = _env()
    w = PrCBCSafetyWrapper(env, mode="prcbc_robust", space="joint")
    w.reset(seed=0)
    with pytest.raises(InputError, match="finite"):
        w.step(np.full(6, np.nan))
    base = env.unwrapped
    real = base.arm_state

    def broken():
        d = real()
        d["J_cam"] = np.full((6, 6), np.nan)
        return d

    base.arm_state = broken
    with pytest.raises(InputError, match="J_cam"):
        w.step(np.zeros(6))
    base.arm_state = real
