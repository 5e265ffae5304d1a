"""flexlink_gym.wrappers: the agent-side transforms, single-env and vector forms, against each other and the env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import flexlink_gym  # noqa: F401  (registers FlexLink-v0)
from flexlink_gym import FlexibleLink, LinkParams
from flexlink_gym.task import ObservationLayout
from flexlink_gym.wrappers import (
    AgentObservation, EpisodeMetrics, GravityFeedforwardAction, PrecisionReward, VectorAgentObservation,
    TorqueRateAction, VectorEpisodeMetrics, VectorGravityFeedforwardAction, VectorPrecisionReward,
    VectorTorqueRateAction, typical_scales,
)

PAPER = {"theta0": 0.0, "target": 0.5}


def agent_env(**kw):
    env = gym.make("FlexLink-v0", **kw)
    return AgentObservation(EpisodeMetrics(GravityFeedforwardAction(env)), drop=["time"], angle_error=True)


def agent_vec(n, mode, **kw):
    venv = gym.make_vec("FlexLink-v0", num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode=mode, **kw)
    return VectorAgentObservation(VectorEpisodeMetrics(VectorGravityFeedforwardAction(venv)), drop=["time"],
                                  angle_error=True)


def test_feedforward_action_zero_holds_the_link_at_rest():
    """a = 0 is the holding torque FlexibleLink.holding_torque(θ) (G cos θ − g sin θ γᵀq_s): rest stays rest."""
    env = GravityFeedforwardAction(gym.make("FlexLink-v0"))
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    obs, _ = env.reset(seed=0, options={"theta0": 0.3, "target": 0.3})
    tau_hold = FlexibleLink(LinkParams()).holding_torque(0.3)
    assert 4.0 < tau_hold < 6.0  # about 5.4 N·m cos θ on the Table-1 link
    for _ in range(50):
        obs, reward, _, _, info = env.step(np.zeros(1, np.float32))
    assert info["torque"] == pytest.approx(tau_hold, rel=1e-5)
    assert abs(obs[0] - 0.3) < 1e-6 and abs(obs[3]) < 1e-5 and reward > -1e-6


def test_feedforward_torque_is_clipped_and_without_feedforward_is_a_rescale():
    env = GravityFeedforwardAction(gym.make("FlexLink-v0", max_torque=20.0), feedforward=False)
    env.reset(seed=0, options=PAPER)
    torques = [env.step(np.array([a], np.float32))[4]["torque"] for a in (1.0, -0.25, 3.0)]
    assert torques == [20.0, -5.0, 20.0]
    ff = GravityFeedforwardAction(gym.make("FlexLink-v0", max_torque=20.0))
    hold = FlexibleLink(LinkParams()).holding_torque(0.0)
    np.testing.assert_allclose(ff.torque(np.array([[1.0], [0.0], [-1.0]]), np.zeros(3)).ravel(),
                               [20.0, hold, -20.0 + hold], rtol=1e-6)


def test_feedforward_uses_the_given_nominal_link():
    heavy = {"payload_mass": 0.5}
    env = GravityFeedforwardAction(gym.make("FlexLink-v0"), params=heavy)
    expected = FlexibleLink(LinkParams(payload_mass=0.5)).holding_torque(0.2)
    assert float(env.torque(np.zeros((1, 1)), np.array([0.2]))[0, 0]) == pytest.approx(expected, rel=1e-6)
    assert expected > FlexibleLink(LinkParams()).holding_torque(0.2) + 1.0  # the payload adds m_p g L cos θ ≈ 3.6 N·m


def test_agent_observation_drops_features_and_appends_the_angle_error():
    raw = gym.make("FlexLink-v0")
    env = AgentObservation(raw, drop=["time"], angle_error=True)
    assert env.observation_space.shape == (10,)  # 10 raw [θ, a, θ̇, ȧ, target, θ0, time, τ_prev] - time + e
    obs, _ = env.reset(seed=1, options=PAPER)
    raw_obs = raw.unwrapped._batch.obs[0]
    np.testing.assert_array_equal(obs[:8], raw_obs[:8])  # state, target, θ0
    hold = FlexibleLink(LinkParams()).holding_torque(0.0)
    assert obs[8] == raw_obs[9] == np.float32(hold)  # τ_prev, after the dropped time
    assert obs[9] == np.float32(raw_obs[0] - raw_obs[6]) == np.float32(-0.5)
    assert env.observation_space.contains(obs)
    assert env.observation_space.high[8] == np.float32(50.0)  # τ_prev's bound: max_torque
    dropped = AgentObservation(gym.make("FlexLink-v0"), drop=["target", "theta0", "time", "previous_torque"])
    assert dropped.observation_space.shape == (6,)
    # dropping τ_prev too gives the observation before it existed: [θ, a, θ̇, ȧ, target, θ0, e]
    legacy = AgentObservation(gym.make("FlexLink-v0"), drop=["time", "previous_torque"], angle_error=True)
    assert legacy.observation_space.shape == (9,)
    lobs, _ = legacy.reset(seed=1, options=PAPER)
    np.testing.assert_array_equal(lobs, np.r_[obs[:8], obs[9]])
    batch = env.observation(np.stack([raw_obs, raw_obs]))
    assert batch.shape == (2, 10)


def test_fine_error_resolves_the_angle_error_near_the_target():
    """tanh(e / fine_error) after e: 2.5 mrad (the settling band of a 0.25 rad move) with fine_error 5 mrad
    is tanh(0.5) = 0.462, and a whole move saturates it; in the sensor layout e is the quantised encoder's."""
    raw = gym.make("FlexLink-v0")
    env = AgentObservation(raw, drop=["time"], angle_error=True, fine_error=0.005)
    assert env.observation_space.shape == (11,)
    assert env.observation_space.low[10] == -1.0 and env.observation_space.high[10] == 1.0
    obs, _ = env.reset(seed=1, options={"theta0": 0.2475, "target": 0.25})
    assert obs[9] == pytest.approx(-0.0025, abs=1e-7)
    assert obs[10] == pytest.approx(np.tanh(-0.5), rel=1e-5) == pytest.approx(-0.46212, rel=1e-4)
    far, _ = env.reset(seed=1, options=PAPER)
    assert far[10] == pytest.approx(-1.0, abs=1e-6) and env.observation_space.contains(far)
    alone = AgentObservation(gym.make("FlexLink-v0"), fine_error=0.005, scale="bounds")
    aobs, _ = alone.reset(seed=1, options=PAPER)
    assert alone.observation_space.shape == (11,) and aobs[10] == pytest.approx(-1.0, abs=1e-6)  # not divided
    sensors = gym.make("FlexLink-v0", observation="sensors")
    senv = AgentObservation(sensors, drop=["time"], angle_error=True, fine_error=0.005)
    sobs, _ = senv.reset(seed=3, options={"theta0": 0.001, "target": 0.0})
    assert sobs[-1] == pytest.approx(np.tanh(sobs[-2] / 0.005), rel=1e-5)  # from the quantised encoder
    batch = env.observation(np.stack([raw.unwrapped._batch.obs[0]] * 2))
    assert batch.shape == (2, 11) and batch[0, 10] == pytest.approx(np.tanh(batch[0, 9] / 0.005), rel=1e-5)


