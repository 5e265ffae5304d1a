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
from .cache import CACHE_VERSION, _cache_file, _read_cached, _write_cached
from .transcription import _IPOPT, Plan, _rigid_torques, _scale, _setup, _Setup, _Transcription, ca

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
                      rigid_durations):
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
         "starts": durations, "max_iter": max_iter}, sort_keys=True, default=list)
    return s, K, stage_cost, weights, starts, key


def _plan_costs(s: _Setup, plan: Plan, stage_cost, weights) -> np.ndarray:
    tip_vec = s.link.model.tip
    return stage_costs(stage_cost, weights, s, plan.states, plan.torques, s.theta0, s.target, s.hold0, s.hold_f,
                       tip_vec, float(tip_vec @ s.link.model.static_coordinates))


def min_cost(params: LinkParams | Mapping[str, Any] | None = None, theta0: float = 0.0, target: float = 0.5,
             env_kwargs: Mapping[str, Any] | None = None, stage_cost: StageCost | None = None, weights=None,
             warm_start: np.ndarray | None = None, max_iter: int = 400, expand: bool = False,
             rigid_durations: Sequence[float] = (0.2, 0.25, 0.3),
             cache: bool | str | os.PathLike = False) -> Plan:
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
    `min_cost_many` solves many (and each one's starts) in parallel.
    """
    s, K, stage_cost, weights, starts, key = _min_cost_problem(params, theta0, target, env_kwargs, stage_cost,
                                                               weights, warm_start, max_iter, rigid_durations)
    store = _cache_file(cache, "min_cost", key) if cache and key is not None else None
    if store is not None:
        hit = _read_cached(store, key)
        if hit is not None:
            return _cached_min_cost(s, hit, stage_cost, weights)
    solve = _min_cost_solver(s, K, stage_cost, weights, max_iter, expand)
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


def _min_cost_solver(s: _Setup, K: int, stage_cost, weights, max_iter: int, expand: bool):
    """A function warm-start torques -> (plan, info) for the min-cost problem over K steps."""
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
        plan = s.plan(np.asarray(sol["x"]).ravel()[s.S * (K + 1):] * s.max_torque)
        costs = stage_costs(stage_cost, weights, s, plan.states, plan.torques, s.theta0, s.target, s.hold0,
                            s.hold_f, tip_vec, sag0)
        info = {"status": stats.get("return_status", ""), "iters": stats.get("iter_count", -1),
                "objective": float(sol["f"]), "costs": costs, "time": elapsed}
        return dataclasses.replace(plan, ret=-float(costs.sum()), solve_time=elapsed), info

    return solve
