"""The SB3 side: the vector-env adapter, train.py end to end, resume, Ctrl-C, load_policy, evaluation.

Kept small (tiny networks, a few thousand steps): the training quality is measured by the
evaluation benchmark, not here.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import flexlink_gym  # noqa: F401  (registers FlexLink-v0)
from flexlink_gym import FiniteElementLink, FlexibleLink, LinkParams
from flexlink_gym.metrics import METRIC_NAMES

from stable_baselines3.common.utils import check_for_correct_spaces  # noqa: E402
from stable_baselines3.common.vec_env import VecCheckNan  # noqa: E402

from agents import config as cfg  # noqa: E402
from agents.evaluate import CONTROLLERS  # noqa: E402
from flexlink_gym.fe_plant import ModalProjection  # noqa: E402
from agents.vec_env import GymnasiumVecEnv, make_native_vec_env, make_training_env  # noqa: E402
from flexlink_gym.wrappers import VectorGravityFeedforwardAction, VectorPrecisionReward  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--n-envs", "4", "--hyperparams", "n_steps=64", "batch_size=128", "n_epochs=2", "policy_kwargs={net_arch: [16]}",
        "warm_start=null", "--no-progress-bar"]


def run_train(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "PYTHONUNBUFFERED": "1"})


# --- the adapter --------------------------------------------------------------------------------


def test_adapter_matches_make_vec_transition_by_transition():
    """Same seed, same actions: GymnasiumVecEnv returns make_vec's SAME_STEP transitions in SB3's layout."""
    n, steps = 3, 230  # past the 200-step time limit, with failures from large random torques
    raw = make_native_vec_env(n)
    sb3 = GymnasiumVecEnv(make_native_vec_env(n))
    sb3.seed(7)
    obs_sb3 = sb3.reset()
    obs_raw, _ = raw.reset(seed=7)
    np.testing.assert_array_equal(obs_sb3, obs_raw)
    rng = np.random.default_rng(0)
    ended = truncated_seen = failed_seen = 0
    for _ in range(steps):
        action = rng.uniform(-50.0, 50.0, size=(n, 1)).astype(np.float32)
        action[0] = 50.0  # sub-env 0 spins up until it fails (hub rate limit); the others time out
        obs_raw, rew_raw, term, trunc, info = raw.step(action)
        obs, rew, dones, infos = sb3.step(action)
        np.testing.assert_array_equal(obs, obs_raw)
        np.testing.assert_array_equal(rew, rew_raw.astype(np.float32))
        np.testing.assert_array_equal(dones, term | trunc)
        assert isinstance(infos, list) and len(infos) == n
        for i in range(n):
            if dones[i]:
                ended += 1
                np.testing.assert_array_equal(infos[i]["terminal_observation"], info["final_obs"][i])
                assert infos[i]["TimeLimit.truncated"] == bool(trunc[i] and not term[i])
                assert infos[i]["time"] == info["final_info"]["time"][i]  # the final step's info, not the reset's
                truncated_seen += infos[i]["TimeLimit.truncated"]
                failed_seen += bool(term[i])
                if term[i]:
                    assert infos[i]["failure"] == info["final_info"]["failure"][i]
                assert sb3.reset_infos[i]["time"] == 0.0
            else:
                assert "terminal_observation" not in infos[i]
                assert infos[i]["tip_deflection"] == info["tip_deflection"][i]
    assert truncated_seen >= 2 and failed_seen >= 1


def test_adapter_passes_sb3_checks_and_ppo_steps_through_it():
    from stable_baselines3 import PPO

    venv = VecCheckNan(make_training_env(4, seed=0, normalize={"norm_obs": True, "norm_reward": True}), raise_exception=True)
    single = gym.make("FlexLink-v0")
    check_for_correct_spaces(venv, single.observation_space, venv.action_space)
    assert venv.action_space.low.tolist() == [-1.0] and venv.action_space.high.tolist() == [1.0]
    assert venv.render_mode is None and venv.num_envs == 4
    obs = venv.reset()
    assert obs.shape == (4, *single.observation_space.shape) and obs.dtype == np.float32
    raw = venv.get_original_obs()
    assert all(single.observation_space.contains(o) for o in raw)
    for _ in range(210):
        obs, rew, dones, infos = venv.step(np.random.default_rng(1).uniform(-1, 1, (4, 1)))
        assert rew.shape == (4,) and dones.dtype == bool and len(infos) == 4
        for i in np.flatnonzero(dones):
            assert "episode" in infos[i] and set(infos[i]["flexlink"]) >= {"residual_vibration", "final_angle_error"}
            assert venv.observation_space.shape == infos[i]["terminal_observation"].shape
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, policy_kwargs={"net_arch": [16]}, seed=0)
    model.learn(128)  # a smoke test of the plumbing (rollout buffer, updates), not of learning
    assert model.num_timesteps == 128


def test_rescale_action_maps_unit_box_to_torque():
    venv = GymnasiumVecEnv(VectorGravityFeedforwardAction(
        make_native_vec_env(4, {"max_torque": 20.0}), feedforward=False))
    assert venv.action_space.low.tolist() == [-1.0] and venv.action_space.high.tolist() == [1.0]
    venv.reset()
    _, _, _, infos = venv.step(np.array([[1.0], [-0.25], [0.5], [3.0]]))
    assert [i["torque"] for i in infos] == [20.0, -5.0, 10.0, 20.0]


def test_gravity_feedforward_holds_the_link_and_shaping_keeps_the_env_reward():
    """With feedforward, action 0 is the holding torque of FlexibleLink (rest stays rest)."""
    link = FlexibleLink(LinkParams())
    native = VectorGravityFeedforwardAction(make_native_vec_env(2))
    assert math.isclose(float(native.torque(np.zeros((1, 1)), np.array([0.4]))[0, 0]), link.holding_torque(0.4),
                        rel_tol=1e-6)  # float32 torque
    venv = GymnasiumVecEnv(VectorPrecisionReward(native, w_angle=1.0, angle_scale=0.05))
    venv.set_options({"theta0": 0.3, "target": 0.3})
    venv.reset()
    for _ in range(20):
        obs, rew, _, infos = venv.step(np.zeros((2, 1)))
    assert np.all(np.abs(obs[:, 0] - 0.3) < 1e-6) and np.all(np.abs(obs[:, 3]) < 1e-4)
    assert np.allclose(rew, [i["env_reward"] for i in infos], atol=1e-5)  # at the target: no shaping cost


# --- configuration ------------------------------------------------------------------------------


def test_zoo_config_values():
    from torch import nn

    hp = cfg.load_hyperparams()
    kwargs = cfg.ppo_kwargs(hp)
    lr = kwargs["learning_rate"]
    assert callable(lr) and lr(1.0) == 3e-4 and math.isclose(lr(0.25), 7.5e-5, rel_tol=1e-12) and lr(0.0) == 0.0
    assert cfg.parse_value("0,0.5") == [0.0, 0.5] and cfg.parse_value("1e-3") == 1e-3 and cfg.parse_value("none") is None
    assert cfg.parse_assignments(["payload_mass_range=0,0.5"], "--env-kwargs") == {"payload_mass_range": [0.0, 0.5]}
    # a zoo-style policy_kwargs on the command line keeps its commas, as it does in a yml
    zoo = "dict(net_arch=dict(pi=[256, 256], vf=[64, 64]), activation_fn=nn.Tanh, log_std_init=-2.0)"
    given = cfg.parse_assignments([f"policy_kwargs={zoo}"], "--hyperparams")["policy_kwargs"]
    assert cfg.resolve_policy_kwargs(given) == {"net_arch": {"pi": [256, 256], "vf": [64, 64]},
                                                "activation_fn": nn.Tanh, "log_std_init": -2.0}
    with pytest.raises(ValueError, match=r"policy_kwargs=\['a', 'b'\] is invalid: expected a mapping"):
        cfg.resolve_policy_kwargs(["a", "b"])
    with pytest.raises(ValueError, match="learning_rate='lin_x'"):
        cfg.parse_schedule("lin_x")
    with pytest.raises(ValueError, match="n_stepz"):
        cfg.validate_hyperparams({"n_stepz": 3})


@pytest.mark.parametrize("yml", sorted(p.name for p in (Path(__file__).resolve().parents[1] / "agents" / "hyperparams").glob("*.yml")
                                        if p.name != "search.yml"))
def test_every_shipped_config_builds_its_agent_network_and_algorithm(yml):
    """Each config train.py takes: its agent's env (the one its policy network is built on) and its SB3
    algorithm and policy, with the network's inputs matching that env's observation (no training)."""
    import torch

    hp = cfg.load_hyperparams(Path(__file__).resolve().parents[1] / "agents" / "hyperparams" / yml)
    agent = cfg.AgentSettings.from_hyperparams(hp)
    venv = make_training_env(2, hp.get("env_kwargs", {}), seed=0, agent=agent)
    kwargs = {k: v for k, v in cfg.ppo_kwargs(hp).items() if k not in ("n_steps", "batch_size")}
    model = cfg.algorithm(hp)(cfg.policy_class(hp), venv, n_steps=8, batch_size=16, seed=0, device="cpu", **kwargs)
    assert type(model).__name__ == ("RecurrentPPO" if hp.get("policy") == cfg.RECURRENT_POLICY else "PPO")
    obs = torch.as_tensor(venv.reset())
    assert model.policy.observation_space.shape == obs.shape[1:]
    assert np.isfinite(model.predict(obs.numpy(), deterministic=True)[0]).all()
    venv.close()


@pytest.mark.parametrize("settings", [
    cfg.AgentSettings(max_torque_rate=15.0, drop=("time",), angle_error=True),
    cfg.AgentSettings(max_torque_rate=15.0, drop=("time",), angle_error=True, fine_error=0.005),
    cfg.AgentSettings(gravity_feedforward=True, scale="typical"),
    cfg.AgentSettings(feedforward_params={"payload_mass": 0.1}, drop=("time", "theta0")),
])
def test_agent_settings_round_trip_through_the_zoo_env_wrapper(settings):
    """The env_wrapper list written to config.yml reads back as the same settings, with the wrappers' spelling."""
    spec = settings.env_wrapper()
    assert cfg.AgentSettings.from_hyperparams({"env_wrapper": spec}) == settings
    action = next(iter(spec[0]))
    assert action.endswith("TorqueRateAction" if settings.max_torque_rate else "GravityFeedforwardAction")
    if settings.drop:
        assert spec[-1]["flexlink_gym.wrappers.AgentObservation"]["drop"] == list(settings.drop)


