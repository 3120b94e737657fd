"""PrCBCVectorWrapper on a Gymnasium VectorEnv equals N PrCBCSafetyWrapper stepping the same seeds.

The reference is the single wrapper (tests/test_safety_wrapper.py), one per sub-env, fed
the same seeds and actions: the vector wrapper must send the same actions (hence the same
observations and rewards), report the same ``info["safety"]`` fields and the same episode
statistics, across autoresets.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import occlusion_ibvs_env  # noqa: F401  (registers the scenes)
from safety import ConfigError, InputError, PrCBCSafetyWrapper
from safety.vector import SAFETY_INFO_KEYS, PrCBCVectorWrapper
from safety.wrapper import EPISODE_INFO_KEYS

TOL = 1e-12


def _assert_same_safety(vsafety: dict, i: int, single: dict, t: int) -> None:
    for k in SAFETY_INFO_KEYS:
        if k == "solve_time_s":
            continue
        a, b = vsafety[k][i], single[k]
        if k == "twist":
            assert np.abs(a - b).max() <= TOL, (t, i)
        elif isinstance(b, float) and np.isnan(b):
            assert np.isnan(a), (t, i, k)
        else:
            assert a == b or abs(a - b) <= TOL, (t, i, k, a, b)


def _run_pair(env_id, n_envs, steps, seed, wrapper_kw, env_kw, autoreset=AutoresetMode.NEXT_STEP, scale=1.3):
    """Step a vector wrapper and ``n_envs`` single wrappers with the same actions; compare.

    Returns ``(intervened steps, infeasible steps, episodes ended)`` for the caller's
    checks that the comparison covered something."""
    def make():
        return gym.make(env_id, **env_kw)

    venv = PrCBCVectorWrapper(SyncVectorEnv([make for _ in range(n_envs)], autoreset_mode=autoreset), **wrapper_kw)
    singles = [PrCBCSafetyWrapper(make(), **wrapper_kw) for _ in range(n_envs)]
    seeds = [seed + i for i in range(n_envs)]
    vobs, _ = venv.reset(seed=seeds)
    sobs = [s.reset(seed=sd)[0] for s, sd in zip(singles, seeds, strict=True)]
    for key in vobs:
        assert np.array_equal(vobs[key], np.stack([o[key] for o in sobs])), key
    rng = np.random.default_rng(seed)
    pending = [False] * n_envs
    intervened = infeasible = ended = 0
    for t in range(steps):
        actions = rng.uniform(-scale, scale, (n_envs, 6))
        vobs, vrew, vterm, vtrunc, vinfo = venv.step(actions)
        assert set(SAFETY_INFO_KEYS) <= set(vinfo["safety"])
        for i, s in enumerate(singles):
            if pending[i]:  # next-step autoreset: the vector env resets this sub-env, ignores its action
                assert not vinfo["_safety"][i]
                sobs[i] = s.reset()[0]
                pending[i] = False
            else:
                assert vinfo["_safety"][i]
                o, r, te, tr, info = s.step(actions[i])
                sobs[i] = o
                single = info["safety"]
                _assert_same_safety(vinfo["safety"], i, single, t)
                assert vrew[i] == r and vterm[i] == te and vtrunc[i] == tr, (t, i)
                assert vinfo["action_clipped"][i] == info["action_clipped"]
                intervened += int(single["intervened"])
                infeasible += int(not single["feasible"])
                if te or tr:
                    ended += 1
                    for k in EPISODE_INFO_KEYS:
                        assert vinfo["_" + k][i], (t, i, k)
                        assert abs(vinfo[k][i] - info[k]) <= TOL, (t, i, k, vinfo[k][i], info[k])
                    if autoreset == AutoresetMode.NEXT_STEP:
                        pending[i] = True
                    else:  # same-step: the vector env has already reset it
                        sobs[i] = s.reset()[0]
                elif "_" + EPISODE_INFO_KEYS[0] in vinfo:
                    assert not vinfo["_" + EPISODE_INFO_KEYS[0]][i]
            if not pending[i]:
                for key in vobs:
                    assert np.array_equal(vobs[key][i], sobs[i][key]), (t, i, key)
    venv.close()
    for s in singles:
        s.close()
    return intervened, infeasible, ended


def test_vector_wrapper_equals_single_wrappers_at_the_defaults():
    """Wrapper defaults (FoV rows, cone radius, obstacle drift), prcbc, next-step autoreset."""
    iv, _, ended = _run_pair("OcclusionIBVS-v0", 3, 30, 10, {"mode": "prcbc"}, {"max_steps": 12})
    assert iv > 10 and ended >= 3


def test_vector_wrapper_equals_single_wrappers_robust_disc_same_step_penalty():
    kw = {"mode": "prcbc_robust", "radius_model": "disc", "penalty": 0.5, "gamma": 2.0}
    iv, _, ended = _run_pair("OcclusionIBVS-v0", 2, 26, 3, kw, {"max_steps": 12}, autoreset=AutoresetMode.SAME_STEP)
    assert iv > 5 and ended >= 2


def test_vector_wrapper_on_random_scene_with_absent_slots():
    """OcclusionIBVS-Random-v0: 1-3 spheres per episode in padded slots (absent or behind
    slots dropped per sub-env, several layouts in one batch)."""
    iv, _, ended = _run_pair("OcclusionIBVS-Random-v0", 3, 16, 21, {"mode": "prcbc_tight"}, {"max_steps": 8})
    assert iv > 0 and ended >= 3


@pytest.mark.parametrize("env_id", ["OcclusionIBVS-v0", "OcclusionIBVS-Random-v0"])
def test_vector_wrapper_equals_single_wrappers_with_the_image_metric(env_id):
    """metric="image": every sub-env's problem solved in its own y = C V, in one kernel call
    (several layouts on the Random scene)."""
    iv, _, ended = _run_pair(env_id, 3, 24, 30, {"mode": "prcbc_robust", "metric": "image"}, {"max_steps": 10})
    assert iv > 5 and ended >= 3


def test_vector_wrapper_mode_none_passes_actions():
    iv, infeasible, _ = _run_pair("OcclusionIBVS-v0", 2, 5, 0, {"mode": "none"}, {"max_steps": 12}, scale=1.0)
    assert iv == 0 and infeasible == 0


def test_vector_wrapper_rejects_bad_actions_and_configs():
    import safety

    assert safety.PrCBCVectorWrapper is PrCBCVectorWrapper
    venv = PrCBCVectorWrapper(SyncVectorEnv([lambda: gym.make("OcclusionIBVS-v0", max_steps=5)] * 2))
    with pytest.raises(gym.error.ResetNeeded):
        venv.step(np.zeros((2, 6)))
    venv.reset(seed=0)
    with pytest.raises(InputError, match=r"shape \(2, 6\)"):
        venv.step(np.zeros(6))
    bad = np.zeros((2, 6))
    bad[1, 2] = np.inf
    with pytest.raises(InputError, match="sub-env 1"):
        venv.step(bad)
    with pytest.raises(ConfigError, match="unknown mode"):
        PrCBCVectorWrapper(venv.env, mode="nope")
    venv.close()