def test_scaled_observation_is_within_unit_bounds_and_typical_scales_are_physical():
    env = AgentObservation(gym.make("FlexLink-v0"), scale="bounds")
    assert np.all(env.observation_space.high <= 1.0 + 1e-6) and np.all(env.observation_space.low >= -1.0 - 1e-6)
    raw = gym.make("FlexLink-v0")
    scales = typical_scales(raw.observation_space)
    assert scales.shape == (10,)
    assert scales[0] == 0.5 and scales[3] == 5.0 and scales[8] == 1.0  # time: the 1 s episode
    assert scales[9] == 50.0  # τ_prev: max_torque
    assert typical_scales(gym.make("FlexLink-v0", max_torque=20.0).observation_space)[9] == 20.0
    w = FlexibleLink(LinkParams()).natural_frequencies
    assert scales[1] == 0.05 and scales[2] == pytest.approx(0.05 * (w[0] / w[1]) ** 2)  # ≈ 1.3 mm
    assert 1e-3 < scales[2] < 2e-3 and scales[5] == pytest.approx(2.0 * w[0] / w[1])
    typical = AgentObservation(raw, scale="typical")
    obs, _ = typical.reset(seed=0, options=PAPER)
    np.testing.assert_allclose(obs, raw.unwrapped._batch.obs[0] / scales.astype(np.float32), rtol=1e-6)


@pytest.mark.parametrize("kwargs, field", [
    ({"drop": ["tme"]}, "drop"), ({"drop": "time"}, "drop"), ({"angle_error": "yes"}, "angle_error"),
    ({"scale": "unit"}, "scale"), ({"fine_error": 0.0}, "fine_error"), ({"fine_error": float("nan")}, "fine_error"),
    ({"fine_error": True}, "fine_error"),
])
def test_agent_observation_rejects_bad_kwargs(kwargs, field):
    with pytest.raises(ValueError, match=field):
        AgentObservation(gym.make("FlexLink-v0"), **kwargs)


