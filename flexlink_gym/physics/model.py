"""The discretised link: mass, stiffness, coupling and gravity coefficients of the Lagrangian.

Any Ritz basis w(x, t) = Σ_j ψ_j(x) q_j(t) of a beam clamped at the hub (assumed modes or
Hermite finite elements) gives the same equations of motion, with generalised coordinates
q = [θ, q_1..q_n]:

    T = ½ (J0 + qᵀM_c q) θ̇² + θ̇ cᵀq̇ + ½ q̇ᵀM q̇
    V = ½ qᵀK q + G sin θ + g cos θ γᵀq

    (J0 + qᵀM_c q) θ̈ + cᵀq̈ + 2θ̇ qᵀM_c q̇ + G cos θ − g sin θ γᵀq = τ
    c θ̈ + M q̈ + C q̇ + (K − θ̇² M_c) q + g cos θ γ = 0

with (ρA per unit length, m_p and J_p the tip payload's mass and rotary inertia)

    J0  = I_r + ρAL³/3 + m_p L² + J_p                      [kg·m²]
    M   = ρA∫ψψᵀ + m_p ψ(L)ψ(L)ᵀ + J_p ψ'(L)ψ'(L)ᵀ          [kg]
    M_t = ρA∫ψψᵀ + m_p ψ(L)ψ(L)ᵀ   (translational part)
    K_g = ∫[ρA(L² − x²)/2 + m_p L] ψ'ψ'ᵀ dx  (centrifugal axial force per θ̇²)
    M_c = M_t − K_g with geometric stiffening, else M_t
    c   = ρA∫xψ + m_p L ψ(L) + J_p ψ'(L)                    [kg·m]
    γ   = ρA∫ψ + m_p ψ(L)                                   [kg]
    K   = EI∫ψ''ψ''ᵀ                                        [N/m]
    G   = g(ρAL²/2 + m_p L)                                 [N·m]
    C   = M Φ diag(2ξω) Φᵀ M, Φ the M-orthonormal eigenvectors of (K, M)

Geometric stiffening enters as the kinetic energy lost to foreshortening, −½θ̇² qᵀK_g q, so the
model stays conservative: dE/dt = τθ̇ − q̇ᵀCq̇ holds with or without it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .params import LinkParams

Basis = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class LinkModel:
    """Coefficients of the equations of motion for one parameter set (see module docstring)."""

    params: LinkParams
    basis: Basis  # x [m] -> (ψ, ψ', ψ''), each (len(x), n)
    J0: float
    M: np.ndarray  # (n, n)
    M_c: np.ndarray  # (n, n)
    K: np.ndarray  # (n, n)
    C: np.ndarray  # (n, n)
    c: np.ndarray  # (n,)
    gamma: np.ndarray  # (n,)
    G: float
    g: float
    tip: np.ndarray  # ψ(L), (n,): tip deflection = tip·q
    tip_slope: np.ndarray  # ψ'(L), (n,)
    clamped_frequencies: np.ndarray  # sqrt(eig(K, M)) [rad/s], ascending
    clamped_shapes: np.ndarray  # Φ, M-orthonormal eigenvectors, (n, n)

    @property
    def n(self) -> int:
        return self.K.shape[0]

    @property
    def static_coordinates(self) -> np.ndarray:
        """q_s at θ = 0 with the hub held: −g K⁻¹γ; at angle θ the sag is cos θ · q_s [m]."""
        return -self.g * np.linalg.solve(self.K, self.gamma)


def build_link_model(
    params: LinkParams, basis: Basis, xq: np.ndarray, wq: np.ndarray, damping_ratios: np.ndarray
) -> LinkModel:
    """Assemble LinkModel from a basis by quadrature (xq, wq exact for the basis products)."""
    p = params
    L, rhoA, mp, Jp, g = p.length, p.mass_per_length, p.payload_mass, p.payload_inertia, p.gravity
    psi, dpsi, ddpsi = basis(xq)
    psiL, dpsiL, _ = (v[0] for v in basis(np.array([L])))
    M_t = rhoA * (psi.T * wq) @ psi + mp * np.outer(psiL, psiL)
    M = M_t + Jp * np.outer(dpsiL, dpsiL)
    K = p.flexural_rigidity * (ddpsi.T * wq) @ ddpsi
    axial = rhoA * (L**2 - xq**2) / 2 + mp * L  # tension per θ̇² [N·s²]
    K_g = (dpsi.T * (wq * axial)) @ dpsi
    M_c = M_t - K_g if p.geometric_stiffening else M_t
    c = rhoA * (xq * wq) @ psi + mp * L * psiL + Jp * dpsiL
    gamma = rhoA * wq @ psi + mp * psiL
    M, M_c, K = (0.5 * (A + A.T) for A in (M, M_c, K))
    C, omega, Phi = (v[0] for v in modal_damping(K[None], M[None], np.asarray(damping_ratios)[None]))
    return LinkModel(
        params=p, basis=basis, J0=p.rigid_inertia, M=M, M_c=M_c, K=K, C=C, c=c, gamma=gamma,
        G=p.gravity_moment, g=g, tip=psiL, tip_slope=dpsiL, clamped_frequencies=omega, clamped_shapes=Phi,
    )


def modal_damping(K: np.ndarray, M: np.ndarray, xi: np.ndarray):
    """C = M Φ diag(2ξω) Φᵀ M for stacks K, M (B, n, n) and ratios xi (B, n).

    Φ are the M-orthonormal eigenvectors of (K, M) and ω their frequencies [rad/s].
    Returns C (B, n, n), ω (B, n) ascending and Φ (B, n, n).
    """
    chol = np.linalg.cholesky(M)
    chol_inv = np.linalg.inv(chol)
    omega2, V = np.linalg.eigh(chol_inv @ K @ np.swapaxes(chol_inv, -1, -2))
    Phi = np.swapaxes(chol_inv, -1, -2) @ V
    omega = np.sqrt(np.maximum(omega2, 0.0))
    MPhi = M @ Phi
    C = (MPhi * (2.0 * xi * omega)[:, None, :]) @ np.swapaxes(MPhi, -1, -2)
    return 0.5 * (C + np.swapaxes(C, -1, -2)), omega, Phi
