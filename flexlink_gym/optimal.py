"""Optimal control of the flexible link with CasADi: the physical limit of FlexLink-v0.

Both problems are transcribed by direct multiple shooting over the env's own discretisation: one
torque per `control_dt`, held over it (zero-order hold), and RK4 substeps of `sim_dt`. The
dynamics are written from the SAME coefficient row as the numba core (`core.pack`, read through
`core.layout`), with the equations of `core._accel` (`row_derivative`), so the CasADi step equals
`core.step` to rounding (tests/test_optimal.py holds it to 1e-10).

- `time_optimal(...)`: the shortest rest-to-rest move (whole control steps) that ends exactly at
  rest in static equilibrium at the target, with |τ| ≤ max_torque and |v_t| ≤ max_tip_deflection at
  every control step. It bisects on the number of control steps N; each N is a feasibility
  problem with Σ(Δτ)² as the regulariser (smooth torques, good conditioning), warm-started from
  the nearest solved N or from a rigid bang-bang move.
- `min_cost(...)`: the open-loop optimum over one episode of a per-step cost (an
  `objective` stage cost; the default is FlexLink-v0's own reward), with the env's torque limit
  and failure limits as constraints. `plan.ret` is the env's return of `plan.torques`.
- `frontier(...)`, `time_optimal_duration(...)`: the minimum time against the peak-deflection
  bound, cached on disk (`FLEXLINK_CACHE_DIR`, default ~/.cache/flexlink) so evaluation stays fast.

IPOPT (MUMPS) solves everything; nothing is printed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from . import objective
from .physics import core
from .physics.link import FlexibleLink
from .physics.params import LinkParams

try:
    import casadi as ca
except ImportError as exc:  # pragma: no cover - casadi is the `optimal` extra
    raise ImportError("flexlink_gym.optimal needs CasADi: pip install 'flexlink-gym[optimal]'") from exc

CACHE_VERSION = 1  # bump when a change alters cached results

# --- dynamics from a coefficient row ---------------------------------------------------------


def row_derivative(x, tau, cf, n: int, sin=math.sin, cos=math.cos) -> list:
    """ẋ of one state from a coefficient row: the equations of `core._accel`, on any scalar type.

    x: a sequence of 2+2n scalars [θ, a, θ̇, ȧ] (floats or CasADi SX); cf: a numeric row of
    `core.pack` (read through `core.layout`); returns a list of 2+2n scalars.
    """
    lay = core.layout(n)
    c_mc = cf[lay["M_c"]]
    c_k = cf[lay["K"]]
    c_c = cf[lay["C"]]
    c_minv = cf[lay["Minv"]]
    c_gam = cf[lay["gamma"]]
    c_mic = cf[lay["Minv_c"]]
    th, thd = x[0], x[n + 1]
    a = [x[1 + i] for i in range(n)]
    ad = [x[n + 2 + i] for i in range(n)]
    cth, sth = cos(th), sin(th)
    g = float(cf[core._GRAV])

    def dot(row, v):
        s = 0.0
        for j in range(n):
            if row[j] != 0.0:
                s = s + float(row[j]) * v[j]
        return s

    Mca = [dot(c_mc[i * n:(i + 1) * n], a) for i in range(n)]
    aMca = sum((a[i] * Mca[i] for i in range(1, n)), a[0] * Mca[0])
    aMcad = sum((ad[i] * Mca[i] for i in range(1, n)), ad[0] * Mca[0])
    gta = dot(c_gam, a)
    f_th = tau - 2.0 * thd * aMcad - float(cf[core._G]) * cth + g * sth * gta
    thd2 = thd * thd
    fa = [thd2 * Mca[i] - g * cth * float(c_gam[i]) - dot(c_k[i * n:(i + 1) * n], a)
          - dot(c_c[i * n:(i + 1) * n], ad) for i in range(n)]
    thdd = (f_th - dot(c_mic, fa)) / (float(cf[core._S0]) + aMca)
    out = [thd] + ad + [thdd] + [dot(c_minv[i * n:(i + 1) * n], fa) - float(c_mic[i]) * thdd for i in range(n)]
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


def step_function(coef_row: np.ndarray, control_dt: float = 0.005, sim_dt: float = 0.001) -> "ca.Function":
    """CasADi Function step(x (S,), τ) -> x after control_dt: RK4 substeps of sim_dt with τ held,
    from the coefficient row `coef_row` (P,) exactly as `core.step(x, τ, control_dt, substeps, row)`."""
    row = np.asarray(coef_row, dtype=float).ravel()
    n = core.n_from_row_size(row.size)
    substeps = _substeps(control_dt, sim_dt)
    S = 2 + 2 * n
    x = ca.SX.sym("x", S)
    tau = ca.SX.sym("tau")
    xn = _rk4([x[i] for i in range(S)], tau, row, n, control_dt / substeps, substeps, ca.sin, ca.cos)
    return ca.Function("step", [x, tau], [ca.vertcat(*xn)], ["x", "tau"], ["x_next"])


def _substeps(control_dt: float, sim_dt: float) -> int:
    ratio = control_dt / sim_dt
    k = int(round(ratio))
    if k < 1 or abs(ratio - k) > 1e-9 * ratio:
        raise ValueError(f"sim_dt={sim_dt!r} is invalid: it must divide control_dt={control_dt!r} a whole number of times")
    return k


# --- plans ------------------------------------------------------------------------------------


def raise_if_interrupted(stats: Mapping[str, Any]) -> None:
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


def _setup(params, theta0, target, max_torque, control_dt, sim_dt) -> _Setup:
    p = LinkParams.coerce(params)
    for name, v, positive in (("theta0", theta0, False), ("target", target, False), ("max_torque", max_torque, True),
                              ("control_dt", control_dt, True), ("sim_dt", sim_dt, True)):
        ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
        if not (ok and math.isfinite(float(v)) and (float(v) > 0 or not positive)):
            raise ValueError(f"{name}={v!r} is invalid: expected a finite number{' > 0' if positive else ''}")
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


# --- the multiple-shooting transcription -----------------------------------------------------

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
        Xn = F.map(N)(X[:, :-1], tau)
        defects = (Xn - X[:, 1:]) / ca.repmat(ca.DM(self.D), 1, N)
        tip = ca.DM(s.link.model.tip).T @ X[1:s.n + 1, :]
        self.Z, self.U, self.X, self.tau, self.tip = Z, U, X, tau, tip
        self.w = ca.vertcat(ca.vec(Z), ca.vec(U))
        self.g = [ca.vec(defects), ca.vec(tip)]
        self.lbg = [np.zeros(S * N), np.full(N + 1, -np.inf)]
        self.ubg = [np.zeros(S * N), np.full(N + 1, np.inf)]
        self.lbz = np.full((S, N + 1), -np.inf)
        self.ubz = np.full((S, N + 1), np.inf)
        self.lbz[:, 0] = self.ubz[:, 0] = s.x0 / self.D
        self.lbu = np.full(N, -1.0)
        self.ubu = np.full(N, 1.0)

    def tip_bound(self, bound: float | None, lo: int = 0) -> None:
        if bound is not None:
            self.lbg[1][lo:] = -bound
            self.ubg[1][lo:] = bound

    def fix_final(self, xf: np.ndarray) -> None:
        self.lbz[:, -1] = self.ubz[:, -1] = xf / self.D

    def solve(self, f, torques0: np.ndarray, states0: np.ndarray):
        nlp = {"x": self.w, "f": f, "g": ca.vertcat(*self.g)}
        solver = ca.nlpsol("solver", "ipopt", nlp, {"ipopt": dict(_IPOPT), "print_time": False, "expand": False})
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


# --- time-optimal -------------------------------------------------------------------------------

_TERMINAL_TOL = 1e-6  # replayed end state vs static rest at target (scaled units)


def _feasible_move(s: _Setup, N: int, bound: float | None, warm: np.ndarray, smooth: float = 1.0):
    """A rest-to-rest move in N steps, or None. Returns (torques, info)."""
    states0 = s.simulate(warm)
    tr = _Transcription(s, N, _scale(s, states0))
    tr.tip_bound(bound)
    tr.fix_final(s.xf)
    u = tr.U
    prev = ca.horzcat(ca.DM([[s.hold0 / s.max_torque]]), u[:, :-1])
    f = smooth * (ca.sumsqr(u - prev) + (s.hold_f / s.max_torque - u[0, -1]) ** 2)
    torques, fval, status, elapsed, iters = tr.solve(f, warm, states0)
    torques = np.clip(torques, -s.max_torque, s.max_torque)
    xs = s.simulate(torques)
    D = tr.D
    err = float(np.max(np.abs((xs[-1] - s.xf) / D)))
    tip = xs[:, 1:s.n + 1] @ s.link.model.tip
    over = 0.0 if bound is None else float(np.max(np.abs(tip)) - bound)
    ok = status in ("Solve_Succeeded", "Solved_To_Acceptable_Level") and err < _TERMINAL_TOL and over < 1e-7
    info = {"N": N, "status": status, "terminal_error": err, "bound_excess": over, "time": elapsed, "iters": iters}
    return (torques if ok else None), info


def _lower_steps(s: _Setup) -> int:
    """Steps that are certainly too few: a rigid body with |τ| ≤ τ_max, helped by all of gravity,
    needs T ≥ 2·sqrt(|Δθ|·J0 / (τ_max + G)); a safety factor 0.8 covers the elastic coordinates."""
    move = abs(s.target - s.theta0)
    if move == 0:
        return 0
    T = 0.8 * 2.0 * math.sqrt(move * s.link.model.J0 / (s.max_torque + abs(s.link.model.G)))
    return max(0, math.ceil(T / s.control_dt) - 1)


def _bisect(s: _Setup, bound: float | None, lo: int | None = None, hi: int | None = None,
            hi_torques: np.ndarray | None = None, max_steps: int = 1000, log: list | None = None):
    """Least N with a feasible move: lo is known infeasible (or None), hi known feasible (or None)."""
    log = [] if log is None else log
    lo = _lower_steps(s) if lo is None else lo
    best = (hi, hi_torques) if hi is not None and hi_torques is not None else (None, None)
    if best[0] is None:
        # grow from a guess until feasible
        rigid = 2.0 * math.sqrt(abs(s.target - s.theta0) * s.link.model.J0 / s.max_torque)
        N = max(lo + 1, math.ceil(1.25 * rigid / s.control_dt))
        if hi is not None:
            N = min(N, hi)
        while True:
            warm = _rigid_torques(s, N)
            tq, info = _feasible_move(s, N, bound, warm)
            log.append(info)
            if tq is not None:
                best = (N, tq)
                break
            lo = max(lo, N)
            if N >= max_steps:
                raise RuntimeError(f"no rest-to-rest move within {max_steps} steps (bound {bound!r})")
            N = min(max_steps, max(N + 1, int(math.ceil(N * 1.4))))
    while best[0] - lo > 1:
        N = (lo + best[0]) // 2
        tq, info = _feasible_move(s, N, bound, _resample(best[1], N))
        if tq is None and info["status"] != "Infeasible_Problem_Detected":  # a second chance from the rigid move
            tq, info2 = _feasible_move(s, N, bound, _rigid_torques(s, N))
            info = {**info2, "first": info}
        log.append(info)
        if tq is None:
            lo = N
        else:
            best = (N, tq)
    return best[0], best[1], lo, log


def time_optimal(params: LinkParams | Mapping[str, Any] | None = None, theta0: float = 0.0, target: float = 0.5,
                 max_torque: float = 50.0, max_tip_deflection: float | None = None, control_dt: float = 0.005,
                 sim_dt: float = 0.001, cache: bool | str | os.PathLike | None = False) -> Plan:
    """The shortest rest-to-rest move θ0 → target on the env's discretisation.

    Ends exactly at rest in static equilibrium at the target (θ = target, θ̇ = 0, ȧ = 0,
    a = cos(target)·q_s; the torque after the move is `plan.holding_torque`), with |τ| ≤ max_torque
    and |v_t| ≤ max_tip_deflection [m] at every control step (None: no bound). plan.duration is a
    whole number of control steps; plan.info has the bisection log and the bracket.
    cache: True (the default directory), a directory, or False: reuse and store solved moves.
    """
    if max_tip_deflection is not None:
        b = float(max_tip_deflection)
        if not (math.isfinite(b) and b > 0):
            raise ValueError(f"max_tip_deflection={max_tip_deflection!r} is invalid: expected None or a number > 0 [m]")
        max_tip_deflection = b
    s = _setup(params, theta0, target, max_torque, control_dt, sim_dt)
    if max_tip_deflection is not None:
        start = max(abs(s.link.tip_deflection(s.x0)), abs(s.link.tip_deflection(s.xf)))
        if start > max_tip_deflection:
            raise ValueError(f"max_tip_deflection={max_tip_deflection!r} is invalid: the static sag at the start or "
                             f"the target ({start:.4g} m) already exceeds it")
    store = _Cache(s, cache) if cache else None
    t0 = time.perf_counter()
    if store is not None:
        hit = store.get(max_tip_deflection)
        if hit is not None:
            return s.plan(np.asarray(hit["torques"]), solve_time=0.0,
                          info={"bracket": (hit["lower"], hit["steps"]), "cached": True,
                                "first_solve_time": hit.get("solve_time", 0.0)})
        lo, hi, hi_tq = store.bracket(max_tip_deflection)
    else:
        lo, hi, hi_tq = None, None, None
    N, tq, lo, log = _bisect(s, max_tip_deflection, lo, hi, hi_tq)
    elapsed = time.perf_counter() - t0
    plan = s.plan(tq, solve_time=elapsed, info={"bracket": (lo, N), "log": log, "cached": False,
                                                "first_solve_time": elapsed})
    if store is not None:
        store.put(max_tip_deflection, plan, lo)
    return plan


# --- the frontier and its cache -------------------------------------------------------------------


def cache_dir() -> Path:
    """FLEXLINK_CACHE_DIR, else ~/.cache/flexlink: where solved moves are cached."""
    return Path(os.environ.get("FLEXLINK_CACHE_DIR") or Path.home() / ".cache" / "flexlink")


def _bound_key(bound: float | None) -> str:
    return "none" if bound is None else repr(float(bound))


def _cache_file(where, kind: str, key: str) -> Path:
    """The cache file of problem `kind` for `key` (a JSON string of every input) under `where`
    (True: `cache_dir()`, or a directory)."""
    root = cache_dir() if where is True else Path(where)
    return root / kind / (hashlib.sha256(key.encode()).hexdigest()[:24] + ".json")


def _read_cached(path: Path, key: str) -> dict | None:
    """The cached record at `path` if it was stored for `key`, else None."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("key") == key else None


