"""Nonlinear model-predictive control (NMPC) of FlexLink-v0 on the nominal model, in real time.

`NMPCController` minimises FlexLink-v0's own return over a receding horizon of `horizon` control
steps: Σ_k objective.band_cost (the env's stage cost, `optimal.env_stage_cost`) of the predicted
states, plus a terminal cost, subject to |τ| ≤ max_torque and the env's failure limits on every
predicted step (|v_t| ≤ 0.5·L, |θ̇| ≤ 20 rad/s). The prediction model is the env's own
discretisation (`optimal.step_function`: τ held over a control step, RK4 substeps), so the first
predicted state equals the env's next state to rounding.

How it is solved (a real-time iteration, RTI):

- Decision variables: the H torques. The states are rolled out from the measured state along
  the shifted previous torques in one CasADi call (`mapaccum` of the SX-expanded step and its
  Jacobians), and the problem is condensed into a dense QP in the H torque changes: ½ΔuᵀHΔu +
  gᵀΔu, bounds on τ, 2H linearised state rows. One QP per control step (daqp, a dense active-set
  solver; see `QP_SOLVERS`), a full step, no line search: the Gauss-Newton RTI of Diehl et al.
- Hessian: a generalised Gauss-Newton one. The stage cost is c(z) of its arguments z = (θ − θf,
  v_t − v_s, θ̇, v_t, τ − τ_hold, Δτ) (all but v_s linear in the state); H = Σ Jzᵀ diag(∂²c/∂z²)₊ Jz
  with the negative curvature of the band term clipped, so every QP is convex.
- Terminal cost: ½ δξᵀ P δξ, ξ = [x, τ_prev] about rest at the target, P from the discrete Riccati
  equation of the stage cost's quadratic model at the target (the env's cost-to-go once inside
  the settling band). It is steep (the band is 1 % of the move): it acts as a soft terminal rest
  condition, so the horizon must span the move (the default 60 steps = 0.3 s; the frontier of
  the paper manoeuvre at its peak is ~0.19 s).
- At the start of an episode (or after `reset`) there is no previous solution: `initial_iterations`
  Gauss-Newton steps with a backtracking line search on the true cost, from holding torques,
  solve the first problem to convergence; the first step is therefore slower (reported apart).
- Offset-free variant (`disturbance_observer=True`): the model's input is τ + d̂, with d̂ a constant
  input torque disturbance [N·m], and the model's elastic coordinates are the measured ones minus
  an offset δa (a payload's extra static sag, which the plain NMPC reads as vibration). Both start
  from the first observation of the episode (FlexLink-v0 starts at rest in static equilibrium,
  held by the observed previous_torque: d̂ = the model's holding torque − it, δa = a − the model's
  static a) and then follow the model's one-step prediction error e = x − (F(x_prev − δ, τ + d̂) + δ)
  by a damped Gauss-Newton step, (d̂, δa) += gain · argmin ‖(e − J·Δ)/scale‖ (J = ∂prediction/∂(d̂,
  δa), scales: the observation bounds). It holds an unknown payload at rest exactly, and removes a
  constant actuator torque offset (tests/test_nmpc.py).

Limits (measured by `--report`, horizon 60): on the nominal link it settles at 1.21-1.23× the
frontier at its own peak with < 0.01 mm residual, its return 0.6-2.4 % below `min_cost`'s (0 → 0.5,
0.5 → 0, −0.3 → 0.5 rad). On payload plants (0.15-0.45 × the link's mass) the nominal model's
frequency is wrong (the payload lowers it), and this high-gain controller of the env's narrow band
cost (1 mm, 1 % of the move) leaves 8-87 mm of residual vibration; the observer removes the angle
offset (to 1-2 mrad) only with `regularisation=1` (a Levenberg-Marquardt term on each RTI step,
which slows the nominal move to 0.34 s), and 12-52 mm of vibration remain. The LQR leaves 2-11 mm
there, with a 43-138 mrad offset.

`rollout(...)` drives `gym.make("FlexLink-v0")` with any torque policy and returns the metrics of
`flexlink_gym.metrics`; `python -m flexlink_gym.nmpc --report` prints the timings and the quality
against `optimal.min_cost` and the LQR. The policy with SB3's `predict()` is
`agents.baselines.NMPCPolicy` (baseline name `nmpc`).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import casadi as ca
import numpy as np
from scipy.linalg import solve_discrete_are

from . import optimal
from .physics.checks import check_real
from .physics.params import LinkParams
from .task import DEFLECTION_LIMIT, HUB_RATE_LIMIT


#: dense QP solvers of CasADi's `conic` that the RTI can use (daqp is the fastest measured here)
QP_SOLVERS = ("daqp", "qpoases", "qrqp")
#: the stage cost's arguments z, in the order of `objective.band_cost`
COST_ARGUMENTS = ("e", "vib", "rate", "tip", "tau_rel", "dtau")
_LIMIT_MARGIN = 1e-6  # the failure limits, tightened by this fraction (as in `optimal.min_cost`)


@dataclass
class SolveRecord:
    """What one control step of the NMPC did: wall time [s], QP status, iterations."""

    time: float
    status: str
    iterations: int


class NMPCController:
    """Receding-horizon control of FlexLink-v0 on the nominal model (see the module docstring).

    env_kwargs: the `FlexLinkEnv` kwargs whose model, torque limit, control step and reward it uses
    (params: the NOMINAL link; a payload plant is simulated elsewhere); horizon: H control steps
    (>= 2); disturbance_observer: estimate a constant input torque disturbance (offset-free);
    observer_gain: its update gain in (0, 1]; qp_solver: one of QP_SOLVERS; initial_iterations:
    Gauss-Newton steps of the first solve of an episode (>= 1); regularisation: added to the QP
    Hessian's diagonal [1/(N·m)²]; compile: the step and its Jacobians as C (`optimal.compiled_function`, ~8× faster
    than CasADi's SX virtual machine; None: when a C compiler is found).

    Call `controller(x, target, theta0, previous_torque)` once per control step with the measured
    state x (2+2n,) [θ, a, θ̇, ȧ]; it returns the torque [N·m] to hold over the step. `reset()`
    forgets the warm start and the disturbance estimate (a new episode).
    """

    def __init__(self, env_kwargs: Mapping[str, Any] | None = None, horizon: int = 60,
                 disturbance_observer: bool = False, observer_gain: float = 0.05, qp_solver: str = "daqp",
                 initial_iterations: int = 30, regularisation: float = 1e-9, compile: bool | None = None):
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 2:
            raise ValueError(f"horizon={horizon!r} is invalid: expected a whole number of control steps >= 2")
        if not isinstance(disturbance_observer, (bool, np.bool_)):
            raise ValueError(f"disturbance_observer={disturbance_observer!r} is invalid: expected True or False")
        check_real("observer_gain", observer_gain, 0.0, 1.0, low_open=True)
        if qp_solver not in QP_SOLVERS:
            raise ValueError(f"qp_solver={qp_solver!r} is invalid: expected one of {QP_SOLVERS}")
        if isinstance(initial_iterations, bool) or not isinstance(initial_iterations, (int, np.integer)) \
                or initial_iterations < 1:
            raise ValueError(f"initial_iterations={initial_iterations!r} is invalid: expected a whole number >= 1")
        check_real("regularisation", regularisation, 0.0)
        if compile not in (None, True, False):
            raise ValueError(f"compile={compile!r} is invalid: expected None (when a C compiler is found), True or False")
        self.compile = (optimal.compiler() is not None) if compile is None else bool(compile)
        if self.compile and optimal.compiler() is None:
            raise ValueError("compile=True is invalid: no C compiler (cc, gcc or clang) on the PATH")
        cost, w, task = optimal.env_stage_cost(env_kwargs)
        self.task, self.stage_cost, self.weights = task, cost, w
        self.params: LinkParams = task.params
        self.link = task.link
        self.n, self.S, self.H = self.link.n, 2 + 2 * self.link.n, int(horizon)
        self.max_torque, self.control_dt = float(task.max_torque), float(task.control_dt)
        self.disturbance_observer, self.observer_gain = bool(disturbance_observer), float(observer_gain)
        self.qp_solver, self.initial_iterations = qp_solver, int(initial_iterations)
        self.regularisation = float(regularisation)
        self.tip_vec = np.asarray(self.link.model.tip, dtype=float)
        self.sag0 = float(self.tip_vec @ self.link.model.static_coordinates)  # v_s(0) [m]
        # state scales of the observer's least squares: the failure limits [rad, -, rad/s, 1/s]
        self._state_scale = np.asarray(task.obs_high[:self.S], dtype=float)
        self.tip_limit = DEFLECTION_LIMIT * self.params.length * (1 - _LIMIT_MARGIN)  # [m]
        self.rate_limit = HUB_RATE_LIMIT * (1 - _LIMIT_MARGIN)  # [rad/s]
        self._build_model()
        self._qp = ca.conic("nmpc_qp", qp_solver, {"h": ca.Sparsity.dense(self.H, self.H),
                                                    "a": ca.Sparsity.dense(2 * self.H, self.H)},
                            _QP_OPTIONS[qp_solver])
        self._stages: dict[float, Any] = {}  # move [rad] -> mapped stage function
        self._terminal: dict[tuple[float, float], np.ndarray] = {}  # (target, move) -> P
        self.records: list[SolveRecord] = []
        self.reset()

    # --- the model -----------------------------------------------------------------------------
    def _build_model(self) -> None:
        S = self.S
        step = optimal.step_function(self.link.coef[0], self.task.control_dt, self.task.sim_dt)
        x, u = ca.SX.sym("x", S), ca.SX.sym("u")
        xn = step(x, u)
        lin = ca.Function("lin", [x, u], [xn, ca.jacobian(xn, x), ca.jacobian(xn, u)])
        if self.compile:
            lin = optimal.compiled_function(lin, [self.link.coef[0].tolist(), self.task.control_dt, self.task.sim_dt])
        #: (x0, U (1, H)) -> (X (S, H) = x_1..x_H, A (S, S·H), B (S, H))
        self._roll = lin.mapaccum("roll", self.H)
        self._lin = lin

    def _stage(self, move: float):
        """The stage cost's value, gradient and clipped curvature in z, and z's Jacobian, mapped over H."""
        key = float(move)
        if key not in self._stages:
            S, n = self.S, self.n
            xn, u, up, target, hold = (ca.SX.sym("xn", S), ca.SX.sym("u"), ca.SX.sym("up"), ca.SX.sym("target"),
                                       ca.SX.sym("hold"))
            tip = ca.dot(ca.DM(self.tip_vec), xn[1:n + 1])
            z_of_x = ca.vertcat(xn[0] - target, tip - ca.cos(xn[0]) * self.sag0, xn[n + 1], tip, u - hold, u - up)
            z = ca.SX.sym("z", 6)
            c = self.stage_cost(*[z[i] for i in range(6)], key, self.weights, ca.exp)
            grad, _ = ca.gradient(c, z), None
            curv = ca.fmax(ca.diag(ca.hessian(c, z)[0]), 0.0)
            cost_z = ca.Function("cost_z", [z], [c, grad, curv])
            cz, gz, hz = cost_z(z_of_x)
            Jz = ca.jacobian(z_of_x, ca.vertcat(xn, u, up))  # (6, S+2)
            f = ca.Function("stage", [xn, u, up, target, hold], [cz, gz, hz, Jz])
            self._stages[key] = (f, f.map(self.H))
        return self._stages[key]

    def terminal_matrix(self, target: float, move: float) -> np.ndarray:
        """P (S+1, S+1): the terminal cost ½ δξᵀPδξ, ξ = [x, τ_prev] about rest at `target`, from the
        discrete Riccati equation of the stage cost's Gauss-Newton model at the target."""
        key = (float(target), float(move))
        if key not in self._terminal:
            S = self.S
            x_eq = self.link.static_state(key[0])
            hold = self.link.holding_torque(key[0])
            _, A, B = (np.asarray(v) for v in self._lin(x_eq, hold))
            stage, _ = self._stage(key[1])
            _, _, hz, Jz = (np.asarray(v) for v in stage(x_eq, hold, hold, key[0], hold))
            Jx, Ju, Jup = Jz[:, :S], Jz[:, S], Jz[:, S + 1]
            # z as a linear map of (ξ_k = [x_k, τ_{k-1}], τ_k): x_{k+1} = A x_k + B τ_k
            Mz = np.hstack([Jx @ A, Jup[:, None], (Jx @ B + Ju[:, None])])  # (6, S+2)
            Qf = Mz.T @ (hz.ravel()[:, None] * Mz)
            Qf[:S + 1, :S + 1] += 1e-9 * np.eye(S + 1)
            Aa = np.zeros((S + 1, S + 1))
            Aa[:S, :S] = A
            Ba = np.concatenate([B.ravel(), [1.0]])[:, None]
            P = solve_discrete_are(Aa, Ba, Qf[:S + 1, :S + 1], Qf[S + 1:, S + 1:], s=Qf[:S + 1, S + 1:])
            self._terminal[key] = 0.5 * (P + P.T)
        return self._terminal[key]

    # --- episode state -------------------------------------------------------------------------
    def reset(self) -> None:
        """A new episode: no warm start, zero disturbance estimate."""
        self.U: np.ndarray | None = None  # (H,) the current torque plan [N·m]
        self.X: np.ndarray | None = None  # (H, S) its predicted states x_1..x_H
        self.disturbance = 0.0  # d̂ [N·m]
        self.offset = np.zeros(self.n)  # δa: elastic coordinates of the plant minus the model's [-]
        self._last: tuple[np.ndarray, float] | None = None  # (x, τ) of the previous step

    def predict_next(self, x: np.ndarray, torque: float) -> np.ndarray:
        """The model's state after one control step from x (S,) with `torque` [N·m] (+ d̂) held."""
        return np.asarray(self._lin(np.asarray(x, dtype=float), float(torque) + self.disturbance)[0]).ravel()

    def _shift(self) -> np.ndarray:
        """δ (S,): the plant's state minus the model's (the elastic offset δa in the a entries)."""
        d = np.zeros(self.S)
        d[1:self.n + 1] = self.offset
        return d

    def _initial_estimate(self, x: np.ndarray, theta0: float, tau_prev: float) -> None:
        """(d̂, δa) from the first state of an episode, which starts at rest in static equilibrium at
        θ0 held by τ_prev (FlexLink-v0's reset): δa = a − the model's static a at θ0, d̂ = the model's
        holding torque − τ_prev. A state that is not at rest (|θ̇| or |ȧ| above 1e-9) leaves them at 0."""
        if np.max(np.abs(x[self.n + 1:])) > 1e-9 or abs(x[0] - theta0) > 1e-6:
            return
        self.offset = x[1:self.n + 1] - self.link.static_state(x[0])[1:self.n + 1]
        self.disturbance = self.link.holding_torque(float(x[0])) - tau_prev

    def _observe(self, x: np.ndarray) -> None:
        """Update (d̂, δa) by a damped Gauss-Newton step on the one-step prediction error
        e = x − (F(x_prev − δ, τ_prev + d̂) + δ), in state units scaled by the failure limits."""
        if not (self.disturbance_observer and self._last is not None):
            return
        x_prev, tau_prev = self._last
        delta = self._shift()
        xn, A, B = (np.asarray(v) for v in self._lin(x_prev - delta, tau_prev + self.disturbance))
        err = x - (xn.ravel() + delta)
        J = np.hstack([B, (np.eye(self.S) - A)[:, 1:self.n + 1]])  # ∂prediction/∂(d̂, δa)
        scale = self._state_scale[:, None]
        step = np.linalg.lstsq(J / scale, err / scale[:, 0], rcond=None)[0]
        self.disturbance += self.observer_gain * float(step[0])
        self.offset = self.offset + self.observer_gain * step[1:]

    # --- one QP --------------------------------------------------------------------------------
    def _rollout(self, x0, U):
        X, A, B = self._roll(x0, (U + self.disturbance)[None, :])
        return np.asarray(X).T, np.asarray(A), np.asarray(B)

    def _cost(self, X, U, tau_prev, target, move, hold):
        _, mapped = self._stage(move)
        c = float(np.sum(np.asarray(mapped(X.T, U[None, :], np.concatenate([[tau_prev], U[:-1]])[None, :],
                                           target, hold)[0])))
        xi = np.concatenate([X[-1], [U[-1]]]) - self._xi_eq(target, hold)
        return c + 0.5 * float(xi @ self.terminal_matrix(target, move) @ xi)

    def _xi_eq(self, target, hold):
        return np.concatenate([self.link.static_state(target), [hold]])

    def _qp_step(self, x0, U, tau_prev, target, move, hold):
        """(Δu (H,), X (H, S), cost, status, qp iterations) of the condensed Gauss-Newton QP at U."""
        H, S, n = self.H, self.S, self.n
        X, A, B = self._rollout(x0, U)
        _, mapped = self._stage(move)
        up = np.concatenate([[tau_prev], U[:-1]])
        c, gz, hz, Jz = (np.asarray(v) for v in mapped(X.T, U[None, :], up[None, :], target, hold))
        A = A.reshape(S, H, S).transpose(1, 0, 2)  # (H, S, S): A_k = ∂x_{k+1}/∂x_k
        G = np.zeros((H, S, H))  # G[k] = ∂x_{k+1}/∂U
        G[0, :, 0] = B[:, 0]
        for k in range(1, H):
            G[k] = A[k] @ G[k - 1]
            G[k, :, k] = B[:, k]
        Jz = Jz.reshape(6, H, S + 2).transpose(1, 0, 2)  # (H, 6, S+2)
        Z = Jz[:, :, :S] @ G  # (H, 6, H): ∂z_k/∂U
        idx = np.arange(H)
        Z[idx, :, idx] += Jz[:, :, S]
        Z[idx[1:], :, idx[1:] - 1] += Jz[1:, :, S + 1]
        R = (np.sqrt(hz.T)[:, :, None] * Z).reshape(6 * H, H)
        Hqp = R.T @ R
        g = gz.T.ravel() @ Z.reshape(6 * H, H)
        # terminal cost on ξ_H = [x_H, τ_{H-1}]
        P = self.terminal_matrix(target, move)
        Gt = np.vstack([G[-1], np.eye(H)[-1][None, :]])  # (S+1, H)
        xi = np.concatenate([X[-1], [U[-1]]]) - self._xi_eq(target, hold)
        Hqp += Gt.T @ P @ Gt
        g += Gt.T @ (P @ xi)
        Hqp[idx, idx] += self.regularisation
        # linearised failure limits on x_1..x_H: tip deflection and hub rate
        Arows = np.vstack([self.tip_vec @ G[:, 1:n + 1, :], G[:, n + 1, :]])
        now = np.concatenate([(X[:, 1:n + 1] + self.offset) @ self.tip_vec, X[:, n + 1]])
        lim = np.concatenate([np.full(H, self.tip_limit), np.full(H, self.rate_limit)])
        sol = self._qp(h=Hqp, g=g, a=Arows, lba=-lim - now, uba=lim - now, lbx=-self.max_torque - U,
                       ubx=self.max_torque - U)
        stats = self._qp.stats()
        du = np.asarray(sol["x"]).ravel()
        cost = float(np.sum(c)) + 0.5 * float(xi @ P @ xi)
        return du, X, cost, str(stats.get("return_status", "")), int(stats.get("iter_count", -1) or 0), g

    # --- the control law -----------------------------------------------------------------------
    def __call__(self, x, target: float, theta0: float, previous_torque: float) -> float:
        t0 = time.perf_counter()
        x = np.asarray(x, dtype=float).ravel()
        if x.size != self.S or not np.all(np.isfinite(x)):
            raise ValueError(f"x={x!r} is invalid: expected {self.S} finite state entries [θ, a, θ̇, ȧ]")
        target = check_real("target", target, unit="rad")
        theta0 = check_real("theta0", theta0, unit="rad")
        tau_prev = check_real("previous_torque", previous_torque, unit="N·m")
        move = abs(target - theta0)
        if self.disturbance_observer and self.U is None and self._last is None:
            self._initial_estimate(x, theta0, tau_prev)
        self._observe(x)
        hold = self.link.holding_torque(target) - self.disturbance  # the plant's holding torque, as estimated
        measured, x = x, x - self._shift()
        if self.U is None:
            U = np.full(self.H, np.clip(hold, -self.max_torque, self.max_torque))
            iterations, status = 0, ""
            cost = self._cost(self._rollout(x, U)[0], U, tau_prev, target, move, hold)
            for _ in range(self.initial_iterations):
                du, _, _, status, _, g = self._qp_step(x, U, tau_prev, target, move, hold)
                iterations += 1
                alpha, accepted = 1.0, False
                while alpha > 1e-3:
                    trial = np.clip(U + alpha * du, -self.max_torque, self.max_torque)
                    c_trial = self._cost(self._rollout(x, trial)[0], trial, tau_prev, target, move, hold)
                    if c_trial <= cost + 1e-4 * alpha * float(g @ du):
                        U, cost, accepted = trial, c_trial, True
                        break
                    alpha *= 0.5
                if not accepted or float(np.max(np.abs(alpha * du))) < 1e-6:
                    break
        else:
            U = np.concatenate([self.U[1:], self.U[-1:]])  # shifted warm start
            du, _, _, status, iterations, _ = self._qp_step(x, U, tau_prev, target, move, hold)
            U = np.clip(U + du, -self.max_torque, self.max_torque)
        self.U = U
        tau = float(U[0])
        self._last = (measured, tau)
        self.records.append(SolveRecord(time.perf_counter() - t0, status, iterations))
        return tau

    def predicted_states(self, x) -> np.ndarray:
        """(H, S): the model's states x_1..x_H along the current plan from x (S,)."""
        if self.U is None:
            raise ValueError("predicted_states needs a plan: call the controller first")
        return self._rollout(np.asarray(x, dtype=float), self.U)[0]


