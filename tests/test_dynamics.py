"""Equations of motion, RK4 and energy against closed forms and an independent derivation."""

import numpy as np
import pytest
import sympy as sp
from scipy.integrate import simpson
from hypothesis import given, settings
from hypothesis import strategies as st

from flexlink_gym import FiniteElementLink, FlexibleLink, LinkFamily, LinkParams
from flexlink_gym.physics import core
from flexlink_gym.physics.modes import gauss_points
from flexlink_gym.validation import cantilever_sag, switching_torque


def _frequency(t, y):
    """Angular frequency [rad/s] from the mean spacing of the zero crossings of y(t) (linear interpolation)."""
    k = np.flatnonzero(np.sign(y[:-1]) * np.sign(y[1:]) < 0)
    tz = t[k] - y[k] * (t[k + 1] - t[k]) / (y[k + 1] - y[k])
    return np.pi / np.mean(np.diff(tz))


# --- statics -------------------------------------------------------------------------------
def test_static_tip_sag_converges_to_cantilever_closed_form():
    """Horizontal link under gravity, hub held: v_s = −ρAgL⁴/8EI − m_p g L³/3EI (cantilever)."""
    for payload in (0.0, 0.2):
        p = LinkParams(payload_mass=payload)
        exact = cantilever_sag(p)
        errors = [abs(FlexibleLink(p.replace(n_modes=n)).static_tip_deflection(0.0) / exact - 1) for n in (2, 4, 6)]
        assert all(a > b for a, b in zip(errors, errors[1:])), errors
        assert errors[0] < 3e-3 and errors[-1] < 1e-4, errors  # measured 9e-4, 6e-6 (no payload); 1.9e-3, 5.5e-5
        assert FiniteElementLink(p, n_elements=4).static_tip_deflection(0.0) == pytest.approx(exact, rel=1e-12)
    assert exact == pytest.approx(-0.01898 - 0.2 * 9.81 * 0.762**3 / (3 * 2e11 * 20.655e-11), rel=1e-3)


def test_holding_torque_keeps_static_equilibrium():
    """At rest in static equilibrium with the holding torque, ẋ = 0 exactly (up to rounding)."""
    link = FlexibleLink(LinkParams(n_modes=3, payload_mass=0.1, payload_inertia=1e-4))
    for theta in (-1.0, 0.0, 0.4, 1.3):
        x = link.static_state(theta)
        assert np.max(np.abs(core.derivative(x, link.holding_torque(theta), link.coef))) < 1e-12
        traj = link.simulate(lambda t: link.holding_torque(theta), 0.5, theta0=theta)
        assert np.max(np.abs(traj.x - x)) < 1e-12