def _write_cached(path: Path, record: dict) -> None:
    """Stores `record` at `path` atomically (concurrent evaluations share the cache)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(record))
    os.replace(tmp, path)


class _Cache:
    """One JSON file per manoeuvre (keyed by every input): {bound: {steps, lower, peak, torques}}."""

    def __init__(self, s: _Setup, where):
        self.key = json.dumps({"v": CACHE_VERSION, "params": dataclasses.asdict(s.params), "theta0": s.theta0,
                               "target": s.target, "max_torque": s.max_torque, "control_dt": s.control_dt,
                               "sim_dt": s.sim_dt}, sort_keys=True, default=list)
        self.path = _cache_file(where, "time_optimal", self.key)

    def _load(self) -> dict:
        data = _read_cached(self.path, self.key)
        return data.get("moves", {}) if data is not None else {}

    def get(self, bound):
        return self._load().get(_bound_key(bound))

    def bracket(self, bound):
        """(lo infeasible, hi feasible, hi torques) from cached bounds: a tighter bound is never faster."""
        lo, hi, hi_tq = None, None, None
        for k, v in self._load().items():
            b = None if k == "none" else float(k)
            looser = b is None or (bound is not None and b >= bound)
            tighter = bound is None and b is None or (bound is not None and b is not None and b <= bound)
            if looser:
                lo = max(lo or 0, v["lower"])
            if tighter and (hi is None or v["steps"] < hi):
                hi, hi_tq = v["steps"], np.asarray(v["torques"])
        return lo, hi, hi_tq

    def put(self, bound, plan: Plan, lower: int) -> None:
        moves = self._load()
        moves[_bound_key(bound)] = {"steps": plan.steps, "lower": int(lower), "peak": plan.max_tip_deflection,
                                    "solve_time": plan.solve_time, "torques": plan.torques.tolist()}
        _write_cached(self.path, {"key": self.key, "moves": moves})


def time_optimal_duration(params=None, theta0: float = 0.0, target: float = 0.5, max_torque: float = 50.0,
                          max_tip_deflection: float | None = None, control_dt: float = 0.005, sim_dt: float = 0.001,
                          cache: bool | str | os.PathLike = True) -> float:
    """`time_optimal(...).duration` [s], using (and filling) the on-disk cache: cached bounds around
    max_tip_deflection bracket the bisection, and a bound at or above the unconstrained peak is the
    unconstrained duration."""
    if cache and max_tip_deflection is not None:
        free = time_optimal(params, theta0, target, max_torque, None, control_dt, sim_dt, cache=cache)
        if max_tip_deflection >= free.max_tip_deflection:
            return free.duration
    return time_optimal(params, theta0, target, max_torque, max_tip_deflection, control_dt, sim_dt,
                        cache=cache).duration


def time_optimal_ratio(settling_time: float | None, max_tip_deflection: float, params=None, theta0: float = 0.0,
                       target: float = 0.5, max_torque: float = 50.0, control_dt: float = 0.005,
                       sim_dt: float = 0.001, cache: bool | str | os.PathLike = True) -> float | None:
    """The `time_optimal_ratio` metric of a run (DESIGN §3): settling_time / the time-optimal
    duration of the same manoeuvre at the run's own max |v_t| [m]; None if it never settles (no
    solve then). A peak below the static sag (only possible for a run that never moves) is raised
    to it."""
    from . import metrics

    if settling_time is None:
        return None
    s = _setup(params, theta0, target, max_torque, control_dt, sim_dt)
    sag = max(abs(s.link.tip_deflection(s.x0)), abs(s.link.tip_deflection(s.xf)))
    bound = max(float(max_tip_deflection), sag * (1 + 1e-9))
    duration = time_optimal_duration(s.params, theta0, target, max_torque, bound, control_dt, sim_dt, cache=cache)
    return metrics.time_optimal_ratio(settling_time, duration)


@dataclass(frozen=True)
class Frontier:
    """Minimum rest-to-rest time against the bound on peak |v_t| (None: unconstrained first)."""

    bounds: tuple  # [m] or None
    durations: np.ndarray  # [s]
    peaks: np.ndarray  # max |v_t| of each plan [m]
    solve_times: np.ndarray  # [s] of the solve when it was first made (cached or not)
    theta0: float
    target: float
    cached: tuple = ()  # per bound: read from the cache

    def rows(self) -> list[dict]:
        return [{"bound_m": b, "duration_s": float(d), "peak_tip_deflection_m": float(p), "solve_time_s": float(t),
                 "cached": bool(c)}
                for b, d, p, t, c in zip(self.bounds, self.durations, self.peaks, self.solve_times,
                                         self.cached or (False,) * len(self.bounds))]


def frontier(params=None, theta0: float = 0.0, target: float = 0.5,
             bounds: Sequence[float | None] = (None, 0.13, 0.1, 0.08, 0.065, 0.05, 0.04, 0.03),
             max_torque: float = 50.0, control_dt: float = 0.005, sim_dt: float = 0.001,
             cache: bool | str | os.PathLike = True) -> Frontier:
    """Durations of `time_optimal` for each bound on peak |v_t| [m], solved loosest first so each
    solve is bracketed by the ones before it, and cached on disk."""
    order = sorted(bounds, key=lambda b: -math.inf if b is None else -b)
    plans = {}
    for b in order:
        plans[_bound_key(b)] = time_optimal(params, theta0, target, max_torque, b, control_dt, sim_dt, cache=cache)
    got = [plans[_bound_key(b)] for b in bounds]
    return Frontier(bounds=tuple(bounds), durations=np.array([p.duration for p in got]),
                    peaks=np.array([p.max_tip_deflection for p in got]),
                    solve_times=np.array([p.info.get("first_solve_time", p.solve_time) for p in got]),
                    theta0=float(theta0), target=float(target), cached=tuple(p.info.get("cached", False) for p in got))


def write_frontier_csv(front: Frontier, path, points: Mapping[str, tuple[float, float | None]] | None = None) -> None:
    """CSV of the frontier (kind=frontier) and of controllers' (max |v_t|, settling time) points."""
    lines = ["kind,name,bound_m,peak_tip_deflection_m,duration_s,solve_time_s"]
    for r in front.rows():
        b = "" if r["bound_m"] is None else f"{r['bound_m']:.6g}"
        lines.append(f"frontier,time_optimal,{b},{r['peak_tip_deflection_m']:.6g},{r['duration_s']:.6g},"
                     f"{r['solve_time_s']:.3g}")
    for name, (peak, settle) in (points or {}).items():
        lines.append(f"controller,{name},,{peak:.6g},{'' if settle is None else f'{settle:.6g}'},")
    Path(path).write_text("\n".join(lines) + "\n")


