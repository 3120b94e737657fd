"""The shared controller interface: act/predict shapes and dtypes, batching, evaluate_policy."""

from __future__ import annotations

import numpy as np
import pytest

from agents import Controller, IBVSController, MPCController, unpack_observation

try:
    from test_agents_scene import DT, TWIST_SCALE, FakeIBVSEnv, default_scene
except ImportError:  # tests/ imported as a package
    from tests.test_agents_scene import DT, TWIST_SCALE, FakeIBVSEnv, default_scene

CONTROLLERS = {
    "ibvs": lambda: IBVSController(TWIST_SCALE, gain=2.0),
    "mpc-frozen": lambda: MPCController(TWIST_SCALE, DT),
    "mpc-relinearize": lambda: MPCController(TWIST_SCALE, DT, linearization="relinearize"),
    "mpc-cbf": lambda: MPCController(TWIST_SCALE, DT, occlusion_constraints=True),
}


def _batched(*obs_list):
    return {k: np.stack([o[k] for o in obs_list]) for k in obs_list[0]}


@pytest.mark.parametrize("name", CONTROLLERS)
def test_predict_single_and_batched(name):
    ctrl = CONTROLLERS[name]()
    assert isinstance(ctrl, Controller)
    o0, o1 = default_scene(0).obs(), default_scene(1).obs()
    a, state = ctrl.predict(o0, deterministic=True)
    assert a.shape == (6,) and a.dtype == np.float32 and state is None
    assert np.all(np.abs(a) <= 1.0) and np.any(a != 0)
    assert ctrl.last_compute_time_s > 0
    ctrl.reset()
    batch, state = ctrl.predict(_batched(o0, o1), state="s", episode_start=np.array([True, True]))
    assert batch.shape == (2, 6) and batch.dtype == np.float32 and state == "s"
    # Each row is what the controller does on that env alone, from a fresh episode.
    for i, o in enumerate((o0, o1)):
        fresh = CONTROLLERS[name]()
        np.testing.assert_allclose(batch[i], fresh.act(o), atol=1e-6)
    assert ctrl.n_fallbacks == 0


def test_batched_predict_keeps_one_warm_start_per_env():
    """Env 1's plan must never warm-start env 0: compare with two separate controllers."""
    scenes = [default_scene(0), default_scene(1)]
    shared = MPCController(TWIST_SCALE, DT, linearization="relinearize")
    alone = [MPCController(TWIST_SCALE, DT, linearization="relinearize") for _ in scenes]
    for step in range(5):
        obs = [s.obs() for s in scenes]
        starts = np.array([step == 0, step == 0])
        batch, _ = shared.predict(_batched(*obs), episode_start=starts)
        for i, s in enumerate(scenes):
            np.testing.assert_allclose(batch[i], alone[i].act(obs[i]), atol=1e-6)
            s.step(batch[i] * TWIST_SCALE, DT)


def test_episode_start_clears_memory():
    ctrl = MPCController(TWIST_SCALE, DT)
    obs = default_scene().obs()
    ctrl.act(obs)
    assert ctrl._plan is not None
    ctrl.predict(obs, episode_start=np.array([True]))
    # The call after the reset is a cold one, so its plan equals a fresh controller's.
    cold = MPCController(TWIST_SCALE, DT).plan(unpack_observation(obs)).plan
    np.testing.assert_allclose(ctrl._plan, cold, atol=1e-6)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_evaluate_policy_on_fake_vec_env(name):
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: Monitor(FakeIBVSEnv(max_steps=60)) for _ in range(2)])
    venv.seed(0)
    ctrl = CONTROLLERS[name]()
    rewards, lengths = evaluate_policy(ctrl, venv, n_eval_episodes=4, deterministic=True, return_episode_rewards=True)
    assert len(rewards) == 4
    # Every episode ends by success (terminated) before the 60-step limit.
    assert max(lengths) < 60, lengths
    assert ctrl.n_fallbacks == 0


