"""The open-loop optimum of FlexLink-v0's return (or of any `objective` stage cost) over one episode.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import logging
import os
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .. import objective
from .. import task as task_mod
from ..physics.checks import check_integer, check_real
from ..physics.params import LinkParams
from ..physics import core
from .cache import CACHE_VERSION, _cache_file, _read_cached, _write_cached
from .compiled import solver_library
from .derivatives import check_hessian, nlp_options
from .transcription import (_IPOPT, Plan, _rigid_torques, _scale, _setup, _Setup, _Transcription, ca,
                            plant_step_function, raise_if_interrupted)

log = logging.getLogger(__package__)  # progress of long solves (INFO)

StageCost = Callable[..., Any]
#: env kwargs of FlexLink-v0 that the task takes (every other name is refused, except render_mode)
TASK_KWARGS = tuple(n for n in inspect.signature(task_mod.FlexLinkTask.__init__).parameters if n != "self")


def _task_kwargs(env_kwargs: Mapping[str, Any] | None) -> dict:
    """env_kwargs as the task's kwargs: a mapping of FlexLink-v0's names (render_mode dropped)."""
    if env_kwargs is None:
        return {}
    if not isinstance(env_kwargs, Mapping):
        raise ValueError(f"env_kwargs={env_kwargs!r} is invalid: expected None or a mapping of FlexLink-v0 kwargs")
    kw = {k: v for k, v in env_kwargs.items() if k != "render_mode"}
    unknown = sorted(str(k) for k in kw if k not in TASK_KWARGS)
    if unknown:
        raise ValueError(f"env_kwargs: {', '.join(map(repr, unknown))} is not a FlexLink-v0 kwarg; valid names: "
                         f"{', '.join(TASK_KWARGS)}, render_mode")
    return kw


def env_stage_cost(env_kwargs: Mapping[str, Any] | None = None):
    """(stage_cost, w, task): FlexLink-v0's own reward for these env kwargs, as an `objective` stage
    cost: −objective.band_cost with the task's `reward_weights`."""
    t = task_mod.FlexLinkTask(**_task_kwargs(env_kwargs))
    return objective.band_cost, np.asarray(t.reward_weights, dtype=float), t


def stage_costs(stage_cost: StageCost, w, s_or_plan, states: np.ndarray, torques: np.ndarray, theta0: float,
                target: float, hold0: float, hold_f: float, tip_vec: np.ndarray, sag0: float, exp=np.exp) -> np.ndarray:
    """Per-step costs (K,) of a run (states (K+1, S), torques (K,)) in numpy: the env's −reward."""
    n = (states.shape[1] - 2) // 2
    x = states[1:]
    prev = np.concatenate([[hold0], torques[:-1]])
    args = objective.stage_arguments(x[:, 0], x[:, n + 1], x[:, 1:n + 1] @ tip_vec, sag0, target, torques, prev,
                                     hold_f, np.cos)
    move = abs(target - theta0)
    return np.array([float(stage_cost(*(a[k] for a in args), move, w, exp)) for k in range(len(torques))])


def _min_cost_problem(params, theta0, target, env_kwargs, stage_cost, weights, warm_start, max_iter,
                      rigid_durations, compiled=False, hessian="exact"):
    """Validated inputs of `min_cost`: (setup, K, stage_cost, weights, starts, cache key)."""
    kw = _task_kwargs(env_kwargs)
    if params is not None:
        kw["params"] = params
    env_cost, env_w, t = env_stage_cost(kw)
    if stage_cost is None:
        stage_cost, weights = env_cost, (env_w if weights is None else weights)
    elif weights is None:
        if stage_cost is not env_cost:
            raise ValueError("weights=None is invalid with a custom stage_cost: pass its w")
        weights = env_w
    weights = np.asarray(weights, dtype=float)
    max_iter = check_integer("max_iter", max_iter, 1)
    if compiled not in (True, False):
        raise ValueError(f"compiled={compiled!r} is invalid: expected True or False")
    check_hessian(hessian)
    s = _setup(t.params, theta0, target, t.max_torque, t.control_dt, t.sim_dt)
    K = t.episode_steps
    if warm_start is None:
        try:
            durations = [float(check_real("rigid_durations", d, 0.0, low_open=True, unit="s"))
                         for d in rigid_durations]
        except TypeError:
            raise ValueError(f"rigid_durations={rigid_durations!r} is invalid: expected a sequence of durations "
                             f"> 0 [s]") from None
        if not durations:
            raise ValueError("rigid_durations=() is invalid: expected at least one duration > 0 [s]")
        starts = []
        for d in durations:
            N = min(K, max(1, int(round(d / s.control_dt))))
            starts.append(np.concatenate([_rigid_torques(s, N), np.full(K - N, s.hold_f)]))
    else:
        starts = np.atleast_2d(np.asarray(warm_start, dtype=float))
        if starts.ndim != 2 or starts.shape[1] != K or not np.all(np.isfinite(starts)):
            raise ValueError(f"warm_start of shape {np.shape(warm_start)} is invalid: expected finite torques "
                             f"({K},) or (starts, {K}), one per episode step")
        durations = None
    key = None if durations is None else json.dumps(
        {"v": CACHE_VERSION, "problem": "min_cost", "params": dataclasses.asdict(s.params), "theta0": s.theta0,
         "target": s.target, "max_torque": s.max_torque, "control_dt": s.control_dt, "sim_dt": s.sim_dt,
         "steps": K, "cost": getattr(stage_cost, "__qualname__", repr(stage_cost)), "weights": weights.tolist(),
         "starts": durations, "max_iter": max_iter, **({"compiled": True} if compiled else {}),
         **({} if compiled or hessian == "exact" else {"hessian": hessian})}, sort_keys=True,
        default=list)
    return s, K, stage_cost, weights, starts, key


