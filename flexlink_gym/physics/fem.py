"""Finite-element reference model: Hermite cubic Euler-Bernoulli elements clamped at the hub.

The elastic coordinates are the nodal deflections and slopes [w_1, w'_1, .., w_N, w'_N] of nodes
1..N (node 0 is clamped). The Lagrangian is the assumed-modes one (see `model`), with the Hermite
shape functions as the Ritz basis, so the same batched core integrates it. Modal damping ξ acts on
the clamped eigenmodes of (K, M); modes beyond the given ratios take the last one.

RK4 on an FE model is limited by its highest frequency, so `simulate` chooses substeps with
ω_max·h ≤ 2 (stability with margin: the stability bound is 2.83); the low modes that matter are
then integrated far more accurately than the basis represents them.
"""

from __future__ import annotations

import numpy as np

from .checks import check_integer
from .link import LinkSimulator
from .model import build_link_model
from .modes import gauss_points
from .params import LinkParams


class HermiteBasis:
    """Global Hermite cubic shape functions of N equal elements on [0, L], clamped at x = 0."""

    def __init__(self, n_elements: int, length: float):
        self.n_elements, self.length = n_elements, float(length)
        self.h = self.length / n_elements

    def __call__(self, x: np.ndarray):
        x = np.atleast_1d(np.asarray(x, dtype=float))
        N, h = self.n_elements, self.h
        e = np.clip(np.floor(x / h).astype(int), 0, N - 1)
        s = x / h - e  # local coordinate in [0, 1]
        H = np.stack([1 - 3 * s**2 + 2 * s**3, h * (s - 2 * s**2 + s**3), 3 * s**2 - 2 * s**3, h * (s**3 - s**2)], 1)
        dH = np.stack([(-6 * s + 6 * s**2) / h, 1 - 4 * s + 3 * s**2, (6 * s - 6 * s**2) / h, 3 * s**2 - 2 * s], 1)
        ddH = np.stack([(-6 + 12 * s) / h**2, (-4 + 6 * s) / h, (6 - 12 * s) / h**2, (6 * s - 2) / h], 1)
        out = [np.zeros((x.size, 2 * N + 2)) for _ in range(3)]
        rows = np.arange(x.size)[:, None]
        cols = 2 * e[:, None] + np.arange(4)[None, :]
        for full, local in zip(out, (H, dH, ddH)):
            full[rows, cols] = local
        return tuple(v[:, 2:] for v in out)  # drop the clamped node's w and w'


class FiniteElementLink(LinkSimulator):
    """The flexible link discretised by `n_elements` Hermite beam elements (2·n_elements dofs)."""

    max_omega_h = 2.0

    def __init__(self, params: LinkParams | dict | None = None, n_elements: int = 10):
        params = LinkParams.coerce(params)
        self.n_elements = check_integer("n_elements", n_elements, 1, 200)
        basis = HermiteBasis(self.n_elements, params.length)
        xq, wq = gauss_points(0.0, params.length, panels=self.n_elements, order=6)
        model = build_link_model(params, basis, xq, wq, params.damping_ratios(2 * self.n_elements))
        super().__init__(model)
