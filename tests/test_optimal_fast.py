"""flexlink_gym.optimal's fast paths against their references, its batches, its cache under
concurrent writers, and its validation. The reference of each fast path is computed in the test:
the descending time-optimal search against plain bisection (the search of earlier versions), the
parallel min_cost_many against min_cost solved in this process."""

import json
import math
import multiprocessing
import threading

import numpy as np
import pytest

ca = pytest.importorskip("casadi")

from flexlink_gym import objective, optimal
from flexlink_gym.optimal import cache as optimal_cache
from flexlink_gym.optimal import compiled as optimal_compiled
from flexlink_gym.optimal import transcription
from flexlink_gym.optimal.min_cost import _min_cost_problem, _min_cost_solver
from flexlink_gym.task import ANGLE_LIMIT

COARSE = dict(control_dt=0.01, sim_dt=0.002)  # 10 ms steps keep the solves small


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FLEXLINK_CACHE_DIR", str(tmp_path / "cache"))


@pytest.mark.parametrize("bound", [None, 0.05])
def test_descending_search_finds_the_bisection_step_count(bound):
    # both searches return the least N whose feasibility problem IPOPT solves, with N - 1 proved
    # infeasible (the bracket); the descending one only probes in another order
    new = optimal.time_optimal(max_tip_deflection=bound, search="descend", **COARSE)
    ref = optimal.time_optimal(max_tip_deflection=bound, search="bisect", **COARSE)
    assert new.steps == ref.steps
    assert new.info["bracket"] == (new.steps - 1, new.steps) == ref.info["bracket"]
    assert bound is None or new.max_tip_deflection <= bound + 1e-7


def test_frontier_seeded_by_its_neighbours_equals_independent_solves():
    front = optimal.frontier(bounds=(None, 0.1, 0.05), cache=False, **COARSE)
    alone = [optimal.time_optimal(max_tip_deflection=b, search="bisect", **COARSE).duration for b in (None, 0.1, 0.05)]
    assert np.array_equal(front.durations, alone)


def _min_cost_problems():
    kw = {"episode_duration": 0.2, **COARSE}
    return [{"theta0": 0.0, "target": 0.5, "env_kwargs": kw, "rigid_durations": (0.15, 0.2)},
            {"theta0": 0.5, "target": 0.0, "env_kwargs": kw, "rigid_durations": (0.2,)}]


def test_min_cost_many_in_processes_equals_min_cost(tmp_path):
    problems = _min_cost_problems()
    ref = [optimal.min_cost(**p) for p in problems]
    got = optimal.min_cost_many(problems, workers=2, cache=tmp_path)
    for a, b in zip(got, ref):
        assert np.allclose(a.torques, b.torques, rtol=0, atol=1e-12)
        assert a.ret == pytest.approx(b.ret, rel=1e-12)
        assert a.info["starts"] == pytest.approx(b.info["starts"], rel=1e-12)
    again = optimal.min_cost_many(problems, workers=2, cache=tmp_path)  # all from the cache: no solve
    assert all(p.info["cached"] for p in again)
    assert [p.ret for p in again] == pytest.approx([p.ret for p in ref], rel=1e-12)


def test_frontier_many_in_processes_equals_frontier():
    manoeuvres = [{"theta0": 0.0, "target": 0.5, "bounds": (None,), "cache": False, **COARSE},
                  {"theta0": 0.5, "target": 0.0, "bounds": (None,), "cache": False, **COARSE}]
    got = optimal.frontier_many(manoeuvres, workers=2)
    for m, f in zip(manoeuvres, got):
        ref = optimal.frontier(**m)
        assert np.array_equal(f.durations, ref.durations) and (f.theta0, f.target) == (m["theta0"], m["target"])
    with pytest.raises(ValueError, match="'bound'"):
        optimal.frontier_many([{"bound": 0.1}])


def _put_many(where, bounds, repeats):
    s = transcription._setup(None, 0.0, 0.5, 50.0, 0.01, 0.002)
    store = optimal_cache._Cache(s, where)
    plan = s.plan(transcription._rigid_torques(s, 20))
    for _ in range(repeats):
        for b in bounds:
            store.put(b, plan, 10)


