"""The NMPC baseline (flexlink_gym.nmpc, agents.baselines.NMPCPolicy), on short horizons.

References: the prediction model is the env's own discretisation (`core.step`, RK4 with τ held),
so its first predicted state equals the core's to rounding; the condensed QP's gradient is the
derivative of the true horizon cost (central differences); a constant torque offset on an
otherwise nominal plant is exactly an input disturbance, which the observer must recover.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents.baselines import BASELINE_NAMES, NMPCPolicy
from flexlink_gym.nmpc import NMPCController, rollout
from flexlink_gym.physics import core
from flexlink_gym.task import ObservationLayout


@pytest.fixture(scope="module")
def controller():
    return NMPCController(horizon=12)


def _plant_step(c: NMPCController, x: np.ndarray, tau: float) -> np.ndarray:
    return core.step(x, tau, c.control_dt, c.task.substeps, c.link.coef)


def test_first_predicted_step_equals_the_core_step(controller):
    c = controller
    c.reset()
    x = c.link.static_state(0.1)
    x[1] += 1e-3  # a disturbed link, so all terms of the model act
    tau = c(x, 0.4, 0.1, c.link.holding_torque(0.1))
    predicted = c.predicted_states(x)
    np.testing.assert_allclose(predicted[0], _plant_step(c, x, tau), rtol=1e-10, atol=1e-12)
    # and the whole prediction is the core's rollout of the plan
    xs = x.copy()
    for k, u in enumerate(c.U):
        xs = _plant_step(c, xs, u)
        np.testing.assert_allclose(predicted[k], xs, rtol=1e-9, atol=1e-11)


def test_qp_gradient_is_the_derivative_of_the_horizon_cost(controller):
    c = controller
    c.reset()
    x = c.link.static_state(0.0)
    target, move, hold = 0.3, 0.3, c.link.holding_torque(0.3)
    rng = np.random.default_rng(0)
    U = hold + rng.normal(0.0, 3.0, c.H)
    tau_prev = c.link.holding_torque(0.0)
    _, X, cost, status, _, g = c._qp_step(x, U, tau_prev, target, move, hold)
    assert cost == pytest.approx(c._cost(X, U, tau_prev, target, move, hold), rel=1e-12)
    h = 1e-4
    fd = np.empty(c.H)
    for i in range(c.H):
        up, dn = U.copy(), U.copy()
        up[i] += h
        dn[i] -= h
        fd[i] = (c._cost(c._rollout(x, up)[0], up, tau_prev, target, move, hold)
                 - c._cost(c._rollout(x, dn)[0], dn, tau_prev, target, move, hold)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6 * np.max(np.abs(fd)))


def test_settles_a_short_manoeuvre_within_the_band():
    c = NMPCController(horizon=40)
    m = rollout(c, 0.0, 0.2, reset=c.reset)  # 1 s episode, residual over its last 0.5 s
    assert not m["failure"]
    assert m["settling_time"] is not None and m["settling_time"] < 0.35  # band: 1 % of 0.2 rad and 1 mm
    assert m["residual_tip_amplitude"] < 1e-3
    assert m["final_angle_error"] < 2e-3


def test_torque_limit_holds_and_is_active():
    kw = {"episode_duration": 0.3, "max_torque": 12.0}
    c = NMPCController(kw, horizon=30)
    plans = []
    m = rollout(lambda *a: (plans.append(None), c(*a))[1], 0.0, 0.3, kw, reset=c.reset)
    assert not m["failure"]
    assert m["peak_torque"] <= 12.0 + 1e-6
    assert m["peak_torque"] > 11.9  # the limit binds: the NMPC is not just slow
    assert np.all(np.abs(c.U) <= 12.0 + 1e-9) and len(plans) == 60


def test_observer_recovers_an_injected_torque_offset():
    d_true = 2.0  # [N·m] the plant's actuator adds this to every command
    target = 0.3
    finals = {}
    for observer in (False, True):
        c = NMPCController({"episode_duration": 1.0}, horizon=20, disturbance_observer=observer, observer_gain=0.3)
        x = c.link.static_state(target)
        prev = c.link.holding_torque(target)
        errors = []
        for _ in range(150):
            prev = c(x, target, target, prev)
            x = _plant_step(c, x, prev + d_true)
            errors.append(abs(x[0] - target))
        # the worst angle error over the last 50 steps: without the observer the link keeps swinging about
        # the target (its error at any one step can pass near 0)
        finals[observer] = (max(errors[-50:]), c.disturbance)
    err_plain, _ = finals[False]
    err_obs, d_hat = finals[True]
    assert d_hat == pytest.approx(d_true, abs=0.02)
    assert err_obs < 1e-4 and err_plain > 1e-3  # offset-free only with the observer


def test_observer_holds_an_unknown_payload_still_from_its_first_step():
    # FlexLink-v0 starts at rest in static equilibrium: the observer reads the payload's torque and
    # sag off the first observation, so the nominal model holds the heavier link exactly
    kw = {"episode_duration": 0.4}
    plant = {**kw, "params": {"payload_mass": 0.3 * 1.445}}
    worst = {}
    for observer in (False, True):
        c = NMPCController(kw, horizon=20, disturbance_observer=observer)
        m = rollout(c, 0.4, 0.4, plant, reset=c.reset)
        worst[observer] = float(np.max(np.abs(m["theta"] - 0.4)))
    assert worst[True] < 1e-5  # float32 observations
    assert worst[False] > 1e-3  # the plain NMPC reads the extra sag as vibration and moves the hub (2.8 mrad)


@pytest.mark.parametrize("kwargs, field", [({"horizon": 1}, "horizon"), ({"horizon": 2.5}, "horizon"),
                                           ({"qp_solver": "cplex"}, "qp_solver"), ({"observer_gain": 0.0}, "observer_gain"),
                                           ({"observer_gain": 1.5}, "observer_gain"),
                                           ({"disturbance_observer": "yes"}, "disturbance_observer"),
                                           ({"initial_iterations": 0}, "initial_iterations"),
                                           ({"compile": "fast"}, "compile")])
def test_bad_arguments_raise_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        NMPCController(**kwargs)


def test_bad_state_raises(controller):
    with pytest.raises(ValueError, match="x="):
        controller(np.zeros(3), 0.5, 0.0, 0.0)
    with pytest.raises(ValueError, match="target"):
        controller(controller.link.static_state(0.0), float("nan"), 0.0, 0.0)


def test_policy_predict_batches_and_resets_at_episode_start():
    policy = NMPCPolicy({"episode_duration": 0.5}, horizon=12)
    assert "nmpc" in BASELINE_NAMES
    lay = ObservationLayout(policy.n_modes)
    c = policy._controllers[0]
    obs = np.zeros((2, lay.size))
    for i, (th0, tf) in enumerate(((0.0, 0.3), (0.2, -0.1))):
        obs[i, lay.state] = c.link.static_state(th0)
        obs[i, lay.target], obs[i, lay.theta0] = tf, th0
        obs[i, lay.previous_torque] = c.link.holding_torque(th0)
    u, state = policy.predict(obs, state="s", episode_start=np.array([True, True]))
    assert u.shape == (2, 1) and u.dtype == np.float32 and state == "s"
    single = NMPCController({"episode_duration": 0.5}, horizon=12)
    for i in range(2):
        single.reset()
        assert u[i, 0] == pytest.approx(single(obs[i, lay.state], obs[i, lay.target], obs[i, lay.theta0],
                                               obs[i, lay.previous_torque]), rel=1e-6)
    # a second call continues from the warm start; episode_start resets it to the first answer
    policy.predict(obs, episode_start=np.array([False, False]))
    u2, _ = policy.predict(obs, episode_start=np.array([True, True]))
    np.testing.assert_allclose(u2, u, rtol=1e-6)
    with pytest.raises(ValueError, match="episode_start"):
        policy.predict(obs, episode_start=np.array([True, False, True]))
