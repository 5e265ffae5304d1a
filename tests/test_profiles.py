"""Torque profiles held to their closed forms and the LQR to its stability margin.

References: the rigid model J0 θ̈ = τ − G cos θ integrated by RK4 between the profile's knots
(where τ is smooth, so RK4 keeps its 4th order); the shape definitions of `flexlink_gym.profiles`
(bang-bang level A = 4D/T², triangle peak 2A at T/4, trapezoid level A/(1 − r/2)); the ZV/ZVD
zero-residual conditions on the linearised link; the LQR's closed-loop eigenvalues.
"""

import math

import numpy as np
import pytest
from scipy.linalg import expm

from flexlink_gym import FlexibleLink, LinkParams
from flexlink_gym.lqr import LQRController
from flexlink_gym.manoeuvres import PAPER_MANOEUVRE
from flexlink_gym.metrics import trajectory_metrics
from flexlink_gym.profiles import (
    PROFILES, bang_bang, free_hub_mode, make_profile, trapezoidal, triangular, zv, zvd,
)
from flexlink_gym.reproduction import simulate_closed_loop, simulate_profile

T, D = PAPER_MANOEUVRE.duration, PAPER_MANOEUVRE.move
PAYLOAD = LinkParams(payload_mass=0.3)


def rigid_end_state(profile, steps_per_segment=200):
    """RK4 of J0 θ̈ = τ(t) − G cos θ from rest at θ0 to the end of the move, segment by segment."""
    J0, G = profile.J0, profile.G
    knots = np.unique(np.concatenate([[0.0, profile.duration], np.clip(profile.accel.times, 0, profile.duration)]))
    f = lambda t, y: np.array([y[1], (float(profile(t)) - G * math.cos(y[0])) / J0])
    y = np.array([profile.theta0, 0.0])
    for a, b in zip(knots[:-1], knots[1:]):
        h = (b - a) / steps_per_segment
        for k in range(steps_per_segment):
            t = a + k * h
            # sample just inside the segment so a jump at its ends is not seen
            t_in = min(max(t, a + 1e-14), b - 1e-14)
            k1 = f(t_in, y)
            k2 = f(t + h / 2, y + h / 2 * k1)
            k3 = f(t + h / 2, y + h / 2 * k2)
            k4 = f(min(t + h, b - 1e-14), y + h * k3)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


@pytest.mark.parametrize("name", sorted(PROFILES))
@pytest.mark.parametrize("params, theta0, target, duration", [(LinkParams(), 0.0, 0.5, T), (PAYLOAD, 0.4, -0.3, 0.3)])
def test_rigid_model_moves_to_target_and_ends_at_rest(name, params, theta0, target, duration):
    profile = make_profile(name, theta0, target, duration, params)
    theta, rate = rigid_end_state(profile)
    assert abs(theta - target) < 1e-9
    assert abs(rate) < 1e-8
    # closed-form reference agrees with the integration, and holds after the end
    th_ref, v_ref, a_ref = profile.reference(np.array([profile.duration, profile.duration + 0.3]))
    np.testing.assert_allclose(th_ref, target)
    np.testing.assert_allclose(v_ref, 0.0)
    assert profile(profile.duration + 0.3) == pytest.approx(params.gravity_moment * math.cos(target), rel=1e-12)
    assert profile(-0.1) == pytest.approx(params.gravity_moment * math.cos(theta0), rel=1e-12)


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_peak_torque_is_the_maximum_and_within_the_limit(name):
    profile = make_profile(name, 0.0, 0.5, T)
    t = np.linspace(-0.05, profile.duration + 0.05, 200_001)
    dense = np.max(np.abs(profile(t)))
    assert dense <= profile.peak_torque + 1e-9
    assert dense > profile.peak_torque - 1e-3
    assert profile.peak_torque <= 50.0


def test_paper_peak_torques_match_closed_form():
    p = LinkParams()
    A = 4 * D / T**2  # bang-bang level [rad/s²]
    # bang-bang: max of J0·A + G cos θ is at t = 0 (θ = 0)
    assert bang_bang(0, 0.5, T).peak_torque == pytest.approx(p.rigid_inertia * A + p.gravity_moment, rel=1e-9)
    assert bang_bang(0, 0.5, T).peak_torque == pytest.approx(24.386, abs=1e-3)


