"""Baseline policies: SB3's predict() contract on FlexLink-v0 observations, and closed-loop runs.

The link is stepped by the physics package's one loop, `LinkSimulator.rollout` (control_dt = 5 ms,
RK4 at 1 ms), with the observation built as FlexLink-v0 lays it out: [θ, a_1..a_n, θ̇, ȧ_1..ȧ_n, target, theta0, time,
previous_torque] (τ_prev: the torque of the last step, the holding torque at θ0 before the first).
References: the profile's own step average (open loop); the LQR's closed form u = τ_eq − K(x − x_eq).
"""

import numpy as np
import pytest

from agents.baselines import BASELINE_NAMES, MEMORY_NAMES, SENSOR_BASELINES, LQRPolicy, OpenLoopPolicy, make_baselines
from flexlink_gym import FlexibleLink, LinkParams
from flexlink_gym.metrics import episode_metrics
from flexlink_gym.lqr import LQRController
from flexlink_gym.profiles import make_profile

CONTROL_DT, SIM_DT = 0.005, 0.001


def observation(x, target, theta0, t, tau_prev=0.0):
    return np.concatenate([x, [target, theta0, t, tau_prev]]).astype(np.float32)


def rollout(policy, params, theta0=0.0, target=0.5, horizon=1.0):
    """The policy in closed loop with the link (`LinkSimulator.rollout`); returns metrics and the actions."""
    link = FlexibleLink(params)
    last = [float(link.holding_torque(theta0))]

    def controller(k, x):
        action, _ = policy.predict(observation(x, target, theta0, k * CONTROL_DT, last[0]), deterministic=True)
        assert action.shape == (1,) and action.dtype == np.float32
        last[0] = float(action[0])
        return float(action[0])

    sub = link.substeps_for(SIM_DT) * int(round(CONTROL_DT / SIM_DT))
    tr = link.rollout(controller, horizon, CONTROL_DT, theta0=theta0, substeps=sub)
    m = episode_metrics(tr.t, tr.theta, tr.tip_deflection, tr.static_tip_deflection, tr.torque, target, theta0)
    return m, tr.torque


@pytest.fixture(scope="module")
def baselines():
    return make_baselines(LinkParams())


def test_make_baselines_builds_every_named_controller_with_predict(baselines):
    """Every name maps to a controller that takes a FlexLink-v0 observation and returns a torque within ±max_torque
    (the sensor baselines, on the sensor observation, in tests/test_lqg.py); the memory policies return a state."""
    assert tuple(baselines) == BASELINE_NAMES and len(set(BASELINE_NAMES)) == len(BASELINE_NAMES)
    x = FlexibleLink(LinkParams()).static_state(0.0)
    obs = observation(x, 0.5, 0.0, 0.0)
    hold = FlexibleLink(LinkParams()).holding_torque(0.0)
    for name, policy in baselines.items():
        if name in SENSOR_BASELINES:
            continue
        torque, state = policy.predict(obs)
        assert torque.shape == (1,) and torque.dtype == np.float32, name
        assert (state is not None) == (name in MEMORY_NAMES), name
        assert abs(float(torque[0])) <= 50.0, name
        assert abs(float(torque[0]) - hold) > 1.0, name  # at rest 0.5 rad short of the target, every controller pushes


@pytest.mark.parametrize("name", ["bang_bang", "triangular", "trapezoidal", "zv", "zvd"])
def test_open_loop_outputs_the_step_average(baselines, name):
    p = LinkParams()
    profile = make_profile(name, 0.0, 0.5, 0.2, p)
    x = FlexibleLink(p).static_state(0.0)
    ks = np.array([0, 1, 19, 20, 39, 40, 51, 60, 150, 199])
    obs = np.stack([observation(x, 0.5, 0.0, k * CONTROL_DT) for k in ks])
    actions, state = baselines[name].predict(obs)
    assert actions.shape == (len(ks), 1) and actions.dtype == np.float32 and state is None
    expected = profile.average(ks * CONTROL_DT, (ks + 1) * CONTROL_DT)
    np.testing.assert_allclose(actions[:, 0], expected, rtol=1e-6)