def _plan_costs(s: _Setup, plan: Plan, stage_cost, weights) -> np.ndarray:
    tip_vec = s.link.model.tip
    return stage_costs(stage_cost, weights, s, plan.states, plan.torques, s.theta0, s.target, s.hold0, s.hold_f,
                       tip_vec, float(tip_vec @ s.link.model.static_coordinates))


def min_cost(params: LinkParams | Mapping[str, Any] | None = None, theta0: float = 0.0, target: float = 0.5,
             env_kwargs: Mapping[str, Any] | None = None, stage_cost: StageCost | None = None, weights=None,
             warm_start: np.ndarray | None = None, max_iter: int = 400, expand: bool = False,
             rigid_durations: Sequence[float] = (0.2, 0.25, 0.3),
             cache: bool | str | os.PathLike = False, compiled: bool = False, hessian: str = "exact") -> Plan:
    """The open-loop optimum over one episode of Σ stage costs (default: FlexLink-v0's own reward).

    The episode is that of FlexLink-v0 made with `env_kwargs` (params given here override its
    `params`; any name the env does not take is refused, listing the valid ones), from rest in
    static equilibrium at θ0; θ0 and target must lie in [-ANGLE_LIMIT, ANGLE_LIMIT] rad.
    stage_cost: an `objective` stage cost (default: the env's own reward, `env_stage_cost`);
    weights: its `w` (default: the env's, `FlexLinkTask.reward_weights`). The torque limit and the
    env's failure limits (|v_t| ≤ 0.5 L, |θ̇| ≤ 20 rad/s) are constraints, so the plan never fails.
    warm_start: initial torques (episode steps,), or several as rows (starts, episode steps)
    (default: rigid bang-bang moves, with gravity feedforward, over each of `rigid_durations` [s]).
    The problem is not convex (the band costs are not): IPOPT runs from each start and the best
    return is kept (plan.info["starts"] has each start's return). expand: IPOPT on the SX
    expansion of the whole problem (False, the default, is faster here: the expansion of 200 mapped
    RK4 steps takes ~30 s to build and its derivatives are no cheaper).
    plan.torques (episode steps,), plan.ret = −Σ cost = the return the env gives those torques
    (with the default cost). cache: True (the default directory), a directory, or False: with the
    default starts, reuse and store the optimum's torques (keyed by every input).
    compiled: True runs IPOPT on the NLP compiled to C, one shared library per (n_modes, episode
    steps, control_dt, sim_dt) with the plant, the manoeuvre and the weights as parameters,
    compiled once (40-70 s of gcc -O1 on the loaded 2-core machine) and cached under
    `cache_dir()`/compiled for every later process; its Hessian and Jacobian evaluate ~2.3x faster
    than the virtual machine's (a 54-iteration solve: 1.0 s + 0.43 s against 2.3 s + 1.15 s), and a
    whole min_cost runs 2-2.8x faster. The problem is not convex and the parametric NLP rounds its
    derivatives differently (~1e-15), which over 200+ iterations sends some starts to another local
    optimum: on the five reference moves the best return is equal on two (paper manoeuvre; payload
    0.4335 kg, damping 0.01), higher (lower cost) on two (0.5 → 0 rad +0.6 %, payload 0.2167 kg
    +0.3 %) and lower on one (−0.3 → 0.5 rad: −64.22 against −64.02, 0.3 %), so False (the
    default) keeps the results of earlier versions (`python -m flexlink_gym.bench --optimal
    --compiled-only` prints this comparison). Without a C compiler True solves uncompiled, with a
    warning; a custom stage_cost or expand=True is refused. The cache key records compiled=True.
    hessian: "exact" (the default: CasADi's Hessian of the whole Lagrangian, the results of earlier
    versions) or "objective" (the objective's Hessian alone, with the exact constraint Jacobian:
    `flexlink_gym.optimal.derivatives`), ~5x faster. Both converge to KKT points of the same problem,
    but IPOPT takes other steps and, the problem not being convex, often ends in another local
    optimum: on the 48 single-start plans of the default warm start, "objective" was better on 18 (by up
    to 2.7 %), equal to 1e-4 on 20 and worse on 10 (by up to 2.2 %); mean return −50.07 against −50.22
    (`python -m flexlink_gym.bench --optimal` prints such a comparison). The cache key records it.
    `min_cost_many` solves many (and each one's starts) in parallel.
    """
    s, K, stage_cost, weights, starts, key = _min_cost_problem(params, theta0, target, env_kwargs, stage_cost,
                                                               weights, warm_start, max_iter, rigid_durations,
                                                               compiled, hessian)
    store = _cache_file(cache, "min_cost", key) if cache and key is not None else None
    if store is not None:
        hit = _read_cached(store, key)
        if hit is not None:
            return _cached_min_cost(s, hit, stage_cost, weights)
    solve = _min_cost_solver(s, K, stage_cost, weights, max_iter, expand, compiled, hessian)
    results = []
    for ws in starts:
        results.append(solve(ws))
        log.info("min_cost θ %g → %g rad, start %d/%d: return %.6g (%s, %s iterations, %.2f s)", s.theta0, s.target,
                 len(results), len(starts), results[-1][0].ret, results[-1][1]["status"], results[-1][1]["iters"],
                 results[-1][1]["time"])
    return _best_start(results, store, key)


