"""Evaluation of a trained PPO run against every baseline, with the episode metrics of `flexlink_gym.metrics`.

    python -m agents.evaluate agents/pretrained --out out/eval [--seed 0] [--quick] [--video]

writes OUT/evaluation.json, OUT/evaluation.md, OUT/paper_manoeuvre.png (θ(t), v_t(t), τ(t) of
every controller on the paper manoeuvre), OUT/frontier_<manoeuvre>.png/.csv (the time-optimal
frontier of each EVALUATION_MANOEUVRES entry with every controller's (max |v_t|, settling time) on it) and, with
--video, OUT/paper_manoeuvre.mp4/.gif. The JSON:

    {"paper_manoeuvre": {CONTROLLER: {METRIC: value}},
     "manoeuvres":      {NAME: {CONTROLLER: {METRIC: value}}},   # the other EVALUATION_MANOEUVRES, HELDOUT_MANOEUVRES
     "robustness":      {"payload_ratios": [..], "damping_ratios": [..],
                         "points": [{"payload_ratio", "payload_mass", "damping_ratio",
                                     "controllers": {CONTROLLER: {METRIC: value}}}, ..],
                         "ppo_below_open_loop": {...}},
     "fe_plant":        {"n_elements": 10, "controllers": {CONTROLLER: {METRIC: value}}},
     "meta":            {...}}

Controllers: `bang_bang`, `triangular`, `trapezoidal`, `zv`, `zvd`, `lqr`, `time_optimal` (the
unconstrained time-optimal plan, then the LQR holds the target), `optimal` (the `min_cost` plan:
the open-loop optimum of the env's return) (agents.baselines) and `ppo`. Metrics: `METRIC_NAMES`
(the table of `flexlink_gym.metrics`' docstring), with
`torque_variation` and `time_optimal_ratio` (settling time over the time-optimal duration at the
run's own peak |v_t|; on the nominal manoeuvres and the FE plant, null on the robustness grid). Every run is one deterministic episode of the manoeuvre's horizon from rest in static
equilibrium, with no domain randomisation and no observation noise, so the evaluation is
deterministic given the seed (the seed only reaches env.reset).

- **Robustness grid** (paper manoeuvre): payload ratio m_p/m × damping ratio ξ. The open-loop
  profiles (and ZV/ZVD) are re-sized for each payload and re-tuned to each plant, as the paper
  does; PPO, the LQR and the two plans are unchanged (nominal gain, nominal plans).
- **FE plant** (paper manoeuvre): the plant is `FiniteElementLink(params, n_elements=10)`. The
  controllers see FlexLink-v0's observation with a the assumed-mode coordinates of the FE
  deflection (`flexlink_gym.fe_plant.ModalProjection`; the loop is `agents.rollout.fe_rollout`); the metrics use the FE tip deflection, and FlexLink-v0's
  task scores each reached state (`FlexLinkTask.score`): the return and the failure rules are the env's.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from flexlink_gym import FlexibleLink, LinkParams
from flexlink_gym.defaults import CONTROL_DT, MAX_TORQUE
from flexlink_gym.manoeuvres import EVALUATION_MANOEUVRES, HELDOUT_MANOEUVRES, PAPER_MANOEUVRE, Manoeuvre
from flexlink_gym.metrics import EXTRA_METRIC_NAMES, METRIC_NAMES, time_optimal_ratio
from flexlink_gym.profiles import OPEN_LOOP, PAPER_PROFILES
from flexlink_gym.task import FlexLinkTask

from .baselines import BASELINE_NAMES
from .run_dir import RunDir
from .rollout import FE_ELEMENTS, Rollout, eval_env_kwargs, fe_rollout, nominal_params, rollout

CONTROLLERS = BASELINE_NAMES + ("ppo",)
#: controllers that keep the nominal link's design on a perturbed plant (the others are re-sized to it)
NOMINAL_CONTROLLERS = ("lqr", "time_optimal", "optimal")
#: the manoeuvres of the evaluation beside the paper's: the other EVALUATION_MANOEUVRES, then the held-out ones
OTHER_MANOEUVRES = {**{k: m for k, m in EVALUATION_MANOEUVRES.items() if m != PAPER_MANOEUVRE}, **HELDOUT_MANOEUVRES}
PAYLOAD_RATIOS = (0.0, 0.15, 0.3)  # m_p / m of the robustness grid
DAMPING_RATIOS = (0.0, 0.01, 0.03)  # ξ of the robustness grid


# ---------------------------------------------------------------------------------------------
# the whole evaluation


def make_controllers(policy, params: LinkParams, manoeuvre: Manoeuvre, env_kwargs: Mapping[str, Any],
                     lqr_params: LinkParams | None = None) -> dict[str, Any]:
    """Baselines sized for `params` and the manoeuvre's duration (LQR for lqr_params), plus PPO."""
    from .baselines import make_baselines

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


