"""The three scripts as a careless user meets them: bad --out, reused run folders, missing or
truncated or crafted model files, bad names, Ctrl-C, SIGKILL, --help; and the small facts
(progress rate text, plot legends and time axes, the 50-trial figure)."""

import base64
import csv
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

import demo
import evaluate
import train

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "ppo_prcbc.zip"
#: The cheapest real evaluation: IBVS without a shield, one short episode, in-process.
TINY_EVAL = ["--controller", "ibvs", "--shield", "none", "--episodes", "1", "--max-steps", "5", "--workers", "1",
             "--no-progress"]
SCRIPTS = {"train.py": train, "evaluate.py": evaluate, "demo.py": demo}
#: Arguments that make each script's real run short, should the --out check let it start.
CHEAP = {"train.py": ["--total-timesteps", "64", "--n-envs", "1", "--compare-episodes", "0", "--max-steps", "5",
                      "--no-progress"],
         "evaluate.py": TINY_EVAL, "demo.py": ["--early-step", "1"]}


def _main(script, argv, capsys):
    rc = SCRIPTS[script].main(argv)
    err = capsys.readouterr().err
    return rc, err


def _one_line(err):
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


def _tree(path):
    return sorted(str(p.relative_to(path)) for p in Path(path).rglob("*"))


# ---------------------------------------------------------------------- --help
@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_every_flag_has_a_help_text_with_its_default(script):
    parser = SCRIPTS[script].build_parser()
    for action in parser._actions:
        if action.dest == "help":
            continue
        assert action.help and "default" in action.help, (script, action.option_strings, action.help)
    assert "%(default)" not in parser.format_help()


# ---------------------------------------------------------------------- --out
def _unwritable_dir(tmp_path):
    d = tmp_path / "readonly"
    d.mkdir()
    d.chmod(0o500)
    if os.access(d, os.W_OK):  # root: permission bits do not stop it, a pseudo file system does
        d.chmod(0o700)
        return Path("/proc") / "run_here"
    return d / "run"


@pytest.mark.parametrize("script", sorted(SCRIPTS))
@pytest.mark.parametrize("case", ["existing file", "under a file", "unwritable"])
def test_bad_out_gives_one_line_exit_2_and_writes_nothing(script, case, tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("keep me\n")
    out = {"existing file": f, "under a file": f / "sub" / "run", "unwritable": _unwritable_dir(tmp_path)}[case]
    before = _tree(tmp_path)
    try:
        rc, err = _main(script, ["--out", str(out), *CHEAP[script]], capsys)
    finally:
        if (tmp_path / "readonly").exists():
            (tmp_path / "readonly").chmod(0o700)
    line = _one_line(err)
    assert rc == 2 and line.startswith(f"{script}: error: --out") and str(out) in line, err
    assert _tree(tmp_path) == before and f.read_text() == "keep me\n"
    assert not out.exists() or out == f


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_empty_out_is_refused_and_nothing_lands_in_the_working_directory(script, tmp_path, capsys, monkeypatch):
    (tmp_path / "configs").symlink_to(ROOT / "configs")  # relative config paths resolve as from the repo
    monkeypatch.chdir(tmp_path)
    rc, err = _main(script, ["--out", "", *CHEAP[script]], capsys)
    assert rc == 2 and "--out is empty" in _one_line(err), err
    assert _tree(tmp_path) == ["configs"]


def test_existing_run_folder_is_refused_unless_overwrite_which_clears_it(tmp_path, capsys):
    out = tmp_path / "run"
    assert _main("evaluate.py", ["--out", str(out), *TINY_EVAL], capsys)[0] == 0
    (out / "tb_stale_run").mkdir()
    (out / "tb_stale_run" / "events.out.tfevents.old").write_text("stale")
    before = _tree(out)
    rc, err = _main("evaluate.py", ["--out", str(out), *TINY_EVAL], capsys)
    assert rc == 2 and "already holds files" in _one_line(err) and "--overwrite" in err
    assert _tree(out) == before
    rc, err = _main("evaluate.py", ["--out", str(out), "--overwrite", *TINY_EVAL], capsys)
    assert rc == 0, err
    assert not (out / "tb_stale_run").exists() and (out / "summary.json").is_file()


def test_overwrite_never_empties_a_folder_that_is_not_a_run_folder(tmp_path, capsys):
    (tmp_path / "thesis.tex").write_text("precious")
    rc, err = _main("evaluate.py", ["--out", str(tmp_path), "--overwrite", *TINY_EVAL], capsys)
    assert rc == 2 and "not a run folder" in _one_line(err)
    assert (tmp_path / "thesis.tex").read_text() == "precious"


# ---------------------------------------------------------------------- model files
def test_a_misspelt_ppo_controller_param_is_refused(tmp_path):
    from agents.errors import ConfigError
    from agents.policy import load_policy

    with pytest.raises(ConfigError, match="devcie"):
        load_policy(MODEL, devcie="cuda")


def test_missing_model_is_reported_before_anything_is_written(tmp_path, capsys):
    out = tmp_path / "run"
    rc, err = _main("evaluate.py", ["--controller", f"ppo:{tmp_path / 'missing.zip'}", "--out", str(out),
                                    "--episodes", "1", "--no-progress"], capsys)
    assert rc == 2 and "missing.zip" in _one_line(err) and "does not exist" in err
    assert not out.exists()


def _model_copy(tmp_path, name="m"):
    d = tmp_path / name
    d.mkdir()
    for f in MODEL.parent.glob("ppo_prcbc*"):
        shutil.copy(f, d / f.name)
    return d / "ppo_prcbc.zip"


@pytest.mark.parametrize("which", ["zip", "npz"])
def test_truncated_model_file_gives_one_line_naming_it(which, tmp_path, capsys):
    model = _model_copy(tmp_path)
    victim = model if which == "zip" else model.with_name("ppo_prcbc_vecnormalize.npz")
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 3])
    out = tmp_path / "run"
    rc, err = _main("evaluate.py", ["--controller", f"ppo:{model}", "--out", str(out), "--episodes", "1",
                                    "--no-progress"], capsys)
    assert rc == 2 and str(victim) in _one_line(err) and "truncated" in err, err
    assert not out.exists()


