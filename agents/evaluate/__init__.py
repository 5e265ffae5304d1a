"""Evaluation of a trained PPO run against every baseline, with the episode metrics of `flexlink_gym.metrics`.

    python -m agents.evaluate agents/pretrained --out out/eval [--seed 0] [--quick] [--video] [--workers N]

writes OUT/evaluation.json, OUT/evaluation.md, OUT/paper_manoeuvre.png (θ(t), v_t(t), τ(t) of
every controller on the paper manoeuvre), OUT/payload_robustness.png (settling time and residual
against the payload on the paper manoeuvre, one line per controller), OUT/frontier_<manoeuvre>.png/.csv
(the time-optimal frontier of each EVALUATION_MANOEUVRES entry with every controller's (max |v_t|,
settling time) on it) and, with --video, OUT/paper_manoeuvre.mp4/.gif. The JSON:

    {"paper_manoeuvre": {CONTROLLER: {METRIC: value}},
     "manoeuvres":      {NAME: {CONTROLLER: {METRIC: value}}},   # the other EVALUATION_MANOEUVRES, HELDOUT_MANOEUVRES
     "limits":          {NAME: {"time_optimal_duration", "time_optimal_peak", "min_cost_return"}},  # nominal link
     "robustness":      {"payload_ratios": [..], "damping_ratios": [..],
                         "points": [{"payload_ratio", "payload_mass", "damping_ratio", "limits": {..},
                                     "controllers": {CONTROLLER: {METRIC: value}}}, ..],
                         "summary": {CONTROLLER: {...}}, "ppo_below_open_loop": {...}},
     "payload_sweep":   {"payload_ratios": [..], "damping_ratio": ξ,
                         "manoeuvres": {NAME: [point, ..]}, "summary": {CONTROLLER: {...}}},
     "fe_plant":        {"n_elements": 10, "controllers": {CONTROLLER: {METRIC: value}}},
     "meta":            {...}}

Controllers (CONTROLLERS): `bang_bang`, `triangular`, `trapezoidal`, `zv`, `zvd`, `lqr`, `lqi`,
`adaptive_lqr`, `oracle_lqr` (designed on the true plant: it knows the payload; a reference, never
the row to beat), `time_optimal` (the unconstrained time-optimal plan, then the LQR holds the
target), `optimal` (the `min_cost` plan: the open-loop optimum of the env's return), `nmpc`, `lqg`
(agents.baselines) and `ppo`. Every controller runs through the one episode loop
(`agents.rollout.rollout`, SB3's recurrent protocol: state threaded, episode_start on the first
step); `lqg` reads FlexLink-v0's sensor observation (default sensor settings) of the same
manoeuvre, and its metrics come from the true state like everyone's. Metrics: `METRIC_NAMES` (the
table of `flexlink_gym.metrics`' docstring), with `torque_variation`, `time_optimal_ratio`
(settling time over the duration of the time-optimal move of the run's own plant at the run's own
peak |v_t|) and `cost_ratio` (−return over −return of the run's plant's own `min_cost` optimum;
1.0 is the open-loop optimum, below 1 beats it by feedback), at every point of every table. Every
run is one deterministic episode of the manoeuvre's horizon from rest in static equilibrium, with
no domain randomisation and no observation noise (the sensors' own noise is drawn from the seed),
so the evaluation is deterministic given the seed (the seed only reaches env.reset).

- **Robustness grid** (paper manoeuvre): payload ratio m_p/m ∈ PAYLOAD_RATIOS × damping ratio ξ ∈
  DAMPING_RATIOS, payload = ratio × the link's mass (1.445 kg for Table 1). The open-loop profiles
  (and ZV/ZVD) are re-sized for each payload and re-tuned to each plant, as the paper does;
  `oracle_lqr` is designed on the plant; PPO and the NOMINAL_CONTROLLERS (lqr, lqi, adaptive_lqr,
  the two plans, nmpc, lqg) keep the nominal link's design.
- **Payload sweep**: every manoeuvre (ALL_MANOEUVRES, the held-out ones included) at payload
  ratios SWEEP_PAYLOAD_RATIOS and ξ = SWEEP_DAMPING_RATIO (0.2 is no grid point), designed as on
  the grid; points that are grid points are reused.
- **Limits of each plant**: the unconstrained time-optimal move and the `min_cost` optimum of
  every plant and manoeuvre are solved in one parallel batch before the runs (the nominal plans
  are among them), then every run's bound on its plant's frontier in a second one
  (`flexlink_gym.optimal.frontier_many`, `min_cost_many`; cached on disk, FLEXLINK_CACHE_DIR).
- **FE plant** (paper manoeuvre): the plant is `FiniteElementLink(params, n_elements=10)`. The
  controllers see FlexLink-v0's observation with the assumed-mode coordinates of the FE
  deflection (`flexlink_gym.fe_plant.ModalProjection`; the loop is `agents.rollout.fe_rollout`);
  the metrics use the FE tip deflection, and FlexLink-v0's task scores each reached state
  (`FlexLinkTask.score`): the return and the failure rules are the env's. Its ratios are those of
  the nominal modal link's limits.

`--quick`: the paper manoeuvre on the nominal link only. `--no-payload-limits`: every run, but
the limits of the nominal link only (the payload plants' ratios null).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

from flexlink_gym.manoeuvres import EVALUATION_MANOEUVRES, PAPER_MANOEUVRE
from flexlink_gym.metrics import EXTRA_METRIC_NAMES, METRIC_NAMES

from ..rollout import FE_ELEMENTS, Rollout, eval_env_kwargs, fe_rollout, nominal_params, rollout  # noqa: F401
from ..run_dir import RunDir
from .figures import plot_paper_manoeuvre, plot_payload_robustness, write_frontier
from .report import _plain, markdown_report, markdown_table
from .suite import (  # noqa: F401
    ALL_MANOEUVRES, CONTROLLERS, DAMPING_RATIOS, NOMINAL_CONTROLLERS, OTHER_MANOEUVRES, PAYLOAD_RATIOS,
    SWEEP_DAMPING_RATIO, SWEEP_PAYLOAD_RATIOS, Infeasible, PlantCase, add_plant_limits, controller_env_kwargs,
    controller_summary, evaluate_manoeuvre, fe_plant_runs, grid_cases, make_controllers, payload_plant,
    payload_sweep, robustness_grid, solve_plant_optima, summarise, sweep_cases, time_optimal_kwargs,
)


def evaluate_run(run_dir: str | Path, out_dir: str | Path, seed: int = 0, quick: bool = False, verbose: int = 1,
                 model_file: str | None = None, video: bool = False, workers: int | None = None,
                 payload_limits: bool = True) -> dict[str, Any]:
    """Evaluate the run's policy and every baseline; writes evaluation.json, evaluation.md, plots.
    workers: processes of the batch solves (default: the machine's cores); payload_limits: False
    solves the limits of the nominal link only (the payload plants' time_optimal_ratio and
    cost_ratio are then null, and meta.payload_limits says so)."""
    from flexlink_gym.optimal import FRONTIER_BOUNDS

    from ..policy import load_policy

    from flexlink_gym.physics.checks import check_writable_dir

    start = time.time()
    check_writable_dir("--out", out_dir)  # before anything is computed
    out_dir = Path(out_dir)
    policy = load_policy(run_dir, model_file=model_file)
    out_dir.mkdir(parents=True, exist_ok=True)
    env_kwargs = policy.env_kwargs
    nominal = nominal_params(env_kwargs)
    manoeuvres = {"paper_manoeuvre": PAPER_MANOEUVRE} if quick else ALL_MANOEUVRES
    figures = {name: man for name, man in manoeuvres.items() if name in EVALUATION_MANOEUVRES}
    # 1. the plans of the nominal link and the optima of every plant: one parallel batch
    nominal_cases = {name: PlantCase(man, nominal, {}, bounds=FRONTIER_BOUNDS[1:] if name in figures else ())
                     for name, man in manoeuvres.items()}
    plants = [] if quick or not payload_limits else (
        [PlantCase(PAPER_MANOEUVRE, payload_plant(nominal, r, xi), {}) for r in PAYLOAD_RATIOS for xi in DAMPING_RATIOS]
        + [PlantCase(man, payload_plant(nominal, r, SWEEP_DAMPING_RATIO), {}) for man in manoeuvres.values()
           for r in SWEEP_PAYLOAD_RATIOS])
    solve_plant_optima(list(nominal_cases.values()) + plants, env_kwargs, workers)
    solved = time.time()
    # 2. the runs
    paper_runs = evaluate_manoeuvre(policy, PAPER_MANOEUVRE, env_kwargs, seed)
    results: dict[str, Any] = {"paper_manoeuvre": {name: dict(r.metrics) for name, r in paper_runs.items()}}
    cases = [dataclasses.replace(nominal_cases["paper_manoeuvre"], controllers=results["paper_manoeuvre"])]
    if not quick:
        results["manoeuvres"] = {
            name: {c: dict(r.metrics) for c, r in evaluate_manoeuvre(policy, man, env_kwargs, seed).items()}
            for name, man in OTHER_MANOEUVRES.items()
        }
        cases += [dataclasses.replace(nominal_cases[name], controllers=per) for name, per in results["manoeuvres"].items()]
        results["robustness"] = robustness_grid(policy, env_kwargs, seed)
        results["payload_sweep"] = payload_sweep(policy, env_kwargs, seed, grid=results["robustness"])
        results["fe_plant"] = {"n_elements": FE_ELEMENTS, "manoeuvre": "paper_manoeuvre",
                               "controllers": fe_plant_runs(policy, env_kwargs)}
        cases += [PlantCase(PAPER_MANOEUVRE, nominal, results["fe_plant"]["controllers"])]
        plant_cases = grid_cases(results["robustness"], env_kwargs) + sweep_cases(results["payload_sweep"], env_kwargs)
        if payload_limits:
            cases += plant_cases
        else:  # not solved: null, never the nominal link's
            for c in plant_cases:
                for m in c.controllers.values():
                    m.update(time_optimal_ratio=None, cost_ratio=None)
    ran = time.time()
    # 3. every run's bound on its plant's frontier: the second batch; then the ratios
    add_plant_limits(cases, env_kwargs, workers)
    results["limits"] = {name: c.limits for name, c in nominal_cases.items()}  # filled through the cases
    if not quick:
        results["robustness"]["summary"] = controller_summary(results["robustness"]["points"])
        sweep_points = [p for pts in results["payload_sweep"]["manoeuvres"].values() for p in pts]
        results["payload_sweep"]["summary"] = controller_summary(sweep_points)
    for name, man in figures.items():
        per = results["paper_manoeuvre"] if name == "paper_manoeuvre" else results["manoeuvres"][name]
        write_frontier(per, man, env_kwargs, out_dir / f"frontier_{name}")
    results["summary"] = summarise(results, env_kwargs)
    results["meta"] = {
        "run_dir": str(run_dir), "model_file": model_file or RunDir.MODEL, "seed": int(seed), "quick": bool(quick),
        "payload_limits": bool(payload_limits and not quick),
        "env_kwargs": _plain(env_kwargs), "metrics": list(METRIC_NAMES + EXTRA_METRIC_NAMES) + ["cost_ratio"],
        "controllers": list(CONTROLLERS),
        "wall_time_s": round(time.time() - start, 2),
        # [s] the first batch of solves (nominal plans, every plant's optima), the runs, the rest
        "wall_time_parts_s": {"optima": round(solved - start, 2), "runs": round(ran - solved, 2),
                              "limits_and_figures": round(time.time() - ran, 2)},
    }
    (out_dir / RunDir.EVALUATION).write_text(json.dumps(_plain(results), indent=1, allow_nan=False))
    (out_dir / "evaluation.md").write_text(markdown_report(results))
    plot_paper_manoeuvre(paper_runs, out_dir / "paper_manoeuvre.png")
    if not quick:
        plot_payload_robustness(results, out_dir / "payload_robustness.png")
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
    parser.add_argument("--workers", type=int, default=None,
                        help="processes of the parallel optimal-control solves (default: the machine's cores)")
    parser.add_argument("--no-payload-limits", action="store_true",
                        help="solve the limits of the nominal link only: the payload plants' time_optimal_ratio "
                             "and cost_ratio stay null (their cold solves take tens of minutes on 2 cores)")
    parser.add_argument("--video", action="store_true",
                        help="also write paper_manoeuvre.mp4/.gif: PPO beside the best paper profile and the LQR")
    ns = parser.parse_args(argv)
    try:
        if ns.workers is not None and ns.workers < 1:
            raise ValueError(f"--workers {ns.workers} is invalid: expected a whole number >= 1")
        evaluate_run(ns.run_dir, ns.out, seed=ns.seed, quick=ns.quick, model_file=ns.model, video=ns.video,
                     workers=ns.workers, payload_limits=not ns.no_payload_limits)
    except ValueError as exc:
        parser.error(str(exc))
    return 0
