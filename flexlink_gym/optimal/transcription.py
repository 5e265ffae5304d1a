"""The multiple-shooting transcription of FlexLink's optimal-control problems.

The dynamics are written from the SAME coefficient row as the numba core (`core.pack`, read through
`core.layout`), with the equations of `core._accel` (`row_derivative`), so the CasADi step equals
`core.step` to rounding. One torque per `control_dt`, held over it (zero-order hold), and RK4
substeps of `sim_dt`. `_setup` validates a manoeuvre; `_Transcription` holds the scaled NLP.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .. import task as task_mod
from ..defaults import CONTROL_DT, SIM_DT
from ..physics import core
from ..physics.checks import check_real
from ..physics.link import FlexibleLink
from ..physics.params import LinkParams

try:
    import casadi as ca
except ImportError as exc:  # pragma: no cover - casadi is the `optimal` extra
    raise ImportError("flexlink_gym.optimal needs CasADi: pip install 'flexlink-gym[optimal]'") from exc


def row_derivative(x, tau, cf, n: int, sin=math.sin, cos=math.cos) -> list:
    """ẋ of one state from a coefficient row: the equations of `core._accel`, on any scalar type.

    x: a sequence of 2+2n scalars [θ, a, θ̇, ȧ] (floats or CasADi SX); cf: a row of `core.pack`
    (read through `core.layout`), numeric (its zero entries are skipped) or a CasADi SX vector (P,)
    (a parametric plant: one function serves every link with n coordinates); returns 2+2n scalars.
    """
    lay = core.layout(n)
    numeric = isinstance(cf, np.ndarray)

    def entries(sl):
        return [float(v) for v in cf[sl]] if numeric else [cf[i] for i in range(sl.start, sl.stop)]

    def scalar(i):
        return float(cf[i]) if numeric else cf[i]

    c_mc, c_k, c_c = entries(lay["M_c"]), entries(lay["K"]), entries(lay["C"])
    c_minv, c_gam, c_mic = entries(lay["Minv"]), entries(lay["gamma"]), entries(lay["Minv_c"])
    th, thd = x[0], x[n + 1]
    a = [x[1 + i] for i in range(n)]
    ad = [x[n + 2 + i] for i in range(n)]
    cth, sth = cos(th), sin(th)
    g = scalar(core.GRAVITY_SLOT)

    def dot(row, v):
        s = 0.0
        for j in range(n):
            if not numeric or row[j] != 0.0:
                s = s + row[j] * v[j]
        return s

    Mca = [dot(c_mc[i * n:(i + 1) * n], a) for i in range(n)]
    aMca = sum((a[i] * Mca[i] for i in range(1, n)), a[0] * Mca[0])
    aMcad = sum((ad[i] * Mca[i] for i in range(1, n)), ad[0] * Mca[0])
    gta = dot(c_gam, a)
    f_th = tau - 2.0 * thd * aMcad - scalar(core.GRAVITY_MOMENT_SLOT) * cth + g * sth * gta
    thd2 = thd * thd
    fa = [thd2 * Mca[i] - g * cth * c_gam[i] - dot(c_k[i * n:(i + 1) * n], a)
          - dot(c_c[i * n:(i + 1) * n], ad) for i in range(n)]
    thdd = (f_th - dot(c_mic, fa)) / (scalar(core.S0_SLOT) + aMca)
    out = [thd] + ad + [thdd] + [dot(c_minv[i * n:(i + 1) * n], fa) - c_mic[i] * thdd for i in range(n)]
    return out


def _rk4(x, tau, cf, n, h, substeps, sin, cos):
    x = list(x)
    S = len(x)
    for _ in range(substeps):
        k1 = row_derivative(x, tau, cf, n, sin, cos)
        k2 = row_derivative([x[i] + 0.5 * h * k1[i] for i in range(S)], tau, cf, n, sin, cos)
        k3 = row_derivative([x[i] + 0.5 * h * k2[i] for i in range(S)], tau, cf, n, sin, cos)
        k4 = row_derivative([x[i] + h * k3[i] for i in range(S)], tau, cf, n, sin, cos)
        x = [x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in range(S)]
    return x


_STEP_FUNCTIONS: dict = {}  # (row bytes, control_dt, sim_dt) -> step_function, the last few built
_STEP_FUNCTIONS_KEPT = 32


def step_function(coef_row: np.ndarray, control_dt: float = CONTROL_DT, sim_dt: float = SIM_DT) -> "ca.Function":
    """CasADi Function step(x (S,), τ) -> x after control_dt: RK4 substeps of sim_dt with τ held,
    from the coefficient row `coef_row` (P,) exactly as `core.step(x, τ, control_dt, substeps, row)`.
    Built once per row and time steps in a process (~60 ms each), then reused."""
    row = np.asarray(coef_row, dtype=float).ravel()
    key = (row.tobytes(), float(control_dt), float(sim_dt))
    if key not in _STEP_FUNCTIONS:
        if len(_STEP_FUNCTIONS) >= _STEP_FUNCTIONS_KEPT:
            _STEP_FUNCTIONS.pop(next(iter(_STEP_FUNCTIONS)))
        _STEP_FUNCTIONS[key] = _build_step_function(row, control_dt, sim_dt)
    return _STEP_FUNCTIONS[key]


def _build_step_function(row: np.ndarray, control_dt: float, sim_dt: float) -> "ca.Function":
    n = core.n_from_row_size(row.size)
    substeps = _substeps(control_dt, sim_dt)
    S = 2 + 2 * n
    x = ca.SX.sym("x", S)
    tau = ca.SX.sym("tau")
    xn = _rk4([x[i] for i in range(S)], tau, row, n, control_dt / substeps, substeps, ca.sin, ca.cos)
    return ca.Function("step", [x, tau], [ca.vertcat(*xn)], ["x", "tau"], ["x_next"])


def plant_step_function(n: int, control_dt: float = CONTROL_DT, sim_dt: float = SIM_DT) -> "ca.Function":
    """CasADi Function step(x (S,), τ, row (P,)) -> x after control_dt, the plant's coefficient row an
    input: `step_function(row)` for every link with n elastic coordinates (no zero entry skipped)."""
    substeps = _substeps(control_dt, sim_dt)
    S = 2 + 2 * n
    x = ca.SX.sym("x", S)
    tau = ca.SX.sym("tau")
    row = ca.SX.sym("row", core.row_size(n))
    xn = _rk4([x[i] for i in range(S)], tau, row, n, control_dt / substeps, substeps, ca.sin, ca.cos)
    return ca.Function("plant_step", [x, tau, row], [ca.vertcat(*xn)], ["x", "tau", "row"], ["x_next"])


def _substeps(control_dt: float, sim_dt: float) -> int:
    ratio = control_dt / sim_dt
    k = int(round(ratio))
    if k < 1 or abs(ratio - k) > 1e-9 * ratio:
        raise ValueError(f"sim_dt={sim_dt!r} is invalid: it must divide control_dt={control_dt!r} a whole number of times")
    return k


def raise_if_interrupted(stats) -> None:
    """KeyboardInterrupt when IPOPT stopped on Ctrl-C: CasADi catches the signal, warns
    KeyboardInterruptException and returns the unfinished iterate (status NonIpopt_Exception_Thrown
    with CasADi 3.8, User_Requested_Stop in others), which must be neither used nor cached."""
    if stats.get("return_status") in ("User_Requested_Stop", "NonIpopt_Exception_Thrown"):
        raise KeyboardInterrupt


@dataclass(frozen=True)
class Plan:
    """An open-loop torque plan and the states the core reaches with it.

    torques (N,) [N·m], one per control step; states (N+1, 2+2n) [θ, a, θ̇, ȧ] from replaying the
    torques through `core.step` from rest in static equilibrium at θ0; duration = N·control_dt [s]
    (for `time_optimal`, the move; for `min_cost`, the episode).
    """

    torques: np.ndarray
    states: np.ndarray
    control_dt: float
    theta0: float
    target: float
    tip_deflection: np.ndarray  # (N+1,) v_t [m]
    static_tip_deflection: np.ndarray  # (N+1,) v_s(θ) [m]
    holding_torque: float  # τ_hold(target) [N·m]: the torque after the move
    initial_torque: float  # τ_hold(θ0) [N·m]: the torque before the move
    ret: float | None = None  # min_cost: the env's return of the torques
    solve_time: float = 0.0  # wall time of the solve(s) [s]
    info: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(self.torques.size)

    @property
    def duration(self) -> float:
        return self.steps * self.control_dt

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.steps + 1) * self.control_dt

    @property
    def max_tip_deflection(self) -> float:
        return float(np.max(np.abs(self.tip_deflection)))

    def padded_torques(self, steps: int) -> np.ndarray:
        """The torques followed by the holding torque at the target, `steps` long (an episode)."""
        if steps < self.steps:
            raise ValueError(f"steps={steps!r} is shorter than the plan ({self.steps} steps)")
        return np.concatenate([self.torques, np.full(steps - self.steps, self.holding_torque)])


@dataclass
class _Setup:
    params: LinkParams
    link: FlexibleLink
    coef: np.ndarray  # (P,)
    n: int
    control_dt: float
    sim_dt: float
    substeps: int
    theta0: float
    target: float
    x0: np.ndarray
    xf: np.ndarray
    hold0: float
    hold_f: float
    max_torque: float

    @property
    def S(self) -> int:
        return 2 + 2 * self.n

    def simulate(self, torques: np.ndarray) -> np.ndarray:
        xs = np.empty((torques.size + 1, self.S))
        xs[0] = self.x0
        x = self.x0[None].copy()
        buf = np.empty(1)
        row = self.coef[None]
        for k, tau in enumerate(torques):
            buf[0] = tau
            core.step_inplace(x, buf, self.control_dt, self.substeps, row)
            xs[k + 1] = x[0]
        return xs

    def plan(self, torques, ret=None, solve_time=0.0, info=None) -> Plan:
        torques = np.clip(np.asarray(torques, dtype=float), -self.max_torque, self.max_torque)
        xs = self.simulate(torques)
        tip = xs[:, 1:self.n + 1] @ self.link.model.tip
        return Plan(torques=torques, states=xs, control_dt=self.control_dt, theta0=self.theta0, target=self.target,
                    tip_deflection=tip, static_tip_deflection=self.link.static_tip_deflection(xs[:, 0]),
                    holding_torque=self.hold_f, initial_torque=self.hold0, ret=ret, solve_time=solve_time,
                    info=info or {})


def _check_angle(name: str, value) -> float:
    """An angle [rad] in the task's range [-ANGLE_LIMIT, ANGLE_LIMIT] (the env rejects any other)."""
    return check_real(name, value, -task_mod.ANGLE_LIMIT, task_mod.ANGLE_LIMIT, unit="rad")