def test_cache_keeps_every_bound_of_concurrent_writers(tmp_path):
    ctx = multiprocessing.get_context("fork")
    groups = [(0.3 + 0.01 * i, 0.2 + 0.01 * i) for i in range(4)]
    procs = [ctx.Process(target=_put_many, args=(tmp_path, g, 10)) for g in groups]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
        assert p.exitcode == 0
    s = transcription._setup(None, 0.0, 0.5, 50.0, 0.01, 0.002)
    store = optimal_cache._Cache(s, tmp_path)
    data = json.loads(store.path.read_text())  # one valid JSON file, no temporary file left
    assert sorted(data["moves"]) == sorted(repr(b) for g in groups for b in g)
    assert [p.name for p in store.path.parent.iterdir() if p.suffix == ".tmp"] == []


def test_cache_writes_are_atomic_under_concurrent_threads(tmp_path):
    path = tmp_path / "x" / "record.json"
    records = [{"key": "k", "torques": [float(i)] * 2000} for i in range(8)]
    seen, stop = [], threading.Event()

    def read():
        while not stop.is_set():
            got = optimal_cache._read_cached(path, "k")
            if got is not None:
                seen.append(got["torques"][0] == got["torques"][-1])

    reader = threading.Thread(target=read)
    reader.start()
    writers = [threading.Thread(target=lambda r=r: [optimal_cache._write_cached(path, r) for _ in range(20)])
               for r in records]
    for w in writers:
        w.start()
    for w in writers:
        w.join()
    stop.set()
    reader.join()
    assert optimal_cache._read_cached(path, "k") is not None
    assert seen and all(seen)  # every read saw a whole record


def test_stage_arguments_agree_for_floats_numpy_and_casadi():
    vals = (0.41, 2.3, -0.07, -0.0165, 0.5, 31.0, 29.5, 12.2)  # θ, θ̇, v_t, sag0, target, τ, τ_prev, τ_hold
    f = objective.stage_arguments(*vals, math.cos)
    a = objective.stage_arguments(*(np.full(3, v) for v in vals), np.cos)
    x = ca.SX.sym("x", 8)
    c = ca.Function("c", [x], [ca.vertcat(*objective.stage_arguments(*(x[i] for i in range(8)), ca.cos))])
    got = np.asarray(c(vals)).ravel()
    expected = (0.41 - 0.5, -0.07 - math.cos(0.41) * -0.0165, 2.3, -0.07, 31.0 - 12.2, 31.0 - 29.5)
    assert np.allclose(f, expected, rtol=1e-15, atol=0)
    assert np.allclose(got, expected, rtol=1e-15, atol=0)
    assert all(np.allclose(ai, ei) for ai, ei in zip(a, expected))


@pytest.mark.parametrize("call, field", [
    (lambda: optimal.time_optimal(target=10.0), "target=10.0"),
    (lambda: optimal.time_optimal(theta0=-2.0), "theta0=-2.0"),
    (lambda: optimal.min_cost(target=3.0), "target=3.0"),
    (lambda: optimal.time_optimal(max_torque=-1.0), "max_torque=-1.0"),
    (lambda: optimal.time_optimal(control_dt=0.0), "control_dt=0.0"),
    (lambda: optimal.time_optimal(sim_dt=0.003), "sim_dt=0.003"),
    (lambda: optimal.time_optimal(max_tip_deflection=-0.1), "max_tip_deflection=-0.1"),
    (lambda: optimal.time_optimal(max_duration=0.0), "max_duration=0.0"),
    (lambda: optimal.time_optimal(time_budget=float("nan")), "time_budget=nan"),
    (lambda: optimal.time_optimal(search="golden"), "search='golden'"),
    (lambda: optimal.frontier(bounds=(None, 0.001)), "0.001"),
    (lambda: optimal.min_cost(max_iter=0), "max_iter=0"),
    (lambda: optimal.min_cost(compiled="yes"), "compiled='yes'"),
    (lambda: optimal.min_cost(compiled=True, expand=True), "compiled=True"),
    (lambda: optimal.min_cost(rigid_durations=(0.2, -1.0)), "rigid_durations=-1.0"),
    (lambda: optimal.min_cost_many([{"target": 0.5, "traget": 0.4}]), "'traget'"),
    (lambda: optimal.min_cost_many([{}], workers=0), "workers=0"),
])
def test_bad_arguments_are_refused_before_any_solve(call, field):
    with pytest.raises(ValueError, match="is invalid|is not a"):
        try:
            call()
        except ValueError as e:
            assert field in str(e)
            raise