def plot_frontier(front: Frontier, points: Mapping[str, tuple[float, float | None]] | None, path) -> None:
    """Figure at `path`: minimum rest-to-rest time against the peak-deflection bound, with each
    controller's (max |v_t| [m], settling time [s] or None) point from `points`; controllers that
    never settle are drawn at the top edge. Needs matplotlib (the `plots` extra)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.4))
    pts = dict(points or {})
    order = np.argsort(front.peaks)
    peaks, durs = front.peaks[order] * 1e3, front.durations[order]
    right = max([peaks[-1]] + [1e3 * p for p, _ in pts.values()]) * 1.05
    # beyond the unconstrained peak the bound no longer binds: the frontier is flat
    px, py = np.append(peaks, right), np.append(durs, durs[-1])
    ax.plot(px, py, "k-", lw=1.6, label="time-optimal frontier")
    ax.plot(peaks, durs, "ko", ms=3)
    # certainly infeasible: below the duration of the next looser solved bound (tighter is never faster)
    ax.fill_between(px, 0, py, step="pre", color="0.9", label="infeasible")
    settled = [s for _, s in pts.values() if s is not None]
    top = max([durs.max()] + settled) * 1.15
    for name, (peak, settle) in pts.items():
        if settle is None:
            ax.plot(peak * 1e3, top * 0.97, "^", ms=7, label=f"{name} (never settles)")
        else:
            ax.plot(peak * 1e3, settle, "o", ms=7, label=name)
    ax.set_xlabel("peak tip deflection max |v_t| [mm]")
    ax.set_ylabel("rest-to-rest / settling time [s]")
    ax.set_ylim(0, top)
    ax.set_title(f"Time-optimal frontier, θ {front.theta0:g} → {front.target:g} rad")
    ax.set_xlim(0, right)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


# --- min-cost -------------------------------------------------------------------------------------

StageCost = Callable[..., Any]


def env_stage_cost(env_kwargs: Mapping[str, Any] | None = None):
    """(stage_cost, w, task): FlexLink-v0's own reward for these env kwargs, as an `objective` stage
    cost: −objective.band_cost with the task's `reward_weights`."""
    from . import task as task_mod

    t = task_mod.FlexLinkTask(**dict(env_kwargs or {}))
    return objective.band_cost, np.asarray(t.reward_weights, dtype=float), t


