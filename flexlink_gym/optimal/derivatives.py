"""The derivatives IPOPT asks for, built from the structure of the multiple-shooting NLP.

By default CasADi differentiates the whole NLP on its virtual machine: the Hessian of the
Lagrangian by forward-over-reverse through 200 mapped RK4 steps (~20 ms an evaluation, 60 % of a
solve) and the constraint Jacobian by forward sweeps (~10 ms, 30 %). Two faster sources:

- `hessian="objective"`: the Hessian of the objective alone, λ_f·∇²f, with the curvature of the
  dynamics (Σ λ_g·∇²g) left out. The constraint Jacobian and the gradient stay exact, so a
  converged point satisfies the same KKT conditions to the same tolerance; only the Newton steps
  differ (IPOPT's inertia correction keeps them descent directions). The flexible link is close
  to linear over a control step (its nonlinearity is gravity's cos θ and the centrifugal terms),
  so the dropped term is small and IPOPT needs about as many iterations; each costs ~0.4 ms.
- the constraint Jacobian from the Jacobian of ONE control step, ∂x_{k+1}/∂[x_k, τ_k] (S×(S+1),
  the plant's coefficient row an input), compiled to C once per (n, control_dt, sim_dt) and
  cached on disk (`compiled.compiled_function`, ~2 s of gcc the first time), mapped over the
  horizon and scattered into the NLP's sparsity with the constant entries (−1 of x_{k+1}, the tip
  rows). It equals CasADi's own Jacobian to rounding (tests/test_optimal_fast.py) and evaluates
  ~6× faster. Without a C compiler the same step Jacobian runs on the virtual machine.

`time_optimal` and `frontier` use "objective" by default: every frontier duration is the
reference's (tests/test_optimal_derivatives.py, `python -m flexlink_gym.bench --optimal`). `min_cost`
keeps "exact" by default, because its problem is not convex and the other Newton steps often reach
another local optimum (better or worse by a few per cent; see its docstring).

`nlp_options(tr, f, hessian)` returns the `nlpsol` options ("jac_g", and "hess_lag" unless
hessian="exact", CasADi's own Hessian of the full Lagrangian, the reference).
"""

from __future__ import annotations

import numpy as np

from ..physics import core
from .transcription import _Transcription, ca, plant_step_function

HESSIANS = ("objective", "exact")  # hessian= of min_cost / time_optimal (see the module docstring)
_STEP_JACOBIANS: dict = {}  # (what, n, control_dt, sim_dt) -> the (compiled) step or its Jacobian, per process


def check_hessian(hessian) -> str:
    if hessian not in HESSIANS:
        raise ValueError(f"hessian={hessian!r} is invalid: expected one of {', '.join(map(repr, HESSIANS))}")
    return hessian


def step_jacobian(n: int, control_dt: float, sim_dt: float) -> "ca.Function":
    """J(x (S,), τ, row (P,)) -> the S·(S+1) entries of ∂x_next/∂[x, τ] of `plant_step_function`,
    column by column (dense), as compiled C when a C compiler exists."""
    key = ("step_jacobian", int(n), float(control_dt), float(sim_dt))
    if key not in _STEP_JACOBIANS:
        from .compiled import compiled_function

        S = 2 + 2 * n
        F = plant_step_function(n, control_dt, sim_dt)
        x, tau, row = ca.SX.sym("x", S), ca.SX.sym("tau"), ca.SX.sym("row", core.row_size(n))
        J = ca.densify(ca.jacobian(F(x, tau, row), ca.vertcat(x, tau)))
        fn = ca.Function(f"step_jacobian_n{n}", [x, tau, row], [ca.vec(J)], {"cse": True})
        _STEP_JACOBIANS[key] = compiled_function(fn, list(key))
    return _STEP_JACOBIANS[key]


