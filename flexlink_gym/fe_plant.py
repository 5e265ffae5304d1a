"""The finite-element plant seen through the assumed modes: what a FlexLink-v0 controller observes
when the true plant is `FiniteElementLink`.

    >>> from flexlink_gym import FiniteElementLink, FlexibleLink, LinkParams
    >>> from flexlink_gym.fe_plant import ModalProjection
    >>> params = LinkParams()
    >>> fe = FiniteElementLink(params, n_elements=10)
    >>> projection = ModalProjection(FlexibleLink(params), fe)
    >>> x_modal = projection.state(fe.static_state(0.3))   # [θ, a, θ̇, ȧ] (2+2n,)
"""

from __future__ import annotations

import numpy as np

from .physics import FiniteElementLink, FlexibleLink
from .physics.modes import gauss_points


class ModalProjection:
    """Assumed-mode coordinates of an FE deflection: the mass-weighted least-squares fit.

    a = argmin ∫ ρA (w_FE − Σ φ_i a_i)² dx + m_p (w_FE(L) − Σ φ_i(L) a_i)²
      = M⁻¹ M_x q,   M = ρA∫φφᵀ + m_p φ(L)φ(L)ᵀ,   M_x = ρA∫φ ψᵀ + m_p φ(L)ψ(L)ᵀ

    with φ the assumed modes of `FlexibleLink(params)` and ψ the FE shape functions (nodal
    deflections and slopes q). It is the kinetic-energy-weighted projection of the elastic
    deflection, exact when w_FE lies in the span of the modes; ȧ = P q̇ likewise.
    """

    def __init__(self, modal: FlexibleLink, fe: FiniteElementLink):
        p = modal.params
        xq, wq = gauss_points(0.0, p.length, panels=max(fe.n_elements, 8), order=8)
        phi = modal.model.basis(xq)[0]
        psi = fe.model.basis(xq)[0]
        phiL = modal.model.basis(np.array([p.length]))[0][0]
        psiL = fe.model.basis(np.array([p.length]))[0][0]
        rhoA, mp = p.mass_per_length, p.payload_mass
        M = rhoA * (phi.T * wq) @ phi + mp * np.outer(phiL, phiL)
        Mx = rhoA * (phi.T * wq) @ psi + mp * np.outer(phiL, psiL)
        self.matrix = np.linalg.solve(M, Mx)  # P: (n_modes, n_fe)
        self.n_modes, self.n_fe = modal.n, fe.n

    def state(self, x_fe: np.ndarray) -> np.ndarray:
        """FE state [θ, q, θ̇, q̇] (2+2N,) -> modal state [θ, a, θ̇, ȧ] (2+2n,)."""
        N = self.n_fe
        return np.concatenate([[x_fe[0]], self.matrix @ x_fe[1 : N + 1], [x_fe[N + 1]], self.matrix @ x_fe[N + 2 :]])