def test_angles_outside_the_task_range_name_the_range():
    with pytest.raises(ValueError) as e:
        optimal.time_optimal(target=10.0)
    assert f"{-ANGLE_LIMIT:g}, {ANGLE_LIMIT:g}" in str(e.value)


def test_unknown_env_kwarg_lists_the_valid_names():
    with pytest.raises(ValueError) as e:
        optimal.min_cost(env_kwargs={"w_bandd": 1.0})
    msg = str(e.value)
    assert "'w_bandd'" in msg and "w_band" in msg and "episode_duration" in msg


def test_time_optimal_reports_infeasibility_within_the_horizon():
    # a bound just above the static sag needs a very slow move; a 0.3 s horizon holds none
    with pytest.raises(optimal.TimeOptimalError) as e:
        optimal.time_optimal(max_tip_deflection=0.0192, max_duration=0.3, **COARSE)
    assert e.value.reason == "horizon" and isinstance(e.value, RuntimeError)
    steps = [n for n, _ in e.value.tried]
    assert steps[-1] == 30 and all(st != "Solve_Succeeded" for _, st in e.value.tried)
    assert "max_duration" in str(e.value) and "N=30" in str(e.value)


def test_time_optimal_answers_within_its_budget():
    # the same bound on the env's own grid bisects for minutes; a 1 s budget stops it with what it tried
    with pytest.raises(optimal.TimeOptimalError) as e:
        optimal.time_optimal(max_tip_deflection=0.0192, time_budget=1.0)
    assert e.value.reason == "budget" and "time_budget" in str(e.value)


# --- compiled parametric solvers -------------------------------------------------------------------

@pytest.mark.parametrize("n", [2, 3])
def test_plant_step_function_of_any_row_equals_the_core_step(n):
    # one function for every plant with n coordinates, held to the numba core (`core.step`) on
    # two plants that exercise every coefficient block (payload, damping, clamped-mass shapes)
    from flexlink_gym import FlexibleLink
    from flexlink_gym.physics import core

    F = transcription.plant_step_function(n, 0.005, 0.001)
    rng = np.random.default_rng(n)
    for params in ({"n_modes": n}, {"n_modes": n, "damping_ratio": 0.03, "payload_mass": 0.4,
                                    "mode_shapes": "clamped-mass"}):
        link = FlexibleLink(params)
        x = link.static_state(-0.4)
        for _ in range(30):
            tau = rng.uniform(-50, 50)
            x_next = core.step(x, tau, 0.005, 5, link.coef)
            assert np.max(np.abs(np.asarray(F(x, tau, link.coef[0])).ravel() - x_next)) < 1e-10
            x = x_next
        assert np.max(np.abs(x[n + 1:])) > 1.0  # the trajectory really moves (rates of order rad/s)

# one mode and one RK4 substep per 10 ms control step keep the generated Hessian small (seconds of
# gcc); ω·h ≈ 0.3 < 2.8, inside RK4's stability bound (tests above hold the n-mode dynamics)
ONE_SUBSTEP = {"episode_duration": 0.2, "control_dt": 0.01, "sim_dt": 0.01}


def _compiled_and_reference(params, theta0, target):
    s, K, cost, w, starts, _ = _min_cost_problem(params, theta0, target, ONE_SUBSTEP, None, None, None, 400,
                                                 (0.1, 0.15))
    new = _min_cost_solver(s, K, cost, w, 400, False, compiled=True)
    ref = _min_cost_solver(s, K, cost, w, 400, False, compiled=False)
    return [(new(ws), ref(ws)) for ws in starts]


