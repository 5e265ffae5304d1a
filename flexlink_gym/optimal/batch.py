"""Independent problems solved in parallel: over Ray when a Ray cluster is initialised in this
process, else over a process pool of the machine's cores.
"""

from __future__ import annotations

import inspect
import logging
import os
import sys
from typing import Any, Mapping, Sequence

from ..defaults import CONTROL_DT, MAX_TORQUE, SIM_DT
from ..physics.checks import check_integer
from .cache import _cache_file, _read_cached
from .min_cost import _best_start, _cached_min_cost, _min_cost_problem, _min_cost_solver, compiled_library, min_cost
from .time_optimal import Frontier, frontier
from .transcription import Plan, _setup

log = logging.getLogger(__package__)  # progress of long solves (INFO)


def _ray():
    """The ray module when a Ray cluster is initialised in this process (never imported here)."""
    ray = sys.modules.get("ray")
    return ray if ray is not None and ray.is_initialized() else None


def inside_ray_actor() -> bool:
    """True in a Ray actor, such as a Tune trial of `agents.sweep`: it holds only its own CPUs, and
    has none for further Ray tasks or processes, so batches run in it one task after another."""
    ray = _ray()
    return ray is not None and ray.get_runtime_context().get_actor_id() is not None


def _min_cost_start(problem: dict, start: int):
    """(plan, info) of one start of one `min_cost` problem (a worker's task)."""
    s, K, stage_cost, weights, starts, _ = _min_cost_problem(**_min_cost_args(problem))
    return _min_cost_solver(s, K, stage_cost, weights, problem.get("max_iter", 400),
                            problem.get("expand", False), problem.get("compiled", False),
                            problem.get("hessian", "exact"))(starts[start])


_MIN_COST_ARGS = ("params", "theta0", "target", "env_kwargs", "stage_cost", "weights", "warm_start", "max_iter",
                  "rigid_durations", "compiled", "hessian")


def _min_cost_args(problem: dict) -> dict:
    defaults = inspect.signature(min_cost).parameters
    return {k: problem.get(k, defaults[k].default) for k in _MIN_COST_ARGS}


def _run_parallel(fn, tasks: list, workers: int | None, what: str) -> list:
    """fn(*task) for each task, over Ray (when initialised) or a process pool of `workers`
    (default: the machine's cores; 1: in this process), in order; logs each completion. Inside a
    Ray actor (`inside_ray_actor`) every task runs in this process."""
    if not tasks:
        return []
    if inside_ray_actor():
        workers = 1
    ray = None if workers == 1 else _ray()
    done = 0
    if ray is not None:
        remote = ray.remote(fn)
        refs = [remote.remote(*t) for t in tasks]
        out = ray.get(refs)
        log.info("%s: %d tasks done on Ray", what, len(tasks))
        return out
    workers = (os.cpu_count() or 1) if workers is None else check_integer("workers", workers, 1)
    if workers == 1 or len(tasks) == 1:
        out = []
        for t in tasks:
            out.append(fn(*t))
            done += 1
            log.info("%s: %d/%d done", what, done, len(tasks))
        return out
    import concurrent.futures as cf
    import multiprocessing

    out = [None] * len(tasks)
    with cf.ProcessPoolExecutor(min(workers, len(tasks)), mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(fn, *t): i for i, t in enumerate(tasks)}
        for fut in cf.as_completed(futures):
            out[futures[fut]] = fut.result()
            done += 1
            log.info("%s: %d/%d done", what, done, len(tasks))
    return out


def min_cost_many(problems: Sequence[Mapping[str, Any]], workers: int | None = None,
                  cache: bool | str | os.PathLike = False) -> list[Plan]:
    """`min_cost(**problem)` for each problem (a mapping of min_cost's arguments), in parallel.

    Every start of every problem is its own task, solved over Ray when a Ray cluster is initialised
    (`ray.init` before the call) or else over a process pool of `workers` processes (default: the
    machine's cores; 1 solves in this process). Returns the plans in order, each equal to the
    `min_cost` of its problem (the same starts, the best return). cache as in `min_cost` (the
    problems' own `cache` entries are ignored): cached problems are not solved again, solved
    ones are stored. Every problem is validated before any solve. The pool spawns fresh
    interpreters, so a script that calls this must do so under `if __name__ == "__main__":`.
    """
    problems = [dict(p) for p in problems]
    for i, p in enumerate(problems):
        bad = sorted(set(p) - set(_MIN_COST_ARGS) - {"expand", "cache"})
        if bad:
            raise ValueError(f"problems[{i}]: {', '.join(map(repr, bad))} is not a min_cost argument; valid "
                             f"names: {', '.join(_MIN_COST_ARGS)}, expand")
    prepared = [_min_cost_problem(**_min_cost_args(p)) for p in problems]
    plans: list = [None] * len(problems)
    tasks = []
    for i, (s, K, stage_cost, weights, starts, key) in enumerate(prepared):
        store = _cache_file(cache, "min_cost", key) if cache and key is not None else None
        hit = _read_cached(store, key) if store is not None else None
        if hit is not None:
            plans[i] = _cached_min_cost(s, hit, stage_cost, weights)
        else:
            tasks.extend((problems[i], j) for j in range(len(starts)))
    for i, (s, K, *_rest) in enumerate(prepared):  # each library compiled once, here, not by every worker
        if problems[i].get("compiled", False) and any(problem is problems[i] for problem, _ in tasks):
            compiled_library(s, K)
    results = _run_parallel(_min_cost_start, tasks, workers, "min_cost_many")
    by_problem: dict = {}
    for (problem, j), r in zip(tasks, results):
        by_problem.setdefault(id(problem), []).append(r)
    for i, (s, K, stage_cost, weights, starts, key) in enumerate(prepared):
        if plans[i] is None:
            store = _cache_file(cache, "min_cost", key) if cache and key is not None else None
            plans[i] = _best_start(by_problem[id(problems[i])], store, key)
    return plans


def _frontier_task(kwargs: dict) -> Frontier:
    return frontier(**kwargs)


def frontier_many(manoeuvres: Sequence[Mapping[str, Any]], workers: int | None = None) -> list[Frontier]:
    """`frontier(**m)` for each mapping of frontier's arguments (e.g. {"theta0": 0.5, "target": 0.0,
    "params": {...}}), one process (or Ray task) per frontier as in `min_cost_many`. Each frontier's
    bounds are solved in order within its task (each seeds the next)."""
    names = set(inspect.signature(frontier).parameters)
    tasks = []
    for i, m in enumerate(manoeuvres):
        bad = sorted(set(m) - names)
        if bad:
            raise ValueError(f"manoeuvres[{i}]: {', '.join(map(repr, bad))} is not a frontier argument; valid "
                             f"names: {', '.join(sorted(names))}")
        m = dict(m)
        _setup(m.get("params"), m.get("theta0", 0.0), m.get("target", 0.5), m.get("max_torque", MAX_TORQUE),
               m.get("control_dt", CONTROL_DT), m.get("sim_dt", SIM_DT))
        tasks.append((m,))
    return _run_parallel(_frontier_task, tasks, workers, "frontier_many")
