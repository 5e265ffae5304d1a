"""The evaluation's reports: evaluation.md's tables and the JSON's plain data."""

from __future__ import annotations

import json
import math
from typing import Any, Mapping

from .suite import CONTROLLERS, FINAL_ERROR_TARGET, OTHER_MANOEUVRES, RESIDUAL_TARGET


def _plain(value: Any) -> Any:
    """Plain JSON data (config.to_plain), with non-finite floats as null."""
    from ..config import to_plain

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
    ("cost_ratio", "cost / optimum", 1.0, "{:.2f}"),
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


def _fmt(value, scale: float = 1.0, fmt: str = "{:.2f}", none: str = "—") -> str:
    return none if value is None else fmt.format(value * scale)


def summary_table(summary: Mapping[str, Mapping[str, Any]], title: str) -> str:
    """Per controller over a set of points: settled, final error and residual targets met, worst
    final error and residual, median (max) settling ratio and cost ratio."""
    lines = [f"### {title}", "",
             f"| controller | settled | θ error ≤ {FINAL_ERROR_TARGET * 1e3:g} mrad | residual ≤ {RESIDUAL_TARGET * 1e3:g} mm "
             "| max θ error [mrad] | max residual [mm] | settling / frontier, median (max) | cost / optimum, median (max) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, s in summary.items():
        if not s["runs"]:
            continue
        n = s["points"]
        feas = "" if s["runs"] == n else f" ({n - s['runs']} infeasible)"
        lines.append(
            f"| {name} | {s['settled']}/{n}{feas} | {s['final_error_met']}/{n} | {s['residual_met']}/{n} | "
            f"{_fmt(s['max_final_angle_error'], 1e3)} | {_fmt(s['max_residual_tip_amplitude'], 1e3)} | "
            f"{_fmt(s['median_time_optimal_ratio'])} ({_fmt(s['max_time_optimal_ratio'])}) | "
            f"{_fmt(s['median_cost_ratio'])} ({_fmt(s['max_cost_ratio'])}) |")
    return "\n".join(lines) + "\n"


def point_table(points, metric: str, title: str, scale: float = 1.0, fmt: str = "{:.2f}",
                none: str = "—", keys=("payload_ratio", "damping_ratio")) -> str:
    """One metric of every controller at each point (rows), with the point's keys first."""
    heads = {"payload_ratio": "m_p/m", "damping_ratio": "ξ", "manoeuvre": "manoeuvre"}
    lines = [f"### {title}", "", "| " + " | ".join(heads[k] for k in keys) + " | " + " | ".join(CONTROLLERS) + " |",
             "|" + "---|" * (len(CONTROLLERS) + len(keys))]
    for pt in points:
        cells = []
        for c in CONTROLLERS:
            m = pt["controllers"][c]
            cells.append("infeasible" if m.get("residual_tip_amplitude") is None else _fmt(m.get(metric), scale, fmt, none))
        lines.append("| " + " | ".join(f"{pt[k]:g}" if isinstance(pt[k], float) else str(pt[k]) for k in keys)
                     + " | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def limits_table(points, title: str, keys=("payload_ratio", "damping_ratio")) -> str:
    """The limits of each plant: the unconstrained time-optimal duration and its peak |v_t|, and the
    min_cost optimum's return."""
    heads = {"payload_ratio": "m_p/m", "damping_ratio": "ξ", "manoeuvre": "manoeuvre"}
    lines = [f"### {title}", "", "| " + " | ".join(heads[k] for k in keys)
             + " | payload [kg] | time-optimal duration [s] | its peak \\|v_t\\| [mm] | min_cost return |",
             "|" + "---|" * (len(keys) + 4)]
    for pt in points:
        lim = pt.get("limits", {})
        lines.append("| " + " | ".join(f"{pt[k]:g}" if isinstance(pt[k], float) else str(pt[k]) for k in keys)
                     + f" | {pt['payload_mass']:.3f} | {_fmt(lim.get('time_optimal_duration'), 1, '{:.3f}')} | "
                     f"{_fmt(lim.get('time_optimal_peak'), 1e3, '{:.1f}')} | {_fmt(lim.get('min_cost_return'))} |")
    return "\n".join(lines) + "\n"


def markdown_report(results: Mapping[str, Any]) -> str:
    parts = ["# FlexLink evaluation", "",
             "`oracle_lqr` is designed on the true plant (it knows the payload): a reference, never the row to beat. "
             "`lqg` reads the sensor observation. settling / frontier: settling time over the plant's time-optimal "
             "duration at the run's own peak |v_t|; cost / optimum: −return over −return of the plant's own "
             "`min_cost` optimum.", "",
             markdown_table(results["paper_manoeuvre"], "paper manoeuvre (0 → 0.5 rad in 0.2 s)")]
    if results.get("meta", {}).get("payload_limits") is False and "robustness" in results:
        parts.insert(3, "The payload plants' limits were not solved in this run (`--no-payload-limits`): their "
                        "settling and cost ratios are null.\n")
    for name, per in results.get("manoeuvres", {}).items():
        man = OTHER_MANOEUVRES[name]
        parts.append(markdown_table(per, f"{name} ({man.theta0:g} → {man.target:g} rad in {man.duration:g} s)"))
    if "robustness" in results:
        rob = results["robustness"]
        pts = rob["points"]
        if "summary" in rob:
            parts.append(summary_table(rob["summary"], f"robustness grid, per controller over its {len(pts)} points "
                                                       "(paper manoeuvre)"))
        parts.append(point_table(pts, "residual_tip_amplitude", "robustness: residual tip amplitude [mm]", 1e3))
        parts.append(point_table(pts, "final_angle_error", "robustness: final angle error [mrad]", 1e3))
        parts.append(point_table(pts, "time_optimal_ratio", "robustness: settling time / the plant's frontier "
                                                            "(— never settles)"))
        parts.append(point_table(pts, "cost_ratio", "robustness: cost / the plant's min_cost optimum"))
        parts.append(limits_table(pts, "robustness: the limits of each plant (paper manoeuvre)"))
        s = rob["ppo_below_open_loop"]
        parts += ["infeasible: the profile needs more than max_torque at T = 0.2 s with that payload.", "",
                  f"PPO below every paper profile at {s['paper_profiles']['points_below']}/{s['paper_profiles']['points']} "
                      f"points; below every open-loop profile (ZV/ZVD included) at {s['all_open_loop']['points_below']}/"
                      f"{s['all_open_loop']['points']}.", ""]
    if "payload_sweep" in results:
        sw = results["payload_sweep"]
        flat = [{**p, "manoeuvre": name} for name, pts in sw["manoeuvres"].items() for p in pts]
        ratios = ", ".join(f"{r:g}" for r in sw["payload_ratios"])
        if "summary" in sw:
            parts.append(summary_table(sw["summary"], f"payload sweep (m_p/m ∈ {{{ratios}}}, ξ = {sw['damping_ratio']:g}) "
                                                      f"on every manoeuvre, per controller over its {len(flat)} points"))
        parts.append("![settling time and residual against payload](payload_robustness.png)\n")
        keys = ("manoeuvre", "payload_ratio")
        parts.append(point_table(flat, "settling_time", "payload sweep: settling time [s] (— never)", 1.0, "{:.3f}",
                                 keys=keys))
        parts.append(point_table(flat, "residual_tip_amplitude", "payload sweep: residual tip amplitude [mm]", 1e3,
                                 keys=keys))
        parts.append(point_table(flat, "time_optimal_ratio", "payload sweep: settling time / the plant's frontier",
                                 keys=keys))
        parts.append(point_table(flat, "cost_ratio", "payload sweep: cost / the plant's min_cost optimum", keys=keys))
        parts.append(limits_table(flat, "payload sweep: the limits of each plant", keys=keys))
    if "fe_plant" in results:
        parts.append(markdown_table(results["fe_plant"]["controllers"],
                                    f"FE plant ({results['fe_plant']['n_elements']} elements), paper manoeuvre"))
    if "summary" in results:
        parts += ["### targets", "", "```", json.dumps(_plain(results["summary"]), indent=1), "```", ""]
    return "\n".join(parts)


def _mm(value) -> str:
    return "infeasible" if value is None else f"{value * 1e3:.2f}"
