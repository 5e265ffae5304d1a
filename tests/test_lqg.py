"""The `lqg` baseline: the Kalman filter on the sensor observation and the LQR on its estimate."""

import gymnasium as gym
import numpy as np
import pytest

import flexlink_gym  # noqa: F401
from agents.baselines import LQGPolicy, LQRPolicy
from flexlink_gym.estimation import KalmanNoise, SensorKalmanFilter
from flexlink_gym.metrics import episode_metrics

# a noiseless rig with fine quantisation (the filter's R stays positive): the estimation error is the filter's own
NOISELESS = {"encoder_counts": 2**20, "adc_bits": 24, "strain_noise_std": 0.0, "accelerometer": True,
             "accelerometer_noise_density": 0.0, "accelerometer_resolution": 1e-4}


def _run(policy, kwargs, theta0=0.0, target=0.5):
    """One episode; returns (metrics, estimation errors (K, S) of x̂ − x after each observation)."""
    env = gym.make("FlexLink-v0", **kwargs)
    obs, info = env.reset(seed=0, options={"theta0": theta0, "target": target})
    link = env.unwrapped.task.link
    t, th, vt, vs, tau, rew, err = [0.0], [theta0], [info["tip_deflection"]], [info["static_tip_deflection"]], [], [], []
    state, start, done = None, True, False
    while not done:
        a, state = policy.predict(obs, state=state, episode_start=np.array([start]))
        if isinstance(policy, LQGPolicy):
            err.append(policy.kalman_filter(target).estimate(state)[0] - info["state"])
        start = False
        obs, r, te, tr, info = env.step(np.asarray(a, np.float32).reshape(1))
        t.append(info["time"]), th.append(info["state"][0]), vt.append(info["tip_deflection"])
        vs.append(info["static_tip_deflection"]), tau.append(info["torque"]), rew.append(r)
        done = te or tr
    m = episode_metrics(t, th, vt, vs, tau, target, theta0, rew, initial_torque=link.holding_torque(theta0))
    return m, np.array(err)


def test_steady_state_filter_is_stable():
    """The error dynamics of the fixed gain, e⁺ = (I − KC)A_d e, contract at the target (and at the
    start of the paper move, 0.5 rad away, where the gain is applied too)."""
    kf = SensorKalmanFilter(None, 0.5)
    rho = np.max(np.abs(np.linalg.eigvals((np.eye(kf.state_size) - kf.K @ kf.C) @ kf.Ad)))
    assert rho < 0.995
    other = SensorKalmanFilter(None, 0.0)
    rho0 = np.max(np.abs(np.linalg.eigvals((np.eye(kf.state_size) - kf.K @ other.C) @ other.Ad)))
    assert rho0 < 0.995


@pytest.mark.parametrize("delay", [0, 2])
def test_estimate_converges_on_a_noiseless_run(delay):
    """Started wrong (10 mrad, 2 mm of mode 1, 0.1 rad/s), the estimate of a noiseless run under the
    LQG's own torques converges: over the last 0.2 s of the 1 s episode θ is within 1e-4 rad (100x
    below its start), the tip deflection within 0.1 mm (40x) and θ̇ within 5e-3 rad/s (20x: the
    rigid-body rate is the slowest direction of the fixed gain, spectral radius 0.99 per step)."""
    settings = {**NOISELESS, "delay_steps": delay}
    policy = LQGPolicy(sensors=settings)
    corrupt = np.array([0.01, 0.002, 0.0, 0.1])
    env = gym.make("FlexLink-v0", observation="sensors", sensors=settings)
    obs, info = env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    a, state = policy.predict(obs, episode_start=np.array([True]))
    state[0, :4] += corrupt
    kf = policy.kalman_filter(0.5)
    errors = [np.abs(kf.estimate(state)[0] - info["state"])]
    for _ in range(199):
        obs, _, te, tr, info = env.step(np.asarray(a, np.float32).reshape(1))
        a, state = policy.predict(obs, state=state, episode_start=np.array([False]))
        errors.append(np.abs(kf.estimate(state)[0] - info["state"]))
    errors = np.array(errors)
    assert errors[0, 0] > 0.009  # the corruption, predicted through the delay
    assert np.max(errors[-40:, 0]) < 1e-4 and np.max(errors[-40:, 3]) < 5e-3  # θ [rad], θ̇ [rad/s]
    tip = env.unwrapped.task.link.model.tip
    assert np.max(errors[-40:, 1:3] @ np.abs(tip)) < 1e-4  # tip deflection [m]
    assert np.all(np.isfinite(errors))


def test_lqg_on_the_paper_manoeuvre_matches_the_full_state_lqr():
    """With the default sensors (8192 counts, 1 µε) the LQG settles when the LQR does (0.455 s on
    the paper move), with sub-millimetre residual and sub-milliradian final error; the estimate of
    θ stays within 1 mrad and of the tip deflection within 0.5 mm over the whole move."""
    lqr, _ = _run(LQRPolicy(), {})
    lqg, err = _run(LQGPolicy(), {"observation": "sensors"})
    assert lqr["settling_time"] == pytest.approx(0.455)
    assert lqg["settling_time"] <= 1.05 * lqr["settling_time"]
    assert lqg["residual_tip_amplitude"] < 1e-3 and lqg["final_angle_error"] < 1e-3
    assert np.max(np.abs(err[:, 0])) < 1e-3
    tip = flexlink_gym.FlexibleLink().model.tip
    assert np.max(np.abs(err[:, 1:3] @ tip)) < 5e-4


def test_episode_start_resets_the_filter():
    policy = LQGPolicy()
    env = gym.make("FlexLink-v0", observation="sensors")
    obs0, _ = env.reset(seed=0, options={"theta0": 0.0, "target": 0.5})
    a0, s0 = policy.predict(obs0)
    state = s0
    obs = obs0
    for _ in range(10):
        obs, *_ = env.step(np.asarray(a0, np.float32).reshape(1))
        a, state = policy.predict(obs, state=state, episode_start=np.array([False]))
    again, s_again = policy.predict(obs0, state=state, episode_start=np.array([True]))
    np.testing.assert_array_equal(again, a0)
    np.testing.assert_array_equal(s_again, s0)
    # a batch of two: one row restarts, the other continues
    both, s_both = policy.predict(np.stack([obs0, obs]), state=np.concatenate([state, state]),
                                  episode_start=np.array([True, False]))
    np.testing.assert_array_equal(s_both[0], s0[0])
    assert not np.array_equal(s_both[1], state[0])


def test_bad_observation_is_refused():
    with pytest.raises(ValueError, match=r"obs has shape \(10,\): expected \(6,\)"):
        LQGPolicy().predict(np.zeros(10))
    with pytest.raises(ValueError, match="torque_std=-1 is invalid"):
        KalmanNoise(torque_std=-1)
