"""Retrain a run from its own record and compare: `python -m agents.reproduce RUN`.

    python -m agents.reproduce agents/pretrained                       # the whole run (~10 min on 2 cores)
    python -m agents.reproduce agents/pretrained --timesteps 250000    # a quick check: its first 250k steps
    python -m agents.reproduce RUN --against RUN_AGAIN                 # compare two runs, no training

The retraining uses RUN's config.yml (hyperparameters, env kwargs, seed) and, when RUN warm-started,
the plans it recorded in demonstrations.npz instead of solving them again (a solve on another CPU
can land in another local optimum: issue of IPOPT, not of the harness). It writes the new run to
--out (default runs/reproduce_<name>) and compares, printing every difference. `--timesteps N` stops
the retraining after N env steps with the recorded schedule unchanged (the learning rate still
anneals over the recorded total), so that it is a prefix of the run and its evaluations up to N
compare one for one.

- the weights of each model both runs hold at the same step count (model.zip, last_model.zip, and
  any checkpoint of the same steps) and their normaliser statistics: equal tensor for tensor, or the
  largest |Δ| of each that differs;

- the evaluations during training (eval/evaluations.json) at every step both reached;
- the final evaluation's PPO row on the paper manoeuvre (evaluation/evaluation.json), when both have one.

The verdict is `bit for bit` when every compared number is equal; else `within the sweep's spread`
when RUN has a sweep.json and each of the reproduced paper-manoeuvre metrics lies within the
[min, max] of its seeds; else `differs`. The exit status is 0 for the first two verdicts, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import yaml

from .run_dir import RunDir

BIT_FOR_BIT = "bit for bit"
WITHIN_SPREAD = "within the sweep's spread"
DIFFERS = "differs"


def _state_dict(path: Path, hp, spaces) -> dict[str, Any]:
    from .run_files import load_model

    return load_model(path, hp, *spaces).policy.state_dict()


def _model_pairs(recorded: RunDir, reproduced: RunDir) -> list[tuple[str, Path, Path]]:
    """(name, recorded file, reproduced file) of the models both runs hold."""
    steps = [json.loads(r.state.read_text()).get("num_timesteps") if r.state.is_file() else None
             for r in (recorded, reproduced)]
    names = [RunDir.MODEL, RunDir.LAST_MODEL] if steps[0] == steps[1] else []
    pairs = [(n, recorded.root / n, reproduced.root / n) for n in names
             if (recorded.root / n).is_file() and (reproduced.root / n).is_file()]
    theirs = dict(reproduced.saved_checkpoints())
    for steps, path in recorded.saved_checkpoints():
        if steps in theirs:
            pairs.append((str(path.relative_to(recorded.root)), path, theirs[steps]))
    return pairs


def _numbers_equal(a, b) -> bool:
    if a is None or b is None:
        return a is b
    return float(a) == float(b) or (math.isnan(float(a)) and math.isnan(float(b)))


def compare_runs(recorded_dir: str | Path, reproduced_dir: str | Path) -> dict[str, Any]:
    """Every difference between two runs of one config (see module doc): {"weights": [...],
    "evaluations": [...], "final": [...], "compared": {...}, "verdict": ..., "spread": [...]}."""
    import numpy as np

    from .policy import read_config
    from .run_files import read_statistics, statistics_venv

    recorded, reproduced = RunDir(recorded_dir), RunDir(reproduced_dir)
    config = read_config(recorded.root)
    hp = config.get("hyperparams", {})
    venv = statistics_venv(config)
    spaces = (venv.observation_space, venv.action_space)
    venv.close()
    out: dict[str, Any] = {"weights": [], "evaluations": [], "final": [], "spread": [],
                           "compared": {"models": [], "evaluation_steps": [], "final_metrics": 0}}
    for name, a, b in _model_pairs(recorded, reproduced):
        out["compared"]["models"].append(name)
        stats_a, stats_b = recorded.stats_for(a), reproduced.stats_for(b)
        if stats_a.is_file() and stats_b.is_file():
            sa_, sb_ = read_statistics(stats_a), read_statistics(stats_b)
            for rms in ("obs_rms", "ret_rms"):
                for field in ("mean", "var", "count"):
                    x, y = np.asarray(sa_[rms][field]), np.asarray(sb_[rms][field])
                    if x.shape != y.shape or not np.array_equal(x, y):
                        diff = float(np.max(np.abs(x - y))) if x.shape == y.shape else None
                        out["weights"].append({"model": name, "tensor": f"normaliser {rms}.{field}",
                                               "max_abs_diff": diff})
        sa, sb = _state_dict(a, hp, spaces), _state_dict(b, hp, spaces)
        for key in sorted(set(sa) | set(sb)):
            if key not in sa or key not in sb or sa[key].shape != sb[key].shape:
                out["weights"].append({"model": name, "tensor": key, "max_abs_diff": None})
                continue
            diff = float((sa[key].double() - sb[key].double()).abs().max())
            if diff != 0.0 or not bool((sa[key] == sb[key]).all()):
                out["weights"].append({"model": name, "tensor": key, "max_abs_diff": diff})
    if recorded.evaluations.is_file() and reproduced.evaluations.is_file():
        theirs = {e["timesteps"]: e for e in json.loads(reproduced.evaluations.read_text())}
        for entry in json.loads(recorded.evaluations.read_text()):
            other = theirs.get(entry["timesteps"])
            if other is None:
                continue
            out["compared"]["evaluation_steps"].append(entry["timesteps"])
            for metric, value in entry["mean"].items():
                if not _numbers_equal(value, other["mean"].get(metric)):
                    out["evaluations"].append({"timesteps": entry["timesteps"], "metric": metric, "recorded": value,
                                               "reproduced": other["mean"].get(metric)})
    final_theirs = None
    same_end = bool(out["compared"]["models"]) and out["compared"]["models"][0] == RunDir.MODEL
    if same_end and recorded.evaluation_json.is_file() and reproduced.evaluation_json.is_file():
        mine = json.loads(recorded.evaluation_json.read_text())["paper_manoeuvre"].get("ppo", {})
        final_theirs = json.loads(reproduced.evaluation_json.read_text())["paper_manoeuvre"].get("ppo", {})
        for metric, value in mine.items():
            if metric in final_theirs:
                out["compared"]["final_metrics"] += 1
                if not _numbers_equal(value, final_theirs[metric]):
                    out["final"].append({"metric": metric, "recorded": value, "reproduced": final_theirs[metric]})
    exact = not (out["weights"] or out["evaluations"] or out["final"])
    out["verdict"] = BIT_FOR_BIT if exact else DIFFERS
    sweep_file = recorded.root / "sweep.json"
    if not exact and final_theirs and sweep_file.is_file():
        aggregate = json.loads(sweep_file.read_text())["aggregate"]["paper_manoeuvre"]
        inside = True
        for metric, stats in aggregate.items():
            value = final_theirs.get(metric)
            if value is None or not isinstance(stats, dict) or stats.get("min") is None:
                continue
            ok = stats["min"] <= value <= stats["max"]
            inside &= ok
            out["spread"].append({"metric": metric, "reproduced": value, "min": stats["min"], "max": stats["max"],
                                  "inside": ok})
        if inside and out["spread"]:
            out["verdict"] = WITHIN_SPREAD
    return out


def print_report(report: dict[str, Any], recorded, reproduced) -> None:
    c = report["compared"]
    print(f"compared {recorded} with {reproduced}: models {c['models']}, evaluations at {len(c['evaluation_steps'])} "
          f"step counts, {c['final_metrics']} final paper-manoeuvre metrics")
    for w in report["weights"]:
        size = "missing or reshaped" if w["max_abs_diff"] is None else f"max |Δ| {w['max_abs_diff']:.3g}"
        print(f"  weights differ: {w['model']} {w['tensor']}: {size}")
    for e in report["evaluations"]:
        print(f"  evaluation at {e['timesteps']} steps differs: {e['metric']} {e['recorded']!r} -> {e['reproduced']!r}")
    for f in report["final"]:
        print(f"  final evaluation differs: ppo {f['metric']} {f['recorded']!r} -> {f['reproduced']!r}")
    for s in report["spread"]:
        print(f"  sweep spread of {s['metric']}: [{s['min']:.6g}, {s['max']:.6g}], reproduced {s['reproduced']:.6g}"
              f" ({'inside' if s['inside'] else 'OUTSIDE'})")
    print(f"verdict: {report['verdict']}")


def reproduce(run_dir: str | Path, out: str | Path, timesteps: int | None = None, quick_eval: bool = True,
              evaluate: bool = True, overwrite: bool = False, verbose: int = 1) -> Path:
    """Retrain `run_dir` from its config.yml (and demonstrations.npz) into `out`, stopping after
    `timesteps` env steps when given; returns `out`."""
    from .config import ENV_ID
    from .policy import read_config
    from .training import TrainArgs, resolve, train

    run = RunDir(run_dir)
    config = read_config(run.root)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    zoo_file = out / "reproduced_config.yml"  # the run's resolved hyperparameters as an RL Zoo file
    with open(zoo_file, "w") as f:
        yaml.safe_dump({ENV_ID: config["hyperparams"]}, f, sort_keys=False)
    args = TrainArgs(stop_after=timesteps, seed=int(config["seed"]), out=str(out), config=str(zoo_file),
                     demonstrations=str(run.demonstrations) if run.demonstrations.is_file() else None,
                     evaluate=evaluate, quick_eval=quick_eval, overwrite=True, progress_bar=False, verbose=verbose)
    if not overwrite and RunDir(out).config.is_file():
        raise ValueError(f"--out={str(out)!r} is invalid: it already holds a run; use --overwrite")
    resolved = resolve(args)
    if resolved[1]["env_kwargs"] != config.get("env_kwargs", {}):
        raise ValueError(f"run_dir={str(run_dir)!r}: its env_kwargs do not round-trip through its config.yml")
    train(args, resolved)
    return out


def main(argv: list[str] | None = None) -> int:
    from flexlink_gym.physics.checks import check_writable_dir

    from .cli import timesteps_flag

    parser = argparse.ArgumentParser(prog="python -m agents.reproduce", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("run_dir", help="the recorded run (config.yml, model.zip, demonstrations.npz, ...)")
    parser.add_argument("--out", help="where to retrain (default runs/reproduce_<name>)")
    parser.add_argument("--timesteps", type=timesteps_flag(),
                        help="stop after this many env steps, the recorded schedule unchanged (a quick check)")
    parser.add_argument("--against", metavar="RUN_DIR", help="compare with this run instead of retraining")
    parser.add_argument("--full-eval", action="store_true", help="the full final evaluation (default: paper manoeuvre)")
    parser.add_argument("--no-eval", dest="evaluate", action="store_false", help="no final evaluation (compare weights "
                        "and the evaluations of training only)")
    parser.add_argument("--overwrite", action="store_true", help="allow --out to name an existing run")
    ns = parser.parse_args(argv)
    run = RunDir(ns.run_dir)
    if not run.config.is_file():
        parser.error(f"run_dir={ns.run_dir!r} is invalid: no {RunDir.CONFIG} in it")
    try:
        if ns.against is not None:
            if not RunDir(ns.against).config.is_file():
                parser.error(f"--against={ns.against!r} is invalid: no {RunDir.CONFIG} in it")
            other = Path(ns.against)
        else:
            out = Path(ns.out) if ns.out else Path("runs") / f"reproduce_{run.root.resolve().name}"
            check_writable_dir("--out", out)
            other = reproduce(run.root, out, ns.timesteps, quick_eval=not ns.full_eval, evaluate=ns.evaluate,
                              overwrite=ns.overwrite)
        report = compare_runs(run.root, other)
    except ValueError as exc:
        parser.error(str(exc))
    except KeyboardInterrupt:
        return 130
    print_report(report, run.root, other)
    (Path(other) / "reproduction.json").write_text(json.dumps(report, indent=1))
    return 0 if report["verdict"] in (BIT_FOR_BIT, WITHIN_SPREAD) else 1


if __name__ == "__main__":
    sys.exit(main())