def evaluate_run(run_dir: str | Path, out_dir: str | Path, seed: int = 0, quick: bool = False, verbose: int = 1,
                 model_file: str | None = None, video: bool = False) -> dict[str, Any]:
    """Evaluate the run's policy and every baseline; writes evaluation.json, evaluation.md, plots."""
    from .policy import load_policy

    start = time.time()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    policy = load_policy(run_dir, model_file=model_file)
    env_kwargs = policy.env_kwargs
    paper_runs = evaluate_manoeuvre(policy, PAPER_MANOEUVRE, env_kwargs, seed)
    results: dict[str, Any] = {"paper_manoeuvre": {name: r.metrics for name, r in paper_runs.items()}}
    frontiers = {"paper_manoeuvre": PAPER_MANOEUVRE}
    if not quick:
        results["manoeuvres"] = {
            name: {c: r.metrics for c, r in evaluate_manoeuvre(policy, man, env_kwargs, seed).items()}
            for name, man in OTHER_MANOEUVRES.items()
        }
        frontiers.update({name: man for name, man in EVALUATION_MANOEUVRES.items() if man != PAPER_MANOEUVRE})
        results["robustness"] = robustness_grid(policy, env_kwargs, seed)
        ctrls = make_controllers(policy, nominal_params(env_kwargs), PAPER_MANOEUVRE, env_kwargs)
        results["fe_plant"] = {
            "n_elements": FE_ELEMENTS, "manoeuvre": "paper_manoeuvre",
            "controllers": {name: fe_rollout(c, PAPER_MANOEUVRE, env_kwargs).metrics for name, c in ctrls.items()},
        }
        add_time_optimal_ratios(results["fe_plant"]["controllers"], PAPER_MANOEUVRE, env_kwargs)
    for name, man in frontiers.items():
        per = results["paper_manoeuvre"] if name == "paper_manoeuvre" else results["manoeuvres"][name]
        add_time_optimal_ratios(per, man, env_kwargs)
        write_frontier(per, man, env_kwargs, out_dir / f"frontier_{name}")
    if not quick:  # the held-out manoeuvres get their ratios, not a frontier figure (its solves cost ~1 min each)
        for name, man in HELDOUT_MANOEUVRES.items():
            add_time_optimal_ratios(results["manoeuvres"][name], man, env_kwargs)
    results["summary"] = summarise(results, env_kwargs)
    results["meta"] = {
        "run_dir": str(run_dir), "model_file": model_file or RunDir.MODEL, "seed": int(seed), "quick": bool(quick),
        "env_kwargs": _plain(env_kwargs), "metrics": list(METRIC_NAMES + EXTRA_METRIC_NAMES), "controllers": list(CONTROLLERS),
        "wall_time_s": round(time.time() - start, 2),
    }
    (out_dir / RunDir.EVALUATION).write_text(json.dumps(_plain(results), indent=1, allow_nan=False))
    (out_dir / "evaluation.md").write_text(markdown_report(results))
    plot_paper_manoeuvre(paper_runs, out_dir / "paper_manoeuvre.png")
    if video:
        from .video import render_paper_manoeuvre_video

        render_paper_manoeuvre_video(policy, env_kwargs, out_dir, seed=seed)
    if verbose:
        print(markdown_table(results["paper_manoeuvre"], "paper manoeuvre (0 → 0.5 rad in 0.2 s)"))
        print(f"evaluation written to {out_dir} in {time.time() - start:.1f} s")
    return results


