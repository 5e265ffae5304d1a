"""RL Zoo trains FlexLink-v0 from our own yml (agents/hyperparams/ppo.yml), with our wrappers."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

pytest.importorskip("rl_zoo3")

ROOT = Path(__file__).resolve().parents[1]
HYPERPARAMS = ROOT / "agents" / "hyperparams" / "ppo.yml"


def test_ppo_yml_is_a_zoo_file_and_the_harness_reads_the_same_settings():
    from agents import config as cfg

    data = yaml.safe_load(HYPERPARAMS.read_text())
    entry = data["FlexLink-v0"]
    # what RL Zoo passes to PPO(...): everything it does not pop must be a PPO argument
    popped = {"n_envs", "n_timesteps", "normalize", "env_kwargs", "env_wrapper", "policy"}
    assert set(entry) - popped <= cfg.ppo_argument_names()
    assert isinstance(entry["policy_kwargs"], str) and "nn.Tanh" in entry["policy_kwargs"]
    agent = cfg.AgentSettings.from_hyperparams(cfg.load_hyperparams())
    assert agent == cfg.AgentSettings(gravity_feedforward=True, max_torque_rate=15.0, drop_obs=("time",),
                                      angle_error_obs=True)
    assert agent.reward_shaping == data["harness"]["FlexLink-v0"]["reward_shaping"]
    assert cfg.load_hyperparams()["eval_freq"] == data["harness"]["FlexLink-v0"]["eval_freq"]


def test_rl_zoo_trains_from_our_yml(tmp_path):
    cmd = [sys.executable, "-m", "rl_zoo3.train", "--algo", "ppo", "--env", "FlexLink-v0",
           "--gym-packages", "flexlink_gym", "--conf-file", str(HYPERPARAMS), "-n", "2048",
           "--hyperparams", "n_envs:4", "n_steps:256", "batch_size:256", "n_epochs:2",
           "--eval-freq", "-1", "--log-folder", str(tmp_path), "--seed", "0"]
    res = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600,
                         env={**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")})
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    run = tmp_path / "ppo" / "FlexLink-v0_1"
    assert (run / "FlexLink-v0.zip").is_file() and (run / "FlexLink-v0" / "vecnormalize.pkl").is_file()
    from stable_baselines3 import PPO

    model = PPO.load(run / "FlexLink-v0.zip", device="cpu")
    # the agent's spaces: 10 raw entries [θ, a, θ̇, ȧ, target, θ0, time, τ_prev] - time + (θ − target);
    # torque in [-1, 1] around the holding torque
    assert model.observation_space.shape == (10,)
    assert model.action_space.low.tolist() == [-1.0] and model.action_space.high.tolist() == [1.0]
    assert model.num_timesteps == 2048