def _setup(params, theta0, target, max_torque, control_dt, sim_dt) -> _Setup:
    p = LinkParams.coerce(params)
    theta0, target = _check_angle("theta0", theta0), _check_angle("target", target)
    max_torque = check_real("max_torque", max_torque, 0.0, low_open=True, unit="N·m")
    control_dt = check_real("control_dt", control_dt, 0.0, low_open=True, unit="s")
    sim_dt = check_real("sim_dt", sim_dt, 0.0, low_open=True, unit="s")
    link = FlexibleLink(p)
    substeps = _substeps(control_dt, sim_dt)
    hold0, hold_f = link.holding_torque(float(theta0)), link.holding_torque(float(target))
    if max(abs(hold0), abs(hold_f)) >= max_torque:
        raise ValueError(f"max_torque={max_torque!r} is invalid: it cannot hold the link at rest "
                         f"(holding torques {hold0:.4g}, {hold_f:.4g} N·m)")
    return _Setup(params=p, link=link, coef=link.coef[0].copy(), n=link.n, control_dt=float(control_dt),
                  sim_dt=float(control_dt) / substeps, substeps=substeps, theta0=float(theta0), target=float(target),
                  x0=link.static_state(float(theta0)), xf=link.static_state(float(target)), hold0=hold0,
                  hold_f=hold_f, max_torque=float(max_torque))