def _cached_min_cost(s: _Setup, hit: dict, stage_cost, weights) -> Plan:
    plan = s.plan(np.asarray(hit["torques"]))
    costs = _plan_costs(s, plan, stage_cost, weights)
    return dataclasses.replace(plan, ret=-float(costs.sum()), solve_time=0.0,
                               info={"cached": True, "costs": costs, "first_solve_time": hit.get("solve_time")})


def _best_start(results: list, store: Path | None, key: str | None) -> Plan:
    """The best of (plan, info) per start (the first of equal returns), stored in the cache."""
    best, tried, elapsed = None, [], 0.0
    for plan, info in results:
        elapsed += info["time"]
        tried.append(plan.ret)
        if best is None or plan.ret > best[0].ret:
            best = (plan, info)
    plan, info = best
    if store is not None:
        _write_cached(store, {"key": key, "torques": plan.torques.tolist(), "solve_time": elapsed})
    return dataclasses.replace(plan, solve_time=elapsed, info={**info, "starts": tried, "cached": False})


def _min_cost_solver(s: _Setup, K: int, stage_cost, weights, max_iter: int, expand: bool,
                     compiled: bool = False, hessian: str = "exact"):
    """A function warm-start torques -> (plan, info) for the min-cost problem over K steps.

    compiled: the parametric NLP of `_parametric_nlp` as compiled C (the plant's own NLP on
    CasADi's virtual machine, the reference, without a C compiler); False: the reference."""
    if compiled not in (True, False):
        raise ValueError(f"compiled={compiled!r} is invalid: expected True or False")
    if compiled:
        if stage_cost is not objective.band_cost or expand:
            raise ValueError("compiled=True is invalid with a custom stage_cost or expand=True")
        solve = _compiled_solver(s, K, weights, max_iter)
        if solve is not None:
            return solve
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
    args = objective.stage_arguments(xs_[0], xs_[n + 1], ca.dot(ca.DM(tip_vec), xs_[1:n + 1]), sag0, s.target, t_,
                                     tp_, s.hold_f, ca.cos)
    c_ = stage_cost(*args, abs(s.target - s.theta0), weights, ca.exp)
    stage = ca.Function("stage", [xs_, t_, tp_], [c_])
    f = ca.sum2(stage.map(K)(X[:, 1:], tau, prev))
    opts = dict(_IPOPT, max_iter=max_iter, tol=1e-9)
    nlp = {"x": tr.w, "f": f, "g": ca.vertcat(*tr.g)}
    solver = ca.nlpsol("solver", "ipopt", nlp, {"ipopt": opts, "print_time": False, "expand": expand,
                                                **(nlp_options(tr, f, hessian) if not expand else {})})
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


