"""Reliability of the agent side: bad input refused up front, no lost work, run directories that run
no code, corrupt files named.

Cheap by construction: the shipped agents/pretrained is the model under test where a trained model
is needed, and the one training run (the kill -9 test) is tiny (a 16-unit network, no warm start).
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import flexlink_gym  # noqa: F401  (registers FlexLink-v0)
from flexlink_gym import wrappers

ROOT = Path(__file__).resolve().parents[1]
PRETRAINED = ROOT / "agents" / "pretrained"
TINY = ["--n-envs", "4", "--hyperparams", "n_steps=64", "batch_size=128", "n_epochs=2", "policy_kwargs={net_arch: [16]}",
        "warm_start=null", "--no-progress-bar"]


def _copy_run(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    for name in ("config.yml", "model.zip", "vecnormalize.json"):
        shutil.copyfile(PRETRAINED / name, run / name)
    return run


class _WriteMarker:
    """A pickle payload: unpickling it writes a marker file."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (Path.write_text, (Path(self.marker), "the payload ran"))


def _payload(marker: Path) -> bytes:
    import cloudpickle

    return cloudpickle.dumps(_WriteMarker(marker))


# --- run directories that cannot run code ----------------------------------------------------------


def test_the_shipped_run_loads_safely_and_equals_sb3s_own_load():
    """agents/pretrained holds no pickles; the safe load gives the weights SB3's PPO.load gives."""
    from stable_baselines3 import PPO

    from agents import load_policy

    assert not list(PRETRAINED.rglob("*.pkl"))
    policy = load_policy(PRETRAINED)
    reference = PPO.load(PRETRAINED / "model.zip", device="cpu")
    ours, theirs = policy.model.policy.state_dict(), reference.policy.state_dict()
    assert ours.keys() == theirs.keys()
    for key in theirs:
        assert np.array_equal(ours[key].numpy(), theirs[key].numpy()), key
    assert policy.model.policy_kwargs == reference.policy_kwargs
    assert policy.model.observation_space == reference.observation_space


def test_a_crafted_run_directory_runs_no_code(tmp_path):
    """Pickle payloads in vecnormalize.pkl, in the model zip's data and in its policy.pth: none runs."""
    from agents import load_policy

    marker = tmp_path / "marker.txt"
    run = _copy_run(tmp_path)
    # 1. a VecNormalize pickle beside the model: refused before anything is read
    (run / "vecnormalize.pkl").write_bytes(_payload(marker))
    with pytest.raises(ValueError, match=r"holds pickles \['vecnormalize.pkl'\].*trusted=True"):
        load_policy(run)
    assert not marker.exists()
    (run / "vecnormalize.pkl").unlink()

    # 2. the payload as the zip's pickled policy_class (SB3 would cloudpickle.loads it)
    def rewrite_zip(edit):
        src = run / "model.zip"
        entries = {n: zipfile.ZipFile(src).read(n) for n in zipfile.ZipFile(src).namelist()}
        edit(entries)
        with zipfile.ZipFile(src, "w") as z:
            for n, b in entries.items():
                z.writestr(n, b)

    def poison(entries, key):
        data = json.loads(entries["data"])
        data[key] = {":type:": "<class 'type'>", ":serialized:": base64.b64encode(_payload(marker)).decode()}
        entries["data"] = json.dumps(data).encode()

    rewrite_zip(lambda e: poison(e, "policy_class"))
    policy = load_policy(run)  # the entry is rebuilt from config.yml, never unpickled
    assert not marker.exists()
    assert type(policy.model.policy).__name__ == "ActorCriticPolicy"

    # 3. an extra pickled entry the harness does not know: refused, not unpickled
    rewrite_zip(lambda e: poison(e, "surprise"))
    with pytest.raises(ValueError, match=r"model.zip' holds pickled entries \['surprise'\]"):
        load_policy(run)
    assert not marker.exists()

    # 4. a policy.pth that is a pickle of the payload: torch.load(weights_only=True) refuses it
    shutil.copyfile(PRETRAINED / "model.zip", run / "model.zip")
    rewrite_zip(lambda e: e.update({"policy.pth": _payload(marker)}))
    with pytest.raises(ValueError, match="model.zip"):
        load_policy(run)
    assert not marker.exists()


