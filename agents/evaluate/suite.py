"""The evaluation suite: every controller on the evaluation manoeuvres, the robustness grid, the
payload sweep and the FE plant, and the limits of every plant they run on (the time-optimal
frontier and the `min_cost` optimum, solved in parallel batches); see `agents.evaluate` for what is
written."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from flexlink_gym import FlexibleLink, LinkParams
from flexlink_gym.defaults import CONTROL_DT, MAX_TORQUE
from flexlink_gym.manoeuvres import EVALUATION_MANOEUVRES, HELDOUT_MANOEUVRES, PAPER_MANOEUVRE, Manoeuvre
from flexlink_gym.metrics import EXTRA_METRIC_NAMES, METRIC_NAMES
from flexlink_gym.profiles import OPEN_LOOP, PAPER_PROFILES
from flexlink_gym.task import FlexLinkTask

from ..baselines import BASELINE_NAMES, SENSOR_BASELINES
from ..rollout import eval_env_kwargs, fe_rollout, nominal_params, rollout

log = logging.getLogger(__name__)

CONTROLLERS = BASELINE_NAMES + ("ppo",)
#: controllers that keep the nominal link's design on a perturbed plant: the feedback laws, the
#: nominal plans, NMPC's model and LQG's filter (the open-loop profiles are re-sized to each plant,
#: and `oracle_lqr` is designed on it: it knows the payload)
NOMINAL_CONTROLLERS = ("lqr", "lqi", "adaptive_lqr", "time_optimal", "optimal", "nmpc", "lqg")
#: the manoeuvres of the evaluation beside the paper's: the other EVALUATION_MANOEUVRES, then the held-out ones
OTHER_MANOEUVRES = {**{k: m for k, m in EVALUATION_MANOEUVRES.items() if m != PAPER_MANOEUVRE}, **HELDOUT_MANOEUVRES}
#: every manoeuvre of the evaluation, the paper's first
ALL_MANOEUVRES = {"paper_manoeuvre": PAPER_MANOEUVRE, **OTHER_MANOEUVRES}
PAYLOAD_RATIOS = (0.0, 0.15, 0.3, 0.45)  # m_p / m of the robustness grid
DAMPING_RATIOS = (0.0, 0.01, 0.03)  # ξ of the robustness grid
#: the payload sweep on every manoeuvre: 0.2 is no grid point (and no value training names)
SWEEP_PAYLOAD_RATIOS = (0.0, 0.2, 0.45)
SWEEP_DAMPING_RATIO = 0.01
#: wall-time budget [s] of each bound's time-optimal search in the batches (a loaded machine is slow)
SEARCH_BUDGET = 600.0


def payload_plant(nominal: LinkParams, payload_ratio: float, damping_ratio: float) -> LinkParams:
    """The nominal link with a tip payload of payload_ratio × its mass [kg] and damping ξ."""
    return nominal.replace(payload_mass=float(payload_ratio) * nominal.link_mass, damping_ratio=float(damping_ratio))


def controller_env_kwargs(name: str, env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The env kwargs a controller runs with: PPO its own; the sensor baselines (lqg) the sensor
    observation with the default sensor settings; every other baseline the state observation."""
    if name == "ppo":
        return dict(env_kwargs)
    out = {k: v for k, v in env_kwargs.items() if k != "sensors"}
    out["observation"] = "sensors" if name in SENSOR_BASELINES else "state"
    return out


def make_controllers(policy, params: LinkParams, manoeuvre: Manoeuvre, env_kwargs: Mapping[str, Any],
                     nominal: LinkParams | None = None) -> dict[str, Any]:
    """Every controller (CONTROLLERS) for a run on the plant `params`: the open-loop profiles sized
    for it, `oracle_lqr` designed on it, the NOMINAL_CONTROLLERS designed on `nominal` (default:
    `params`), and the policy as `ppo`."""
    from ..baselines import make_baselines

    max_torque = float(env_kwargs.get("max_torque", MAX_TORQUE))
    control_dt = float(env_kwargs.get("control_dt", CONTROL_DT))
    kw = dict(max_torque=max_torque, duration=manoeuvre.duration, control_dt=control_dt, true_params=params)
    out = dict(make_baselines(params, env_kwargs=eval_env_kwargs(env_kwargs, manoeuvre, params), **kw))
    if nominal is not None and nominal != params:
        designed = make_baselines(nominal, env_kwargs=eval_env_kwargs(env_kwargs, manoeuvre, nominal), **kw)
        out.update({name: designed[name] for name in NOMINAL_CONTROLLERS})
    out["ppo"] = policy
    return {name: out[name] for name in CONTROLLERS}


