"""flexlink_gym.payload_control and its predict() policies: LQI, the RLS payload estimator, the scheduled LQR.

References: the hub equation as an angular-momentum balance (dH/dt + gravity = τ, affine in the
payload mass, free of the modal damping); the holding torque G cos θ − g sin θ γᵀq_s of
`FlexibleLink`; the final-value theorem (an integral of the error removes the offset of a
constant load); the scalar discrete Riccati equation and the scalar zero-order hold in closed form.
The plant is stepped by the physics package's one loop, `LinkSimulator.rollout` (5 ms hold, RK4 at 1 ms).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.baselines import AdaptiveLQRPolicy, LQIPolicy, OracleLQRPolicy
from flexlink_gym import FlexibleLink, LinkParams
from flexlink_gym.lqr import LQRController, LQRWeights, discrete_lqr_gain, zero_order_hold
from flexlink_gym.metrics import trajectory_metrics
from flexlink_gym.payload_control import (
    PAYLOAD_LQR_WEIGHTS, AdaptiveLQRController, LQIController, LQISettings, PayloadEstimator, RLSSettings,
    convergence_time, feedback,
)

NOMINAL = LinkParams()
LINK_MASS = NOMINAL.link_mass  # 1.445 kg
DT = 0.005


def plant(ratio, damping=0.0, **kw):
    return NOMINAL.replace(payload_mass=ratio * LINK_MASS, damping_ratio=damping, **kw)


def run(law, params, theta0=0.0, target=0.5, horizon=1.0):
    link = FlexibleLink(params)
    traj = link.rollout(law, horizon, DT, 0.001, theta0=theta0)
    return traj, trajectory_metrics(traj, target, theta0, initial_torque=link.holding_torque(theta0))


# --- the sampled-time LQR of flexlink_gym.lqr -----------------------------------------------

def test_zero_order_hold_of_a_first_order_lag_is_the_closed_form():
    """ẋ = −αx + u held over h: Ad = e^{−αh}, Bd = (1 − e^{−αh})/α."""
    alpha, h = 3.0, 0.05
    Ad, Bd = zero_order_hold(np.array([[-alpha]]), np.array([[1.0]]), h)
    assert Ad[0, 0] == pytest.approx(math.exp(-alpha * h), rel=1e-12)
    assert Bd[0, 0] == pytest.approx((1 - math.exp(-alpha * h)) / alpha, rel=1e-12)


def test_discrete_lqr_gain_solves_the_scalar_riccati_equation():
    """x⁺ = a x + b u: b²P² + (r − a²r − q b²)P − q r = 0 (P > 0), K = a b P / (r + b² P)."""
    a, b, q, r = 1.1, 0.3, 2.0, 0.5
    B1 = r - a * a * r - q * b * b
    P = (-B1 + math.sqrt(B1 * B1 + 4 * b * b * q * r)) / (2 * b * b)
    K = discrete_lqr_gain(np.array([[a]]), np.array([[b]]), np.array([[q]]), np.array([[r]]))
    assert K[0, 0] == pytest.approx(a * b * P / (r + b * b * P), rel=1e-10)


def test_sampled_design_is_stable_where_the_continuous_one_is_not():
    """LQRWeights' note: rate scales of 1 give a continuous gain unstable through the 5 ms hold
    (spectral radius ≈ 2.4); designed at the sample time, the same weights are stable."""
    heavy = LQRWeights(rate_scale=1.0, tip_rate_scale=1.0)
    assert LQRController(NOMINAL, 0.5, heavy).discrete_spectral_radius(DT) > 1.5
    assert LQRController(NOMINAL, 0.5, heavy, sample_time=DT).discrete_spectral_radius(DT) < 0.99
    with pytest.raises(ValueError, match="sample_time"):
        LQRController(NOMINAL, 0.5, sample_time=-1.0)


# --- the payload estimator ------------------------------------------------------------------

@pytest.mark.parametrize("ratio", [0.2, 0.45])
def test_one_held_rest_step_gives_the_payload_from_the_holding_torque(ratio):
    """At rest in the true plant's static equilibrium under its holding torque, ΔH = 0 and the
    balance is G(m_p) cos θ − g sin θ γ(m_p)ᵀq_s = τ_hold: with a flat prior one update returns m_p."""
    true = plant(ratio)
    link = FlexibleLink(true)
    x = link.static_state(0.3)[None, :]
    est = PayloadEstimator(NOMINAL, RLSSettings(initial_std=1e3, forgetting=1.0))
    mem = est.remember_torque(est.update(x, est.initial_memory(1)), np.array([link.holding_torque(0.3)]))
    mem = est.update(x, mem)
    assert est.estimate(mem)[0] == pytest.approx(true.payload_mass, rel=1e-6)


@pytest.mark.parametrize("ratio, damping", [(0.15, 0.0), (0.45, 0.03)])
def test_estimate_converges_on_the_paper_move_whatever_the_damping(ratio, damping):
    """The hub equation carries no modal damping, so the estimate converges on damped plants as on
    undamped ones: within 10 % after the first control step, within 1 % for the last half second."""
    true = plant(ratio, damping)
    trace = []
    run(feedback(AdaptiveLQRController(NOMINAL, 0.5), trace), true)
    m = np.array([t[0] for t in trace])
    assert abs(m[1] - true.payload_mass) < 0.1 * true.payload_mass
    np.testing.assert_allclose(m[100:], true.payload_mass, rtol=0.01)
    assert convergence_time(m, true.payload_mass, LINK_MASS) <= 2 * DT


def test_estimate_without_gravity_comes_from_the_acceleration_alone():
    """g = 0: the balance is dH/dt = τ; the payload shows only through the inertia of the move."""
    true = plant(0.3, gravity=0.0)
    trace = []
    run(feedback(AdaptiveLQRController(NOMINAL.replace(gravity=0.0), 0.5), trace), true)
    m = np.array([t[0] for t in trace])
    assert m[40] == pytest.approx(true.payload_mass, rel=0.02)


def test_schedule_is_the_grid_design_at_grid_points_and_linear_between():
    ctrl = AdaptiveLQRController(NOMINAL, 0.5)
    m3, m4 = ctrl.grid_masses[3], ctrl.grid_masses[4]
    K, x_eq, tau = ctrl.schedule(np.array([m3, 0.25 * m3 + 0.75 * m4]))
    design = LQRController(NOMINAL.replace(payload_mass=float(m3)), 0.5, PAYLOAD_LQR_WEIGHTS, sample_time=DT)
    np.testing.assert_allclose(K[0], design.K[0], rtol=1e-12)
    assert tau[0] == pytest.approx(FlexibleLink(NOMINAL.replace(payload_mass=float(m3))).holding_torque(0.5), rel=1e-12)
    np.testing.assert_allclose(K[1], 0.25 * ctrl.gains[3] + 0.75 * ctrl.gains[4], rtol=1e-12)
    np.testing.assert_allclose(ctrl.schedule(np.array([-1.0, 99.0]))[2], ctrl.holding_torques[[0, -1]])


def test_adaptive_follows_the_oracle_once_the_estimate_has_converged():
    """Certainty equivalence: with m̂ = m_p after one step, the scheduled law is the oracle's design."""
    true = plant(0.3, 0.01)
    _, adaptive = run(feedback(AdaptiveLQRController(NOMINAL, 0.5)), true)
    oracle = LQRController(true, 0.5, PAYLOAD_LQR_WEIGHTS, sample_time=DT)
    _, reference = run(lambda k, x: float(oracle(x)), true)
    assert adaptive["settling_time"] == pytest.approx(reference["settling_time"], abs=0.02)
    assert adaptive["final_angle_error"] < 1e-3 and reference["final_angle_error"] < 1e-3