def test_trusted_loads_a_pickled_run(tmp_path):
    """trusted=True reads an SB3-pickled VecNormalize (what older runs and RL Zoo write)."""
    from agents import load_policy
    from agents.run_files import load_statistics, statistics_venv
    from agents.policy import read_config

    run = _copy_run(tmp_path)
    vecnorm = load_statistics(run / "vecnormalize.json", statistics_venv(read_config(run)))
    vecnorm.save(str(run / "vecnormalize.pkl"))
    (run / "vecnormalize.json").unlink()
    with pytest.raises(ValueError, match="trusted=True"):
        load_policy(run)
    policy = load_policy(run, trusted=True)
    np.testing.assert_array_equal(policy.vecnormalize.obs_rms.var, vecnorm.obs_rms.var)


def test_the_converter_keeps_the_normalisation_bit_for_bit(tmp_path):
    """`convert_run` turns SB3 VecNormalize pickles into JSON; the JSON statistics normalise a batch of
    observations (clipped ones included) to the very same float32 bits as the pickle."""
    import pickle

    from agents import load_policy
    from agents.policy import read_config
    from agents.run_files import convert_run, load_statistics, statistics_venv

    run = _copy_run(tmp_path)
    venv = statistics_venv(read_config(run))
    vecnorm = load_statistics(run / "vecnormalize.json", venv)
    rng = np.random.default_rng(1)
    vecnorm.obs_rms.mean = vecnorm.obs_rms.mean + rng.normal(size=vecnorm.obs_rms.mean.shape) / 3  # new bits
    vecnorm.save(str(run / "vecnormalize.pkl"))
    (run / "vecnormalize.json").unlink()
    assert convert_run(run, verbose=False) == [run / "vecnormalize.json"]
    assert not (run / "vecnormalize.pkl").exists()
    obs = rng.normal(scale=50.0, size=(500, vecnorm.obs_rms.mean.size)).astype(np.float32)
    with open(tmp_path / "ref.pkl", "wb") as f:
        pickle.dump(vecnorm, f)
    expected = vecnorm.normalize_obs(obs)
    assert np.abs(expected).max() == vecnorm.clip_obs  # the batch exercises the clipping
    got = load_policy(run).vecnormalize.normalize_obs(obs)
    assert got.dtype == expected.dtype and np.array_equal(got, expected)


