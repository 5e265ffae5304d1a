"""A policy with a history (HistoryObservation in the yml's env_wrapper) as memory.

The reference is the training stack itself: the native vector env under
`AgentSettings.wrap_vector_env` (TorqueRateAction -> ... -> AgentObservation ->
VectorHistoryObservation) with the run's VecNormalize statistics, stepped by the PPO model. A
`FlexLinkPolicy` on raw observations, driven by `agents.rollout.rollout` (SB3's state and
episode_start protocol), must apply the very same torques, step for step.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents import config as cfg
from agents.policy import FlexLinkPolicy
from agents.rollout import eval_env_kwargs, rollout
from agents.vec_env import find_wrapper, make_native_vec_env, make_training_env
from flexlink_gym.manoeuvres import Manoeuvre

ENV_KWARGS = {"payload_mass_range": [0.0, 0.72], "damping_ratio_range": [0.0, 0.03]}
WRAPPERS = [
    {"flexlink_gym.wrappers.TorqueRateAction": {"max_torque_rate": 15.0}},
    {"flexlink_gym.wrappers.AgentObservation": {"drop": ["time"], "angle_error": True}},
    {"flexlink_gym.wrappers.HistoryObservation": {"k": 3}},
]
SHORT = Manoeuvre(theta0=0.1, target=0.4, duration=0.1, horizon=0.15)  # 30 control steps


@pytest.fixture(scope="module", params=[False, True], ids=["last_k", "first_and_last_k"])
def history_policy(request):
    """A PPO model on the history of WRAPPERS, with the episode's first observation ahead of it or not."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    entries = WRAPPERS[:2] + [{"flexlink_gym.wrappers.HistoryObservation": {"k": 3, "first": request.param}}]
    agent = cfg.AgentSettings.from_hyperparams({"env_wrapper": entries})
    venv = make_training_env(2, ENV_KWARGS, seed=0, normalize={"norm_obs": True, "norm_reward": False}, agent=agent)
    torch.manual_seed(0)
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=32, seed=0, device="cpu",
                policy_kwargs={"net_arch": [16]})
    with torch.no_grad():  # large actions, some beyond [-1, 1] (clipped as PPO clips them): torques that move
        model.policy.action_net.weight.mul_(30.0)
    vecnorm = find_wrapper(venv, VecNormalize)
    size = vecnorm.obs_rms.mean.shape[0]
    rng = np.random.default_rng(1)
    vecnorm.obs_rms.mean = rng.normal(0.0, 0.1, size)  # non-trivial statistics: the normaliser is part of the map
    vecnorm.obs_rms.var = rng.uniform(0.05, 2.0, size)
    vecnorm.training = False
    policy = FlexLinkPolicy(model, vecnorm, ENV_KWARGS, agent)
    yield policy, model, vecnorm, agent
    venv.close()


def test_history_in_the_zoo_list_is_the_outermost_wrapper_and_round_trips():
    agent = cfg.AgentSettings.from_hyperparams({"env_wrapper": WRAPPERS})
    assert agent.history == 3 and agent.history_actions is True
    assert agent.env_wrapper()[-1] == {"flexlink_gym.wrappers.HistoryObservation": {"k": 3}}
    assert cfg.AgentSettings.from_hyperparams({"env_wrapper": agent.env_wrapper()}) == agent
    # D = 10 state-observation entries - time + angle error = 10; A = 1: 3·10 + 3·1
    assert agent.wrap_env(__import__("gymnasium").make("FlexLink-v0")).observation_space.shape == (33,)
    venv = agent.wrap_vector_env(make_native_vec_env(2, {}))
    assert venv.single_observation_space.shape == (33,)
    venv.close()
    # with the episode's first observation ahead of the history: 10 + 33 entries, and the flag round-trips
    first = cfg.AgentSettings.from_hyperparams({"env_wrapper": WRAPPERS[:2] + [
        {"flexlink_gym.wrappers.HistoryObservation": {"k": 3, "first": True}}]})
    assert first.history_first and first.env_wrapper()[-1] == {
        "flexlink_gym.wrappers.HistoryObservation": {"k": 3, "first": True}}
    assert cfg.AgentSettings.from_hyperparams({"env_wrapper": first.env_wrapper()}) == first
    assert first.wrap_env(__import__("gymnasium").make("FlexLink-v0")).observation_space.shape == (43,)


@pytest.mark.parametrize("entries, message", [
    ([WRAPPERS[2], WRAPPERS[0]], "expected it last"),
    ([WRAPPERS[0], {"flexlink_gym.wrappers.HistoryObservation": {"k": 0}}], "HistoryObservation.k=0"),
    ([WRAPPERS[0], {"flexlink_gym.wrappers.HistoryObservation": {"length": 4}}], "unknown kwarg"),
])
def test_bad_history_entries_are_named(entries, message):
    with pytest.raises(ValueError, match=message):
        cfg.AgentSettings.from_hyperparams({"env_wrapper": entries})


def training_stack_torques(model, vecnorm, agent, env_kwargs, steps):
    """The torques [N·m] the training stack (vector wrappers, VecNormalize statistics, PPO) applies on SHORT."""
    native = make_native_vec_env(1, eval_env_kwargs(env_kwargs, SHORT))
    stack = agent.wrap_vector_env(native, training=False)
    obs, _ = stack.reset(seed=0, options={"theta0": SHORT.theta0, "target": SHORT.target})
    torques = []
    for _ in range(steps):
        action, _ = model.predict(vecnorm.normalize_obs(obs).astype(np.float32), deterministic=True)
        obs, _, terminated, truncated, info = stack.step(action)
        torques.append(float(info["torque"][0]))
        if terminated[0] or truncated[0]:
            break
    stack.close()
    return np.array(torques)


