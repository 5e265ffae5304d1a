"""Evaluation of a trained PPO run against every baseline, with the episode metrics of `flexlink_gym.metrics`.

    python -m agents.evaluate agents/pretrained --out out/eval [--seed 0] [--quick] [--video]

writes OUT/evaluation.json, OUT/evaluation.md, OUT/paper_manoeuvre.png (θ(t), v_t(t), τ(t) of
every controller on the paper manoeuvre), OUT/frontier_<manoeuvre>.png/.csv (the time-optimal
frontier of each EVALUATION_MANOEUVRES entry with every controller's (max |v_t|, settling time) on it) and, with
--video, OUT/paper_manoeuvre.mp4/.gif. The JSON:

    {"paper_manoeuvre": {CONTROLLER: {METRIC: value}},
     "manoeuvres":      {NAME: {CONTROLLER: {METRIC: value}}},   # the other EVALUATION_MANOEUVRES, HELDOUT_MANOEUVRES
     "robustness":      {"payload_ratios": [..], "damping_ratios": [..],
                         "points": [{"payload_ratio", "payload_mass", "damping_ratio",
                                     "controllers": {CONTROLLER: {METRIC: value}}}, ..],
                         "ppo_below_open_loop": {...}},
     "fe_plant":        {"n_elements": 10, "controllers": {CONTROLLER: {METRIC: value}}},
     "meta":            {...}}

Controllers: `bang_bang`, `triangular`, `trapezoidal`, `zv`, `zvd`, `lqr`, `time_optimal` (the
unconstrained time-optimal plan, then the LQR holds the target), `optimal` (the `min_cost` plan:
the open-loop optimum of the env's return) (agents.baselines) and `ppo`. Metrics: `METRIC_NAMES`
(the table of `flexlink_gym.metrics`' docstring), with
`torque_variation` and `time_optimal_ratio` (settling time over the time-optimal duration at the
run's own peak |v_t|; on the nominal manoeuvres and the FE plant, null on the robustness grid). Every run is one deterministic episode of the manoeuvre's horizon from rest in static
equilibrium, with no domain randomisation and no observation noise, so the evaluation is
deterministic given the seed (the seed only reaches env.reset).

- **Robustness grid** (paper manoeuvre): payload ratio m_p/m × damping ratio ξ. The open-loop
  profiles (and ZV/ZVD) are re-sized for each payload and re-tuned to each plant, as the paper
  does; PPO, the LQR and the two plans are unchanged (nominal gain, nominal plans).
- **FE plant** (paper manoeuvre): the plant is `FiniteElementLink(params, n_elements=10)`. The
  controllers see FlexLink-v0's observation with a the assumed-mode coordinates of the FE
  deflection (`flexlink_gym.fe_plant.ModalProjection`; the loop is `agents.rollout.fe_rollout`); the metrics use the FE tip deflection, and FlexLink-v0's
  task scores each reached state (`FlexLinkTask.score`): the return and the failure rules are the env's.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from flexlink_gym.manoeuvres import EVALUATION_MANOEUVRES, HELDOUT_MANOEUVRES, PAPER_MANOEUVRE
from flexlink_gym.metrics import EXTRA_METRIC_NAMES, METRIC_NAMES

from ..rollout import FE_ELEMENTS, Rollout, eval_env_kwargs, fe_rollout, nominal_params, rollout  # noqa: F401
from ..run_dir import RunDir
from .figures import plot_paper_manoeuvre, write_frontier
from .report import _plain, markdown_report, markdown_table
from .suite import (  # noqa: F401
    CONTROLLERS, DAMPING_RATIOS, NOMINAL_CONTROLLERS, OTHER_MANOEUVRES, PAYLOAD_RATIOS, Infeasible,
    add_time_optimal_ratios, evaluate_manoeuvre, make_controllers, robustness_grid, summarise,
)


def evaluate_run(run_dir: str | Path, out_dir: str | Path, seed: int = 0, quick: bool = False, verbose: int = 1,
                 model_file: str | None = None, video: bool = False) -> dict[str, Any]:
    """Evaluate the run's policy and every baseline; writes evaluation.json, evaluation.md, plots."""
    from ..policy import load_policy

    from flexlink_gym.physics.checks import check_writable_dir

    start = time.time()
    check_writable_dir("--out", out_dir)  # before anything is computed
    out_dir = Path(out_dir)
    policy = load_policy(run_dir, model_file=model_file)
    out_dir.mkdir(parents=True, exist_ok=True)
    env_kwargs = policy.env_kwargs
    paper_runs = evaluate_manoeuvre(policy, PAPER_MANOEUVRE, env_kwargs, seed)
    results: dict[str, Any] = {"paper_manoeuvre": {name: r.metrics for name, r in paper_runs.items()}}
    frontiers = {"paper_manoeuvre": PAPER_MANOEUVRE}
    if not quick:
        results["manoeuvres"] = {
            name: {c: r.metrics for c, r in evaluate_manoeuvre(policy, man, env_kwargs, seed).items()}
            for name, man in OTHER_MANOEUVRES.items()
        }
        frontiers.update({name: man for name, man in EVALUATION_MANOEUVRES.items() if man != PAPER_MANOEUVRE})
        results["robustness"] = robustness_grid(policy, env_kwargs, seed)
        ctrls = make_controllers(policy, nominal_params(env_kwargs), PAPER_MANOEUVRE, env_kwargs)
        results["fe_plant"] = {
            "n_elements": FE_ELEMENTS, "manoeuvre": "paper_manoeuvre",
            "controllers": {name: fe_rollout(c, PAPER_MANOEUVRE, env_kwargs).metrics for name, c in ctrls.items()},
        }
        add_time_optimal_ratios(results["fe_plant"]["controllers"], PAPER_MANOEUVRE, env_kwargs)
    for name, man in frontiers.items():
        per = results["paper_manoeuvre"] if name == "paper_manoeuvre" else results["manoeuvres"][name]
        add_time_optimal_ratios(per, man, env_kwargs)
        write_frontier(per, man, env_kwargs, out_dir / f"frontier_{name}")
    if not quick:  # the held-out manoeuvres get their ratios, not a frontier figure (its solves cost ~1 min each)
        for name, man in HELDOUT_MANOEUVRES.items():
            add_time_optimal_ratios(results["manoeuvres"][name], man, env_kwargs)
    results["summary"] = summarise(results, env_kwargs)
    results["meta"] = {
        "run_dir": str(run_dir), "model_file": model_file or RunDir.MODEL, "seed": int(seed), "quick": bool(quick),
        "env_kwargs": _plain(env_kwargs), "metrics": list(METRIC_NAMES + EXTRA_METRIC_NAMES), "controllers": list(CONTROLLERS),
        "wall_time_s": round(time.time() - start, 2),
    }
    (out_dir / RunDir.EVALUATION).write_text(json.dumps(_plain(results), indent=1, allow_nan=False))
    (out_dir / "evaluation.md").write_text(markdown_report(results))
    plot_paper_manoeuvre(paper_runs, out_dir / "paper_manoeuvre.png")
    if video:
        from ..video import render_paper_manoeuvre_video

        render_paper_manoeuvre_video(policy, env_kwargs, out_dir, seed=seed)
    if verbose:
        print(markdown_table(results["paper_manoeuvre"], "paper manoeuvre (0 → 0.5 rad in 0.2 s)"))
        print(f"evaluation written to {out_dir} in {time.time() - start:.1f} s")
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", help="training run directory (model.zip, vecnormalize.json, config.yml)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--seed", type=int, default=0, help="seed of env.reset (default 0)")
    parser.add_argument("--quick", action="store_true", help="paper manoeuvre only (no other manoeuvres, grid or FE plant)")
    parser.add_argument("--model", default=None, help="model file in the run (default model.zip; e.g. best_model.zip)")
    parser.add_argument("--video", action="store_true",
                        help="also write paper_manoeuvre.mp4/.gif: PPO beside the best paper profile and the LQR")
    ns = parser.parse_args(argv)
    try:
        evaluate_run(ns.run_dir, ns.out, seed=ns.seed, quick=ns.quick, model_file=ns.model, video=ns.video)
    except ValueError as exc:
        parser.error(str(exc))
    return 0