_IPOPT = {"print_level": 0, "sb": "yes", "tol": 1e-10, "constr_viol_tol": 1e-10, "acceptable_tol": 1e-7,
          "acceptable_constr_viol_tol": 1e-9, "max_iter": 400, "mu_strategy": "adaptive"}


class _Transcription:
    """Scaled decision variables w = [z (S·(N+1)), u (N)], x_k = D z_k, τ_k = τ_max u_k.

    g = [defects (S·N), v_t at steps 0..N (N+1)]; x_0 is fixed by the variable bounds.
    """

    def __init__(self, s: _Setup, N: int, scale: np.ndarray):
        self.s, self.N = s, N
        S = s.S
        self.D = np.asarray(scale, dtype=float)
        F = step_function(s.coef, s.control_dt, s.sim_dt)
        Z = ca.MX.sym("z", S, N + 1)
        U = ca.MX.sym("u", 1, N)
        X = Z * ca.repmat(ca.DM(self.D), 1, N + 1)
        tau = U * s.max_torque
        self.Z, self.U, self.X, self.tau = Z, U, X, tau
        self.w = ca.vertcat(ca.vec(Z), ca.vec(U))
        self.g = self.constraints(F.map(N)(X[:, :-1], tau))
        self.lbg = [np.zeros(S * N), np.full(N + 1, -np.inf)]
        self.ubg = [np.zeros(S * N), np.full(N + 1, np.inf)]
        self.lbz = np.full((S, N + 1), -np.inf)
        self.ubz = np.full((S, N + 1), np.inf)
        self.lbz[:, 0] = self.ubz[:, 0] = s.x0 / self.D
        self.lbu = np.full(N, -1.0)
        self.ubu = np.full(N, 1.0)

    def constraints(self, Xn: "ca.MX") -> list:
        """g = [defects (S·N), v_t at steps 0..N] from Xn (S, N), the states the step reaches
        from x_0..x_{N-1}."""
        D = ca.repmat(ca.DM(self.D), 1, self.N)
        return [ca.vec((Xn - self.X[:, 1:]) / D), ca.vec(ca.DM(self.s.link.model.tip).T @ self.X[1:self.s.n + 1, :])]

    def tip_bound(self, bound: float | None, lo: int = 0) -> None:
        if bound is not None:
            self.lbg[1][lo:] = -bound
            self.ubg[1][lo:] = bound

    def fix_final(self, xf: np.ndarray) -> None:
        self.lbz[:, -1] = self.ubz[:, -1] = xf / self.D

    def solve(self, f, torques0: np.ndarray, states0: np.ndarray, max_wall_time: float | None = None,
              max_iter: int | None = None, hessian: str = "objective"):
        from .derivatives import nlp_options

        nlp = {"x": self.w, "f": f, "g": ca.vertcat(*self.g)}
        opts = dict(_IPOPT)
        if max_wall_time is not None:
            opts["max_wall_time"] = max(1e-3, float(max_wall_time))
        if max_iter is not None:
            opts["max_iter"] = int(max_iter)
        solver = ca.nlpsol("solver", "ipopt", nlp, {"ipopt": opts, "print_time": False, "expand": False,
                                                    **nlp_options(self, f, hessian)})
        z0 = (np.clip(states0, self.lbz.T * self.D, self.ubz.T * self.D) / self.D).T
        w0 = np.concatenate([z0.ravel(order="F"), np.clip(torques0 / self.s.max_torque, -1, 1)])
        lbx = np.concatenate([self.lbz.ravel(order="F"), self.lbu])
        ubx = np.concatenate([self.ubz.ravel(order="F"), self.ubu])
        t0 = time.perf_counter()
        sol = solver(x0=w0, lbx=lbx, ubx=ubx, lbg=np.concatenate(self.lbg), ubg=np.concatenate(self.ubg))
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        raise_if_interrupted(stats)
        w = np.asarray(sol["x"]).ravel()
        S, N = self.s.S, self.N
        torques = w[S * (N + 1):] * self.s.max_torque
        return torques, float(sol["f"]), stats.get("return_status", ""), elapsed, int(stats.get("iter_count", -1))


