"""FlexLink-v0 single env: API checks, reproducibility, bad input, failures, physics, rendering, pickling."""

from __future__ import annotations

import math
import pickle
import warnings

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest

import flexlink_gym  # noqa: F401  (registers FlexLink-v0)
from flexlink_gym import FlexibleLink, FlexLinkEnv, LinkParams
from flexlink_gym.manoeuvres import PAPER_MANOEUVRE
from flexlink_gym.task import ANGLE_LIMIT, FAILURES, OUT_TIP, REWARD_TERMS

N_MODES = 2
S = 2 + 2 * N_MODES  # state size; the target is obs[S], θ0 obs[S + 1], time obs[S + 2], τ_prev obs[S + 3]
OBS = S + 4  # observation size 2n+6

# the reward's defaults and scales (env docstring, Rewards): band_cost's closed form is checked against these
W_BAND, W_GUIDE, W_EFFORT, W_RATE, W_PEAK, W_PEAK4 = 1.0, 0.0125, 0.005, 5.0, 0.125, 1.0
EPS_ANGLE, EPS_MIN, EPS_VIB, GUIDE_SCALE, PEAK_SCALE, MAX_TORQUE = 0.01, 1e-3, 1e-3, 0.5, 0.1, 50.0


def closed_form_terms(e, dv, tau_rel, dtau, move):
    """The reward terms of the env docstring's cost (each −cost), written out from the formula."""
    eps = max(EPS_ANGLE * abs(move), EPS_MIN)
    return {
        "reward_band": -W_BAND * (1.0 - math.exp(-((e / eps) ** 2 + (dv / EPS_VIB) ** 2))),
        "reward_guide": -W_GUIDE * (e / GUIDE_SCALE) ** 2,
        "reward_effort": -W_EFFORT * (tau_rel / MAX_TORQUE) ** 2,
        "reward_torque_rate": -W_RATE * (dtau / MAX_TORQUE) ** 2,
        "reward_deflection": -W_PEAK * (dv / PEAK_SCALE) ** 2 - W_PEAK4 * (dv / PEAK_SCALE) ** 4,
    }


def rollout(env, actions, seed=None, options=None):
    obs, info = env.reset(seed=seed, options=options)
    rows = [(obs, 0.0, False, False)]
    for a in actions:
        obs, r, te, tr, info = env.step(a)
        rows.append((obs, r, te, tr))
        if te or tr:
            break
    return rows