def test_rollout_of_a_history_policy_applies_the_training_stacks_torques_step_for_step(history_policy):
    policy, model, vecnorm, agent = history_policy
    assert policy.has_memory
    run = rollout(policy, SHORT, ENV_KWARGS)
    torques = training_stack_torques(model, vecnorm, agent, ENV_KWARGS, run.torque.size)
    assert torques.size == run.torque.size == 30
    np.testing.assert_allclose(run.torque, torques, rtol=1e-5, atol=1e-5)
    assert np.ptp(run.torque) > 1.0  # a real trajectory, not a constant torque


def test_load_policy_of_a_payload_run_keeps_the_history_as_memory(tmp_path):
    """train.py on ppo_payload.yml (shortened, no warm start): load_policy(run) is a memory policy whose
    rollout is the training stack's, with the run's saved VecNormalize statistics."""
    import subprocess
    import sys
    from pathlib import Path

    from agents.policy import load_policy

    root = Path(__file__).resolve().parents[1]
    run_dir = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, str(root / "train.py"), "--config", str(root / "agents/hyperparams/ppo_payload.yml"),
         "--timesteps", "512", "--n-envs", "4", "--out", str(run_dir), "--no-eval", "--no-progress-bar",
         "--env-kwargs", "episode_duration=0.4", "--hyperparams", "n_steps=128", "batch_size=128", "n_epochs=1",
         "policy_kwargs={net_arch: [16], log_std_init: -2.0}", "warm_start=null"],
        cwd=root, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    policy = load_policy(run_dir)
    assert policy.has_memory and policy.agent.history == 8
    assert policy.env_kwargs["payload_mass_range"] == [0.0, 0.8]
    run = rollout(policy, SHORT, policy.env_kwargs)
    torques = training_stack_torques(policy.model, policy.vecnormalize, policy.agent, policy.env_kwargs,
                                     run.torque.size)
    np.testing.assert_allclose(run.torque, torques, rtol=1e-5, atol=1e-5)


def test_episode_start_resets_the_history_row_by_row(history_policy):
    policy = history_policy[0]
    import gymnasium as gym

    env = gym.make("FlexLink-v0")
    first, _ = env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    stepped = [first]
    for _ in range(4):
        stepped.append(env.step(np.array([5.0], dtype=np.float32))[0])
    env.close()
    fresh, fresh_state = policy.predict(stepped[-1], None, np.array([True]))
    state = None
    for i, obs in enumerate(stepped[:-1]):
        _, state = policy.predict(obs, state, np.array([i == 0]))
    carried, _ = policy.predict(stepped[-1], state, np.array([False]))
    restarted, restarted_state = policy.predict(stepped[-1], state, np.array([True]))
    np.testing.assert_array_equal(restarted, fresh)  # episode_start forgets the previous episode
    np.testing.assert_array_equal(restarted_state, fresh_state)
    assert not np.allclose(carried, fresh)  # ... and without it the history is used
    # a batch of two rows: only the row that starts is reset
    both, _ = policy.predict(np.stack([stepped[-1]] * 2), np.concatenate([state, state]), np.array([False, True]))
    np.testing.assert_allclose(both[:, 0], [float(carried[0]), float(fresh[0])], rtol=1e-6)
    with pytest.raises(ValueError, match="state has shape"):
        policy.predict(stepped[-1], state[:, :-1], np.array([False]))
    with pytest.raises(ValueError, match="normalize.obs. is invalid for a policy with a history"):
        policy.normalize(stepped[-1])


def test_the_zoo_and_the_harness_build_the_same_history_env_from_ppo_payload_yml():
    """RL Zoo's `get_wrapper_class` on ppo_payload.yml's env_wrapper (HistoryObservation last) and the harness's
    `AgentSettings.wrap_env` give the same 88-entry observations and torques step for step."""
    from pathlib import Path

    import gymnasium as gym
    import yaml
    from rl_zoo3.utils import get_wrapper_class

    path = Path(__file__).resolve().parents[1] / "agents" / "hyperparams" / "ppo_payload.yml"
    entry = yaml.safe_load(path.read_text())["FlexLink-v0"]
    zoo = get_wrapper_class(entry)(gym.make("FlexLink-v0", **entry["env_kwargs"]))
    ours = cfg.AgentSettings.from_hyperparams(cfg.load_hyperparams(path)).wrap_env(
        gym.make("FlexLink-v0", **entry["env_kwargs"]))
    assert zoo.observation_space == ours.observation_space and ours.observation_space.shape == (88,)
    (obs_z, _), (obs_o, _) = zoo.reset(seed=3), ours.reset(seed=3)
    np.testing.assert_array_equal(obs_z, obs_o)
    for a in np.random.default_rng(0).uniform(-1, 1, size=(20, 1)).astype(np.float32):
        obs_z, _, _, _, info_z = zoo.step(a)
        obs_o, _, _, _, info_o = ours.step(a)
        np.testing.assert_array_equal(obs_z, obs_o)
        assert info_z["torque"] == info_o["torque"]
    assert np.count_nonzero(obs_o[-8:]) == 8  # the last 8 actions are in the history
