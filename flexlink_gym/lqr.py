"""The LQR about the target: the classical closed-loop baseline of FlexLink-v0.

u = τ_eq − K (x − x_eq), clipped to ±max_torque, about rest in static equilibrium at the target
with the holding torque τ_eq; K from the continuous Riccati equation of the link linearised
there (`FlexibleLink.linearize`), with the Bryson-style weights of `LQRWeights`; or, with
`sample_time`, from the discrete Riccati equation of its zero-order-hold discretisation
(`zero_order_hold`, `discrete_lqr_gain`), the design the payload controllers use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm, solve_continuous_are, solve_discrete_are

from .defaults import MAX_TORQUE
from .physics.checks import check_real
from .physics.link import FlexibleLink
from .physics.params import LinkParams


@dataclass(frozen=True)
class LQRWeights:
    """Quadratic cost ∫ (zᵀ W z + r (τ − τ_eq)²) dt over physical outputs z (Bryson-style scales).

    z = [θ − θf, v_t − v_s, θ̇, v̇_t] (hub angle error [rad], tip vibration [m], hub rate [rad/s],
    tip elastic velocity [m/s]), each divided by its scale below; r = 1/torque_scale². A small
    `regularisation` on every state keeps Q positive definite.

    The defaults (Bryson's rule on what is acceptable on the paper move) give, for the default
    link at 0.5 rad, K_θ ≈ 178 N·m/rad: the 0.5 rad step asks for ≈ 89 N·m at first and saturates
    at 50 N·m for the first two 5 ms control steps only; closed-loop max Re(eig) ≈ −5.9 1/s, and
    the gain stays stable when applied through the env's 5 ms zero-order hold (spectral radius
    ≈ 0.962). Much heavier weights are not usable at 5 ms: rate_scale = tip_rate_scale = 1 gives a
    continuous-time gain whose closed loop through the 5 ms hold is unstable (spectral radius ≈ 2.4):
    a continuous design must keep its bandwidth well below the 200 Hz control rate.
    """

    angle_scale: float = 0.3  # [rad]
    tip_scale: float = 0.05  # [m]
    rate_scale: float = 3.0  # [rad/s]
    tip_rate_scale: float = 3.0  # [m/s]
    torque_scale: float = MAX_TORQUE  # [N·m]
    regularisation: float = 1e-6


def zero_order_hold(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(Ad, Bd) of ẋ = Ax + Bu with u held over dt [s]: x_{k+1} = Ad x_k + Bd u_k."""
    S, m = A.shape[0], B.shape[1]
    E = expm(np.block([[A, B], [np.zeros((m, S + m))]]) * dt)
    return E[:S, :S], E[:S, S:]


def discrete_lqr_gain(Ad: np.ndarray, Bd: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """K (m, S) minimising Σ x_kᵀQx_k + u_kᵀRu_k for x_{k+1} = Ad x_k + Bd u_k, u_k = −K x_k."""
    P = solve_discrete_are(Ad, Bd, Q, R)
    return np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)


class LQRController:
    """u = τ_eq − K (x − x_eq), clipped to ±max_torque, about rest at `target` (held, static sag).

    K solves the continuous algebraic Riccati equation of `FlexibleLink(params).linearize(target)`
    with `LQRWeights` (state weight `Q` (S, S), torque weight `R` (1, 1)). `margin` = −max Re(eig(A − BK)) [1/s] is its stability margin;
    `discrete_spectral_radius(dt)` checks it under a zero-order hold of dt.

    With `sample_time` [s] (e.g. the env's control_dt) the gain is designed for the sampled plant
    instead: the discrete Riccati equation of the link's zero-order-hold discretisation with the
    weights Q·dt, R·dt (the continuous cost integrated over each held step). That gain is stable
    through the hold by construction, so it admits weights that the continuous design cannot
    use at 5 ms (see `LQRWeights`); `margin` is still that of the continuous closed loop.
    """

    def __init__(self, params: LinkParams | None, target: float, weights: LQRWeights = LQRWeights(),
                 max_torque: float | None = MAX_TORQUE, sample_time: float | None = None):
        params = LinkParams.coerce(params)
        check_real("target", target, unit="rad")
        check_real("max_torque", max_torque, 0.0, low_open=True, unit="N·m", optional=True)
        self.params, self.target, self.weights, self.max_torque = params, float(target), weights, max_torque
        link = FlexibleLink(params)
        lin = link.linearize(self.target)
        n = link.n
        S = 2 + 2 * n
        tip = link.model.tip
        rows = np.zeros((4, S))
        rows[0, 0] = 1.0 / weights.angle_scale
        rows[1, 1:n + 1] = tip / weights.tip_scale
        rows[2, n + 1] = 1.0 / weights.rate_scale
        rows[3, n + 2:] = tip / weights.tip_rate_scale
        Q = rows.T @ rows + weights.regularisation * np.eye(S)
        R = np.array([[1.0 / weights.torque_scale**2]])
        self.Q, self.R = Q, R  # (S, S), (1, 1): the weights the gain minimises (LQI augments them)
        check_real("sample_time", sample_time, 0.0, low_open=True, unit="s", optional=True)
        self.linearization, self.sample_time = lin, sample_time
        if sample_time is None:
            P = solve_continuous_are(lin.A, lin.B, Q, R)
            self.K = np.linalg.solve(R, lin.B.T @ P)  # (1, S)
        else:
            self.K = discrete_lqr_gain(*zero_order_hold(lin.A, lin.B, sample_time), Q * sample_time, R * sample_time)
        self.x_eq, self.torque_eq = lin.x_eq, lin.torque_eq
        self.closed_loop_eigenvalues = np.linalg.eigvals(lin.A - lin.B @ self.K)
        self.margin = float(-np.max(self.closed_loop_eigenvalues.real))

    def discrete_spectral_radius(self, dt: float) -> float:
        """max |eig| of the closed loop with the gain applied through a zero-order hold of dt [s]."""
        Ad, Bd = zero_order_hold(self.linearization.A, self.linearization.B, dt)
        return float(np.max(np.abs(np.linalg.eigvals(Ad - Bd @ self.K))))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Torque [N·m] for states x (S,) or (B, S): a float array of shape () or (B,)."""
        x = np.asarray(x, dtype=float)
        u = self.torque_eq - (x - self.x_eq) @ self.K[0]
        if self.max_torque is not None:
            u = np.clip(u, -self.max_torque, self.max_torque)
        return u
