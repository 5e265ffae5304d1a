"""agents.demonstrations: the tracking expert reproduces its plan, DART noise, and the warm start fits the networks."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import flexlink_gym  # noqa: F401  (registers FlexLink-v0)
from agents.config import AgentSettings
from agents.demonstrations import WarmStart, draw_manoeuvres, expert_plans, rollout_expert, warm_start
from flexlink_gym.task import ObservationLayout
from flexlink_gym.wrappers import VectorGravityFeedforwardAction, VectorTorqueRateAction

SHORT = {"episode_duration": 0.4}  # 80 control steps: a move and its settling


@pytest.fixture(scope="module")
def plans():
    """Two min_cost plans, solved in the run's private cache (tests/conftest.py)."""
    theta0, target = draw_manoeuvres(SHORT, 2, seed=3)
    return expert_plans(SHORT, theta0, target)


def test_manoeuvres_are_the_task_distribution_of_the_training_env():
    """θ0 ~ U(theta0_range), target = θ0 + U(move_range), drawn in that order from Gymnasium's seeded
    generator (`FlexLinkTask`'s reset); the env kwargs reach the draw. Equal to float32 rounding (the observation)."""
    from gymnasium.utils import seeding

    theta0, target = draw_manoeuvres({"theta0_range": [-0.2, 0.4], "move_range": [0.1, 0.3]}, 6, seed=5)
    rng, _ = seeding.np_random(5)
    expected_theta0 = rng.uniform(-0.2, 0.4, 6)
    expected_target = expected_theta0 + rng.uniform(0.1, 0.3, 6)
    np.testing.assert_allclose(theta0, expected_theta0, rtol=0, atol=1e-7)
    np.testing.assert_allclose(target, expected_target, rtol=0, atol=1e-7)
    assert theta0.dtype == np.float64 and theta0.shape == (6,)


def test_noise_free_expert_on_the_nominal_link_replays_its_plan(plans):
    """With x = x_plan the tracking term is zero: τ = τ_plan, and the env's return is the plan's (min_cost's
    own replay check, to 1e-6 relative). The plain torque action (no rate limit) can give any plan torque."""
    demo = rollout_expert(plans, SHORT, AgentSettings(gravity_feedforward=True), rollouts=1, noise=0.0, seed=0)
    assert demo.observations.shape == (80, 2, 10) and demo.alive.all()
    np.testing.assert_allclose(demo.env_returns, demo.plan_returns, rtol=1e-6)
    assert np.all(demo.plan_returns < -5.0)  # a real move: the settling band is missed for a few steps


def test_noisy_rollouts_visit_other_states_and_the_expert_corrects_them(plans):
    agent = AgentSettings(max_torque_rate=10.0, drop=("time",), angle_error=True)
    demo = rollout_expert(plans, SHORT, agent, rollouts=3, noise=0.2, seed=1)
    np.testing.assert_allclose(demo.noise, [0.0, 0.1, 0.2, 0.0, 0.1, 0.2])
    assert np.all(np.abs(demo.actions) <= 1.0)
    # the rows of a plan start at the same state and part once the noise acts
    assert np.array_equal(demo.observations[0, 0], demo.observations[0, 2])
    assert np.abs(demo.observations[40, 0] - demo.observations[40, 2]).max() > 1e-3
    # the expert brings the noisy rows back near the target: final angle error [rad] (last entry: θ − target)
    assert np.all(np.abs(demo.observations[-1, :, -1]) < 0.02)


def test_action_for_inverts_torque_for():
    for wrapper, kw in ((VectorGravityFeedforwardAction, {}), (VectorTorqueRateAction, {"max_torque_rate": 10.0}),
                        (VectorGravityFeedforwardAction, {"feedforward": False})):
        venv = wrapper(gym.make_vec("FlexLink-v0", num_envs=4, vectorization_mode="vector_entry_point"), **kw)
        obs, _ = venv.reset(seed=0)
        a = np.array([[0.3], [-0.5], [0.05], [0.9]], np.float32)
        np.testing.assert_allclose(venv.action_for(venv.torque_for(a, obs)[:, 0], obs), a, atol=1e-6)
        assert np.all(venv.action_for(np.full(4, 1e3), obs) == 1.0)  # out of reach: clipped


