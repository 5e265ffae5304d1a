"""The time-optimal rest-to-rest move and the frontier against the peak-deflection bound.

Each step count N is a feasibility problem (Σ(Δτ)² as the regulariser); the search finds the least
feasible N ("descend", the default, or "bisect", the reference; see the package docstring).
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..defaults import CONTROL_DT, MAX_TORQUE, SIM_DT
from ..physics.checks import check_real
from ..physics.params import LinkParams
from .cache import _bound_key, _Cache
from .derivatives import check_hessian
from .transcription import Plan, _resample, _rigid_torques, _scale, _setup, _Setup, _Transcription, ca

log = logging.getLogger(__package__)  # progress of long solves (INFO)

MAX_DURATION = 2.0  # [s] default horizon of the time-optimal search (twice the env's episode)
TIME_BUDGET = 120.0  # [s] default wall-time budget of one time-optimal search
SEARCHES = ("descend", "bisect")  # time-optimal search strategies (see the package docstring)


class TimeOptimalError(RuntimeError):
    """No rest-to-rest move found within the horizon, or the time budget spent first.

    `tried` lists every probe as (steps, IPOPT status); `reason` is "horizon" or "budget".
    """

    def __init__(self, message: str, reason: str, tried: list):
        super().__init__(message)
        self.reason = reason
        self.tried = tried


_TERMINAL_TOL = 1e-6  # replayed end state vs static rest at target (scaled units)


def _feasible_move(s: _Setup, N: int, bound: float | None, warm: np.ndarray, smooth: float = 1.0,
                   max_wall_time: float | None = None, max_iter: int | None = None, hessian: str = "objective"):
    """A rest-to-rest move in N steps, or None. Returns (torques, info)."""
    states0 = s.simulate(warm)
    tr = _Transcription(s, N, _scale(s, states0))
    tr.tip_bound(bound)
    tr.fix_final(s.xf)
    u = tr.U
    prev = ca.horzcat(ca.DM([[s.hold0 / s.max_torque]]), u[:, :-1])
    f = smooth * (ca.sumsqr(u - prev) + (s.hold_f / s.max_torque - u[0, -1]) ** 2)
    torques, fval, status, elapsed, iters = tr.solve(f, warm, states0, max_wall_time, max_iter, hessian)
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


class _Search:
    """The feasibility probes of one time-optimal search, within a horizon and a time budget."""

    def __init__(self, s: _Setup, bound: float | None, max_steps: int, time_budget: float, log: list,
                 max_iter: int | None = None, hessian: str = "objective"):
        self.s, self.bound, self.max_steps, self.log, self.max_iter = s, bound, max_steps, log, max_iter
        self.hessian = hessian
        self.time_budget = time_budget
        self.deadline = time.perf_counter() + time_budget

    def probe(self, N: int, warm: np.ndarray):
        remaining = self.deadline - time.perf_counter()
        if remaining <= 0:
            raise self.error("budget")
        tq, info = _feasible_move(self.s, N, self.bound, warm, max_wall_time=remaining, max_iter=self.max_iter,
                                  hessian=self.hessian)
        self.log.append(info)
        log.info("time_optimal bound %s: N=%d %s (%d iterations, %.2f s)", self.bound, N, info["status"],
                 info["iters"], info["time"])
        if info["status"] == "Maximum_WallTime_Exceeded":
            raise self.error("budget")
        return tq, info

    def second_chance(self, N: int, tq, info):
        """A probe from the bracket's plan that failed without proving infeasibility gets a second
        start from the rigid move."""
        if tq is None and info["status"] != "Infeasible_Problem_Detected":
            tq, info2 = _feasible_move(self.s, N, self.bound, _rigid_torques(self.s, N),
                                       max_wall_time=max(1e-3, self.deadline - time.perf_counter()),
                                       max_iter=self.max_iter, hessian=self.hessian)
            info = {**info2, "first": info}
            self.log[-1] = info
            if info2["status"] == "Maximum_WallTime_Exceeded":
                raise self.error("budget")
        return tq, info

    def error(self, reason: str) -> TimeOptimalError:
        s = self.s
        tried = [(int(i["N"]), i["status"]) for i in self.log]
        listed = ", ".join(f"N={n}: {st}" for n, st in tried) or "nothing"
        what = (f"no rest-to-rest move within the horizon of {self.max_steps} steps "
                f"({self.max_steps * s.control_dt:g} s, max_duration)" if reason == "horizon" else
                f"the time budget of {self.time_budget:g} s (time_budget) was spent before the search ended")
        return TimeOptimalError(f"time_optimal θ {s.theta0:g} → {s.target:g} rad, max_tip_deflection="
                                f"{self.bound!r}: {what}; tried {listed}", reason, tried)

    def grow(self, lo: int, N: int):
        """The first feasible N from N upwards (×1.4 a probe, from the rigid move): (N, torques, lo)."""
        while True:
            N = min(N, self.max_steps)
            tq, info = self.probe(N, _rigid_torques(self.s, N))
            if tq is not None:
                return N, tq, lo
            lo = max(lo, N)
            if N >= self.max_steps:
                raise self.error("horizon")
            N = max(N + 1, int(math.ceil(N * 1.4)))


def _rigid_steps(s: _Setup) -> float:
    """The rigid bang-bang time 2·sqrt(|Δθ|·J0/τ_max) in control steps (gravity aside)."""
    return 2.0 * math.sqrt(abs(s.target - s.theta0) * s.link.model.J0 / s.max_torque) / s.control_dt


def _least_steps(search: _Search, lo: int | None, hi: int | None, hi_torques: np.ndarray | None,
                 first: int, next_probe: Callable[[int, int], int]):
    """Least N with a feasible move: lo is known infeasible (or None), hi known feasible (or None).
    Without hi, grows from `first` until feasible; then probes next_probe(lo, hi) until hi − lo = 1,
    each from the bracket's plan resampled; bisects when the growth itself proved lo infeasible
    (then the least N may lie anywhere in the ×1.4 step). Returns (N, torques, lo)."""
    s = search.s
    lo = _lower_steps(s) if lo is None else lo
    if hi is None or hi_torques is None:
        N = max(lo + 1, first)
        if hi is not None:
            N = min(N, hi)
        grown_from = len(search.log)
        hi, hi_torques, lo = search.grow(lo, N)
        if len(search.log) - grown_from > 1:
            next_probe = _halve
    while hi - lo > 1:
        N = next_probe(lo, hi)
        tq, info = search.second_chance(N, *search.probe(N, _resample(hi_torques, N)))
        if tq is None:
            lo = N
        else:
            hi, hi_torques = N, tq
    return hi, hi_torques, lo


def _halve(lo: int, hi: int) -> int:
    return (lo + hi) // 2


def _bisect(search: _Search, lo=None, hi=None, hi_torques=None, guess: int | None = None):
    """Plain bisection from 1.25× the rigid bang-bang time (the search of earlier versions; `guess`
    is not used)."""
    return _least_steps(search, lo, hi, hi_torques, math.ceil(1.25 * _rigid_steps(search.s)), _halve)


def _descend(search: _Search, lo=None, hi=None, hi_torques=None, guess: int | None = None):
    """Probes from the feasible side: a first N from the larger of 1.25× the rigid bang-bang time
    and `guess` (from a looser solved bound); when that one is feasible, steps down by a quarter of
    the bracket (at least one), so that few probes are infeasible (those cost IPOPT 5-10× the
    iterations of a feasible one); when it is not, grows and bisects as `_bisect` does. Same
    result as `_bisect`."""
    return _least_steps(search, lo, hi, hi_torques, max(math.ceil(1.25 * _rigid_steps(search.s)), guess or 0),
                        lambda lo, hi: hi - max(1, (hi - lo) // 4))


_SEARCH = {"descend": _descend, "bisect": _bisect}
#: IPOPT iterations of one feasibility probe per search: a feasible probe takes 7-30 on the paper
#: manoeuvre's frontier, an infeasible one 50-150 before IPOPT proves it, and a few run to the limit
#: (the bisection's 400 of earlier versions) without a verdict, which then counts as infeasible
_PROBE_ITER = {"descend": 200, "bisect": None}


def _check_search_args(max_tip_deflection, max_duration, time_budget, search, control_dt, hessian="objective"):
    bound = check_real("max_tip_deflection", max_tip_deflection, 0.0, low_open=True, unit="m", optional=True)
    max_duration = check_real("max_duration", max_duration, 0.0, low_open=True, unit="s")
    time_budget = check_real("time_budget", time_budget, 0.0, low_open=True, unit="s")
    check_hessian(hessian)
    if search not in _SEARCH:
        raise ValueError(f"search={search!r} is invalid: expected one of {', '.join(map(repr, SEARCHES))}")
    if max_duration < control_dt:
        raise ValueError(f"max_duration={max_duration!r} is invalid: expected at least one control step "
                         f"(control_dt={control_dt!r} s)")
    return bound, max_duration, time_budget


def time_optimal(params: LinkParams | Mapping[str, Any] | None = None, theta0: float = 0.0, target: float = 0.5,
                 max_torque: float = MAX_TORQUE, max_tip_deflection: float | None = None,
                 control_dt: float = CONTROL_DT, sim_dt: float = SIM_DT,
                 cache: bool | str | os.PathLike | None = False, max_duration: float = MAX_DURATION,
                 time_budget: float = TIME_BUDGET, search: str = "descend", hessian: str = "objective") -> Plan:
    """The shortest rest-to-rest move θ0 → target on the env's discretisation.

    Ends exactly at rest in static equilibrium at the target (θ = target, θ̇ = 0, ȧ = 0,
    a = cos(target)·q_s; the torque after the move is `plan.holding_torque`), with |τ| ≤ max_torque
    and |v_t| ≤ max_tip_deflection [m] at every control step (None: no bound). plan.duration is a
    whole number of control steps; plan.info has the search log and the bracket.
    θ0 and target must lie in the task's range [-ANGLE_LIMIT, ANGLE_LIMIT] rad.
    cache: True (the default directory), a directory, or False: reuse and store solved moves.
    max_duration [s] (default MAX_DURATION = 2 s): the horizon; time_budget [s] (default
    TIME_BUDGET = 120 s): the wall time of the search. TimeOptimalError (a RuntimeError) when no move
    is found within the horizon or the budget is spent, listing every step count tried.
    search: "descend" (default) or "bisect" (the reference), see the module docstring.
    hessian: "objective" (default) or "exact" (the reference), see `flexlink_gym.optimal.derivatives`.
    """
    s = _setup(params, theta0, target, max_torque, control_dt, sim_dt)
    bound, max_duration, time_budget = _check_search_args(max_tip_deflection, max_duration, time_budget, search,
                                                          s.control_dt, hessian)
    if bound is not None:
        start = max(abs(s.link.tip_deflection(s.x0)), abs(s.link.tip_deflection(s.xf)))
        if start > bound:
            raise ValueError(f"max_tip_deflection={max_tip_deflection!r} is invalid: the static sag at the start or "
                             f"the target ({start:.4g} m) already exceeds it")
    store = _Cache(s, cache) if cache else None
    return _time_optimal(s, bound, store, max_duration, time_budget, search, hessian)


def _time_optimal(s: _Setup, bound: float | None, store: "_Cache | None", max_duration: float, time_budget: float,
                  search: str, hessian: str = "objective") -> Plan:
    t0 = time.perf_counter()
    lo, hi, hi_tq, guess = None, None, None, None
    if store is not None:
        hit = store.get(bound)
        if hit is not None:
            return s.plan(np.asarray(hit["torques"]), solve_time=0.0,
                          info={"bracket": (hit["lower"], hit["steps"]), "cached": True,
                                "first_solve_time": hit.get("solve_time", 0.0)})
        lo, hi, hi_tq = store.bracket(bound)
        guess = store.guess(bound)
    probes: list = []
    max_steps = max(1, int(math.floor(max_duration / s.control_dt + 1e-9)))
    N, tq, lo = _SEARCH[search](_Search(s, bound, max_steps, time_budget, probes, _PROBE_ITER[search], hessian),
                                lo, hi, hi_tq, guess)
    elapsed = time.perf_counter() - t0
    plan = s.plan(tq, solve_time=elapsed, info={"bracket": (lo, N), "log": probes, "cached": False,
                                                "first_solve_time": elapsed})
    log.info("time_optimal θ %g → %g rad, bound %s: %d steps (%.3f s) after %d probes in %.1f s", s.theta0,
             s.target, bound, N, plan.duration, len(probes), elapsed)
    if store is not None:
        store.put(bound, plan, lo)
    return plan


def time_optimal_duration(params=None, theta0: float = 0.0, target: float = 0.5, max_torque: float = MAX_TORQUE,
                          max_tip_deflection: float | None = None, control_dt: float = CONTROL_DT,
                          sim_dt: float = SIM_DT, cache: bool | str | os.PathLike = True,
                          search: str = "descend") -> float:
    """`time_optimal(...).duration` [s], using (and filling) the on-disk cache: cached bounds around
    max_tip_deflection bracket the search, and a bound at or above the unconstrained peak is the
    unconstrained duration."""
    if cache and max_tip_deflection is not None:
        free = time_optimal(params, theta0, target, max_torque, None, control_dt, sim_dt, cache=cache, search=search)
        if max_tip_deflection >= free.max_tip_deflection:
            return free.duration
    return time_optimal(params, theta0, target, max_torque, max_tip_deflection, control_dt, sim_dt,
                        cache=cache, search=search).duration


def time_optimal_ratio(settling_time: float | None, max_tip_deflection: float, params=None, theta0: float = 0.0,
                       target: float = 0.5, max_torque: float = MAX_TORQUE, control_dt: float = CONTROL_DT,
                       sim_dt: float = SIM_DT, cache: bool | str | os.PathLike = True) -> float | None:
    """The `time_optimal_ratio` metric of a run: settling_time / the time-optimal duration of the
    same manoeuvre at the run's own max |v_t| [m] (1.0 is the physical limit); None if it never
    settles (no solve then). A peak below the static sag (only possible for a run that never
    moves) is raised to it."""
    from .. import metrics

    if settling_time is None:
        return None
    s = _setup(params, theta0, target, max_torque, control_dt, sim_dt)
    sag = max(abs(s.link.tip_deflection(s.x0)), abs(s.link.tip_deflection(s.xf)))
    bound = max(check_real("max_tip_deflection", max_tip_deflection, 0.0, unit="m"), sag * (1 + 1e-9))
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


FRONTIER_BOUNDS = (None, 0.13, 0.1, 0.08, 0.065, 0.05, 0.04, 0.03)  # [m] default bounds on peak |v_t|


def frontier(params=None, theta0: float = 0.0, target: float = 0.5, bounds: Sequence[float | None] = FRONTIER_BOUNDS,
             max_torque: float = MAX_TORQUE, control_dt: float = CONTROL_DT, sim_dt: float = SIM_DT,
             cache: bool | str | os.PathLike = True, max_duration: float = MAX_DURATION,
             time_budget: float = TIME_BUDGET, search: str = "descend", hessian: str = "objective") -> Frontier:
    """Durations of `time_optimal` for each bound on peak |v_t| [m], solved loosest first so each
    solve is bracketed and seeded by the ones before it (in memory when cache=False), and cached on
    disk. time_budget [s] applies to each bound's search; search and hessian as in `time_optimal`."""
    s = _setup(params, theta0, target, max_torque, control_dt, sim_dt)
    try:
        bounds = tuple(bounds)
    except TypeError:
        raise ValueError(f"bounds={bounds!r} is invalid: expected a sequence of None or numbers > 0 [m]") from None
    checked = [_check_search_args(b, max_duration, time_budget, search, s.control_dt, hessian)[0] for b in bounds]
    sag = max(abs(s.link.tip_deflection(s.x0)), abs(s.link.tip_deflection(s.xf)))
    for b in checked:
        if b is not None and b < sag:
            raise ValueError(f"bounds: {b!r} is invalid: below the static sag at the start or the target ({sag:.4g} m)")
    store = _Cache(s, cache) if cache else (_Cache(s, None) if search == "descend" else None)
    plans = {}
    for b in sorted(checked, key=lambda b: -math.inf if b is None else -b):
        plans[_bound_key(b)] = _time_optimal(s, b, store, max_duration, time_budget, search, hessian)
    got = [plans[_bound_key(b)] for b in checked]
    return Frontier(bounds=tuple(bounds), durations=np.array([p.duration for p in got]),
                    peaks=np.array([p.max_tip_deflection for p in got]),
                    solve_times=np.array([p.info.get("first_solve_time", p.solve_time) for p in got]),
                    theta0=s.theta0, target=s.target, cached=tuple(p.info.get("cached", False) for p in got))