def test_gymnasium_and_sb3_env_checkers_pass():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make("FlexLink-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the physical-unit (not [-1, 1]) action space is intended
        check_env(env.unwrapped, skip_render_check=True)
        sb3_check_env(FlexLinkEnv(), warn=True)


def test_registration_make_and_spec():
    env = gym.make("flexlink_gym:FlexLink-v0", max_torque=30.0, control_dt=0.004, sim_dt=0.001)
    assert env.spec.max_episode_steps == 200
    assert env.action_space.high[0] == pytest.approx(30.0)
    assert env.unwrapped.metadata["render_fps"] == 250
    assert env.unwrapped.task.substeps == 4
    assert env.observation_space.shape == (OBS,)
    # the previous-torque entry is bounded by the torque limit
    assert env.observation_space.low[S + 3] == np.float32(-30.0) and env.observation_space.high[S + 3] == np.float32(30.0)


def test_observation_layout_and_time_limit():
    env = gym.make("FlexLink-v0")
    obs, info = env.reset(seed=3, options={"theta0": 0.1, "target": 0.4})
    assert obs.dtype == np.float32 and obs.shape == (OBS,)
    np.testing.assert_array_equal(obs[:S], info["state"].astype(np.float32))  # the first 2+2n are the state
    assert obs[S] == np.float32(0.4) and obs[S + 1] == np.float32(0.1) and obs[S + 2] == 0.0
    assert info["theta0"] == 0.1 and info["target"] == 0.4
    link = FlexibleLink(LinkParams())
    hold = link.holding_torque(0.1)
    assert obs[S + 3] == np.float32(hold)  # τ_prev at reset: the holding torque at θ0
    for k in range(1, 201):
        tau = hold + (2.0 if k % 2 else -1.0)
        obs, r, te, tr, info = env.step(np.array([tau]))
        assert obs[S + 2] == np.float32(k * 0.005)
        assert obs[S + 3] == np.float32(tau) and info["torque"] == pytest.approx(tau)  # τ_prev: this step's torque
        assert info["time"] == pytest.approx(k * 0.005)
        assert not te
        assert tr == (k == 200)
        assert env.observation_space.contains(obs)
    assert obs[S + 1] == np.float32(0.1)


def test_same_seed_same_rollout_and_reset_reproducible():
    kw = dict(payload_mass_range=(0.0, 0.5), obs_noise_std=1e-3)
    actions = [np.array([a], np.float32) for a in np.random.default_rng(0).uniform(-50, 50, 120)]
    a = rollout(gym.make("FlexLink-v0", **kw), actions, seed=11)
    b = rollout(gym.make("FlexLink-v0", **kw), actions, seed=11)
    c = rollout(gym.make("FlexLink-v0", **kw), actions, seed=12)
    assert len(a) == len(b)
    for (o1, r1, te1, tr1), (o2, r2, te2, tr2) in zip(a, b):
        np.testing.assert_array_equal(o1, o2)
        assert (r1, te1, tr1) == (r2, te2, tr2)
    assert not np.array_equal(a[0][0], c[0][0])
    env = gym.make("FlexLink-v0", **kw)
    o1, i1 = env.reset(seed=5)
    env.step(np.array([10.0], np.float32))
    o2, i2 = env.reset(seed=5)
    np.testing.assert_array_equal(o1, o2)
    assert i1["payload_mass"] == i2["payload_mass"]
    env.reset(options={})  # an empty options dict works


def test_reset_defaults_draw_documented_distribution():
    env = FlexLinkEnv()
    env.reset(seed=0)
    th0, tgt = [], []
    for _ in range(300):
        _, info = env.reset()
        th0.append(info["theta0"])
        tgt.append(info["target"])
    th0, move = np.array(th0), np.array(tgt) - np.array(th0)
    assert th0.min() >= -0.5 and th0.max() <= 0.5 and th0.min() < -0.4 and th0.max() > 0.4
    assert move.min() >= -0.6 and move.max() <= 0.6 and move.min() < -0.5 and move.max() > 0.5


@pytest.mark.parametrize("action, match", [
    (np.array([np.nan], np.float32), "finite"),
    (np.array([np.inf]), "finite"),
    (np.array([1.0, 2.0]), "shape"),
    (np.array([[1.0]]), "shape"),
    (3.0, "shape"),
    ("torque", "action"),
])
def test_bad_action_raises(action, match):
    env = FlexLinkEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_out_of_range_torque_is_clipped():
    env = FlexLinkEnv(max_torque=20.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([1e3], np.float32))
    assert info["torque"] == 20.0
    _, _, _, _, info = env.step(np.array([-25.0]))
    assert info["torque"] == -20.0


@pytest.mark.parametrize("options, match", [
    ({"theta": 0.1}, "unknown"),
    ({"target": 2.0}, "target"),
    ({"target": -ANGLE_LIMIT - 1e-3}, "target"),
    ({"theta0": np.nan}, "theta0"),
    ({"theta0": "up"}, "theta0"),
])
def test_bad_reset_options_raise(options, match):
    env = FlexLinkEnv()
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options=options)