class _Evil:
    """Unpickling this creates the file ``path``: what a crafted pickle can do."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _rewrite_zip_data(model, edit):
    with zipfile.ZipFile(model) as z:
        entries = {n: z.read(n) for n in z.namelist()}
    data = json.loads(entries["data"])
    edit(data)
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(model, "w") as z:
        for n, b in entries.items():
            z.writestr(n, b)


def test_loading_a_crafted_model_folder_runs_no_code(tmp_path):
    import cloudpickle
    from stable_baselines3 import PPO

    from agents.errors import ModelFileError
    from agents.policy import load_policy

    marker = tmp_path / "pwned"
    evil = base64.b64encode(cloudpickle.dumps(_Evil(marker))).decode()
    # 1. a pickled VecNormalize beside the model: refused without --trust-pickle
    model = _model_copy(tmp_path, "pkl")
    model.with_name("ppo_prcbc_vecnormalize.npz").unlink()
    model.with_name("ppo_prcbc_vecnormalize.pkl").write_bytes(pickle.dumps(_Evil(marker)))
    with pytest.raises(ModelFileError, match="--trust-pickle"):
        load_policy(model)
    assert not marker.exists()
    # 2. a pickle in a serialized zip entry that the project rebuilds: never unpickled
    model = _model_copy(tmp_path, "space")
    _rewrite_zip_data(model, lambda d: d["observation_space"].update({":serialized:": evil}))
    policy = load_policy(model)
    assert not marker.exists()
    np.testing.assert_array_equal(policy.act(_obs()), load_policy(MODEL).act(_obs()))
    with pytest.raises(ValueError):  # the craft is real: stable-baselines3's own loading runs it
        PPO.load(str(model), device="cpu")
    assert marker.exists()
    marker.unlink()
    # 3. a serialized entry the project does not know: refused, not unpickled
    model = _model_copy(tmp_path, "extra")
    _rewrite_zip_data(model, lambda d: d.update({"surprise": {":type:": "x", ":serialized:": evil}}))
    with pytest.raises(ModelFileError, match="surprise"):
        load_policy(model)
    assert not marker.exists()


def _obs():
    import gymnasium as gym

    import occlusion_ibvs_env  # noqa: F401

    env = gym.make("OcclusionIBVS-v0")
    obs, _ = env.reset(seed=3)
    env.close()
    return obs


def test_normalizer_matches_vecnormalize_and_round_trips(tmp_path):
    import gymnasium as gym
    from gymnasium import spaces
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from agents.policy import ObsNormalizer, load_normalizer, save_normalizer

    class Env(gym.Env):
        observation_space = spaces.Dict({"a": spaces.Box(-5, 5, (3,), np.float32),
                                         "b": spaces.Box(-5, 5, (2,), np.float32)})
        action_space = spaces.Box(-1, 1, (1,), np.float32)

    vn = VecNormalize(DummyVecEnv([Env]), clip_obs=2.5, epsilon=1e-3)
    rng = np.random.default_rng(7)
    for k in ("a", "b"):
        n = vn.obs_rms[k].mean.shape
        vn.obs_rms[k].mean, vn.obs_rms[k].var = rng.normal(size=n), rng.uniform(0.01, 2.0, size=n)
        vn.obs_rms[k].count = 123.0
    norm = ObsNormalizer.from_vecnormalize(vn)
    path = save_normalizer(norm, tmp_path / "s.npz")
    loaded = load_normalizer(path)
    for _ in range(20):
        obs = {k: rng.normal(scale=3.0, size=vn.obs_rms[k].mean.shape).astype(np.float32) for k in ("a", "b")}
        want = vn.normalize_obs(obs)
        for got in (norm.normalize_obs(obs), loaded.normalize_obs(obs)):
            for k in obs:
                np.testing.assert_array_equal(got[k], want[k])
                assert got[k].dtype == np.float32
    assert loaded.count == {"a": 123.0, "b": 123.0} and loaded.clip_obs == 2.5 and loaded.epsilon == 1e-3
    with np.load(path, allow_pickle=False) as z:  # plain arrays only
        assert all(z[k].dtype != object for k in z.files)


def test_spaces_round_trip_through_plain_data():
    import gymnasium as gym
    import yaml

    import occlusion_ibvs_env  # noqa: F401
    from agents.errors import ModelFileError
    from agents.policy import space_from_data, space_to_data

    env = gym.make("OcclusionIBVS-v0")
    for space in (env.observation_space, env.action_space):
        data = yaml.safe_load(yaml.safe_dump(space_to_data(space)))
        assert space_from_data(data) == space
    env.close()
    with pytest.raises(ModelFileError):
        space_from_data({"type": "Discrete", "n": 3})


# ---------------------------------------------------------------------- one error path
def test_demo_bad_shield_is_one_line_like_evaluate(tmp_path, capsys):
    for script in ("demo.py", "evaluate.py"):
        rc, err = _main(script, ["--shield", "bogus", "--out", str(tmp_path / script)], capsys)
        line = _one_line(err)
        assert rc == 2 and line.startswith(f"{script}: error:") and "bogus" in line, err
        assert not (tmp_path / script).exists()


def test_demo_bad_scene_is_one_line_naming_the_scenes(tmp_path, capsys):
    rc, err = _main("demo.py", ["--scene", "OcclusionIBVS-Nope-v0", "--out", str(tmp_path / "d")], capsys)
    line = _one_line(err)
    assert rc == 2 and "OcclusionIBVS-Nope-v0" in line and "OcclusionIBVS-Pass-v0" in line, err
    assert not (tmp_path / "d").exists()


def test_a_bug_raising_valueerror_keeps_its_traceback(tmp_path, monkeypatch, capsys):
    import agents.evaluation

    def buggy(*_a, **_k):
        raise ValueError("a genuine bug deep inside")

    monkeypatch.setattr(agents.evaluation, "summarize", buggy)
    with pytest.raises(ValueError, match="genuine bug"):
        evaluate.main(["--out", str(tmp_path / "run"), *TINY_EVAL])


def test_user_errors_are_the_documented_tuple():
    from agents import cli
    from agents.errors import USER_ERRORS, ConfigError, ModelFileError, OutputDirError, UserError
    from occlusion_ibvs_env import ConfigError as EnvConfigError
    from safety import ConfigError as ShieldConfigError

    assert set(USER_ERRORS) == {UserError, EnvConfigError, ShieldConfigError}
    for cls in (ConfigError, ModelFileError, OutputDirError):
        assert issubclass(cls, UserError) and issubclass(cls, ValueError)
    assert issubclass(ConfigError, EnvConfigError)
    for err in (ShieldConfigError("bad"), EnvConfigError("bad reset option")):
        assert cli.run_main("x", lambda err=err: (_ for _ in ()).throw(err)) == 2
    with pytest.raises(TypeError):
        cli.run_main("x", lambda: (_ for _ in ()).throw(TypeError("bug")))
    assert cli.run_main("x", lambda: (_ for _ in ()).throw(KeyboardInterrupt())) == 130


# ---------------------------------------------------------------------- killed processes
def _popen_eval(out, *extra, sigint_ignored=False):
    """``evaluate.py`` in a subprocess; ``sigint_ignored``: start it with SIGINT ignored, as
    a job put in the background by a non-interactive shell (a CI runner) inherits it."""
    def ignore_sigint():
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    return subprocess.Popen([sys.executable, "evaluate.py", "--controller", "ibvs", "--shield", "prcbc",
                             "--episodes", "40", "--max-steps", "60", "--out", str(out), "--no-progress", *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"},
                            preexec_fn=ignore_sigint if sigint_ignored else None)


def _wait_rows(proc, csv_path, n, timeout=120.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"exited early ({proc.returncode}): {proc.stderr.read()[-2000:]}")
        if csv_path.is_file() and len(csv_path.read_text().strip().splitlines()) > n:
            return
        time.sleep(0.2)
    proc.kill()
    pytest.fail(f"fewer than {n} episodes in {timeout} s")


def _rows(csv_path):
    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        assert None not in r and all(v is not None for v in r.values()), r  # complete lines only
    return rows


@pytest.mark.parametrize("workers, sigint_ignored", [(1, False), (2, False), (1, True)])
def test_ctrl_c_writes_a_partial_summary_and_exits_130(workers, sigint_ignored, tmp_path):
    out = tmp_path / "run"
    proc = _popen_eval(out, "--workers", str(workers), sigint_ignored=sigint_ignored)
    _wait_rows(proc, out / "episodes.csv", 2)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr[-3000:]
    assert "Traceback" not in stderr
    line = _one_line(stderr)
    assert line.startswith("evaluate.py: interrupted:") and "summary.json" in line
    summary = json.loads((out / "summary.json").read_text())
    rows = _rows(out / "episodes.csv")
    assert summary["partial"] is True and summary["episodes_planned"] == 40
    assert 2 <= summary["episodes"] == len(rows) < 40


def _descendants(pid):
    """Every process below ``pid`` (children first), from /proc."""
    found, todo = [], [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            kids = (task / "children").read_text().split() if (task / "children").is_file() else []
            for k in map(int, kids):
                found.append(k)
                todo.append(k)
    return found


def _alive(pid):
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has exited


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_sigkill_leaves_no_orphan_workers_and_an_intact_csv(tmp_path):
    out = tmp_path / "run"
    proc = _popen_eval(out, "--workers", "2")
    _wait_rows(proc, out / "episodes.csv", 1)
    kids = _descendants(proc.pid)
    assert len(kids) >= 2, kids  # the pool workers (and multiprocessing's resource tracker)
    proc.kill()
    proc.wait(timeout=10)
    _assert_all_exit(kids, "evaluate.py")
    assert len(_rows(out / "episodes.csv")) >= 1


def _assert_all_exit(pids, what, timeout=15.0):
    deadline = time.time() + timeout
    while time.time() < deadline and any(_alive(k) for k in pids):
        time.sleep(0.2)
    survivors = [k for k in pids if _alive(k)]
    for k in survivors:  # do not leave them behind for the next test
        os.kill(k, signal.SIGKILL)
    assert not survivors, f"orphans still alive after SIGKILL of {what}: {survivors}"


_PARENT = """
import subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", sys.argv[1]])
print(child.pid, flush=True)
time.sleep(600)
"""
_CHILD = """
import os, time
import agents.processes as p
if {poll}:
    p._prctl_pdeathsig = lambda: False  # take the portable fallback
