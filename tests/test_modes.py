"""Mode shapes, frequencies and modal integrals against Euler-Bernoulli closed forms."""

import numpy as np
import pytest

from flexlink_gym import FiniteElementLink, FlexibleLink, LinkParams
from flexlink_gym.physics.modes import AssumedModes, characteristic, eigenvalue_roots, gauss_points
from flexlink_gym.validation import free_hub_frequency

# Tabulated clamped-free roots of 1 + cos λ cosh λ = 0 (Blevins, Formulas for Natural Frequency, Table 8-1)
CLAMPED_FREE = [1.87510407, 4.69409113, 7.85475744, 10.99554073, 14.13716839]


def test_clamped_free_roots_match_tables_and_asymptote():
    lam = eigenvalue_roots(8)
    np.testing.assert_allclose(lam[:5], CLAMPED_FREE, atol=2e-8)
    # λ_i → (2i − 1)π/2 with an error ~ 2 e^{−λ}
    i = np.arange(1, 9)
    assert np.all(np.abs(lam[3:] - (2 * i[3:] - 1) * np.pi / 2) < 3 * np.exp(-lam[3:]))
    assert np.max(np.abs(1 + np.cos(lam) * np.cosh(lam)) / np.cosh(lam)) < 1e-13


@pytest.mark.parametrize("mu", [0.1, 0.5, 1.0, 5.0])
def test_clamped_mass_roots_solve_the_frequency_equation(mu):
    lam = eigenvalue_roots(4, mu)
    full = 1 + np.cos(lam) * np.cosh(lam) + mu * lam * (np.cos(lam) * np.sinh(lam) - np.sin(lam) * np.cosh(lam))
    assert np.max(np.abs(full / np.cosh(lam))) < 1e-12
    assert np.all(np.diff(lam) > 0) and np.all(lam < CLAMPED_FREE[:4])  # a tip mass lowers every root
    # one root per sign change: the scan cannot skip a root between two found ones
    grid = np.linspace(1e-6, lam[-1] + 1e-9, 20000)
    assert np.count_nonzero(np.diff(np.sign(characteristic(grid, mu)))) == 4


def test_clamped_mass_first_root_tabulated():
    # μ = 1: λ1 = 1.24792 (Blevins Table 8-8, cantilever with tip mass equal to the beam mass)
    assert eigenvalue_roots(1, 1.0)[0] == pytest.approx(1.24792, abs=2e-5)


def test_natural_frequencies_closed_form():
    p = LinkParams(n_modes=5)
    link = FlexibleLink(p)
    scale = np.sqrt(p.flexural_rigidity / (p.mass_per_length * p.length**4))
    np.testing.assert_allclose(link.natural_frequencies, np.array(CLAMPED_FREE) ** 2 * scale, rtol=1e-8)
    assert link.natural_frequencies[0] / (2 * np.pi) == pytest.approx(4.498, abs=1e-3)  # the paper's 4.50 Hz


def test_modal_integrals_closed_forms_all_eight_modes():
    L = 0.762
    modes = AssumedModes(8, L)
    x, w = gauss_points(0.0, L)
    phi, dphi, ddphi = modes(x)
    lam = modes.roots
    beta = lam / L
    sigma = (np.cosh(lam) + np.cos(lam)) / (np.sinh(lam) + np.sin(lam))
    # ∫φ_iφ_j = L δ_ij ; ∫φ_i''φ_j'' = β_i⁴ L δ_ij
    np.testing.assert_allclose((phi.T * w) @ phi, L * np.eye(8), atol=1e-12)
    np.testing.assert_allclose((ddphi.T * w) @ ddphi / beta**4, L * np.eye(8), atol=1e-10)
    # ∫xφ_i = 2L²/λ_i² ; ∫φ_i = 2σ_i/β_i ; φ_i(L) = 2(−1)^{i+1}
    np.testing.assert_allclose((x * w) @ phi, 2 * L**2 / lam**2, rtol=1e-11)
    np.testing.assert_allclose(w @ phi, 2 * sigma / beta, rtol=1e-11)
    tip, tip_slope, tip_curv = (v[0] for v in modes(np.array([L])))
    np.testing.assert_allclose(tip, 2 * (-1.0) ** np.arange(8), atol=1e-11)
    # boundary conditions: w(0) = w'(0) = 0, w''(L) = 0
    root = modes(np.array([0.0]))
    assert np.max(np.abs(root[0])) < 1e-12 and np.max(np.abs(root[1])) < 1e-12
    assert np.max(np.abs(tip_curv / beta**2)) < 1e-10