def _real_env(**kw):
    gym = pytest.importorskip("gymnasium")
    try:
        import occlusion_ibvs_env  # noqa: F401
    except Exception as e:  # pragma: no cover - the env package is being written in parallel
        pytest.skip(f"occlusion_ibvs_env not importable: {e}")
    return gym.make("OcclusionIBVS-v0", **kw)


@pytest.mark.parametrize("name", ["ibvs", "mpc"])
def test_controllers_on_real_env(name):
    env = _real_env()
    cls = IBVSController if name == "ibvs" else MPCController
    ctrl = cls.from_env(env)
    ctx = env.unwrapped.safety_context()
    np.testing.assert_allclose(ctrl.twist_scale, ctx["twist_scale"])
    obs, info = env.reset(seed=0)
    err0 = None
    for _ in range(150):
        a = ctrl.act(obs)
        assert env.action_space.contains(a)
        obs, reward, terminated, truncated, info = env.step(a)
        err0 = info["feature_error_px"] if err0 is None else err0
        if terminated or truncated:
            break
    assert ctrl.n_fallbacks == 0
    assert info["feature_error_px"] < 0.5 * err0
    env.close()


def test_evaluate_policy_on_real_env():
    """sb3's evaluate_policy with the MPC returns exactly the return of the same episode stepped by hand."""
    from stable_baselines3.common.evaluation import evaluate_policy

    steps = 40
    env = _real_env(max_steps=steps)
    env.reset(seed=11)  # evaluate_policy's own reset then continues this seeded stream
    mean, std = evaluate_policy(MPCController.from_env(env), env, n_eval_episodes=1, deterministic=True,
                                warn=False)
    env.close()

    ref = _real_env(max_steps=steps)
    ref.reset(seed=11)
    obs, _ = ref.reset()
    ctrl = MPCController.from_env(ref)
    total, n = 0.0, 0
    while True:
        obs, r, term, trunc, _ = ref.step(ctrl.act(obs))
        total += float(r)
        n += 1
        if term or trunc:
            break
    ref.close()
    assert n == steps and ctrl.n_fallbacks == 0
    assert std == 0.0 and mean == pytest.approx(total, rel=1e-6, abs=1e-9)


class _Stub(Controller):
    """A controller whose law returns whatever the test puts in ``out``."""

    def __init__(self, out):
        super().__init__(TWIST_SCALE)
        self.out = out

    def _compute(self, obs):
        return self.out


def test_non_finite_action_is_a_counted_fallback():
    ctrl = _Stub((np.array([0.1, np.nan, 0, 0, 0, 0]), None))
    a = ctrl.act(default_scene().obs())
    assert np.all(a == 0) and ctrl.fallback_counts == {"non_finite_action": 1}


@pytest.mark.parametrize("out,match", [((np.zeros(5), None), "shape"), ((np.zeros((1, 6)), None), "shape"),
                                       ((np.zeros(6), "compute_error"), "undocumented fallback reason")])
def test_a_malformed_law_output_raises(out, match):
    """A wrong-shaped action or an unknown reason is a bug in the controller: raised, not hidden."""
    with pytest.raises(ValueError, match=match):
        _Stub(out).act(default_scene().obs())


def test_unpack_observation_reads_the_number_of_features():
    obs = default_scene().obs()
    three = dict(obs, features=obs["features"][:6], desired_features=obs["desired_features"][:6],
                 feature_depths=obs["feature_depths"][:3])
    d = unpack_observation(three)
    assert d["features"].shape == (6,) and d["feature_depths"].shape == (3,)
    from agents import ObservationError

    with pytest.raises(ObservationError, match="'feature_depths' must have 3 values for 3 features"):
        unpack_observation(dict(three, feature_depths=obs["feature_depths"]))
    with pytest.raises(ObservationError, match="positive even number"):
        unpack_observation(dict(three, features=obs["features"][:5]))
