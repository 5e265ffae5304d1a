"""The learned controller's stack on the sensor observation (observation="sensors").

The agent-side wrappers read the sensor layout by name (`SensorLayout`): the encoder angle in
place of θ, info["state"] where the training-only shaping and the episode metrics need the true
state. The warm start's expert acts on the true state while recording the sensor observations. A
sensor run of train.py (ppo_sensors.yml) loads with `load_policy` and, through `agents.rollout`,
applies the training stack's torques step for step.

References: the sensor layout of `flexlink_gym.sensors` (encoder q = 2π/8192 rad per count); the
state stack itself (the same true trajectory under the same torques must be shaped and scored the
same whichever observation the agent sees); the plan's own return (a noise-free expert on the
nominal link replays its plan, `min_cost`'s replay check to 1e-6).
"""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import flexlink_gym  # noqa: F401  (registers FlexLink-v0)
from agents import config as cfg
from agents.demonstrations import draw_manoeuvres, expert_plans, rollout_expert
from agents.vec_env import make_native_vec_env
from flexlink_gym.sensors import SensorLayout
from flexlink_gym.wrappers import (AgentObservation, EpisodeMetrics, GravityFeedforwardAction, PrecisionReward,
                                   TorqueRateAction, VectorAgentObservation, VectorPrecisionReward)

ROOT = Path(__file__).resolve().parents[1]
SENSORS_YML = ROOT / "agents" / "hyperparams" / "ppo_sensors.yml"
SENSORS = {"observation": "sensors"}
ENCODER_STEP = 2.0 * math.pi / 8192  # [rad] the default encoder's count
SHORT = {"episode_duration": 0.4}  # 80 control steps: a move and its settling
SHAPING = {"w_progress": 50.0, "w_calm": 20.0, "w_settle": 1.0, "w_angle": 1.0, "w_vib": 1.0, "gamma": 1.0}


def sensor_agent():
    return cfg.AgentSettings.from_hyperparams(cfg.load_hyperparams(SENSORS_YML))


def test_ppo_sensors_yml_is_the_default_config_on_the_sensor_observation_with_a_history_and_a_privileged_critic():
    default, sensors = cfg.load_hyperparams(), cfg.load_hyperparams(SENSORS_YML)
    assert sensors["env_kwargs"] == {**default["env_kwargs"], "observation": "sensors"}
    assert sensors["env_wrapper"] == default["env_wrapper"] + [{"flexlink_gym.wrappers.HistoryObservation": {"k": 32}},
                                                               {"flexlink_gym.wrappers.CriticState": {}}]
    assert sensors["policy"] == "PrivilegedCriticPolicy"
    assert cfg.resolve_policy_kwargs(sensors["policy_kwargs"]) == {**cfg.resolve_policy_kwargs(default["policy_kwargs"]),
                                                                   "critic_inputs": 6}
    assert sensors["warm_start"] == {**default["warm_start"], "freeze_normalization": True, "critic_steps": 500000,
                                     "manoeuvres": 192, "plan_hessian": "objective",
                                     "bc_steps": 6000000, "bc_batches": 10}
    assert (sensors["gae_lambda"], sensors["learning_rate"], sensors["n_timesteps"]) == (0.99, "lin_1e-4", 6e6)
    differ = ("env_kwargs", "env_wrapper", "policy", "policy_kwargs", "warm_start", "gae_lambda", "learning_rate",
              "n_timesteps")
    same = {k: v for k, v in default.items() if k not in differ}
    assert {k: sensors[k] for k in same} == same