# --- derivation ----------------------------------------------------------------------------
def test_equations_of_motion_match_the_continuum_lagrangian():
    """Lagrange's equations derived symbolically (sympy) from the continuum T and V (README, "The physics"), with
    the payload's rotary inertia and the foreshortening term of geometric stiffening, evaluated by
    quadrature at the mode shapes, give the same accelerations as the core at random states."""
    p = LinkParams(payload_mass=0.15, payload_inertia=2e-4, damping_ratio=0.03, geometric_stiffening=True)
    link = FlexibleLink(p)
    L, rhoA, EI, g, mp, Jp = p.length, p.mass_per_length, p.flexural_rigidity, p.gravity, p.payload_mass, p.payload_inertia
    xq, wq = gauss_points(0.0, L, panels=4, order=16)
    phi, dphi, ddphi = link.modes(xq)
    tip, tip_slope, _ = (v[0] for v in link.modes(np.array([L])))
    th, thd, tau = sp.symbols("theta thetadot tau")
    a = sp.symbols("a1 a2")
    ad = sp.symbols("ad1 ad2")
    q, qd = [th, *a], [thd, *ad]
    w = lambda B: sum(B[:, i] * a[i] for i in range(2))
    wd = lambda B: sum(B[:, i] * ad[i] for i in range(2))
    wq_w, wq_wd, wq_dw, wq_ddw = w(phi), wd(phi), w(dphi), w(ddphi)
    wL, wdL, dwdL = w(tip[None])[0], wd(tip[None])[0], wd(tip_slope[None])[0]
    axial = rhoA * (L**2 - xq**2) / 2 + mp * L
    T = (sp.Rational(1, 2) * p.hub_inertia * thd**2
         + sp.Rational(1, 2) * rhoA * sum(wq * ((wq_wd + xq * thd) ** 2 + thd**2 * wq_w**2))
         + sp.Rational(1, 2) * mp * ((wdL + L * thd) ** 2 + thd**2 * wL**2)
         + sp.Rational(1, 2) * Jp * (thd + dwdL) ** 2
         - sp.Rational(1, 2) * thd**2 * sum(wq * axial * wq_dw**2))
    V = (sp.Rational(1, 2) * EI * sum(wq * wq_ddw**2) + g * rhoA * sum(wq * (xq * sp.sin(th) + wq_w * sp.cos(th)))
         + mp * g * (L * sp.sin(th) + wL * sp.cos(th)))
    T, V = sp.expand(T), sp.expand(V)
    C = link.model.C
    forces = [tau, *(-sum(C[i, j] * ad[j] for j in range(2)) for i in range(2))]
    mass = sp.Matrix([[sp.diff(T, qd[i], qd[j]) for j in range(3)] for i in range(3)])
    rest = sp.Matrix([
        sum(sp.diff(T, qd[i], q[j]) * qd[j] for j in range(3)) - sp.diff(T - V, q[i]) - forces[i] for i in range(3)
    ])
    f_mass = sp.lambdify([q, qd], mass, "numpy")
    f_rest = sp.lambdify([q, qd, tau], rest, "numpy")
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = np.concatenate([[rng.uniform(-1.5, 1.5)], rng.normal(0, 0.05, 2), [rng.normal(0, 3)], rng.normal(0, 1, 2)])
        torque = rng.normal(0, 20)
        qdd = np.linalg.solve(np.array(f_mass(x[:3], x[3:]), float), -np.array(f_rest(x[:3], x[3:], torque), float).ravel())
        xdot = core.derivative(x, torque, link.coef)
        np.testing.assert_allclose(xdot[:3], x[3:], rtol=0, atol=0)
        np.testing.assert_allclose(xdot[3:], qdd, rtol=1e-9, atol=1e-9 * np.max(np.abs(qdd)))


# --- energy --------------------------------------------------------------------------------
@pytest.mark.parametrize("n_modes", [2, 3])
def test_energy_conserved_without_torque_and_damping(n_modes):
    """Undamped, torque-free: E = T + V is a constant of motion; RK4 keeps it to ~1e-10 relative over
    3 s of a swinging, vibrating link (measured 1.1e-10 / 6.9e-10 at dt = 0.2 ms)."""
    link = FlexibleLink(LinkParams(n_modes=n_modes))
    x0 = link.static_state(0.2)
    x0[1] += 0.02
    x0[n_modes + 1] = 1.0
    traj = link.simulate(np.zeros(15000), 3.0, 2e-4, x0=x0)
    E = traj.energy
    assert np.max(np.abs(E - E[0])) / np.max(np.abs(E)) < 2e-9
    assert np.ptp(traj.theta) > 0.5  # the link really swings under gravity


@pytest.mark.parametrize("stiffening", [False, True])
def test_energy_balance_with_torque_and_damping(stiffening):
    """E(t) − E(0) = ∫τθ̇ dt − ∫q̇ᵀCq̇ dt (power balance); the dissipation by Simpson's rule at 0.1 ms."""
    p = LinkParams(n_modes=3, damping_ratio=(0.05, 0.02, 0.02), payload_mass=0.1, geometric_stiffening=stiffening)
    link = FlexibleLink(p)
    dt = 1e-4
    traj = link.simulate(switching_torque(dt), 0.4, dt)
    qd = traj.a_dot
    # torque is held over each step, so ∫τθ̇ over step k is exactly τ_k (θ_{k+1} − θ_k)
    work = np.sum(traj.torque * np.diff(traj.theta))
    dissipated = simpson(np.einsum("ki,ij,kj->k", qd, link.model.C, qd), dx=dt)
    change = traj.energy[-1] - traj.energy[0]
    assert dissipated > 1e-3 * abs(work)  # damping really acts
    assert change == pytest.approx(work - dissipated, rel=1e-6, abs=1e-7 * abs(work))


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    payload=st.floats(0.0, 0.5),
    damping=st.floats(0.0, 0.3),
    stiffening=st.booleans(),
    torque=st.floats(-60.0, 60.0),
)
def test_instantaneous_power_balance_property(seed, payload, damping, stiffening, torque):
    """dE/dt = ∇E·f(x, τ) = τθ̇ − q̇ᵀCq̇ at any state (∇E by central differences)."""
    link = _link_cache(payload, damping, stiffening)
    rng = np.random.default_rng(seed)
    n = link.n
    x = np.concatenate([[rng.uniform(-3, 3)], rng.normal(0, 0.05, n), [rng.normal(0, 5)], rng.normal(0, 2, n)])
    f = core.derivative(x, torque, link.coef)
    h = 1e-6 * np.maximum(1.0, np.abs(x))
    grad = np.array([(link.energy(x + h[i] * e) - link.energy(x - h[i] * e)) / (2 * h[i]) for i, e in enumerate(np.eye(x.size))])
    qd = x[n + 2 :]
    expected = torque * x[n + 1] - qd @ link.model.C @ qd
    scale = abs(torque * x[n + 1]) + np.sum(np.abs(grad * f)) + 1e-9
    assert grad @ f == pytest.approx(expected, abs=1e-6 * scale)


