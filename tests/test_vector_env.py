"""FlexLinkVectorEnv: make_vec, equivalence with the single env, autoreset modes, info, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import gymnasium as gym
from gymnasium.vector import AutoresetMode

import flexlink_gym  # noqa: F401  (registers FlexLink-v0)
from flexlink_gym import FlexibleLink, FlexLinkVectorEnv, LinkParams
from flexlink_gym.physics.core import PARALLEL_MIN_BATCH
from flexlink_gym.task import REWARD_TERMS

S = 6  # state size with two modes; obs[S] target, obs[S + 1] θ0, obs[S + 2] time, obs[S + 3] τ_prev
OBS = S + 4  # observation size 2n+6
KW = dict(payload_mass_range=(0.0, 0.5), damping_ratio_range=(0.0, 0.02), obs_noise_std=1e-4)


def actions(count, num_envs=1, seed=0, high=50.0):
    """Random torques, large enough that some episodes fail (hub rate / deflection limits)."""
    return np.random.default_rng(seed).uniform(-high, high, (count, num_envs, 1)).astype(np.float32)


def mixed_actions(seed=0):
    """Random torques with a ±50 N·m square wave at the first free-hub resonance in the middle (a failure)."""
    square = np.where((np.arange(120) // 12) % 2 == 0, 50.0, -50.0).astype(np.float32)[:, None, None]
    return np.concatenate([actions(250, seed=seed), square, actions(330, seed=seed + 1)])


def test_make_vec_picks_native_vector_env_and_passes_kwargs():
    envs = gym.make_vec("FlexLink-v0", num_envs=64, max_torque=30.0, episode_duration=0.5, control_dt=0.004)
    assert isinstance(envs.unwrapped, FlexLinkVectorEnv)
    assert envs.num_envs == 64
    assert envs.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert envs.metadata["render_fps"] == 250
    assert envs.single_action_space.high[0] == pytest.approx(30.0)
    assert envs.action_space.shape == (64, 1) and envs.observation_space.shape == (64, OBS)
    assert envs.unwrapped.max_episode_steps == 200  # the registered time limit
    obs, info = envs.reset(seed=0)
    assert obs.shape == (64, OBS) and obs.dtype == np.float32
    for k in range(125):
        obs, rew, term, trunc, info = envs.step(np.zeros((64, 1), np.float32))
    assert trunc.all()  # episode_duration 0.5 s / 4 ms = 125 steps, before the 200-step limit
    assert obs[0, S + 2] == np.float32(0.5)


def test_vector_env_of_one_equals_single_env_across_autoresets():
    single = gym.make("FlexLink-v0", **KW)
    envs = gym.make_vec("FlexLink-v0", num_envs=1, **KW)
    acts = mixed_actions()
    obs_s, info_s = single.reset(seed=123)
    obs_v, info_v = envs.reset(seed=123)
    np.testing.assert_array_equal(obs_v[0], obs_s)
    assert info_v["payload_mass"][0] == info_s["payload_mass"]
    episodes, failures, k = 0, 0, 0
    while k < len(acts):
        obs_s, r_s, te_s, tr_s, info_s = single.step(acts[k, 0])
        obs_v, r_v, te_v, tr_v, info_v = envs.step(acts[k])
        k += 1
        np.testing.assert_array_equal(obs_v[0], obs_s)
        assert (r_v[0], te_v[0], tr_v[0]) == (r_s, te_s, tr_s)
        np.testing.assert_array_equal(info_v["state"][0], info_s["state"])
        if te_s or tr_s:
            episodes += 1
            failures += te_s
            if te_s:
                assert info_v["failure"][0] == info_s["failure"]
            # NEXT_STEP: the vector env resets on its next step (ignoring the action)
            obs_s, info_s = single.reset()
            obs_v, r_v, te_v, tr_v, info_v = envs.step(acts[min(k, len(acts) - 1)])
            np.testing.assert_array_equal(obs_v[0], obs_s)
            assert (r_v[0], te_v[0], tr_v[0]) == (0.0, False, False)
            assert info_v["payload_mass"][0] == info_s["payload_mass"] and info_v["_payload_mass"][0]
    assert episodes >= 3 and failures >= 1  # the rollout crossed resets after truncation and failure


def test_same_step_vector_env_of_one_equals_single_env():
    single = gym.make("FlexLink-v0", **KW)
    envs = gym.make_vec("FlexLink-v0", num_envs=1, autoreset_mode=AutoresetMode.SAME_STEP, **KW)
    obs_s, _ = single.reset(seed=9)
    obs_v, _ = envs.reset(seed=9)
    resets = failures = 0
    for a in mixed_actions(seed=5):
        obs_s, r_s, te_s, tr_s, info_s = single.step(a[0])
        obs_v, r_v, te_v, tr_v, info_v = envs.step(a)
        assert (r_v[0], te_v[0], tr_v[0]) == (r_s, te_s, tr_s)
        if te_s or tr_s:
            resets += 1
            failures += te_s
            np.testing.assert_array_equal(info_v["final_obs"][0], obs_s)
            assert info_v["final_info"]["time"][0] == info_s["time"]
            obs_s, info_s = single.reset()
        np.testing.assert_array_equal(obs_v[0], obs_s)
    assert resets >= 3 and failures >= 1


def test_per_component_noise_in_every_row_across_autoresets():
    """Rows that step while others reset draw their noise scaled per component too: with θ's std 0, every
    row's θ is the true one, and no other component's noise exceeds 6 of its stds (where the state is inside
    the observation bounds, which clip it)."""
    sigma = np.array([0.0, 2e-5, 5e-6, 4e-3, 2e-3, 1e-3])
    envs = gym.make_vec("FlexLink-v0", num_envs=3, obs_noise_std=sigma)
    low, high = envs.single_observation_space.low[1:S], envs.single_observation_space.high[1:S]
    envs.reset(seed=4)
    resets = 0
    for act in mixed_actions():
        obs, _, terminated, truncated, info = envs.step(np.repeat(act, 3, axis=0) * [[1.0], [0.5], [0.2]])
        x = info["state"]
        np.testing.assert_array_equal(obs[:, 0], x[:, 0].astype(np.float32))
        inside = (x[:, 1:S] > low) & (x[:, 1:S] < high)
        error = np.abs(obs[:, 1:S] - x[:, 1:S]) - 1e-6 * np.abs(x[:, 1:S])  # less float32 rounding
        assert np.all(error[inside] < np.broadcast_to(6 * sigma[1:], error.shape)[inside])
        resets += int(np.sum(terminated | truncated))
    assert resets >= 3


def test_next_step_autoreset_semantics():
    envs = FlexLinkVectorEnv(num_envs=3, episode_duration=0.05)  # 10 steps
    obs, _ = envs.reset(seed=0, options={"theta0": [0.0, 0.1, 0.2], "target": 0.3})
    link = FlexibleLink(LinkParams())
    # τ_prev at reset: each row's holding torque at its θ0
    np.testing.assert_array_equal(obs[:, S + 3], np.float32(link.holding_torque(np.array([0.0, 0.1, 0.2]))))
    hold = np.zeros((3, 1), np.float32)
    for k in range(10):
        obs, rew, term, trunc, info = envs.step(hold)
    assert trunc.all() and not term.any()
    assert np.all(obs[:, S + 2] == np.float32(0.05))
    assert "final_obs" not in info
    obs, rew, term, trunc, info = envs.step(np.full((3, 1), 50.0, np.float32))  # action ignored
    assert np.all(rew == 0.0) and not term.any() and not trunc.any()
    assert np.all(obs[:, S + 2] == 0.0)
    assert info["_payload_mass"].all() and not info["_torque"].any() and not info["_reward_band"].any()
    np.testing.assert_array_equal(obs[:, :S], info["state"].astype(np.float32))
    # the reset rows' τ_prev is the holding torque at their new θ0, not the last episode's torque
    np.testing.assert_allclose(obs[:, S + 3], link.holding_torque(info["theta0"]), rtol=1e-6)
    assert np.all(info["state"][:, S // 2] == 0.0)  # at rest: the 50 N·m were not applied
    obs, rew, *_ , info = envs.step(hold)
    assert np.all(obs[:, S + 2] == np.float32(0.005)) and info["_torque"].all()
    assert np.all(obs[:, S + 3] == 0.0)  # τ_prev: the torque just applied


def test_same_step_autoreset_semantics_final_obs_and_final_info():
    envs = gym.make_vec("FlexLink-v0", num_envs=4, autoreset_mode="SameStep", episode_duration=0.05)
    envs.reset(seed=0)
    acts = np.array([[0.0], [0.0], [0.0], [0.0]], np.float32)
    for k in range(9):
        obs, rew, term, trunc, info = envs.step(acts)
        assert "final_obs" not in info
    obs, rew, term, trunc, info = envs.step(acts)
    assert trunc.all()
    assert np.all(obs[:, S + 2] == 0.0)  # already the next episode's first observation
    assert info["_final_obs"].all() and info["_final_info"].all()
    final = np.stack(info["final_obs"])
    assert final.shape == (4, OBS) and np.all(final[:, S + 2] == np.float32(0.05))
    assert np.all(final[:, S + 3] == 0.0)  # the last episode's last torque
    fi = info["final_info"]
    assert np.all(fi["time"] == pytest.approx(0.05)) and fi["_time"].all() and fi["_reward_band"].all()
    assert rew[0] == pytest.approx(sum(fi[t][0] for t in REWARD_TERMS), rel=1e-12)
    assert REWARD_TERMS == ("reward_band", "reward_guide", "reward_effort", "reward_torque_rate",
                            "reward_deflection", "reward_failure")
    # the returned info of a reset sub-env is its reset info
    assert info["_payload_mass"].all() and not info["_torque"].any()
    np.testing.assert_array_equal(info["time"], np.zeros(4))


def test_same_step_mixed_done_and_running_sub_envs():
    envs = FlexLinkVectorEnv(num_envs=2, autoreset_mode=AutoresetMode.SAME_STEP)
    envs.reset(seed=0, options={"theta0": 0.0, "target": 0.0})
    half = 12  # ±50 N·m at the first free-hub resonance fails sub-env 0; sub-env 1 holds still
    hold = FlexibleLink(LinkParams()).holding_torque(0.0)
    for k in range(60):
        a = np.array([[50.0 if (k // half) % 2 == 0 else -50.0], [hold]], np.float32)
        obs, rew, term, trunc, info = envs.step(a)
        if term[0]:
            break
    assert term[0] and not term[1] and not trunc.any()
    assert info["_final_obs"].tolist() == [True, False] and info["final_obs"][1] is None
    assert info["final_info"]["failure"][0] == "deflection_limit" and info["final_info"]["_failure"][0]
    assert not info["final_info"]["_time"][1]
    assert info["_torque"].tolist() == [False, True] and info["_payload_mass"].tolist() == [True, False]
    assert obs[0, S + 2] == 0.0 and obs[1, S + 2] == np.float32((k + 1) * 0.005)
    assert np.isfinite(np.stack([info["final_obs"][0], obs[0], obs[1]])).all()


def test_disabled_autoreset_needs_masked_reset():
    envs = FlexLinkVectorEnv(num_envs=2, autoreset_mode=AutoresetMode.DISABLED, episode_duration=0.01)
    obs0, _ = envs.reset(seed=0)
    envs.step(np.zeros((2, 1), np.float32))
    obs, _, _, trunc, _ = envs.step(np.zeros((2, 1), np.float32))
    assert trunc.all()
    with pytest.raises(RuntimeError, match="reset_mask"):
        envs.step(np.zeros((2, 1), np.float32))
    obs, info = envs.reset(options={"reset_mask": np.array([True, True])})
    assert np.all(obs[:, S + 2] == 0.0) and info["_state"].all()
    envs.step(np.zeros((2, 1), np.float32))
    obs, info = envs.reset(options={"reset_mask": np.array([False, True])})
    assert obs[0, S + 2] == np.float32(0.005) and obs[1, S + 2] == 0.0
    assert info["_theta0"].tolist() == [False, True]


def test_info_masks_and_failure_only_where_terminated():
    envs = FlexLinkVectorEnv(num_envs=8)
    envs.reset(seed=2)
    obs, rew, term, trunc, info = envs.step(actions(1, 8)[0])
    for key, value in info.items():
        if not key.startswith("_"):
            assert info["_" + key].shape == (8,) and len(value) == 8
    assert info["state"].shape == (8, S) and info["state"].dtype == np.float64
    assert "failure" not in info  # no sub-env failed on its first step
    assert rew.dtype == np.float64 and term.dtype == np.bool_ and trunc.dtype == np.bool_


def test_per_sub_env_reset_options_and_bad_input():
    envs = FlexLinkVectorEnv(num_envs=3)
    obs, info = envs.reset(seed=0, options={"theta0": [-0.2, 0.0, 0.2], "target": 0.5})
    np.testing.assert_array_equal(obs[:, S + 1], np.float32([-0.2, 0.0, 0.2]))
    np.testing.assert_array_equal(info["target"], [0.5, 0.5, 0.5])
    with pytest.raises(ValueError, match="unknown"):
        envs.reset(options={"start": 0.0})
    with pytest.raises(ValueError, match="target"):
        envs.reset(options={"target": [0.0, 3.0, 0.0]})
    with pytest.raises(ValueError, match="theta0"):
        envs.reset(options={"theta0": [0.0, 0.1]})
    with pytest.raises(ValueError, match="shape"):
        envs.step(np.zeros((3,), np.float32))
    with pytest.raises(ValueError, match="finite"):
        envs.step(np.array([[0.0], [np.nan], [0.0]], np.float32))
    with pytest.raises(ValueError, match="autoreset_mode"):
        FlexLinkVectorEnv(num_envs=2, autoreset_mode="sometimes")
    with pytest.raises(ValueError, match="num_envs"):
        FlexLinkVectorEnv(num_envs=0)
    with pytest.raises(ValueError, match="sim_dt"):
        gym.make_vec("FlexLink-v0", num_envs=2, control_dt=0.005, sim_dt=0.003)
    with pytest.raises(ValueError, match="payload_mass_range"):
        gym.make_vec("FlexLink-v0", num_envs=2, payload_mass_range=(0.5, 0.1))


def test_multithreaded_batch_matches_single_env_rows():
    n = PARALLEL_MIN_BATCH + 8  # uses the multi-threaded core kernel
    envs = FlexLinkVectorEnv(num_envs=n)
    envs.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    single = gym.make("FlexLink-v0")
    acts = actions(40, n, seed=3, high=30.0)
    for a in acts:
        obs_v, rew_v, *_ = envs.step(a)
    for row in (0, 137, n - 1):
        single.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
        for a in acts:
            obs_s, rew_s, *_ = single.step(a[row])
        np.testing.assert_allclose(obs_v[row], obs_s, rtol=1e-6, atol=1e-9)
        assert rew_v[row] == pytest.approx(rew_s, rel=1e-9)


def test_render_first_sub_env():
    envs = gym.make_vec("FlexLink-v0", num_envs=4, render_mode="rgb_array")
    envs.reset(seed=0)
    frame = envs.render()
    assert frame.shape == (500, 500, 3) and frame.dtype == np.uint8
    envs.close()
