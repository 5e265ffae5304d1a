"""The evaluation's figures: the paper manoeuvre's θ, v_t, τ and the time-optimal frontiers."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from flexlink_gym.manoeuvres import Manoeuvre

from ..rollout import Rollout
from .suite import time_optimal_kwargs


def write_frontier(per_controller: Mapping[str, Mapping[str, Any]], manoeuvre: Manoeuvre,
                   env_kwargs: Mapping[str, Any], stem: Path) -> None:
    """STEM.csv and STEM.png: the minimum rest-to-rest time against the peak-|v_t| bound, with every
    controller's (max |v_t|, settling time) on it."""
    from flexlink_gym.optimal import frontier, plot_frontier, write_frontier_csv

    front = frontier(cache=True, **time_optimal_kwargs(manoeuvre, env_kwargs))
    points = {name: (m["max_tip_deflection"], m["settling_time"]) for name, m in per_controller.items()
              if m.get("max_tip_deflection") is not None}
    write_frontier_csv(front, stem.with_suffix(".csv"), points)
    plot_frontier(front, points, stem.with_suffix(".png"))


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


def payload_points(results: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    """The paper manoeuvre's points at ξ = the payload sweep's damping, from the robustness grid and
    the sweep (one per payload ratio, ascending)."""
    xi = results["payload_sweep"]["damping_ratio"]
    pts = {p["payload_ratio"]: p for p in results["robustness"]["points"] if p["damping_ratio"] == xi}
    pts.update({p["payload_ratio"]: p for p in results["payload_sweep"]["manoeuvres"]["paper_manoeuvre"]})
    return [pts[r] for r in sorted(pts)]


def plot_payload_robustness(results: Mapping[str, Any], path: str | Path, horizon: float = 1.0) -> None:
    """Settling time [s] and residual tip amplitude [mm] against the payload ratio m_p/m on the paper
    manoeuvre at the sweep's damping, one line per controller; a run that never settles is drawn at
    the episode's end (`horizon` [s]) with an open marker."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    points = payload_points(results)
    ratios = np.array([p["payload_ratio"] for p in points])
    names = list(points[0]["controllers"])
    fig, (ax_s, ax_r) = plt.subplots(2, 1, figsize=(8, 8), sharex=True)
    cmap = plt.get_cmap("tab20")
    for i, name in enumerate(names):
        ms = [p["controllers"][name] for p in points]
        if all(m.get("residual_tip_amplitude") is None for m in ms):
            continue  # infeasible on every plant
        style = dict(lw=2.2, color="k") if name == "ppo" else dict(lw=1.1, color=cmap(i % 20))
        if name == "oracle_lqr":
            style["ls"] = "--"
        settle = np.array([np.nan if m.get("settling_time") is None else m["settling_time"] for m in ms])
        never = np.array([m.get("residual_tip_amplitude") is not None and m.get("settling_time") is None for m in ms])
        resid = np.array([np.nan if m.get("residual_tip_amplitude") is None else m["residual_tip_amplitude"] * 1e3
                          for m in ms])
        label = "oracle_lqr (knows the payload)" if name == "oracle_lqr" else name
        ax_s.plot(ratios, settle, marker="o", ms=4, label=label, **style)
        ax_s.plot(ratios[never], np.full(never.sum(), horizon), ls="none", marker="o", mfc="none", ms=6,
                  color=style["color"])
        ax_r.semilogy(ratios, np.maximum(resid, 1e-4), marker="o", ms=4, label=label, **style)
    ax_s.axhline(horizon, color="grey", ls=":", lw=0.8)
    ax_r.axhline(1.0, color="grey", ls=":", lw=0.8)
    ax_s.set_ylabel("settling time [s] (open marker at 1 s: never)")
    ax_r.set_ylabel("residual tip amplitude [mm]")
    ax_r.set_xlabel("payload m_p / m (m = %.3g kg)" % (points[-1]["payload_mass"] / max(ratios[-1], 1e-12)))
    ax_s.legend(ncol=3, fontsize=7)
    for ax in (ax_s, ax_r):
        ax.grid(alpha=0.3, which="both")
    xi = results["payload_sweep"]["damping_ratio"]
    fig.suptitle(f"paper manoeuvre with an unknown tip payload (ξ = {xi:g}): only oracle_lqr is told it")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