def test_warm_start_fits_the_policy_and_sets_the_statistics(plans, monkeypatch):
    import torch
    from stable_baselines3 import PPO

    from agents.vec_env import make_training_env

    monkeypatch.setattr("agents.demonstrations.expert_plans", lambda *a, **k: plans)
    agent = AgentSettings(max_torque_rate=10.0, drop=("time",), angle_error=True)
    venv = make_training_env(4, SHORT, seed=0, normalize={"norm_obs": True, "norm_reward": True}, agent=agent)
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, seed=0, device="cpu")
    # 2 x 128 rows: a batch large enough for the multi-threaded kernel, whose OpenMP workers reset the thread
    # count torch reads unless warm_start restores it
    settings = WarmStart(manoeuvres=2, rollouts=128, noise=0.2, epochs=10, batch_size=1024)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        report = warm_start(model, venv, agent, SHORT, settings, seed=0)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)
    first, last = report["history"][0], report["history"][-1]
    assert last["action_mse"] < 0.5 * first["action_mse"] and last["value_mse"] < first["value_mse"]
    demo = rollout_expert(plans, SHORT, agent, rollouts=128, noise=0.2, seed=0)  # the same draw
    obs = demo.observations.reshape(-1, demo.observations.shape[-1])[demo.alive.reshape(-1)]
    np.testing.assert_allclose(venv.obs_rms.mean, obs.mean(axis=0), rtol=1e-5, atol=1e-6)
    assert venv.obs_rms.count == report["samples"] == obs.shape[0]
    assert report["expert_return_mean_noise_free"] > report["expert_return_mean_noisy"]
    model.learn(64)  # PPO trains on from the warm start


