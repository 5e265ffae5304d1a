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
    assert agent.max_torque_rate == 15.0 and agent.drop == ("time",) and agent.angle_error


def test_the_zoo_and_the_harness_build_the_same_agent_env_from_the_yml():
    """RL Zoo's `get_wrapper_class` on the yml's env_wrapper and the harness's `AgentSettings.wrap_env` give the
    same observations and torques step for step (the reward may differ: the harness adds its shaping)."""
    import gymnasium as gym
    import numpy as np
    from rl_zoo3.utils import get_wrapper_class

    import flexlink_gym  # noqa: F401
    from agents import config as cfg

    entry = yaml.safe_load(HYPERPARAMS.read_text())["FlexLink-v0"]
    zoo = get_wrapper_class(entry)(gym.make("FlexLink-v0", **entry["env_kwargs"]))
    ours = cfg.AgentSettings.from_hyperparams(cfg.load_hyperparams()).wrap_env(
        gym.make("FlexLink-v0", **entry["env_kwargs"]))
    assert zoo.observation_space == ours.observation_space and zoo.action_space == ours.action_space
    (obs_z, _), (obs_o, _) = zoo.reset(seed=3), ours.reset(seed=3)
    np.testing.assert_array_equal(obs_z, obs_o)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(40, 1)).astype(np.float32)
    for a in actions:
        obs_z, _, term_z, trunc_z, info_z = zoo.step(a)
        obs_o, _, term_o, trunc_o, info_o = ours.step(a)
        np.testing.assert_array_equal(obs_z, obs_o)
        assert info_z["torque"] == info_o["torque"] and (term_z, trunc_z) == (term_o, trunc_o)
    assert abs(info_o["torque"]) > 0.0  # the actions moved the torque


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