def _time_optimal_kwargs(manoeuvre: Manoeuvre, env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    task = FlexLinkTask(**eval_env_kwargs(env_kwargs, manoeuvre))
    return dict(params=task.params, theta0=manoeuvre.theta0, target=manoeuvre.target, max_torque=task.max_torque,
                control_dt=task.control_dt, sim_dt=task.sim_dt)


def add_time_optimal_ratios(per_controller: dict[str, dict[str, Any]], manoeuvre: Manoeuvre,
                            env_kwargs: Mapping[str, Any]) -> None:
    """Adds `time_optimal_ratio` to each controller's metrics: its settling time over the duration
    of the time-optimal move with |v_t| bounded by the run's own max |v_t| (nominal link; cached)."""
    from flexlink_gym.optimal import time_optimal_duration

    kw = _time_optimal_kwargs(manoeuvre, env_kwargs)
    link = FlexibleLink(kw["params"])
    sag = max(abs(link.static_tip_deflection(manoeuvre.theta0)), abs(link.static_tip_deflection(manoeuvre.target)))
    for m in per_controller.values():
        if m.get("settling_time") is None or m.get("max_tip_deflection") is None:
            m["time_optimal_ratio"] = None
            continue
        bound = max(float(m["max_tip_deflection"]), sag * (1 + 1e-9))
        m["time_optimal_ratio"] = time_optimal_ratio(m["settling_time"], time_optimal_duration(
            max_tip_deflection=bound, cache=True, **kw))


def write_frontier(per_controller: Mapping[str, Mapping[str, Any]], manoeuvre: Manoeuvre,
                   env_kwargs: Mapping[str, Any], stem: Path) -> None:
    """STEM.csv and STEM.png: the minimum rest-to-rest time against the peak-|v_t| bound, with every
    controller's (max |v_t|, settling time) on it."""
    from flexlink_gym.optimal import frontier, plot_frontier, write_frontier_csv

    front = frontier(cache=True, **_time_optimal_kwargs(manoeuvre, env_kwargs))
    points = {name: (m["max_tip_deflection"], m["settling_time"]) for name, m in per_controller.items()
              if m.get("max_tip_deflection") is not None}
    write_frontier_csv(front, stem.with_suffix(".csv"), points)
    plot_frontier(front, points, stem.with_suffix(".png"))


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


# ---------------------------------------------------------------------------------------------
# reports


def _plain(value: Any) -> Any:
    """Plain JSON data (config.to_plain), with non-finite floats as null."""
    from .config import to_plain

    return _finite(to_plain(value))


def _finite(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


_COLUMNS = (
    ("final_angle_error", "θ error [mrad]", 1e3, "{:.2f}"),
    ("residual_tip_amplitude", "residual [mm]", 1e3, "{:.2f}"),
    ("max_tip_deflection", "max v_t [mm]", 1e3, "{:.1f}"),
    ("settling_time", "settling [s]", 1.0, "{:.3f}"),
    ("peak_torque", "peak τ [N·m]", 1.0, "{:.1f}"),
    ("control_effort", "∫τ² dt [N²m²s]", 1.0, "{:.1f}"),
    ("torque_variation", "Σ\\|Δτ\\| [N·m]", 1.0, "{:.0f}"),
    ("time_optimal_ratio", "settling / frontier", 1.0, "{:.2f}"),
    ("return", "return", 1.0, "{:.2f}"),
)


def markdown_table(per_controller: Mapping[str, Mapping[str, Any]], title: str) -> str:
    head = "| controller | " + " | ".join(c[1] for c in _COLUMNS) + " |"
    lines = [f"### {title}", "", head, "|" + "---|" * (len(_COLUMNS) + 1)]
    for name, m in per_controller.items():
        cells = []
        for key, _, scale, fmt in _COLUMNS:
            v = m.get(key)
            cells.append("—" if v is None else fmt.format(v * scale))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def markdown_report(results: Mapping[str, Any]) -> str:
    parts = ["# FlexLink evaluation", "", markdown_table(results["paper_manoeuvre"], "paper manoeuvre (0 → 0.5 rad in 0.2 s)")]
    for name, per in results.get("manoeuvres", {}).items():
        man = OTHER_MANOEUVRES[name]
        parts.append(markdown_table(per, f"{name} ({man.theta0:g} → {man.target:g} rad in {man.duration:g} s)"))
    if "robustness" in results:
        rob = results["robustness"]
        parts += ["### robustness: residual tip amplitude [mm] on the paper manoeuvre", "",
                  "| m_p/m | ξ | " + " | ".join(CONTROLLERS) + " |", "|" + "---|" * (len(CONTROLLERS) + 2)]
        for pt in rob["points"]:
            cells = [_mm(pt["controllers"][c]["residual_tip_amplitude"]) for c in CONTROLLERS]
            parts.append(f"| {pt['payload_ratio']:g} | {pt['damping_ratio']:g} | " + " | ".join(cells) + " |")
        s = rob["ppo_below_open_loop"]
        parts += ["", "infeasible: the profile needs more than max_torque at T = 0.2 s with that payload.", "",
                  f"PPO below every paper profile at {s['paper_profiles']['points_below']}/{s['paper_profiles']['points']} "
                      f"points; below every open-loop profile (ZV/ZVD included) at {s['all_open_loop']['points_below']}/"
                      f"{s['all_open_loop']['points']}.", ""]
    if "fe_plant" in results:
        parts.append(markdown_table(results["fe_plant"]["controllers"],
                                    f"FE plant ({results['fe_plant']['n_elements']} elements), paper manoeuvre"))
    if "summary" in results:
        parts += ["### targets", "", "```", json.dumps(_plain(results["summary"]), indent=1), "```", ""]
    return "\n".join(parts)


def _mm(value) -> str:
    return "infeasible" if value is None else f"{value * 1e3:.2f}"


def plot_paper_manoeuvre(runs: Mapping[str, Rollout], path: str | Path) -> None:
    """θ(t), v_t(t) and τ(t) of every controller on the paper manoeuvre."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for name, r in runs.items():
        style = dict(lw=2.0, color="k") if name == "ppo" else dict(lw=1.0)
        axes[0].plot(r.t, r.theta, label=name, **style)
        axes[1].plot(r.t, r.tip_deflection * 1e3, label=name, **style)
        axes[2].step(r.t[:-1], r.torque, where="post", label=name, **style)
    first = next(iter(runs.values()))
    axes[0].axhline(first.target, color="grey", ls=":", lw=0.8)
    axes[0].set_ylabel("θ [rad]")
    axes[1].set_ylabel("tip deflection v_t [mm]")
    axes[2].set_ylabel("torque τ [N·m]")
    axes[2].set_xlabel("t [s]")
    axes[0].legend(ncol=4, fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle("paper manoeuvre: θ 0 → 0.5 rad in T = 0.2 s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", help="training run directory (model.zip, vecnormalize.pkl, config.yml)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--seed", type=int, default=0, help="seed of env.reset (default 0)")
    parser.add_argument("--quick", action="store_true", help="paper manoeuvre only (no other manoeuvres, grid or FE plant)")
    parser.add_argument("--model", default=None, help="model file in the run (default model.zip; e.g. best_model.zip)")
    parser.add_argument("--video", action="store_true",
                        help="also write paper_manoeuvre.mp4/.gif: PPO beside the best paper profile and the LQR")
    ns = parser.parse_args(argv)
    try:
        evaluate_run(ns.run_dir, ns.out, seed=ns.seed, quick=ns.quick, model_file=ns.model, video=ns.video)
    except ValueError as exc:
        parser.error(str(exc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