_PARAMETRIC_WEIGHTS = len(task_mod.FlexLinkTask().reward_weights)
_SOLVERS: dict = {}  # (library path, max_iter) -> the loaded solver, reused within a process
_LIMITS = ("deflection", task_mod.DEFLECTION_LIMIT, "hub_rate", task_mod.HUB_RATE_LIMIT)


def _parametric_nlp(n: int, K: int, control_dt: float, sim_dt: float) -> dict:
    """The min-cost NLP over K steps with FlexLink-v0's cost, for every plant with n coordinates.

    x = [z (S·(K+1)), u (K)] as `_Transcription` scales them; p = [row (P) of `core.pack`, D (S)
    the state scales, τ_max, τ_hold(θ0), τ_hold(target), target, sag0, ε_θ the angle band, w
    (the `objective.band_cost` weights)]; g = [defects (S·K), v_t at steps 0..K]. The band
    ε_θ = max(w_ε·|move|, w_εmin) is data: band_cost gets w_ε = ε_θ and move = 1, one NLP for
    every move. Against the plant's own NLP (numbers as constants), f and g agree to the last bit
    with a numeric row and to ~3e-17 with this symbolic one; the gradient and Hessian of the band
    term differ by ~1e-15 relative, because CasADi folds the derivative of e/ε_θ differently when
    ε_θ is a constant (measured on −0.3 → 0.5 rad). IPOPT is then the same to rounding, not to the bit.
    """
    S, P, nw = 2 + 2 * n, core.row_size(n), _PARAMETRIC_WEIGHTS
    F = plant_step_function(n, control_dt, sim_dt)
    p = ca.MX.sym("p", P + S + 6 + nw)
    row, D = p[:P], p[P:P + S]
    tau_max, hold0 = p[P + S], p[P + S + 1]
    Z = ca.MX.sym("z", S, K + 1)
    U = ca.MX.sym("u", 1, K)
    X = Z * ca.repmat(D, 1, K + 1)
    tau = U * tau_max
    defects = (F.map(K)(X[:, :-1], tau, ca.repmat(row, 1, K)) - X[:, 1:]) / ca.repmat(D, 1, K)
    lay = core.layout(n)
    tip = row[lay["tip"]].T @ X[1:n + 1, :]
    prev = ca.horzcat(hold0, tau[:, :-1])
    # one symbolic stage, mapped over the episode; q = [τ_hold(target), target, sag0, ε_θ, w]
    xs_, t_, tp_, q_ = ca.SX.sym("x", S), ca.SX.sym("t"), ca.SX.sym("tp"), ca.SX.sym("q", 4 + nw)
    row_ = ca.SX.sym("row", P)
    hold_f, target, sag0, eps = q_[0], q_[1], q_[2], q_[3]
    w = [q_[4 + i] for i in range(nw)]
    w[objective.B_EPS_ANGLE], w[objective.B_EPS_MIN] = eps, _NoFloor()
    args = objective.stage_arguments(xs_[0], xs_[n + 1], ca.dot(row_[lay["tip"]], xs_[1:n + 1]), sag0, target, t_,
                                     tp_, hold_f, ca.cos)
    c_ = objective.band_cost(*args, 1.0, w, ca.exp)
    stage = ca.Function("stage", [xs_, t_, tp_, q_, row_], [c_])
    q = p[P + S + 2:]
    f = ca.sum2(stage.map(K)(X[:, 1:], tau, prev, ca.repmat(q, 1, K), ca.repmat(row, 1, K)))
    return {"x": ca.vertcat(ca.vec(Z), ca.vec(U)), "p": p, "f": f, "g": ca.vertcat(ca.vec(defects), ca.vec(tip))}


class _NoFloor:
    """band_cost's floor w_εmin when ε_θ is a symbol: `ε < _NoFloor()` is False (the floor is
    applied to the parameter ε_θ in `_parametric_parameters`)."""

    def __gt__(self, other):
        return False

    __lt__ = __gt__