def test_batched_rows_with_different_manoeuvres_match_single_calls(baselines):
    p = LinkParams()
    x0, x1 = FlexibleLink(p).static_state(0.0), FlexibleLink(p).static_state(0.5)
    obs = np.stack([observation(x0, 0.5, 0.0, 0.05), observation(x1, 0.0, 0.5, 0.05),
                    observation(x0, -0.25, 0.0, 0.1), observation(x1, 0.0, 0.5, 0.12)])
    for name in ("zv", "lqr"):
        batch, _ = baselines[name].predict(obs)
        single = np.array([baselines[name].predict(o)[0][0] for o in obs])
        np.testing.assert_allclose(batch[:, 0], single, rtol=1e-6)
        if name == "zv":
            assert len(set(np.round(batch[:, 0], 3))) == 4  # each row its own manoeuvre


def test_lqr_policy_is_the_closed_form_and_clips():
    p = LinkParams()
    policy = LQRPolicy(p)
    ctrl = LQRController(p, 0.5)
    x = ctrl.x_eq + np.array([-0.01, 0.002, -1e-4, 0.3, 0.01, 0.0])
    action, _ = policy.predict(observation(x, 0.5, 0.0, 0.3))
    expected = ctrl.torque_eq - ctrl.K[0] @ (x.astype(np.float32).astype(float) - ctrl.x_eq)
    assert action[0] == pytest.approx(expected, rel=1e-5)
    big, _ = policy.predict(observation(ctrl.x_eq + np.array([-2.0, 0, 0, 0, 0, 0]), 0.5, 0.0, 0.0))
    assert big[0] == 50.0


def test_closed_loop_runs(baselines):
    p = LinkParams()
    res = {name: rollout(baselines[name], p) for name in ("bang_bang", "zv", "lqr")}
    for name, (m, us) in res.items():
        print(name, {k: v for k, v in m.items() if v is not None})
        assert np.max(np.abs(us)) <= 50.0
    # the LQR holds the target (open-loop profiles under gravity drift off it)
    assert res["lqr"][0]["final_angle_error"] < 1e-3
    assert res["lqr"][0]["residual_tip_amplitude"] < 1e-3
    # ZV, applied at the 5 ms control rate, still removes most of bang-bang's residual vibration
    assert res["zv"][0]["residual_tip_amplitude"] < 0.1 * res["bang_bang"][0]["residual_tip_amplitude"]
    # bang-bang's peak is its analytic J0·4D/T² + G (at t = 0, θ = 0), averaged over the first 5 ms
    assert res["bang_bang"][1][0] == pytest.approx(make_profile("bang_bang", 0, 0.5, 0.2).average(0, CONTROL_DT),
                                                   rel=1e-6)


def test_bad_observations_and_impossible_manoeuvres_raise(baselines):
    with pytest.raises(ValueError, match="obs has 9 entries"):  # the old 2-mode size: no 2+2n+4
        baselines["bang_bang"].predict(np.zeros((2, 9)))
    with pytest.raises(ValueError, match="obs has 8 entries"):  # a 1-mode observation for the 2-mode baselines
        baselines["bang_bang"].predict(np.zeros((2, 8)))
    bad = np.zeros(10)
    bad[0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        baselines["lqr"].predict(bad)
    with pytest.raises(ValueError, match="obs has shape"):
        baselines["lqr"].predict(np.zeros((2, 3, 10)))
    short = make_baselines(LinkParams(), duration=0.05)
    with pytest.raises(ValueError, match=r"duration=0\.05.*max_torque=50"):
        short["bang_bang"].predict(np.zeros(10, dtype=np.float32) + np.r_[np.zeros(6), 0.5, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="duration=-1"):
        make_baselines(LinkParams(), duration=-1)
    with pytest.raises(ValueError, match="control_dt=0"):
        OpenLoopPolicy(lambda a, b: None, control_dt=0)


def test_through_the_gym_env_matches_the_direct_physics(baselines):
    """FlexLink-v0 gives the same run as the rollout above."""
    import gymnasium as gym

    import flexlink_gym  # noqa: F401  (registers FlexLink-v0)

    env = gym.make("FlexLink-v0")
    for name in ("bang_bang", "lqr"):
        obs, _ = env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
        done = False
        while not done:
            action, _ = baselines[name].predict(obs)
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        expected, _ = rollout(baselines[name], LinkParams())
        assert not terminated
        assert abs(float(obs[0]) - 0.5) == pytest.approx(expected["final_angle_error"], abs=1e-4)