@pytest.mark.parametrize("kwargs, match", [
    (dict(control_dt=0.005, sim_dt=0.002), "sim_dt"),
    (dict(max_torque=-1.0), "max_torque"),
    (dict(max_torque=float("nan")), "max_torque"),
    (dict(max_torque=1e300), "max_torque"),
    (dict(payload_mass_range=(0.5, 0.1)), "payload_mass_range"),
    (dict(payload_mass_range=(-0.1, 0.5)), "payload_mass_range"),
    (dict(payload_mass_range=(0.0, 0.5), payload_low_fraction=1.5), "payload_low_fraction"),
    (dict(payload_low_fraction=0.2), "payload_low_fraction.*without payload_mass_range"),
    (dict(damping_ratio_range=(0.0, 1.5)), "damping_ratio_range"),
    (dict(hub_inertia_range=(0.0, 0.2)), "hub_inertia_range"),
    (dict(hub_inertia_range=0.1), "hub_inertia_range"),
    (dict(theta0_range=(-2.0, 0.0)), "theta0_range"),
    (dict(move_range=(-1.5, 1.5)), "move_range"),
    (dict(episode_duration=0.0123), "episode_duration"),
    (dict(obs_noise_std=-0.1), "obs_noise_std"),
    (dict(obs_noise_std=[1e-3] * (S - 1)), r"obs_noise_std=.*6 of them"),
    (dict(obs_noise_std=[1e-3] * (S - 1) + [-1e-3]), "obs_noise_std"),
    (dict(obs_noise_std=[1e-3] * (S - 1) + [float("nan")]), "obs_noise_std"),
    (dict(obs_noise_std="0.1"), "obs_noise_std"),
    (dict(w_band=-1.0), "w_band"),
    (dict(w_torque_rate=float("nan")), "w_torque_rate"),
    (dict(w_failure=-0.5), "w_failure"),
    (dict(params={"lenght": 1.0}), "lenght"),
    (dict(render_mode="human"), "render_mode"),
])
def test_bad_construction_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FlexLinkEnv(**kwargs)


def test_rk4_unstable_sim_dt_is_rejected_naming_sim_dt_and_modes():
    # n_modes=4: highest free-hub frequency ~973 rad/s, so sim_dt=0.0025 gives ω·h ≈ 2.4 > 2
    with pytest.raises(ValueError, match=r"sim_dt.*n_modes=4"):
        FlexLinkEnv(params={"n_modes": 4}, control_dt=0.005, sim_dt=0.0025)