def stage_costs(stage_cost: StageCost, w, s_or_plan, states: np.ndarray, torques: np.ndarray, theta0: float,
                target: float, hold0: float, hold_f: float, tip_vec: np.ndarray, sag0: float, exp=np.exp) -> np.ndarray:
    """Per-step costs (K,) of a run (states (K+1, S), torques (K,)) in numpy: the env's −reward."""
    n = (states.shape[1] - 2) // 2
    x = states[1:]
    th, thd = x[:, 0], x[:, n + 1]
    tip = x[:, 1:n + 1] @ tip_vec
    vib = tip - np.cos(th) * sag0
    prev = np.concatenate([[hold0], torques[:-1]])
    return np.array([float(stage_cost(th[k] - target, vib[k], thd[k], tip[k], torques[k] - hold_f,
                                      torques[k] - prev[k], abs(target - theta0), w, exp))
                     for k in range(len(torques))])


def min_cost(params: LinkParams | Mapping[str, Any] | None = None, theta0: float = 0.0, target: float = 0.5,
             env_kwargs: Mapping[str, Any] | None = None, stage_cost: StageCost | None = None, weights=None,
             warm_start: np.ndarray | None = None, max_iter: int = 400, expand: bool = False,
             rigid_durations: Sequence[float] = (0.2, 0.25, 0.3),
             cache: bool | str | os.PathLike = False) -> Plan:
    """The open-loop optimum over one episode of Σ stage costs (default: FlexLink-v0's own reward).

    The episode is that of FlexLink-v0 made with `env_kwargs` (params given here override its
    `params`), from rest in static equilibrium at θ0. stage_cost: an `objective` stage cost
    (default: the env's own reward, `env_stage_cost`); weights: its `w` (default: the env's for
    the env's cost, `objective.band_weights(max_torque=...)` for band_cost otherwise). The torque limit and the
    env's failure limits (|v_t| ≤ 0.5 L, |θ̇| ≤ 20 rad/s) are constraints, so the plan never fails.
    warm_start: initial torques (episode steps,), or several as rows (starts, episode steps)
    (default: rigid bang-bang moves, with gravity feedforward, over each of `rigid_durations` [s]).
    The problem is not convex (the band costs are not): IPOPT runs from each start and the best
    return is kept (plan.info["starts"] has each start's return).
    plan.torques (episode steps,), plan.ret = −Σ cost = the return the env gives those torques
    (with the default cost). cache: True (the default directory), a directory, or False: with the
    default starts, reuse and store the optimum's torques (keyed by every input).
    """
    kw = dict(env_kwargs or {})
    if params is not None:
        kw["params"] = params
    env_cost, env_w, t = env_stage_cost(kw)
    if stage_cost is None:
        stage_cost, weights = env_cost, (env_w if weights is None else weights)
    elif weights is None:
        if stage_cost is env_cost:
            weights = env_w
        elif stage_cost is objective.band_cost:
            weights = objective.band_weights(max_torque=t.max_torque)
        else:
            raise ValueError("weights=None is invalid with a custom stage_cost: pass its w")
    weights = np.asarray(weights, dtype=float)
    s = _setup(t.params, theta0, target, t.max_torque, t.control_dt, t.sim_dt)
    K = t.episode_steps
    if warm_start is None:
        starts = []
        for d in rigid_durations:
            N = min(K, max(1, int(round(d / s.control_dt))))
            starts.append(np.concatenate([_rigid_torques(s, N), np.full(K - N, s.hold_f)]))
    else:
        starts = np.atleast_2d(np.asarray(warm_start, dtype=float))
        if starts.shape[1] != K:
            raise ValueError(f"warm_start has {starts.shape[1]} torques: expected {K} (one per episode step)")
    store = None
    if cache and warm_start is None:
        key = json.dumps({"v": CACHE_VERSION, "problem": "min_cost", "params": dataclasses.asdict(s.params),
                          "theta0": s.theta0, "target": s.target, "max_torque": s.max_torque,
                          "control_dt": s.control_dt, "sim_dt": s.sim_dt, "steps": K,
                          "cost": getattr(stage_cost, "__qualname__", repr(stage_cost)), "weights": weights.tolist(),
                          "starts": [float(d) for d in rigid_durations], "max_iter": max_iter}, sort_keys=True,
                         default=list)
        store = _cache_file(cache, "min_cost", key)
        hit = _read_cached(store, key)
        if hit is not None:
            plan = s.plan(np.asarray(hit["torques"]))
            costs = stage_costs(stage_cost, weights, s, plan.states, plan.torques, s.theta0, s.target, s.hold0,
                                s.hold_f, s.link.model.tip, float(s.link.model.tip @ s.link.model.static_coordinates))
            return dataclasses.replace(plan, ret=-float(costs.sum()), solve_time=0.0,
                                       info={"cached": True, "costs": costs, "first_solve_time": hit.get("solve_time")})
    solve = _min_cost_solver(s, K, stage_cost, weights, max_iter, expand)
    best, tried, elapsed = None, [], 0.0
    for ws in starts:
        plan, info = solve(ws)
        elapsed += info["time"]
        tried.append(plan.ret)
        if best is None or plan.ret > best[0].ret:
            best = (plan, info)
    plan, info = best
    if store is not None:
        _write_cached(store, {"key": key, "torques": plan.torques.tolist(), "solve_time": elapsed})
    return dataclasses.replace(plan, solve_time=elapsed, info={**info, "starts": tried, "cached": False})