def _scale(s: _Setup, states: np.ndarray | None = None) -> np.ndarray:
    """Variable scales: ~typical magnitudes of each state (from a reference run when given)."""
    n = s.n
    a_ref = np.maximum(np.abs(s.link.model.static_coordinates), 1e-3)
    omega = s.link.highest_frequency
    D = np.concatenate([[1.0], a_ref, [5.0], omega * a_ref])
    if states is not None:
        D = np.maximum(D, np.max(np.abs(states), axis=0))
    return D


def _rigid_torques(s: _Setup, N: int) -> np.ndarray:
    """Rigid bang-bang rest-to-rest move over N steps with gravity feedforward (clipped)."""
    T = N * s.control_dt
    move = s.target - s.theta0
    tm = (np.arange(N) + 0.5) * s.control_dt
    acc = 4.0 * move / T**2
    th = np.where(tm < T / 2, s.theta0 + 0.5 * acc * tm**2, s.target - 0.5 * acc * (T - tm) ** 2)
    tau = np.where(tm < T / 2, acc, -acc) * s.link.model.J0 + s.link.holding_torque(th)
    return np.clip(tau, -s.max_torque, s.max_torque)


def _resample(torques: np.ndarray, N: int) -> np.ndarray:
    M = torques.size
    src = (np.arange(M) + 0.5) / M
    dst = (np.arange(N) + 0.5) / N
    return np.interp(dst, src, torques)