def _parametric_parameters(s: _Setup, D: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """p of `_parametric_nlp` for this plant, manoeuvre and weights."""
    w = np.asarray(weights, dtype=float)
    eps = max(w[objective.B_EPS_ANGLE] * abs(s.target - s.theta0), w[objective.B_EPS_MIN])
    sag0 = float(s.link.model.tip @ s.link.model.static_coordinates)
    return np.concatenate([s.coef, D, [s.max_torque, s.hold0, s.hold_f, s.target, sag0, eps], w])


def _solver_options(max_iter: int) -> dict:
    return {"ipopt": dict(_IPOPT, max_iter=max_iter, tol=1e-9), "print_time": False}


def compiled_library(s: _Setup, K: int) -> Path | None:
    """The shared library of the parametric min-cost NLP of this shape (n, K, control_dt, sim_dt),
    compiled on first use (None without a C compiler)."""
    name = f"min_cost_n{s.n}_k{K}"
    key = ["min_cost", s.n, K, s.control_dt, s.sim_dt, _formulation_digest()]
    return solver_library(name, key, lambda: ca.nlpsol(name, "ipopt", _parametric_nlp(s.n, K, s.control_dt, s.sim_dt),
                                                       {**_solver_options(400), "expand": False}))


def _compiled_solver(s: _Setup, K: int, weights, max_iter: int):
    """`_min_cost_solver` on the compiled parametric NLP (None without a C compiler)."""
    weights = np.asarray(weights, dtype=float)
    if weights.size != _PARAMETRIC_WEIGHTS:
        return None
    opts = _solver_options(max_iter)
    lib = compiled_library(s, K)
    if lib is None:
        return None
    solver = _SOLVERS.get((lib, max_iter))
    if solver is None:
        solver = _SOLVERS[(lib, max_iter)] = ca.nlpsol(lib.stem, "ipopt", str(lib), opts)
    D = _scale(s, s.simulate(_rigid_torques(s, min(K, 60))))
    S = s.S
    lbz, ubz = np.full((S, K + 1), -np.inf), np.full((S, K + 1), np.inf)
    lbz[:, 0] = ubz[:, 0] = s.x0 / D
    rate_lim = task_mod.HUB_RATE_LIMIT * (1 - 1e-6)
    lbz[s.n + 1, 1:], ubz[s.n + 1, 1:] = -rate_lim / D[s.n + 1], rate_lim / D[s.n + 1]
    lbx = np.concatenate([lbz.ravel(order="F"), np.full(K, -1.0)])
    ubx = np.concatenate([ubz.ravel(order="F"), np.full(K, 1.0)])
    tip_lim = task_mod.DEFLECTION_LIMIT * s.params.length * (1 - 1e-6)
    lbg = np.concatenate([np.zeros(S * K), np.full(K + 1, -tip_lim)])
    ubg = np.concatenate([np.zeros(S * K), np.full(K + 1, tip_lim)])
    p = _parametric_parameters(s, D, weights)
    tip_vec = s.link.model.tip
    sag0 = float(tip_vec @ s.link.model.static_coordinates)

    def solve(warm: np.ndarray):
        warm = np.clip(np.asarray(warm, dtype=float), -s.max_torque, s.max_torque)
        z0 = (s.simulate(warm) / D).T
        w0 = np.concatenate([z0.ravel(order="F"), warm / s.max_torque])
        t0 = time.perf_counter()
        sol = solver(x0=np.clip(w0, lbx, ubx), p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        raise_if_interrupted(stats)
        plan = s.plan(np.asarray(sol["x"]).ravel()[S * (K + 1):] * s.max_torque)
        costs = stage_costs(objective.band_cost, weights, s, plan.states, plan.torques, s.theta0, s.target, s.hold0,
                            s.hold_f, tip_vec, sag0)
        info = {"status": stats.get("return_status", ""), "iters": stats.get("iter_count", -1),
                "objective": float(sol["f"]), "costs": costs, "time": elapsed, "compiled": True}
        return dataclasses.replace(plan, ret=-float(costs.sum()), solve_time=elapsed), info

    return solve


def _formulation_digest() -> str:
    """A hash of the Python source that shapes the generated code (this NLP, the dynamics, the cost)."""
    import hashlib

    from . import transcription

    text = "".join(inspect.getsource(m) for m in (objective, transcription, core)) + inspect.getsource(_parametric_nlp)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
