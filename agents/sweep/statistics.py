"""The sweep's statistics: every seed's PPO metrics and, per metric, the IQM with a 95 %
stratified-bootstrap interval (rliable), min and max."""

from __future__ import annotations

import json
import math
import sys
import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..run_dir import RunDir


CONTROLLER = "ppo"


NONE_NOTE = ("a null value (e.g. settling_time: never settled) is excluded from iqm/ci95/min/max; "
             "those seeds are listed in none_seeds")


def _rliable():
    """rliable's library and metrics modules. rliable imports arch, whose arch<=7.2 calls pandas'
    deprecate_kwarg with the pre-3.0 signature (old, new): translated while importing."""
    try:
        from rliable import library, metrics
    except TypeError:
        import pandas.util._decorators as decorators

        original = decorators.deprecate_kwarg

        def compatible(*args, **kwargs):
            if args and isinstance(args[0], str):
                return original(FutureWarning, *args, **kwargs)
            return original(*args, **kwargs)

        for name in [m for m in sys.modules if m == "arch" or m.startswith("arch.") or m.startswith("rliable")]:
            del sys.modules[name]
        decorators.deprecate_kwarg = compatible
        try:
            from rliable import library, metrics
        finally:
            decorators.deprecate_kwarg = original
    return library, metrics


def iqm_interval(scores: np.ndarray, reps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per column of scores (runs × tasks): IQM (rliable's aggregate_iqm of the column) and its 95 %
    stratified-bootstrap interval (lo, hi) from rliable's get_interval_estimates."""
    from scipy.stats import trim_mean

    library, metrics = _rliable()
    scores = np.asarray(scores, dtype=float)
    iqm = np.array([metrics.aggregate_iqm(scores[:, j]) for j in range(scores.shape[1])])

    def per_task_iqm(x: np.ndarray) -> np.ndarray:
        # aggregate_iqm is trim_mean(·, 0.25) of the whole matrix: the same, column by column, in one call
        return trim_mean(x, proportiontocut=0.25, axis=0)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # arch's random_state deprecation
        point, interval = library.get_interval_estimates({CONTROLLER: scores}, per_task_iqm, reps=reps,
                                                         random_state=np.random.RandomState(seed))
    assert np.allclose(point[CONTROLLER], iqm, rtol=1e-12, atol=0.0)
    return iqm, interval[CONTROLLER][0], interval[CONTROLLER][1]


def _leaves(entry: Mapping[str, Any]) -> dict[tuple, Any]:
    """{(section, ..., metric): value} of one seed's entry."""
    out: dict[tuple, Any] = {}
    for metric, v in entry["paper_manoeuvre"].items():
        out[("paper_manoeuvre", metric)] = v
    for name, per in entry.get("manoeuvres", {}).items():
        for metric, v in per.items():
            out[("manoeuvres", name, metric)] = v
    for pt in entry.get("robustness", {}).get("points", []):
        for metric, v in pt["metrics"].items():
            out[("robustness", pt["payload_ratio"], pt["damping_ratio"], metric)] = v
    for metric, v in entry.get("fe_plant", {}).items():
        out[("fe_plant", metric)] = v
    return out


def aggregate(seed_entries: Mapping[str, Mapping[str, Any]], reps: int) -> dict[str, Any]:
    """Per metric over the seeds: {"iqm", "ci95": [lo, hi], "min", "max", "n", "none_seeds"}."""
    seeds = list(seed_entries)
    leaves = {s: _leaves(e) for s, e in seed_entries.items()}
    keys = list(dict.fromkeys(k for s in seeds for k in leaves[s]))
    stats: dict[tuple, dict[str, Any]] = {}
    groups: dict[tuple[str, ...], list[tuple]] = {}  # seeds with a value -> metrics; one bootstrap per group
    for key in keys:
        values = {s: leaves[s].get(key) for s in seeds}
        finite = tuple(s for s in seeds if isinstance(values[s], (int, float)) and math.isfinite(values[s]))
        stats[key] = {"iqm": None, "ci95": None, "min": None, "max": None, "n": len(finite),
                      "none_seeds": [int(s) for s in seeds if s not in finite]}
        if finite:
            groups.setdefault(finite, []).append(key)
    for group_seeds, group_keys in groups.items():
        scores = np.array([[float(leaves[s][k]) for k in group_keys] for s in group_seeds])
        iqm, lo, hi = iqm_interval(scores, reps)
        for j, key in enumerate(group_keys):
            stats[key].update(iqm=float(iqm[j]), ci95=[float(lo[j]), float(hi[j])],
                              min=float(scores[:, j].min()), max=float(scores[:, j].max()))
    out: dict[str, Any] = {"n_seeds": len(seeds), "bootstrap_reps": reps, "note": NONE_NOTE}
    points: dict[tuple, dict[str, Any]] = {}
    for key, st in stats.items():
        if key[0] in ("paper_manoeuvre", "fe_plant"):
            out.setdefault(key[0], {})[key[1]] = st
        elif key[0] == "manoeuvres":
            out.setdefault("manoeuvres", {}).setdefault(key[1], {})[key[2]] = st
        else:
            pt = points.setdefault(key[1:3], {"payload_ratio": key[1], "damping_ratio": key[2], "metrics": {}})
            pt["metrics"][key[3]] = st
    if points:
        out["robustness"] = {"points": list(points.values())}
    return out


def seed_entry(run_dir: Path) -> dict[str, Any]:
    """One seed's PPO metrics from its run directory's evaluation.json, plus its timings."""
    evaluation = json.loads(RunDir(run_dir).evaluation_json.read_text())
    entry: dict[str, Any] = {"run_dir": str(run_dir), "paper_manoeuvre": evaluation["paper_manoeuvre"][CONTROLLER]}
    if evaluation.get("manoeuvres"):
        entry["manoeuvres"] = {name: per[CONTROLLER] for name, per in evaluation["manoeuvres"].items()}
    if evaluation.get("robustness"):
        entry["robustness"] = {"points": [
            {"payload_ratio": pt["payload_ratio"], "damping_ratio": pt["damping_ratio"],
             **({"payload_mass": pt["payload_mass"]} if "payload_mass" in pt else {}),
             "metrics": pt["controllers"][CONTROLLER]}
            for pt in evaluation["robustness"]["points"]]}
    fe = (evaluation.get("fe_plant") or {}).get("controllers", {}).get(CONTROLLER)
    if fe is not None:
        entry["fe_plant"] = fe
    state_file = RunDir(run_dir).state
    state = json.loads(state_file.read_text()) if state_file.is_file() else {}
    entry["timing"] = {"train_s": state.get("wall_time_s"), "evaluation_s": evaluation.get("meta", {}).get("wall_time_s"),
                       "num_timesteps": state.get("num_timesteps")}
    return entry
