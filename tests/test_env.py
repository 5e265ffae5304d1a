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
S = 2 + 2 * N_MODES  # state size; the target is obs[S], θ0 obs[S + 1], time obs[S + 2]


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
    assert env.observation_space.shape == (S + 3,)


def test_observation_layout_and_time_limit():
    env = gym.make("FlexLink-v0")
    obs, info = env.reset(seed=3, options={"theta0": 0.1, "target": 0.4})
    assert obs.dtype == np.float32
    assert obs[S] == np.float32(0.4) and obs[S + 1] == np.float32(0.1) and obs[S + 2] == 0.0
    assert info["theta0"] == 0.1 and info["target"] == 0.4
    hold = FlexibleLink(LinkParams()).holding_torque(0.1)
    for k in range(1, 201):
        obs, r, te, tr, info = env.step(np.array([hold]))
        assert obs[S + 2] == np.float32(k * 0.005)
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
    (dict(damping_ratio_range=(0.0, 1.5)), "damping_ratio_range"),
    (dict(hub_inertia_range=(0.0, 0.2)), "hub_inertia_range"),
    (dict(hub_inertia_range=0.1), "hub_inertia_range"),
    (dict(theta0_range=(-2.0, 0.0)), "theta0_range"),
    (dict(move_range=(-1.5, 1.5)), "move_range"),
    (dict(episode_duration=0.0123), "episode_duration"),
    (dict(obs_noise_std=-0.1), "obs_noise_std"),
    (dict(w_vib=-1.0), "w_vib"),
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
    # the failure costs the worst case of every remaining step: 4·Σw per step
    worst = 4.0 * (1.0 + 0.5 + 0.05 + 0.01)
    assert info["reward_failure"] == pytest.approx(-worst * (200 - (k + 1)))
    assert r == pytest.approx(sum(info[t] for t in REWARD_TERMS))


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
    # at rest at the target with the holding torque the reward is ~0
    assert abs(r) < 1e-12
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


def test_randomised_holding_torque_and_hub_inertia():
    env = FlexLinkEnv(payload_mass_range=(0.2, 0.8), hub_inertia_range=(0.05, 0.2))
    _, info = env.reset(seed=1, options={"theta0": 0.3, "target": 0.3})
    assert 0.05 <= info["hub_inertia"] <= 0.2
    link = FlexibleLink(LinkParams(payload_mass=info["payload_mass"], hub_inertia=info["hub_inertia"]))
    hold = np.array([link.holding_torque(0.3)])
    for _ in range(50):
        _, r, _, _, step_info = env.step(hold)
    assert np.max(np.abs(step_info["state"] - info["state"])) < 1e-9
    assert abs(step_info["reward_torque"]) < 1e-12  # τ_hold at the target is the drawn link's


def test_observation_noise_on_state_only_info_keeps_truth():
    env = FlexLinkEnv(obs_noise_std=0.01)
    obs, info = env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    obs, _, _, _, info = env.step(np.array([5.0]))
    noise = obs[:S] - info["state"]
    assert 0.001 < np.std(noise) < 0.05
    assert obs[S] == np.float32(0.5) and obs[S + 1] == 0.0 and obs[S + 2] == np.float32(0.005)


def test_reward_terms_and_scale():
    env = FlexLinkEnv()
    env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    _, r, _, _, info = env.step(np.array([0.0]))
    # angle error ≈ −0.5 rad: u = −1 → ρ(u) = 1/(1 + 1/4) = 0.8, weight 1
    assert info["reward_angle"] == pytest.approx(-0.8, abs=2e-3)
    hold_target = FlexibleLink(LinkParams()).holding_torque(0.5)
    u = hold_target / 50.0
    assert info["reward_torque"] == pytest.approx(-0.01 * u * u / (1 + u * u / 4), rel=1e-9)
    assert r == pytest.approx(sum(info[t] for t in REWARD_TERMS))
    assert -4.0 * 1.56 <= r <= 0.0


def test_more_modes_change_the_observation_size():
    env = FlexLinkEnv(params={"n_modes": 3})
    obs, _ = env.reset(seed=0)
    assert obs.shape == (11,) and env.observation_space.shape == (11,)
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
        assert obs.shape == (2, S + 3)
        for _ in range(5):
            obs, rewards, dones, infos = venv.step(np.full((2, 1), 5.0, np.float32))
        assert rewards.shape == (2,) and np.all(np.isfinite(obs))
        assert infos[0]["time"] == pytest.approx(0.025)
    finally:
        venv.close()
