"""`FlexibleLink`: the paper's assumed-modes model, with simulation, equilibrium and linearisation."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Union

import numpy as np
from scipy.linalg import eig, eigh

from . import core
from .checks import check_integer, check_real
from .model import LinkModel, build_link_model, modal_damping
from .modes import AssumedModes, gauss_points
from .params import LinkParams

Torque = Union[Callable[[float], float], np.ndarray]
#: controller(k, x) -> τ [N·m] at the start of control step k, state x (2+2n,)
Controller = Callable[[int, np.ndarray], float]


def _whole_steps(t_final: float, dt: float) -> int:
    """t_final / dt as a whole number of steps; ValueError naming the field otherwise."""
    check_real("dt", dt, 0.0, low_open=True, unit="s")
    if not (math.isfinite(t_final) and t_final >= dt):
        raise ValueError(f"t_final={t_final!r} is invalid: expected a finite number >= dt={dt}")
    steps = int(round(t_final / dt))
    if abs(steps * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise ValueError(f"t_final={t_final!r} is not a whole number of steps dt={dt!r}")
    return steps


@dataclass(frozen=True)
class Trajectory:
    """A simulated run; K steps give K+1 samples (the torque has one value per step)."""

    t: np.ndarray  # (K+1,) [s]
    x: np.ndarray  # (K+1, 2+2n) full states
    torque: np.ndarray  # (K,) [N·m], held over each step
    tip_deflection: np.ndarray  # (K+1,) v_t = w(L, t) [m]
    tip_slope: np.ndarray  # (K+1,) φ_t = w'(L, t) [rad]
    static_tip_deflection: np.ndarray  # (K+1,) v_s(θ), static sag at the current hub angle [m]
    energy: np.ndarray  # (K+1,) [J]

    @property
    def n(self) -> int:
        return (self.x.shape[1] - 2) // 2

    @property
    def theta(self) -> np.ndarray:
        return self.x[:, 0]

    @property
    def theta_dot(self) -> np.ndarray:
        return self.x[:, self.n + 1]

    @property
    def a(self) -> np.ndarray:
        """Elastic coordinates (K+1, n) [m]: modal amplitudes, or nodal dofs of the FE model."""
        return self.x[:, 1 : self.n + 1]

    @property
    def a_dot(self) -> np.ndarray:
        return self.x[:, self.n + 2 :]


@dataclass(frozen=True)
class Linearization:
    """ẋ ≈ A (x − x_eq) + B (τ − torque_eq) about a held equilibrium."""

    A: np.ndarray  # (2+2n, 2+2n)
    B: np.ndarray  # (2+2n, 1)
    x_eq: np.ndarray  # (2+2n,)
    torque_eq: float  # [N·m]
    frequencies: np.ndarray  # (n,) natural frequencies of the flexible free-hub modes [rad/s]
    damping_ratios: np.ndarray  # (n,) their damping ratios


class LinkSimulator:
    """Simulation, equilibrium, energy and linearisation for any discretised link (LinkModel)."""

    #: largest ω_max·h allowed when choosing RK4 substeps automatically
    max_omega_h: float = 0.5

    def __init__(self, model: LinkModel):
        self.model = model
        self.params = model.params
        self.n = model.n
        self.coef = core.pack(model)[None, :]
        self.highest_frequency = float(np.max(self._undamped_free_hub(0.0)))

    # --- fields --------------------------------------------------------------------------
    @property
    def natural_frequencies(self) -> np.ndarray:
        """(n,) [rad/s]: frequencies of the clamped-hub modes of (K, M), payload included."""
        return self.model.clamped_frequencies

    def static_state(self, theta: float = 0.0) -> np.ndarray:
        """Rest at hub angle θ with the link in static equilibrium under gravity, (2+2n,)."""
        x = np.zeros(2 + 2 * self.n)
        x[0] = theta
        x[1 : self.n + 1] = math.cos(theta) * self.model.static_coordinates
        return x

    def holding_torque(self, theta):
        """Hub torque [N·m] that holds the static equilibrium at θ [rad]: G cos θ − g sin θ γᵀq_s(θ).

        θ may be a float (returns a float) or an array (returns an array of its shape).
        """
        tau = core.holding_torque(theta, self.coef)
        return float(tau[0]) if np.ndim(theta) == 0 else tau.reshape(np.shape(theta))

    def energy(self, x: np.ndarray) -> np.ndarray:
        return core.energy(x, self.coef)

    def tip_deflection(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[..., 1 : self.n + 1] @ self.model.tip

    def tip_slope(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[..., 1 : self.n + 1] @ self.model.tip_slope

    def static_tip_deflection(self, theta: np.ndarray) -> np.ndarray:
        """v_s(θ) = cos θ · v_s(0), the static tip sag at hub angle θ [m]."""
        return np.cos(theta) * float(self.model.tip @ self.model.static_coordinates)

    def deflection(self, x_points: np.ndarray, q: np.ndarray) -> np.ndarray:
        """w(x) [m] at points x_points for elastic coordinates q (n,)."""
        return self.model.basis(np.asarray(x_points, dtype=float))[0] @ q

    # --- time integration ----------------------------------------------------------------
    def substeps_for(self, dt: float) -> int:
        return max(1, math.ceil(dt * self.highest_frequency / self.max_omega_h - 1e-9))

    def simulate(
        self, torque: Torque, t_final: float = 1.0, dt: float = 1e-3, theta0: float = 0.0,
        substeps: int | None = None, x0: np.ndarray | None = None,
    ) -> Trajectory:
        """Simulate from rest in static equilibrium at θ0 (or from x0).

        torque: callable τ(t) [N·m] sampled at each step start, or an array of one torque per step;
        it is held over the step (zero-order hold). substeps: RK4 steps per dt (default: enough for
        ω_max·h ≤ max_omega_h).
        """
        steps = _whole_steps(t_final, dt)
        if callable(torque):
            tau = np.array([float(torque(tk)) for tk in np.arange(steps) * dt])
        else:
            tau = np.asarray(torque, dtype=float).ravel()
            if tau.shape != (steps,):
                raise ValueError(f"torque has {tau.size} values: expected one per step ({steps})")
        if not np.all(np.isfinite(tau)):
            raise ValueError("torque has non-finite values: expected finite torques [N·m]")
        return self.rollout(lambda k, x: tau[k], t_final, dt, theta0=theta0, substeps=substeps, x0=x0)

    def rollout(
        self, controller: Controller, t_final: float = 1.0, control_dt: float = 1e-3, dt: float | None = None,
        theta0: float = 0.0, substeps: int | None = None, x0: np.ndarray | None = None,
        stop: Callable[[int, np.ndarray, float], bool] | None = None,
    ) -> Trajectory:
        """The one loop that steps the link under a controller (zero-order hold).

        controller(k, x) -> τ [N·m] is called at the start of control step k with the state x (2+2n,)
        and its torque is held over control_dt [s]. States are sampled every dt [s] (default
        control_dt; dt must divide control_dt), each sample interval taking `substeps` RK4 steps
        (default: enough for ω_max·h ≤ max_omega_h). stop(k, x, τ) is called after control step k
        with the state reached; True ends the run there. A non-finite state ends the run before it
        is recorded. Starts from rest in static equilibrium at θ0, or from x0.
        """
        dt = control_dt if dt is None else dt
        steps = _whole_steps(t_final, dt)
        ratio = int(round(control_dt / dt)) if math.isfinite(control_dt) else 0
        if ratio < 1 or abs(ratio * dt - control_dt) > 1e-12:
            raise ValueError(f"control_dt={control_dt!r} is invalid: expected a whole multiple of dt={dt!r}")
        substeps = self.substeps_for(dt) if substeps is None else check_integer("substeps", substeps)
        xs = np.empty((steps + 1, 2 + 2 * self.n))
        xs[0] = self.static_state(theta0) if x0 is None else x0
        state = xs[0:1].copy()
        tau = np.empty(steps)
        u = np.empty(1)
        done = steps
        for i in range(steps):
            k, first = divmod(i, ratio)
            if first == 0:
                u[0] = float(controller(k, state[0]))
            tau[i] = u[0]
            core.step_inplace(state, u, dt, int(substeps), self.coef)
            if not np.all(np.isfinite(state)):
                done = i
                break
            xs[i + 1] = state[0]
            if stop is not None and first == ratio - 1 and stop(k, state[0], u[0]):
                done = i + 1
                break
        xs, tau = xs[: done + 1], tau[:done]
        return Trajectory(
            t=np.arange(done + 1) * dt, x=xs, torque=tau, tip_deflection=self.tip_deflection(xs),
            tip_slope=self.tip_slope(xs), static_tip_deflection=self.static_tip_deflection(xs[:, 0]),
            energy=self.energy(xs),
        )

    # --- linearisation -------------------------------------------------------------------
    def _linear_matrices(self, theta: float):
        m, n = self.model, self.n
        q = math.cos(theta) * m.static_coordinates
        s, c = math.sin(theta), math.cos(theta)
        mass = np.zeros((n + 1, n + 1))
        mass[0, 0] = m.J0 + q @ m.M_c @ q
        mass[0, 1:] = mass[1:, 0] = m.c
        mass[1:, 1:] = m.M
        stiff = np.zeros((n + 1, n + 1))
        stiff[0, 0] = -(m.G * s + m.g * c * (m.gamma @ q))
        stiff[0, 1:] = stiff[1:, 0] = -m.g * s * m.gamma
        stiff[1:, 1:] = m.K
        damp = np.zeros((n + 1, n + 1))
        damp[1:, 1:] = m.C
        return mass, stiff, damp

    def _undamped_free_hub(self, theta: float) -> np.ndarray:
        mass, stiff, _ = self._linear_matrices(theta)
        w2 = eigh(stiff, mass, eigvals_only=True)
        return np.sqrt(np.maximum(w2[1:], 0.0))

    def linearize(self, theta: float = 0.0) -> Linearization:
        """Linearise about rest in static equilibrium at θ with the holding torque applied."""
        n = self.n
        mass, stiff, damp = self._linear_matrices(theta)
        mass_inv = np.linalg.inv(mass)
        A = np.zeros((2 * n + 2, 2 * n + 2))
        A[: n + 1, n + 1 :] = np.eye(n + 1)
        A[n + 1 :, : n + 1] = -mass_inv @ stiff
        A[n + 1 :, n + 1 :] = -mass_inv @ damp
        B = np.zeros((2 * n + 2, 1))
        B[n + 1 :, 0] = mass_inv[:, 0]
        lam = eig(A, right=False)
        osc = lam[lam.imag > 1e-9]
        osc = osc[np.argsort(np.abs(osc))][-n:]
        if osc.size < n:
            raise ValueError("some flexible free-hub modes are overdamped: no frequencies to report")
        return Linearization(
            A=A, B=B, x_eq=self.static_state(theta), torque_eq=self.holding_torque(theta),
            frequencies=np.abs(osc), damping_ratios=-osc.real / np.abs(osc),
        )


class FlexibleLink(LinkSimulator):
    """The assumed-modes model (equations in `physics.model`) with n clamped-free (or clamped-mass) modes.

    >>> link = FlexibleLink(LinkParams())
    >>> traj = link.simulate(lambda t: 5.4, t_final=0.1)
    """

    def __init__(self, params: LinkParams | dict | None = None):
        params = LinkParams.coerce(params)
        mass_ratio = params.payload_ratio if params.mode_shapes == "clamped-mass" else 0.0
        self.modes = AssumedModes(params.n_modes, params.length, mass_ratio)
        xq, wq = gauss_points(0.0, params.length)
        model = build_link_model(params, self.modes, xq, wq, params.damping_ratios())
        super().__init__(model)


class LinkFamily:
    """Coefficient rows for one link design with per-row hub inertia, payload mass and damping.

    The clamped-free modal integrals are affine in the payload mass (rank-one tip terms), so the
    rows of a whole batch are made without quadrature: this is what domain randomisation uses.
    With clamped-mass shapes the basis itself depends on the payload and each row is rebuilt.
    """

    def __init__(self, params: LinkParams | dict | None = None):
        self.params = LinkParams.coerce(params)
        self._base = FlexibleLink(self.params.replace(payload_mass=0.0))
        self._xq, self._wq = gauss_points(0.0, self.params.length)

    def rows(self, hub_inertia, payload_mass, damping_ratio) -> np.ndarray:
        """(B, P) rows; each argument broadcasts to (B,) ([kg·m²], [kg], [-]; damping also (B, n))."""
        p, m = self.params, self._base.model
        n = m.n
        hub_inertia, payload_mass = np.broadcast_arrays(np.asarray(hub_inertia, float), np.asarray(payload_mass, float))
        hub_inertia, payload_mass = hub_inertia.ravel(), payload_mass.ravel()
        B = hub_inertia.size
        xi = np.broadcast_to(np.asarray(damping_ratio, float).reshape(-1, 1) if np.ndim(damping_ratio) <= 1
                             else np.asarray(damping_ratio, float), (B, n))
        if p.mode_shapes == "clamped-mass":
            return np.concatenate([
                FlexibleLink(p.replace(hub_inertia=float(j), payload_mass=float(mp), damping_ratio=tuple(x))).coef
                for j, mp, x in zip(hub_inertia, payload_mass, xi)
            ])
        L = p.length
        tip, slope = m.tip, m.tip_slope
        mp = payload_mass[:, None, None]
        tip_outer = np.outer(tip, tip)[None]
        M = m.M[None] + mp * tip_outer
        M_c = m.M_c[None] + mp * tip_outer
        if p.geometric_stiffening:
            _, dpsi, _ = m.basis(self._xq)
            M_c = M_c - mp * L * ((dpsi.T * self._wq) @ dpsi)[None]
        K = np.broadcast_to(m.K, (B, n, n))
        C, _, _ = modal_damping(K, M, xi)
        rigid = hub_inertia + p.mass_per_length * L**3 / 3 + payload_mass * L**2 + p.payload_inertia
        return core.pack_rows(
            J0=rigid, M=M, M_c=M_c, K=K, C=C, c=m.c[None] + payload_mass[:, None] * L * tip[None],
            gamma=m.gamma[None] + payload_mass[:, None] * tip[None],
            G=p.gravity * (p.mass_per_length * L**2 / 2 + payload_mass * L), g=np.full(B, p.gravity),
            tip=np.broadcast_to(tip, (B, n)), tip_slope=np.broadcast_to(slope, (B, n)), hub_inertia=hub_inertia,
        )