def test_shapes_match_their_definitions():
    A = 4 * D / T**2
    bb, tri = bang_bang(0, 0.5, T), triangular(0, 0.5, T)
    _, _, acc = bb.reference(np.array([0.0, 0.05, T / 2 - 1e-9, T / 2, 0.19]))
    np.testing.assert_allclose(acc, [A, A, A, -A, -A], rtol=1e-12)
    _, _, acc = tri.reference(np.array([T / 4, 3 * T / 4, T / 2, T / 8]))
    np.testing.assert_allclose(acc, [2 * A, -2 * A, 0.0, A], rtol=1e-9, atol=1e-9)
    tr = trapezoidal(0, 0.5, T)  # default ramp fraction 0.5: level A/(1 − 0.25)
    assert tr.info["ramp_fraction"] == 0.5
    assert np.max(tr.reference(np.linspace(0, T, 4001))[2]) == pytest.approx(A / 0.75, rel=1e-9)
    t = np.linspace(-0.01, T + 0.01, 5001)
    np.testing.assert_allclose(trapezoidal(0, 0.5, T, ramp_fraction=0.0)(t), bb(t), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(trapezoidal(0, 0.5, T, ramp_fraction=1.0)(t), tri(t), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ["bang_bang", "triangular", "zv"])
def test_average_is_the_mean_torque(name):
    profile = make_profile(name, 0.0, 0.5, 0.3, PAYLOAD)
    t0 = np.array([0.0, 0.0973, 0.1, 0.18, 0.195, 0.25, -0.01])
    t1 = t0 + 0.005
    fine = [np.mean(profile(np.linspace(a, b, 40_001)[:-1] + (b - a) / 80_000)) for a, b in zip(t0, t1)]  # midpoint rule
    np.testing.assert_allclose(profile.average(t0, t1), fine, rtol=1e-7)
    # the J0 θ̈ part is exactly J0·Δθ̇/Δt
    pg = make_profile(name, 0.0, 0.5, 0.3, PAYLOAD.replace(gravity=0.0))
    _, v0, _ = pg.reference(t0)
    _, v1, _ = pg.reference(t1)
    np.testing.assert_allclose(pg.average(t0, t1), pg.J0 * (v1 - v0) / 0.005, rtol=1e-13, atol=1e-12)


def test_impossible_manoeuvres_raise():
    with pytest.raises(ValueError, match=r"duration=0\.05.*max_torque=50"):
        bang_bang(0.0, 0.5, 0.05)
    with pytest.raises(ValueError, match=r"duration=0\.14.*max_torque=50"):
        triangular(0.0, 0.5, 0.14)  # the triangle's peak 2A needs more time than bang-bang
    assert bang_bang(0.0, 0.5, 0.14).peak_torque < 50.0  # ... which still fits
    for bad in (0.0, -0.2, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="duration="):
            bang_bang(0.0, 0.5, bad)
    with pytest.raises(ValueError, match="target="):
        bang_bang(0.0, float("nan"), T)
    with pytest.raises(ValueError, match="ramp_fraction=1.5"):
        trapezoidal(0.0, 0.5, T, ramp_fraction=1.5)
    with pytest.raises(ValueError, match="max_torque=-1"):
        bang_bang(0.0, 0.5, T, max_torque=-1)
    with pytest.raises(ValueError, match="profile='sine'"):
        make_profile("sine", 0.0, 0.5, T)


def test_shapers_use_the_free_hub_frequency_and_lengthen_the_move():
    p = LinkParams()
    omega, zeta = free_hub_mode(p, 0.5)
    assert omega / (2 * math.pi) == pytest.approx(8.443, abs=1e-3)  # not the clamped 4.50 Hz
    assert FlexibleLink(p).natural_frequencies[0] / (2 * math.pi) == pytest.approx(4.498, abs=1e-3)
    Td = 2 * math.pi / omega
    assert zv(0, 0.5, T).duration == pytest.approx(T + Td / 2, rel=1e-12)
    assert zvd(0, 0.5, T).duration == pytest.approx(T + Td, rel=1e-12)
    pd = p.replace(damping_ratio=0.05)
    w, z = free_hub_mode(pd, 0.5)
    K = math.exp(-z * math.pi / math.sqrt(1 - z**2))
    s = zv(0, 0.5, T, pd)
    assert z > 0.02
    np.testing.assert_allclose(s.info["impulse_amplitudes"], [1 / (1 + K), K / (1 + K)], rtol=1e-12)
    assert s.duration == pytest.approx(T + math.pi / (w * math.sqrt(1 - z**2)), rel=1e-12)


def _linear_first_mode_residual(profile, params, dt=1e-3, t_final=0.6):
    """|mode-1 coordinate| after the move of the linearised link (exact ZOH) driven by the step averages."""
    lin = FlexibleLink(params).linearize(profile.target)
    A, B = lin.A, lin.B
    S = A.shape[0]
    E = expm(np.block([[A, B], [np.zeros((1, S + 1))]]) * dt)
    Ad, Bd = E[:S, :S], E[:S, S:, ]
    tau = profile.step_torques(dt, t_final) - lin.torque_eq
    x = FlexibleLink(params).static_state(profile.theta0) - lin.x_eq
    for u in tau:
        x = Ad @ x + Bd[:, 0] * u
    lam, V = np.linalg.eig(A)
    z = np.linalg.solve(V, x)
    first = np.argmin(np.abs(np.abs(lam) - lin.frequencies[0]))
    return abs(z[first])


@pytest.mark.parametrize("damping", [0.0, 0.05])
def test_zv_zvd_cancel_the_design_mode_on_the_linearised_link(damping):
    p = LinkParams(gravity=0.0, damping_ratio=damping)
    base = _linear_first_mode_residual(bang_bang(0, 0.5, T, p), p)
    r_zv = _linear_first_mode_residual(zv(0, 0.5, T, p), p) / base
    r_zvd = _linear_first_mode_residual(zvd(0, 0.5, T, p), p) / base
    print(f"ξ={damping}: ZV/unshaped = {r_zv:.2e}, ZVD/unshaped = {r_zvd:.2e}")
    assert r_zv < 1e-3  # measured 1.7e-4 (what is left is the 1 ms hold of the step averages)
    assert r_zvd < 1e-3
    # tuned to the clamped 4.50 Hz instead, ZV leaves a large residual: the free-hub frequency matters
    wrong = zv(0, 0.5, T, p, omega=float(FlexibleLink(p).natural_frequencies[0]), zeta=0.0)
    assert _linear_first_mode_residual(wrong, p) / base > 0.3


def test_zv_zvd_on_the_flexible_link_at_small_amplitude():
    """Nonlinear 2-mode model, gravity 0, 0.02 rad: residual tip vibration (both modes) vs bang-bang."""
    p = LinkParams(gravity=0.0)
    link = FlexibleLink(p)
    res = {}
    for name in ("bang_bang", "zv", "zvd"):
        tr = simulate_profile(link, make_profile(name, 0.0, 0.02, T, p))
        res[name] = trajectory_metrics(tr, 0.02, 0.0)["residual_tip_amplitude"]
    print({k: f"{v:.3e}" for k, v in res.items()})
    assert res["zv"] / res["bang_bang"] < 0.01  # measured 1.7e-3
    assert res["zvd"] / res["bang_bang"] < 0.01  # measured 1.2e-3


def test_lqr_margin_and_paper_move():
    ctrl = LQRController(LinkParams(), 0.5)
    assert np.max(ctrl.closed_loop_eigenvalues.real) < -5.0  # documented margin ≈ 5.9 1/s
    assert ctrl.margin == pytest.approx(5.914, abs=1e-2)
    assert ctrl.discrete_spectral_radius(0.005) < 0.97  # stable through the env's 5 ms hold
    assert ctrl(ctrl.x_eq) == pytest.approx(ctrl.torque_eq, abs=1e-12)  # no torque change at equilibrium
    tr = simulate_closed_loop(FlexibleLink(LinkParams()), ctrl)
    m = trajectory_metrics(tr, 0.5, 0.0)
    saturated_steps = np.count_nonzero(np.abs(tr.torque[::5]) >= 50.0 - 1e-9)
    print(m, "saturated control steps:", saturated_steps)
    assert saturated_steps <= 2  # the paper move saturates for at most 10 ms
    assert m["final_angle_error"] < 1e-3
    assert m["residual_tip_amplitude"] < 1e-3
    assert m["settling_time"] is not None and m["settling_time"] < 0.6


def test_lqr_with_payload_and_damping_is_stable():
    for p in (PAYLOAD, LinkParams(payload_mass=1.4, damping_ratio=0.05), LinkParams(gravity=0.0)):
        ctrl = LQRController(p, -0.3)
        assert ctrl.margin > 1.0
        assert ctrl.discrete_spectral_radius(0.005) < 1.0