@pytest.mark.parametrize("env_wrapper, field", [
    ([{"flexlink_gym.wrappers.TorqueRateAction": {"max_rate": 15.0}}], "max_rate"),  # the old spelling
    ([{"flexlink_gym.wrappers.TorqueRateAction": {}}], "max_torque_rate"),
    ([{"flexlink_gym.wrappers.AgentObservation": {"drop_obs": ["time"]}}], "drop_obs"),
    ([{"flexlink_gym.wrappers.AgentObservation": {"drop": "time"}}], "drop='time'"),
    ([{"flexlink_gym.wrappers.NoSuchWrapper": {}}], "NoSuchWrapper"),
])
def test_agent_settings_name_the_bad_entry(env_wrapper, field):
    with pytest.raises(ValueError, match=field):
        cfg.AgentSettings.from_hyperparams({"env_wrapper": env_wrapper})


def test_a_torque_rate_adds_no_gravity_feedforward():
    with pytest.raises(ValueError, match="gravity_feedforward=True is invalid with max_torque_rate=15.0"):
        cfg.AgentSettings(gravity_feedforward=True, max_torque_rate=15.0)


# --- the FE plant's modal observation -------------------------------------------------------------


def test_modal_projection_recovers_modal_coordinates():
    """An FE deflection interpolating w = φ·a (nodal values and slopes) projects back to ≈ a."""
    p = LinkParams(payload_mass=0.3)
    modal, fe = FlexibleLink(p), FiniteElementLink(p, n_elements=10)
    proj = ModalProjection(modal, fe)
    a = np.array([0.02, -0.003])
    nodes = np.linspace(0.0, p.length, 11)[1:]
    phi, dphi, _ = modal.model.basis(nodes)
    q = np.empty(20)
    q[0::2], q[1::2] = phi @ a, dphi @ a
    x = np.concatenate([[0.1], q, [0.2], 3 * q])
    y = proj.state(x)
    np.testing.assert_allclose(y[1:3], a, rtol=2e-3, atol=1e-7)
    np.testing.assert_allclose(y[4:6], 3 * a, rtol=2e-3, atol=1e-7)
    assert y[0] == 0.1 and y[3] == 0.2