def _compiled_plant_step(n: int, control_dt: float, sim_dt: float) -> "ca.Function":
    key = ("plant_step", int(n), float(control_dt), float(sim_dt))
    if key not in _STEP_JACOBIANS:
        from .compiled import compiled_function

        _STEP_JACOBIANS[key] = compiled_function(plant_step_function(n, control_dt, sim_dt), list(key))
    return _STEP_JACOBIANS[key]


def constraint_jacobian(tr: _Transcription) -> "ca.Function":
    """nlp_jac_g(x, p) -> (g, ∂g/∂x) of the transcription `tr`, from the mapped step Jacobian."""
    s, N, D = tr.s, tr.N, tr.D
    S, n = s.S, s.n
    base = S * (N + 1)  # index of u_0 in w
    # block entries of step k: rows k·S + i, columns z_k (k·S + j) and u_k (base + k), column-major
    i_loc = np.tile(np.arange(S), S + 1)
    c_loc = np.repeat(np.arange(S + 1), S)
    scale = np.append(D, s.max_torque)[c_loc] / D[i_loc]  # ∂(F_i/D_i)/∂z_j = J_ij·D_j/D_i, ∂/∂u = J_iτ·τ_max/D_i
    ks = np.arange(N)[:, None]
    rows = [(ks * S + i_loc).ravel()]
    cols = [np.where(c_loc < S, ks * S + c_loc, base + ks).ravel()]
    # −x_{k+1}/D: −1 on z_{k+1}; tip rows S·N + k: tip·D on the elastic entries of z_k
    rows.append(np.arange(S * N))
    cols.append(np.arange(S * N) + S)
    tip_scaled = np.asarray(s.link.model.tip, dtype=float) * D[1:n + 1]
    rows.append(np.repeat(S * N + np.arange(N + 1), n))
    cols.append((np.arange(N + 1)[:, None] * S + 1 + np.arange(n)).ravel())
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    constants = np.concatenate([-np.ones(S * N), np.tile(tip_scaled, N + 1)])
    order = np.lexsort((rows, cols))  # CasADi's nonzeros are column-major
    sp = ca.Sparsity.triplet(S * N + N + 1, base + N, rows[order].tolist(), cols[order].tolist())
    J = step_jacobian(n, s.control_dt, s.sim_dt)
    blocks = J.map(N)(tr.X[:, :-1], tr.tau, ca.repmat(ca.DM(s.coef), 1, N)) * ca.repmat(ca.DM(scale), 1, N)
    values = ca.vertcat(ca.vec(blocks), ca.DM(constants))
    jac = ca.MX(sp, values[order.tolist()])
    F = _compiled_plant_step(n, s.control_dt, s.sim_dt)
    g = ca.vertcat(*tr.constraints(F.map(N)(tr.X[:, :-1], tr.tau, ca.repmat(ca.DM(s.coef), 1, N))))
    return ca.Function("nlp_jac_g", [tr.w, ca.MX.sym("p", 0)], [g, jac], ["x", "p"], ["g", "jac_g_x"])


def objective_hessian(w: "ca.MX", f: "ca.MX", n_constraints: int) -> "ca.Function":
    """nlp_hess_l(x, p, λ_f, λ_g) -> λ_f·triu(∇²f): the Hessian of the Lagrangian without the
    constraints' curvature."""
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", n_constraints)
    H = ca.triu(ca.hessian(f, w)[0])
    return ca.Function("nlp_hess_l", [w, ca.MX.sym("p", 0), lam_f, lam_g], [lam_f * H],
                       ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])


def nlp_options(tr: _Transcription, f: "ca.MX", hessian: str = "objective") -> dict:
    """The nlpsol options that give IPOPT these derivatives for the NLP (tr.w, f, tr.g): none for
    hessian="exact" (CasADi's own, bit for bit the solves of earlier versions), the compiled
    constraint Jacobian and the objective's Hessian for "objective"."""
    if check_hessian(hessian) == "exact":
        return {}
    return {"jac_g": constraint_jacobian(tr), "hess_lag": objective_hessian(tr.w, f, int(sum(np.size(b) for b in tr.lbg)))}