def test_the_agent_sees_the_sensor_readings_by_name_and_their_history():
    """[encoder_angle, root_strain, target, theta0, previous_torque, encoder_angle − target] (time dropped),
    32 of them and 32 actions: 32·6 + 32 = 224 entries, then the true state for the critic (6): 230; the vector
    stack gives the single env's observation."""
    agent = sensor_agent()
    raw_env = gym.make("FlexLink-v0", **SENSORS)
    layout = raw_env.unwrapped.task.obs_index
    assert isinstance(layout, SensorLayout)
    env = agent.wrap_env(raw_env)
    assert env.observation_space.shape == (230,)
    obs, info = env.reset(seed=2, options={"theta0": 0.1, "target": 0.45})
    newest = obs[31 * 6:32 * 6]  # the newest of the 8 observations (at reset all 32 are the first one)
    names = ["encoder_angle", "root_strain", "target", "theta0", "previous_torque"]
    assert newest[2] == np.float32(0.45) and newest[3] == np.float32(0.1)
    assert newest[5] == np.float32(newest[0] - newest[2])  # the angle error is the encoder's
    # the encoder reading is a whole number of counts within half a count of the true θ
    counts = newest[0] / ENCODER_STEP
    assert abs(counts - round(counts)) < 1e-3 and abs(newest[0] - info["state"][0]) <= ENCODER_STEP / 2 + 1e-7
    np.testing.assert_array_equal(obs[-6:], info["state"].astype(np.float32))  # the critic's true state, last
    assert names == [n for n in layout.names if n != "time"]
    for _ in range(3):
        single, *_ = env.step(np.array([0.7], dtype=np.float32))
    venv = agent.wrap_vector_env(make_native_vec_env(1, SENSORS), training=False)
    vobs, _ = venv.reset(seed=2, options={"theta0": 0.1, "target": 0.45})
    np.testing.assert_array_equal(vobs[0], obs)
    for _ in range(3):
        vobs, *_ = venv.step(np.array([[0.7]], dtype=np.float32))
    np.testing.assert_array_equal(vobs[0], single)
    venv.close()
    env.close()


def test_agent_observation_of_the_accelerometer_layout_and_what_it_refuses():
    env = gym.make("FlexLink-v0", observation="sensors", sensors={"accelerometer": True})
    wrapped = AgentObservation(env, drop=["time", "theta0"], angle_error=True)
    assert wrapped.observation_space.shape == (6,)  # encoder, strain, acceleration, target, τ_prev, error
    obs, _ = wrapped.reset(seed=0, options={"theta0": 0.0, "target": 0.3})
    assert 9.0 < obs[2] < 10.6  # at rest, horizontal: the accelerometer reads +g (ADXL345 noise and quantum)
    with pytest.raises(ValueError, match="scale='typical' is invalid with observation='sensors'"):
        AgentObservation(env, scale="typical")
    bounded = AgentObservation(env, scale="bounds")
    assert np.all(bounded.observation_space.high <= 1.0 + 1e-6)
    with pytest.raises(ValueError, match="expected names among"):
        AgentObservation(env, drop=["root_strain"])


def test_action_wrappers_read_the_previous_torque_and_the_encoder_angle_by_name():
    env = gym.make("FlexLink-v0", **SENSORS)
    rate = TorqueRateAction(env, max_torque_rate=15.0)
    obs, _ = rate.reset(seed=0, options={"theta0": 0.3, "target": 0.6})
    prev = obs[env.unwrapped.task.obs_index.previous_torque]
    assert rate.torque_for(np.array([0.5], np.float32), obs)[0] == pytest.approx(prev + 7.5, abs=1e-5)
    ff = GravityFeedforwardAction(gym.make("FlexLink-v0", **SENSORS))
    obs, _ = ff.reset(seed=0, options={"theta0": 0.3, "target": 0.6})
    hold = ff.unwrapped.task.link.holding_torque(float(obs[0]))  # at the encoder's angle
    assert ff.torque_for(np.array([0.0], np.float32), obs)[0] == pytest.approx(hold, rel=1e-6)
    assert abs(hold - ff.unwrapped.task.link.holding_torque(0.3)) < 1e-2  # within a count of θ0


def run_shaped(env_kwargs, torques):
    env = EpisodeMetrics(PrecisionReward(gym.make("FlexLink-v0", **env_kwargs), **SHAPING))
    env.reset(seed=1, options={"theta0": -0.2, "target": 0.3})
    rewards, infos = [], []
    for tau in torques:
        _, r, terminated, truncated, info = env.step(np.array([tau], np.float32))
        rewards.append(r)
        infos.append(info)
        if terminated or truncated:
            break
    env.close()
    return np.array(rewards), infos


