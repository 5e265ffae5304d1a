"""The frontier as a CSV table and a figure, with each controller's (peak, settling time) point.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from .time_optimal import Frontier


def write_frontier_csv(front: Frontier, path, points: Mapping[str, tuple[float, float | None]] | None = None) -> None:
    """CSV of the frontier (kind=frontier) and of controllers' (max |v_t|, settling time) points."""
    lines = ["kind,name,bound_m,peak_tip_deflection_m,duration_s,solve_time_s"]
    for r in front.rows():
        b = "" if r["bound_m"] is None else f"{r['bound_m']:.6g}"
        lines.append(f"frontier,time_optimal,{b},{r['peak_tip_deflection_m']:.6g},{r['duration_s']:.6g},"
                     f"{r['solve_time_s']:.3g}")
    for name, (peak, settle) in (points or {}).items():
        lines.append(f"controller,{name},,{peak:.6g},{'' if settle is None else f'{settle:.6g}'},")
    Path(path).write_text("\n".join(lines) + "\n")


def plot_frontier(front: Frontier, points: Mapping[str, tuple[float, float | None]] | None, path) -> None:
    """Figure at `path`: minimum rest-to-rest time against the peak-deflection bound, with each
    controller's (max |v_t| [m], settling time [s] or None) point from `points`; controllers that
    never settle are drawn at the top edge. Needs matplotlib (the `plots` extra)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.4))
    pts = dict(points or {})
    order = np.argsort(front.peaks)
    peaks, durs = front.peaks[order] * 1e3, front.durations[order]
    right = max([peaks[-1]] + [1e3 * p for p, _ in pts.values()]) * 1.05
    # beyond the unconstrained peak the bound no longer binds: the frontier is flat
    px, py = np.append(peaks, right), np.append(durs, durs[-1])
    ax.plot(px, py, "k-", lw=1.6, label="time-optimal frontier")
    ax.plot(peaks, durs, "ko", ms=3)
    # certainly infeasible: below the duration of the next looser solved bound (tighter is never faster)
    ax.fill_between(px, 0, py, step="pre", color="0.9", label="infeasible")
    settled = [s for _, s in pts.values() if s is not None]
    top = max([durs.max()] + settled) * 1.15
    for name, (peak, settle) in pts.items():
        if settle is None:
            ax.plot(peak * 1e3, top * 0.97, "^", ms=7, label=f"{name} (never settles)")
        else:
            ax.plot(peak * 1e3, settle, "o", ms=7, label=name)
    ax.set_xlabel("peak tip deflection max |v_t| [mm]")
    ax.set_ylabel("rest-to-rest / settling time [s]")
    ax.set_ylim(0, top)
    ax.set_title(f"Time-optimal frontier, θ {front.theta0:g} → {front.target:g} rad")
    ax.set_xlim(0, right)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
