"""Multi-seed PPO sweeps (and hyperparameter searches) on Ray Tune, with rliable statistics.

    python -m agents.sweep --seeds 0 1 2 3 4 --out sweeps/default            # train.py's defaults
    python -m agents.sweep --seeds 0 1 --out sweeps/short --timesteps 200000 --n-envs 32
    python -m agents.sweep --resume sweeps/default                            # after Ctrl-C or a crash
    python -m agents.sweep --seeds 0 1 2 --out sweeps/c --address ray://head:10001  # or RAY_ADDRESS=...
    python -m agents.sweep --search optuna --trials 20 --out sweeps/search --timesteps 1000000

Every seed is one Ray Tune trial that runs train.py's training and final evaluation, exactly as
`python train.py --seed S --out DIR/seed_S [the same options]` would (same seed, same config, same
torch threads: the run directory's model is bit for bit the one train.py trains). All of train.py's
options are accepted, except --seed/--out/--resume, which the sweep owns. The sweep directory holds

    DIR/seed_<S>/       one train.py run directory per seed (model.zip, eval/, evaluation/, ...)
    DIR/ray/            Ray Tune's experiment state (its storage path): what --resume restores
    DIR/sweep_args.json the sweep's request (seeds, train.py options), read back by --resume
    DIR/sweep.json      every seed's PPO metrics on every evaluation manoeuvre, the robustness grid
                        and the FE plant, and per metric the IQM with a 95 % stratified-bootstrap
                        interval (rliable), min and max
    DIR/sweep.md        the same as tables: one row per seed plus the IQM [95 % CI] row
    DIR/sweep_curves.png  every seed's evaluation curves over training, with the IQM and its band

Ray runs locally by default (all the machine's CPUs, one trial per --cpus-per-trial, default 2, of
them); --address or RAY_ADDRESS connects to a cluster, whose every node must see DIR at the same
path (a shared filesystem) and have this package installed. A finished seed is never trained
again: Tune's restore skips finished trials, and a trial whose run directory already holds a
finished training and evaluation with the same config only reads it back. A seed that was
interrupted mid-training restarts from scratch, so that every seed stays reproducible by train.py.

--search optuna --trials K runs K trials of Tune's OptunaSearch over the space of a yml
(default agents/hyperparams/search.yml), each trial one run directory DIR/trials/<trial id>/ with
the seed of --seeds; DIR/search.json and DIR/search.md rank them by the yml's objective.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shlex
import shutil
import sys
import threading
import time
import warnings
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import yaml

from . import cli
from .run_dir import RunDir

SWEEP_ARGS_FILE = "sweep_args.json"
TUNE_NAME = "ray"  # Tune's experiment directory: DIR/ray
CONTROLLER = "ppo"
DEFAULT_SEARCH_SPACE = Path(__file__).resolve().parent / "hyperparams" / "search.yml"
DEFAULT_CPUS_PER_TRIAL = 2
CURVE_METRICS = ("return", "final_angle_error", "residual_tip_amplitude", "max_tip_deflection")
NONE_NOTE = ("a null value (e.g. settling_time: never settled) is excluded from iqm/ci95/min/max; "
             "those seeds are listed in none_seeds")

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


# ---------------------------------------------------------------------------------------------
# command line


def _positive_float(flag: str):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isfinite(value) or value <= 0:
            raise argparse.ArgumentTypeError(f"{flag}={text!r} is invalid: expected a number > 0")
        return value

    return parse


def _add_sweep_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("sweep")
    g.add_argument("--seeds", "--seed", nargs="+", type=cli.integer_at_least("--seeds", 0), metavar="S",
                   help="one trial per seed (required unless --resume; with --search: the one seed of every trial, default 0)")
    g.add_argument("--out", help="sweep directory: DIR/seed_<S>/ run directories, DIR/ray/ Tune state, DIR/sweep.json")
    g.add_argument("--resume", nargs="?", const=True, default=None, metavar="DIR",
                   help="continue the sweep in DIR (or --out) from Tune's state; finished seeds are not re-run")
    g.add_argument("--overwrite", action="store_true",
                   help="start the sweep in --out afresh, re-training seeds whose run directories exist")
    g.add_argument("--address", help="Ray cluster address, e.g. ray://head:10001 or auto (default: $RAY_ADDRESS, else a local Ray)")
    g.add_argument("--cpus-per-trial", type=_positive_float("--cpus-per-trial"),
                   help=f"CPUs Ray reserves per trial (default {DEFAULT_CPUS_PER_TRIAL}, at most the local machine's)")
    g.add_argument("--max-concurrent", type=cli.integer_at_least("--max-concurrent", 1),
                   help="at most this many trials at once (default: as many as the CPUs allow)")
    g.add_argument("--progress-bar", action="store_true", help="show train.py's progress bar in every trial (default off)")
    g.add_argument("--bootstrap-reps", type=cli.integer_at_least("--bootstrap-reps", 1), default=10000,
                   help="bootstrap replications of the 95 %% intervals (default 10000)")
    s = p.add_argument_group("hyperparameter search")
    s.add_argument("--search", choices=("optuna",), help="run a hyperparameter search instead of a seed sweep")
    s.add_argument("--trials", type=cli.integer_at_least("--trials", 1), help="number of search trials (required with --search)")
    s.add_argument("--search-space", default=str(DEFAULT_SEARCH_SPACE), metavar="YML",
                   help="search space and objective (default agents/hyperparams/search.yml)")
    s.add_argument("--metric", help="objective <manoeuvre>/<metric> (default: the yml's objective.metric)")
    s.add_argument("--mode", choices=("min", "max"), help="minimise or maximise it (default: the yml's objective.mode)")


SWEEP_DESTS = ("seeds", "out", "resume", "overwrite", "address", "cpus_per_trial", "max_concurrent", "progress_bar",
               "bootstrap_reps", "search", "trials", "search_space", "metric", "mode")


def build_parser() -> argparse.ArgumentParser:
    """train.py's parser with the sweep's options (which own --seed(s), --out, --resume, --overwrite)."""
    parent = cli.build_parser()
    p = argparse.ArgumentParser(prog="python -m agents.sweep", description=__doc__.split("\n\n")[0],
                                epilog="\n\n".join(__doc__.split("\n\n")[1:]), parents=[parent],
                                conflict_handler="resolve", formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_sweep_options(p)
    return p


def _sweep_only_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    _add_sweep_options(p)
    return p


def split_argv(argv: Sequence[str]) -> tuple[argparse.Namespace, list[str]]:
    """(the sweep's options, the rest: train.py's options for every trial)."""
    ns, rest = _sweep_only_parser().parse_known_args(list(argv))
    return ns, rest


# ---------------------------------------------------------------------------------------------
# search space


def load_search_space(path: str | Path) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """(space, objective) of a search yml; a malformed entry names the file, key and value."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--search-space={str(path)!r} is invalid: no such file")
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    space = data.get("space")
    if not isinstance(space, dict) or not space:
        raise ValueError(f"--search-space={str(path)!r} is invalid: expected a non-empty 'space' mapping")
    kinds = ("uniform", "loguniform", "randint", "choice")
    for key, spec in space.items():
        if not isinstance(spec, dict) or sum(k in spec for k in kinds) != 1 or set(spec) - set(kinds) - {"format"}:
            raise ValueError(f"{path}: space.{key}={spec!r} is invalid: expected one of {list(kinds)} (and optionally format)")
        kind = next(k for k in kinds if k in spec)
        values = spec[kind]
        if kind == "choice":
            if not isinstance(values, list) or not values:
                raise ValueError(f"{path}: space.{key}.choice={values!r} is invalid: expected a non-empty list")
        else:
            ok = (isinstance(values, list) and len(values) == 2
                  and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values) and values[0] < values[1])
            if ok and kind == "loguniform":
                ok = values[0] > 0
            if not ok:
                raise ValueError(f"{path}: space.{key}.{kind}={values!r} is invalid: expected [low, high] with low < high"
                                 + (" and low > 0" if kind == "loguniform" else ""))
        if "format" in spec and (not isinstance(spec["format"], str) or "{}" not in spec["format"]):
            raise ValueError(f"{path}: space.{key}.format={spec['format']!r} is invalid: expected a string with {{}}")
    objective = data.get("objective") or {}
    if not isinstance(objective, dict):
        raise ValueError(f"{path}: objective={objective!r} is invalid: expected a mapping with metric and mode")
    return space, objective