def test_shaping_and_metrics_of_the_sensor_observation_are_the_true_states():
    """The same torques give the same true trajectory under either observation (the sensor noise does not
    act on the link): the shaped reward and the episode metrics, read from info['state'] with sensors, equal
    those of the state observation step for step."""
    torques = np.concatenate([np.full(20, 18.0), np.full(20, -10.0), np.full(40, 5.0)])
    kw = {**SHORT}
    state_r, state_i = run_shaped(kw, torques)
    sensor_r, sensor_i = run_shaped({**kw, **SENSORS}, torques)
    assert state_r.size == sensor_r.size == 80
    np.testing.assert_allclose(sensor_r, state_r, rtol=1e-5, atol=5e-5)  # float32 observations against float64 states
    assert np.ptp(state_r) > 1.0  # the shaping moved: a real move, not a constant
    a, b = state_i[-1]["flexlink"], sensor_i[-1]["flexlink"]
    assert b["final_angle_error"] == pytest.approx(a["final_angle_error"], rel=1e-5) and a["final_angle_error"] > 0.01
    assert b["residual_vibration"] == pytest.approx(a["residual_vibration"], rel=1e-9)


def test_vector_shaping_of_the_sensor_observation_equals_the_state_observations():
    torques = np.stack([np.r_[np.full(25, 15.0), np.full(55, 4.0)], np.r_[np.full(10, -12.0), np.full(70, -3.0)]])
    out = []
    for kw in (SHORT, {**SHORT, **SENSORS}):
        venv = VectorPrecisionReward(make_native_vec_env(2, kw), **SHAPING)
        venv.reset(seed=0, options={"theta0": np.array([0.0, 0.2]), "target": np.array([0.5, -0.1])})
        out.append(np.array([venv.step(torques[:, k:k + 1].astype(np.float32))[1] for k in range(80)]))
        venv.close()
    np.testing.assert_allclose(out[1], out[0], rtol=1e-5, atol=5e-5)


@pytest.fixture(scope="module")
def plans():
    theta0, target = draw_manoeuvres(SHORT, 2, seed=3)
    return expert_plans(SHORT, theta0, target)


def test_demonstrations_through_the_sensors_have_the_sensor_layout_and_an_expert_on_the_true_state(plans):
    """The expert tracks its plan on info['state']: noise-free on the nominal link it replays the plan
    (return equal to 1e-6), which an expert on the quantised readings would not; what is recorded is the
    sensor history the policy sees."""
    agent = sensor_agent()
    kw = {**SHORT, **SENSORS}
    demo = rollout_expert(plans, kw, agent, rollouts=2, noise=0.2, seed=0)
    assert demo.observations.shape == (80, 4, 230)
    clean = demo.noise == 0.0
    np.testing.assert_allclose(demo.env_returns[clean], demo.plan_returns[clean], rtol=1e-6)
    newest = demo.observations[:, :, 31 * 6:32 * 6]  # (K, B, 6): the newest sensor observation of each history
    counts = newest[..., 0] / ENCODER_STEP
    assert np.abs(counts - np.round(counts)).max() < 1e-2  # encoder readings: whole counts
    np.testing.assert_allclose(newest[..., 5], newest[..., 0] - newest[..., 2], atol=1e-6)  # angle error
    assert np.abs(newest[..., 1]).max() > 1e-4  # the root strain of a move (ε ≈ 2e-4 at rest)
    # the history carries the executed actions: the noisy rows' 32 actions move
    assert np.abs(demo.observations[40, ~clean, -38:-6]).max() > 0.05
    # ... and the critic's true state closes each row: θ within half an encoder count of the reading
    assert np.abs(demo.observations[..., -6] - newest[..., 0]).max() <= ENCODER_STEP / 2 + 1e-6


