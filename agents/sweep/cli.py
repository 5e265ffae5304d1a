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
import json
import math
import os
import shlex
import shutil
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Sequence

import yaml

from flexlink_gym.physics.checks import check_writable_dir

from .. import cli as train_cli
from ..run_dir import RunDir
from .report import write_search_reports, write_sweep_reports
from .trial import load_search_space, run_state, run_trial, tune_space


SWEEP_ARGS_FILE = "sweep_args.json"


TUNE_NAME = "ray"  # Tune's experiment directory: DIR/ray


DEFAULT_SEARCH_SPACE = Path(__file__).resolve().parent.parent / "hyperparams" / "search.yml"


DEFAULT_CPUS_PER_TRIAL = 2


def _add_sweep_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("sweep")
    g.add_argument("--seeds", "--seed", nargs="+", type=train_cli.integer_at_least("--seeds", 0), metavar="S",
                   help="one trial per seed (required unless --resume; with --search: the one seed of every trial, default 0)")
    g.add_argument("--out", help="sweep directory: DIR/seed_<S>/ run directories, DIR/ray/ Tune state, DIR/sweep.json")
    g.add_argument("--resume", nargs="?", const=True, default=None, metavar="DIR",
                   help="continue the sweep in DIR (or --out) from Tune's state; finished seeds are not re-run")
    g.add_argument("--overwrite", action="store_true",
                   help="start the sweep in --out afresh, re-training seeds whose run directories exist")
    g.add_argument("--address", help="Ray cluster address, e.g. ray://head:10001 or auto (default: $RAY_ADDRESS, else a local Ray)")
    g.add_argument("--cpus-per-trial", type=train_cli.number_flag("--cpus-per-trial", 0, integer=False, strict=True),
                   help=f"CPUs Ray reserves per trial (default {DEFAULT_CPUS_PER_TRIAL}, at most the local machine's)")
    g.add_argument("--max-concurrent", type=train_cli.integer_at_least("--max-concurrent", 1),
                   help="at most this many trials at once (default: as many as the CPUs allow)")
    g.add_argument("--progress-bar", action="store_true", help="show train.py's progress bar in every trial (default off)")
    g.add_argument("--bootstrap-reps", type=train_cli.integer_at_least("--bootstrap-reps", 1), default=10000,
                   help="bootstrap replications of the 95 %% intervals (default 10000)")
    s = p.add_argument_group("hyperparameter search")
    s.add_argument("--search", choices=("optuna",), help="run a hyperparameter search instead of a seed sweep")
    s.add_argument("--trials", type=train_cli.integer_at_least("--trials", 1), help="number of search trials (required with --search)")
    s.add_argument("--search-space", default=str(DEFAULT_SEARCH_SPACE), metavar="YML",
                   help="search space and objective (default agents/hyperparams/search.yml)")
    s.add_argument("--metric", help="objective <manoeuvre>/<metric> (default: the yml's objective.metric)")
    s.add_argument("--mode", choices=("min", "max"), help="minimise or maximise it (default: the yml's objective.mode)")


SWEEP_DESTS = ("seeds", "out", "resume", "overwrite", "address", "cpus_per_trial", "max_concurrent", "progress_bar",
               "bootstrap_reps", "search", "trials", "search_space", "metric", "mode")


def build_parser() -> argparse.ArgumentParser:
    """train.py's parser with the sweep's options (which own --seed(s), --out, --resume, --overwrite)."""
    parent = train_cli.build_parser()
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
    try:
        check_writable_dir("--resume" if ns.resume else "--out", out)  # before Ray or any trial starts
    except ValueError as exc:
        parser.error(str(exc))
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
    base = train_cli.parse_args(request["train_argv"] + ["--seed", str(seeds[0])])
    if not base.evaluate:
        parser.error("--no-eval is invalid in a sweep: its statistics come from every run's final evaluation")
    if base.config is not None:
        base = replace(base, config=str(Path(base.config).resolve()))
    if not ns.progress_bar:
        base = replace(base, progress_bar=False)
    from ..training import resolve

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
