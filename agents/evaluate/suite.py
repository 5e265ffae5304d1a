"""The evaluation suite: every controller on the evaluation manoeuvres, the robustness grid and the
FE plant, and the time-optimal ratios (see `agents.evaluate` for what is written)."""

from __future__ import annotations

from typing import Any, Mapping

from flexlink_gym import FlexibleLink, LinkParams
from flexlink_gym.defaults import CONTROL_DT, MAX_TORQUE
from flexlink_gym.manoeuvres import EVALUATION_MANOEUVRES, HELDOUT_MANOEUVRES, PAPER_MANOEUVRE, Manoeuvre
from flexlink_gym.metrics import EXTRA_METRIC_NAMES, METRIC_NAMES, time_optimal_ratio
from flexlink_gym.profiles import OPEN_LOOP, PAPER_PROFILES
from flexlink_gym.task import FlexLinkTask

from ..baselines import BASELINE_NAMES
from ..rollout import eval_env_kwargs, nominal_params, rollout

CONTROLLERS = BASELINE_NAMES + ("ppo",)
#: controllers that keep the nominal link's design on a perturbed plant (the others are re-sized to it)
NOMINAL_CONTROLLERS = ("lqr", "time_optimal", "optimal")
#: the manoeuvres of the evaluation beside the paper's: the other EVALUATION_MANOEUVRES, then the held-out ones
OTHER_MANOEUVRES = {**{k: m for k, m in EVALUATION_MANOEUVRES.items() if m != PAPER_MANOEUVRE}, **HELDOUT_MANOEUVRES}
PAYLOAD_RATIOS = (0.0, 0.15, 0.3)  # m_p / m of the robustness grid
DAMPING_RATIOS = (0.0, 0.01, 0.03)  # ξ of the robustness grid


def make_controllers(policy, params: LinkParams, manoeuvre: Manoeuvre, env_kwargs: Mapping[str, Any],
                     lqr_params: LinkParams | None = None) -> dict[str, Any]:
    """Baselines sized for `params` and the manoeuvre's duration (LQR for lqr_params), plus PPO."""
    from ..baselines import make_baselines

    max_torque = float(env_kwargs.get("max_torque", MAX_TORQUE))
    control_dt = float(env_kwargs.get("control_dt", CONTROL_DT))
    plan_kwargs = eval_env_kwargs(env_kwargs, manoeuvre)
    out = dict(make_baselines(params, max_torque=max_torque, duration=manoeuvre.duration, control_dt=control_dt,
                              env_kwargs=plan_kwargs))
    if lqr_params is not None:  # the feedback law and the plans stay those of the nominal link
        nominal = make_baselines(lqr_params, max_torque=max_torque, duration=manoeuvre.duration, control_dt=control_dt,
                                 env_kwargs=plan_kwargs)
        out.update({name: nominal[name] for name in NOMINAL_CONTROLLERS})
    out["ppo"] = policy
    return {name: out[name] for name in CONTROLLERS}


def evaluate_manoeuvre(policy, manoeuvre: Manoeuvre, env_kwargs: Mapping[str, Any], seed: int = 0,
                       params: LinkParams | None = None, lqr_params: LinkParams | None = None):
    """{controller: Rollout} for one manoeuvre (on `params`, default the nominal plant)."""
    plant = params if params is not None else nominal_params(env_kwargs)
    ctrls = make_controllers(policy, plant, manoeuvre, env_kwargs, lqr_params=lqr_params)
    out = {}
    for name, c in ctrls.items():
        try:
            out[name] = rollout(c, manoeuvre, env_kwargs, params=plant, seed=seed)
        except ValueError as exc:
            if name == "ppo" or name in NOMINAL_CONTROLLERS:
                raise
            out[name] = Infeasible(str(exc))  # e.g. the profile needs more than max_torque on this plant
    return out


class Infeasible:
    """An open-loop profile that cannot be sized within max_torque for a plant: no run, metrics null."""

    def __init__(self, reason: str):
        self.reason = reason
        self.metrics = {**{name: None for name in METRIC_NAMES + EXTRA_METRIC_NAMES}, "infeasible": reason}


def robustness_grid(policy, env_kwargs: Mapping[str, Any], seed: int = 0, payload_ratios=PAYLOAD_RATIOS,
                    damping_ratios=DAMPING_RATIOS, manoeuvre: Manoeuvre = PAPER_MANOEUVRE) -> dict[str, Any]:
    nominal = nominal_params(env_kwargs)
    points = []
    for ratio in payload_ratios:
        for xi in damping_ratios:
            plant = nominal.replace(payload_mass=float(ratio) * nominal.link_mass, damping_ratio=float(xi))
            runs = evaluate_manoeuvre(policy, manoeuvre, env_kwargs, seed, params=plant, lqr_params=nominal)
            points.append({
                "payload_ratio": float(ratio), "payload_mass": plant.payload_mass, "damping_ratio": float(xi),
                # the frontier is solved for the nominal link only
                "controllers": {name: {**r.metrics, "time_optimal_ratio": None} for name, r in runs.items()},
            })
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


def time_optimal_kwargs(manoeuvre: Manoeuvre, env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    task = FlexLinkTask(**eval_env_kwargs(env_kwargs, manoeuvre))
    return dict(params=task.params, theta0=manoeuvre.theta0, target=manoeuvre.target, max_torque=task.max_torque,
                control_dt=task.control_dt, sim_dt=task.sim_dt)


def add_time_optimal_ratios(per_controller: dict[str, dict[str, Any]], manoeuvre: Manoeuvre,
                            env_kwargs: Mapping[str, Any]) -> None:
    """Adds `time_optimal_ratio` to each controller's metrics: its settling time over the duration
    of the time-optimal move with |v_t| bounded by the run's own max |v_t| (nominal link; cached)."""
    from flexlink_gym.optimal import time_optimal_duration

    kw = time_optimal_kwargs(manoeuvre, env_kwargs)
    link = FlexibleLink(kw["params"])
    sag = max(abs(link.static_tip_deflection(manoeuvre.theta0)), abs(link.static_tip_deflection(manoeuvre.target)))
    for m in per_controller.values():
        if m.get("settling_time") is None or m.get("max_tip_deflection") is None:
            m["time_optimal_ratio"] = None
            continue
        bound = max(float(m["max_tip_deflection"]), sag * (1 + 1e-9))
        m["time_optimal_ratio"] = time_optimal_ratio(m["settling_time"], time_optimal_duration(
            max_tip_deflection=bound, cache=True, **kw))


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