print(p.die_with_parent(os.getppid()), flush=True)
time.sleep(600)  # a worker busy in an episode
"""


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
@pytest.mark.parametrize("poll", [False, True])
def test_a_worker_dies_with_its_killed_parent(poll):
    """The mechanism under the pool and the SubprocVecEnv workers (``train.py``'s workers
    already exit on the closed pipe when idle; this covers one busy in a step)."""
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, _CHILD.format(poll=poll)], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    child = int(parent.stdout.readline())
    mechanism = parent.stdout.readline().strip()  # the child shares the parent's stdout
    assert mechanism == ("poll" if poll else "prctl") and _alive(child)
    parent.kill()
    parent.wait(timeout=10)
    _assert_all_exit([child], "the parent")


# ---------------------------------------------------------------------- real runs, tiny budget
def test_demo_subprocess_writes_the_pictures(tmp_path):
    r = subprocess.run([sys.executable, "demo.py", "--early-step", "5", "--out", str(tmp_path / "d")], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    for name in ("camera_early.png", "camera_final.png", "external.png", "command.txt"):
        assert (tmp_path / "d" / name).is_file(), name
    assert "pictures in" in r.stdout


# ---------------------------------------------------------------------- small facts
def test_progress_text_is_the_overall_rate_and_its_eta():
    from agents.training import progress_text

    assert progress_text(3920, 10_000, 10.0) == "PPO 392 steps/s overall, ETA 0:00:16"
    assert progress_text(1000, 3_601_000, 1.0) == "PPO 1000 steps/s overall, ETA 1:00:00"
    assert progress_text(0, 10, 0.0) == "PPO - steps/s overall, ETA -"


def _figures(monkeypatch):
    import matplotlib.pyplot as plt

    import agents.plots as plots

    plt.close("all")
    monkeypatch.setattr(plots.plt, "close", lambda *_: None)
    return plt


def test_episode_plots_have_a_square_legend_and_a_time_axis_in_seconds(tmp_path, monkeypatch):
    from agents.plots import plot_episode

    plt = _figures(monkeypatch)
    T = 31
    rng = np.random.default_rng(0)
    trace = {"true_features": rng.uniform(-0.2, 0.2, (T, 8)),
             "desired_features": np.tile(rng.uniform(-0.2, 0.2, 8), (T, 1)),
             "features": rng.uniform(-0.2, 0.2, (T, 8)), "obstacle_center": rng.uniform(-0.1, 0.1, (T, 2)),
             "obstacle_radius": np.full(T, 0.05), "min_distance_px": np.linspace(50, 10, T),
             "feature_error_px": np.linspace(40, 1, T), "occluded": np.zeros((T, 4), bool)}
    ctx = {"focal_px": 500.0, "principal_point": (320.0, 240.0), "image_size": (640, 480)}
    plot_episode(trace, tmp_path, ctx, early_step=5, title="t", dt=0.02)
    figs = [plt.figure(n) for n in plt.get_fignums()]
    traj, dis, err = figs
    for ax in traj.axes:
        assert {"start", "desired"} <= {t.get_text() for t in ax.get_legend().get_texts()}
    for fig in (dis, err):
        ax = fig.axes[0]
        assert ax.get_xlabel().startswith("time (s)") and "20 ms" in ax.get_xlabel()
        assert ax.lines[0].get_xdata()[-1] == pytest.approx((T - 1) * 0.02)
    assert "t = 0.10 s" in traj.axes[0].get_title()
    plt.close("all")
    with pytest.raises(ValueError, match="dt"):
        plot_episode(trace, tmp_path, ctx, dt=0.0)


def test_trials_plot_names_the_start_position_period_and_shows_the_safety_line(tmp_path, monkeypatch):
    from agents.plots import plot_trials

    plt = _figures(monkeypatch)
    n = 50
    means, stds, mins = list(np.full(n, 40.0)), list(np.full(n, 5.0)), list(np.full(n, 30.0))
    plot_trials([str(i) for i in range(n)], means, stds, mins, tmp_path / "t.png", period=5)
    ax = plt.figure(plt.get_fignums()[0]).axes[0]
    assert "mod 5" in ax.get_xlabel()
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert sum(lab.startswith("start position") for lab in labels) == 5
    bottom, top = ax.get_ylim()
    assert bottom < 0.0 < top and -bottom >= 0.05 * (top - bottom) * 0.9  # the Dis = 0 line is off the edge
    line = [ln for ln in ax.lines if list(ln.get_ydata()) == [0.0, 0.0]][0]
    assert line.get_linewidth() >= 2.0 and line.get_linestyle() == "-"
    plt.close("all")


def test_suite_reads_the_period_from_the_run_config(tmp_path, monkeypatch):
    import yaml

    import agents.plots
    from agents.suite import plot_trials_csv

    seen = {}
    monkeypatch.setattr(agents.plots, "plot_trials", lambda *a, **k: seen.update(k))
    with open(tmp_path / "episodes.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["episode", "dis_mean_px", "dis_var_px", "dis_min_px"])
        w.writeheader()
        w.writerows({"episode": i, "dis_mean_px": 1.0, "dis_var_px": 1.0, "dis_min_px": 0.5} for i in range(10))
    (tmp_path / "config.yaml").write_text(yaml.safe_dump({"reset_options": [{}, {}, {}, {}, {}]}))
    plot_trials_csv(tmp_path / "episodes.csv", tmp_path / "t.png")
    assert seen["period"] == 5


def test_die_with_parent_is_a_no_op_in_the_parent_itself():
    from agents.processes import die_with_parent

    assert die_with_parent(os.getpid()) == "none"



def test_trust_pickle_reads_a_legacy_folder_with_the_same_actions(tmp_path, capsys):
    """A pickled ``VecNormalize`` beside the model: refused by default (one line naming the
    flag), read with ``--trust-pickle``, same statistics as the shipped ``.npz``."""
    import gymnasium as gym
    from gymnasium import spaces
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from agents.policy import load_normalizer, load_policy

    model = _model_copy(tmp_path)
    npz = model.with_name("ppo_prcbc_vecnormalize.npz")
    stats = load_normalizer(npz)
    npz.unlink()

    class Env(gym.Env):
        observation_space = spaces.Dict({k: spaces.Box(-10, 10, np.shape(m), np.float32)
                                         for k, m in stats.mean.items()})
        action_space = spaces.Box(-1, 1, (6,), np.float32)

    vn = VecNormalize(DummyVecEnv([Env]), clip_obs=stats.clip_obs, epsilon=stats.epsilon)
    for k in stats.mean:
        vn.obs_rms[k].mean, vn.obs_rms[k].var, vn.obs_rms[k].count = stats.mean[k], stats.var[k], stats.count[k]
    vn.save(str(model.with_name("ppo_prcbc_vecnormalize.pkl")))
    out = tmp_path / "run"
    argv = ["--controller", f"ppo:{model}", "--shield", "none", "--episodes", "1", "--max-steps", "3", "--workers",
            "1", "--no-progress", "--out", str(out)]
    rc, err = _main("evaluate.py", argv, capsys)
    assert rc == 2 and "--trust-pickle" in _one_line(err) and not out.exists()
    rc, err = _main("evaluate.py", [*argv, "--trust-pickle"], capsys)
    assert rc == 0, err
    obs = _obs()
    np.testing.assert_array_equal(load_policy(model, trust_pickle=True).act(obs), load_policy(MODEL).act(obs))



def test_warmup_kernels_compiles_the_joint_shield_and_the_arm_ground_truth():
    """In a fresh process (nothing compiled yet in it), ``warmup_kernels`` leaves every kernel
    a joint-space episode enters from Python, and the env's compiled step, with a compiled signature, so pool workers
    started after it load them from the cache instead of compiling them each."""
    import subprocess
    import sys

    code = (
        "from agents.processes import warmup_kernels\n"
        "import safety._arm_kernels as a, occlusion_ibvs_env._arm_kernels as b, safety._kernels as k\n"
        "import occlusion_ibvs_env._vector_kernels as v\n"
        "fs = [a.arm_rows, a.joint_problem, a.joint_answer, a.robust_certificate,\n"
        "      b.capsule_clearances, b.capsule_jacobians, b.sigma_min_gradient, k.project, k.gi_qp,\n"
        "      v.step_kernel]\n"
        "assert not any(f.signatures for f in fs)\n"
        "warmup_kernels()\n"
        "missing = [f.__name__ for f in fs if not f.signatures]\n"
        "assert not missing, missing\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