class Infeasible:
    """An open-loop profile that cannot be sized within max_torque for a plant: no run, metrics null."""

    def __init__(self, reason: str):
        self.reason = reason
        self.metrics = {**{name: None for name in METRIC_NAMES + EXTRA_METRIC_NAMES}, "infeasible": reason}


def evaluate_manoeuvre(policy, manoeuvre: Manoeuvre, env_kwargs: Mapping[str, Any], seed: int = 0,
                       params: LinkParams | None = None, nominal: LinkParams | None = None):
    """{controller: Rollout} for one manoeuvre on the plant `params` (default the nominal one), the
    nominal controllers designed on `nominal`; each run through `agents.rollout.rollout`."""
    plant = params if params is not None else nominal_params(env_kwargs)
    ctrls = make_controllers(policy, plant, manoeuvre, env_kwargs, nominal=nominal)
    out = {}
    for name, c in ctrls.items():
        try:
            out[name] = rollout(c, manoeuvre, controller_env_kwargs(name, env_kwargs), params=plant, seed=seed)
        except ValueError as exc:
            if name not in OPEN_LOOP:
                raise
            out[name] = Infeasible(str(exc))  # e.g. the profile needs more than max_torque on this plant
    return out


def _point(policy, manoeuvre: Manoeuvre, env_kwargs: Mapping[str, Any], seed: int, ratio: float,
           xi: float) -> dict[str, Any]:
    nominal = nominal_params(env_kwargs)
    plant = payload_plant(nominal, ratio, xi)
    runs = evaluate_manoeuvre(policy, manoeuvre, env_kwargs, seed, params=plant, nominal=nominal)
    return {"payload_ratio": float(ratio), "payload_mass": plant.payload_mass, "damping_ratio": float(xi),
            "controllers": {name: dict(r.metrics) for name, r in runs.items()}}


def robustness_grid(policy, env_kwargs: Mapping[str, Any], seed: int = 0, payload_ratios=PAYLOAD_RATIOS,
                    damping_ratios=DAMPING_RATIOS, manoeuvre: Manoeuvre = PAPER_MANOEUVRE) -> dict[str, Any]:
    """The grid payload_ratio × damping_ratio on `manoeuvre`: every controller's metrics at each
    point (time_optimal_ratio and cost_ratio are added by `add_plant_limits`)."""
    points = [_point(policy, manoeuvre, env_kwargs, seed, ratio, xi) for ratio in payload_ratios
              for xi in damping_ratios]
    summary = {}
    for group, names in (("paper_profiles", PAPER_PROFILES), ("all_open_loop", OPEN_LOOP)):
        flags = []
        for pt in points:
            c = pt["controllers"]
            feasible = [n for n in names if c[n]["residual_tip_amplitude"] is not None]
            flags.append(all(c["ppo"]["residual_tip_amplitude"] < c[n]["residual_tip_amplitude"] for n in feasible))
        summary[group] = {"every_point": bool(all(flags)), "points_below": int(sum(flags)), "points": len(flags),
                          "note": "compared with the profiles that fit within max_torque at each point"}
    return {"manoeuvre": "paper_manoeuvre", "payload_ratios": list(map(float, payload_ratios)),
            "damping_ratios": list(map(float, damping_ratios)), "points": points, "ppo_below_open_loop": summary}