# --- LQI ------------------------------------------------------------------------------------

def test_lqi_removes_the_offset_of_an_unknown_payload():
    """Final-value theorem: the nominal LQR holds a heavier link short of the target by about
    Δτ_hold / K_θ; the integral drives that offset to zero (3 s run)."""
    true = plant(0.3)
    lqr = LQRController(NOMINAL, 0.5, PAYLOAD_LQR_WEIGHTS, sample_time=DT)
    _, plain = run(lambda k, x: float(lqr(x)), true, horizon=3.0)
    extra_hold = FlexibleLink(true).holding_torque(0.5) - lqr.torque_eq
    assert plain["final_angle_error"] > 0.5 * extra_hold / lqr.K[0, 0]
    _, lqi = run(feedback(LQIController(NOMINAL, 0.5)), true, horizon=3.0)
    assert lqi["final_angle_error"] < 1e-3 < plain["final_angle_error"]


def test_lqi_design_is_stable_through_the_hold():
    assert LQIController(NOMINAL, 0.5).discrete_spectral_radius() < 1.0


def test_lqi_anti_windup_freezes_the_integral():
    ctrl = LQIController(NOMINAL, 0.5, settings=LQISettings(integral_scale=0.03, integral_band=0.1))
    x = np.tile(ctrl.x_eq, (3, 1))
    x[0, 0] = 0.5 - 0.3  # outside the band: frozen
    x[1, 0] = 0.5 - 0.05  # inside the band, unsaturated: integrates e·dt
    x[2, 0] = 0.5 - 0.05
    x[2, ctrl.x_eq.size // 2] = -50.0  # a hub rate that saturates the torque upward, where e < 0 pushes it too
    z = np.array([[0.01], [0.01], [0.01]])
    u, z1 = ctrl.torque(x, z)
    assert z1[0, 0] == 0.01 and z1[1, 0] == pytest.approx(0.01 - 0.05 * DT)
    assert u[2] == ctrl.max_torque and z1[2, 0] == 0.01


@pytest.mark.parametrize("bad", [{"integral_scale": 0.0}, {"integral_band": -1.0}])
def test_bad_settings_name_the_field(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        LQISettings(**bad)


@pytest.mark.parametrize("bad", [{"forgetting": 1.5}, {"initial_std": 0.0}, {"grid_points": 1}])
def test_bad_rls_settings_name_the_field(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        RLSSettings(**bad)


# --- the predict() policies -----------------------------------------------------------------

def observation(x, target=0.5, theta0=0.0, t=0.0):
    return np.concatenate([x, [target, theta0, t, 0.0]]).astype(np.float32)


@pytest.mark.parametrize("policy_class", [LQIPolicy, AdaptiveLQRPolicy])
def test_policy_threads_its_state_and_resets_rows_at_episode_start(policy_class):
    """predict() over a batch equals the law's torque(x, memory); a row with episode_start gets the
    law's initial memory back, the other row keeps its own."""
    policy = policy_class(NOMINAL)
    law = policy.controller(0.5)
    link = FlexibleLink(plant(0.3))
    x = np.stack([link.static_state(0.0), link.static_state(0.1)])
    obs = np.stack([observation(xi) for xi in x])
    u0, state = policy.predict(obs, state=None, episode_start=np.array([True, True]))
    ref_u, ref_mem = law.torque(obs[:, :6].astype(np.float64), law.initial_memory(2))
    np.testing.assert_allclose(u0[:, 0], ref_u.astype(np.float32))
    np.testing.assert_array_equal(state, ref_mem)
    x2 = x + 0.02
    obs2 = np.stack([observation(xi) for xi in x2])
    u1, state1 = policy.predict(obs2, state=state, episode_start=np.array([False, True]))
    keep_u, keep_mem = law.torque(obs2[:1, :6].astype(np.float64), state[:1])
    fresh_u, fresh_mem = law.torque(obs2[1:, :6].astype(np.float64), law.initial_memory(1))
    np.testing.assert_array_equal(state1, np.vstack([keep_mem, fresh_mem]))
    np.testing.assert_allclose(u1[:, 0], np.concatenate([keep_u, fresh_u]).astype(np.float32))


def test_policy_rejects_a_state_of_the_wrong_shape():
    with pytest.raises(ValueError, match="state"):
        LQIPolicy().predict(observation(np.zeros(6)), state=np.zeros((1, 5)), episode_start=np.array([False]))


def test_oracle_policy_is_the_true_plants_sampled_lqr():
    true = plant(0.3)
    x = FlexibleLink(true).static_state(0.1)
    u, state = OracleLQRPolicy(true).predict(observation(x))
    ref = LQRController(true, 0.5, PAYLOAD_LQR_WEIGHTS, sample_time=DT)(x.astype(np.float32).astype(np.float64))
    assert state is None and u[0] == pytest.approx(float(ref), rel=1e-6)


def test_convergence_time_is_the_first_step_after_which_the_estimate_stays_within_ten_percent():
    estimates = [0.0, 0.5, 0.95, 1.2, 1.05, 0.97, 1.0]  # leaves the 10 % band at index 3, back for good at 4
    assert convergence_time(estimates, 1.0, LINK_MASS, control_dt=DT) == pytest.approx(4 * DT)
    assert convergence_time([0.0, 0.5], 1.0, LINK_MASS) is None
    # no payload: 10 % of 1.5 % of the link mass (2.2 g) is the band
    assert convergence_time([0.01, 0.001, 0.0], 0.0, LINK_MASS, control_dt=DT) == pytest.approx(DT)


def test_report_point_through_the_env_gives_the_estimate_and_the_oracle_settles():
    """agents.payload_report on one grid point, through FlexLink-v0 (float32 observations): the
    estimate is within 10 % after two control steps, and the scheduled and oracle LQRs end within
    2 mrad of the target and settle inside the 1 s episode; the nominal LQR misses by ≈ 90 mrad."""
    from agents.payload_report import evaluate_point, plant as report_plant
    from agents.baselines import LQRPolicy
    from flexlink_gym.manoeuvres import PAPER_MANOEUVRE

    policies = {"lqr": LQRPolicy(NOMINAL), "lqi": LQIPolicy(NOMINAL), "adaptive_lqr": AdaptiveLQRPolicy(NOMINAL)}
    true = report_plant(0.3, 0.01)
    out = evaluate_point(true, PAPER_MANOEUVRE, policies)
    assert set(out) == {"lqr", "lqi", "adaptive_lqr", "oracle_lqr"}
    assert out["adaptive_lqr"]["estimate_time"] <= 2 * DT
    assert out["adaptive_lqr"]["final_estimate"] == pytest.approx(true.payload_mass, rel=0.01)
    for name in ("adaptive_lqr", "oracle_lqr"):
        assert out[name]["final_angle_error"] < 2e-3 and out[name]["settling_time"] < 1.0
    assert out["lqr"]["final_angle_error"] > 0.05 and out["lqr"]["settling_time"] is None
