"""Classical feedback for a link that carries a payload the controller is not told about.

Three laws about rest at the target, all numpy, all batched over rows (sub-envs), each a pure
`torque(x, memory) -> (τ, memory)` on states x (B, 2+2n) = [θ, a, θ̇, ȧ] with a per-row memory
(B, memory_size) that `initial_memory(B)` starts (an episode start) and the caller threads:

- `LQIController`: the LQR of `flexlink_gym.lqr` with an integral of the angle error, designed on
  the nominal link: augmented-state LQR on `FlexibleLink(params).linearize(target)` sampled at
  control_dt, z_{k+1} = z_k + (θ_k − θf)·control_dt, weight 1/integral_scale² on z. Anti-windup by conditional integration: z is frozen
  while |θ − θf| ≥ integral_band (the large-signal part of the move) and while the torque is
  saturated in the direction the integration would push it. An unknown payload's extra gravity
  torque is a constant load about the target: the integral removes its angle offset.
- `AdaptiveLQRController`: the payload mass m̂ estimated online by `PayloadEstimator` (recursive
  least squares on the hub's angular-momentum balance), then the LQR gain K(m̂), the equilibrium
  x_eq(m̂) and the holding torque τ_eq(m̂) interpolated linearly from LQR designs precomputed on
  a grid of payload masses (`RLSSettings.grid_ratios` × the link's mass).
- The oracle is `flexlink_gym.lqr.LQRController(true_params, target, PAYLOAD_LQR_WEIGHTS,
  sample_time=control_dt)`: the same design on the true plant. It knows the payload.

`feedback(controller, ...)` turns any of them into the controller(k, x) of
`LinkSimulator.rollout` (memory reset at k = 0). `agents.baselines` wraps them as SB3-style
`predict()` policies on the raw FlexLink-v0 observation, and `agents.payload_report` tunes them
and prints their table.

**Why the momentum balance.** The hub equation (J0 + qᵀM_c q)θ̈ + cᵀq̈ + 2θ̇qᵀM_c q̇ + G cosθ −
g sinθ γᵀq = τ is dH/dt + gravity = τ with H = (J0 + qᵀM_c q)θ̇ + cᵀq̇, because M_c is symmetric.
Averaged over one control step, with τ held (zero-order hold), it reads exactly

    (H(x_{k+1}) − H(x_k))/dt + ⟨G cos θ − g sin θ γᵀq⟩ = τ_k

with only the gravity average ⟨·⟩ approximated (trapezoid over the step). Every coefficient
(J0, M_c, c, G, γ) is affine in the payload mass m_p for the clamped-free shapes, and the modal
damping C does not enter the hub equation, so y_k = τ_k − [ΔH + ⟨g⟩]_{m_p=0} = m_p · [ΔH + ⟨g⟩]' is
a scalar linear regression that needs no acceleration and no knowledge of the damping. The
derivative ' is taken as the difference of the model at m_p = 1 kg and at m_p = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .defaults import CONTROL_DT, MAX_TORQUE
from .lqr import LQRController, LQRWeights, discrete_lqr_gain, zero_order_hold
from .physics.checks import check_integer, check_real
from .physics.link import FlexibleLink
from .physics.params import LinkParams


#: LQR weights of lqi, adaptive_lqr and oracle_lqr (designed at control_dt), from the tuning of
#: `agents.payload_report --tune`: the lowest mean settling time over the tuning set (payload
#: ratios 0.1, 0.25, 0.4 × ξ 0, 0.02 × the paper and large_up moves, oracle design) among the
#: stable grid points with torque variation ≤ 300 N·m, ties within 5 ms to the smoother. Heavier than `LQRWeights()`: a design at the
#: 5 ms sample time may be (the continuous one is unstable through the hold there).
PAYLOAD_LQR_WEIGHTS = LQRWeights(angle_scale=0.2, tip_scale=0.05, rate_scale=1.5, tip_rate_scale=1.0)
#: LQR weights of lqi, tuned with its integral (same grid, nominal design, same score): a softer
#: angle weight than the oracle's, so that the loop tolerates the payload it does not know.
LQI_WEIGHTS = LQRWeights(angle_scale=0.3, tip_scale=0.05, rate_scale=1.5, tip_rate_scale=3.0)


@dataclass(frozen=True)
class LQISettings:
    """The integral action of `LQIController` (defaults: `agents.payload_report --tune`)."""

    integral_scale: float = 0.05  # [rad·s] Bryson scale of z = ∫(θ − θf) dt: weight 1/integral_scale²
    integral_band: float = 0.1  # [rad] z integrates only while |θ − θf| < integral_band

    def __post_init__(self):
        check_real("integral_scale", self.integral_scale, 0.0, low_open=True, unit="rad·s")
        check_real("integral_band", self.integral_band, 0.0, low_open=True, unit="rad")


@dataclass(frozen=True)
class RLSSettings:
    """The payload estimator and gain schedule of `AdaptiveLQRController` (defaults: `--tune`)."""

    forgetting: float = 0.98  # λ of the recursive least squares, in (0, 1]: memory ≈ control_dt/(1 − λ) = 0.25 s
    initial_std: float = 0.5  # [kg] prior standard deviation of m̂ about the nominal payload
    max_payload_ratio: float = 0.6  # m̂ is kept in [0, max_payload_ratio · link mass]: the grid's span
    grid_points: int = 13  # LQR designs on an even grid of payload masses over that span

    def __post_init__(self):
        check_real("forgetting", self.forgetting, 0.0, 1.0, low_open=True)
        check_real("initial_std", self.initial_std, 0.0, low_open=True, unit="kg")
        check_real("max_payload_ratio", self.max_payload_ratio, 0.0, low_open=True)
        check_integer("grid_points", self.grid_points, low=2)

    def grid_ratios(self) -> np.ndarray:
        return np.linspace(0.0, self.max_payload_ratio, self.grid_points)


def _states(x, size: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != size:
        raise ValueError(f"x has shape {x.shape}: expected (B, {size}) states [θ, a, θ̇, ȧ]")
    return x


def _memory(memory, rows: int, size: int) -> np.ndarray:
    memory = np.asarray(memory, dtype=np.float64)
    if memory.shape != (rows, size):
        raise ValueError(f"memory has shape {memory.shape}: expected ({rows}, {size}) (initial_memory(B))")
    return memory


class LQIController:
    """τ = τ_eq − K_x (x − x_eq) − K_z z, clipped to ±max_torque; z_{k+1} = z_k + (θ_k − θf)·control_dt.

    K = [K_x, K_z] solves the discrete Riccati equation of the link linearised at the target and
    sampled through the control_dt hold, augmented with the integral z, with the `LQRWeights`
    state and torque weights of `LQRController` and 1/integral_scale² on z (all times control_dt). Memory: (B, 1) the integral z [rad·s]. See the module docstring
    for the anti-windup.
    """

    memory_size = 1

    def __init__(self, params: LinkParams | dict | None, target: float, weights: LQRWeights = LQI_WEIGHTS,
                 settings: LQISettings = LQISettings(), max_torque: float = MAX_TORQUE,
                 control_dt: float = CONTROL_DT):
        self.control_dt = check_real("control_dt", control_dt, 0.0, low_open=True, unit="s")
        self.lqr = LQRController(params, target, weights, max_torque, sample_time=self.control_dt)
        self.params, self.target, self.settings = self.lqr.params, self.lqr.target, settings
        self.max_torque = check_real("max_torque", max_torque, 0.0, low_open=True, unit="N·m")
        lin = self.lqr.linearization
        S = lin.A.shape[0]
        Ad, Bd = zero_order_hold(lin.A, lin.B, self.control_dt)
        self.A_d = np.zeros((S + 1, S + 1))  # [x − x_eq, z] one control step on, z by forward Euler
        self.A_d[:S, :S], self.A_d[S, 0], self.A_d[S, S] = Ad, self.control_dt, 1.0
        self.B_d = np.vstack([Bd, [[0.0]]])
        Q = np.zeros((S + 1, S + 1))
        Q[:S, :S] = self.lqr.Q
        Q[S, S] = 1.0 / settings.integral_scale**2
        K = discrete_lqr_gain(self.A_d, self.B_d, Q * self.control_dt, self.lqr.R * self.control_dt)[0]
        self.K_x, self.K_z = K[:S], float(K[S])
        self.x_eq, self.torque_eq = lin.x_eq, lin.torque_eq

    def discrete_spectral_radius(self) -> float:
        """max |eig| of the sampled closed loop [x − x_eq, z] (< 1: stable through the hold)."""
        K = np.append(self.K_x, self.K_z)[None, :]
        return float(np.max(np.abs(np.linalg.eigvals(self.A_d - self.B_d @ K))))

    def initial_memory(self, rows: int) -> np.ndarray:
        return np.zeros((rows, 1))

    def torque(self, x, memory) -> tuple[np.ndarray, np.ndarray]:
        """(τ (B,) [N·m], memory (B, 1)) for states x (B, 2+2n) and the integral memory (B, 1)."""
        x = _states(x, self.x_eq.size)
        z = _memory(memory, x.shape[0], 1)[:, 0]
        error = x[:, 0] - self.target
        raw = self.torque_eq - (x - self.x_eq) @ self.K_x - self.K_z * z
        u = np.clip(raw, -self.max_torque, self.max_torque)
        push = -self.K_z * error  # the sign of the torque change that integrating would make
        winding = ((raw > self.max_torque) & (push > 0)) | ((raw < -self.max_torque) & (push < 0))
        integrate = (np.abs(error) < self.settings.integral_band) & ~winding
        return u, np.where(integrate, z + error * self.control_dt, z)[:, None]


class PayloadEstimator:
    """Recursive least squares of the payload mass m_p [kg] on the hub's momentum balance (module docstring).

    Memory per row (B, 4 + S): [m̂ [kg], P [kg²], τ_prev [N·m], has_prev (0/1), x_prev (S)]. The
    estimate is clipped to [0, max_payload_ratio · link mass]. The link's other parameters
    (hub inertia, geometry, gravity) are the nominal ones.
    """

    def __init__(self, params: LinkParams | dict | None = None, settings: RLSSettings = RLSSettings(),
                 control_dt: float = CONTROL_DT):
        params = LinkParams.coerce(params)
        if params.mode_shapes != "clamped-free":
            raise ValueError(f"mode_shapes={params.mode_shapes!r} is invalid: the payload estimator needs "
                             "'clamped-free' shapes (coefficients affine in the payload mass)")
        self.params, self.settings = params, settings
        self.control_dt = check_real("control_dt", control_dt, 0.0, low_open=True, unit="s")
        self.nominal_mass = params.payload_mass
        self.max_mass = settings.max_payload_ratio * params.link_mass
        self._bare = FlexibleLink(params.replace(payload_mass=0.0)).model
        self._unit = FlexibleLink(params.replace(payload_mass=1.0)).model
        self.n = self._bare.n
        self.memory_size = 4 + 2 + 2 * self.n

    def _balance(self, model, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
        """(H(x1) − H(x0))/dt + the trapezoid average of G cos θ − g sin θ γᵀq, for `model`, (B,)."""
        n = self.n

        def momentum(x):
            q, qd = x[:, 1:n + 1], x[:, n + 2:]
            return (model.J0 + np.einsum("bi,ij,bj->b", q, model.M_c, q)) * x[:, n + 1] + qd @ model.c

        def gravity(x):
            return model.G * np.cos(x[:, 0]) - model.g * np.sin(x[:, 0]) * (x[:, 1:n + 1] @ model.gamma)

        return (momentum(x1) - momentum(x0)) / self.control_dt + 0.5 * (gravity(x0) + gravity(x1))

    def initial_memory(self, rows: int) -> np.ndarray:
        m = np.zeros((rows, self.memory_size))
        m[:, 0] = self.nominal_mass
        m[:, 1] = self.settings.initial_std**2
        return m

    def update(self, x, memory) -> np.ndarray:
        """The memory after seeing states x (B, S) one control step after memory's x_prev (under τ_prev).

        Rows without a previous state (the first step of an episode) only store x."""
        x = _states(x, 2 + 2 * self.n)
        memory = _memory(memory, x.shape[0], self.memory_size).copy()
        rows = memory[:, 3] > 0.5
        if rows.any():
            x0, x1, tau = memory[rows, 4:], x[rows], memory[rows, 2]
            bare = self._balance(self._bare, x0, x1)
            h = self._balance(self._unit, x0, x1) - bare  # ∂(balance)/∂m_p [N·m/kg]
            y = tau - bare
            m, P = memory[rows, 0], memory[rows, 1]
            lam = self.settings.forgetting
            gain = P * h / (lam + h * P * h)
            m = np.clip(m + gain * (y - h * m), 0.0, self.max_mass)
            P = np.minimum((P - gain * h * P) / lam, self.settings.initial_std**2)  # no blow-up without excitation
            memory[rows, 0], memory[rows, 1] = m, P
        memory[:, 4:] = x
        memory[:, 3] = 1.0
        return memory

    @staticmethod
    def remember_torque(memory: np.ndarray, torque: np.ndarray) -> np.ndarray:
        memory[:, 2] = torque
        return memory

    @staticmethod
    def estimate(memory) -> np.ndarray:
        """m̂ [kg] (B,) of a memory."""
        return np.asarray(memory)[:, 0]


class AdaptiveLQRController:
    """τ = τ_eq(m̂) − K(m̂)(x − x_eq(m̂)), clipped, with m̂ from `PayloadEstimator` (updated first).

    K, x_eq and τ_eq are interpolated linearly in m̂ between `LQRController` designs for the
    nominal link with payload masses on `settings.grid_ratios()` × link mass. Memory: the
    estimator's (B, 4 + S).
    """

    def __init__(self, params: LinkParams | dict | None, target: float, weights: LQRWeights = PAYLOAD_LQR_WEIGHTS,
                 settings: RLSSettings = RLSSettings(), max_torque: float = MAX_TORQUE,
                 control_dt: float = CONTROL_DT, estimator: PayloadEstimator | None = None):
        params = LinkParams.coerce(params)
        self.estimator = PayloadEstimator(params, settings, control_dt) if estimator is None else estimator
        self.params, self.settings = params, settings
        self.max_torque = check_real("max_torque", max_torque, 0.0, low_open=True, unit="N·m")
        self.grid_masses = settings.grid_ratios() * params.link_mass
        designs = [LQRController(params.replace(payload_mass=float(m)), target, weights, max_torque,
                                 sample_time=self.estimator.control_dt)
                   for m in self.grid_masses]
        self.target = designs[0].target
        self.gains = np.stack([d.K[0] for d in designs])  # (G, S)
        self.equilibria = np.stack([d.x_eq for d in designs])  # (G, S)
        self.holding_torques = np.array([d.torque_eq for d in designs])  # (G,)
        self.memory_size = self.estimator.memory_size

    def initial_memory(self, rows: int) -> np.ndarray:
        return self.estimator.initial_memory(rows)

    def schedule(self, mass) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(K (B, S), x_eq (B, S), τ_eq (B,)) interpolated at payload masses (B,) [kg], clipped to the grid."""
        m = np.clip(np.asarray(mass, dtype=float), self.grid_masses[0], self.grid_masses[-1])
        i = np.clip(np.searchsorted(self.grid_masses, m, side="right") - 1, 0, self.grid_masses.size - 2)
        w = (m - self.grid_masses[i]) / (self.grid_masses[i + 1] - self.grid_masses[i])
        def lerp(table):
            return table[i] + (w[:, None] if table.ndim == 2 else w) * (table[i + 1] - table[i])
        return lerp(self.gains), lerp(self.equilibria), lerp(self.holding_torques)

    def torque(self, x, memory) -> tuple[np.ndarray, np.ndarray]:
        """(τ (B,) [N·m], memory) for states x (B, S): the estimate is updated with x, then used."""
        memory = self.estimator.update(x, memory)
        K, x_eq, tau_eq = self.schedule(PayloadEstimator.estimate(memory))
        u = np.clip(tau_eq - np.einsum("bs,bs->b", np.asarray(x, dtype=float) - x_eq, K), -self.max_torque,
                    self.max_torque)
        return u, PayloadEstimator.remember_torque(memory, u)


