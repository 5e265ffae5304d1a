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
