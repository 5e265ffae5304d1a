"""A policy with an LSTM as memory: sb3-contrib's RecurrentPPO (`policy: MlpLstmPolicy`).

References: the LSTM stepped one control step at a time through `forward` (RecurrentPPO's own
rollout collection), against which the warm start's whole-episode pass must give the same mean
actions and values; and the training stack itself (the native vector env under
`AgentSettings.wrap_vector_env` with the run's VecNormalize statistics, stepped by the model with
its LSTM state threaded), whose torques a loaded policy driven by `agents.rollout.rollout` (SB3's
state and episode_start protocol) must apply step for step.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents import config as cfg
from agents.rollout import eval_env_kwargs, rollout
from agents.vec_env import make_native_vec_env, make_training_env
from flexlink_gym.manoeuvres import Manoeuvre

ROOT = Path(__file__).resolve().parents[1]
LSTM_YML = ROOT / "agents" / "hyperparams" / "ppo_payload_lstm.yml"
SHORT = Manoeuvre(theta0=0.1, target=0.4, duration=0.1, horizon=0.15)  # 30 control steps


def test_ppo_payload_lstm_yml_is_the_payload_config_with_an_lstm_in_place_of_the_history():
    from sb3_contrib import RecurrentPPO

    payload, lstm = cfg.load_hyperparams(ROOT / "agents" / "hyperparams" / "ppo_payload.yml"), cfg.load_hyperparams(LSTM_YML)
    assert cfg.algorithm(lstm) is RecurrentPPO and cfg.algorithm(payload).__name__ == "PPO"
    assert lstm["env_wrapper"] == payload["env_wrapper"][:-1]  # no HistoryObservation
    assert cfg.AgentSettings.from_hyperparams(lstm).history is None
    differ = ("policy", "policy_kwargs", "env_wrapper", "warm_start", "n_timesteps", "env_kwargs")
    same = {k: v for k, v in payload.items() if k not in differ}
    assert {k: lstm[k] for k in same} == same
    # the payload draw, the warm start and the length the LSTM was measured with: the payload config's earlier
    # draw up to 0.72 kg, 24 plans (exact Hessian, the default), no cloning beside PPO, and 3M steps
    assert {**lstm["env_kwargs"], "payload_mass_range": None} == {**payload["env_kwargs"], "payload_mass_range": None}
    assert (lstm["env_kwargs"]["payload_mass_range"], payload["env_kwargs"]["payload_mass_range"]) == ([0.0, 0.72],
                                                                                                      [0.0, 0.8])
    later = ("plan_hessian", "bc_steps", "bc_batches")
    earlier = {k: v for k, v in payload["warm_start"].items() if k not in later}
    assert lstm["warm_start"] == {**earlier, "manoeuvres": 24}
    assert (lstm["n_timesteps"], payload["n_timesteps"]) == (3e6, 12e6)


def test_an_lstm_policy_with_a_privileged_critic_is_refused():
    hp = {**cfg.load_hyperparams(LSTM_YML),
          "env_wrapper": cfg.load_hyperparams(LSTM_YML)["env_wrapper"] + [{"flexlink_gym.wrappers.CriticState": {}}]}
    with pytest.raises(ValueError, match="MlpLstmPolicy.* is invalid with flexlink_gym.wrappers.CriticState"):
        cfg.policy_class(hp)


def test_the_warm_starts_whole_episode_pass_equals_the_lstm_stepped_step_by_step():
    import torch
    from sb3_contrib import RecurrentPPO
    from sb3_contrib.common.recurrent.type_aliases import RNNStates

    from agents.demonstrations import sequence_outputs

    hp = cfg.load_hyperparams(LSTM_YML)
    agent = cfg.AgentSettings.from_hyperparams(hp)
    venv = make_training_env(2, hp["env_kwargs"], seed=0, agent=agent)
    torch.manual_seed(0)
    model = RecurrentPPO("MlpLstmPolicy", venv, n_steps=8, batch_size=16, seed=0, device="cpu",
                         policy_kwargs={"lstm_hidden_size": 8, "net_arch": [8]})
    policy = model.policy
    S, K = 3, 7
    obs = torch.as_tensor(np.random.default_rng(0).normal(size=(S, K, venv.observation_space.shape[0])),
                          dtype=torch.float32)
    with torch.no_grad():
        mean, value = sequence_outputs(policy, obs)
        h = torch.zeros(1, S, 8)
        states = RNNStates((h, h), (h, h))
        for k in range(K):  # RecurrentPPO's rollout: one step of every episode at a time, states carried
            actions, values, _, states = policy.forward(obs[:, k], states, torch.zeros(S), deterministic=True)
            torch.testing.assert_close(actions[:, 0], mean[:, k], rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(values[:, 0], value[:, k], rtol=1e-5, atol=1e-6)
    assert float(mean.std()) > 1e-3  # the outputs depend on the inputs (not a constant)
    venv.close()


@pytest.fixture(scope="module")
def lstm_run(tmp_path_factory):
    """train.py on ppo_payload_lstm.yml, shortened, with a one-plan warm start (the whole-episode fit)."""
    run_dir = tmp_path_factory.mktemp("lstm") / "run"
    res = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--config", str(LSTM_YML), "--timesteps", "512", "--n-envs", "4",
         "--out", str(run_dir), "--no-eval", "--no-progress-bar", "--env-kwargs", "episode_duration=0.4",
         "--hyperparams", "n_steps=128", "batch_size=128", "n_epochs=1",
         "policy_kwargs={lstm_hidden_size: 8, net_arch: [16], log_std_init: -2.0}",
         "warm_start={manoeuvres: 1, rollouts: 2, epochs: 2, critic_steps: 256, payload_plants: true}"],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    return run_dir


def test_load_policy_of_an_lstm_run_applies_the_training_stacks_torques_step_for_step(lstm_run):
    import json

    from agents.policy import load_policy

    warm = json.loads((lstm_run / "warm_start.json").read_text())
    assert warm["history"][-1]["action_mse"] < warm["history"][0]["action_mse"]  # the whole-episode fit learns
    policy = load_policy(lstm_run)
    assert policy.has_memory and type(policy.model).__name__ == "RecurrentPPO"
    run = rollout(policy, SHORT, policy.env_kwargs)
    native = make_native_vec_env(1, eval_env_kwargs(policy.env_kwargs, SHORT))
    stack = policy.agent.wrap_vector_env(native, training=False)
    obs, _ = stack.reset(seed=0, options={"theta0": SHORT.theta0, "target": SHORT.target})
    state, start, torques = None, np.array([True]), []
    for _ in range(run.torque.size):
        action, state = policy.model.predict(policy.vecnormalize.normalize_obs(obs).astype(np.float32), state, start,
                                             deterministic=True)
        start = np.array([False])
        obs, _, terminated, truncated, info = stack.step(action)
        torques.append(float(info["torque"][0]))
    stack.close()
    assert run.torque.size == 30
    np.testing.assert_allclose(run.torque, torques, rtol=1e-5, atol=1e-5)
    assert np.ptp(run.torque) > 1.0


def test_episode_start_resets_the_lstm_state(lstm_run):
    import gymnasium as gym

    from agents.policy import load_policy

    policy = load_policy(lstm_run)
    env = gym.make("FlexLink-v0", **eval_env_kwargs(policy.env_kwargs, SHORT))
    first, _ = env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    stepped = [first] + [env.step(np.array([5.0], dtype=np.float32))[0] for _ in range(4)]
    env.close()
    fresh, _ = policy.predict(stepped[-1], None, np.array([True]))
    state = None
    for i, obs in enumerate(stepped[:-1]):
        _, state = policy.predict(obs, state, np.array([i == 0]))
    carried, _ = policy.predict(stepped[-1], state, np.array([False]))
    restarted, _ = policy.predict(stepped[-1], state, np.array([True]))
    np.testing.assert_allclose(restarted, fresh, rtol=1e-6)  # episode_start forgets the previous episode
    assert not np.allclose(carried, fresh)  # ... and without it the LSTM's memory is used
