"""train.py: tiny-budget run as a subprocess, config validation, save/load round trip."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.training import TrainConfig

ROOT = Path(__file__).resolve().parents[1]


def test_train_config_validation(tmp_path):
    TrainConfig.from_yaml(ROOT / "configs/train/ppo_prcbc.yaml")
    with pytest.raises(ValueError, match="unknown TrainConfig key"):
        p = tmp_path / "bad.yaml"
        p.write_text("total_timestep: 10\n")
        TrainConfig.from_yaml(p)
    with pytest.raises(ValueError, match="n_envs"):
        TrainConfig(n_envs=0)
    with pytest.raises(ValueError, match="shield"):
        TrainConfig(shield="bogus")
    with pytest.raises(ValueError, match="ppo has unknown key"):
        TrainConfig(ppo={"lr": 1.0})
    with pytest.raises(ValueError, match="obstacle_radius"):
        TrainConfig(env_overrides={"obstacle_radius": -1.0})


def _train(tmp_path, *extra, progress=False):
    return subprocess.run([sys.executable, "train.py", "--total-timesteps", "2048", "--n-envs", "2",
                           "--compare-episodes", "2", "--max-steps", "60", "--out", str(tmp_path),
                           *([] if progress else ["--no-progress"]), *extra],
                          cwd=ROOT, capture_output=True, text=True, timeout=900)


def test_train_subprocess_tiny_budget(tmp_path):
    """The README's main command on a tiny budget, progress bar on (it imports rich: a
    missing dependency fails here), the default config's native vector env behind the batched
    shield (2 sub-envs here), comparison with the MPC expert."""
    r = _train(tmp_path, progress=True)
    assert r.returncode == 0, r.stderr[-3000:]
    assert list((tmp_path / "monitor").glob("native*.csv")), "the default config trains on the native vector env"
    for name in ("model.zip", "model_vecnormalize.npz", "model_policy.yaml", "config.yaml", "command.txt",
                 "comparison.md", "comparison.json", "train_result.json"):
        assert (tmp_path / name).is_file(), name
    assert not list(tmp_path.glob("*.pkl")), "statistics must not be pickled"
    assert "steps/s overall" in r.stdout + r.stderr, "the progress bar did not show"
    assert list((tmp_path / "tb").rglob("events.out.tfevents*")), "no TensorBoard log"
    table = json.loads((tmp_path / "comparison.json").read_text())
    assert set(table) == {"ppo", "mpc"}
    # save/load round trip: a loaded model, saved again and reloaded, gives identical actions
    import shutil

    import gymnasium as gym

    import occlusion_ibvs_env  # noqa: F401
    from agents.policy import load_policy

    policy = load_policy(tmp_path / "model.zip")
    copy = tmp_path / "copy"
    copy.mkdir()
    policy.model.save(str(copy / "model"))
    for side in ("model_vecnormalize.npz", "model_policy.yaml"):
        shutil.copy(tmp_path / side, copy / side)
    reloaded = load_policy(copy / "model.zip")
    env = gym.make("OcclusionIBVS-v0")
    obs, _ = env.reset(seed=0)
    for _ in range(20):
        a1, a2 = policy.act(obs), reloaded.act(obs)
        np.testing.assert_array_equal(a1, a2)
        assert a1.shape == (6,) and np.all(np.abs(a1) <= 1.0)
        obs, *_ = env.step(a1)


def test_ctrl_c_still_saves_the_model_and_logs(tmp_path):
    import signal
    import time

    proc = subprocess.Popen([sys.executable, "train.py", "--total-timesteps", "1000000", "--n-envs", "2",
                             "--out", str(tmp_path), "--no-progress"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while time.time() < deadline and not list((tmp_path / "tb").rglob("events.out.tfevents*")):
        time.sleep(1)
    time.sleep(3)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err[-3000:]
    assert (tmp_path / "model.zip").is_file() and (tmp_path / "model_vecnormalize.npz").is_file()
    result = json.loads((tmp_path / "train_result.json").read_text())
    assert result["interrupted"] is True and 0 < result["timesteps"] < 1_000_000
    assert "interrupted" in out


def test_train_bad_config_and_cuda_request_exit_with_message(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("n_envs: -3\n")
    r = subprocess.run([sys.executable, "train.py", "--config", str(bad), "--out", str(tmp_path / "x")], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "n_envs" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    import torch

    if not torch.cuda.is_available():
        r = _train(tmp_path / "cuda", "--device", "cuda")
        assert r.returncode != 0 and "CUDA" in r.stderr


def test_shipped_policy_passes_a_short_evaluation(tmp_path):
    """models/ppo_prcbc.zip behind the PrCBC shield: 5 seeded episodes, no 3-D occlusion."""
    from agents.evaluation import EvalConfig, run_evaluation

    cfg = EvalConfig(episodes=5, seed=0, controller=f"ppo:{ROOT / 'models/ppo_prcbc.zip'}", shield="prcbc",
                     shield_params={"confidence": 0.9}, env_config=str(ROOT / "configs/env/default.yaml"),
                     workers=1)
    summary = run_evaluation(cfg, tmp_path, progress=False, plots=False)
    assert summary["occlusion_episodes"] == 0, summary
    assert summary["success_rate"] >= 0.8, summary


@pytest.mark.slow
def test_train_subproc_vec_env_tiny_budget(tmp_path):
    """train.py with ``vec_env: subproc`` (one SubprocVecEnv worker per env, each with its own
    PrCBCSafetyWrapper; the default before the native vector env): it trains, evaluates
    (EvalCallback on one wrapped env, its episodes one after another), saves and compares."""
    cfg = tmp_path / "subproc.yaml"
    text = (ROOT / "configs" / "train" / "ppo_prcbc.yaml").read_text()
    text = text.replace("eval_freq: 20000", "eval_freq: 1024").replace("vec_env: native", "vec_env: subproc")
    assert "eval_freq: 1024" in text and "vec_env: subproc" in text
    cfg.write_text(text)
    out = tmp_path / "run"
    r = _train(out, "--config", str(cfg))
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads((out / "train_result.json").read_text())
    assert result["timesteps"] >= 2048 and set(result["comparison"]) == {"ppo", "mpc"}
    assert np.load(out / "eval" / "evaluations.npz")["results"].shape[1] == 5  # eval_episodes per evaluation
    monitors = sorted(p.name for p in (out / "monitor").glob("*.csv"))
    assert monitors and not any(name.startswith("native") for name in monitors), monitors


def test_shipped_image_ready_policy_passes_a_short_image_mode_evaluation(tmp_path):
    """models/ppo_prcbc_absent.zip (trained with the out-of-view sphere absent) on image
    features behind the calibrated prcbc_robust: 5 seeded episodes, no 3-D occlusion."""
    import json

    from agents.evaluation import EvalConfig, run_evaluation

    cal = json.loads((ROOT / "benchmarks/results/perception/summary_scale0.5.json").read_text())["calibration"]
    sp = {"confidence": 0.9, "noise_std": cal["by_sigma"]["0.9"]["noise_std_px"] / 800.0,
          "invalid_margin_px": cal["invalid_margin_px_conformal_0.99"]}
    cfg = EvalConfig(episodes=5, seed=0, controller=f"ppo:{ROOT / 'models/ppo_prcbc_absent.zip'}",
                     shield="prcbc_robust", shield_params=sp, workers=1,
                     env_overrides={"features_from": "image", "image_scale": 0.5})
    summary = run_evaluation(cfg, tmp_path, progress=False, plots=False)
    assert summary["occlusion_episodes"] == 0, summary
    assert summary["success_rate"] >= 0.6, summary