_QP_OPTIONS = {
    "daqp": {"error_on_fail": False},
    "qpoases": {"printLevel": "none", "error_on_fail": False},
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False},
}


# --- rollouts and the report ---------------------------------------------------------------------

def rollout(controller: Callable[[np.ndarray, float, float, float], float], theta0: float, target: float,
            env_kwargs: Mapping[str, Any] | None = None, reset: Callable[[], None] | None = None) -> dict[str, Any]:
    """Drive `gym.make("FlexLink-v0", **env_kwargs)` from rest at θ0 to `target` with
    controller(x, target, theta0, previous_torque) -> τ [N·m] (reading the observation through
    `ObservationLayout`, as a policy sees it); returns the metrics of `flexlink_gym.metrics.episode_metrics` (with
    `torque_variation`) plus `failure`, and the arrays `t`, `theta`, `torque`."""
    import gymnasium as gym

    from . import metrics
    from .task import ObservationLayout

    env = gym.make("FlexLink-v0", **dict(env_kwargs or {}))
    try:
        obs, info = env.reset(seed=0, options={"theta0": theta0, "target": target})
        if reset is not None:
            reset()
        lay = ObservationLayout.from_size(obs.size)
        t, theta = [0.0], [float(obs[lay.theta])]
        vt, vs, tau, rew = [float(info["tip_deflection"])], [float(info["static_tip_deflection"])], [], []
        failure, done = False, False
        while not done:
            x = obs[lay.state].astype(float)
            u = controller(x, float(obs[lay.target]), float(obs[lay.theta0]), float(obs[lay.previous_torque]))
            obs, reward, terminated, truncated, info = env.step(np.array([u], dtype=np.float32))
            t.append(float(info["time"]))
            theta.append(float(obs[lay.theta]))
            vt.append(float(info["tip_deflection"]))
            vs.append(float(info["static_tip_deflection"]))
            tau.append(float(info["torque"]))
            rew.append(float(reward))
            failure = failure or bool(info.get("failure", False))
            done = terminated or truncated
        hold0 = env.unwrapped.task.link.holding_torque(theta0)
    finally:
        env.close()
    out = metrics.episode_metrics(np.array(t), np.array(theta), np.array(vt), np.array(vs), np.array(tau), target,
                                  theta0, rew, initial_torque=hold0)
    out.update(failure=failure, t=np.array(t), theta=np.array(theta), torque=np.array(tau))
    return out