def _min_cost_solver(s: _Setup, K: int, stage_cost, weights, max_iter: int, expand: bool):
    """A function warm-start torques -> (plan, info) for the min-cost problem over K steps."""
    from . import task as task_mod

    tr = _Transcription(s, K, _scale(s, s.simulate(_rigid_torques(s, min(K, 60)))))
    tr.tip_bound(task_mod.DEFLECTION_LIMIT * s.params.length * (1 - 1e-6))
    rate_lim = task_mod.HUB_RATE_LIMIT * (1 - 1e-6)
    tr.lbz[s.n + 1, 1:] = -rate_lim / tr.D[s.n + 1]
    tr.ubz[s.n + 1, 1:] = rate_lim / tr.D[s.n + 1]
    X, tau = tr.X, tr.tau
    n = s.n
    tip_vec = s.link.model.tip
    sag0 = float(tip_vec @ s.link.model.static_coordinates)
    prev = ca.horzcat(ca.DM([[s.hold0]]), tau[:, :-1])
    # one symbolic stage, mapped over the episode
    xs_ = ca.SX.sym("x", s.S)
    t_ = ca.SX.sym("t")
    tp_ = ca.SX.sym("tp")
    tip_ = ca.dot(ca.DM(tip_vec), xs_[1:n + 1])
    c_ = stage_cost(xs_[0] - s.target, tip_ - ca.cos(xs_[0]) * sag0, xs_[n + 1], tip_, t_ - s.hold_f, t_ - tp_,
                    abs(s.target - s.theta0), weights, ca.exp)
    stage = ca.Function("stage", [xs_, t_, tp_], [c_])
    f = ca.sum2(stage.map(K)(X[:, 1:], tau, prev))
    opts = dict(_IPOPT, max_iter=max_iter, tol=1e-9)
    nlp = {"x": tr.w, "f": f, "g": ca.vertcat(*tr.g)}
    solver = ca.nlpsol("solver", "ipopt", nlp, {"ipopt": opts, "print_time": False, "expand": expand})
    lbx = np.concatenate([tr.lbz.ravel(order="F"), tr.lbu])
    ubx = np.concatenate([tr.ubz.ravel(order="F"), tr.ubu])

    def solve(warm: np.ndarray):
        warm = np.clip(np.asarray(warm, dtype=float), -s.max_torque, s.max_torque)
        z0 = (s.simulate(warm) / tr.D).T
        w0 = np.concatenate([z0.ravel(order="F"), warm / s.max_torque])
        t0 = time.perf_counter()
        sol = solver(x0=np.clip(w0, lbx, ubx), lbx=lbx, ubx=ubx, lbg=np.concatenate(tr.lbg),
                     ubg=np.concatenate(tr.ubg))
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        raise_if_interrupted(stats)
        plan = s.plan(np.asarray(sol["x"]).ravel()[s.S * (K + 1):] * s.max_torque)
        costs = stage_costs(stage_cost, weights, s, plan.states, plan.torques, s.theta0, s.target, s.hold0,
                            s.hold_f, tip_vec, sag0)
        info = {"status": stats.get("return_status", ""), "iters": stats.get("iter_count", -1),
                "objective": float(sol["f"]), "costs": costs, "time": elapsed}
        return dataclasses.replace(plan, ret=-float(costs.sum()), solve_time=elapsed), info

    return solve