def test_wrappers_reject_bad_kwargs_and_a_wrong_order():
    with pytest.raises(ValueError, match="feedforward=1"):
        GravityFeedforwardAction(gym.make("FlexLink-v0"), feedforward=1)
    with pytest.raises(ValueError, match="params"):
        GravityFeedforwardAction(gym.make("FlexLink-v0"), params={"no_such_field": 1.0})
    with pytest.raises(ValueError, match="w_angle=-1"):
        PrecisionReward(gym.make("FlexLink-v0"), w_angle=-1)
    with pytest.raises(ValueError, match="vib_scale=0"):
        PrecisionReward(gym.make("FlexLink-v0"), vib_scale=0)
    with pytest.raises(ValueError, match="residual_window"):
        EpisodeMetrics(gym.make("FlexLink-v0"), residual_window=0.0)
    with pytest.raises(ValueError, match="raw FlexLink-v0 observation"):
        EpisodeMetrics(AgentObservation(gym.make("FlexLink-v0"), drop=["time"]))


def test_wrapped_env_passes_the_gymnasium_checker():
    check_env(agent_env().unwrapped)  # the raw env
    check_env(agent_env(), skip_render_check=True)


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP])
def test_vector_forms_match_the_single_env_forms_across_autoresets(mode):
    """Same seed, same actions: the vector wrappers give the single-env wrappers' transitions and metrics."""
    n, steps = 3, 430
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.05, 0.05, (steps, n, 1)).astype(np.float32)
    actions[:, 0] = 1.0  # sub-env 0 spins up and fails; the others time out
    venv = agent_vec(n, mode)
    obs, _ = venv.reset(seed=5, options=PAPER)
    assert venv.single_action_space == gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    assert venv.single_observation_space.shape == (10,)
    envs = [agent_env() for _ in range(n)]
    singles = [e.reset(seed=5, options=PAPER)[0] for e in envs]
    np.testing.assert_array_equal(obs, np.stack(singles))
    pending = np.zeros(n, dtype=bool)
    ended = {i: [] for i in range(n)}
    from flexlink_gym.task import EP_TARGET, EP_THETA0

    ep = venv.unwrapped._batch.ep  # per-row episode data [target, θ0, ...] of the batch (float64)

    def realign(i):  # the vector env drew sub-env i's next episode: start the single env on it, exactly
        envs[i].reset(options={"theta0": float(ep[i, EP_THETA0]), "target": float(ep[i, EP_TARGET])})

    for k in range(steps):
        obs, rew, term, trunc, info = venv.step(actions[k])
        for i in range(n):
            if pending[i]:  # NEXT_STEP: this step reset sub-env i
                pending[i] = False
                realign(i)
                continue
            o, r, te, tr, inf = envs[i].step(actions[k, i])
            # the single env runs the same episodes (same θ0, target, float64): the same arithmetic
            rel = 1e-12
            if te or tr:
                final = info["final_obs"][i] if mode == AutoresetMode.SAME_STEP else obs[i]
                np.testing.assert_allclose(final, o, rtol=rel, atol=1e-7)
                where = info["final_info"] if mode == AutoresetMode.SAME_STEP else info
                assert where["_flexlink"][i]
                for key, value in inf["flexlink"].items():
                    assert where["flexlink"][key][i] == pytest.approx(value, rel=rel, abs=1e-9), key
                ended[i].append(inf["flexlink"])
                if mode == AutoresetMode.SAME_STEP:
                    realign(i)
                else:
                    pending[i] = True
            else:
                np.testing.assert_allclose(obs[i], o, rtol=rel, atol=0)
                assert rew[i] == pytest.approx(r, rel=rel)
    assert ended[0] and ended[0][0]["failure"] and ended[0][0]["peak_torque"] == 50.0
    assert ended[1] and not ended[1][0]["failure"]
    assert ended[1][0]["final_angle_error"] > 0 and ended[1][0]["residual_vibration"] > 0


def test_vector_precision_reward_keeps_the_env_reward():
    venv = gym.make_vec("FlexLink-v0", num_envs=2, vectorization_mode="vector_entry_point")
    shaped = VectorPrecisionReward(VectorGravityFeedforwardAction(venv), w_angle=1.0, angle_scale=0.05)
    shaped.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    _, rew, _, _, info = shaped.step(np.zeros((2, 1), np.float32))
    # |e| = 0.5 rad ≥ angle_scale: the angle term is saturated at w_angle = 1
    np.testing.assert_allclose(info["env_reward"] - rew, 1.0, rtol=1e-6)


def _potential(info, target, w_progress, w_calm):
    """The shaping potential in closed form from the env's own info (float64):
    Φ = −w_progress·|θ − target|/0.5 rad − w_calm·|v_t − v_s(θ)|/0.01 m."""
    e = float(info["state"][0]) - float(target)
    dv = float(info["tip_deflection"]) - float(info["static_tip_deflection"])
    return -w_progress * abs(e) / 0.5 - w_calm * abs(dv) / 0.01