def test_failure_deflection_limit_terminates_with_finite_in_bounds_observation():
    # a ±50 N·m square wave at the first free-hub frequency (period ≈ 0.119 s) resonates the link
    env = FlexLinkEnv()
    env.reset(seed=0, options={"theta0": 0.0, "target": 0.0})
    half = 12  # steps of 5 ms per half period
    for k in range(200):
        obs, r, te, tr, info = env.step(np.array([50.0 if (k // half) % 2 == 0 else -50.0], np.float32))
        assert np.all(np.isfinite(obs))
        if te:
            break
    assert te and k < 40
    assert info["failure"] == "deflection_limit"
    assert abs(info["tip_deflection"]) > 0.5 * LinkParams().length
    assert env.observation_space.contains(obs)
    # the failure costs the worst live step (objective.band_worst at the failure limits) for the failing
    # step and every step left: each term at its limit, |e| ≤ 2π + π, |δv| ≤ 0.5·L + |v_s|, |τ_rel|, |Δτ| ≤ 2·τ_max
    sag = abs(FlexibleLink(LinkParams()).static_tip_deflection(0.0))
    e_max, v_max = 2 * np.pi + np.pi, 0.5 * LinkParams().length + sag
    worst = (W_BAND + W_GUIDE * (e_max / GUIDE_SCALE) ** 2 + 4 * W_EFFORT + 4 * W_RATE
             + W_PEAK * (v_max / PEAK_SCALE) ** 2 + W_PEAK4 * (v_max / PEAK_SCALE) ** 4)
    assert env.task.worst_step_cost == pytest.approx(worst, rel=1e-12)
    assert 280 < worst < 290  # the env docstring's ≈ 283
    steps_left = 200 - (k + 1)
    assert info["reward_failure"] == pytest.approx(-worst * (1 + steps_left), rel=1e-12)
    assert r == pytest.approx(sum(info[t] for t in REWARD_TERMS), rel=1e-12)
    assert r < -worst * (1 + steps_left)  # the live terms are charged too
    # w_failure scales it
    half = FlexLinkEnv(w_failure=0.5)
    half.reset(seed=0, options={"theta0": 0.0, "target": 0.0})
    for j in range(k + 1):
        *_, info_half = half.step(np.array([50.0 if (j // 12) % 2 == 0 else -50.0], np.float32))
    assert info_half["reward_failure"] == pytest.approx(0.5 * info["reward_failure"], rel=1e-12)


def test_failure_non_finite_state_rolls_back_to_last_finite_state():
    env = FlexLinkEnv(max_torque=1e30)  # 1e30 N·m overflows the RK4 stages within one step
    obs0, info0 = env.reset(seed=0, options={"theta0": 0.2, "target": 0.2})
    obs, r, te, tr, info = env.step(np.array([1e30]))
    assert te and info["failure"] == "non_finite_state"
    assert np.all(np.isfinite(obs)) and math.isfinite(r)
    np.testing.assert_array_equal(info["state"], info0["state"])
    np.testing.assert_array_equal(obs[:S], obs0[:S])


@pytest.mark.parametrize("max_torque, failure", [(8.0, "spin_limit"), (20.0, "hub_rate_limit")])
def test_spinning_the_hub_ends_in_its_failure(max_torque, failure):
    """Horizontal plane, constant torque: 8 N·m passes 2π at θ̇ ≈ 17 rad/s; 20 N·m reaches 20 rad/s by 3.8 rad."""
    env = FlexLinkEnv(params={"gravity": 0.0}, max_torque=max_torque)
    env.reset(seed=0, options={"theta0": 0.0, "target": 0.0})
    for _ in range(200):
        obs, r, te, tr, info = env.step(np.array([max_torque]))
        if te:
            break
    assert te and info["failure"] == failure
    assert env.observation_space.contains(obs)


def _failure_state(task, name):
    """A state (2+2n,) that breaks exactly the rule `name` (failure limits of the env docstring)."""
    n, L = task.n, task.params.length
    tip = task.link.model.tip
    x = task.link.static_state(0.0)
    if name == "non_finite_state":
        x[1] = np.nan
    elif name == "deflection_limit":
        x[1:n + 1] = 0.0
        x[1] = 0.6 * L / tip[0]  # v_t = 0.6 L, |a_1| within its bound L/|ψ_1(L)|
    elif name == "spin_limit":
        x[0] = 2 * np.pi + 0.1
    elif name == "hub_rate_limit":
        x[n + 1] = 20.5
    elif name == "modal_limit":
        x[n + 2] = 1.01 * float(task.obs_high[n + 2])  # ȧ_1 beyond its bound; deflection, angle and rate fine
    return x


@pytest.mark.parametrize("name", [f for f in FAILURES if f is not None])
def test_every_failure_name_is_forced(name):
    task = FlexLinkEnv().task
    batch = task.episode(theta0=0.0, target=0.5)
    score = task.score(batch, _failure_state(task, name), 5.0)
    assert score.terminated and score.info["failure"] == name
    assert np.all(np.isfinite(score.observation)) and np.isfinite(score.reward)
    assert score.info["reward_failure"] < 0


def test_score_equals_the_env_step():
    env = FlexLinkEnv()
    env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    task = env.task
    batch = task.episode(0.0, 0.5)
    for k in range(30):
        obs, r, te, tr, info = env.step(np.array([30.0 if k < 10 else -10.0], np.float32))
        score = task.score(batch, info["state"], info["torque"])
        np.testing.assert_array_equal(score.observation, obs)
        assert score.reward == r and score.terminated == te and score.truncated == tr
        assert score.info.keys() == info.keys()
        for key in info:
            np.testing.assert_array_equal(score.info[key], info[key])


@pytest.mark.parametrize("theta0", [-0.5, 0.0, 0.3, PAPER_MANOEUVRE.target])
def test_holding_torque_keeps_link_at_rest(theta0):
    link = FlexibleLink(LinkParams())
    env = FlexLinkEnv()
    obs0, info0 = env.reset(seed=0, options={"theta0": theta0, "target": theta0})
    np.testing.assert_allclose(info0["state"], link.static_state(theta0), rtol=0, atol=1e-15)
    hold = np.array([link.holding_torque(theta0)])
    for _ in range(200):
        obs, r, te, tr, info = env.step(hold)
    assert not te
    assert np.max(np.abs(info["state"] - info0["state"])) < 1e-9
    assert np.max(np.abs(obs[:S] - obs0[:S])) < 1e-9
    # at rest at the target with the holding torque every reward term is 0 (band: exp(0) = 1)
    assert abs(r) < 1e-12
    for term in REWARD_TERMS:
        assert abs(info[term]) < 1e-12, term
    assert info["tip_deflection"] == pytest.approx(info["static_tip_deflection"], abs=1e-12)


def test_domain_randomisation_draws_payloads_and_changes_the_physics():
    env = FlexLinkEnv(payload_mass_range=(0.0, 1.0), damping_ratio_range=(0.0, 0.05))
    env.reset(seed=7)
    torques = np.linspace(0.0, 20.0, 40)
    drawn, tips = [], []
    for _ in range(3):
        _, info = env.reset(options={"theta0": 0.0, "target": 0.5})
        drawn.append((info["payload_mass"], info["damping_ratio"]))
        assert 0.0 <= info["payload_mass"] <= 1.0 and 0.0 <= info["damping_ratio"] <= 0.05
        # the episode's physics is FlexibleLink with the drawn payload and damping
        p = LinkParams(payload_mass=info["payload_mass"], damping_ratio=info["damping_ratio"])
        ref = FlexibleLink(p).simulate(torques, t_final=0.2, dt=0.005, theta0=0.0, substeps=5)
        np.testing.assert_allclose(info["state"], ref.x[0], rtol=0, atol=1e-12)
        for k, tau in enumerate(torques):
            _, _, _, _, step_info = env.step(np.array([tau]))
        np.testing.assert_allclose(step_info["state"], ref.x[-1], rtol=1e-9, atol=1e-12)
        assert step_info["tip_deflection"] == pytest.approx(ref.tip_deflection[-1], rel=1e-9, abs=1e-12)
        tips.append(step_info["tip_deflection"])
    assert len({d[0] for d in drawn}) == 3
    assert len(set(np.round(tips, 9))) == 3  # different payloads bend the link differently


def test_payload_low_fraction_puts_that_share_of_episodes_at_the_range_low_end():
    """Bernoulli(f) draws: the share at the low end is f within 4 binomial standard errors, the
    rest are U(low, high) (mean (low + high)/2 within 4 standard errors), and f = 0 keeps the
    stream of the env without the option bit for bit."""
    from flexlink_gym.vector_env import FlexLinkVectorEnv
    n, f, lo, hi = 4000, 0.25, 0.1, 0.7
    venv = FlexLinkVectorEnv(n, payload_mass_range=(lo, hi), payload_low_fraction=f, damping_ratio_range=(0.0, 0.03))
    _, info = venv.reset(seed=3)
    m = np.asarray(info["payload_mass"])
    at_low = m == lo
    assert abs(at_low.mean() - f) < 4 * np.sqrt(f * (1 - f) / n)
    rest = m[~at_low]
    assert rest.min() > lo and rest.max() <= hi
    assert abs(rest.mean() - (lo + hi) / 2) < 4 * (hi - lo) / np.sqrt(12 * rest.size)
    plain = [FlexLinkVectorEnv(8, payload_mass_range=(lo, hi), damping_ratio_range=(0.0, 0.03), **extra)
             for extra in ({}, {"payload_low_fraction": 0.0})]
    (o0, i0), (o1, i1) = (e.reset(seed=5) for e in plain)
    np.testing.assert_array_equal(o0, o1)
    np.testing.assert_array_equal(i0["payload_mass"], i1["payload_mass"])
    np.testing.assert_array_equal(i0["damping_ratio"], i1["damping_ratio"])


def test_randomised_holding_torque_and_hub_inertia():
    env = FlexLinkEnv(payload_mass_range=(0.2, 0.8), hub_inertia_range=(0.05, 0.2))
    _, info = env.reset(seed=1, options={"theta0": 0.3, "target": 0.3})
    assert 0.05 <= info["hub_inertia"] <= 0.2
    link = FlexibleLink(LinkParams(payload_mass=info["payload_mass"], hub_inertia=info["hub_inertia"]))
    hold = np.array([link.holding_torque(0.3)])
    for _ in range(50):
        _, r, _, _, step_info = env.step(hold)
    assert np.max(np.abs(step_info["state"] - info["state"])) < 1e-9
    # τ_hold at the target is the drawn link's, and so is τ_prev at reset (the holding torque at θ0 = target)
    assert abs(step_info["reward_effort"]) < 1e-12
    assert abs(step_info["reward_torque_rate"]) < 1e-12


def test_observation_noise_on_state_only_info_keeps_truth():
    env = FlexLinkEnv(obs_noise_std=0.01)
    obs, info = env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    obs, _, _, _, info = env.step(np.array([5.0]))
    noise = obs[:S] - info["state"]
    assert 0.001 < np.std(noise) < 0.05
    assert obs[S] == np.float32(0.5) and obs[S + 1] == 0.0 and obs[S + 2] == np.float32(0.005)


def test_per_component_observation_noise_has_each_components_std():
    """obs_noise_std with one std per state component [θ, a_1, a_2, θ̇, ȧ_1, ȧ_2]: over 1000 steps at rest the
    sample std of each component's noise (obs − info["state"]) is within 10 % of its own std (4.5 standard
    errors of a 1000-draw std), its mean within 4 standard errors of 0, and a zero std leaves θ exact."""
    sigma = np.array([0.0, 2e-5, 5e-6, 4e-3, 2e-3, 1e-3])
    env = FlexLinkEnv(obs_noise_std=sigma)
    hold = np.array([FlexibleLink(LinkParams()).holding_torque(0.3)])
    noise = []
    for episode in range(5):
        env.reset(seed=episode, options={"theta0": 0.3, "target": 0.3})
        for _ in range(200):
            obs, _, _, _, info = env.step(hold)
            noise.append(obs[:S].astype(np.float64) - info["state"])
            assert obs[0] == np.float32(info["state"][0])
    noise = np.array(noise)
    assert noise.shape == (1000, S)
    np.testing.assert_allclose(noise[:, 1:].std(axis=0), sigma[1:], rtol=0.10)
    assert np.all(np.abs(noise[:, 1:].mean(axis=0)) < 4 * sigma[1:] / np.sqrt(len(noise)))


def test_one_std_repeated_per_component_equals_the_scalar_form():
    scalar, per_component = FlexLinkEnv(obs_noise_std=1e-3), FlexLinkEnv(obs_noise_std=[1e-3] * S)
    o1, _ = scalar.reset(seed=3)
    o2, _ = per_component.reset(seed=3)
    np.testing.assert_array_equal(o1, o2)
    for tau in np.random.default_rng(0).uniform(-30, 30, 50):
        np.testing.assert_array_equal(scalar.step(np.array([tau]))[0], per_component.step(np.array([tau]))[0])
    assert FlexLinkEnv(obs_noise_std=[0.0] * S).task.obs_noise_std == 0.0  # all zero: no noise drawn


def test_reward_terms_are_the_closed_form_after_env_steps():
    """Two steps of the env against the docstring's cost, from the step's own state."""
    env = FlexLinkEnv()
    link = FlexibleLink(LinkParams())
    env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    hold0, hold_target = link.holding_torque(0.0), link.holding_torque(0.5)
    prev = hold0  # τ_prev of the first step: the holding torque at θ0
    for tau in (0.0, 30.0):
        obs, r, _, _, info = env.step(np.array([tau]))
        assert set(REWARD_TERMS) <= set(info)
        e = info["state"][0] - 0.5
        dv = info["tip_deflection"] - info["static_tip_deflection"]
        expected = closed_form_terms(e, dv, tau - hold_target, tau - prev, 0.5)
        for term, value in expected.items():
            assert info[term] == pytest.approx(value, rel=1e-9, abs=1e-15), term
        assert info["reward_failure"] == 0.0
        assert r == pytest.approx(sum(info[t] for t in REWARD_TERMS), rel=1e-12)
        prev = tau
    # step 1 (τ = 0 from rest at θ0 = 0): the torque-rate term is w_r·(τ_hold(0)/τ_max)² with
    # τ_hold(0) ≈ 5.40 N·m; the band term is ~1 (far outside the 5 mrad band)
    env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    _, r, _, _, info = env.step(np.array([0.0]))
    assert info["reward_torque_rate"] == pytest.approx(-5.0 * (hold0 / 50.0) ** 2, rel=1e-12)
    assert info["reward_torque_rate"] == pytest.approx(-0.0583, abs=1e-4)
    assert info["reward_band"] == pytest.approx(-1.0, abs=1e-12)
    assert info["reward_guide"] == pytest.approx(-0.0125, rel=5e-3)  # e ≈ −0.5 rad (the link barely moved in 5 ms)


def test_reward_terms_are_the_closed_form_in_a_known_state():
    """task.score in a state chosen inside the settling band: every term of the cost is non-trivial."""
    env = FlexLinkEnv()
    task, link = env.task, FlexibleLink(LinkParams())
    n = task.n
    e, dv = 0.003, 5e-4  # 3 mrad (band 5 mrad: 1 % of the 0.5 rad move), 0.5 mm (band 1 mm)
    x = link.static_state(0.5 + e)
    x[1] += dv / float(link.model.tip[0])  # the tip vibrates dv about its static sag
    batch = task.episode(theta0=0.0, target=0.5)
    tau = link.holding_torque(0.5) + 5.0
    score = task.score(batch, x, tau)
    assert not score.terminated
    got_dv = score.info["tip_deflection"] - score.info["static_tip_deflection"]
    assert got_dv == pytest.approx(dv, rel=1e-9)
    expected = closed_form_terms(e, dv, 5.0, tau - link.holding_torque(0.0), 0.5)
    # band: 1 − exp(−(0.6² + 0.5²)) = 1 − exp(−0.61) ≈ 0.4567
    assert expected["reward_band"] == pytest.approx(-(1 - math.exp(-0.61)), rel=1e-12)
    assert score.info["reward_band"] == pytest.approx(-0.45665, abs=1e-5)
    for term, value in expected.items():
        assert score.info[term] == pytest.approx(value, rel=1e-9), term
    assert score.reward == pytest.approx(sum(expected.values()), rel=1e-9)
    # the next step's torque rate is against this step's torque
    x2 = x.copy()
    x2[n + 1] = 0.0
    score2 = task.score(batch, x2, tau - 2.5)
    assert score2.info["reward_torque_rate"] == pytest.approx(-5.0 * (2.5 / 50.0) ** 2, rel=1e-9)
    assert score2.observation[S + 3] == np.float32(tau - 2.5)
    # a zero move uses the 1 mrad band
    still = task.episode(theta0=0.5, target=0.5)
    score3 = task.score(still, link.static_state(0.5 + 5e-4), link.holding_torque(0.5))
    assert score3.info["reward_band"] == pytest.approx(-(1 - math.exp(-0.25)), rel=1e-6)


def test_reward_weights_scale_their_terms():
    kw = dict(w_band=2.0, w_guide=0.1, w_effort=0.5, w_torque_rate=1.0, w_peak=3.0, w_peak4=0.0)
    envs = (FlexLinkEnv(), FlexLinkEnv(**kw))
    infos = []
    for env in envs:
        env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
        for tau in (20.0, 40.0, -10.0):
            *_, info = env.step(np.array([tau]))
        infos.append(info)
    base, scaled = infos
    np.testing.assert_array_equal(base["state"], scaled["state"])  # the weights do not change the physics
    ratio = {"reward_band": 2.0, "reward_guide": 0.1 / 0.0125, "reward_effort": 0.5 / 0.005, "reward_torque_rate": 0.2}
    for term, k in ratio.items():
        assert scaled[term] == pytest.approx(k * base[term], rel=1e-9), term
    dv = base["tip_deflection"] - base["static_tip_deflection"]
    assert scaled["reward_deflection"] == pytest.approx(-3.0 * (dv / 0.1) ** 2, rel=1e-9)


def test_more_modes_change_the_observation_size():
    env = FlexLinkEnv(params={"n_modes": 3})
    obs, _ = env.reset(seed=0)
    assert obs.shape == (12,) and env.observation_space.shape == (12,)  # 2·3 + 6
    obs, *_ = env.step(np.array([5.0], np.float32))
    assert env.observation_space.contains(obs)


def test_rgb_array_frame_changes_when_the_link_bends():
    env = gym.make("FlexLink-v0", render_mode="rgb_array")
    env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    f0 = env.render()
    assert f0.shape == (500, 500, 3) and f0.dtype == np.uint8
    env.unwrapped._renderer.exaggeration = 1.0
    straight = env.render()
    for _ in range(20):
        env.step(np.array([45.0], np.float32))
    bent = env.render()
    assert np.count_nonzero(np.any(bent != straight, axis=-1)) > 500
    # the same rigid angle with the elastic coordinates zeroed draws a different link
    b = env.unwrapped._batch
    x = b.x[0].copy()
    b.x[0, 1:S // 2] = 0.0
    rigid = env.render()
    b.x[0] = x
    assert np.count_nonzero(np.any(bent != rigid, axis=-1)) > 100
    env.close()


def _link_pixels(env, frame):
    """Fraction of the points along the drawn (deflected, exaggerated) link that have the link's colour,
    and of the mirror points (θ → −θ, away from the link) that do."""
    r = env.unwrapped._renderer
    task, x = env.unwrapped.task, env.unwrapped._batch.x[0]
    n, L = task.n, task.params.length
    xs = np.linspace(0.1 * L, 0.85 * L, 30)  # clear of the hub disc and the tip marker
    w = r.exaggeration * task.link.deflection(xs, x[1:n + 1])
    hits, mirror = 0, 0
    for th in (x[0], -x[0] - 1.0):
        px = r.width / 2 + r.scale * (xs * np.cos(th) - w * np.sin(th))
        py = r.height / 2 - r.scale * (xs * np.sin(th) + w * np.cos(th))
        on = np.all(frame[np.round(py).astype(int), np.round(px).astype(int)] == r.link_colour, axis=-1)
        if th == x[0]:
            hits = on.mean()
        else:
            mirror = on.mean()
    return hits, mirror


def test_rgb_array_frame_draws_the_link_where_it_is():
    env = gym.make("FlexLink-v0", render_mode="rgb_array")
    env.reset(seed=0, options={"theta0": 0.3, "target": -0.4})
    frame = env.render()
    assert _link_pixels(env, frame) == (1.0, 0.0)  # at rest: along θ0 = 0.3 rad, nowhere else
    for _ in range(12):
        env.step(np.array([45.0], np.float32))
    bent = env.render()
    tip = env.unwrapped._batch.out[0, OUT_TIP]
    assert abs(tip) > 0.05  # a visibly bent link (5 cm, ×3 on screen) ...
    assert _link_pixels(env, bent) == (1.0, 0.0)  # ... drawn along its deflected shape
    r = env.unwrapped._renderer
    assert np.any(np.all(bent == r.rigid_colour, axis=-1))  # and the undeformed link beside it
    env.close()


def test_env_pickles_and_continues_identically():
    env = FlexLinkEnv(payload_mass_range=(0.0, 0.5), render_mode="rgb_array")
    env.reset(seed=4)
    env.step(np.array([7.0], np.float32))
    env.render()  # a live pygame surface must not stop pickling
    for dumps, loads in ((pickle.dumps, pickle.loads), (cloudpickle.dumps, cloudpickle.loads)):
        clone = loads(dumps(env))
        a = env.step(np.array([3.0], np.float32))
        b = clone.step(np.array([3.0], np.float32))
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1] == b[1] and a[4]["time"] == b[4]["time"]
        assert clone.render().shape == (500, 500, 3)


def test_sb3_subproc_vec_env_with_two_workers():
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    # workers start fresh (forkserver): the module prefix imports flexlink_gym there
    venv = make_vec_env("flexlink_gym:FlexLink-v0", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    try:
        obs = venv.reset()
        assert obs.shape == (2, OBS)
        for _ in range(5):
            obs, rewards, dones, infos = venv.step(np.full((2, 1), 5.0, np.float32))
        assert rewards.shape == (2,) and np.all(np.isfinite(obs))
        assert infos[0]["time"] == pytest.approx(0.025)
    finally:
        venv.close()