# --- train.py end to end ----------------------------------------------------------------------------


def test_train_resume_load_evaluate(tmp_path):
    from agents import load_policy
    from agents.evaluate import main as evaluate_main

    run = tmp_path / "run"
    res = run_train("--timesteps", "1024", "--out", str(run), "--checkpoint-freq", "512", "--eval-freq", "512",
                    "--no-eval", "--env-kwargs", "payload_mass_range=0,0.3", *TINY)
    assert res.returncode == 0, res.stderr[-3000:]
    for name in ("model.zip", "vecnormalize.json", "config.yml", "args.yml", "command.txt", "state.json",
                 "checkpoints/rl_model_512_steps.zip", "checkpoints/rl_model_vecnormalize_512_steps.json",
                 "eval/evaluations.json"):
        assert (run / name).is_file(), name
    assert json.loads((run / "state.json").read_text())["num_timesteps"] == 1024

    res = run_train("--resume", str(run), "--timesteps", "1536", "--no-eval", "--no-progress-bar")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "resuming" in res.stdout
    assert json.loads((run / "state.json").read_text())["num_timesteps"] == 1536

    policy = load_policy(run)
    assert policy.env_kwargs["payload_mass_range"] == [0.0, 0.3]
    assert "previous_torque" not in policy.agent.drop  # a current run sees τ_prev
    env = gym.make("FlexLink-v0", **policy.env_kwargs)
    obs, _ = env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    torque, state = policy.predict(obs)
    assert state is None and torque.shape == env.action_space.shape and env.action_space.contains(torque)
    batch, _ = policy.predict(np.stack([obs, obs]))
    assert batch.shape == (2, 1)
    assert abs(float(torque[0])) <= env.unwrapped.max_torque

    out = tmp_path / "eval"
    assert evaluate_main([str(run), "--out", str(out), "--quick", "--seed", "3"]) == 0
    result = json.loads((out / "evaluation.json").read_text())
    assert set(result["paper_manoeuvre"]) == set(CONTROLLERS)
    for name, metrics in result["paper_manoeuvre"].items():
        assert set(METRIC_NAMES) <= set(metrics), name
        for key in METRIC_NAMES:
            assert metrics[key] is None and key == "settling_time" or math.isfinite(metrics[key]), (name, key)
    assert (out / "evaluation.md").is_file() and (out / "paper_manoeuvre.png").stat().st_size > 1000
    again = tmp_path / "eval2"
    evaluate_main([str(run), "--out", str(again), "--quick", "--seed", "3"])
    assert json.loads((again / "evaluation.json").read_text())["paper_manoeuvre"] == result["paper_manoeuvre"]