# --- the objective's optimum, checked against the frontier ----------------------------------------

#: manoeuvres on which the objective's optimum is checked (θ0, target) [rad]
CHECK_MANOEUVRES = {"paper_manoeuvre": (0.0, 0.5), "reverse": (0.5, 0.0), "large_up": (-0.3, 0.5)}


def optimum_properties(stage_cost: StageCost | None = None, weights=None, manoeuvres=None,
                       env_kwargs: Mapping[str, Any] | None = None, cache: bool | str | os.PathLike = True) -> dict:
    """For each manoeuvre {name: (θ0, target)}: the `min_cost` optimum of the stage cost and its
    settling time, peak |v_t|, torque variation, residual vibration and time-optimal ratio (the
    duration of `time_optimal` at its own peak, from the cached frontier), as in DESIGN §3."""
    from . import metrics

    kw = dict(env_kwargs or {})
    out = {}
    for name, (theta0, target) in (manoeuvres or CHECK_MANOEUVRES).items():
        plan = min_cost(None, theta0, target, kw, stage_cost, weights)
        m = metrics.episode_metrics(plan.t, plan.states[:, 0], plan.tip_deflection, plan.static_tip_deflection,
                                    plan.torques, target, theta0, initial_torque=plan.initial_torque)
        s = _setup(kw.get("params"), theta0, target, kw.get("max_torque", 50.0), kw.get("control_dt", 0.005),
                   kw.get("sim_dt", 0.001))
        t0 = time.perf_counter()
        duration = time_optimal_duration(s.params, theta0, target, s.max_torque, m["max_tip_deflection"],
                                         s.control_dt, s.sim_dt, cache=cache)
        out[name] = {"return": plan.ret, "settling_time": m["settling_time"],
                     "max_tip_deflection": m["max_tip_deflection"], "torque_variation": m["torque_variation"],
                     "residual_tip_amplitude": m["residual_tip_amplitude"], "time_optimal_duration": duration,
                     "time_optimal_ratio": metrics.time_optimal_ratio(m["settling_time"], duration),
                     "min_cost_solve_s": plan.solve_time, "time_optimal_solve_s": time.perf_counter() - t0}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m flexlink_gym.optimal [frontier|objective [--cost band|v0|env]]`: print the paper
    manoeuvre's time-optimal frontier, or the min-cost optimum of a stage cost (default
    `objective.band_cost` with its recommended weights) on the check manoeuvres, against the frontier."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m flexlink_gym.optimal", description=main.__doc__)
    ap.add_argument("what", choices=("frontier", "objective"), nargs="?", default="objective")
    ap.add_argument("--cost", choices=("band", "v0", "env"), default="band",
                    help="stage cost of `objective`: band_cost, the v0 saturated squares, or the env's own reward")
    args = ap.parse_args(argv)
    if args.what == "frontier":
        front = frontier()
        for r in front.rows():
            b = "none" if r["bound_m"] is None else f"{1e3 * r['bound_m']:.0f} mm"
            print(f"bound {b:>7}: {r['duration_s']:.3f} s (peak {1e3 * r['peak_tip_deflection_m']:.1f} mm, "
                  f"solve {r['solve_time_s']:.1f} s{', cached' if r['cached'] else ''})")
        return 0
    cost, w = {"band": (objective.band_cost, None), "v0": (objective.v0_cost, objective.v0_weights()),
               "env": (None, None)}[args.cost]
    for name, r in optimum_properties(cost, w).items():
        st = "never" if r["settling_time"] is None else f"{r['settling_time']:.3f} s"
        ratio = "-" if r["time_optimal_ratio"] is None else f"{r['time_optimal_ratio']:.3f}"
        print(f"{name:>16}: settles {st}, ratio {ratio} (frontier {r['time_optimal_duration']:.3f} s at its peak), "
              f"peak {1e3 * r['max_tip_deflection']:.1f} mm, TV {r['torque_variation']:.0f} N·m, "
              f"residual {1e3 * r['residual_tip_amplitude']:.3f} mm, return {r['return']:.2f}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