def feedback(controller, trace: list | None = None):
    """controller(k, x) -> τ for `LinkSimulator.rollout` from a `torque(x, memory)` law (memory reset at k = 0).

    With `trace` (a list), each step's memory row is appended to it (e.g. the payload estimate)."""
    memory = [None]

    def law(k: int, x: np.ndarray) -> float:
        if k == 0:
            memory[0] = controller.initial_memory(1)
        u, memory[0] = controller.torque(np.asarray(x, dtype=float)[None, :], memory[0])
        if trace is not None:
            trace.append(memory[0][0].copy())
        return float(u[0])

    return law


def settling_index(values, truth: float, tolerance: float) -> int | None:
    """First index after which |values − truth| ≤ tolerance for good (None if the last one is outside)."""
    bad = np.flatnonzero(np.abs(np.asarray(values, dtype=float) - truth) > tolerance)
    if bad.size == 0:
        return 0
    return None if bad[-1] == len(values) - 1 else int(bad[-1] + 1)


def convergence_time(estimates, true_mass: float, link_mass: float, control_dt: float = CONTROL_DT,
                     fraction: float = 0.1, floor_ratio: float = 0.015) -> float | None:
    """Time [s] after which the payload estimates (one per control step from t = 0) stay within
    `fraction` of the true payload mass; for a payload below floor_ratio · link_mass (no payload)
    the tolerance is fraction · floor_ratio · link_mass (10 % of 22 g on the Table-1 link)."""
    tolerance = fraction * max(true_mass, floor_ratio * link_mass)
    k = settling_index(estimates, true_mass, tolerance)
    return None if k is None else k * control_dt


__all__ = ["PAYLOAD_LQR_WEIGHTS", "LQI_WEIGHTS", "LQISettings", "RLSSettings", "LQIController", "PayloadEstimator",
           "AdaptiveLQRController", "feedback", "convergence_time", "settling_index"]