def test_a_sensor_run_loads_and_its_rollout_applies_the_training_stacks_torques(tmp_path):
    """train.py on ppo_sensors.yml (shortened, no warm start): load_policy(run) takes raw sensor observations,
    keeps the history as memory, and `agents.rollout.rollout` applies the training stack's torques."""
    import subprocess
    import sys

    import torch

    from test_history_policy import SHORT as short  # 30 control steps
    from test_history_policy import training_stack_torques  # the training stack's torques, step for step

    from agents.policy import load_policy
    from agents.rollout import rollout

    run_dir = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--config", str(SENSORS_YML), "--timesteps", "512", "--n-envs", "4",
         "--out", str(run_dir), "--no-eval", "--no-progress-bar", "--env-kwargs", "episode_duration=0.4",
         "--hyperparams", "n_steps=128", "batch_size=128", "n_epochs=1",
         "policy_kwargs={net_arch: [16], log_std_init: -2.0, critic_inputs: 6}", "warm_start=null"],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    policy = load_policy(run_dir)
    assert policy.has_memory and policy.agent.history == 32
    assert policy.env_kwargs["observation"] == "sensors" and policy.observation_space.shape == (230,)
    with torch.no_grad():  # larger actions than an untrained net's: torques that move the link
        policy.model.policy.action_net.weight.mul_(30.0)
    run = rollout(policy, short, policy.env_kwargs)
    assert run.state is not None and run.torque.size == 30
    torques = training_stack_torques(policy.model, policy.vecnormalize, policy.agent, policy.env_kwargs, run.torque.size)
    np.testing.assert_allclose(run.torque, torques, rtol=1e-5, atol=1e-5)
    assert np.ptp(run.torque) > 1.0


def test_critic_state_appends_the_true_state_and_the_vector_form_its_final_state():
    from flexlink_gym.wrappers import CriticState, VectorCriticState

    env = CriticState(gym.make("FlexLink-v0", **SENSORS))
    obs, info = env.reset(seed=0)
    assert env.observation_space.shape == (6 + 6,) and env.critic_size == 6  # 6 sensor entries, 6 of the state
    np.testing.assert_array_equal(obs[-6:], info["state"].astype(np.float32))
    obs, *_, info = env.step(np.array([20.0], np.float32))
    np.testing.assert_array_equal(obs[-6:], info["state"].astype(np.float32))
    venv = VectorCriticState(make_native_vec_env(2, {**SENSORS, "episode_duration": 0.02}))  # 4 steps an episode
    venv.reset(seed=0)
    for _ in range(4):
        obs, _, terminated, truncated, info = venv.step(np.full((2, 1), 8.0, np.float32))
    assert truncated.all()
    for i in range(2):  # the final observations carry the final states, the new ones the reset states
        np.testing.assert_array_equal(info["final_obs"][i][-6:], info["final_info"]["state"][i].astype(np.float32))
        np.testing.assert_array_equal(obs[i, -6:], info["state"][i].astype(np.float32))
    assert not np.allclose(info["final_obs"][0][-6:], obs[0, -6:])
    venv.close()


def test_critic_state_with_the_plant_appends_each_episodes_payload_and_damping():
    from flexlink_gym.wrappers import CriticState, VectorCriticState

    drawn = {"payload_mass_range": [0.0, 0.72], "damping_ratio_range": [0.0, 0.03]}
    env = CriticState(gym.make("FlexLink-v0", **SENSORS, **drawn), plant=True)
    assert env.critic_size == 8 and env.observation_space.shape == (6 + 8,)
    np.testing.assert_allclose(env.observation_space.high[-2:], [0.72, 0.03], rtol=1e-6)  # the drawn ranges
    obs, info = env.reset(seed=3)
    plant = np.array([info["payload_mass"], info["damping_ratio"]], np.float32)
    assert 0.0 < plant[0] < 0.72 and 0.0 < plant[1] < 0.03
    np.testing.assert_array_equal(obs[-2:], plant)
    obs, *_, info = env.step(np.array([20.0], np.float32))
    np.testing.assert_array_equal(obs[-8:-2], info["state"].astype(np.float32))
    np.testing.assert_array_equal(obs[-2:], plant)  # the plant holds through the episode
    venv = VectorCriticState(make_native_vec_env(2, {**SENSORS, **drawn, "episode_duration": 0.02}), plant=True)
    obs, info = venv.reset(seed=3)
    first = np.stack([info["payload_mass"], info["damping_ratio"]], axis=1).astype(np.float32)
    np.testing.assert_array_equal(obs[:, -2:], first)
    for _ in range(4):  # same-step autoreset (SB3's): the 4th step ends the episodes and starts new ones
        obs, _, _, truncated, info = venv.step(np.full((2, 1), 8.0, np.float32))
    assert truncated.all()
    again = np.stack([info["payload_mass"], info["damping_ratio"]], axis=1).astype(np.float32)
    for i in range(2):
        np.testing.assert_array_equal(info["final_obs"][i][-2:], first[i])  # the ended episode's plant
        np.testing.assert_array_equal(obs[i, -2:], again[i])  # the new episode's
    assert not np.allclose(again, first)
    venv.close()


