"""Optimal control of the flexible link with CasADi: the physical limit of FlexLink-v0.

Both problems are transcribed by direct multiple shooting over the env's own discretisation: one
torque per `control_dt`, held over it (zero-order hold), and RK4 substeps of `sim_dt`. The
dynamics are written from the SAME coefficient row as the numba core (`core.pack`, read through
`core.layout`), with the equations of `core._accel` (`row_derivative`), so the CasADi step equals
`core.step` to rounding (tests/test_optimal.py holds it to 1e-10).

- `time_optimal(...)`: the shortest rest-to-rest move (whole control steps) that ends exactly at
  rest in static equilibrium at the target, with |τ| ≤ max_torque and |v_t| ≤ max_tip_deflection at
  every control step. It bisects on the number of control steps N; each N is a feasibility
  problem with Σ(Δτ)² as the regulariser (smooth torques, good conditioning), warm-started from
  the nearest solved N or from a rigid bang-bang move.
- `min_cost(...)`: the open-loop optimum over one episode of a per-step cost (an
  `objective` stage cost; the default is FlexLink-v0's own reward), with the env's torque limit
  and failure limits as constraints. `plan.ret` is the env's return of `plan.torques`.
- `frontier(...)`, `time_optimal_duration(...)`: the minimum time against the peak-deflection
  bound, cached on disk (`FLEXLINK_CACHE_DIR`, default ~/.cache/flexlink) so evaluation stays fast.
- `min_cost_many(problems)`, `frontier_many(manoeuvres)`: independent problems solved over the
  machine's cores (a process pool), or over Ray when a Ray cluster is initialised.

`min_cost(..., compiled=True)` runs IPOPT on its NLP compiled to C (module `compiled`: one shared
library per shape, the plant, manoeuvre and weights its parameters, compiled once and cached
under `cache_dir()`/compiled; `compiled_function` is the same cache for any CasADi Function).
IPOPT (MUMPS) solves everything; nothing is printed, progress goes to the `flexlink_gym.optimal`
logger (INFO). The time-optimal search has two strategies (`search=`): "descend" (the default)
seeds the step count from the rigid bang-bang time and from neighbouring solved bounds and probes
from the feasible side, since an infeasible probe costs IPOPT 5-10x the iterations of a feasible
one; "bisect" is the plain bisection of earlier versions, kept as the reference the tests and
`python -m flexlink_gym.bench --optimal` compare against. Both find the least feasible N.

Every argument is validated before any solve (ValueError naming the field, the value and the
allowed range); angles must lie in the task's [-ANGLE_LIMIT, ANGLE_LIMIT]. A time-optimal search
that finds no move within its horizon (`max_duration`) or spends its `time_budget` raises
`TimeOptimalError` (a RuntimeError) with every step count it tried.

Modules: `transcription` (the dynamics, plans and the NLP), `compiled` (C libraries on disk), `time_optimal` (the search and the
frontier), `min_cost`, `cache` (the on-disk cache), `batch` (parallel solves), `figures` (the
frontier's CSV and figure) and `cli` (`python -m flexlink_gym.optimal`).
"""

from .batch import frontier_many, min_cost_many
from .cache import CACHE_VERSION, cache_dir
from .compiled import compiled_function, compiler, shared_library
from .cli import CHECK_MANOEUVRES, main, optimum_properties
from .figures import plot_frontier, write_frontier_csv
from .min_cost import TASK_KWARGS, StageCost, env_stage_cost, min_cost, stage_costs
from .time_optimal import (FRONTIER_BOUNDS, MAX_DURATION, SEARCHES, TIME_BUDGET, Frontier, TimeOptimalError,
                           frontier, time_optimal, time_optimal_duration, time_optimal_ratio)
from .transcription import Plan, row_derivative, step_function

__all__ = ["CACHE_VERSION", "CHECK_MANOEUVRES", "compiled_function", "compiler",
           "shared_library", "FRONTIER_BOUNDS", "MAX_DURATION", "SEARCHES", "TASK_KWARGS",
           "TIME_BUDGET", "Frontier", "Plan", "StageCost", "TimeOptimalError", "cache_dir", "env_stage_cost",
           "frontier", "frontier_many", "main", "min_cost", "min_cost_many", "optimum_properties", "plot_frontier",
           "row_derivative", "stage_costs", "step_function", "time_optimal", "time_optimal_duration",
           "time_optimal_ratio", "write_frontier_csv"]