def payload_sweep(policy, env_kwargs: Mapping[str, Any], seed: int = 0,
                  manoeuvres: Mapping[str, Manoeuvre] | None = None, payload_ratios=SWEEP_PAYLOAD_RATIOS,
                  damping_ratio: float = SWEEP_DAMPING_RATIO,
                  grid: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Every controller on each manoeuvre (default ALL_MANOEUVRES) with payload_ratio × the link's
    mass at damping ξ; a point of the robustness `grid` (same manoeuvre and plant) is reused, not
    run again (the runs are deterministic)."""
    manoeuvres = ALL_MANOEUVRES if manoeuvres is None else manoeuvres
    known = {}
    if grid is not None:
        grid_move = ALL_MANOEUVRES.get(grid.get("manoeuvre", "paper_manoeuvre"))
        known = {(grid_move, p["payload_ratio"], p["damping_ratio"]): p for p in grid["points"]}
    out = {}
    for name, man in manoeuvres.items():
        out[name] = [known.get((man, float(r), float(damping_ratio)))
                     or _point(policy, man, env_kwargs, seed, r, damping_ratio) for r in payload_ratios]
    return {"payload_ratios": list(map(float, payload_ratios)), "damping_ratio": float(damping_ratio),
            "manoeuvres": out}


def fe_plant_runs(policy, env_kwargs: Mapping[str, Any], manoeuvre: Manoeuvre = PAPER_MANOEUVRE) -> dict[str, Any]:
    """{controller: metrics} on the FE plant (`agents.rollout.fe_rollout`), every controller
    designed on the nominal link; lqg reads the sensor observation of the projected state."""
    ctrls = make_controllers(policy, nominal_params(env_kwargs), manoeuvre, env_kwargs)
    return {name: dict(fe_rollout(c, manoeuvre, controller_env_kwargs(name, env_kwargs)).metrics)
            for name, c in ctrls.items()}


# --- the limits of each plant ------------------------------------------------------------------


def time_optimal_kwargs(manoeuvre: Manoeuvre, env_kwargs: Mapping[str, Any],
                        params: LinkParams | None = None) -> dict[str, Any]:
    """The arguments of `flexlink_gym.optimal.time_optimal` for the manoeuvre on `params` (default
    the env's nominal link) with the env's torque limit and time steps."""
    task = FlexLinkTask(**eval_env_kwargs(controller_env_kwargs("lqr", env_kwargs), manoeuvre, params))
    return dict(params=task.params, theta0=manoeuvre.theta0, target=manoeuvre.target, max_torque=task.max_torque,
                control_dt=task.control_dt, sim_dt=task.sim_dt)


@dataclass
class PlantCase:
    """Runs of every controller on one plant and manoeuvre, whose limits `add_plant_limits` solves.

    controllers: {controller: metrics}, given `time_optimal_ratio` and `cost_ratio` in place;
    limits: given `time_optimal_duration` [s] and `time_optimal_peak` [m] (the unconstrained
    time-optimal move) and `min_cost_return` (the open-loop optimum of the env's return);
    bounds: further peak-|v_t| bounds [m] to solve on its frontier (e.g. a figure's)."""

    manoeuvre: Manoeuvre
    params: LinkParams
    controllers: dict[str, dict[str, Any]]
    limits: dict[str, Any] = field(default_factory=dict)
    bounds: tuple = ()


def _ratio_bound(kw: Mapping[str, Any], peak: float) -> float:
    """The bound of a run's time_optimal_ratio: its max |v_t|, raised to the static sag at the start
    or the target (as `flexlink_gym.optimal.time_optimal_ratio` does)."""
    link = FlexibleLink(kw["params"])
    sag = max(abs(link.static_tip_deflection(kw["theta0"])), abs(link.static_tip_deflection(kw["target"])))
    return max(float(peak), sag * (1 + 1e-9))


def _key(case: PlantCase) -> tuple:
    return (case.manoeuvre, case.params)


def solve_plant_optima(cases: Sequence[PlantCase], env_kwargs: Mapping[str, Any], workers: int | None = None) -> None:
    """Solves in two parallel batches the unconstrained time-optimal move and the `min_cost`
    optimum of every distinct plant and manoeuvre of `cases` (plus each case's extra `bounds`),
    filling the on-disk cache: the nominal plans of the evaluation, the limits of every plant."""
    from flexlink_gym.optimal import frontier_many, min_cost_many

    unique = list({_key(c): c for c in cases}.values())
    fronts: dict = {}
    for c in unique:
        fronts.setdefault(_key(c), {None}).update(c.bounds)
    frontier_many([{**time_optimal_kwargs(c.manoeuvre, env_kwargs, c.params), "time_budget": SEARCH_BUDGET,
                    "bounds": sorted(fronts[_key(c)], key=lambda b: -math.inf if b is None else -b)} for c in unique],
                  workers=workers)
    min_cost_many([_min_cost_problem(c, env_kwargs) for c in unique], workers=workers, cache=True)


def _min_cost_problem(case: PlantCase, env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The `min_cost` problem of a plant, as the `optimal` baseline solves it (same cache entry)."""
    kw = time_optimal_kwargs(case.manoeuvre, env_kwargs, case.params)
    plan_kwargs = {**eval_env_kwargs(controller_env_kwargs("optimal", env_kwargs), case.manoeuvre, case.params),
                   "max_torque": kw["max_torque"], "control_dt": kw["control_dt"]}
    return {"params": case.params, "theta0": case.manoeuvre.theta0, "target": case.manoeuvre.target,
            "env_kwargs": plan_kwargs}


def add_plant_limits(cases: Sequence[PlantCase], env_kwargs: Mapping[str, Any], workers: int | None = None) -> None:
    """Gives every controller of every case `time_optimal_ratio` (settling time over the duration
    of the case plant's time-optimal move at the run's own max |v_t|; None if it never settles)
    and `cost_ratio` (−return over −return of the plant's own `min_cost` optimum: 1.0 is the
    open-loop optimum), and each case its `limits`.

    The optima are solved first (`solve_plant_optima`), then every run's bound on every plant's
    frontier in one `frontier_many` batch (one task per plant, its bounds loosest first); the
    ratios are then read from the cache by `flexlink_gym.optimal.time_optimal_ratio`.
    """
    from flexlink_gym.optimal import TimeOptimalError, frontier_many, min_cost, time_optimal, time_optimal_ratio

    solve_plant_optima(cases, env_kwargs, workers)
    bounds: dict = {}
    free: dict = {}
    for c in cases:
        kw = time_optimal_kwargs(c.manoeuvre, env_kwargs, c.params)
        if _key(c) not in free:
            free[_key(c)] = time_optimal(**kw, cache=True)  # cached by solve_plant_optima
        peak = free[_key(c)].max_tip_deflection
        for m in c.controllers.values():
            if m.get("settling_time") is not None and m.get("max_tip_deflection") is not None:
                b = _ratio_bound(kw, m["max_tip_deflection"])
                if b < peak:  # at or above the free peak the free duration is the answer
                    bounds.setdefault(_key(c), (kw, set()))[1].add(b)
    try:
        frontier_many([{**kw, "bounds": sorted(bs, reverse=True), "time_budget": SEARCH_BUDGET}
                    for kw, bs in bounds.values()], workers)
    except TimeOptimalError as exc:  # the bounds solved before it are cached; the rest are solved below
        log.warning("frontier batch: %s", exc)
    for c in cases:
        kw = time_optimal_kwargs(c.manoeuvre, env_kwargs, c.params)
        problem = _min_cost_problem(c, env_kwargs)
        optimum = min_cost(**problem, cache=True).ret
        plan = free[_key(c)]
        c.limits.update({"time_optimal_duration": plan.duration, "time_optimal_peak": plan.max_tip_deflection,
                         "min_cost_return": optimum})
        for m in c.controllers.values():
            peak = m.get("max_tip_deflection")
            try:
                m["time_optimal_ratio"] = None if peak is None else time_optimal_ratio(
                    m.get("settling_time"), peak, cache=True, **kw)
            except TimeOptimalError as exc:  # no move within the search's horizon or budget: no ratio
                m["time_optimal_ratio"], m["time_optimal_error"] = None, str(exc)
            ret = m.get("return")
            m["cost_ratio"] = None if ret is None or optimum >= 0 else float(ret) / float(optimum)


def grid_cases(grid: Mapping[str, Any], env_kwargs: Mapping[str, Any]) -> list[PlantCase]:
    """The PlantCase of every robustness-grid point (its manoeuvre, its plant)."""
    man = ALL_MANOEUVRES[grid.get("manoeuvre", "paper_manoeuvre")]
    return [_point_case(man, p, env_kwargs) for p in grid["points"]]


def sweep_cases(sweep: Mapping[str, Any], env_kwargs: Mapping[str, Any]) -> list[PlantCase]:
    return [_point_case(ALL_MANOEUVRES[name], p, env_kwargs) for name, pts in sweep["manoeuvres"].items() for p in pts]


def _point_case(man: Manoeuvre, point: dict, env_kwargs: Mapping[str, Any]) -> PlantCase:
    plant = payload_plant(nominal_params(env_kwargs), point["payload_ratio"], point["damping_ratio"])
    return PlantCase(man, plant, point["controllers"], point.setdefault("limits", {}))


# --- the summaries -------------------------------------------------------------------------------

#: the payload targets per point of the grid summary and the payload report: final error, residual
FINAL_ERROR_TARGET, RESIDUAL_TARGET = 2e-3, 1e-3  # [rad], [m]


def controller_summary(points: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per controller over points: how many settle, meet final error ≤ 2 mrad and residual ≤ 1 mm,
    the worst (max) final error and residual, and the median and max of the settling and cost
    ratios over the points where they exist."""
    import numpy as np

    out = {}
    for name in CONTROLLERS:
        ms = [p["controllers"][name] for p in points if name in p["controllers"]]
        run = [m for m in ms if m.get("final_angle_error") is not None]

        def stats(key):
            v = [m[key] for m in run if m.get(key) is not None]
            return (float(np.median(v)), float(np.max(v))) if v else (None, None)

        out[name] = {
            "points": len(ms), "runs": len(run),
            "settled": sum(m["settling_time"] is not None for m in run),
            "final_error_met": sum(m["final_angle_error"] <= FINAL_ERROR_TARGET for m in run),
            "residual_met": sum(m["residual_tip_amplitude"] <= RESIDUAL_TARGET for m in run),
            "max_final_angle_error": max((m["final_angle_error"] for m in run), default=None),
            "max_residual_tip_amplitude": max((m["residual_tip_amplitude"] for m in run), default=None),
            "median_time_optimal_ratio": stats("time_optimal_ratio")[0],
            "max_time_optimal_ratio": stats("time_optimal_ratio")[1],
            "median_cost_ratio": stats("cost_ratio")[0], "max_cost_ratio": stats("cost_ratio")[1],
        }
    return out


def summarise(results: Mapping[str, Any], env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The benchmark targets on the paper manoeuvre (and the grid when present)."""
    paper = results["paper_manoeuvre"]
    ppo, lqr = paper["ppo"], paper["lqr"]
    best_profile = min(PAPER_PROFILES, key=lambda n: paper[n]["residual_tip_amplitude"])
    best = paper[best_profile]["residual_tip_amplitude"]
    max_torque = float(env_kwargs.get("max_torque", MAX_TORQUE))
    out = {
        "best_paper_profile": best_profile,
        "residual_ratio_to_best_paper_profile": ppo["residual_tip_amplitude"] / best if best > 0 else None,
        "residual_target_met": ppo["residual_tip_amplitude"] <= 0.1 * best,
        "final_angle_error_target_met": ppo["final_angle_error"] <= 5e-3,
        "peak_torque_within_limit": ppo["peak_torque"] <= max_torque + 1e-6,
        "settling_time": ppo["settling_time"],
        "return_ratio_to_lqr": (ppo["return"] / lqr["return"]) if lqr["return"] not in (None, 0) else None,
    }
    if "robustness" in results:
        out["robustness_below_every_paper_profile"] = results["robustness"]["ppo_below_open_loop"]["paper_profiles"]["every_point"]
        out["robustness_below_every_open_loop"] = results["robustness"]["ppo_below_open_loop"]["all_open_loop"]["every_point"]
    return out


__all__ = ["ALL_MANOEUVRES", "CONTROLLERS", "DAMPING_RATIOS", "NOMINAL_CONTROLLERS", "OTHER_MANOEUVRES",
           "PAYLOAD_RATIOS", "SWEEP_DAMPING_RATIO", "SWEEP_PAYLOAD_RATIOS", "Infeasible", "PlantCase",
           "add_plant_limits", "controller_env_kwargs", "controller_summary", "evaluate_manoeuvre", "fe_plant_runs",
           "grid_cases", "make_controllers", "payload_plant", "payload_sweep", "robustness_grid",
           "solve_plant_optima", "summarise", "sweep_cases", "time_optimal_kwargs"]