def test_ctrl_c_saves_a_loadable_model(tmp_path):
    from agents.policy import load_policy

    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), "--timesteps", "10000000", "--out", str(run), "--no-eval", *TINY],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
        # as from a terminal: a non-interactive shell starts background jobs with SIGINT ignored, and the child
        # would inherit that (Python then installs no KeyboardInterrupt handler)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        line = proc.stdout.readline()  # "training ...": printed when learning starts
        assert line.startswith("training"), line + proc.stderr.read()
        time.sleep(1.5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-3000:]
    assert "interrupted" in err
    state = json.loads((run / "state.json").read_text())
    assert state["finished"] is False and state["num_timesteps"] > 0
    policy = load_policy(run)
    obs, _ = gym.make("FlexLink-v0").reset(seed=0)
    torque, _ = policy.predict(obs)
    assert np.all(np.isfinite(torque))


@pytest.mark.parametrize("args, names", [
    (["--timesteps", "-5"], "--timesteps"),
    (["--timesteps", "1e99"], "--timesteps='1e99' is invalid: expected an integer >= 1 and <= 1e+09"),
    (["--hyperparams", "n_timesteps=1e99"], "n_timesteps=1e+99 is invalid: expected an integer in [1, 1e+09]"),
    (["--checkpoint-seconds", "0"], "--checkpoint-seconds"),
    (["--demonstrations", "no/such/run"], "--demonstrations"),
    (["--env-kwargs", "w_bandd=1.0"], "w_band"),
    (["--n-envs", "0"], "--n-envs"),
    (["--env-kwargs", "payload_mass_range=oops"], "payload_mass_range"),
    (["--env-kwargs", "max_torque"], "--env-kwargs"),
    (["--env-kwargs", "no_such_kwarg=1"], "no_such_kwarg"),
    (["--hyperparams", "n_stepz=64"], "n_stepz"),
    (["--hyperparams", "learning_rate=lin_fast"], "lin_fast"),
    (["--config", "no/such.yml"], "--config"),
    (["--resume", "no/such/run"], "--resume"),
])
def test_bad_arguments_fail_fast(tmp_path, capsys, args, names):
    from agents import cli as train

    with pytest.raises(SystemExit) as exc:
        train.main([*args, "--out", str(tmp_path / "run")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert names in err, err
    assert not (tmp_path / "run").exists()


# --- video ------------------------------------------------------------------------------------------


def test_video_subsamples_the_control_steps_and_encodes_mp4_and_gif(tmp_path):
    import imageio.v2 as imageio

    from agents.video import frame_indices, write_video

    t = np.arange(201) * 0.005  # 200 Hz control steps over 1 s
    assert frame_indices(t, 50.0).tolist() == list(range(0, 201, 4))  # 50 fps: every 4th step
    assert frame_indices(t, 50.0, slow_motion=4.0).tolist() == list(range(201))
    theta = np.linspace(0.0, 0.5, 201)
    a = np.outer(np.sin(2 * np.pi * 5 * t), [0.05, 0.0])  # a vibrating first mode [m]
    runs = {"one": {"t": t, "theta": theta, "a": a, "target": 0.5},
            "two": {"t": t, "state": np.column_stack([theta, a, np.zeros((201, 3))]), "target": 0.5}}
    mp4 = write_video(runs, tmp_path / "v.mp4", fps=50.0)
    reader = imageio.get_reader(mp4)
    assert reader.get_meta_data()["fps"] == 50.0 and reader.count_frames() == 51
    assert reader.get_data(0).shape == (272, 960, 3)
    gif = write_video(runs, tmp_path / "v.gif", fps=25.0, width=320, height=128)
    assert len(imageio.mimread(gif)) == 26 and gif.stat().st_size < 300_000
    with pytest.raises(ValueError, match="path="):
        write_video(runs, tmp_path / "v.avi")


def test_final_model_best_ships_the_best_evaluation_and_resumes_from_the_last(tmp_path):
    from agents.training import latest_model

    run = tmp_path / "best"
    res = run_train("--timesteps", "1024", "--out", str(run), "--eval-freq", "256", "--checkpoint-freq", "512",
                    "--no-eval", *TINY[:-1], "final_model=best", "--no-progress-bar")
    assert res.returncode == 0, res.stderr[-2000:]
    assert (run / "model.zip").read_bytes() == (run / "eval" / "best_model.zip").read_bytes()
    assert (run / "vecnormalize.json").read_bytes() == (run / "eval" / "best_vecnormalize.json").read_bytes()
    assert not list(run.rglob("*.pkl"))  # a run writes no pickles of its own
    state = json.loads((run / "state.json").read_text())
    history = json.loads((run / "eval" / "evaluations.json").read_text())
    best = max(history, key=lambda e: e["mean"]["return"])
    assert state["final_model"] == "best" and state["best_timesteps"] == best["timesteps"] and state["num_timesteps"] >= 1024
    model, stats, steps = latest_model(run)
    assert model.name == "last_model.zip" and stats.name == "last_vecnormalize.json" and steps == state["num_timesteps"]

    # load_policy takes every model the run holds, each with the statistics saved beside it
    from stable_baselines3 import PPO

    from agents.policy import load_policy
    from agents.run_dir import RunDir

    layout = RunDir(run)
    pairs = {"model.zip": layout.vecnormalize, "last_model.zip": layout.last_vecnormalize,
             "best_model.zip": layout.best_vecnormalize, "eval/best_model.zip": layout.best_vecnormalize,
             "checkpoints/rl_model_512_steps.zip": layout.checkpoint(512)[1],
             "rl_model_1024_steps.zip": layout.checkpoint(1024)[1]}
    assert {p.relative_to(run).as_posix() for p in layout.models()} == {
        "model.zip", "last_model.zip", "eval/best_model.zip", "checkpoints/rl_model_512_steps.zip",
        "checkpoints/rl_model_1024_steps.zip"}
    obs, _ = gym.make("FlexLink-v0").reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    seen = {}
    for model_file, stats in pairs.items():
        policy = load_policy(run, model_file=model_file)
        saved = json.loads(stats.read_text())["obs_rms"]
        np.testing.assert_array_equal(policy.vecnormalize.obs_rms.mean, saved["mean"])
        np.testing.assert_array_equal(policy.vecnormalize.obs_rms.var, saved["var"])
        assert policy.vecnormalize.training is False
        path = layout.model_path(model_file)
        reference = PPO.load(path, device="cpu")
        for a, b in zip(policy.model.policy.parameters(), reference.policy.parameters()):
            assert np.array_equal(a.detach().numpy(), b.detach().numpy()), model_file
        seen[model_file] = policy.normalize(obs)
    # the end of training and the 1024-step checkpoint are the same save; the 512-step one is an earlier one
    np.testing.assert_array_equal(seen["last_model.zip"], seen["rl_model_1024_steps.zip"])
    assert not np.array_equal(seen["checkpoints/rl_model_512_steps.zip"], seen["last_model.zip"])
    with pytest.raises(ValueError, match=r"model_file='no_such_model.zip' is invalid.*eval/best_model.zip"):
        load_policy(run, model_file="no_such_model.zip")
