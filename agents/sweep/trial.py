"""One Tune trial: a seed (or a sampled configuration) trained and evaluated as train.py would, in its
own run directory; and the search space of `--search optuna`."""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml

from ..run_dir import RunDir
from .report import load_curves
from .statistics import CONTROLLER


def load_search_space(path: str | Path) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """(space, objective) of a search yml; a malformed entry names the file, key and value."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--search-space={str(path)!r} is invalid: no such file")
    try:
        with open(path) as f:
            data = yaml.safe_load(f) or {}
    except yaml.YAMLError as exc:
        raise ValueError(f"--search-space={str(path)!r} is invalid: not valid YAML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"--search-space={str(path)!r} is invalid: cannot be read ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"--search-space={str(path)!r} is invalid: expected a mapping with 'space' and 'objective'")
    space = data.get("space")
    if not isinstance(space, dict) or not space:
        raise ValueError(f"--search-space={str(path)!r} is invalid: expected a non-empty 'space' mapping")
    from ..config import HARNESS_KEYS, ppo_argument_names

    allowed = set(HARNESS_KEYS) | ppo_argument_names()
    unknown = sorted(set(space) - allowed)
    if unknown:  # found here, before Ray starts a trial
        raise ValueError(f"{path}: space has unknown hyperparameter(s) {unknown}; expected PPO arguments or "
                         f"{sorted(HARNESS_KEYS)}")
    kinds = ("uniform", "loguniform", "randint", "choice")
    for key, spec in space.items():
        if not isinstance(spec, dict) or sum(k in spec for k in kinds) != 1 or set(spec) - set(kinds) - {"format"}:
            raise ValueError(f"{path}: space.{key}={spec!r} is invalid: expected one of {list(kinds)} (and optionally format)")
        kind = next(k for k in kinds if k in spec)
        if kind != "choice" and isinstance(spec[kind], list):
            # YAML 1.1 reads 1e-4 (no dot) as a string: numeric strings are taken as the numbers they spell
            spec[kind] = [_as_number(v) for v in spec[kind]]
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


def _as_number(value: Any) -> Any:
    """'1e-4' -> 0.0001 (a numeric string as its number); anything else unchanged."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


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


def run_state(run_dir: Path, config: Mapping[str, Any], quick: bool) -> str:
    """'new', 'mismatch' (another config), 'partial' (training unfinished), 'trained' or 'evaluated'."""
    from ..config import to_plain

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

    from ..training import TrainArgs, resolve, train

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
        from ..evaluate import evaluate_run  # what train() runs after training

        evaluate_run(run_dir, RunDir(run_dir).evaluation, seed=seed, quick=args.quick_eval, verbose=args.verbose,
                     payload_limits=False)  # as train() evaluates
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