#: the manoeuvres of the report (θ0, target) [rad]
REPORT_MANOEUVRES = {"paper_manoeuvre": (0.0, 0.5), "reverse": (0.5, 0.0), "large_up": (-0.3, 0.5)}
#: payloads of the offset-free report, as fractions of the link's mass
REPORT_PAYLOAD_RATIOS = (0.15, 0.3, 0.45)
#: the NMPC variants of the payload report: NMPCController kwargs by name
PAYLOAD_VARIANTS = {"nmpc": {}, "nmpc_observer": {"disturbance_observer": True},
                    "nmpc_observer_reg1": {"disturbance_observer": True, "regularisation": 1.0}}


def _percentiles(times: Sequence[float]) -> dict[str, float]:
    a = np.asarray(times) * 1e3
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(np.max(a))}


def report(horizon: int = 60, qp_solver: str = "daqp", manoeuvres: Mapping[str, tuple[float, float]] | None = None,
           payload_ratios: Sequence[float] = REPORT_PAYLOAD_RATIOS, frontier: bool = True, out=print) -> dict:
    """Measure the NMPC: solve times (median, p99 of the RTI steps; the first step apart), its metrics
    and return against `optimal.min_cost` and the LQR on `manoeuvres`, and with and without the
    disturbance observer on payload plants (nominal model). Returns the numbers it prints."""
    from .lqr import LQRController

    manoeuvres = dict(REPORT_MANOEUVRES if manoeuvres is None else manoeuvres)
    results: dict[str, Any] = {"horizon": horizon, "qp_solver": qp_solver, "manoeuvres": {}, "payload": {}}
    out(f"NMPC (RTI, horizon {horizon} steps = {horizon * 0.005:.3f} s, QP {qp_solver})")
    out(f"{'manoeuvre':16s} {'controller':10s} {'return':>9s} {'settle[s]':>9s} {'ratio':>6s} {'peak[mm]':>8s} "
        f"{'resid[mm]':>9s} {'err[mrad]':>9s} {'TV[N·m]':>8s} {'med[ms]':>7s} {'p99[ms]':>7s} {'first[ms]':>9s}")
    for name, (th0, tf) in manoeuvres.items():
        rows = {}
        nmpc = NMPCController(horizon=horizon, qp_solver=qp_solver)
        r = rollout(nmpc, th0, tf, reset=nmpc.reset)
        times = [rec.time for rec in nmpc.records]
        r["timing"] = {**_percentiles(times[1:]), "first_ms": times[0] * 1e3}
        rows["nmpc"] = r
        lqr = LQRController(None, tf)
        rows["lqr"] = rollout(lambda x, *_: float(lqr(x)), th0, tf)
        plan = optimal.min_cost(None, th0, tf, cache=True)
        rows["min_cost"] = rollout(lambda x, target, theta0, prev, _k=[0]: _play(plan.torques, _k), th0, tf)
        for ctrl, m in rows.items():
            if frontier:
                m["time_optimal_ratio"] = optimal.time_optimal_ratio(m["settling_time"], m["max_tip_deflection"],
                                                                     None, th0, tf)
            tm = m.get("timing", {})
            out(f"{name:16s} {ctrl:10s} {m['return']:9.3f} {_fmt(m['settling_time'], 9, 3)} "
                f"{_fmt(m.get('time_optimal_ratio'), 6, 3)} {m['max_tip_deflection'] * 1e3:8.1f} "
                f"{m['residual_tip_amplitude'] * 1e3:9.3f} {m['final_angle_error'] * 1e3:9.3f} "
                f"{m['torque_variation']:8.1f} {_fmt(tm.get('median_ms'), 7, 2)} {_fmt(tm.get('p99_ms'), 7, 2)} "
                f"{_fmt(tm.get('first_ms'), 9, 1)}")
        results["manoeuvres"][name] = {c: _plain(m) for c, m in rows.items()}
    th0, tf = manoeuvres.get("paper_manoeuvre", (0.0, 0.5))
    mass = LinkParams().density * LinkParams().area * LinkParams().length
    out(f"\nUnknown payload (nominal model), {th0:g} -> {tf:g} rad")
    for ratio in payload_ratios:
        plant = {"params": {"payload_mass": ratio * mass}}
        row = {}
        for ctrl, kwargs in (*PAYLOAD_VARIANTS.items(), ("lqr", None)):
            if kwargs is None:
                lqr = LQRController(None, tf)
                m = rollout(lambda x, *_: float(lqr(x)), th0, tf, plant)
            else:
                c = NMPCController(horizon=horizon, qp_solver=qp_solver, **kwargs)
                m = rollout(c, th0, tf, plant, reset=c.reset)
                m["disturbance"] = c.disturbance
            row[ctrl] = _plain(m)
            out(f"m_p = {ratio:.2f}·m ({ratio * mass:.3f} kg) {ctrl:20s} err {m['final_angle_error'] * 1e3:8.3f} mrad  "
                f"residual {m['residual_tip_amplitude'] * 1e3:7.3f} mm  settle {_fmt(m['settling_time'], 5, 3)} s  "
                f"return {m['return']:8.2f}" + (f"  d̂ {m['disturbance']:.3f} N·m" if "disturbance" in m else ""))
        results["payload"][ratio] = row
    out(f"\nOptions on {th0:g} -> {tf:g} rad (per-step solve time of the RTI steps; first step apart)")
    for label, kwargs in (*((f"QP {q}", {"qp_solver": q}) for q in QP_SOLVERS),
                          ("SX virtual machine (no C)", {"compile": False}),
                          ("regularisation 1", {"regularisation": 1.0})):
        c = NMPCController(horizon=horizon, **{"qp_solver": qp_solver, **kwargs})
        m = rollout(c, th0, tf, reset=c.reset)
        t = _percentiles([r.time for r in c.records[1:]])
        results.setdefault("options", {})[label] = {**_plain(m), **t, "first_ms": c.records[0].time * 1e3}
        out(f"{label:28s} median {t['median_ms']:6.2f} ms  p99 {t['p99_ms']:6.2f} ms  first "
            f"{c.records[0].time * 1e3:7.1f} ms  return {m['return']:8.3f}  settle {_fmt(m['settling_time'], 5, 3)} s")
    return results


def _play(torques: np.ndarray, k: list) -> float:
    u = float(torques[min(k[0], torques.size - 1)])
    k[0] += 1
    return u


def _fmt(v, width: int, digits: int) -> str:
    return f"{'-':>{width}s}" if v is None else f"{v:{width}.{digits}f}"


def _plain(m: Mapping[str, Any]) -> dict:
    return {k: v for k, v in m.items() if not isinstance(v, np.ndarray)}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flexlink_gym.nmpc", description=__doc__.split("\n")[0])
    parser.add_argument("--report", action="store_true", help="print the timings and the quality numbers")
    parser.add_argument("--horizon", type=int, default=60, help="prediction horizon [control steps]")
    parser.add_argument("--qp-solver", default="daqp", choices=QP_SOLVERS)
    parser.add_argument("--no-frontier", action="store_true", help="skip the time-optimal ratios (frontier solves)")
    args = parser.parse_args(argv)
    if args.horizon < 2:
        parser.error(f"--horizon={args.horizon} is invalid: expected a whole number >= 2")
    if not args.report:
        parser.print_help()
        return 0
    report(args.horizon, args.qp_solver, frontier=not args.no_frontier)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