def _is_primitive(value: Any) -> bool:
    return value is None or isinstance(value, (bool, int, float, str))


def tune_space(space: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Tune sampling domains; choices of lists/mappings are sampled as their JSON text."""
    from ray import tune

    out: dict[str, Any] = {}
    for key, spec in space.items():
        if "uniform" in spec:
            out[key] = tune.uniform(*spec["uniform"])
        elif "loguniform" in spec:
            out[key] = tune.loguniform(*spec["loguniform"])
        elif "randint" in spec:
            out[key] = tune.randint(*spec["randint"])
        else:
            values = spec["choice"]
            out[key] = tune.choice(values if all(_is_primitive(v) for v in values) else [json.dumps(v) for v in values])
    return out


def decode_sample(space: Mapping[str, Mapping[str, Any]], config: Mapping[str, Any]) -> dict[str, Any]:
    """Sampled hyperparameters as train.py takes them (JSON-encoded choices decoded, formats applied)."""
    out: dict[str, Any] = {}
    for key, spec in space.items():
        value = config[key]
        if "choice" in spec and not all(_is_primitive(v) for v in spec["choice"]):
            value = json.loads(value)
        elif isinstance(value, np.generic):
            value = value.item()
        if "format" in spec:
            value = spec["format"].format(value)
        out[key] = value
    return out


# ---------------------------------------------------------------------------------------------
# one trial


def run_state(run_dir: Path, config: Mapping[str, Any], quick: bool) -> str:
    """'new', 'mismatch' (another config), 'partial' (training unfinished), 'trained' or 'evaluated'."""
    from .config import to_plain

    config_file = RunDir(run_dir).config
    if not config_file.is_file():
        return "new" if not run_dir.exists() or not any(run_dir.iterdir()) else "partial"
    with open(config_file) as f:
        stored = yaml.safe_load(f)
    if stored != yaml.safe_load(yaml.safe_dump(to_plain(dict(config)), sort_keys=False)):
        return "mismatch"
    state_file = RunDir(run_dir).state
    state = json.loads(state_file.read_text()) if state_file.is_file() else {}
    if not state.get("finished") or int(state.get("num_timesteps", 0)) < int(config["hyperparams"]["n_timesteps"]):
        return "partial"
    evaluation_file = RunDir(run_dir).evaluation_json
    if not evaluation_file.is_file():
        return "trained"
    meta = json.loads(evaluation_file.read_text()).get("meta", {})
    if meta.get("quick") and not quick:
        return "trained"  # a quick evaluation does not stand in for a full one
    return "evaluated"


@contextlib.contextmanager
def _as_train_process(argv: list[str]):
    """Inside a Tune trial: sys.argv is the equivalent train.py command (for command.txt)."""
    old_argv = sys.argv
    sys.argv = argv
    try:
        yield
    finally:
        sys.argv = old_argv


def flat_metrics(evaluation: Mapping[str, Any]) -> dict[str, Any]:
    """{'<manoeuvre>/<metric>': value} of the PPO controller, the FE plant as 'fe_plant/<metric>'."""
    out: dict[str, Any] = {}
    for metric, value in evaluation["paper_manoeuvre"][CONTROLLER].items():
        out[f"paper_manoeuvre/{metric}"] = value
    for name, per in (evaluation.get("manoeuvres") or {}).items():
        for metric, value in per[CONTROLLER].items():
            out[f"{name}/{metric}"] = value
    fe = (evaluation.get("fe_plant") or {}).get("controllers", {}).get(CONTROLLER, {})
    for metric, value in fe.items():
        out[f"fe_plant/{metric}"] = value
    return out


def run_trial(config: Mapping[str, Any], plan: Mapping[str, Any]) -> None:
    """The Tune trainable: train and evaluate one seed (or one search sample), then report."""
    from ray import tune

    from .training import TrainArgs, resolve, train

    start = time.time()
    seed = int(config["seed"])
    args = TrainArgs(**plan["base_args"])
    args.seed = seed
    argv = ["train.py", *plan["train_argv"]]
    if plan["search"]:
        sample = decode_sample(plan["space"], config)
        args.hyperparams = {**args.hyperparams, **sample}
        run_dir = Path(plan["out"]) / "trials" / tune.get_context().get_trial_id()
        argv += ["--hyperparams", *(f"{k}={json.dumps(v)}" for k, v in args.hyperparams.items())]
    else:
        run_dir = Path(plan["out"]) / f"seed_{seed}"
    args.out = str(run_dir)
    argv += ["--seed", str(seed), "--out", str(run_dir)]
    _, resolved_config = resolve(replace(args, overwrite=True))
    state = run_state(run_dir, resolved_config, args.quick_eval)
    if state == "mismatch" and not plan["overwrite"]:
        raise ValueError(f"{run_dir} holds a run with another config.yml; use --overwrite to re-train it")
    if plan["overwrite"]:
        state = "mismatch"  # --overwrite: every seed is trained afresh
    skipped = state == "evaluated"
    if state == "trained":
        from .evaluate import evaluate_run  # what train() runs after training

        evaluate_run(run_dir, RunDir(run_dir).evaluation, seed=seed, quick=args.quick_eval, verbose=args.verbose)
    elif not skipped:
        if run_dir.exists():
            shutil.rmtree(run_dir)  # an interrupted or replaced run restarts from scratch (reproducible)
        with _as_train_process(argv):
            _train_reporting_evaluations(lambda: train(args, resolve(args)), run_dir, plan, seed)
    evaluation = json.loads(RunDir(run_dir).evaluation_json.read_text())
    metrics = _with_objective({k: v for k, v in flat_metrics(evaluation).items() if v is not None}, plan)
    tune.report({**metrics, "seed": seed, "run_dir": str(run_dir), "skipped": skipped, "phase": "final",
                 "trial_time_s": round(time.time() - start, 2)})


def _with_objective(metrics: dict[str, Any], plan: Mapping[str, Any]) -> dict[str, Any]:
    objective = plan.get("metric")
    if objective and objective not in metrics:  # null (never settled) or absent counts as the worst value
        metrics[objective] = math.inf if plan.get("mode") == "min" else -math.inf
    return metrics


def _train_reporting_evaluations(run, run_dir: Path, plan: Mapping[str, Any], seed: int, poll_s: float = 2.0) -> None:
    """Run training in a thread while this (the trial's) thread reports every new entry of the
    run's eval/evaluations.json to Tune: per-trial progress with evaluation metrics during training."""
    from ray import tune

    failure: list[BaseException] = []

    def target():
        try:
            run()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the trial's thread
            failure.append(exc)

    worker = threading.Thread(target=target, name=f"train-seed-{seed}", daemon=True)
    worker.start()
    reported = 0
    while worker.is_alive():
        worker.join(poll_s)
        try:
            history = load_curves(run_dir)
        except (OSError, ValueError):  # being written: read it at the next poll
            continue
        for entry in history[reported:] if worker.is_alive() else []:
            metrics = {f"{name}/{metric}": value for name, per in (entry.get("manoeuvres") or {}).items()
                       for metric, value in per.items() if value is not None}
            tune.report({**_with_objective(metrics, plan), "seed": seed, "run_dir": str(run_dir), "skipped": False,
                         "phase": "training", "timesteps": int(entry["timesteps"])})
        reported = max(reported, len(history))
    if failure:
        raise failure[0]


# ---------------------------------------------------------------------------------------------
# statistics (rliable)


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


# ---------------------------------------------------------------------------------------------
# reports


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


# ---------------------------------------------------------------------------------------------
# the sweep


def _local_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _init_ray(address: str | None) -> bool:
    """Connect to a cluster (address or RAY_ADDRESS) or start a local Ray; True if we started it."""
    import ray

    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address:
        ray.init(address=address)
    else:
        # "local": a Ray of our own, even when another `ray start` instance runs on this machine
        ray.init(address="local", num_cpus=_local_cpus(), include_dashboard=False)
    return True


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    parser.parse_args(argv)  # every option checked, train.py's included (--help shows them all)
    ns, train_argv = split_argv(argv)

    # the sweep directory and its request
    out = ns.out
    if isinstance(ns.resume, str):
        if out is not None and Path(out).resolve() != Path(ns.resume).resolve():
            parser.error(f"--resume={ns.resume!r} is invalid: it differs from --out={out!r}")
        out = ns.resume
    shown_as = out
    if out is None:
        parser.error("--out is required (the sweep directory)" if not ns.resume else "--resume needs DIR or --out DIR")
    out = Path(out).resolve()
    request = {"seeds": ns.seeds, "train_argv": train_argv, "search": ns.search, "trials": ns.trials,
               "search_space": str(Path(ns.search_space).resolve()) if ns.search else None,
               "metric": ns.metric, "mode": ns.mode}
    if ns.resume:
        if ns.overwrite:
            parser.error("--overwrite is invalid with --resume")
        stored_file = out / SWEEP_ARGS_FILE
        if not stored_file.is_file():
            parser.error(f"--resume={str(out)!r} is invalid: no {SWEEP_ARGS_FILE} in it (not a sweep directory)")
        stored = json.loads(stored_file.read_text())
        for key, value in request.items():
            given = value not in (None, []) and not (key == "search_space" and not ns.search)
            if given and value != stored.get(key):
                flag = {"train_argv": "train.py options", "search_space": "--search-space"}.get(key, f"--{key}")
                parser.error(f"{flag}={value!r} is invalid with --resume: the sweep in {out} was started with {stored.get(key)!r}")
        request = stored
    else:
        if ((out / TUNE_NAME).exists() or (out / SWEEP_ARGS_FILE).exists()) and not ns.overwrite:
            parser.error(f"--out={str(out)!r} is invalid: it already holds a sweep; use --resume {out} or --overwrite")
        if request["search"]:
            if request["trials"] is None:
                parser.error("--search optuna needs --trials K")
            request["seeds"] = request["seeds"] or [0]
            if len(request["seeds"]) != 1:
                parser.error(f"--seeds={request['seeds']!r} is invalid with --search: every trial uses one seed")
        else:
            if not request["seeds"]:
                parser.error("--seeds is required, e.g. --seeds 0 1 2 3 4")
            if len(set(request["seeds"])) != len(request["seeds"]):
                parser.error(f"--seeds={request['seeds']!r} is invalid: a seed appears twice")
            for key in ("trials", "metric", "mode"):
                if request[key] is not None:
                    parser.error(f"--{key}={request[key]!r} is invalid without --search optuna")
    seeds = [int(s) for s in request["seeds"]]
    search = request["search"]

    # train.py's arguments for every trial, checked now (bad input fails before Ray starts)
    base = cli.parse_args(request["train_argv"] + ["--seed", str(seeds[0])])
    if not base.evaluate:
        parser.error("--no-eval is invalid in a sweep: its statistics come from every run's final evaluation")
    if base.config is not None:
        base = replace(base, config=str(Path(base.config).resolve()))
    if not ns.progress_bar:
        base = replace(base, progress_bar=False)
    from .training import resolve

    space, metric, mode = None, None, None
    if search:
        try:
            space, objective = load_search_space(request["search_space"])
        except ValueError as exc:
            parser.error(str(exc))
        metric = request["metric"] or objective.get("metric")
        mode = request["mode"] or objective.get("mode") or "min"
        if not metric:
            parser.error("--metric is required: the search space yml names no objective.metric")
        if mode not in ("min", "max"):
            parser.error(f"--mode={mode!r} is invalid: expected min or max")
    for seed in seeds if not search else []:
        run_dir = out / f"seed_{seed}"
        args = replace(base, seed=seed, out=str(run_dir), overwrite=True)
        try:
            _, config = resolve(args)
        except ValueError as exc:
            parser.error(str(exc))
        if run_state(run_dir, config, base.quick_eval) == "mismatch" and not ns.overwrite:
            parser.error(f"--out={str(out)!r} is invalid: {run_dir} holds a run with another config; "
                         "use another --out or --overwrite")
    if search:
        try:
            resolve(replace(base, out=str(out / "trials" / "check"), overwrite=True))
        except ValueError as exc:
            parser.error(str(exc))

    local_cpus = _local_cpus()
    cluster = bool(ns.address or os.environ.get("RAY_ADDRESS"))
    cpus_per_trial = ns.cpus_per_trial or (DEFAULT_CPUS_PER_TRIAL if cluster else min(DEFAULT_CPUS_PER_TRIAL, local_cpus))
    if not cluster and cpus_per_trial > local_cpus:
        parser.error(f"--cpus-per-trial={cpus_per_trial:g} is invalid: this machine has {local_cpus} CPUs")

    out.mkdir(parents=True, exist_ok=True)
    started = time.time()
    if ns.overwrite and (out / TUNE_NAME).exists():
        shutil.rmtree(out / TUNE_NAME)
    if not ns.resume:
        (out / SWEEP_ARGS_FILE).write_text(json.dumps({**request, "seeds": seeds}, indent=1))
    plan = {"base_args": asdict(base), "train_argv": list(request["train_argv"]), "out": str(out), "search": search,
            "space": space, "metric": metric, "mode": mode, "overwrite": bool(ns.overwrite)}

    from ray import tune

    we_started_ray = _init_ray(ns.address)
    try:
        trainable = tune.with_resources(tune.with_parameters(run_trial, plan=plan), {"cpu": cpus_per_trial})
        if ns.resume and (out / TUNE_NAME).is_dir():
            tuner = tune.Tuner.restore(str(out / TUNE_NAME), trainable=trainable, resume_unfinished=True,
                                       restart_errored=True)
        else:
            if search:
                from ray.tune.search.optuna import OptunaSearch

                param_space = {"seed": seeds[0], **tune_space(space)}
                tune_config = tune.TuneConfig(search_alg=OptunaSearch(seed=seeds[0]), metric=metric, mode=mode,
                                              num_samples=int(request["trials"]), max_concurrent_trials=ns.max_concurrent)
            else:
                param_space = {"seed": tune.grid_search(seeds)}
                tune_config = tune.TuneConfig(max_concurrent_trials=ns.max_concurrent,
                                              trial_name_creator=lambda t: f"seed_{t.config['seed']}",
                                              trial_dirname_creator=lambda t: f"seed_{t.config['seed']}")
            tuner = tune.Tuner(trainable, param_space=param_space, tune_config=tune_config,
                               run_config=tune.RunConfig(name=TUNE_NAME, storage_path=str(out), verbose=1))
        results = tuner.fit()
    finally:
        if we_started_ray:
            import ray

            ray.shutdown()

    rows = []
    for result in results:
        m = result.metrics or {}
        rows.append({"trial_id": m.get("trial_id") or Path(result.path).name, "seed": m.get("seed"), "run_dir": m.get("run_dir"),
                     "metrics": m, "error": None if result.error is None else str(result.error).splitlines()[-1]})
    errors = [r for r in rows if r["error"]]
    for r in errors:
        print(f"trial {r['trial_id']} failed: {r['error']}", file=sys.stderr)
    meta = {"command": "python -m agents.sweep " + shlex.join(argv), "train_argv": list(request["train_argv"]),
            "ray": "cluster" if cluster else f"local ({local_cpus} CPUs)", "cpus_per_trial": cpus_per_trial,
            "wall_time_s": round(time.time() - started, 1), "tune_dir": str(out / TUNE_NAME)}
    if search:
        found = []
        for r in rows:
            if r["run_dir"] is None:
                continue
            cfg_file = RunDir(r["run_dir"]).config
            hp = yaml.safe_load(cfg_file.read_text())["hyperparams"] if cfg_file.is_file() else {}
            value = r["metrics"].get(metric)
            found.append({"trial_id": r["trial_id"], "run_dir": r["run_dir"], "seed": r["seed"],
                          "objective": value if value is not None and math.isfinite(value) else None,
                          "hyperparams": {k: hp.get(k) for k in space}})
        summary = write_search_reports(out, found, metric, mode)
        best = summary["best"]
        print(f"search: {len(found)}/{request['trials']} trials finished; best {metric} = "
              f"{best['objective'] if best else None} ({best['run_dir'] if best else '-'}) -> {out / 'search.md'}")
    else:
        times = {int(r["seed"]): r["metrics"].get("trial_time_s") for r in rows if r["seed"] is not None}
        sweep = write_sweep_reports(out, seeds, ns.bootstrap_reps, meta, times, shown_as=shown_as)
        done = len(sweep["seeds"])
        print(f"sweep: {done}/{len(seeds)} seeds finished -> {out / 'sweep.json'}, {out / 'sweep.md'}")
        if done < len(seeds):
            print(f"resume with: python -m agents.sweep --resume {out}", file=sys.stderr)
            return 1
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