def test_model_matrices_from_modal_integrals():
    p = LinkParams(payload_mass=0.3, n_modes=3)
    link = FlexibleLink(p)
    m, rhoA, L = link.model, p.mass_per_length, p.length
    tip = 2 * (-1.0) ** np.arange(3)
    lam = link.modes.roots
    np.testing.assert_allclose(m.M, rhoA * L * np.eye(3) + 0.3 * np.outer(tip, tip), atol=1e-12)
    np.testing.assert_allclose(m.K, p.flexural_rigidity * np.diag((lam / L) ** 4) * L, rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(m.c, rhoA * 2 * L**2 / lam**2 + 0.3 * L * tip, rtol=1e-11)


@pytest.mark.parametrize("mu", [0.2, 1.0])
def test_clamped_mass_shapes_are_eigenfunctions_with_payload(mu):
    """With clamped-mass shapes, M (payload included) is diagonal and K/M gives the exact frequencies,
    which the converged FE model (40 elements) reproduces."""
    p0 = LinkParams()
    p = LinkParams(payload_mass=mu * p0.link_mass, n_modes=3, mode_shapes="clamped-mass")
    link = FlexibleLink(p)
    M = link.model.M
    assert np.max(np.abs(M - np.diag(np.diag(M)))) < 1e-10 * np.max(np.diag(M))
    exact = eigenvalue_roots(3, mu) ** 2 * np.sqrt(p.flexural_rigidity / (p.mass_per_length * p.length**4))
    np.testing.assert_allclose(link.natural_frequencies, exact, rtol=1e-9)
    fe = FiniteElementLink(p, n_elements=40)
    np.testing.assert_allclose(fe.natural_frequencies[:3], exact, rtol=1e-5)


def test_free_hub_frequency_is_above_clamped_and_matches_continuum():
    """Torque-driven (free) hub: the first flexible frequency of the whole system lies well above the
    clamped-free 4.50 Hz. Reference: the continuum hub-beam frequency equation
    (`validation.free_hub_frequency`), to which the 6-mode model and the 20-element FE model converge."""
    p = LinkParams(gravity=0.0, n_modes=6)
    exact = free_hub_frequency(p)
    link = FlexibleLink(p)
    free = link.linearize(0.0).frequencies
    assert free[0] > 1.8 * link.natural_frequencies[0]
    assert free[0] == pytest.approx(exact, rel=1e-6)  # measured 2.4e-8
    fe_free = FiniteElementLink(p, n_elements=20).linearize(0.0).frequencies
    assert fe_free[0] == pytest.approx(exact, rel=1e-6)  # measured 6.5e-8
    np.testing.assert_allclose(free[:3], fe_free[:3], rtol=1e-3)
    # two modes (the paper's model): within 1e-4 of the continuum for the first frequency (measured 3.6e-5)
    two = FlexibleLink(p.replace(n_modes=2)).linearize(0.0).frequencies[0]
    assert two == pytest.approx(exact, rel=1e-4)
    assert exact / (2 * np.pi) == pytest.approx(8.407, abs=1e-3)
    # limits of the frequency equation: a huge hub clamps the beam, a tiny one pins it (λ = 3.9266)
    assert free_hub_frequency(p.replace(hub_inertia=1e6)) == pytest.approx(link.natural_frequencies[0], rel=1e-6)
    assert free_hub_frequency(p.replace(hub_inertia=1e-9)) == pytest.approx(
        3.92660231**2 * np.sqrt(p.flexural_rigidity / (p.mass_per_length * p.length**4)), rel=1e-6)