@pytest.mark.skipif(optimal_compiled.compiler() is None, reason="no C compiler")
def test_one_compiled_min_cost_nlp_serves_every_plant_and_manoeuvre_with_the_reference_optimum():
    # the reference is each plant's own NLP on CasADi's virtual machine (the code before the
    # parametric one): the same KKT point from the same start, so the same return to IPOPT's tolerance
    cases = [({"n_modes": 1}, 0.0, 0.5), ({"n_modes": 1, "payload_mass": 0.3, "damping_ratio": 0.02}, 0.4, -0.2)]
    for params, theta0, target in cases:
        for (new, new_info), (ref, ref_info) in _compiled_and_reference(params, theta0, target):
            assert new_info["compiled"] and "compiled" not in ref_info
            assert new.ret == pytest.approx(ref.ret, rel=1e-6)
            assert np.max(np.abs(new.torques - ref.torques)) < 1e-3  # [N·m] of a 50 N·m limit
    libraries = list((optimal.cache_dir() / "compiled").glob("min_cost_n1_k20_*.so"))
    assert len(libraries) == 1  # both plants and manoeuvres, one library
    # two worker processes load that library (no compile) and return what this process does
    problems = [{"params": params, "theta0": theta0, "target": target, "env_kwargs": ONE_SUBSTEP,
                 "rigid_durations": (0.1, 0.15), "compiled": True} for params, theta0, target in cases]
    here = [optimal.min_cost(**p) for p in problems]
    there = optimal.min_cost_many(problems, workers=2)
    for a, b in zip(there, here):
        assert a.info["compiled"] and a.ret == b.ret and np.array_equal(a.torques, b.torques)
    assert list((optimal.cache_dir() / "compiled").glob("min_cost_n1_k20_*.so")) == libraries


def _tiny_function():
    x = ca.SX.sym("x", 2)
    return ca.Function("tiny", [x], [ca.vertcat(ca.sin(x[0]) * x[1], x[0] ** 3)])


def _build_tiny(where, out):
    import os

    os.environ["FLEXLINK_CACHE_DIR"] = str(where)
    f = optimal_compiled.compiled_function(_tiny_function(), ["test"])
    out.put(float(f([0.3, 2.0])[0]))


@pytest.mark.skipif(optimal_compiled.compiler() is None, reason="no C compiler")
def test_concurrent_processes_build_one_loadable_library_and_later_calls_reuse_it(tmp_path):
    ctx = multiprocessing.get_context("fork")
    out = ctx.Queue()
    procs = [ctx.Process(target=_build_tiny, args=(tmp_path, out)) for _ in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
        assert p.exitcode == 0
    assert [out.get() for _ in procs] == pytest.approx([math.sin(0.3) * 2.0] * 3, rel=1e-15)
    libs = [p.name for p in (tmp_path / "compiled").iterdir()]
    assert len(libs) == 1 and libs[0].endswith(".so")  # no temporary directory left
    import os

    os.environ["FLEXLINK_CACHE_DIR"] = str(tmp_path)

    def must_not_generate(directory):
        raise AssertionError("the cached library was compiled again")

    f = _tiny_function()
    lib = optimal_compiled.shared_library("tiny", ["test", "tiny", f.n_instructions()], must_not_generate)
    assert lib is not None and lib.name == libs[0]


def test_without_a_c_compiler_min_cost_falls_back_to_the_virtual_machine_with_a_warning(monkeypatch, caplog):
    monkeypatch.setattr(optimal_compiled, "compiler", lambda: None)
    monkeypatch.setattr(optimal_compiled, "_warned", False)
    kw = {"episode_duration": 0.1, "control_dt": 0.01, "sim_dt": 0.01}
    with caplog.at_level("WARNING", logger="flexlink_gym.optimal"):
        plan = optimal.min_cost(env_kwargs=kw, rigid_durations=(0.1,), compiled=True)
    assert "no C compiler" in caplog.text
    s, K, cost, w, starts, _ = _min_cost_problem(None, 0.0, 0.5, kw, None, None, None, 400, (0.1,))
    ref, info = _min_cost_solver(s, K, cost, w, 400, False, compiled=False)(starts[0])
    assert "compiled" not in plan.info and plan.ret == ref.ret