def test_corrupt_files_name_the_file(tmp_path):
    from agents import load_policy

    run = _copy_run(tmp_path)
    data = (run / "model.zip").read_bytes()
    (run / "model.zip").write_bytes(data[: len(data) // 2])
    # the cut leaves the central directory of policy.optimizer.pth, itself a zip, as the last one in the file
    with pytest.raises(ValueError, match=r"model.zip' is not a valid SB3 model: no 'data' entry \(truncated"):
        load_policy(run)
    (run / "model.zip").write_bytes(data[:100])
    with pytest.raises(ValueError, match=r"model.zip' is not a valid SB3 model: not a zip file"):
        load_policy(run)
    shutil.copyfile(PRETRAINED / "model.zip", run / "model.zip")
    (run / "vecnormalize.json").write_text('{"format": "flexlink-vecnormalize-1", "norm_obs": tr')
    with pytest.raises(ValueError, match=r"vecnormalize.json' is not valid normaliser statistics: not readable JSON"):
        load_policy(run)
    stats = json.loads((PRETRAINED / "vecnormalize.json").read_text())
    stats["obs_rms"]["var"][0] = -1.0
    (run / "vecnormalize.json").write_text(json.dumps(stats))
    with pytest.raises(ValueError, match=r"vecnormalize.json' is not valid normaliser statistics: obs_rms needs"):
        load_policy(run)
    (run / "vecnormalize.json").unlink()
    (run / "vecnormalize.pkl").write_bytes(b"\x80\x05not a pickle")
    with pytest.raises(ValueError, match=r"vecnormalize.pkl' is not a valid VecNormalize pickle"):
        load_policy(run, trusted=True)


# --- wrappers and env kwargs --------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "MountainCarContinuous-v0"])
@pytest.mark.parametrize("wrapper, kwargs", [
    (wrappers.GravityFeedforwardAction, {}), (wrappers.TorqueRateAction, {"max_torque_rate": 1.0}),
    (wrappers.AgentObservation, {}), (wrappers.EpisodeMetrics, {}), (wrappers.PrecisionReward, {}),
])
def test_every_wrapper_refuses_an_env_that_is_not_flexlink(env_id, wrapper, kwargs):
    env = gym.make(env_id)
    with pytest.raises(ValueError, match=rf"{wrapper.__name__}: env='{env_id}' is invalid: expected a FlexLink-v0 env"):
        wrapper(env, **kwargs)


@pytest.mark.parametrize("wrapper, kwargs", [
    (wrappers.VectorGravityFeedforwardAction, {}), (wrappers.VectorTorqueRateAction, {"max_torque_rate": 1.0}),
    (wrappers.VectorAgentObservation, {}), (wrappers.VectorEpisodeMetrics, {}), (wrappers.VectorPrecisionReward, {}),
])
def test_every_vector_wrapper_refuses_an_env_that_is_not_flexlink(wrapper, kwargs):
    venv = gym.make_vec("Pendulum-v1", num_envs=2, vectorization_mode="sync")
    with pytest.raises(ValueError, match=rf"{wrapper.__name__}: env=.* is invalid: expected a FlexLink-v0 env"):
        wrapper(venv, **kwargs)


@pytest.mark.parametrize("make", [lambda: gym.make("FlexLink-v0", w_bandd=1.0),
                                  lambda: gym.make_vec("FlexLink-v0", num_envs=2, w_bandd=1.0)])
def test_an_unknown_env_kwarg_lists_the_valid_names(make):
    with pytest.raises(ValueError, match=r"unknown FlexLink-v0 kwarg\(s\) 'w_bandd' \(did you mean 'w_band'\?\): "
                                         r"expected some of \[.*'max_torque'.*'w_band'"):
        make()


# --- every CLI checks before it computes ------------------------------------------------------------------


def test_evaluate_checks_its_output_directory_first(tmp_path, capsys):
    from agents.evaluate import main

    for out in ("/proc/x", str(tmp_path / "file.txt")):
        (tmp_path / "file.txt").write_text("")
        start = time.perf_counter()
        with pytest.raises(SystemExit) as exc:
            main([str(PRETRAINED), "--out", out, "--quick"])
        assert exc.value.code == 2 and time.perf_counter() - start < 30  # refused before the evaluation
        assert f"--out={out!r} is invalid" in capsys.readouterr().err


def test_studies_check_their_output_directory_and_jobs(tmp_path, capsys):
    from flexlink_gym.studies import main

    (tmp_path / "file.txt").write_text("")
    for argv, message in ((["--out", str(tmp_path / "file.txt")], "it exists and is not a directory"),
                          (["--out", "/proc/x/y"], "cannot write"),
                          (["--out", str(tmp_path), "--jobs", "100000"], "--jobs='100000' is invalid")):
        with pytest.raises(SystemExit):
            main(argv)
        assert message in capsys.readouterr().err


def test_sweep_refuses_bad_output_and_search_spaces_before_ray(tmp_path, capsys):
    from agents.sweep import cli as sweep
    from agents.sweep.trial import load_search_space

    (tmp_path / "file.txt").write_text("")
    with pytest.raises(SystemExit):
        sweep.main(["--seeds", "0", "--out", str(tmp_path / "file.txt")])
    assert "it exists and is not a directory" in capsys.readouterr().err

    bad_yaml = tmp_path / "bad.yml"
    bad_yaml.write_text("space: {learning_rate: {loguniform: [1e-4, 3e-3]}\n  oops: [")
    with pytest.raises(ValueError, match="bad.yml' is invalid: not valid YAML"):
        load_search_space(bad_yaml)
    strings = tmp_path / "strings.yml"  # YAML 1.1 reads 1e-4 and 3e-3 as strings
    strings.write_text("space:\n  learning_rate: {loguniform: [1e-4, 3e-3]}\n")
    space, _ = load_search_space(strings)
    assert space["learning_rate"]["loguniform"] == [1e-4, 3e-3]
    unknown = tmp_path / "unknown.yml"
    unknown.write_text("space:\n  learning_rat: {loguniform: [1.0e-4, 3.0e-3]}\n")
    with pytest.raises(ValueError, match=r"unknown hyperparameter\(s\) \['learning_rat'\]"):
        load_search_space(unknown)
    with pytest.raises(SystemExit):  # through the CLI: refused before Ray starts
        sweep.main(["--search", "optuna", "--trials", "1", "--out", str(tmp_path / "s"), "--search-space", str(unknown)])
    assert "learning_rat" in capsys.readouterr().err and not (tmp_path / "s").exists()


# --- no lost work -----------------------------------------------------------------------------------------


def _train(*args, timeout=240):
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def test_resume_of_a_run_with_no_save_says_how_to_start_over(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    shutil.copyfile(PRETRAINED / "config.yml", run / "config.yml")  # as a run killed in its warm start leaves it
    res = _train("--resume", str(run), "--no-eval")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "has no saved model yet" in res.stderr and f"--out {run} --overwrite" in res.stderr


def test_wall_clock_checkpoints_without_step_checkpoints(tmp_path):
    """RunCheckpoint saves when its clock says `checkpoint_seconds` have passed, with no step interval."""
    from stable_baselines3 import PPO

    from agents.callbacks import RunCheckpoint
    from agents.run_dir import RunDir
    from agents.vec_env import make_training_env

    now = [0.0]

    def clock():  # a fake clock: 40 s later at each reading
        now[0] += 40.0
        return now[0]

    venv = make_training_env(2, seed=0, normalize={"norm_obs": True, "norm_reward": False})
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, policy_kwargs={"net_arch": [8]}, seed=0,
                device="cpu")
    cb = RunCheckpoint(tmp_path, n_envs=2, checkpoint_freq=None, checkpoint_seconds=60.0, clock=clock)
    model.learn(128, callback=cb)
    # read at the start (40 s) and at the rollout starts of 0, 32, 64, 96 steps (80, 120, 200, 240 s), once
    # more after each save (160, 280 s): 60 s have passed at 32 steps (120 - 40) and at 96 (240 - 160)
    assert cb.saved == [32, 96]
    for steps in cb.saved:
        model_path, stats_path = RunDir(tmp_path).checkpoint(steps)
        assert model_path.is_file() and json.loads(stats_path.read_text())["format"] == "flexlink-vecnormalize-1"


def test_kill_9_loses_at_most_the_checkpoint_interval_and_resume_completes(tmp_path):
    """A train.py run killed with SIGKILL after a wall-clock checkpoint resumes from it to the end."""
    from agents.run_dir import RunDir

    run = tmp_path / "run"
    total = 40960
    proc = subprocess.Popen([sys.executable, str(ROOT / "train.py"), "--timesteps", str(total), "--out", str(run),
                             "--no-eval", "--checkpoint-seconds", "0.5", "--eval-freq", "1000000", *TINY],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not RunDir(run).saved_checkpoints() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert proc.poll() is None, "the run ended before it could be killed: " + proc.stderr.read()[-2000:]
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    saved = [s for s, _ in RunDir(run).saved_checkpoints()]
    assert saved and saved[-1] < total
    assert not list(RunDir(run).checkpoints.glob(".partial_*"))  # no half-written zip is taken for a save
    res = _train("--resume", str(run), "--no-eval")
    assert res.returncode == 0, res.stderr[-3000:]
    state = json.loads(RunDir(run).state.read_text())
    assert state["finished"] is True and state["num_timesteps"] == total


@pytest.mark.parametrize("stage, wait_for, says", [
    ("warm start", "warm start: solving", "interrupted during the warm start: no model was saved"),
    ("final evaluation", "trained ", "interrupted during the final evaluation: the trained model is saved"),
])
def test_ctrl_c_at_every_stage_says_what_was_saved(tmp_path, stage, wait_for, says):
    run = tmp_path / "run"
    warm = "warm_start={manoeuvres: 1, rollouts: 2, epochs: 2}" if stage == "warm start" else "warm_start=null"
    cmd = [sys.executable, str(ROOT / "train.py"), "--timesteps", "256", "--out", str(run), "--quick-eval",
           *TINY[:-2], warm, "--no-progress-bar"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "FLEXLINK_CACHE_DIR": str(tmp_path / "empty_cache")}
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        for line in proc.stdout:
            if line.startswith(wait_for):
                break
        time.sleep(1.0)
        assert proc.poll() is None, f"ended before the {stage} could be interrupted"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-3000:]
    assert says in err and "Traceback" not in err, err[-3000:]
    if stage == "final evaluation":
        assert (run / "model.zip").is_file() and f"python -m agents.evaluate {run}" in err
    else:
        assert not (run / "model.zip").exists() and "--overwrite" in err