def test_a_learner_acts_in_place_of_the_expert_which_still_labels_the_states(plans):
    """DAgger's rollouts: a learner that replays the expert's actions visits the expert's states bit for bit, and
    the labels there (the plan's nearest point in (θ, θ̇), not its point at that time) are the expert's own through
    the move (the plan's points are distinct), within 0.02 of the [-1, 1] action at rest (where they are not);
    a learner that holds still (torque rate 0) visits other states, where the labels are the expert's correction
    (a move: far from 0), not the learner's action."""
    agent = AgentSettings(max_torque_rate=10.0, drop=("time",), angle_error=True)
    expert = rollout_expert(plans, SHORT, agent, rollouts=1, noise=0.0, seed=0)
    step = iter(range(expert.actions.shape[0]))
    replay = rollout_expert(plans, SHORT, agent, rollouts=1, noise=0.0, seed=0, learner=lambda obs: expert.actions[next(step)])
    assert np.array_equal(replay.observations, expert.observations)
    for j, plan in enumerate(plans):  # through the move: until the plan's hub rate, past its peak, is below 1 % of it
        rate = np.abs(plan.states[:, ObservationLayout((plan.states.shape[1] - 2) // 2).theta_dot])  # θ̇ [rad/s]
        peak = int(np.argmax(rate))
        moving = peak + int(np.argmax(rate[peak:] < 0.01 * rate[peak]))
        assert moving > 20 and np.array_equal(replay.actions[:moving, j], expert.actions[:moving, j])
    np.testing.assert_allclose(replay.actions, expert.actions, rtol=0, atol=0.02)
    still = rollout_expert(plans, SHORT, agent, rollouts=1, noise=0.0, seed=0, learner=lambda obs: np.zeros(len(obs)))
    assert np.array_equal(still.observations[0], expert.observations[0])
    # held at its start, the hub never moves: the angle error (last entry) stays the whole move
    np.testing.assert_allclose(still.observations[-1, :, -1], still.observations[0, :, -1], atol=2e-3)
    assert np.abs(still.observations[0, :, -1]).min() > 0.05
    assert np.all(np.abs(still.actions[:10]).max(axis=0) > 0.5)  # the expert would push hard towards the target


def test_dagger_rounds_add_the_clones_own_rollouts_and_fit_again(plans, monkeypatch):
    from stable_baselines3 import PPO

    from agents.vec_env import make_training_env

    monkeypatch.setattr("agents.demonstrations.expert_plans", lambda *a, **k: plans)
    agent = AgentSettings(max_torque_rate=10.0, drop=("time",), angle_error=True)
    venv = make_training_env(4, SHORT, seed=0, normalize={"norm_obs": True, "norm_reward": True}, agent=agent)
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, seed=0, device="cpu")
    settings = WarmStart(manoeuvres=2, rollouts=8, noise=0.2, epochs=4, dagger_rounds=2, dagger_epochs=3)
    report = warm_start(model, venv, agent, SHORT, settings, seed=0)
    first = int(venv.obs_rms.count)  # the statistics stay the expert's demonstrations'
    rounds = report["dagger"]
    assert [r["round"] for r in rounds] == [1, 2] and len(report["history"]) == 4 + 2 * 3
    assert first < rounds[0]["samples"] < rounds[1]["samples"] == report["samples"] <= 3 * first
    assert all(np.isfinite(r["clone_return_mean_noise_free"]) and r["clone_return_mean_noise_free"] < 0 for r in rounds)


def test_dagger_rounds_need_an_mlp_policy(plans, monkeypatch):
    from sb3_contrib import RecurrentPPO

    from agents.vec_env import make_training_env

    monkeypatch.setattr("agents.demonstrations.expert_plans", lambda *a, **k: plans)
    agent = AgentSettings(max_torque_rate=10.0, drop=("time",), angle_error=True)
    venv = make_training_env(2, SHORT, seed=0, normalize={"norm_obs": True, "norm_reward": True}, agent=agent)
    model = RecurrentPPO("MlpLstmPolicy", venv, n_steps=32, batch_size=64, seed=0, device="cpu")
    with pytest.raises(ValueError, match="warm_start.dagger_rounds=1 is invalid for a recurrent policy"):
        warm_start(model, venv, agent, SHORT, WarmStart(manoeuvres=2, rollouts=2, epochs=1, dagger_rounds=1), seed=0)
    with pytest.raises(ValueError, match="warm_start.bc_steps=10 is invalid for a recurrent policy"):
        warm_start(model, venv, agent, SHORT, WarmStart(manoeuvres=2, rollouts=2, epochs=1, bc_steps=10), seed=0)


@pytest.mark.parametrize("value, field", [
    ({"manoeuvres": 0}, "manoeuvres"), ({"noise": -0.1}, "noise"), ({"learning_rate": 0}, "learning_rate"),
    ({"plan_starts": []}, "plan_starts"), ({"epoch": 3}, "epoch"), ("yes", "warm_start"),
    ({"dagger_rounds": -1}, "dagger_rounds"), ({"dagger_epochs": 0}, "dagger_epochs"),
    ({"bc_steps": -1}, "bc_steps"), ({"bc_batches": 0}, "bc_batches"),
])
def test_warm_start_settings_reject_bad_values(value, field):
    with pytest.raises(ValueError, match=field):
        WarmStart.from_mapping(value)


def test_train_py_warm_starts_and_keeps_the_exploration_noise(tmp_path):
    """train.py with a warm start: its report in the run, and log_std still log_std_init after PPO (frozen)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from stable_baselines3 import PPO

    root = Path(__file__).resolve().parents[1]
    run = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, str(root / "train.py"), "--timesteps", "1024", "--n-envs", "4", "--out", str(run), "--no-eval",
         "--no-progress-bar", "--env-kwargs", "episode_duration=0.4", "--hyperparams", "n_steps=128", "batch_size=128",
         "n_epochs=2", "policy_kwargs={net_arch: [16], log_std_init: -2.0}",
         "warm_start={manoeuvres: 2, rollouts: 2, epochs: 2, bc_steps: 2048, bc_batches: 2}"],
        cwd=root, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads((run / "warm_start.json").read_text())
    assert report["plans"] == 2 and report["samples"] > 0 and len(report["history"]) == 2
    log_std = PPO.load(run / "model.zip", device="cpu").policy.log_std.detach().numpy()
    assert np.all(log_std == np.float32(-2.0))
    # behaviour cloning beside PPO: after the first update only (512 steps), at weight 1 - steps / 2048; the second
    # update ends the run
    import csv

    with open(next((run / "logs").glob("*/progress.csv"))) as f:
        weights = [float(r["train/bc_weight"]) for r in csv.DictReader(f) if r.get("train/bc_weight")]
    np.testing.assert_allclose(weights, [1 - 512 / 2048], rtol=1e-6)
    # a resumed run has no demonstrations: refused before bc_steps, with the field and the run's steps
    res = subprocess.run([sys.executable, str(root / "train.py"), "--resume", str(run), "--timesteps", "2048"],
                         cwd=root, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "warm_start.bc_steps=2048 is invalid for a run resumed at 1024 steps" in res.stderr


def test_hold_actor_keeps_the_clone_while_the_critic_learns():
    from stable_baselines3 import PPO

    from agents.demonstrations import actor_parameters, hold_actor_callback
    from agents.vec_env import make_training_env

    def params(model):
        actor = [p.detach().clone() for p in actor_parameters(model.policy)]
        critic = [p.detach().clone() for p in model.policy.mlp_extractor.value_net.parameters()]
        return actor, critic

    venv = make_training_env(4, SHORT, seed=0, agent=AgentSettings(gravity_feedforward=True))
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=2, seed=0, device="cpu")
    actor0, critic0 = params(model)
    model.learn(256, callback=hold_actor_callback(model.policy, until_steps=10**9))
    actor1, critic1 = params(model)
    assert all(np.array_equal(a, b) for a, b in zip(actor0, actor1))
    assert not all(np.array_equal(a, b) for a, b in zip(critic0, critic1))
    model.learn(256, reset_num_timesteps=False, callback=hold_actor_callback(model.policy, until_steps=300))
    actor2, _ = params(model)
    assert not all(np.array_equal(a, b) for a, b in zip(actor1, actor2))  # released at 300 steps


def test_plan_hessian_is_validated_and_keys_only_the_new_plans():
    from agents.demonstrations import WarmStart, plans_key

    with pytest.raises(ValueError, match="warm_start.plan_hessian='gauss' is invalid: expected one of objective, exact"):
        WarmStart.from_mapping({"plan_hessian": "gauss"})
    exact, fast = WarmStart.from_mapping({}), WarmStart.from_mapping({"plan_hessian": "objective"})
    assert "plan_hessian" not in plans_key({}, exact)  # the key of every run recorded before the setting
    assert plans_key({}, fast)["plan_hessian"] == "objective"


def test_behaviour_cloning_beside_ppo_pulls_the_actor_to_the_demonstrations(plans):
    """The same PPO run (seed, updates) with and without the callback: with it, the actor's mean action is
    nearer the demonstrations' actions (squared error, [-1, 1] action units); outside its window (bc_steps
    reached before the first update) it leaves the run bit for bit as it was."""
    import torch
    from stable_baselines3 import PPO

    from agents.demonstrations import actor_parameters, behaviour_cloning_callback
    from agents.vec_env import make_training_env

    agent = AgentSettings(max_torque_rate=10.0, drop=("time",), angle_error=True)
    demo = rollout_expert(plans, SHORT, agent, rollouts=4, noise=0.2, seed=0)
    obs = demo.observations.reshape(-1, demo.observations.shape[-1])[demo.alive.reshape(-1)]
    target = demo.actions.reshape(-1)[demo.alive.reshape(-1)]

    def run(settings):
        torch.manual_seed(0)
        venv = make_training_env(4, SHORT, seed=0, agent=agent)
        model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=2, learning_rate=1e-3, seed=0,
                    device="cpu")
        model.learn(1024, callback=None if settings is None else behaviour_cloning_callback(model.policy, demo,
                                                                                             settings, seed=0))
        with torch.no_grad():
            mean = model.policy.get_distribution(torch.as_tensor(obs)).distribution.mean.numpy()[:, 0]
        return float(np.mean((mean - target) ** 2)), [p.detach().clone() for p in actor_parameters(model.policy)]

    plain, plain_actor = run(None)
    cloned, _ = run(WarmStart(bc_steps=1024, bc_batches=200, batch_size=256))
    assert cloned < 0.5 * plain
    _, outside_actor = run(WarmStart(bc_steps=100, bc_batches=20, batch_size=256))
    assert all(torch.equal(a, b) for a, b in zip(plain_actor, outside_actor))
