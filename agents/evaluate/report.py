"""The evaluation's reports: evaluation.md's tables and the JSON's plain data."""

from __future__ import annotations

import json
import math
from typing import Any, Mapping

from .suite import CONTROLLERS, OTHER_MANOEUVRES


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
