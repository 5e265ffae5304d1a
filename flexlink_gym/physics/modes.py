"""Assumed mode shapes of a beam clamped at the hub.

Both families share the shape

    φ(x) = cosh βx − cos βx − σ (sinh βx − sin βx),   σ = (cosh λ + cos λ) / (sinh λ + sin λ),

with λ = βL, which satisfies w(0) = w'(0) = 0 and zero bending moment at the tip. They differ in
the shear condition at the tip, hence in λ:

- clamped-free:  1 + cos λ cosh λ = 0
- clamped-mass:  1 + cos λ cosh λ + μ λ (cos λ sinh λ − sin λ cosh λ) = 0,  μ = m_p / (ρAL)

Shapes are normalised so that ∫₀ᴸ φ² dx = L (for clamped-free this gives φ(L) = ±2).
The exponentials are evaluated in a cancellation-free form, so the shapes stay accurate to
machine precision for every mode this package uses.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq


def characteristic(lam: np.ndarray, mass_ratio: float = 0.0) -> np.ndarray:
    """Frequency equation divided by cosh λ: sech λ + cos λ + μλ(cos λ tanh λ − sin λ)."""
    lam = np.asarray(lam, dtype=float)
    return 1.0 / np.cosh(lam) + np.cos(lam) + mass_ratio * lam * (np.cos(lam) * np.tanh(lam) - np.sin(lam))


def eigenvalue_roots(n: int, mass_ratio: float = 0.0) -> np.ndarray:
    """The first n positive roots λ_i = β_i L of the frequency equation, found numerically."""
    if mass_ratio < 0:
        raise ValueError(f"mass_ratio={mass_ratio!r} is invalid: expected >= 0")
    grid = np.linspace(1e-9, (n + 1) * np.pi, 400 * (n + 1))
    f = characteristic(grid, mass_ratio)
    roots = []
    for k in np.flatnonzero(np.sign(f[:-1]) * np.sign(f[1:]) < 0):
        roots.append(brentq(characteristic, grid[k], grid[k + 1], args=(mass_ratio,), xtol=1e-15, rtol=1e-15))
        if len(roots) == n:
            break
    if len(roots) < n:  # pragma: no cover - the scan always brackets n roots
        raise RuntimeError(f"found only {len(roots)} of {n} roots")
    return np.array(roots)


def _one_minus_sigma(lam: np.ndarray) -> np.ndarray:
    """1 − σ without cancellation: (sin λ − cos λ − e^{−λ}) / (sinh λ + sin λ)."""
    return (np.sin(lam) - np.cos(lam) - np.exp(-lam)) / (np.sinh(lam) + np.sin(lam))


def shapes(x: np.ndarray, lam: np.ndarray, length: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unnormalised φ, φ', φ'' at points x for roots lam: each (len(x), len(lam))."""
    x = np.asarray(x, dtype=float)[:, None]
    lam = np.asarray(lam, dtype=float)[None, :]
    beta = lam / length
    z = beta * x
    oms = _one_minus_sigma(lam)
    ops = 2.0 - oms  # 1 + σ
    # cosh z − σ sinh z = (1−σ)/2 eᶻ + (1+σ)/2 e⁻ᶻ ;  sinh z − σ cosh z = (1−σ)/2 eᶻ − (1+σ)/2 e⁻ᶻ
    ep, em = 0.5 * oms * np.exp(z), 0.5 * ops * np.exp(-z)
    sigma = 1.0 - oms
    c, s = np.cos(z), np.sin(z)
    phi = (ep + em) - c + sigma * s
    dphi = beta * ((ep - em) + s + sigma * c)
    ddphi = beta**2 * ((ep + em) + c - sigma * s)
    return phi, dphi, ddphi


def gauss_points(a: float, b: float, panels: int = 16, order: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Composite Gauss-Legendre nodes and weights on [a, b]."""
    xg, wg = np.polynomial.legendre.leggauss(order)
    edges = np.linspace(a, b, panels + 1)
    half = 0.5 * np.diff(edges)
    mid = 0.5 * (edges[:-1] + edges[1:])
    x = (mid[:, None] + half[:, None] * xg[None, :]).ravel()
    w = (half[:, None] * wg[None, :]).ravel()
    return x, w


class AssumedModes:
    """Normalised clamped-free or clamped-mass shapes φ_i with ∫₀ᴸ φ_i² dx = L."""

    def __init__(self, n_modes: int, length: float, mass_ratio: float = 0.0):
        self.length = float(length)
        self.mass_ratio = float(mass_ratio)
        self.roots = eigenvalue_roots(n_modes, mass_ratio)  # λ_i = β_i L
        xq, wq = gauss_points(0.0, self.length)
        phi, _, _ = shapes(xq, self.roots, self.length)
        self.scale = np.sqrt(self.length / (wq @ phi**2))

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """φ, φ', φ'' at x: each (len(x), n_modes)."""
        return tuple(v * self.scale for v in shapes(np.atleast_1d(x), self.roots, self.length))