@pytest.mark.parametrize("gamma", [None, 0.99])  # None: the shipped config's own discount (1)
def test_the_shipped_shaping_sums_to_the_discounted_potential_difference(gamma):
    """Ng, Harada & Russell (1999): with F = γΦ(s') − Φ(s), Σ_k γ^k F_k = γ^K Φ(s_K) − Φ(s_0) for any policy.
    The weights are the shipped yml's (agents/hyperparams/ppo.yml: w_progress, w_calm); the actions random."""
    from agents import config as cfg

    shaping = dict(cfg.load_hyperparams()["reward_shaping"])
    assert shaping["w_progress"] > 0 and shaping["w_calm"] > 0  # the terms this test holds to a closed form
    if gamma is not None:
        shaping["gamma"] = gamma
    g = float(shaping["gamma"])
    env = PrecisionReward(gym.make("FlexLink-v0", episode_duration=0.3), **shaping)
    _, info = env.reset(seed=2, options={"theta0": 0.1, "target": 0.6})
    phi0 = _potential(info, 0.6, shaping["w_progress"], shaping["w_calm"])
    rng = np.random.default_rng(0)
    total, k, done = 0.0, 0, False
    while not done:
        _, reward, terminated, truncated, info = env.step(rng.uniform(-30, 30, size=1).astype(np.float32))
        total += g**k * (reward - info["env_reward"])
        k, done = k + 1, terminated or truncated
    assert k == 60
    phi_end = _potential(info, 0.6, shaping["w_progress"], shaping["w_calm"])
    expected = g**k * phi_end - phi0
    assert abs(g**k * phi_end) > 1.0  # the end state's potential matters
    assert total == pytest.approx(expected, abs=2e-3)


def test_the_vector_shaping_of_training_sums_to_the_potential_difference_per_row():
    """The vector form the harness trains with: per row, an episode's shaping sums to Φ(end) − Φ(start) (γ = 1)."""
    from agents import config as cfg

    shaping = dict(cfg.load_hyperparams()["reward_shaping"])
    assert shaping["gamma"] == 1.0
    venv = VectorPrecisionReward(gym.make_vec("FlexLink-v0", num_envs=3, vectorization_mode="vector_entry_point",
                                              autoreset_mode=AutoresetMode.SAME_STEP, episode_duration=0.2), **shaping)
    _, info = venv.reset(seed=4)
    rows = range(3)
    keys = ("state", "tip_deflection", "static_tip_deflection")
    targets = info["target"]
    start = [_potential({k: info[k][i] for k in keys}, targets[i], shaping["w_progress"], shaping["w_calm"]) for i in rows]
    rng = np.random.default_rng(1)
    total = np.zeros(3)
    for _ in range(40):  # 0.2 s: every row truncates on the 40th step
        _, reward, terminated, truncated, info = venv.step(rng.uniform(-20, 20, size=(3, 1)).astype(np.float32))
        total += reward - info["env_reward"]
    assert np.all(truncated | terminated)
    last = info["final_info"]
    end = [_potential({k: last[k][i] for k in keys}, targets[i], shaping["w_progress"], shaping["w_calm"]) for i in rows]
    np.testing.assert_allclose(total, np.subtract(end, start), atol=2e-3)


def test_torque_rate_action_changes_the_previous_torque_and_adds_no_feedforward():
    """τ_k = clip(τ_{k−1} + max_torque_rate·a_k, ±max_torque), τ_{−1} the holding torque at θ0 (the reset's τ_prev)."""
    env = TorqueRateAction(gym.make("FlexLink-v0", max_torque=20.0), max_torque_rate=4.0)
    obs, _ = env.reset(seed=0, options=PAPER)
    tau = FlexibleLink(LinkParams()).holding_torque(0.0)
    for a in (0.0, 1.0, 1.0, -0.5, 3.0, 1.0, 1.0, 1.0, 1.0):  # 3.0 is clipped to 1; the last steps hit the limit
        obs, _, _, _, info = env.step(np.array([a], np.float32))
        tau = min(max(tau + 4.0 * min(a, 1.0), -20.0), 20.0)
        assert info["torque"] == pytest.approx(tau, abs=1e-4)
    assert tau == 20.0
    venv = VectorTorqueRateAction(gym.make_vec("FlexLink-v0", num_envs=2, vectorization_mode="vector_entry_point"),
                                  max_torque_rate=4.0)
    obs, _ = venv.reset(seed=0)
    prev = obs[:, ObservationLayout(2).previous_torque][:, None]
    np.testing.assert_allclose(venv.torque_for(np.array([[0.5], [-1.0]], np.float32), obs),
                               prev + np.array([[2.0], [-4.0]]), atol=1e-5)
    for bad in (0.0, None, float("nan")):
        with pytest.raises(ValueError, match="max_torque_rate"):
            TorqueRateAction(gym.make("FlexLink-v0"), max_torque_rate=bad)