_LINKS = {}


def _link_cache(payload, damping, stiffening):
    key = (round(payload, 1), round(damping, 2), stiffening)
    if key not in _LINKS:
        _LINKS[key] = FlexibleLink(LinkParams(payload_mass=key[0], damping_ratio=key[1], geometric_stiffening=stiffening))
    return _LINKS[key]


# --- integration ---------------------------------------------------------------------------
def test_rk4_is_fourth_order_with_switches_on_step_boundaries():
    """Global error of RK4 ∝ h⁴: halving dt divides it by ~16 (measured 14.1, 15.1, 15.6 for 2 modes)."""
    link = FlexibleLink(LinkParams())
    ref = link.simulate(switching_torque(1e-3 / 64), 0.4, 1e-3 / 64, substeps=1).x[-1]
    errors = [np.max(np.abs(link.simulate(switching_torque(dt), 0.4, dt, substeps=1).x[-1] - ref))
              for dt in (1e-3, 5e-4, 2.5e-4)]
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all(ratios > 13.5) and np.all(ratios < 17.0), ratios
    assert np.log2(ratios[-1]) == pytest.approx(4.0, abs=0.1)


def test_step_batches_rows_with_their_own_coefficients():
    """One batch mixing payloads, damping and hub inertias equals the rows stepped one by one."""
    fam = LinkFamily(LinkParams(damping_ratio=0.02))
    hub, payload, xi = np.array([0.1, 0.2, 0.05]), np.array([0.0, 0.3, 0.1]), np.array([0.0, 0.02, 0.1])
    rows = fam.rows(hub, payload, xi)
    links = [FlexibleLink(LinkParams(hub_inertia=j, payload_mass=m, damping_ratio=z)) for j, m, z in zip(hub, payload, xi)]
    np.testing.assert_allclose(rows, np.concatenate([l.coef for l in links]), rtol=1e-12, atol=1e-12)
    rng = np.random.default_rng(1)
    x = np.stack([l.static_state(0.3) for l in links]) + rng.normal(0, 0.01, (3, 6))
    tau = np.array([10.0, -5.0, 30.0])
    batched = core.step(x, tau, 0.005, 5, rows)
    for b, l in enumerate(links):
        np.testing.assert_array_equal(batched[b], core.step(x[b], tau[b], 0.005, 5, l.coef))
    # the two-thread kernel (B ≥ 256) gives the same numbers as the serial one
    big = np.repeat(x, 100, axis=0)
    np.testing.assert_array_equal(core.step(big, np.repeat(tau, 100), 0.005, 5, np.repeat(rows, 100, axis=0))[::100], batched)
    with pytest.raises(ValueError, match="coef"):
        core.step(x, tau, 0.005, 5, rows[:2])


def test_convergence_in_number_of_modes_towards_fe():
    """Tip deflection under a switching torque: the n-mode model converges monotonically (n = 2..6)
    towards the 20-element FE model; 2 modes are within 0.1 % of the FE peak (measured 0.079 %)."""
    p = LinkParams(n_modes=2)
    dt = 1e-4
    fe = FiniteElementLink(p, 20).simulate(switching_torque(dt), 0.4, dt).tip_deflection
    errors = [np.max(np.abs(FlexibleLink(p.replace(n_modes=n)).simulate(switching_torque(dt), 0.4, dt).tip_deflection - fe))
              / np.max(np.abs(fe)) for n in range(2, 7)]
    assert all(a > b for a, b in zip(errors, errors[1:])), errors
    assert errors[0] < 1e-3 and errors[-1] < 2e-5, errors