def test_demonstrations_give_a_plant_aware_critic_the_plant_of_each_rollout():
    from agents.demonstrations import draw_episodes, rollout_on_plants

    hp = cfg.load_hyperparams(ROOT / "agents" / "hyperparams" / "ppo_payload_privileged.yml")
    agent = cfg.AgentSettings.from_hyperparams(hp)
    assert agent.critic_plant and cfg.resolve_policy_kwargs(hp["policy_kwargs"])["critic_inputs"] == 8
    env_kwargs = {**hp["env_kwargs"], **SHORT}
    theta0, target, plants = draw_episodes(env_kwargs, 2, seed=0)
    assert plants[0].payload_mass != plants[1].payload_mass
    plans = expert_plans(env_kwargs, theta0, target, plants=plants)
    demo = rollout_on_plants(plans, plants, env_kwargs, agent, rollouts=2, noise=0.0, seed=0)
    steps = demo.observations.shape[0]
    for j, params in enumerate(plants):  # rows in plan order, 2 rollouts each, every step its plan's plant
        np.testing.assert_allclose(demo.observations[:, 2 * j:2 * j + 2, -2:],
                                   np.broadcast_to([params.payload_mass, params.damping_ratio], (steps, 2, 2)),
                                   rtol=1e-6)


def test_the_privileged_actor_ignores_the_critic_state_and_the_critic_reads_it():
    import torch
    from stable_baselines3 import PPO

    from agents.privileged import PrivilegedCriticPolicy
    from agents.vec_env import make_training_env

    agent = sensor_agent()
    venv = make_training_env(2, SENSORS, seed=0, agent=agent)
    model = PPO(PrivilegedCriticPolicy, venv, n_steps=16, batch_size=32, seed=0, device="cpu",
                policy_kwargs={"net_arch": [16], "critic_inputs": 6})
    obs = torch.as_tensor(np.stack([venv.reset()[0]] * 2))
    changed = obs.clone()
    changed[1, -6:] += torch.tensor([0.3, 0.02, -0.01, 2.0, 0.5, -0.4])  # another true state, the same sensor history
    with torch.no_grad():  # one row a call: a batched product may round each row differently on some CPUs
        mean = [model.policy.get_distribution(changed[i:i + 1]).distribution.mean for i in range(2)]
        value = [model.policy.predict_values(changed[i:i + 1]) for i in range(2)]
    assert torch.equal(mean[0], mean[1])  # the actor never reads the true state
    assert abs(float(value[0][0, 0] - value[1][0, 0])) > 1e-4  # the critic does
    model.learn(64)  # PPO trains with it
    venv.close()


@pytest.mark.parametrize("change, message", [
    ({"env_wrapper": [{"flexlink_gym.wrappers.TorqueRateAction": {"max_torque_rate": 15.0}}]}, "without flexlink_gym.wrappers.CriticState"),
    ({"policy_kwargs": "dict(log_std_init=-2.0, critic_inputs=10)"}, "critic_inputs=10 is invalid: expected 6"),
    ({"env_wrapper": [{"flexlink_gym.wrappers.CriticState": {}}, {"flexlink_gym.wrappers.HistoryObservation": {"k": 2}}]},
     "expected it last"),
    ({"env_wrapper": [{"flexlink_gym.wrappers.CriticState": {"plant": "yes"}}]}, "CriticState.plant='yes' is invalid"),
    ({"env_wrapper": [{"flexlink_gym.wrappers.CriticState": {"plant": True}}]}, "critic_inputs=6 is invalid: expected 8"),
])
def test_a_privileged_config_that_does_not_fit_is_refused(change, message):
    hp = {**cfg.load_hyperparams(SENSORS_YML), **change}
    with pytest.raises(ValueError, match=message):
        cfg.policy_class(hp)
