"""The sweep's reports: sweep.md, sweep_curves.png, search.json and search.md."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..run_dir import RunDir
from .statistics import CONTROLLER, aggregate, iqm_interval, seed_entry


CURVE_METRICS = ("return", "final_angle_error", "residual_tip_amplitude", "max_tip_deflection")


#: metric -> (column title, scale, format) of the markdown tables
_COLUMNS = {
    "final_angle_error": ("θ error [mrad]", 1e3, "{:.2f}"),
    "residual_tip_amplitude": ("residual [mm]", 1e3, "{:.2f}"),
    "max_tip_deflection": ("max v_t [mm]", 1e3, "{:.1f}"),
    "settling_time": ("settling [s]", 1.0, "{:.3f}"),
    "peak_torque": ("peak τ [N·m]", 1.0, "{:.1f}"),
    "control_effort": ("∫τ² dt [N²m²s]", 1.0, "{:.1f}"),
    "return": ("return", 1.0, "{:.2f}"),
    "torque_variation": ("Σ\\|Δτ\\| [N·m]", 1.0, "{:.1f}"),
    "time_optimal_ratio": ("T / T_opt", 1.0, "{:.2f}"),
}


def _fmt(metric: str, value: Any) -> str:
    if value is None:
        return "—"
    _, scale, fmt = _COLUMNS.get(metric, (metric, 1.0, "{:.4g}"))
    return fmt.format(value * scale)


def _fmt_stats(metric: str, st: Mapping[str, Any], n_seeds: int) -> str:
    if st["iqm"] is None:
        return f"— (0/{n_seeds})"
    text = f"{_fmt(metric, st['iqm'])} [{_fmt(metric, st['ci95'][0])}, {_fmt(metric, st['ci95'][1])}]"
    return text + (f" ({st['n']}/{n_seeds})" if st["n"] < n_seeds else "")


def _table(title: str, rows: Mapping[str, Mapping[str, Any]], stats: Mapping[str, Mapping[str, Any]], n_seeds: int,
           label: str = "seed") -> list[str]:
    metrics = list(dict.fromkeys([m for r in rows.values() for m in r] + list(stats)))
    lines = [f"### {title}", "", f"| {label} | " + " | ".join(_COLUMNS.get(m, (m,))[0] for m in metrics) + " |",
             "|" + "---|" * (len(metrics) + 1)]
    for name, r in rows.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(m, r.get(m)) for m in metrics) + " |")
    lines.append("| **IQM [95 % CI]** | " + " | ".join(_fmt_stats(m, stats[m], n_seeds) if m in stats else "—"
                                                     for m in metrics) + " |")
    lines.append("| min / max | " + " | ".join(f"{_fmt(m, stats[m]['min'])} / {_fmt(m, stats[m]['max'])}"
                                              if m in stats else "—" for m in metrics) + " |")
    return lines + [""]


def markdown_report(sweep: Mapping[str, Any]) -> str:
    seeds, agg = sweep["seeds"], sweep["aggregate"]
    n = len(seeds)
    parts = ["# FlexLink PPO sweep", "",
             f"{n} seeds ({', '.join(seeds)}); PPO on every evaluation manoeuvre. IQM: interquartile mean over the seeds; "
             f"95 % CI: stratified bootstrap ({agg['bootstrap_reps']} replications, rliable). "
             "— is null (never settled); (k/n) marks an IQM over the k seeds that have a value.", ""]
    parts += _table("paper manoeuvre (0 → 0.5 rad in 0.2 s)", {s: e["paper_manoeuvre"] for s, e in seeds.items()},
                    agg["paper_manoeuvre"], n)
    for name, stats in agg.get("manoeuvres", {}).items():
        parts += _table(name, {s: e.get("manoeuvres", {}).get(name, {}) for s, e in seeds.items()}, stats, n)
    if "fe_plant" in agg:
        parts += _table("FE plant, paper manoeuvre", {s: e.get("fe_plant", {}) for s, e in seeds.items()},
                        agg["fe_plant"], n)
    if "robustness" in agg:
        parts += ["## robustness grid (paper manoeuvre): payload ratio m_p/m × damping ratio ξ", ""]
        for k, pt in enumerate(agg["robustness"]["points"]):
            rows = {}
            for s, e in seeds.items():
                for spt in e.get("robustness", {}).get("points", []):
                    if (spt["payload_ratio"], spt["damping_ratio"]) == (pt["payload_ratio"], pt["damping_ratio"]):
                        rows[s] = spt["metrics"]
            parts += _table(f"m_p/m = {pt['payload_ratio']:g}, ξ = {pt['damping_ratio']:g}", rows, pt["metrics"], n)
    timing = [e.get("timing", {}) for e in seeds.values()]
    parts += ["## cost", "", "| seed | train [s] | evaluation [s] | trial [s] | steps |", "|---|---|---|---|---|"]
    for s, t in zip(seeds, timing):
        cells = [t.get("train_s"), t.get("evaluation_s"), t.get("trial_s"), t.get("num_timesteps")]
        parts.append(f"| {s} | " + " | ".join("—" if c is None else f"{c:.0f}" if isinstance(c, float) else str(c)
                                               for c in cells) + " |")
    return "\n".join(parts) + "\n"


def load_curves(run_dir: Path) -> list[dict[str, Any]]:
    path = RunDir(run_dir).evaluations
    return json.loads(path.read_text()) if path.is_file() else []


def plot_curves(curves: Mapping[str, list[dict[str, Any]]], path: Path, reps: int) -> bool:
    """Every seed's evaluation curves (mean over the evaluation manoeuvres) with the IQM and its
    95 % band at the evaluation points all seeds share; False when no seed has an evaluation."""
    if not any(curves.values()):
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    shared = sorted(set.intersection(*(set(h["timesteps"] for h in hist) for hist in curves.values() if hist))
                    if all(curves.values()) else set())
    for ax, metric in zip(axes.flat, CURVE_METRICS):
        _, scale, _ = _COLUMNS.get(metric, (metric, 1.0, ""))
        for seed, hist in curves.items():
            pts = [(h["timesteps"], h["mean"].get(metric)) for h in hist if h["mean"].get(metric) is not None]
            if pts:
                t, v = zip(*pts)
                ax.plot(t, np.array(v) * scale, lw=0.9, alpha=0.6, label=f"seed {seed}")
        if shared:
            table = {s: {h["timesteps"]: h["mean"].get(metric) for h in hist} for s, hist in curves.items()}
            cols = [t for t in shared if all(table[s].get(t) is not None for s in table)]
            if cols:
                scores = np.array([[table[s][t] for t in cols] for s in table], dtype=float)
                iqm, lo, hi = iqm_interval(scores, reps)
                ax.plot(cols, iqm * scale, color="k", lw=2, label="IQM")
                ax.fill_between(cols, lo * scale, hi * scale, color="k", alpha=0.15, label="95 % CI")
        ax.set_title(_COLUMNS.get(metric, (metric,))[0])
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("env steps")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle("PPO evaluation over training (mean over the evaluation manoeuvres), all seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write_sweep_reports(out: Path, seeds: Sequence[int], reps: int, meta: Mapping[str, Any] | None = None,
                        trial_times: Mapping[int, float] | None = None, shown_as: str | Path | None = None) -> dict[str, Any]:
    """DIR/sweep.json, DIR/sweep.md and DIR/sweep_curves.png from the seeds' run directories.

    shown_as: DIR as the run_dir entries name it (default: DIR itself), e.g. the --out as given."""
    entries: dict[str, dict[str, Any]] = {}
    missing = []
    for seed in seeds:
        run_dir = out / f"seed_{seed}"
        if RunDir(run_dir).evaluation_json.is_file():
            entries[str(seed)] = seed_entry(run_dir)
            entries[str(seed)]["run_dir"] = str(Path(shown_as if shown_as is not None else out) / f"seed_{seed}")
            if trial_times and seed in trial_times:
                entries[str(seed)]["timing"]["trial_s"] = trial_times[seed]
        else:
            missing.append(int(seed))
    sweep: dict[str, Any] = {"seeds": entries, "aggregate": aggregate(entries, reps) if entries else {}}
    if missing:
        sweep["missing_seeds"] = missing
    curves = {s: load_curves(out / f"seed_{s}") for s in entries}
    has_curves = bool(entries) and plot_curves(curves, out / "sweep_curves.png", min(reps, 2000))
    sweep["meta"] = {**(meta or {}), "controller": CONTROLLER, "curves": "sweep_curves.png" if has_curves else None}
    (out / "sweep.json").write_text(json.dumps(sweep, indent=1, allow_nan=False))
    if entries:
        (out / "sweep.md").write_text(markdown_report(sweep))
    return sweep


def write_search_reports(out: Path, results: list[dict[str, Any]], metric: str, mode: str) -> dict[str, Any]:
    ranked = sorted(results, key=lambda r: (r["objective"] is None,
                                            (r["objective"] if mode == "min" else -r["objective"]) if r["objective"] is not None else 0))
    search = {"objective": {"metric": metric, "mode": mode}, "best": ranked[0] if ranked else None, "trials": ranked}
    (out / "search.json").write_text(json.dumps(search, indent=1, allow_nan=False))
    keys = list(dict.fromkeys(k for r in ranked for k in r["hyperparams"]))
    lines = ["# FlexLink PPO hyperparameter search", "", f"objective: {mode} {metric}", "",
             "| trial | " + " | ".join(keys) + f" | {metric} | run dir |", "|" + "---|" * (len(keys) + 3)]
    for r in ranked:
        lines.append(f"| {r['trial_id']} | " + " | ".join(str(r["hyperparams"].get(k)) for k in keys)
                     + f" | {r['objective']} | {r['run_dir']} |")
    (out / "search.md").write_text("\n".join(lines) + "\n")
    return search