# --- linearisation and stiffening ----------------------------------------------------------
@pytest.mark.parametrize("gravity, theta", [(0.0, 0.0), (9.81, -np.pi / 2)])
def test_linearized_frequency_matches_simulated_free_vibration(gravity, theta):
    """A small free vibration along the first flexible eigenvector of linearize() (about the held
    equilibrium, holding torque applied) oscillates at its frequency (zero crossings over ~10 periods)."""
    link = FlexibleLink(LinkParams(gravity=gravity, n_modes=3, hub_inertia=0.05))
    lin = link.linearize(theta)
    lam, vec = np.linalg.eig(lin.A)
    k = np.argmin(np.abs(lam - 1j * lin.frequencies[0]))
    x0 = lin.x_eq + 1e-5 * np.real(vec[:, k]) / np.max(np.abs(vec[:, k]))
    traj = link.simulate(lambda t: lin.torque_eq, 1.2, 1e-3, x0=x0)
    assert _frequency(traj.t, traj.tip_deflection - link.model.tip @ lin.x_eq[1 : link.n + 1]) == pytest.approx(
        lin.frequencies[0], rel=2e-4
    )


@pytest.mark.parametrize("stiffening", [True, False])
def test_spinning_link_frequency_with_and_without_geometric_stiffening(stiffening):
    """Link spinning at Ω (gravity off, hub inertia large so Ω stays constant). In-plane bending of a
    rotating cantilever: ω² = ω0² + (α1 − 1)Ω² with the Southwell coefficient α1 = 1.193 (uniform beam,
    zero hub radius) when the centrifugal stiffening is modelled; without it, ω² = ω0² − Ω²: the known
    spurious softening of this model class."""
    omega_spin = 20.0
    p = LinkParams(gravity=0.0, hub_inertia=1e4, n_modes=4, geometric_stiffening=stiffening)
    link = FlexibleLink(p)
    w0 = link.natural_frequencies[0]
    x0 = np.zeros(2 + 2 * link.n)
    x0[1], x0[link.n + 1] = 1e-4, omega_spin
    traj = link.simulate(np.zeros(1500), 1.5, 1e-3, x0=x0)
    measured = _frequency(traj.t, traj.tip_deflection)
    rest = FlexibleLink(p.replace(geometric_stiffening=False))
    x0[link.n + 1] = 0.0
    at_rest = _frequency(traj.t, rest.simulate(np.zeros(1500), 1.5, 1e-3, x0=x0).tip_deflection)
    assert at_rest == pytest.approx(w0, rel=1e-3)
    alpha = 1.193 if stiffening else 0.0
    assert measured == pytest.approx(np.sqrt(w0**2 + (alpha - 1) * omega_spin**2), rel=5e-3)
    assert (measured > at_rest) == stiffening


@pytest.mark.parametrize("n_modes", [2, 3])
def test_step_is_classical_rk4_of_the_derivative(n_modes):
    """core.step (the written-out two-mode kernel, or the general one) is the classical RK4 scheme
    applied to core.derivative (the general right-hand side), stage by stage."""
    fam = LinkFamily(LinkParams(n_modes=n_modes, damping_ratio=0.05, payload_mass=0.1))
    rows = fam.rows([0.1, 0.3], [0.1, 0.4], [0.05, 0.01])
    rng = np.random.default_rng(3)
    S = 2 + 2 * n_modes
    x = rng.normal(0, 0.05, (2, S)) + np.array([0.4] + [0.0] * (S - 1))
    x[:, n_modes + 1] = [3.0, -2.0]
    tau, h = np.array([12.0, -30.0]), 1e-3
    ref = x.copy()
    for _ in range(5):
        k1 = core.derivative(ref, tau, rows)
        k2 = core.derivative(ref + 0.5 * h * k1, tau, rows)
        k3 = core.derivative(ref + 0.5 * h * k2, tau, rows)
        k4 = core.derivative(ref + h * k3, tau, rows)
        ref = ref + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(core.step(x, tau, 5 * h, 5, rows), ref, rtol=1e-12, atol=1e-14)
